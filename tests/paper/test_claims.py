"""carrl.paper.claims: every rule on constructed numbers, on both sides of each of its thresholds;
the
claim record and table; the JSON record (plain, finite, atomic)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from carrl.paper.claims import (
    VERDICTS,
    Claim,
    Estimate,
    Judgement,
    at_least,
    at_most,
    both_hold,
    claims_markdown,
    claims_table,
    correlated,
    higher_than,
    holds_typically,
    increasing,
    largest,
    lower_than,
    rank_correlated,
    uncorrelated,
    verdict_counts,
    write_record,
)

E = Estimate


def test_estimate_validates_and_formats() -> None:
    assert E(0.5, 0.4, 0.6).text(100, 1, " %") == "50.0 [40.0, 60.0] %"
    assert E.exact(2.0) == E(2.0, 2.0, 2.0)
    assert E.of(pd.Series({"x_mean": 0.2, "x_lo": 0.1, "x_hi": 0.3}), "x") == E(0.2, 0.1, 0.3)
    with pytest.raises(ValueError, match="lo <= mean <= hi"):
        E(0.5, 0.6, 0.7)
    with pytest.raises(ValueError, match="finite"):
        E(float("nan"), 0.0, 1.0)
    with pytest.raises(TypeError, match="number"):
        E("0.5", 0.0, 1.0)
    with pytest.raises(ValueError, match="x_mean"):
        E.of({"y_mean": 1.0}, "x")


@pytest.mark.parametrize(("ours", "reference", "verdict"), [
    (E(0.05, 0.03, 0.07), E(0.15, 0.10, 0.20), "reproduced"),  # intervals apart
    (E(0.05, 0.03, 0.10), E(0.15, 0.10, 0.20), "partly"),  # touching: not apart
    (E(0.12, 0.08, 0.16), E(0.15, 0.10, 0.20), "partly"),  # lower, overlapping
    (E(0.15, 0.10, 0.20), E(0.15, 0.10, 0.20), "not reproduced"),  # equal
    (E(0.30, 0.25, 0.35), E(0.15, 0.10, 0.20), "not reproduced"),  # higher
])
def test_lower_than(ours: Estimate, reference: Estimate, verdict: str) -> None:
    assert lower_than(ours, reference).verdict == verdict
    # higher_than is its mirror image
    assert higher_than(reference, ours).verdict == verdict


def test_comparison_rules_refuse_bare_numbers() -> None:
    with pytest.raises(TypeError, match="Estimate"):
        lower_than(0.1, E.exact(0.2))
    with pytest.raises(TypeError, match="Estimate"):
        higher_than(E.exact(0.1), 0.2)


@pytest.mark.parametrize(("mean", "verdict"), [
    (0.0, "reproduced"), (0.05, "reproduced"), (0.0501, "partly"), (0.10, "partly"),
    (0.1001, "not reproduced"),
])
def test_at_most(mean: float, verdict: str) -> None:
    judgement = at_most(E(mean, mean - 0.01, mean + 0.01), 0.05, 0.10)
    assert judgement.verdict == verdict
    assert "0.05" in judgement.rule and "0.1" in judgement.rule


def test_at_most_needs_ordered_thresholds() -> None:
    with pytest.raises(ValueError, match="reproduced_below <= partly_below"):
        at_most(E.exact(0.0), 0.2, 0.1)


@pytest.mark.parametrize(("values", "which", "verdict"), [
    ({0.0: 0.0, 0.1: 0.02, 0.2: 0.05}, 0.2, "reproduced"),
    ({0.0: 0.0, 0.1: 0.06, 0.2: 0.05}, 0.2, "partly"),  # not the largest, above the smallest
    ({0.0: 0.05, 0.1: 0.06, 0.2: 0.05}, 0.2, "not reproduced"),  # ties the smallest
    ({0.0: 0.05, 0.2: 0.05}, 0.2, "not reproduced"),  # a tie is not "largest"
    ({0.0: 0.01, 0.2: 0.05}, 0.2, "reproduced"),
])
def test_largest(values: dict, which: float, verdict: str) -> None:
    assert largest(values, which).verdict == verdict


def test_largest_needs_two_values_and_a_known_key() -> None:
    with pytest.raises(ValueError, match="at least two"):
        largest({0.1: 1.0}, 0.1)
    with pytest.raises(ValueError, match="not among"):
        largest({0.1: 1.0, 0.2: 2.0}, 0.3)
    with pytest.raises(ValueError, match="finite"):
        largest({0.1: float("nan"), 0.2: 2.0}, 0.2)


@pytest.mark.parametrize(("r", "verdict"), [
    (E(0.9, 0.5, 1.0), "reproduced"),
    (E(0.7, 0.01, 0.9), "reproduced"),  # exactly strong, interval just above 0
    (E(0.69, 0.2, 0.9), "partly"),  # below strong
    (E(0.9, 0.0, 1.0), "partly"),  # interval touches 0
    (E(0.5, -0.2, 0.9), "not reproduced"),
    (E(-0.9, -1.0, -0.5), "not reproduced"),
])
def test_correlated(r: Estimate, verdict: str) -> None:
    assert correlated(r, strong=0.7).verdict == verdict


@pytest.mark.parametrize(("r", "verdict"), [
    (E(0.0, -0.5, 0.5), "reproduced"),
    (E(0.49, 0.0, 0.9), "reproduced"),  # interval touches 0: contains it
    (E(-0.49, -0.9, 0.1), "reproduced"),
    (E(0.5, -0.1, 0.9), "partly"),  # |r| reaches weak
    (E(0.3, 0.1, 0.6), "partly"),  # interval excludes 0
    (E(0.8, 0.5, 1.0), "not reproduced"),
    (E(-0.8, -1.0, -0.2), "not reproduced"),
])
def test_uncorrelated(r: Estimate, verdict: str) -> None:
    assert uncorrelated(r, weak=0.5).verdict == verdict


@pytest.mark.parametrize(("first", "second", "verdict"), [
    (True, True, "reproduced"), (True, False, "partly"), (False, True, "partly"),
    (False, False, "not reproduced"), (np.bool_(True), np.bool_(True), "reproduced"),
])
def test_both_hold(first: bool, second: bool, verdict: str) -> None:
    judgement = both_hold(first, second, "A", "B")
    assert judgement.verdict == verdict
    assert judgement.rule.startswith("(A) and (B)")


def test_both_hold_takes_bools_only() -> None:
    with pytest.raises(TypeError, match="bool"):
        both_hold(1, True, "A", "B")


@pytest.mark.parametrize(("values", "verdict"), [
    ([E(0.5, 0.4, 0.6), E(0.6, 0.5, 0.7), E(0.9, 0.8, 1.0)], "reproduced"),
    ([E(0.5, 0.4, 0.6), E(0.5, 0.4, 0.6), E(0.9, 0.8, 1.0)], "reproduced"),  # flat step ok
    ([E(0.5, 0.4, 0.6), E(0.4, 0.3, 0.5), E(0.9, 0.8, 1.0)], "partly"),  # one decrease
    ([E(0.5, 0.4, 0.6), E(0.6, 0.5, 0.7), E(0.65, 0.55, 0.75)], "partly"),  # overlapping ends
    ([E(0.5, 0.4, 0.6), E(0.6, 0.5, 0.7), E(0.5, 0.4, 0.6)], "not reproduced"),
    ([E.exact(1.0), E.exact(0.9)], "not reproduced"),
    ([E.exact(0.9), E.exact(1.0)], "reproduced"),  # exact numbers: apart when different
])
def test_increasing(values: list, verdict: str) -> None:
    assert increasing(values).verdict == verdict


def test_increasing_needs_two_values() -> None:
    with pytest.raises(ValueError, match="at least two"):
        increasing([E.exact(1.0)])


@pytest.mark.parametrize(("mean", "verdict"), [
    (199.0, "reproduced"), (195.0, "reproduced"), (190.0, "partly"), (180.0, "partly"),
    (179.9, "not reproduced"),
])
def test_at_least(mean: float, verdict: str) -> None:
    judgement = at_least(E(mean, mean - 1, mean + 1), 195, 180)
    assert judgement.verdict == verdict
    assert "195" in judgement.rule and "180" in judgement.rule
    with pytest.raises(ValueError, match="reproduced_above >= partly_above"):
        at_least(E.exact(0.0), 0.1, 0.2)


@pytest.mark.parametrize(("share", "count", "verdict"), [
    (E(0.8, 0.6, 0.9), 16, "reproduced"),
    (E(0.6, 0.4, 0.8), 12, "partly"),  # interval reaches below 0.5: not shown to be typical
    (E(0.05, 0.001, 0.2), 1, "partly"),  # holds for one network
    (E(0.0, 0.0, 0.17), 0, "not reproduced"),
])
def test_holds_typically(share: Estimate, count: int, verdict: str) -> None:
    assert holds_typically(share, count).verdict == verdict


def test_holds_typically_checks_its_inputs() -> None:
    with pytest.raises(ValueError, match="count"):
        holds_typically(E.exact(0.5), -1)
    with pytest.raises(ValueError, match="share in"):
        holds_typically(E(1.2, 1.1, 1.3), 3)
    with pytest.raises(ValueError, match="typical"):
        holds_typically(E.exact(0.5), 3, typical=1.0)


@pytest.mark.parametrize(("rho", "negative", "verdict"), [
    (E(-0.7, -0.9, -0.3), True, "reproduced"),
    (E(-0.3, -0.6, -0.05), True, "partly"),  # interval below 0, weak
    (E(-0.6, -0.85, 0.1), True, "partly"),  # strong, interval reaches 0
    (E(-0.2, -0.6, 0.3), True, "not reproduced"),
    (E(0.7, 0.3, 0.9), True, "not reproduced"),  # the wrong sign
    (E(0.7, 0.3, 0.9), False, "reproduced"),
])
def test_rank_correlated(rho: Estimate, negative: bool, verdict: str) -> None:
    judgement = rank_correlated(rho, negative)
    assert judgement.verdict == verdict and "Spearman" in judgement.rule
    with pytest.raises(TypeError, match="bool"):
        rank_correlated(rho, 1)  # type: ignore[arg-type]


def test_every_rule_gives_a_known_verdict_and_its_rule_text() -> None:
    judgements = [lower_than(E.exact(0), E.exact(1)), higher_than(E.exact(0), E.exact(1)),
                  at_most(E.exact(0), 0, 1), largest({1: 1, 2: 2}, 1),
                  correlated(E.exact(0)), uncorrelated(E.exact(0)),
                  both_hold(True, False, "a", "b"), increasing([E.exact(0), E.exact(1)])]
    for judgement in judgements:
        assert judgement.verdict in VERDICTS
        assert len(judgement.rule) > 20
    with pytest.raises(ValueError, match="verdict"):
        Judgement("maybe", "rule")


def test_claim_and_table() -> None:
    claim = Claim.judged("Fig. 3a", "collisions fall", "5 % vs 15 %",
                         lower_than(E(0.05, 0.03, 0.07), E(0.15, 0.1, 0.2)), "collisions")
    assert claim.verdict == "reproduced"
    assert claim.rule.startswith("collisions: below the reference")
    other = Claim("Fig. 4", "no correlation", "r = 0.1", "a rule", "partly")
    table = claims_table([claim, other], "paper (for another setting: seeds = 1)")
    assert list(table.columns) == ["figure", "paper (for another setting: seeds = 1)", "ours",
                                   "rule", "verdict"]
    assert table.shape == (2, 5)
    assert list(table["verdict"]) == ["reproduced", "partly"]
    with pytest.raises(ValueError, match="verdict"):
        Claim("Fig. 1", "x", "y", "z", "yes")
    with pytest.raises(ValueError, match="non-empty"):
        Claim("Fig. 1", "", "y", "z", "partly")
    with pytest.raises(ValueError, match="no claims"):
        claims_table([])
    with pytest.raises(TypeError, match="Judgement"):
        Claim.judged("Fig. 1", "x", "y", "reproduced", "z")


def test_claims_markdown_quotes_once_and_counts_first() -> None:
    quote = "CARRL reduces collisions"
    block = [Claim("Fig. 3a", quote, f"{x} % vs 8 %", "collisions: below eps 0", verdict)
             for x, verdict in ((5, "reproduced"), (7, "partly"), (9, "partly"))]
    other = Claim("Fig. 3b", "reward | rises", "0.8", "reward: above", "not reproduced")
    text = claims_markdown([*block, other], "paper (5 x 100)",
                           {"without blocked": ["partly"] * 4, "ours without": list("abcd")})
    lines = text.splitlines()
    assert lines[0] == ("**Verdicts**: **1 reproduced**, **2 partly**, "
                        "**1 not reproduced**.")
    assert lines[1] == ("Without blocked: **0 reproduced**, **4 partly**, "
                        "**0 not reproduced**.")
    assert text.count(quote) == 1 and text.count("collisions: below eps 0") == 1
    assert "reward \\| rises" in text  # a | inside a cell would split it
    rows = [line for line in lines if line.startswith("| Fig.")]
    assert len(rows) == 4 and all(row.count(" | ") == 4 for row in rows)
    assert "ours without:" not in text  # not verdicts: not counted
    mixed = [Claim("Fig. 4", quote, "r", rule, "partly") for rule in ("rule a", "rule b")]
    mixed_text = claims_markdown(mixed)
    assert "| figure | ours | rule | verdict |" in mixed_text and "*Rule*" not in mixed_text
    with pytest.raises(ValueError, match="2 entries for 4 claims"):
        claims_markdown([*block, other], extra={"x": ["partly", "partly"]})
    with pytest.raises(ValueError, match="unknown verdict"):
        verdict_counts(["reproduced", "yes"])


def test_write_record_is_plain_json(tmp_path: Path) -> None:
    claim = Claim("Fig. 5", "DQN collides", "it does", "rule", "reproduced")
    frame = pd.DataFrame({"eps": [0.0, 0.1], "collided": np.array([0.2, 0.1], np.float32)})
    path = write_record(tmp_path, "05_x", {
        "n": np.int64(3), "flag": np.bool_(True), "values": np.arange(3.0), "table": frame,
        "nested": {"a": (1, 2.5), "none": None}, "text": "ok"}, [claim])
    assert path == tmp_path / "records" / "05_x.json"
    record = json.loads(path.read_text())
    assert record["name"] == "05_x"
    assert record["numbers"]["n"] == 3 and record["numbers"]["flag"] is True
    assert record["numbers"]["values"] == [0.0, 1.0, 2.0]
    assert record["numbers"]["table"][1]["eps"] == 0.1
    assert math.isclose(record["numbers"]["table"][1]["collided"], 0.1, rel_tol=1e-6)
    assert record["numbers"]["nested"] == {"a": [1, 2.5], "none": None}
    assert record["claims"] == [{"figure": "Fig. 5", "paper": "DQN collides", "ours": "it does",
                                 "rule": "rule", "verdict": "reproduced"}]
    assert not list((tmp_path / "records").glob(".*"))  # no temporary file left behind


@pytest.mark.parametrize(("numbers", "error", "match"), [
    ({"x": float("nan")}, ValueError, "numbers.x is nan"),
    ({"a": {"b": [1.0, np.inf]}}, ValueError, r"numbers.a.b\[1\] is inf"),
    ({"t": pd.DataFrame({"c": [np.nan]})}, ValueError, "finite numbers only"),
    ({1: 2.0}, TypeError, "keys must be strings"),
    ({"x": object()}, TypeError, "cannot write object"),
])
def test_write_record_refuses_what_json_cannot_hold(tmp_path: Path, numbers: dict,
                                                    error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        write_record(tmp_path, "bad", numbers)
    assert not (tmp_path / "records" / "bad.json").exists()


def test_write_record_checks_its_name_and_claims(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="plain file stem"):
        write_record(tmp_path, "../x", {})
    with pytest.raises(TypeError, match="mapping"):
        write_record(tmp_path, "x", [1, 2])
    with pytest.raises(TypeError, match="Claim"):
        write_record(tmp_path, "x", {}, ["reproduced"])
