"""Execute the notebooks with papermill, then build the Jupyter Book.

Why our own step instead of Jupyter Book's executor: the notebooks take papermill parameters (a
``mode``: ``smoke`` seconds, ``quick`` minutes, ``full`` the paper's 5 x 100 episodes per point;
and the experiment's own, such as ``eps`` or ``sigma``), which Jupyter Book cannot pass. The
notebooks live in git as jupytext percent-format ``.py`` files; this script converts each to
``.ipynb``, checks the parameters given against the notebook's ``parameters`` cell, executes it
(cwd = the repository root, the venv's ``python3`` kernel) into the output folder and builds the
HTML book from it.

The book's own pages (``book/_generated``) are always those of the notebooks' default
parameters, in one mode: other parameters, or an ``--only`` run in another mode than the other
pages, must go to ``--out DIR``, where an HTML book of the pages run is built too (the others are
placeholders saying so).

A failing notebook fails the build (exit status 1): its partial output goes to
``build/failed-notebooks/`` (outside the book, so it can never be published as a chapter), and the
page and files it had produced before are removed, so no stale result stays beside the error.

Usage::

    python tools/build_book.py [--mode full|quick|smoke] [-p NAME VALUE ...] [--only NAME ...]
                               [--out DIR] [--no-book]

e.g. ``python tools/build_book.py -p sigma 0.3 --only 05_trajectories --out /tmp/mine``.
"""

from __future__ import annotations

import argparse
import ast
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jupytext
import nbformat
import papermill
from traitlets.config import Config

from carrl.io import atomic_write, atomic_write_text
from carrl.paper.headlines import write_headlines

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
BOOK = ROOT / "book"
GENERATED = BOOK / "_generated"
FAILED = ROOT / "build" / "failed-notebooks"
MODES = ("smoke", "quick", "full")
DEFAULT_MODE = "full"  # the notebooks' own default: the paper's protocol
KERNEL = "python3"
# Parameters the script sets itself, and the option that sets each.
RESERVED = {"mode": "--mode", "out_dir": "--out"}
# Per notebook, the files its last successful run wrote into the output folder (one relative path
# a line), so a failed or changed run can remove what is no longer true.
MANIFESTS = ".outputs"
STAGED_BOOK = "_book"  # the book's copy inside an output folder other than book/_generated
# Beside it, links to what the book's pages include from outside book/: the package (the method
# page shows its code) and CITATION.cff (shown on the intro page).
OUTSIDE_BOOK = ("carrl", "CITATION.cff")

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
    # tqdm.auto (carrl.experiments.sweep's progress bar) warns in kernels without ipywidgets; the
    # bar is off in notebooks anyway.
    "PYTHONWARNINGS": "ignore:IProgress not found",
}

# Python types a parameter annotation may name, for checking ``-p`` values before execution.
_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,), "int": (int,), "float": (int, float), "bool": (bool,),
    "list": (list,), "tuple": (tuple,), "dict": (dict,),
}


class NotebookFailed(RuntimeError):
    """A notebook raised while executing; ``failed`` is its partial output (or None)."""

    def __init__(self, source: Path, failed: Path | None, cause: BaseException) -> None:
        where = f"; partial output in {failed}" if failed else ""
        super().__init__(f"{source.name} failed: {type(cause).__name__}{where}")
        self.source, self.failed = source, failed


def kernel_config(socket_dir: Path) -> Config:
    """The kernel talks to papermill over local IPC sockets in ``socket_dir``, not TCP on
    localhost: ipykernel warns on every start that TCP is unencrypted ("[IPKernelApp] WARNING |
    Kernel is running over TCP without encryption"), and IPC is the remedy it names. A fresh
    short folder per run: socket paths must stay under ~100 characters, and parallel runs (the
    test suite's workers) must not share them.

    :param socket_dir: an empty folder for this kernel's sockets.
    """
    return Config({"KernelManager": {"transport": "ipc", "ip": str(socket_dir / "kernel")}})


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


def output_dir(out: str | os.PathLike[str] | None) -> Path:
    """The output folder: ``out`` resolved against the repository root (never the cwd)."""
    path = Path(GENERATED if out is None else out).expanduser()
    return (path if path.is_absolute() else ROOT / path).resolve()


def read_source(source: Path) -> nbformat.NotebookNode:
    """The jupytext notebook ``source`` as an ``.ipynb`` node with the venv's kernel."""
    source = Path(source)
    if source.suffix != ".py" or not source.is_file():
        raise ValueError(f"expected an existing jupytext .py notebook, got {source}")
    notebook = jupytext.read(source)
    notebook.metadata["kernelspec"] = {
        "name": KERNEL, "display_name": "Python 3", "language": "python"
    }
    return notebook


def declared_parameters(source: Path) -> dict[str, dict[str, str]]:
    """The parameters of ``source``'s ``parameters`` cell, as ``papermill.inspect_notebook``
    reads them: name -> ``{"inferred_type_name", "default", "help"}``."""
    with tempfile.TemporaryDirectory(prefix="carrl-inspect-") as tmp:
        path = Path(tmp) / f"{Path(source).stem}.ipynb"
        nbformat.write(read_source(source), path)
        return dict(papermill.inspect_notebook(str(path)))


def parse_value(text: str) -> object:
    """A ``-p`` value: a Python literal (``0.1``, ``[0, 0.1]``, ``"orca"``, ``True``), or else
    the text itself as a string (so ``-p opponent orca`` needs no quotes)."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _conforms(value: object, type_name: str) -> bool:
    """Whether ``value`` fits the annotation ``type_name``; papermill calls a parameter without
    annotation ``"None"``, and that (like any annotation not in ``_TYPES``) accepts all."""
    type_name = type_name.strip()
    if "|" in type_name:
        return any(value is None if part.strip() == "None" else _conforms(value, part)
                   for part in type_name.split("|"))
    base, _, inner = type_name.partition("[")
    allowed = _TYPES.get(base.strip())
    if allowed is None:
        return True
    if isinstance(value, bool) and bool not in allowed:
        return False  # True is an int to Python, not a number to a notebook
    if not isinstance(value, allowed):
        return False
    if inner and isinstance(value, list | tuple) and "," not in inner:
        return all(_conforms(item, inner.rstrip("]")) for item in value)
    return True


def check_parameters(sources: list[Path], parameters: dict[str, object]) -> None:
    """Refuse, before anything runs, a parameter that a notebook does not declare (papermill
    itself only logs it, and the page would show a value that did nothing) or whose value does
    not fit the declared type."""
    for name in parameters:
        if name in RESERVED:
            raise ValueError(f"parameter {name!r} is set with {RESERVED[name]}, not -p")
    for source in sources:
        declared = declared_parameters(source)
        unknown = sorted(set(parameters) - set(declared))
        if unknown:
            names = ", ".join(sorted(set(declared) - set(RESERVED)))
            hint = " (use --only to pass a parameter to some notebooks)" if len(sources) > 1 else ""
            raise ValueError(f"{source.stem} has no parameter {', '.join(unknown)};"
                             f" its parameters: {names}{hint}")
        for name, value in parameters.items():
            type_name = declared[name]["inferred_type_name"]
            if not _conforms(value, type_name):
                raise TypeError(
                    f"{source.stem}: parameter {name} is {type_name}"
                    f" ({declared[name]['help'] or 'no comment'}), got {value!r}"
                )


def _split_assignment(line: str) -> tuple[str, str, str, str] | None:
    """``name[: type] = value  # comment`` as (name, annotation, value, comment), else None."""
    target, sep, rest = line.partition(" = ")
    name, _, annotation = target.partition(":")
    if not sep or not name.strip().isidentifier() or name != name.strip():
        return None
    value, _, comment = rest.partition("  #")
    return name, annotation, value, comment


def present(notebook: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Prepare an executed notebook for the book page (in place; returns it).

    Papermill adds an ``injected-parameters`` cell after the ``parameters`` cell; the page shows
    one cell instead, the defaults with the values actually used substituted (so a page built in
    smoke mode says ``mode: str = "smoke"``, keeping the type and the comment). Every other code
    cell gets the ``hide-input`` tag: the page reads as text and figures, the code one click away.
    """
    cells = notebook.cells
    injected = [c for c in cells if "injected-parameters" in c.metadata.get("tags", [])]
    defaults = [c for c in cells if "parameters" in c.metadata.get("tags", [])]
    if injected and defaults:
        values = {}
        for line in injected[0].source.splitlines():
            parts = _split_assignment(line)
            if parts:
                values[parts[0]] = parts[2]
        lines = []
        for line in defaults[0].source.splitlines():
            parts = _split_assignment(line)
            if parts and parts[0] in values:
                name, annotation, _, comment = parts
                typed = f"{name}:{annotation}" if annotation else name
                line = f"{typed} = {values.pop(name)}" + (f"  #{comment}" if comment else "")
            lines.append(line)
        lines += [f"{name} = {value}" for name, value in values.items()]
        defaults[0].source = "\n".join(lines)
        cells.remove(injected[0])
    for cell in cells:
        tags = cell.metadata.setdefault("tags", [])
        if cell.cell_type == "code" and "parameters" not in tags and "hide-input" not in tags:
            tags.append("hide-input")
    return notebook


def _files(folder: Path) -> dict[Path, int]:
    """Visible files under ``folder`` (relative path -> mtime in ns); hidden paths and a staged
    book are not outputs."""
    found = {}
    for path in folder.rglob("*"):
        relative = path.relative_to(folder)
        if relative.parts[0] in (STAGED_BOOK, *OUTSIDE_BOOK) or \
                any(p.startswith(".") for p in relative.parts):
            continue
        if path.is_file():
            found[relative] = path.stat().st_mtime_ns
    return found


def _manifest(out_dir: Path, stem: str) -> Path:
    return out_dir / MANIFESTS / f"{stem}.txt"


def _recorded_outputs(out_dir: Path, stem: str) -> set[Path]:
    manifest = _manifest(out_dir, stem)
    if not manifest.is_file():
        return set()
    return {Path(line) for line in manifest.read_text().splitlines() if line}


def _delete(out_dir: Path, relatives: set[Path]) -> list[Path]:
    removed = []
    for relative in sorted(relatives):
        path = out_dir / relative
        if path.is_file():
            path.unlink()
            removed.append(path)
    return removed


def remove_outputs(out_dir: Path, stem: str, also: set[Path] = frozenset()) -> list[Path]:
    """Delete notebook ``stem``'s page, the files its last successful run recorded and ``also``
    (paths relative to ``out_dir``); returns what was deleted."""
    doomed = {Path(f"{stem}.ipynb"), Path(f"{stem}.failed.ipynb")}
    removed = _delete(out_dir, doomed | _recorded_outputs(out_dir, stem) | set(also))
    _manifest(out_dir, stem).unlink(missing_ok=True)
    return removed


def execute(
    source: Path,
    out_dir: Path,
    mode: str,
    timeout_s: int | None = None,
    parameters: dict | None = None,
    failed_dir: Path | None = None,
) -> Path:
    """Convert ``source`` (jupytext ``.py``) to ``.ipynb`` and execute it with papermill.

    Parameters injected: ``mode``, ``out_dir`` (where the notebook saves its figures and
    recordings) and any extra ``parameters`` (checked against the notebook's parameter cell
    first). The executed notebook, prepared for the page by ``present``, is written atomically to
    ``out_dir/<stem>.ipynb``. A failing cell raises ``NotebookFailed``: the partial output goes
    to ``failed_dir/<stem>.failed.ipynb`` (default ``FAILED``), and the notebook's page and
    every file it wrote (in this run or recorded from its last success) are removed from
    ``out_dir``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    source = Path(source)
    notebook = read_source(source)
    parameters = dict(parameters or {})
    check_parameters([source], parameters)
    quiet_environment()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = source.stem
    (out_dir / f"{stem}.failed.ipynb").unlink(missing_ok=True)  # where older versions left it
    before = _files(out_dir)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".exec-") as tmp, \
            tempfile.TemporaryDirectory(prefix="carrl-kernel-") as sockets:
        converted = Path(tmp) / "input.ipynb"
        executed = Path(tmp) / "output.ipynb"
        nbformat.write(notebook, converted)
        try:
            papermill.execute_notebook(
                str(converted),
                str(executed),
                parameters={**parameters, "mode": mode, "out_dir": _shown(out_dir)},
                kernel_name=KERNEL,
                cwd=str(ROOT),
                progress_bar=False,
                execution_timeout=timeout_s,
                config=kernel_config(Path(sockets)),
            )
        except BaseException as error:
            touched = {path for path, mtime in _files(out_dir).items() if before.get(path) != mtime}
            remove_outputs(out_dir, stem, touched)
            failed = None
            if executed.exists():
                failed = Path(failed_dir or FAILED).resolve() / f"{stem}.failed.ipynb"
                atomic_write(failed, lambda tmp_path: shutil.copyfile(executed, tmp_path))
            if isinstance(error, Exception):
                raise NotebookFailed(source, failed, error) from error
            raise  # KeyboardInterrupt and the like stay what they are
        page = present(nbformat.read(executed, as_version=4))
    final = out_dir / f"{stem}.ipynb"
    written = {path for path, mtime in _files(out_dir).items() if before.get(path) != mtime}
    _delete(out_dir, _recorded_outputs(out_dir, stem) - written)  # e.g. a figure renamed since
    atomic_write(final, lambda tmp_path: nbformat.write(page, tmp_path))
    listing = "".join(f"{path.as_posix()}\n" for path in sorted(written))
    atomic_write_text(_manifest(out_dir, stem), listing)
    return final


def _shown(path: Path) -> str:
    """``path`` relative to the repository root (the notebooks' cwd) when inside it."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def non_defaults(source: Path, parameters: dict[str, object]) -> dict[str, object]:
    """The entries of ``parameters`` whose value differs from ``source``'s declared default."""
    declared = declared_parameters(source)
    return {name: value for name, value in parameters.items()
            if parse_value(declared[name]["default"]) != value}


def page_mode(page: Path) -> str | None:
    """The ``mode`` an executed page was run in (papermill records its parameters)."""
    try:
        parameters = nbformat.read(page, as_version=4).metadata.get("papermill", {})
    except (OSError, ValueError):
        return None
    return parameters.get("parameters", {}).get("mode")


def check_the_book_stays_whole(sources: list[Path], parameters: dict[str, object], mode: str,
                               only: bool) -> None:
    """Refuse a run into the book's own pages that would leave them inconsistent: parameters
    other than the notebooks' defaults (the page text describes the defaults), or, with
    ``--only``, a mode other than that of the book's other pages. Both go to ``--out DIR``."""
    for source in sources:
        changed = non_defaults(source, parameters)
        if changed:
            shown = " ".join(f"-p {k} {v!r}" for k, v in changed.items())
            raise ValueError(f"{shown} differs from {source.stem}'s default; the book's own pages "
                             "are the defaults' (book/_generated): give --out DIR for this run "
                             "(e.g. --out /tmp/mine), its HTML goes to DIR/_book/_build/html")
    if not only:
        return
    current = {source.stem for source in sources}
    others = {page_mode(page) for page in GENERATED.glob("*.ipynb")
              if page.name.split(".")[0] not in current} - {None}
    if others and others != {mode}:
        raise ValueError(f"the book's other pages are in {'/'.join(sorted(others))} mode; a "
                         f"{mode}-mode --only run would mix modes in the book: give --out DIR, "
                         f"or --mode {sorted(others)[0]}, or run every notebook")


def missing_pages(out_dir: Path) -> list[str]:
    """The notebooks without an executed page in ``out_dir`` (the book links to every page)."""
    return [s.stem for s in notebook_sources() if not (out_dir / f"{s.stem}.ipynb").is_file()]


def stage_book(out_dir: Path) -> Path:
    """The book's sources to build for ``out_dir``: ``book/`` itself for ``book/_generated``,
    else a copy of ``book/`` in ``out_dir/_book`` whose ``_generated`` holds ``out_dir``'s pages
    and files (a copy, not a link: Sphinx would walk a link back into ``out_dir`` forever).

    A notebook without a page in ``out_dir`` (a run with ``--only``) gets a short placeholder
    page saying so, so that the HTML book builds around the pages that were run. The intro's
    headline results are written from ``out_dir``'s records first."""
    write_headlines(out_dir)
    if out_dir == GENERATED.resolve():
        return BOOK
    staged = out_dir / STAGED_BOOK
    shutil.rmtree(staged, ignore_errors=True)
    shutil.copytree(BOOK, staged, ignore=shutil.ignore_patterns("_build", "_generated"))
    shutil.copytree(
        out_dir, staged / "_generated",
        ignore=lambda folder, names: [n for n in names if n.startswith(".") or
                                      (Path(folder) == out_dir
                                       and n in (STAGED_BOOK, *OUTSIDE_BOOK))],
    )
    for stem in missing_pages(out_dir):
        source = next(s for s in notebook_sources() if s.stem == stem)
        (staged / "_generated" / f"{stem}.md").write_text(placeholder_page(source))
    for name in OUTSIDE_BOOK:
        link = out_dir / name
        if not link.exists():
            link.symlink_to(ROOT / name, target_is_directory=(ROOT / name).is_dir())
    return staged


def placeholder_page(source: Path) -> str:
    """The page standing in for notebook ``source`` in a book built from other notebooks only:
    its title and why it is empty."""
    title = next((line.lstrip("# ").strip() for line in source.read_text().splitlines()
                  if line.startswith("# # ")), source.stem)
    return (f"# {title}\n\nNot run for this book: it was built with `--only` from other "
            f"notebooks. `make book` builds every page (`book/_build/html/`).\n")


def build_book(source: Path = BOOK) -> Path:
    """Run ``jupyter-book build`` (warnings are errors) on ``source``; returns the HTML index."""
    quiet_environment()
    leftovers = sorted((source / "_generated").glob("*.failed.ipynb"))
    if leftovers:
        raise RuntimeError(f"failed notebooks inside the book's sources: {leftovers}")
    jupyter_book = Path(sys.executable).with_name("jupyter-book")
    subprocess.run(
        [str(jupyter_book), "build", "--warningiserror", "--keep-going", str(source)],
        check=True,
        cwd=ROOT,
    )
    return source / "_build" / "html" / "index.html"


def main(argv: list[str] | None = None) -> int:
    """CLI: execute the notebooks with the given parameters, then build the book."""
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Example: python tools/build_book.py -p sigma 0.3 --only 05_trajectories "
               "--out /tmp/mine. A notebook's parameters, their types and allowed values: "
               "papermill --help-notebook on its .ipynb, or its first code cell.",
    )
    parser.add_argument("--mode", choices=MODES, default=DEFAULT_MODE,
                        help=f"episodes per data point (default {DEFAULT_MODE}: the paper's)")
    parser.add_argument("-p", "--parameter", nargs=2, action="append", default=[],
                        metavar=("NAME", "VALUE"),
                        help="set a notebook parameter; VALUE is a Python literal (repeatable)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="execute only these notebooks")
    parser.add_argument("--out", metavar="DIR",
                        help="output folder, relative to the repository root "
                             "(default book/_generated: the book's own pages)")
    parser.add_argument("--no-book", action="store_true", help="skip jupyter-book build")
    args = parser.parse_args(argv)
    out_dir = output_dir(args.out)
    parameters = {name: parse_value(value) for name, value in args.parameter}
    try:
        sources = notebook_sources(args.only)
        check_parameters(sources, parameters)
        if out_dir == GENERATED.resolve():
            check_the_book_stays_whole(sources, parameters, args.mode, args.only is not None)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if args.only is None:  # a renamed or deleted notebook must not linger in the book
        current = {source.stem for source in sources}
        for stale in out_dir.glob("*.ipynb"):
            stem = stale.name.split(".")[0]
            if stem not in current:
                remove_outputs(out_dir, stem)
    for stale in out_dir.glob("*.failed.ipynb"):  # never a chapter
        stale.unlink()
    for source in sources:
        start = time.perf_counter()
        shown = "".join(f" {k}={v!r}" for k, v in parameters.items())
        print(f"[build_book] executing {source.name} (mode={args.mode}{shown}) ...", flush=True)
        try:
            execute(source, out_dir, args.mode, parameters=parameters)
        except NotebookFailed as error:
            print(f"[build_book] {error}; its outputs were removed from {out_dir}",
                  file=sys.stderr, flush=True)
            return 1
        print(f"[build_book] {source.stem}: {time.perf_counter() - start:.0f} s", flush=True)
    if args.no_book:
        return 0
    missing = missing_pages(out_dir)
    if missing and out_dir == GENERATED.resolve():
        print(f"[build_book] no HTML book: {out_dir} has no page for {', '.join(missing)} "
              "(the book links every page; run without --only once)", flush=True)
        return 0
    index = build_book(stage_book(out_dir))
    print(f"[build_book] the book: {index}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
