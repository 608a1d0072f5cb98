"""The rerun web viewer in the page, on the page's own recordings (the ``rerun-viewer`` directive).

Why: the recordings are the artefact's way of showing *why* an agent turned, and a reader of the
web book has no rerun install. ``rerun-sdk`` ships its web viewer inside the ``rerun`` binary
(``rerun --serve-web`` serves it); at build time this extension starts that server on
127.0.0.1, takes its files (``index.html``, ``re_viewer.js``, the ~43 MB ``re_viewer_bg.wasm``)
into ``_static/rerun-viewer/`` of the HTML build (never into git), and each directive embeds it
in an iframe on ``index.html?url=<the recording>``, with the download links and the exact
``pip install rerun-sdk==<version>`` line beside it.

The copy is made for reading offline: its ``index.html`` loses the Google-fonts links, asks for
no update check, and answers every request off its own origin itself (an empty 204) instead of
sending it, so the viewer's anonymous usage data (``tel.rerun.io``), update check and examples
list never leave the machine. It records the viewer's events (``recording_open``, ...; not the
many ``time_update``) in ``window.carrl_viewer_events`` for the browser test. The viewer must
be of the version that wrote the recordings: the build stops with what to do when a recording's
header, the ``rerun`` binary and the installed ``rerun-sdk`` disagree. Browsers do not load
WebAssembly from ``file://``: a page opened from disk shows a note (``make serve``) instead of
the frame.

Usage in a page (paths relative to the page; globs allowed, matched files in sorted order)::

    ```{rerun-viewer} recordings/fig5_*.rrd recordings/fig6_*.rrd
    ```
"""

from __future__ import annotations

import html
import importlib.metadata
import importlib.util
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from docutils import nodes
from docutils.parsers.rst import directives
from sphinx.application import Sphinx
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

DISTRIBUTION = "rerun-sdk"
VIEWER = "_static/rerun-viewer"  # in the HTML build
EMBED_SCRIPT = "rerun-viewer-embed.js"  # in _static, from beside this file
VIEWER_FILES = ("index.html", "re_viewer.js", "re_viewer_bg.wasm", "favicon.ico",
                "apple-touch-icon.png")
RRD_MAGIC = b"RRF2"
START_TIMEOUT_S = 30.0
DEFAULT_HEIGHT = 560

# The patches of the viewer's index.html: (what, pattern, replacement, expected count).
_GUARD = """<script>
      // carrl's offline copy: requests off this origin are answered here (empty), never sent.
      (function () {
        const fetch_ = window.fetch.bind(window);
        window.fetch = function (input, init) {
          const url = new URL(input instanceof Request ? input.url : String(input), location.href);
          if (url.origin !== location.origin) {
            console.debug("carrl: not fetched (offline viewer): " + url.href);
            return Promise.resolve(new Response(null, { status: 204 }));
          }
          return fetch_(input, init);
        };
      })();
    </script>
    """
_PATCHES = (
    ("the Google-fonts links", r"\s*<link\b[^>]*https://fonts\.(?:googleapis|gstatic)\.com[^>]*>",
     "", 3),
    ("the wasm-bindgen script tag", r'(?=<script src="re_viewer\.js"></script>)', _GUARD, 1),
    ("the viewer's options", r"(const options = \{\n)",
     r"\1          check_for_updates_on_startup: false,\n"
     r"          on_viewer_event: (event) => event.includes('\"time_update\"') ||\n"
     r"            (window.carrl_viewer_events ||= []).push(event),\n",
     1),
)

logger = logging.getLogger(__name__)
# 127.0.0.1 is fetched directly, whatever proxy the environment names for the internet.
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def installed_version() -> str:
    """The installed ``rerun-sdk``'s version (the one that wrote the recordings of this build)."""
    return importlib.metadata.version(DISTRIBUTION)


def rerun_binary() -> Path:
    """The ``rerun`` executable that ``rerun-sdk`` ships (in its ``rerun_cli`` package)."""
    spec = importlib.util.find_spec("rerun_cli")
    binary = (Path(next(iter(spec.submodule_search_locations))) / "rerun"
              if spec and spec.submodule_search_locations else None)
    if binary is None or not binary.is_file():
        raise RuntimeError(f"the rerun viewer needs {DISTRIBUTION}'s rerun binary "
                           f"(rerun_cli/rerun), not found: pip install "
                           f"{DISTRIBUTION}=={installed_version()}")
    return binary


def rrd_version(path: Path) -> str:
    """The rerun version that wrote the ``.rrd`` file ``path``, from its header (``RRF2``, then
    major, minor, patch as one byte each)."""
    with open(path, "rb") as file:
        header = file.read(8)
    if len(header) < 8 or header[:4] != RRD_MAGIC:
        raise ValueError(f"{path} is not a rerun recording (no {RRD_MAGIC.decode()} header)")
    return ".".join(str(b) for b in header[4:7])


def binary_version(binary: Path, env: dict[str, str]) -> str:
    """The version ``rerun --version`` reports (``rerun-cli 0.41.0 (...)``)."""
    out = subprocess.run([str(binary), "--version"], capture_output=True, text=True, env=env,
                         timeout=60, check=True).stdout
    found = re.match(r"rerun-cli (\S+)", out)
    if not found:
        raise RuntimeError(f"unexpected `rerun --version` output: {out[:200]!r}")
    return found.group(1)


def patch_index(text: str) -> str:
    """The viewer's ``index.html`` made offline (see the module docstring); a clear error when
    this version's page does not have what a patch expects."""
    for what, pattern, replacement, count in _PATCHES:
        text, made = re.subn(pattern, replacement, text)
        if made != count:
            raise RuntimeError(f"the rerun viewer's index.html has {made} of {what}, expected "
                               f"{count}: update book/_ext/rerun_viewer.py for this rerun version")
    if re.search(r"""(?:href|src)=["']https?://""", text):
        raise RuntimeError("the rerun viewer's index.html still loads from the network")
    return text


def _quiet_env(home: str) -> dict[str, str]:
    # rerun sends no usage data when CI is set; a temporary HOME keeps its config out of ~.
    return {**os.environ, "CI": "1", "HOME": home, "RUST_LOG": "info"}


def fetch_viewer(target: Path) -> Path:
    """Write the web viewer of the installed ``rerun-sdk`` into ``target`` (atomically: all files
    or none), served by its own binary on 127.0.0.1; returns ``target``."""
    version, binary = installed_version(), rerun_binary()
    with tempfile.TemporaryDirectory(prefix="carrl-rerun-") as home:
        env = _quiet_env(home)
        served = binary_version(binary, env)
        if served != version:
            raise RuntimeError(f"the rerun binary {binary} is {served}, {DISTRIBUTION} is "
                               f"{version}: reinstall {DISTRIBUTION}=={version}")
        log = Path(home) / "serve.log"
        with open(log, "w") as sink:
            server = subprocess.Popen(
                [str(binary), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", "0",
                 "--port", "0"], stdout=sink, stderr=subprocess.STDOUT, env=env)
        try:
            base = _wait_for_address(log, server)
            staging = Path(tempfile.mkdtemp(prefix=".rerun-viewer-", dir=target.parent))
            try:
                for name in VIEWER_FILES:
                    request = urllib.request.Request(f"{base}/{name}",
                                                     headers={"Accept-Encoding": "identity"})
                    with _DIRECT.open(request, timeout=60) as response:
                        data = response.read()
                        expected = response.headers.get("rerun-final-length")
                    if expected is not None and int(expected) != len(data):
                        raise RuntimeError(f"{name}: {len(data)} bytes from the rerun server, "
                                           f"expected {expected}")
                    if name == "index.html":
                        data = patch_index(data.decode()).encode()
                    (staging / name).write_bytes(data)
                if (staging / "re_viewer_bg.wasm").read_bytes()[:4] != b"\0asm":
                    raise RuntimeError("re_viewer_bg.wasm from the rerun server is not WebAssembly")
                (staging / "VERSION").write_text(version + "\n")
                staging.chmod(0o755)  # mkdtemp's 0700 would not do for a published book
                shutil.rmtree(target, ignore_errors=True)
                staging.rename(target)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        finally:
            server.terminate()
            server.wait(timeout=30)
    return target


def _wait_for_address(log: Path, server: subprocess.Popen) -> str:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        found = re.search(r"Hosting a web-viewer at (http://127\.0\.0\.1:\d+)", log.read_text())
        if found:
            return found.group(1)
        if server.poll() is not None:
            break
        time.sleep(0.1)
    raise RuntimeError(f"`rerun --serve-web` did not start its web viewer within "
                       f"{START_TIMEOUT_S:g} s: {log.read_text()[-500:]}")


def viewer_folder(cache: Path) -> Path:
    """The viewer's files for the installed version, under ``cache`` (fetched on first use)."""
    folder = cache / f"rerun-viewer-{installed_version()}"
    if not all((folder / name).is_file() for name in (*VIEWER_FILES, "VERSION")):
        cache.mkdir(parents=True, exist_ok=True)
        fetch_viewer(folder)
    return folder


def embed_html(recordings: list[tuple[str, str]], viewer: str, version: str,
               height: int) -> str:
    """The markup of one viewer: ``recordings`` as (name, page-relative URL), ``viewer`` the
    page-relative URL of its ``index.html``."""
    esc = html.escape
    first = recordings[0][1]
    choose = ""
    if len(recordings) > 1:
        options = "".join(f'<option value="{esc(url)}">{esc(name)}</option>'
                          for name, url in recordings)
        choose = (f'<p><label>Recording in the viewer: <select class="carrl-rerun-choice">'
                  f'{options}</select></label></p>')
    downloads = ", ".join(f'<a class="reference download" href="{esc(url)}" download>'
                          f'<code>{esc(name)}</code></a>' for name, url in recordings)
    return (
        f'<div class="carrl-rerun" data-viewer="{esc(viewer)}" data-recording="{esc(first)}">'
        f'{choose}'
        f'<iframe class="carrl-rerun-frame" title="rerun viewer" '
        f'style="width: 100%; height: {height}px; border: 1px solid #ccc;" '
        f'allow="fullscreen"></iframe>'
        f'<p class="carrl-rerun-offline" hidden><em>The rerun viewer cannot start in a page '
        f'opened from a file (browsers do not load its WebAssembly from <code>file://</code>). '
        f'Serve the book with <code>make serve</code> and open the address it prints, or '
        f'download a recording below and open it with rerun.</em></p>'
        f'<p>Download: {downloads}. Outside the book: <code>pip install rerun-sdk=={esc(version)}'
        f'</code> (the version that wrote them), then <code>rerun FILE.rrd</code>; that viewer '
        f'sends anonymous usage data unless <code>rerun analytics disable</code> was run once '
        f'(<code>rerun analytics details</code> says what). The copy in this book sends none.</p>'
        f'</div>'
    )


def _natural(path: Path) -> list[object]:
    """Sort key: numbers in the name compared as numbers (``eps_0`` < ``eps_0.1`` < ``eps_1``)."""
    parts = re.split(r"(\d+(?:\.\d+)?)(?=\D|$)", path.name)
    return [(0, float(p), "") if i % 2 else (1, 0.0, p) for i, p in enumerate(parts)]


class RerunViewer(SphinxDirective):
    """``{rerun-viewer} PATH_OR_GLOB ...``: the viewer on these recordings, with their downloads."""

    required_arguments = 1
    optional_arguments = 50
    option_spec = {"height": directives.positive_int}

    def run(self) -> list[nodes.Node]:
        env = self.env
        page_dir = Path(env.doc2path(env.docname)).parent
        found: list[Path] = []
        for pattern in self.arguments:
            matched = sorted(page_dir.glob(pattern), key=_natural)
            if not matched:
                raise self.error(f"rerun-viewer: no recording matches {pattern!r} beside "
                                 f"{env.docname} (did the notebook run?)")
            found += [m for m in matched if m not in found]
        version = installed_version()
        up = "../" * env.docname.count("/")
        recordings = []
        for path in found:
            try:
                written = rrd_version(path)
            except ValueError as error:
                raise self.error(str(error)) from error
            if written != version:
                raise self.error(
                    f"{path.name} was written by rerun {written}, the book's viewer is "
                    f"{DISTRIBUTION} {version}: re-run the notebook with this environment "
                    f"(make book) so that the page's viewer can read it")
            relative = path.resolve().relative_to(Path(env.srcdir).resolve()).as_posix()
            env.note_dependency(relative)
            dest = env.dlfiles.add_file(env.docname, relative)
            recordings.append((path.name, f"{up}_downloads/{dest}"))
        _viewer_pages(env).add(env.docname)
        markup = embed_html(recordings, f"{up}{VIEWER}/index.html", version,
                            self.options.get("height", DEFAULT_HEIGHT))
        return [nodes.raw("", markup, format="html")]


def _viewer_pages(env: object) -> set[str]:
    """The documents with a viewer (kept in the environment, so an incremental build knows)."""
    if not hasattr(env, "carrl_rerun_pages"):
        env.carrl_rerun_pages = set()
    return env.carrl_rerun_pages


def _purge(app: Sphinx, env: object, docname: str) -> None:
    _viewer_pages(env).discard(docname)


def _merge(app: Sphinx, env: object, docnames: list[str], other: object) -> None:
    _viewer_pages(env).update(_viewer_pages(other))


def _copy(app: Sphinx, exception: Exception | None) -> None:
    # Only a book with a viewer gets the 43 MB of it.
    if exception is not None or app.builder.format != "html" or not _viewer_pages(app.env):
        return
    static = Path(app.outdir) / "_static"
    static.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(__file__).with_name(EMBED_SCRIPT), static / EMBED_SCRIPT)
    source = viewer_folder(Path(app.outdir).parent / "rerun-viewer-cache")
    target = Path(app.outdir) / VIEWER
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(source, target)
    logger.info(f"[rerun_viewer] {DISTRIBUTION} {installed_version()}'s web viewer in {target}")


def setup(app: Sphinx) -> dict[str, object]:
    """The ``rerun-viewer`` directive, its script, and the viewer's files after the build."""
    app.add_directive("rerun-viewer", RerunViewer)
    app.add_js_file(EMBED_SCRIPT, defer="defer")
    app.connect("env-purge-doc", _purge)
    app.connect("env-merge-info", _merge)
    app.connect("build-finished", _copy)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
