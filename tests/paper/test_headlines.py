"""The intro's headline results come from the records, and change when a record does."""

from __future__ import annotations

from pathlib import Path

import pytest

from carrl.paper.claims import Claim, write_record
from carrl.paper.headlines import HEADLINES_FILE, headlines_markdown, write_headlines


def test_headlines_one_line_per_page_from_its_first_claim(tmp_path: Path) -> None:
    long_quote = " ".join(["word"] * 40)
    write_record(tmp_path, "03_robustness", {}, [
        Claim("Fig. 3a", long_quote, "5 % vs 8 %", "rule", "partly"),
        Claim("Fig. 3b", "other", "x", "rule", "reproduced")])
    runtime = Claim("Sec. 5.1", "~2 ms", "5.3x", "r", "not reproduced")
    write_record(tmp_path, "07_runtime", {}, [runtime])
    write_record(tmp_path, "02_training", {"curves": [1, 2]})  # no claims: no line
    lines = headlines_markdown(tmp_path / "records").splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("- {doc}`Fig. 3a <_generated/03_robustness>`")
    assert "ours: 5 % vs 8 %; **partly**" in lines[0]
    assert "[...]" in lines[0] and lines[0].count("word") == 30
    assert "**1 reproduced**, **1 partly**, **0 not reproduced**" in lines[0]
    assert lines[1].endswith("**not reproduced**.")  # one claim: no counts
    assert "mode" not in lines[0]
    # the verdict moves with the record
    faster = Claim("Sec. 5.1", "~2 ms", "1.5x", "r", "reproduced")
    write_record(tmp_path, "07_runtime", {}, [faster])
    write_record(tmp_path, "08_smoke", {"mode": "smoke"}, [faster])
    path = write_headlines(tmp_path)
    text = path.read_text()
    assert path == tmp_path / HEADLINES_FILE and "1.5x; **reproduced**." in text
    assert "**reproduced** (smoke mode: too few episodes to judge" in text


def test_headlines_refuse_what_is_not_a_page_record(tmp_path: Path) -> None:
    assert "No page of this build has computed claims yet (0 records" in headlines_markdown(
        tmp_path)
    (tmp_path / "x.json").write_text('{"claims": []}')
    assert "(1 records" in headlines_markdown(tmp_path)  # a page without claims, e.g. 02
    (tmp_path / "x.json").write_text('{"name": "x"}')
    with pytest.raises(ValueError, match="no list of claims"):
        headlines_markdown(tmp_path)
