"""Execute the notebooks with papermill, then build the Jupyter Book.

Why our own step instead of Jupyter Book's executor: the notebooks take a papermill ``mode``
parameter (``smoke`` seconds, ``quick`` minutes, ``full`` the paper's 5 x 100 episodes per point),
which Jupyter Book cannot pass. The notebooks live in git as jupytext percent-format ``.py`` files;
this script converts each to ``.ipynb``, executes it (cwd = the repository root, the venv's
``python3`` kernel) into ``book/_generated/``, and a failing notebook fails the build.

Usage::

    python tools/build_book.py [--mode quick|full|smoke] [--only 05_trajectories ...] [--no-book]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jupytext
import nbformat
import papermill

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
BOOK = ROOT / "book"
GENERATED = BOOK / "_generated"
MODES = ("smoke", "quick", "full")
KERNEL = "python3"

# Tool state stays out of $HOME (the Makefile exports the same; this covers direct calls and tests).
_CACHE = ROOT / ".cache"
QUIET_ENV = {
    "MPLBACKEND": "Agg",
    "MPLCONFIGDIR": str(_CACHE / "matplotlib"),
    "IPYTHONDIR": str(_CACHE / "ipython"),
    "JUPYTER_CONFIG_DIR": str(_CACHE / "jupyter" / "config"),
    "JUPYTER_DATA_DIR": str(_CACHE / "jupyter" / "data"),
    "JUPYTER_RUNTIME_DIR": str(_CACHE / "jupyter" / "runtime"),
    "SB3_LOGDIR": str(_CACHE / "sb3"),
    "PYDEVD_DISABLE_FILE_VALIDATION": "1",
    "TQDM_DISABLE": "1",
    # tqdm.auto (carrl.evaluate's progress bar) warns in kernels without ipywidgets; the bar is
    # off in notebooks anyway.
    "PYTHONWARNINGS": "ignore:IProgress not found",
}


def quiet_environment() -> None:
    """Point Jupyter/IPython/matplotlib state into ``.cache/`` (kernels inherit os.environ)."""
    for key, value in QUIET_ENV.items():
        os.environ.setdefault(key, value)
        if key.endswith("DIR") and key != "SB3_LOGDIR":
            Path(os.environ[key]).mkdir(parents=True, exist_ok=True)


def notebook_sources(names: list[str] | None = None) -> list[Path]:
    """The notebook sources ``notebooks/NN_*.py`` in order, or just the named ones."""
    sources = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py"))
    if names is None:
        return sources
    by_name = {path.stem: path for path in sources}
    unknown = [name for name in names if name not in by_name]
    if unknown:
        raise ValueError(f"unknown notebook(s) {unknown}; available: {sorted(by_name)}")
    return [by_name[name] for name in names]


def present(notebook: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Prepare an executed notebook for the book page (in place; returns it).

    Papermill adds an ``injected-parameters`` cell after the ``parameters`` cell; the page shows
    one cell instead, the defaults with the values actually used substituted (so a page built in
    full mode says ``mode = "full"``). Every other code cell gets the ``hide-input`` tag: the
    page reads as text and figures, the code one click away.
    """
    cells = notebook.cells
    injected = [c for c in cells if "injected-parameters" in c.metadata.get("tags", [])]
    defaults = [c for c in cells if "parameters" in c.metadata.get("tags", [])]
    if injected and defaults:
        values = {}
        for line in injected[0].source.splitlines():
            name, sep, value = line.partition(" = ")
            if sep and name.isidentifier():
                values[name] = value
        lines = []
        for line in defaults[0].source.splitlines():
            target, sep, rest = line.partition(" = ")
            name = target.partition(":")[0].strip()  # `name: type = value  # comment`
            if sep and name in values:
                comment = rest.partition("  #")[2]
                line = f"{target} = {values.pop(name)}" + (f"  #{comment}" if comment else "")
            lines.append(line)
        lines += [f"{name} = {value}" for name, value in values.items()]
        defaults[0].source = "\n".join(lines)
        cells.remove(injected[0])
    for cell in cells:
        tags = cell.metadata.setdefault("tags", [])
        if cell.cell_type == "code" and "parameters" not in tags and "hide-input" not in tags:
            tags.append("hide-input")
    return notebook


def execute(
    source: Path,
    out_dir: Path,
    mode: str,
    timeout_s: int | None = None,
    parameters: dict | None = None,
) -> Path:
    """Convert ``source`` (jupytext ``.py``) to ``.ipynb`` and execute it with papermill.

    Parameters injected: ``mode``, ``out_dir`` (where the notebook saves its figures and
    recordings) and any extra ``parameters`` (e.g. another ``model_name``). The executed
    notebook, prepared for the page by ``present``, is written atomically to
    ``out_dir/<stem>.ipynb``; a failing cell raises ``papermill.PapermillExecutionError`` and
    leaves the partial output at ``out_dir/<stem>.failed.ipynb`` for inspection.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    source = Path(source)
    if source.suffix != ".py" or not source.is_file():
        raise ValueError(f"expected an existing jupytext .py notebook, got {source}")
    quiet_environment()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    notebook = jupytext.read(source)
    notebook.metadata["kernelspec"] = {
        "name": KERNEL, "display_name": "Python 3", "language": "python"
    }
    final = out_dir / f"{source.stem}.ipynb"
    failed = out_dir / f"{source.stem}.failed.ipynb"
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".exec-") as tmp:
        converted = Path(tmp) / "input.ipynb"
        executed = Path(tmp) / "output.ipynb"
        nbformat.write(notebook, converted)
        try:
            papermill.execute_notebook(
                str(converted),
                str(executed),
                parameters={**(parameters or {}), "mode": mode, "out_dir": _shown(out_dir)},
                kernel_name=KERNEL,
                cwd=str(ROOT),
                progress_bar=False,
                execution_timeout=timeout_s,
            )
        except BaseException:
            if executed.exists():
                os.replace(executed, failed)
            raise
        nbformat.write(present(nbformat.read(executed, as_version=4)), executed)
        os.replace(executed, final)
    failed.unlink(missing_ok=True)
    return final


def _shown(path: Path) -> str:
    """``path`` relative to the repository root (the notebooks' cwd) when inside it."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def build_book() -> None:
    """Run ``jupyter-book build`` (warnings are errors) on ``book/``."""
    quiet_environment()
    jupyter_book = Path(sys.executable).with_name("jupyter-book")
    subprocess.run(
        [str(jupyter_book), "build", "--warningiserror", "--keep-going", str(BOOK)],
        check=True,
        cwd=ROOT,
    )


def main(argv: list[str] | None = None) -> int:
    """CLI: execute the notebooks in the given mode, then build the book."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="quick")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="execute only these notebooks")
    parser.add_argument("--no-book", action="store_true", help="skip jupyter-book build")
    args = parser.parse_args(argv)
    sources = notebook_sources(args.only)
    if args.only is None:  # a renamed or deleted notebook must not linger in the book
        current = {source.stem for source in sources}
        for stale in GENERATED.glob("*.ipynb"):
            if stale.name.split(".")[0] not in current:
                stale.unlink()
    for source in sources:
        start = time.perf_counter()
        print(f"[build_book] executing {source.name} (mode={args.mode}) ...", flush=True)
        execute(source, GENERATED, args.mode)
        print(f"[build_book] {source.stem}: {time.perf_counter() - start:.0f} s", flush=True)
    if not args.no_book:
        build_book()
    return 0


if __name__ == "__main__":
    sys.exit(main())
