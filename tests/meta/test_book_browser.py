"""The built book, read as a reader reads it: served over HTTP and opened in headless Chromium.

Why: a book that builds can still show a broken page: a figure that is missing or not an image,
a stylesheet or script that fails to load (or is fetched from the network, which CI and many
readers do not have), a traceback published as output, a link to a page that was renamed. Only a
real browser sees what the reader sees. The book is built from the smoke pages the notebook
tests check (``smoke_book`` in ``tests/meta/conftest.py``: each notebook runs once). Chromium is
Debian's (``apt-get install chromium``), driven by Playwright's sync API; without it the tests
fail with that instruction, unless ``CARRL_SKIP_BROWSER=1`` asks for a skip.

Beyond loading, a page must read as finished: its maths typeset (no ``$$`` or ``\\(`` left), no
warning, traceback or ``PosixPath(...)`` printed into it, no ``nan`` or cut-off text (``…``,
pandas' ``...``) in a table cell. The rerun viewer in the trajectories page must start and
open the recording it is given (WebGL2 in headless Chromium comes from SwiftShader, Chromium's
CPU renderer). A full-page screenshot of every page goes to ``_build/screenshots/`` beside the
HTML.
"""

from __future__ import annotations

import fnmatch
import html
import importlib.metadata
import importlib.util
import json
import os
import re
import shutil
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import unquote, urldefrag, urlsplit

import pytest
import yaml
from playwright.sync_api import Browser, sync_playwright
from playwright.sync_api import Error as PlaywrightError
from repo import ROOT  # tests/repo.py


def _tool(name: str) -> object:
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build_book = _tool("build_book")
serve_book = _tool("serve_book")

CHROMIUM_NAMES = ("chromium", "chromium-browser")
SKIP_VARIABLE = "CARRL_SKIP_BROWSER"
ERROR_OUTPUTS = ".output.traceback, .output.error, div.traceback"
"""How myst-nb (Jupyter Book 1.x) marks an error cell's output (``output traceback``), plus the
class names other notebook renderers use."""
PAGE_TIMEOUT_MS = 30_000
VIEWPORT = {"width": 1400, "height": 900}  # a reader's wide window
SCREENSHOTS = "screenshots"  # beside the HTML folder, in _build
SCREENSHOT_SUFFIX = ".png"  # lossless text; ".jpg" encodes a tall page faster
IMAGE_MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8\xff"}
LEFTOVERS = re.compile(r"\w*Warning\b|\bWARNING\b|Traceback|PosixPath\(")
RAW_MATHS = re.compile(r"\$\$|\\\(|\\\[")
# A missing value; text cut off by pandas ("...") or by hand ("…"), not a quote's elision "[…]".
BAD_CELL = re.compile(r"^(?:nan|NaN|<NA>)$|(?<!\[)(?:…|\.\.\.)$")
VIEWER_PAGE = "_generated/05_trajectories.html"
VIEWER_TIMEOUT_S = 90.0  # the 43 MB viewer compiled and started on a busy 2-core machine
# The text the reader sees: visible, outside code (code may hold "$$" or "Warning" on purpose).
PROSE_JS = """root => {
  const parts = [];
  const walk = document.createTreeWalker(root, NodeFilter.SHOW_TEXT);
  for (let node = walk.nextNode(); node; node = walk.nextNode()) {
    const parent = node.parentElement;
    if (!parent || parent.closest("pre, code, script, style, mjx-container, .MathJax")) continue;
    if (parent.checkVisibility && !parent.checkVisibility()) continue;
    parts.push(node.textContent);
  }
  return parts.join(" ");
}"""


def chromium_path() -> str:
    """The system Chromium; a clear failure (or an explicit skip) when there is none."""
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    message = ("the browser test needs Debian's Chromium: apt-get install chromium "
               f"(or set {SKIP_VARIABLE}=1 to skip it)")
    if os.environ.get(SKIP_VARIABLE) == "1":
        pytest.skip(f"{SKIP_VARIABLE}=1: {message}")
    pytest.fail(message, pytrace=False)


@contextmanager
def serve(folder: Path) -> Iterator[str]:
    """``folder`` over HTTP on 127.0.0.1 (a free port) in a thread, by ``make serve``'s server;
    yields the base URL."""
    server = serve_book.make_server(folder, 0, quiet=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def _entries(node: object) -> Iterator[dict]:
    if isinstance(node, dict):
        if "file" in node or "glob" in node:
            yield node
        for key in ("parts", "chapters", "sections"):
            for child in node.get(key, []):
                yield from _entries(child)


def toc_pages(toc: Path, html_dir: Path) -> list[str]:
    """The HTML pages the book's ``_toc.yml`` lists (its root first), relative to ``html_dir``;
    a listed file without its page is reported as a page that cannot load."""
    spec = yaml.safe_load(toc.read_text())
    built = sorted(str(p.relative_to(html_dir).with_suffix("")) for p in html_dir.rglob("*.html"))
    pages = [spec["root"]]
    for entry in _entries(spec):
        if "file" in entry:
            pages.append(entry["file"])
        else:
            matched = fnmatch.filter(built, entry["glob"])
            assert matched, f"the toc's glob {entry['glob']} matches no page"
            pages.extend(matched)
    return [f"{page}.html" for page in pages]


def source_title(page: str, staged: Path) -> str:
    """The first heading of a page's source: a notebook's ``# # Title``, a Markdown ``# Title``."""
    stem = Path(page).with_suffix("")
    if stem.parts[0] == "_generated":
        source = build_book.NOTEBOOKS / f"{stem.name}.py"
        pattern = r"^# # (.+)$"
    else:
        source = staged / f"{stem}.md"
        pattern = r"^# (.+)$"
    found = re.search(pattern, source.read_text(), re.M)
    assert found, f"{source} has no title heading"
    return _plain(found.group(1))


_TYPOGRAPHIC = str.maketrans({"\u2019": "'", "\u2018": "'", "\u201c": '"', "\u201d": '"',
                              "#": None, "\u00b6": None})


def _plain(text: str) -> str:
    """Heading text as compared: no Markdown emphasis or code marks, straight quotes (Sphinx
    curls them), no permalink sign, single spaces."""
    return " ".join(re.sub(r"[*_`]", "", html.unescape(text)).translate(_TYPOGRAPHIC).split())


def _fragments(file: Path) -> set[str]:
    return set(re.findall(r'\bid="([^"]+)"', file.read_text(errors="replace")))


def _new_tab(browser: Browser, base: str, problems: list[str]) -> tuple[object, object]:
    """A fresh context and tab whose console errors, failed requests, HTTP errors and requests
    off the machine (refused, never sent) are appended to ``problems``."""
    favicon = base + "favicon.ico"  # Chromium's own probe; the book declares no icon
    context = browser.new_context(viewport=VIEWPORT)
    # Reported below, never fetched: a firewalled CI machine would wait for it until timeout.
    context.route(lambda url: not url.startswith((base, "data:", "blob:")),
                  lambda route: route.abort())
    tab = context.new_page()
    tab.on("console", lambda m: m.type == "error" and m.location.get("url") != favicon
           and problems.append(f"console error: {m.text} ({m.location.get('url')})"))
    tab.on("pageerror", lambda e: problems.append(f"script error: {e}"))
    tab.on("requestfailed", lambda r: problems.append(f"request failed: {r.url} ({r.failure})"))
    tab.on("response", lambda r: r.status >= 400 and problems.append(
        f"HTTP {r.status}: {r.url}"))
    tab.on("request", lambda r: not r.url.startswith((base, "data:", "blob:")) and problems.append(
        f"leaves the machine: {r.url}"))
    return context, tab


def unfinished_text(tab: object) -> list[str]:
    """What a finished page must not show: maths left as TeX (in the prose, after MathJax ran),
    warnings, tracebacks or ``PosixPath(...)`` anywhere in the visible text, ``nan`` or ``…``
    in a table cell."""
    tab.evaluate("() => window.MathJax && MathJax.startup && MathJax.startup.promise")
    problems = []
    prose = tab.eval_on_selector("main", PROSE_JS)
    problems += [f"raw maths: {prose[max(0, m.start() - 40):m.end() + 40]!r}"
                 for m in RAW_MATHS.finditer(prose)]
    visible = tab.inner_text("body")
    problems += [f"printed leftover: {visible[max(0, m.start() - 60):m.end() + 60]!r}"
                 for m in LEFTOVERS.finditer(visible)]
    cells = tab.eval_on_selector_all("main td, main th",
                                     f"els => els.map(c => ({PROSE_JS})(c).trim())")
    problems += [f"table cell {cell!r}" for cell in cells if BAD_CELL.search(cell)]
    return problems


def check_page(browser: Browser, base: str, page: str, html_dir: Path, title: str,
               screenshot: Path | None = None) -> list[str]:
    """Everything wrong with one page as Chromium loads it (an empty list: nothing); with
    ``screenshot``, a full-page screenshot goes there."""
    problems: list[str] = []
    context, tab = _new_tab(browser, base, problems)
    try:
        response = tab.goto(base + page, wait_until="load", timeout=PAGE_TIMEOUT_MS)
        if response is None or response.status != 200:
            problems.append(f"status {response and response.status}, not 200")
            return list(problems)
        heading = _plain(tab.inner_text("main h1, article h1", timeout=PAGE_TIMEOUT_MS))
        if heading != title:
            problems.append(f"heading {heading!r}, not the source's {title!r}")
        if not _plain(tab.title()).startswith(title):
            problems.append(f"title {tab.title()!r} does not start with {title!r}")
        broken = tab.eval_on_selector_all(
            "img", "els => els.filter(i => !i.complete || i.naturalWidth === 0)"
                   ".map(i => i.getAttribute('src'))")
        problems += [f"broken image: {src}" for src in broken]
        if page.startswith("_generated/") and not tab.locator("img").count():
            problems.append("a notebook page without a figure")
        problems += [f"error output: {text[:200]!r}"
                     for text in tab.eval_on_selector_all(ERROR_OUTPUTS,
                                                          "els => els.map(e => e.innerText)")]
        problems += unfinished_text(tab)
        links = tab.eval_on_selector_all("a[href]", "els => els.map(a => a.href)")
        problems += _dead_links(links, base, html_dir)
        found = list(problems)  # what a viewer started by the screenshot does is not this check's
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            tab.screenshot(path=str(screenshot), full_page=True, timeout=PAGE_TIMEOUT_MS,
                           **_image_options(screenshot))
    finally:
        context.close()
    return found


def _dead_links(links: list[str], base: str, html_dir: Path) -> list[str]:
    """The links into the book whose file, or whose ``#anchor`` in that file, does not exist."""
    dead = []
    for link in sorted(set(links)):
        if not link.startswith(base):
            continue
        address, fragment = urldefrag(link)
        path = unquote(urlsplit(address).path).lstrip("/")
        target = html_dir / path
        if target.is_dir():
            target = target / "index.html"
        if not target.is_file():
            dead.append(f"dead link: {link}")
        elif fragment and target.suffix == ".html" and unquote(fragment) not in _fragments(target):
            dead.append(f"dead anchor: {link}")
    return dead


def screenshot_path(html_dir: Path, page: str) -> Path:
    """Where the screenshot of ``page`` goes: ``_build/screenshots/<page, / as _>.png``."""
    name = Path(page).with_suffix("").as_posix().replace("/", "_")
    return html_dir.parent / SCREENSHOTS / f"{name}{SCREENSHOT_SUFFIX}"


def _image_options(path: Path) -> dict[str, object]:
    return {"type": "jpeg", "quality": 85} if path.suffix == ".jpg" else {"type": "png"}


def check_book(browser: Browser, html_dir: Path, staged: Path, screenshots: bool = False,
               only: Sequence[str] | None = None) -> dict[str, list[str]]:
    """Every toc page of the book in ``html_dir`` (built from ``staged``) checked in Chromium:
    the problems per page, only pages with problems listed; ``screenshots``: one per page
    (``screenshot_path``); ``only``: these toc pages alone."""
    pages = toc_pages(staged / "_toc.yml", html_dir)
    if only is not None:
        assert set(only) <= set(pages), sorted(set(only) - set(pages))
        pages = [p for p in pages if p in only]
    found = {}
    with serve(html_dir) as base:
        for page in pages:
            if not (html_dir / page).is_file():
                found[page] = ["listed in the toc but not built"]
                continue
            shot = screenshot_path(html_dir, page) if screenshots else None
            problems = check_page(browser, base, page, html_dir, source_title(page, staged),
                                  shot)
            if problems:
                found[page] = problems
    return found


def _viewer_state(frame: object) -> dict | None:
    try:
        return frame.evaluate("""() => ({
          events: (window.carrl_viewer_events || []).map(e => String(e)),
          canvas: !!document.querySelector("#the_canvas_id.visible"),
          message: (document.getElementById("center_text") || {}).innerText || "",
        })""")
    except PlaywrightError:  # the frame is still navigating
        return None


def check_viewer(browser: Browser, base: str, page: str, choose: str | None = None,
                 screenshot: Path | None = None) -> tuple[list[str], list[dict]]:
    """The first rerun viewer of ``page`` started in Chromium, on the recording named ``choose``
    (picked in its list; None: the first): the problems seen (as ``check_page``'s, plus the
    viewer's own error text and a start that never comes) and the events the viewer reported."""
    problems: list[str] = []
    context, tab = _new_tab(browser, base, problems)
    events: list[dict] = []
    try:
        tab.goto(base + page, wait_until="load", timeout=PAGE_TIMEOUT_MS)
        box = tab.locator(".carrl-rerun").first
        if choose is not None:
            box.locator("select").select_option(label=choose)
        frame_element = box.locator("iframe")
        frame_element.scroll_into_view_if_needed(timeout=PAGE_TIMEOUT_MS)
        handle = frame_element.element_handle(timeout=PAGE_TIMEOUT_MS)
        deadline = time.monotonic() + VIEWER_TIMEOUT_S
        state = None
        while time.monotonic() < deadline:
            frame = handle.content_frame()
            state = _viewer_state(frame) if frame and "rerun-viewer" in frame.url else None
            if state:
                events = [json.loads(e) for e in state["events"]]
                opened = any(e.get("type") == "recording_open" for e in events)
                said = state["message"].lower()
                if state["canvas"] and (opened or problems) or "error" in said or "crash" in said:
                    break
            time.sleep(0.5)
        if state and state["message"].strip():
            problems.append(f"the viewer says: {' '.join(state['message'].split())[:300]}")
        if not any(e.get("type") == "recording_open" for e in events):
            problems.append(f"the viewer opened no recording within {VIEWER_TIMEOUT_S:g} s")
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            box.screenshot(path=str(screenshot), timeout=PAGE_TIMEOUT_MS,
                           **_image_options(screenshot))
        found = list(problems)
    finally:
        context.close()
    return found, events


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    executable = chromium_path()
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=executable,
                                              args=["--headless=new", "--no-sandbox"])
        yield launched
        launched.close()


@pytest.mark.notebook
def test_every_page_of_the_book_loads_whole_in_chromium(browser: Browser,
                                                        smoke_book: Path) -> None:
    html_dir = smoke_book / "_build" / "html"
    pages = toc_pages(smoke_book / "_toc.yml", html_dir)
    notebooks = [p for p in pages if p.startswith("_generated/")]
    assert len(notebooks) == len(build_book.notebook_sources()), pages
    assert check_book(browser, html_dir, smoke_book, screenshots=True) == {}
    for page in pages:
        shot = screenshot_path(html_dir, page)
        magic = IMAGE_MAGIC[SCREENSHOT_SUFFIX]
        assert shot.is_file() and shot.read_bytes()[:len(magic)] == magic, shot


def html_copy(book: Path, tmp_path: Path) -> Path:
    """A copy of ``book``'s HTML build to break on purpose (the shared smoke book stays intact)."""
    html_dir = tmp_path / "html"
    shutil.copytree(book / "_build" / "html", html_dir)
    return html_dir


@pytest.mark.notebook
def test_the_check_finds_a_missing_image_a_dead_link_an_error_and_a_download(
    browser: Browser, smoke_book: Path, tmp_path: Path
) -> None:
    html_dir = html_copy(smoke_book, tmp_path)
    page = html_dir / "_generated" / f"{build_book.notebook_sources()[0].stem}.html"
    text = page.read_text()
    image = re.search(r'<img[^>]+src="([^"]+\.png)"', text).group(1)
    (page.parent / image).resolve().unlink()
    marker = '<div class="cell_output docutils container">'
    assert marker in text, "the page has no cell output to put an error beside"
    text = text.replace(marker, marker + '<div class="output traceback highlight-ipythontb">'
                        "<pre>ZeroDivisionError: on purpose</pre></div>", 1)
    text = text.replace("</article>", '<a href="renamed.html">gone</a><p>the sum $$x+y$$ and '
                        r"\(z\)</p><p>UserWarning: on purpose</p><p>PosixPath('a/b.json')</p>"
                        "<table><tr><td>nan</td><td>reached_g…</td><td>rewa...</td><td>0.5</td>"
                        "<td>“ORCA […]”</td></tr></table>"
                        "</article>", 1)
    page.write_text(text.replace("</head>", '<script src="https://unpkg.com/x/x.js"></script>'
                                 "</head>", 1))
    broken = page.relative_to(html_dir).as_posix()
    intact = f"_generated/{build_book.notebook_sources()[1].stem}.html"  # stays unflagged
    found = check_book(browser, html_dir, smoke_book, only=[broken, intact])
    assert list(found) == [broken], found
    problems = "\n".join(found[broken])
    assert f"broken image: {image}" in problems
    assert "dead link: " in problems and "renamed.html" in problems
    assert "ZeroDivisionError: on purpose" in problems
    assert "HTTP 404: " in problems  # the image's request, seen by the browser
    assert "leaves the machine: https://unpkg.com/x/x.js" in problems
    assert "raw maths: " in problems and "$$x+y$$" in problems and r"\\(z\\)" in problems
    assert "printed leftover: " in problems and "UserWarning: on purpose" in problems
    assert "PosixPath('a/b.json')" in problems
    assert "table cell 'nan'" in problems and "table cell 'reached_g…'" in problems
    assert "table cell 'rewa...'" in problems
    # a number and a quote's [...] elision are not cut-off cells (the raw-maths snippet may
    # show the planted row's text: only table-cell problems are asserted on)
    assert "table cell '0.5'" not in problems and "table cell '“ORCA" not in problems


@pytest.mark.notebook
def test_the_rerun_viewer_in_the_page_opens_its_recording(browser: Browser,
                                                           smoke_book: Path) -> None:
    html_dir = smoke_book / "_build" / "html"
    version = importlib.metadata.version("rerun-sdk")
    assert (html_dir / "_static" / "rerun-viewer" / "VERSION").read_text().strip() == version
    with serve(html_dir) as base:
        problems, events = check_viewer(browser, base, VIEWER_PAGE, choose="fig5_carrl.rrd",
                                        screenshot=html_dir.parent / SCREENSHOTS /
                                        f"05_trajectories-viewer{SCREENSHOT_SUFFIX}")
    assert problems == []
    opened = [e for e in events if e["type"] == "recording_open"]
    assert [(e["recording_id"], e["version"]) for e in opened] == [("fig5_carrl", version)]
    # Opened from disk, the page says how to serve it instead of showing a broken frame.
    context = browser.new_context()
    try:
        tab = context.new_page()
        tab.goto((html_dir / VIEWER_PAGE).as_uri(), wait_until="load")
        note = tab.locator(".carrl-rerun .carrl-rerun-offline").first
        assert note.is_visible() and "make serve" in note.inner_text()
        assert tab.locator(".carrl-rerun iframe").count() == 0
        assert f"pip install rerun-sdk=={version}" in tab.inner_text(".carrl-rerun")
    finally:
        context.close()


@pytest.mark.notebook
def test_the_viewer_check_finds_a_viewer_that_cannot_start(
    browser: Browser, smoke_book: Path, tmp_path: Path
) -> None:
    html_dir = html_copy(smoke_book, tmp_path)
    (html_dir / "_static" / "rerun-viewer" / "re_viewer_bg.wasm").unlink()
    with serve(html_dir) as base:
        problems, events = check_viewer(browser, base, VIEWER_PAGE)
    assert events == []
    text = "\n".join(problems)
    assert "HTTP 404: " in text and "re_viewer_bg.wasm" in text
    assert "the viewer says: " in text and "the viewer opened no recording" in text


def test_a_missing_chromium_fails_with_the_install_command(
    monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv(SKIP_VARIABLE, raising=False)
    with pytest.raises(pytest.fail.Exception, match="apt-get install chromium"):
        chromium_path()
    monkeypatch.setenv(SKIP_VARIABLE, "1")
    with pytest.raises(pytest.skip.Exception, match="apt-get install chromium"):
        chromium_path()
