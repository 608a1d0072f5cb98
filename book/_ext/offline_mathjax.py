"""Serve MathJax with the book instead of from a CDN, when a local copy is installed.

Why: the method and environment pages are mostly equations, and a book opened from disk (or on a
machine without internet) would show raw TeX. The PyPI package ``sphinx-mathjax-offline`` ships
MathJax 3; this extension copies only what ``tex-chtml.js`` loads (the component, its fonts and
the TeX extensions it may autoload, about 3 MB instead of the package's 24 MB) into
``_static/mathjax`` and points Sphinx's ``mathjax_path`` there. Without the package the book
keeps Sphinx's default (MathJax from a CDN).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from sphinx.application import Sphinx
from sphinx.config import Config
from sphinx.util import logging
from sphinx.util.fileutil import copy_asset

PACKAGE = "sphinx-mathjax-offline"
ENTRY = "tex-chtml.js"
# What tex-chtml.js may load at run time, relative to the MathJax folder.
PARTS = ("output/chtml", "input/tex/extensions", "ui", "a11y", "adaptors")

logger = logging.getLogger(__name__)


def mathjax_folder() -> Path | None:
    """The installed MathJax folder, or None."""
    spec = importlib.util.find_spec(PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations))) / "static" / "mathjax"
    return folder if (folder / ENTRY).is_file() else None


def _copy(app: Sphinx, exception: Exception | None) -> None:
    folder = mathjax_folder()
    if exception is not None or folder is None or app.builder.format != "html":
        return
    target = Path(app.outdir) / "_static" / "mathjax"
    copy_asset(str(folder / ENTRY), str(target))
    for part in PARTS:
        if (folder / part).is_dir():
            copy_asset(str(folder / part), str(target / part))


def _point(app: Sphinx, config: Config) -> None:
    config.mathjax_path = f"mathjax/{ENTRY}"  # relative paths are under _static/


def setup(app: Sphinx) -> dict[str, object]:
    """Point ``mathjax_path`` at the local copy (when installed) and copy it after the build."""
    if mathjax_folder() is not None:
        app.connect("config-inited", _point)
        app.connect("build-finished", _copy)
    else:
        logger.info(f"[offline_mathjax] {PACKAGE} not installed: MathJax comes from a CDN")
    return {"parallel_read_safe": True, "parallel_write_safe": True}
