"""Every notebook runs end to end in smoke mode (papermill, the venv's python3 kernel).

Why: the book is the artefact's face; a notebook that breaks when the package changes must fail
``make test``, not the next ``make book``. Smoke mode keeps each run to seconds.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("build_book", ROOT / "tools" / "build_book.py")
build_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_book)

SOURCES = build_book.notebook_sources()


def test_every_notebook_is_found() -> None:
    assert len(SOURCES) == 9, [path.name for path in SOURCES]


@pytest.mark.notebook
@pytest.mark.parametrize("source", SOURCES, ids=[path.stem for path in SOURCES])
def test_notebook_runs_in_smoke_mode(source: Path, tmp_path: Path) -> None:
    executed = build_book.execute(source, tmp_path, mode="smoke", timeout_s=300)
    notebook = nbformat.read(executed, as_version=4)
    errors = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.get("output_type") == "error"
    ]
    assert not errors
    # Every notebook shows at least one figure, and saves it as PNG for the book.
    images = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if "image/png" in output.get("data", {})
    ]
    assert images, f"{source.name} displayed no figure"
    assert list((tmp_path / "figures").glob("*.png")), f"{source.name} saved no PNG"


def test_present_folds_the_injected_parameters_and_hides_code() -> None:
    notebook = nbformat.v4.new_notebook()
    notebook.cells = [
        nbformat.v4.new_markdown_cell("# Title"),
        nbformat.v4.new_code_cell('mode = "quick"\neps = 0.1  # m\nseed = 0',
                                  metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell('# Parameters\nmode = "full"\neps = 0.2\nout_dir = "x"\n',
                                  metadata={"tags": ["injected-parameters"]}),
        nbformat.v4.new_code_cell("print(mode)"),
    ]
    shown = build_book.present(notebook)
    assert len(shown.cells) == 3
    assert shown.cells[1].source.splitlines() == [
        'mode = "full"', "eps = 0.2  # m", "seed = 0", 'out_dir = "x"'
    ]
    assert shown.cells[1].metadata["tags"] == ["parameters"]
    assert shown.cells[2].metadata["tags"] == ["hide-input"]
    assert shown.cells[0].metadata["tags"] == []


def test_unknown_mode_and_notebook_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode must be one of"):
        build_book.execute(SOURCES[0], tmp_path, mode="fast")
    with pytest.raises(ValueError, match="unknown notebook"):
        build_book.notebook_sources(["99_nothing"])
