"""Keep Sphinx from numbering the book's figures.

Why: captions cite the paper's figure numbers ("the paper's Fig. 2, redrawn"), and a "Fig. 1"
of our own in front of them reads as a contradiction. ``numfig: false`` in ``_config.yml`` is
not enough: ``sphinx_jupyterbook_latex`` (loaded by Jupyter Book) sets ``numfig = True`` when the
configuration is read, for every builder, so this resets it after that.
"""

from __future__ import annotations

from sphinx.application import Sphinx
from sphinx.config import Config


def _no_numfig(app: Sphinx, config: Config) -> None:
    config.numfig = False


def setup(app: Sphinx) -> dict[str, object]:
    """Reset ``numfig`` after the other extensions' ``config-inited`` handlers (priority 500)."""
    app.connect("config-inited", _no_numfig, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
