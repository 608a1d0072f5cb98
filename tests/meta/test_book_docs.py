"""What the README and the book tell a user to type still works with this checkout.

Why: a version quoted in the docs drifts from the lock, and a re-run example drifts from the
notebooks' parameters, without any build noticing.
"""

from __future__ import annotations

import importlib.util
import re
import shlex

import pytest
from repo import ROOT  # tests/repo.py

_spec = importlib.util.spec_from_file_location("build_book", ROOT / "tools" / "build_book.py")
build_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_book)

DOCS = [ROOT / "README.md", ROOT / "book" / "reproducing.md"]


def _locked(package: str) -> str:
    for line in (ROOT / "environment.lock").read_text().splitlines():
        name, sep, version = line.partition("==")
        if sep and name.strip().lower() == package:
            return version.strip()
    raise AssertionError(f"{package} is not pinned in environment.lock")


def test_the_rerun_viewer_version_is_the_locked_one() -> None:
    text = (ROOT / "book" / "reproducing.md").read_text()
    quoted = re.findall(r"pip install rerun-sdk==(\S+)", text)
    assert quoted and set(quoted) == {_locked("rerun-sdk")}


EXAMPLES = [
    (doc.name, line)
    for doc in DOCS
    for line in doc.read_text().splitlines()
    if "tools/build_book.py" in line and " -p " in line
]
MAKE_EXAMPLES = sorted({  # `make book ... ARGS="..."`, which may wrap across lines
    (doc.name, match)
    for doc in DOCS
    for match in re.findall(r'make book [^`]*ARGS="([^"]*-p [^"]*)"', " ".join(
        doc.read_text().split()))
})


def test_there_are_re_run_examples() -> None:
    assert {name for name, _ in EXAMPLES} == {doc.name for doc in DOCS}


def _check_example(words: list[str]) -> None:
    """The example's notebooks and parameters exist, and it would not be refused for writing
    other parameters than the defaults into the book's own pages."""
    names = words[words.index("--only") + 1 :]
    names = names[: next((i for i, w in enumerate(names) if w.startswith("-")), len(names))]
    parameters = {words[i + 1]: build_book.parse_value(words[i + 2])
                  for i, word in enumerate(words) if word == "-p"}
    assert names and parameters, words
    sources = build_book.notebook_sources(names)
    build_book.check_parameters(sources, parameters)
    assert "--out" in words or not any(build_book.non_defaults(s, parameters) for s in sources), \
        f"{' '.join(words)} would be refused: parameters other than the defaults need --out"


@pytest.mark.parametrize(("doc", "line"), EXAMPLES)
def test_re_run_examples_name_real_notebooks_and_parameters(doc: str, line: str) -> None:
    _check_example(shlex.split(line.split("tools/build_book.py", 1)[1]))


def test_there_are_make_book_examples() -> None:
    assert {name for name, _ in MAKE_EXAMPLES} == {doc.name for doc in DOCS}


@pytest.mark.parametrize(("doc", "args"), MAKE_EXAMPLES)
def test_make_book_examples_would_run(doc: str, args: str) -> None:
    """`make book MODE=quick ARGS="--only 05_trajectories -p sigma 0.5"` (without --out) once
    replaced the book's page 05; such an example would now be refused."""
    _check_example(shlex.split(args))
