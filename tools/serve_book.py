"""Serve the built book over HTTP on this machine (``make serve``).

Why: a book opened from disk (``file://``) shows its pages, but browsers refuse to run the rerun
viewer's WebAssembly there, so the recordings cannot play. This serves ``book/_build/html`` (or
``--dir``) with Python's ``http.server`` on 127.0.0.1 only (nothing is reachable from other
machines), ``.wasm`` as ``application/wasm`` (which WebAssembly streaming needs), and prints the
address to open. The browser test serves the smoke book with the same handler.

Usage::

    python tools/serve_book.py [--port 8000] [--dir book/_build/html]
"""

from __future__ import annotations

import argparse
import functools
import sys
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT / "book" / "_build" / "html"
DEFAULT_PORT = 8000
HOST = "127.0.0.1"
TYPES = {".wasm": "application/wasm", ".js": "text/javascript", ".rrd": "application/octet-stream",
         ".svg": "image/svg+xml"}


class BookHandler(SimpleHTTPRequestHandler):
    """Files of one folder, with the content types the book needs whatever the system's
    ``mime.types`` says; one short line per request."""

    extensions_map = {**SimpleHTTPRequestHandler.extensions_map, **TYPES}


class QuietHandler(BookHandler):
    """``BookHandler`` without the request log (for tests)."""

    def log_message(self, format: str, *args: object) -> None:
        pass


def make_server(folder: Path, port: int = DEFAULT_PORT, quiet: bool = False) -> ThreadingHTTPServer:
    """An HTTP server for ``folder`` on 127.0.0.1:``port`` (0: a free port), not yet serving.

    :param folder: the built book (it must hold ``index.html``).
    :param port: the port; 0 picks a free one.
    :param quiet: no request log.
    """
    folder = Path(folder)
    if not (folder / "index.html").is_file():
        raise FileNotFoundError(f"no built book in {folder} (no index.html): run make book first "
                                f"(or make book MODE=quick)")
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an integer in 0..65535, got {port!r}")
    handler = QuietHandler if quiet else BookHandler
    return ThreadingHTTPServer((HOST, port), functools.partial(handler, directory=str(folder)))


def main(argv: list[str] | None = None) -> int:
    """CLI: serve until Ctrl-C."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"port on {HOST} (default {DEFAULT_PORT}; 0: any free port)")
    parser.add_argument("--dir", type=Path, default=DEFAULT_DIR,
                        help="the built book's HTML folder (default book/_build/html)")
    args = parser.parse_args(argv)
    try:
        server = make_server(args.dir, args.port)
    except (FileNotFoundError, ValueError) as error:
        print(f"serve_book: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"serve_book: cannot listen on {HOST}:{args.port} ({error.strerror}); "
              f"try another port: make serve PORT=8001", file=sys.stderr)
        return 2
    with server:
        print(f"Serving {args.dir} at http://{HOST}:{server.server_address[1]}/  (Ctrl-C stops)",
              flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            print("stopped", file=sys.stderr)
            return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
