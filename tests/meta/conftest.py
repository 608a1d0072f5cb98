"""The notebooks executed in smoke mode once per test run, for every test that reads them.

Why: the notebook tests check each page's record and the browser test reads the book built from
the same pages; executing the notebooks twice would double the suite's longest part. Under
pytest-xdist the workers share the folder (the run's common temporary root) and a file lock per
notebook, so each notebook runs once whichever worker asks first.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock
from repo import ROOT  # tests/repo.py

_spec = importlib.util.spec_from_file_location("build_book", ROOT / "tools" / "build_book.py")
build_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_book)

NOTEBOOK_TIMEOUT_S = 300


@pytest.fixture(scope="session")
def smoke_notebook(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Path], Path]:
    """``run(source)``: the folder holding ``source``'s executed page (``<stem>.ipynb``), its
    figures, records and recordings, executed in smoke mode on the first call of the run. The
    kernels of every worker share one fresh sweep cache, so the Fig. 4 page reads the Fig. 3
    page's sweeps whichever worker ran it (the cache writes a temporary file, then renames)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the workers' common folder
    shared = root / "smoke-notebooks"
    shared.mkdir(exist_ok=True)
    cache = shared / "carrl-cache"
    cache.mkdir(exist_ok=True)

    def run(source: Path) -> Path:
        folder = shared / source.stem
        with FileLock(shared / f"{source.stem}.lock"):
            if not (folder / f"{source.stem}.ipynb").is_file():  # written last, on success only
                shutil.rmtree(folder, ignore_errors=True)
                with pytest.MonkeyPatch.context() as patch:
                    patch.setenv("CARRL_CACHE_DIR", str(cache))
                    build_book.execute(source, folder, mode="smoke", timeout_s=NOTEBOOK_TIMEOUT_S)
        return folder

    return run


@pytest.fixture(scope="session")
def smoke_book(smoke_notebook: Callable[[Path], Path],
               tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The book built (``jupyter-book build``, warnings as errors) from the smoke pages of every
    notebook: its staged sources, the HTML in ``_build/html``."""
    out = tmp_path_factory.mktemp("smoke-book")
    # Last page first: the notebook tests run the pages first to last, so a worker building the
    # book meets the other worker's pages (and waits on their locks) only once, in the middle.
    for source in reversed(build_book.notebook_sources()):
        shutil.copytree(smoke_notebook(source), out, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns(".*"))
    assert build_book.missing_pages(out) == []
    index = build_book.build_book(build_book.stage_book(out))
    assert index.is_file()
    return out / build_book.STAGED_BOOK
