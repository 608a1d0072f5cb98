"""The book build: parameters checked before anything runs, failed notebooks never published.

Why: a page showing a parameter that did nothing, or a traceback published as a chapter beside
the figures of an earlier run, would be trusted by a reader. These tests use tiny notebooks (one
kernel start each), never the real ones.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import nbformat
import pytest
from repo import ROOT  # tests/repo.py

from carrl.paper.claims import Claim, write_record
from carrl.paper.headlines import HEADLINES_FILE

_spec = importlib.util.spec_from_file_location("build_book", ROOT / "tools" / "build_book.py")
build_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_book)

TINY = '''# %% [markdown]
# # A tiny notebook

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full"
out_dir: str = "book/_generated"  # folder for the outputs
name: str = "a"  # file name of the figure written
fail: bool = False  # raise after writing the figure
scale: float = 1.0  # m

# %%
from pathlib import Path

from carrl.paper.claims import Claim, write_record

Path(out_dir, "figures").mkdir(parents=True, exist_ok=True)
Path(out_dir, "figures", f"{name}.png").write_bytes(b"not really a png")
write_record(out_dir, "01_tiny", {"scale": scale}, [Claim("Fig. 0", "tiny", "ok", "r", "partly")])
if fail:
    raise RuntimeError("this notebook fails on purpose")
'''


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    source = tmp_path / "notebooks" / "01_tiny.py"
    source.parent.mkdir()
    source.write_text(TINY)
    return source


@pytest.fixture
def layout(tmp_path: Path, tiny: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """The script's folders pointed into ``tmp_path``; the book build only recorded."""
    paths = {"notebooks": tiny.parent, "book": tmp_path / "book",
             "generated": tmp_path / "book" / "_generated", "failed": tmp_path / "failed"}
    paths["book"].mkdir()
    (paths["book"] / "intro.md").write_text("# Intro\n")
    monkeypatch.setattr(build_book, "NOTEBOOKS", paths["notebooks"])
    monkeypatch.setattr(build_book, "BOOK", paths["book"])
    monkeypatch.setattr(build_book, "GENERATED", paths["generated"])
    monkeypatch.setattr(build_book, "FAILED", paths["failed"])
    built: list[Path] = []
    monkeypatch.setattr(build_book, "build_book", lambda source: built.append(source) or source)
    paths["built"] = built  # type: ignore[assignment]
    return paths


def test_a_failed_notebook_leaves_nothing_in_the_book(tiny: Path, tmp_path: Path) -> None:
    out, failed_dir = tmp_path / "book" / "_generated", tmp_path / "failed"
    build_book.execute(tiny, out, "smoke", failed_dir=failed_dir)
    assert (out / "01_tiny.ipynb").is_file() and (out / "figures" / "a.png").is_file()
    with pytest.raises(build_book.NotebookFailed, match="01_tiny.py failed") as caught:
        build_book.execute(tiny, out, "smoke", parameters={"name": "b", "fail": True},
                           failed_dir=failed_dir)
    # The partial output is kept for inspection, outside the book's sources.
    assert caught.value.failed == (failed_dir / "01_tiny.failed.ipynb").resolve()
    partial = nbformat.read(caught.value.failed, as_version=4)
    outputs = [output for cell in partial.cells for output in cell.get("outputs", [])]
    assert any(output.get("ename") == "RuntimeError" for output in outputs)
    assert not list(out.rglob("*.failed.ipynb"))
    # The page of the earlier success and every figure of either run are gone.
    assert not (out / "01_tiny.ipynb").exists()
    assert not list((out / "figures").iterdir())


def test_a_rerun_removes_the_outputs_it_no_longer_writes(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build_book.execute(tiny, out, "smoke")
    page = build_book.execute(tiny, out, "smoke", parameters={"name": "b"})
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["b.png"]
    shown = nbformat.read(page, as_version=4).cells[1]
    assert shown.metadata["tags"] == ["parameters"]
    assert 'name: str = "b"  # file name of the figure written' in shown.source.splitlines()
    assert 'mode: str = "smoke"  # "smoke", "quick" or "full"' in shown.source.splitlines()


def test_the_build_fails_and_publishes_nothing_after_a_failure(
    layout: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = layout["generated"].parent.parent / "mine"  # parameters other than the defaults
    out.mkdir()
    (out / "01_tiny.failed.ipynb").write_text("{}")  # left by an older build
    argv = ["--mode", "smoke", "--only", "01_tiny", "--out", str(out)]
    assert build_book.main([*argv, "-p", "fail", "True"]) == 1
    assert not list(out.glob("*.ipynb")) and layout["built"] == []
    assert (layout["failed"] / "01_tiny.failed.ipynb").is_file()
    # A later build without the failure publishes the page, and the book gets built.
    assert build_book.main(argv) == 0
    assert [p.name for p in out.glob("*.ipynb")] == ["01_tiny.ipynb"]
    assert layout["built"] == [out / "_book"]


def test_the_book_refuses_failed_notebooks_in_its_sources(tmp_path: Path) -> None:
    (tmp_path / "_generated").mkdir()
    (tmp_path / "_generated" / "02_training.failed.ipynb").write_text("{}")
    with pytest.raises(RuntimeError, match="failed notebooks"):
        build_book.build_book(tmp_path)


def test_parameters_are_checked_before_anything_runs(
    layout: dict[str, Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("executed despite a bad parameter")

    monkeypatch.setattr(build_book, "execute", must_not_run)
    for argv, message in [
        (["-p", "eps", "0.1"], "01_tiny has no parameter eps"),
        (["-p", "scale", "'wide'"], "parameter scale is float (m), got 'wide'"),
        (["-p", "fail", "1"], "parameter fail is bool"),
        (["-p", "mode", "smoke"], "set with --mode"),
        (["-p", "out_dir", "x"], "set with --out"),
    ]:
        with pytest.raises(SystemExit) as caught:
            build_book.main(argv)
        assert caught.value.code == 2
        assert message in capsys.readouterr().err


def test_parameters_other_than_the_defaults_never_replace_the_book_s_pages(
    layout: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`make book ARGS="--only 05_trajectories -p sigma 0.5"` once replaced the book's page 05
    with a sigma = 0.5 page whose text still described the default."""
    ran: list[tuple[Path, Path]] = []
    monkeypatch.setattr(build_book, "execute",
                        lambda source, out, *a, **k: ran.append((source, out)))
    with pytest.raises(SystemExit) as caught:
        build_book.main(["-p", "scale", "2.0", "--only", "01_tiny"])
    assert caught.value.code == 2 and ran == []
    err = capsys.readouterr().err
    assert "-p scale 2.0 differs from 01_tiny's default" in err and "give --out DIR" in err
    assert build_book.main(["-p", "scale", "1.0", "--only", "01_tiny", "--no-book"]) == 0
    mine = tmp_path / "mine"
    assert build_book.main(["-p", "scale", "2.0", "--out", str(mine), "--no-book"]) == 0
    assert [out for _, out in ran] == [layout["generated"].resolve(), mine.resolve()]


def test_an_only_run_does_not_mix_modes_in_the_book(
    layout: dict[str, Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (layout["notebooks"] / "02_tiny.py").write_text(TINY)
    generated = layout["generated"]
    build_book.execute(layout["notebooks"] / "02_tiny.py", generated, "full")  # the book's page
    assert build_book.page_mode(generated / "02_tiny.ipynb") == "full"
    monkeypatch.setattr(build_book, "execute", lambda *a, **k: None)
    with pytest.raises(SystemExit):
        build_book.main(["--mode", "smoke", "--only", "01_tiny"])
    assert "the book's other pages are in full mode" in capsys.readouterr().err
    assert build_book.main(["--mode", "full", "--only", "01_tiny", "--no-book"]) == 0


def test_a_partial_book_gets_placeholders_for_the_pages_not_run(
    layout: dict[str, Path], tmp_path: Path
) -> None:
    (layout["notebooks"] / "02_tiny.py").write_text(TINY.replace("A tiny", "Another tiny"))
    out = tmp_path / "mine"
    out.mkdir()
    (out / "01_tiny.ipynb").write_text("{}")
    staged = build_book.stage_book(out)
    placeholder = (staged / "_generated" / "02_tiny.md").read_text()
    assert placeholder.startswith("# Another tiny notebook\n") and "--only" in placeholder
    assert not (staged / "_generated" / "01_tiny.md").exists()
    assert (out / "CITATION.cff").resolve() == (ROOT / "CITATION.cff").resolve()  # intro's


def test_the_kernel_does_not_warn_about_tcp(
    tiny: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """ipykernel warned on every start that TCP is unencrypted; the build uses IPC."""
    build_book.execute(tiny, tmp_path / "out", "smoke")
    captured = capfd.readouterr()
    assert "without encryption" not in captured.out + captured.err
    assert (tmp_path / "out" / "01_tiny.ipynb").is_file()


def test_values_are_python_literals_or_else_strings() -> None:
    assert build_book.parse_value("0.1") == 0.1
    assert build_book.parse_value("[0, 0.1]") == [0, 0.1]
    assert build_book.parse_value("'orca'") == "orca"
    assert build_book.parse_value("orca") == "orca"
    assert build_book.parse_value("True") is True


@pytest.mark.parametrize(("value", "annotation", "fits"), [
    (1, "float", True), (True, "float", False), (0.5, "int", False), ("x", "str", True),
    ([0.0, 0.1], "list[float]", True), ([0.0, "a"], "list[float]", False),
    (None, "float | None", True), (3, "None", True), (3, "SomeClass", True),
])
def test_values_are_checked_against_the_annotation(value: object, annotation: str,
                                                   fits: bool) -> None:
    assert build_book._conforms(value, annotation) is fits


def test_the_output_folder_is_resolved_against_the_repository_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert build_book.output_dir(None) == (ROOT / "book" / "_generated").resolve()
    assert build_book.output_dir("mine") == (ROOT / "mine").resolve()
    assert build_book.output_dir(tmp_path / "x") == (tmp_path / "x").resolve()


def test_another_output_folder_gets_its_own_copy_of_the_book(layout: dict[str, Path],
                                                             tmp_path: Path) -> None:
    out = tmp_path / "mine"
    (out / "figures").mkdir(parents=True)
    (out / "01_tiny.ipynb").write_text("{}")
    (out / "figures" / "a.png").write_bytes(b"png")
    (out / ".outputs").mkdir()
    claim = Claim("Fig. 3", "the paper's words", "ours", "rule", "partly")
    for folder in (out, layout["generated"]):
        write_record(folder, "03_tiny", {}, [claim])
    assert build_book.stage_book(layout["generated"].resolve()) == layout["book"]
    assert "**partly**" in (layout["generated"] / HEADLINES_FILE).read_text()
    staged = build_book.stage_book(out)
    assert "the paper's words" in (staged / "_generated" / HEADLINES_FILE).read_text()
    assert staged == out / "_book"
    assert (staged / "intro.md").is_file()
    assert (staged / "_generated" / "01_tiny.ipynb").is_file()
    assert (staged / "_generated" / "figures" / "a.png").is_file()
    assert not (staged / "_generated" / "_book").exists()
    assert not (staged / "_generated" / ".outputs").exists()


def test_every_real_notebook_declares_typed_documented_parameters() -> None:
    for source in build_book.notebook_sources():
        declared = build_book.declared_parameters(source)
        assert {"mode", "out_dir"} <= set(declared), source.name
        for name, info in declared.items():
            assert info["inferred_type_name"] != "None", f"{source.stem}.{name} has no type"
            assert info["help"], f"{source.stem}.{name} has no comment (units or values)"
        assert declared["mode"]["default"] == f'"{build_book.DEFAULT_MODE}"', source.name
