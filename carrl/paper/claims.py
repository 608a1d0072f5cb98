"""Computed claims: the paper's claim, our number, the rule that decides, and the verdict.

Why: a page that types "reproduced" next to a number can drift from the number; here the verdict
is computed from the numbers and their confidence intervals by a rule the page states, so a
changed result changes the verdict.

- ``Estimate(mean, lo, hi)``: a number with its (95 %) interval.
- Rules (each returns a ``Judgement``: the verdict and the rule's text): ``lower_than``,
  ``lower_than_all`` (below every one of several references), ``higher_than``, ``at_most``,
  ``at_least``, ``largest``, ``correlated``, ``uncorrelated``, ``differs_beyond_chance`` (more
  points differ than chance gives),
  ``both_hold``, ``increasing``, ``matches_paper`` (the paper's number within our interval),
  ``holds_typically`` (an effect over many trained networks),
  ``rank_correlated`` (Spearman's rho of a stated sign).
- ``Claim``: one row of a page's claims table; ``claims_table`` builds the table,
  ``claims_markdown`` the page's view of it (verdict counts first, each quote once).
- ``write_record``: a notebook's key numbers and claims as a small JSON file next to its figures,
  for the tests and for readers who want the numbers without the page.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import binom

from carrl.io import atomic_write_text

__all__ = [
    "NOT",
    "PARTLY",
    "REPRODUCED",
    "VERDICTS",
    "Claim",
    "Estimate",
    "Judgement",
    "at_least",
    "at_most",
    "both_hold",
    "claims_markdown",
    "claims_table",
    "correlated",
    "differs_beyond_chance",
    "higher_than",
    "holds_typically",
    "increasing",
    "largest",
    "lower_than",
    "lower_than_all",
    "matches_paper",
    "rank_correlated",
    "uncorrelated",
    "verdict_counts",
    "write_record",
]

REPRODUCED, PARTLY, NOT = "reproduced", "partly", "not reproduced"
VERDICTS = (REPRODUCED, PARTLY, NOT)


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


@dataclass(frozen=True)
class Estimate:
    """A number with its confidence interval ``[lo, hi]`` (``lo <= mean <= hi``, all finite)."""

    mean: float
    lo: float
    hi: float

    def __post_init__(self) -> None:
        for name in ("mean", "lo", "hi"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        tol = 1e-12 * max(1.0, abs(self.mean))
        if not self.lo - tol <= self.mean <= self.hi + tol:
            raise ValueError(f"need lo <= mean <= hi, got {self.lo} <= {self.mean} <= {self.hi}")

    @classmethod
    def exact(cls, value: float) -> Estimate:
        """A number known without sampling error (its interval is the point).

        :param value: the number.
        """
        return cls(value, value, value)

    @classmethod
    def of(cls, row: Mapping[str, Any], metric: str) -> Estimate:
        """``metric``'s estimate from a ``carrl.experiments.stats.summarize`` row.

        :param row: the row (a mapping or a pandas row).
        :param metric: its ``<metric>_mean``, ``_lo`` and ``_hi`` entries are read.
        """
        try:
            return cls(row[f"{metric}_mean"], row[f"{metric}_lo"], row[f"{metric}_hi"])
        except KeyError as error:
            raise ValueError(f"row has no {metric}_mean/_lo/_hi columns") from error

    def text(self, scale: float = 1.0, digits: int = 3, unit: str = "") -> str:
        """``"mean [lo, hi]unit"`` with every value times ``scale``.

        :param scale: multiplies every value (100: a fraction shown as percent).
        :param digits: decimals shown.
        :param unit: appended after the interval.
        """
        m, lo, hi = (round(scale * v, digits) for v in (self.mean, self.lo, self.hi))
        return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]{unit}"


@dataclass(frozen=True)
class Judgement:
    """A rule's verdict and the rule as text (what the page states)."""

    verdict: str
    rule: str

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")


def _estimate(name: str, value: Any) -> Estimate:
    if not isinstance(value, Estimate):
        raise TypeError(f"{name} must be an Estimate, got {type(value).__name__}")
    return value


# ---------------------------------------------------------------------------------------- rules


def lower_than(ours: Estimate, reference: Estimate) -> Judgement:
    """``ours`` below ``reference``: intervals apart -> reproduced; lower mean, overlapping
    intervals -> partly; otherwise not reproduced.

    :param ours: our estimate.
    :param reference: the estimate to be below.
    """
    ours, reference = _estimate("ours", ours), _estimate("reference", reference)
    rule = ("below the reference with the 95 % intervals apart: reproduced; lower but "
            "overlapping: partly; otherwise: not reproduced")
    if ours.hi < reference.lo:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if ours.mean < reference.mean else NOT, rule)


def lower_than_all(ours: Estimate, references: Mapping[str, Estimate]) -> Judgement:
    """``ours`` below every reference: ``lower_than`` against each, the weakest verdict counts.

    Reproduced only if the intervals are apart from every reference's; not reproduced if the
    mean is not below some reference's mean; otherwise partly.

    :param ours: our estimate.
    :param references: the estimates to be below, by name (the name is shown in the rule), at
        least one.
    """
    ours = _estimate("ours", ours)
    if not references:
        raise ValueError("lower_than_all needs at least one reference")
    verdicts = [lower_than(ours, _estimate(name, ref)).verdict for name, ref in references.items()]
    rule = ("below each of " + ", ".join(references) + " with the 95 % intervals apart: "
            "reproduced; below every mean but overlapping some interval: partly; otherwise: "
            "not reproduced")
    for verdict in (NOT, PARTLY):
        if verdict in verdicts:
            return Judgement(verdict, rule)
    return Judgement(REPRODUCED, rule)


def higher_than(ours: Estimate, reference: Estimate) -> Judgement:
    """``ours`` above ``reference`` (the mirror of ``lower_than``).

    :param ours: our estimate.
    :param reference: the estimate to be above.
    """
    ours, reference = _estimate("ours", ours), _estimate("reference", reference)
    rule = ("above the reference with the 95 % intervals apart: reproduced; higher but "
            "overlapping: partly; otherwise: not reproduced")
    if ours.lo > reference.hi:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if ours.mean > reference.mean else NOT, rule)


def at_most(value: Estimate, reproduced_below: float, partly_below: float,
            unit: str = "") -> Judgement:
    """A quantity that should be small: mean <= ``reproduced_below`` -> reproduced; mean <=
    ``partly_below`` -> partly; otherwise not reproduced.

    :param value: the estimate (its mean is judged).
    :param reproduced_below: the bound for reproduced.
    :param partly_below: the bound for partly, >= ``reproduced_below``.
    :param unit: shown after the bounds in the rule's text.
    """
    value = _estimate("value", value)
    a, b = _finite("reproduced_below", reproduced_below), _finite("partly_below", partly_below)
    if not a <= b:
        raise ValueError(f"need reproduced_below <= partly_below, got {a} > {b}")
    rule = f"at most {a:g}{unit}: reproduced; at most {b:g}{unit}: partly; more: not reproduced"
    if value.mean <= a:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if value.mean <= b else NOT, rule)


def at_least(value: Estimate, reproduced_above: float, partly_above: float,
             unit: str = "") -> Judgement:
    """A quantity that should be large: mean >= ``reproduced_above`` -> reproduced; mean >=
    ``partly_above`` -> partly; otherwise not reproduced (the mirror of ``at_most``).

    :param value: the estimate (its mean is judged).
    :param reproduced_above: the bound for reproduced.
    :param partly_above: the bound for partly, <= ``reproduced_above``.
    :param unit: shown after the bounds in the rule's text.
    """
    value = _estimate("value", value)
    a, b = _finite("reproduced_above", reproduced_above), _finite("partly_above", partly_above)
    if not a >= b:
        raise ValueError(f"need reproduced_above >= partly_above, got {a} < {b}")
    rule = (f"at least {a:g}{unit}: reproduced; at least {b:g}{unit}: partly; less: not "
            "reproduced")
    if value.mean >= a:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if value.mean >= b else NOT, rule)


def matches_paper(ours: Estimate, paper: float, precision: float,
                  direction: Judgement) -> Judgement:
    """The paper's number itself, not only its direction: ``paper`` (reported to ``precision``,
    e.g. 0.5 for whole numbers) within our 95 % interval and ``direction`` reproduced ->
    reproduced; the direction right (reproduced or partly) but the paper's value outside our
    interval -> partly; otherwise not reproduced.

    :param ours: our estimate of the quantity the paper reports.
    :param paper: the paper's value.
    :param precision: half the unit the paper rounds to (its value stands for ``paper ±
        precision``), >= 0.
    :param direction: the verdict on the claim's direction (e.g. ``lower_than`` the nominal).
    """
    ours = _estimate("ours", ours)
    value, half = _finite("paper", paper), _finite("precision", precision)
    if half < 0:
        raise ValueError(f"precision must be >= 0, got {precision}")
    if not isinstance(direction, Judgement):
        raise TypeError(f"direction must be a Judgement, got {type(direction).__name__}")
    rule = (f"the paper's {value:g} (±{half:g}, its rounding) inside our 95 % interval and "
            f"{direction.rule.split(':')[0]}: reproduced; the direction right but the paper's "
            "value outside our interval: partly; otherwise: not reproduced")
    inside = ours.lo - half <= value <= ours.hi + half
    if inside and direction.verdict == REPRODUCED:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if direction.verdict != NOT else NOT, rule)


def holds_typically(share: Estimate, count: int, typical: float = 0.5) -> Judgement:
    """An effect over many units (e.g. trained networks), ``share`` of which show it (``count``
    of them): the share's interval above ``typical`` -> reproduced (the effect is typical); at
    least one unit -> partly (it holds for some); none -> not reproduced.

    :param share: the share of units showing the effect, in [0, 1].
    :param count: how many units show it, >= 0.
    :param typical: the share above which the effect is typical, in (0, 1).
    """
    share = _estimate("share", share)
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 0:
        raise ValueError(f"count must be a non-negative int, got {count!r}")
    typical = _finite("typical", typical)
    if not 0 < typical < 1 or not 0 <= share.lo <= share.hi <= 1:
        raise ValueError(f"need 0 < typical < 1 and a share in [0, 1], got {typical}, {share}")
    rule = (f"the share's 95 % interval above {typical:g} (typical): reproduced; at least one "
            "network: partly (for some); none: not reproduced")
    if share.lo > typical:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if count > 0 else NOT, rule)


def largest(values: Mapping[Any, float], which: Any) -> Judgement:
    """``values[which]`` is the largest of ``values`` -> reproduced; larger than the smallest ->
    partly; otherwise not reproduced (needs at least two values).

    :param values: the compared values by key (at least two).
    :param which: the key of ours.
    """
    if len(values) < 2:
        raise ValueError(f"need at least two values to compare, got {len(values)}")
    if which not in values:
        raise ValueError(f"{which!r} is not among {list(values)}")
    numbers = {k: _finite(f"values[{k!r}]", v) for k, v in values.items()}
    rule = ("the largest of its kind: reproduced; larger than the smallest: partly; otherwise: "
            "not reproduced")
    mine, others = numbers[which], [v for k, v in numbers.items() if k != which]
    if mine > max(others):
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if mine > min(others) else NOT, rule)


def differs_beyond_chance(separated: int, points: int, level: float = 0.05) -> Judgement:
    """Two policies differ: more points have a paired interval excluding 0 than chance gives.

    With no difference anywhere, each point's ``1 - level`` interval excludes 0 with probability
    ``level``, so the count is at most Binomial(``points``, ``level``). Reproduced if a count
    this large has probability below ``level`` under it; partly if some point differs but no
    more than chance explains; not reproduced if none does.

    :param separated: points whose paired interval of the difference excludes 0.
    :param points: points compared (>= 1).
    :param level: the intervals' error rate and the test's (0.05: 95 % intervals).
    """
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < 1:
        raise ValueError(f"points must be a positive integer, got {points!r}")
    if isinstance(separated, bool) or not isinstance(separated, int | np.integer) or \
            not 0 <= separated <= points:
        raise ValueError(f"separated must be an integer in [0, {points}], got {separated!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    chance = float(binom.sf(separated - 1, points, level))  # P(count >= separated | no effect)
    rule = (f"more of the {points} points with a paired 95 % interval excluding 0 than chance "
            f"gives (binomial, p < {level:g}): reproduced; at least one: partly; none: not "
            "reproduced")
    if separated > 0 and chance < level:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if separated > 0 else NOT, rule)


def correlated(r: Estimate, strong: float = 0.7) -> Judgement:
    """A positive (linear) correlation: Pearson r >= ``strong`` with its interval above 0 ->
    reproduced; one of the two -> partly; neither -> not reproduced.

    :param r: Pearson's r with its interval.
    :param strong: the smallest r called strong.
    """
    r = _estimate("r", r)
    strong = _finite("strong", strong)
    rule = (f"Pearson r >= {strong:g} with its 95 % interval above 0: reproduced; one of the two: "
            "partly; neither: not reproduced")
    hits = (r.mean >= strong) + (r.lo > 0)
    return Judgement((NOT, PARTLY, REPRODUCED)[hits], rule)


def rank_correlated(rho: Estimate, negative: bool, strong: float = 0.5) -> Judgement:
    """A monotone relation of a stated sign: Spearman's rho of that sign with ``|rho| >=
    strong`` and its interval excluding 0 on that side -> reproduced; one of the two -> partly;
    neither -> not reproduced.

    :param rho: Spearman's rho with its interval.
    :param negative: the stated sign is negative.
    :param strong: the smallest ``|rho|`` called strong.
    """
    rho = _estimate("rho", rho)
    if not isinstance(negative, bool | np.bool_):
        raise TypeError(f"negative must be a bool, got {negative!r}")
    strong = _finite("strong", strong)
    sign = -1.0 if negative else 1.0
    side = "below" if negative else "above"
    rule = (f"Spearman's rho {'<=' if negative else '>='} {sign * strong:g} with its 95 % "
            f"interval {side} 0: reproduced; one of the two: partly; neither: not reproduced")
    bound = rho.hi if negative else rho.lo
    hits = (sign * rho.mean >= strong) + (sign * bound > 0)
    return Judgement((NOT, PARTLY, REPRODUCED)[hits], rule)


def uncorrelated(r: Estimate, weak: float = 0.5) -> Judgement:
    """No correlation: |r| < ``weak`` with its interval containing 0 -> reproduced; one of the
    two -> partly; neither -> not reproduced.

    :param r: Pearson's r with its interval.
    :param weak: ``|r|`` below this is weak.
    """
    r = _estimate("r", r)
    weak = _finite("weak", weak)
    rule = (f"|Pearson r| < {weak:g} with its 95 % interval containing 0: reproduced; one of the "
            "two: partly; neither: not reproduced")
    hits = (abs(r.mean) < weak) + (r.lo <= 0 <= r.hi)
    return Judgement((NOT, PARTLY, REPRODUCED)[hits], rule)


def both_hold(first: bool, second: bool, first_text: str, second_text: str) -> Judgement:
    """Two conditions of one claim: both -> reproduced; one -> partly; neither -> not.

    :param first: the first condition holds.
    :param second: the second condition holds.
    :param first_text: the first condition in words.
    :param second_text: the second condition in words.
    """
    for name, value in (("first", first), ("second", second)):
        if not isinstance(value, bool | np.bool_):
            raise TypeError(f"{name} must be a bool, got {value!r}")
    rule = (f"({first_text}) and ({second_text}): reproduced; one of the two: partly; neither: "
            "not reproduced")
    return Judgement((NOT, PARTLY, REPRODUCED)[bool(first) + bool(second)], rule)


def increasing(values: Sequence[Estimate]) -> Judgement:
    """A quantity that should grow along a sequence: means non-decreasing and the last above the
    first with the intervals apart -> reproduced; last mean above the first -> partly; otherwise
    not reproduced.

    :param values: the estimates in order (at least two).
    """
    est = [_estimate(f"values[{i}]", v) for i, v in enumerate(values)]
    if len(est) < 2:
        raise ValueError(f"need at least two values, got {len(est)}")
    rule = ("means never decrease and the last is above the first with the 95 % intervals apart: "
            "reproduced; last above first: partly; otherwise: not reproduced")
    monotone = all(b.mean >= a.mean for a, b in zip(est, est[1:], strict=False))
    if monotone and est[-1].lo > est[0].hi:
        return Judgement(REPRODUCED, rule)
    return Judgement(PARTLY if est[-1].mean > est[0].mean else NOT, rule)


# ---------------------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class Claim:
    """One row of a claims table.

    ``figure`` (e.g. "Fig. 3a"), ``paper``: the paper's claim, quoted; ``ours``: our number(s) as
    text; ``rule``: what decides (what is compared, then the rule's text); ``verdict``.
    """

    figure: str
    paper: str
    ours: str
    rule: str
    verdict: str

    def __post_init__(self) -> None:
        for name in ("figure", "paper", "ours", "rule"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"{name} must be a non-empty string")
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")

    @classmethod
    def judged(cls, figure: str, paper: str, ours: str, judgement: Judgement,
               compared: str) -> Claim:
        """A claim decided by ``judgement`` on the quantity described by ``compared``.

        :param figure: the figure or table, e.g. "Fig. 3a".
        :param paper: the paper's claim, quoted.
        :param ours: our number(s) as text.
        :param judgement: the rule's verdict.
        :param compared: what is compared, prefixed to the rule's text.
        """
        if not isinstance(judgement, Judgement):
            raise TypeError(f"judgement must be a Judgement, got {type(judgement).__name__}")
        return cls(figure, paper, ours, f"{compared}: {judgement.rule}", judgement.verdict)


def claims_table(claims: Sequence[Claim], paper_column: str = "paper") -> pd.DataFrame:
    """The page's claims table: figure, the paper's claim (column ``paper_column``, see
    ``carrl.paper.protocol.paper_label``), ours, rule, verdict.

    :param claims: the claims, in order.
    :param paper_column: the name of the paper's column.
    """
    rows = list(claims)
    if not rows:
        raise ValueError("no claims given")
    for claim in rows:
        if not isinstance(claim, Claim):
            raise TypeError(f"expected Claim objects, got {type(claim).__name__}")
    frame = pd.DataFrame([asdict(c) for c in rows])
    return frame.rename(columns={"paper": paper_column})[
        ["figure", paper_column, "ours", "rule", "verdict"]]


def verdict_counts(verdicts: Sequence[str]) -> str:
    """``"**3 reproduced**, **1 partly**, **0 not reproduced**"`` (Markdown), every verdict named.

    :param verdicts: the verdicts (each one of ``VERDICTS``).
    """
    unknown = sorted(set(verdicts) - set(VERDICTS))
    if unknown:
        raise ValueError(f"unknown verdict(s) {unknown}; expected one of {VERDICTS}")
    return ", ".join(f"**{list(verdicts).count(v)} {v}**" for v in VERDICTS)


def _cell(text: str) -> str:
    """``text`` as one Markdown table cell: no line breaks, ``|`` escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def claims_markdown(claims: Sequence[Claim], paper_column: str = "paper",
                    extra: Mapping[str, Sequence[str]] | None = None) -> str:
    """The page's claims for reading: the verdict counts first, then each quote once.

    Consecutive claims that quote the same words of the paper form one block: the quote, the
    rule (once where the block's rows share it), then a table of figure, ours and verdict. Why:
    a table repeating the same quote and rule on every row hides the numbers and the verdicts.

    :param claims: the claims, in order.
    :param paper_column: what the quote is (``carrl.paper.protocol.paper_label``).
    :param extra: more columns by heading, one entry per claim (e.g. the verdicts without the
        blocked episodes); a column of verdicts gets its counts too.
    """
    table = claims_table(claims, paper_column)  # checks the claims
    extra = dict(extra or {})
    for heading, values in extra.items():
        if len(values) != len(table):
            raise ValueError(f"extra column {heading!r} has {len(values)} entries for "
                             f"{len(table)} claims")
    lines = [f"**Verdicts**: {verdict_counts(list(table['verdict']))}."]
    for heading, values in extra.items():
        if set(values) <= set(VERDICTS):  # a column of verdicts: counted too
            lines.append(f"{heading[:1].upper()}{heading[1:]}: {verdict_counts(list(values))}.")
    rows = list(claims)
    start = 0
    while start < len(rows):
        stop = start + 1
        while stop < len(rows) and rows[stop].paper == rows[start].paper:
            stop += 1
        block = rows[start:stop]
        shared_rule = len({c.rule for c in block}) == 1
        lines += ["", f"> {_cell(block[0].paper)}", ">", f"> — {paper_column}"]
        if shared_rule:
            lines += ["", f"*Rule*: {_cell(block[0].rule)}"]
        headings = ["figure", "ours", *([] if shared_rule else ["rule"]), "verdict", *extra]
        lines += ["", "| " + " | ".join(headings) + " |",
                  "|" + "---|" * len(headings)]
        for i, claim in enumerate(block, start=start):
            cells = [claim.figure, claim.ours, *([] if shared_rule else [claim.rule]),
                     f"**{claim.verdict}**", *(values[i] for values in extra.values())]
            lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        start = stop
    return "\n".join(lines)


def _plain(value: Any, where: str) -> Any:
    """``value`` as JSON data of plain Python types; non-finite numbers raise ``ValueError``."""
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: keys must be strings, got {key!r}")
            out[key] = _plain(item, f"{where}.{key}")
        return out
    if isinstance(value, pd.DataFrame):
        return _plain(value.to_dict(orient="records"), where)
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), where)
    if isinstance(value, list | tuple):
        return [_plain(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        if not math.isfinite(float(value)):
            raise ValueError(f"{where} is {float(value)}: records hold finite numbers only "
                             "(use None for an undefined one)")
        return float(value)
    raise TypeError(f"{where}: cannot write {type(value).__name__} to a record")


def write_record(out_dir: str | os.PathLike[str], name: str, numbers: Mapping[str, Any],
                 claims: Sequence[Claim] = ()) -> Path:
    """Write ``out_dir/records/<name>.json``: ``{"name", "numbers", "claims"}``, atomically.

    Returns the path.

    :param out_dir: the run's output folder.
    :param name: the record's file stem: no ``/``, not starting with ``.``.
    :param numbers: the notebook's key numbers and figure data (mappings with string keys, lists,
        DataFrames, numpy arrays, plain numbers: all become plain JSON; NaN or inf raise
        ``ValueError``, None stands for an undefined number).
    :param claims: the page's claims.
    """
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise ValueError(f"record name must be a plain file stem, got {name!r}")
    if not isinstance(numbers, Mapping):
        raise TypeError(f"numbers must be a mapping, got {type(numbers).__name__}")
    for claim in claims:
        if not isinstance(claim, Claim):
            raise TypeError(f"expected Claim objects, got {type(claim).__name__}")
    record = {"name": name, "numbers": _plain(numbers, "numbers"),
              "claims": [asdict(c) for c in claims]}
    text = json.dumps(record, indent=1, allow_nan=False, sort_keys=False) + "\n"
    return atomic_write_text(Path(out_dir) / "records" / f"{name}.json", text)
