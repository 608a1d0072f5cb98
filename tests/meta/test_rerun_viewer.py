"""The rerun viewer in the book (``book/_ext/rerun_viewer.py``) and ``make serve``'s server.

Why: the viewer's files come from the installed ``rerun`` binary at build time and are patched
to stay offline; a new rerun version could change what the patches expect, and a recording
written by another version would not load in the page. Both must stop the build with what to do.
The browser test (``test_book_browser.py``) checks the viewer as a reader meets it.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import io
import sys
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from repo import ROOT  # tests/repo.py
from sphinx.application import Sphinx
from sphinx.util.docutils import docutils_namespace

from carrl.domains.collision_avoidance.recording import record_episode

sys.path.insert(0, str(ROOT / "book" / "_ext"))
import rerun_viewer  # noqa: E402  (book/_ext is not a package)

_spec = importlib.util.spec_from_file_location("serve_book", ROOT / "tools" / "serve_book.py")
serve_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(serve_book)

VERSION = importlib.metadata.version("rerun-sdk")


def _recording(path: Path) -> Path:
    steps = 3
    positions = np.zeros((steps + 1, 2, 2))
    positions[:, 0, 0] = np.linspace(-2.0, 0.0, steps + 1)
    positions[:, 1, 0] = 2.0
    return record_episode(path, positions=positions, goals=np.array([[2.0, 0.0], [-2.0, 0.0]]),
                          radii=np.array([0.5, 0.5]), observed_other=positions[:steps, 1],
                          actions=np.array([5, 0, 10]), q_values=np.zeros((steps, 11)))


@pytest.fixture(scope="module")
def viewer_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The viewer's files fetched once for this module (from the real rerun binary)."""
    return rerun_viewer.viewer_folder(tmp_path_factory.mktemp("viewer-cache"))


def test_the_viewer_is_copied_offline_and_of_the_installed_version(viewer_cache: Path) -> None:
    assert viewer_cache.name == f"rerun-viewer-{VERSION}"
    assert (viewer_cache / "VERSION").read_text().strip() == VERSION
    assert (viewer_cache / "re_viewer_bg.wasm").read_bytes()[:4] == b"\0asm"
    index = (viewer_cache / "index.html").read_text()
    assert "fonts.googleapis" not in index and "fonts.gstatic" not in index
    assert "carrl's offline copy" in index and "check_for_updates_on_startup: false" in index
    assert "carrl_viewer_events" in index
    assert (viewer_cache / "re_viewer.js").stat().st_size > 0


def test_a_changed_viewer_page_stops_the_build_with_what_to_update() -> None:
    with pytest.raises(RuntimeError, match="update book/_ext/rerun_viewer.py"):
        rerun_viewer.patch_index("<html><script src=\"re_viewer.js\"></script></html>")


def test_the_recording_header_names_the_version_that_wrote_it(tmp_path: Path) -> None:
    assert rerun_viewer.rrd_version(_recording(tmp_path / "a.rrd")) == VERSION
    (tmp_path / "b.rrd").write_bytes(b"not a recording")
    with pytest.raises(ValueError, match="not a rerun recording"):
        rerun_viewer.rrd_version(tmp_path / "b.rrd")


def _build(source: Path, viewer_cache: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, str]:
    """A one-page Sphinx project in ``source`` built to HTML; (html folder, warnings)."""
    extensions = str(ROOT / "book" / "_ext")
    (source / "conf.py").write_text(f"import sys\nsys.path.insert(0, {extensions!r})\n"
                                    "extensions = ['rerun_viewer']\n")
    monkeypatch.setattr(rerun_viewer, "viewer_folder", lambda cache: viewer_cache)
    warnings = io.StringIO()
    with docutils_namespace():  # each app registers its nodes afresh (as sphinx.testing does)
        app = Sphinx(str(source), str(source), str(source / "_build" / "html"),
                     str(source / "_build" / "doctrees"), "html", status=None, warning=warnings,
                     freshenv=True)
        app.build()
    return source / "_build" / "html", warnings.getvalue()


def test_the_directive_embeds_the_viewer_with_downloads_and_the_pip_line(
    tmp_path: Path, viewer_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in ("ep_eps_1.rrd", "ep_eps_0.1.rrd", "ep_eps_0.rrd"):
        _recording(tmp_path / "sub" / "recordings" / name)
    (tmp_path / "index.rst").write_text("Title\n=====\n\n.. toctree::\n\n   sub/page\n")
    (tmp_path / "sub" / "page.rst").write_text(
        "Page\n====\n\n.. rerun-viewer:: recordings/ep_eps_*.rrd\n   :height: 400\n")
    html_dir, warnings = _build(tmp_path, viewer_cache, monkeypatch)
    assert warnings == ""
    page = (html_dir / "sub" / "page.html").read_text()
    assert 'data-viewer="../_static/rerun-viewer/index.html"' in page
    assert "height: 400px" in page and f"pip install rerun-sdk=={VERSION}" in page
    assert "make serve" in page and "rerun analytics disable" in page
    names = [line.split(">")[-1] for line in page.split("</option>")[:-1]]
    assert names == ["ep_eps_0.rrd", "ep_eps_0.1.rrd", "ep_eps_1.rrd"]  # numbers in order
    assert len(list((html_dir / "_downloads").glob("*/ep_eps_*.rrd"))) == 3
    assert (html_dir / "_static" / "rerun-viewer" / "re_viewer_bg.wasm").is_file()
    assert (html_dir / "_static" / rerun_viewer.EMBED_SCRIPT).is_file()
    assert rerun_viewer.EMBED_SCRIPT in page


def test_a_book_without_recordings_gets_no_viewer(
    tmp_path: Path, viewer_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "index.rst").write_text("Title\n=====\n\nNo recording here.\n")
    html_dir, warnings = _build(tmp_path, viewer_cache, monkeypatch)
    assert warnings == "" and (html_dir / "index.html").is_file()
    assert not (html_dir / rerun_viewer.VIEWER).exists()


def test_a_recording_of_another_rerun_version_stops_the_build(
    tmp_path: Path, viewer_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    recording = _recording(tmp_path / "old.rrd")
    data = bytearray(recording.read_bytes())
    data[5] -= 1  # the minor version in the header: an older rerun wrote it
    recording.write_bytes(bytes(data))
    (tmp_path / "index.rst").write_text("Title\n=====\n\n.. rerun-viewer:: old.rrd\n\n"
                                        ".. rerun-viewer:: missing_*.rrd\n")
    _, warnings = _build(tmp_path, viewer_cache, monkeypatch)
    assert f"old.rrd was written by rerun 0.{data[5]}.0, the book's viewer is rerun-sdk " \
           f"{VERSION}" in warnings
    assert "no recording matches 'missing_*.rrd'" in warnings


def test_the_server_serves_wasm_as_wasm_and_refuses_a_folder_without_a_book(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(FileNotFoundError, match="run make book first"):
        serve_book.make_server(tmp_path)
    assert serve_book.main(["--dir", str(tmp_path), "--port", "0"]) == 2
    assert "run make book first" in capsys.readouterr().err
    (tmp_path / "index.html").write_text("<h1>book</h1>")
    (tmp_path / "v.wasm").write_bytes(b"\0asm\1\0\0\0")
    server = serve_book.make_server(tmp_path, 0, quiet=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}/"
        direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with direct.open(base + "v.wasm", timeout=10) as response:
            assert response.headers["Content-Type"] == "application/wasm"
        with direct.open(base, timeout=10) as response:
            assert b"book" in response.read()
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
    with pytest.raises(ValueError, match="port must be"):
        serve_book.make_server(tmp_path, 70000)
