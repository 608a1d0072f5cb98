"""The Fig. 3 and Fig. 4 claims decided from the sweep's rows: the rules the two pages state.

Why here and not in the notebooks: every rule must be able to say every verdict, so the tests
feed these functions synthetic worlds where a claim is false (CARRL has no effect, the best eps
is a step, the reward falls with eps, the best eps is constant) and where it holds.

Three choices make a false world come out "not reproduced":

- **Choosing apart from judging, both ways.** "The best eps" (the paper's ``eps_best``, the
  reward argmax over the grid) is chosen on one half of the episodes of every seed file and
  judged on the other, then the halves swap (``cross_fit``: two-fold cross-fitting; the halves
  are alternating blocks of one opponent cycle, ``split_episodes``). Every episode is judged
  once, at the eps chosen without it, so no episode is both chosen on and judged on and none is
  thrown away. The episodes of one grid point are common random numbers, so the judged
  differences (best eps vs eps = 0, eps_max vs best eps) are paired by episode, with paired
  bootstrap intervals. The in-sample choice, made and judged on all episodes as the paper did,
  is shown beside it. Chosen and judged on the same episodes, "the reward rises at the best
  eps" can only fail where eps = 0 is itself the argmax.
- **Non-zero magnitudes only.** Magnitude 0 (no perturbation) has nothing to defend against:
  its gain is about 0 and its best eps near 0, so comparing the strongest magnitude against it,
  or fitting a line through it, makes the claim nearly automatic. "Strongest" compares the
  non-zero magnitudes; Fig. 4's linearity is judged on them, and the page says whether
  magnitude 0 lies on their line.
- **No threshold chosen after the result.** "CARRL only marginally reduces the reward under no
  perturbations" is read against what the same paragraph calls drastic: the reward CARRL gives
  up at ``UNPERTURBED_EPS`` must lie below the nominal DQN's loss under each strongest
  perturbation, both paired by episode (``paired_reward_loss``), so a CARRL that costs as much
  as the attack comes out "not reproduced".
- **A line, not a step.** Pearson's r cannot tell a line from one step on five points (a step
  from 0 to 0.05 in the middle of the FGST grid gives r = 0.87), so Fig. 4a also asks that the
  line fit the best eps at least as well as the best single step does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from carrl.domains.collision_avoidance import MIXED_CYCLE
from carrl.experiments.stats import METRICS, best_eps_bootstrap, check_rows, summarize
from carrl.paper.claims import (
    NOT,
    Claim,
    Estimate,
    Judgement,
    correlated,
    higher_than,
    largest,
    lower_than,
    lower_than_all,
    uncorrelated,
)
from carrl.paper.protocol import (
    CLAIMS,
    THRESHOLDS,
    UNPERTURBED_EPS,
    RobustnessGrid,
    with_unperturbed,
)

__all__ = [
    "CYCLE",
    "CrossFit",
    "MIN_LINE_MAGNITUDES",
    "best_row",
    "cross_fit",
    "fig3_claims",
    "fig4_claims",
    "line_beats_step",
    "paired_reward_loss",
    "point",
    "split_episodes",
    "strongest_gain",
]

CYCLE = len(MIXED_CYCLE)
"""Episodes per block of ``split_episodes``: one turn of the paper's opponent cycle."""

MIN_LINE_MAGNITUDES = 3
"""Fewest non-zero magnitudes on which Fig. 4's line is judged (two points always lie on one)."""


def point(summary: pd.DataFrame, kind: str, magnitude: float, eps: float) -> pd.Series:
    """The one ``summarize`` row of ``kind`` at ``magnitude`` and ``eps``.

    :param summary: ``carrl.experiments.stats.summarize`` output (with magnitude-0 copies).
    :param kind: the perturbation kind.
    :param magnitude: its magnitude (m).
    :param eps: CARRL's eps (m).
    """
    rows = summary[(summary["perturbation"] == kind) & np.isclose(summary["magnitude"], magnitude)
                   & np.isclose(summary["eps"], eps)]
    if len(rows) != 1:
        raise ValueError(f"no single summary row for {kind} {magnitude} eps {eps}")
    return rows.iloc[0]


def best_row(summary: pd.DataFrame, kind: str, magnitude: float) -> pd.Series:
    """The row of the reward-maximising eps of ``kind`` at ``magnitude`` (ties: smallest eps).

    :param summary: ``summarize`` output.
    :param kind: the perturbation kind.
    :param magnitude: its magnitude (m).
    """
    rows = summary[(summary["perturbation"] == kind) & np.isclose(summary["magnitude"], magnitude)]
    if rows.empty:
        raise ValueError(f"no summary rows for {kind} {magnitude}")
    rows = rows.sort_values("eps")
    return rows.loc[rows["reward_mean"].idxmax()]


def split_episodes(frame: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(choose, judge)``: the rows of alternating blocks of ``CYCLE`` consecutive episodes.

    A block is one turn of the paper's opponent cycle (case ``i`` meets
    ``MIXED_CYCLE[i % CYCLE]``), so both halves meet every opponent equally often; splitting by
    the episode's parity instead would choose on the static and ORCA episodes and judge on the
    non-cooperative and GA3C ones. No episode is in both halves; every grid point keeps the same
    episodes in each.

    :param frame: sweep rows with an integer ``episode`` column, at least ``CYCLE + 1``
        episodes.
    """
    check_rows(frame, ["episode"])
    choose = (frame["episode"].to_numpy() // CYCLE) % 2 == 0
    if choose.all() or not choose.any():
        raise ValueError(f"need more than {CYCLE} episodes per seed to choose apart from "
                         "judging")
    return frame[choose], frame[~choose]


@dataclass(frozen=True)
class CrossFit:
    """One perturbation's best eps chosen on each half, and every episode judged on the other.

    ``chosen``: the best eps chosen on the first half and on the second. ``rows``: one row per
    episode (``seed``, ``episode``) with each outcome of ``METRICS`` at the eps chosen on the
    *other* half (``<metric>_best``), at eps = 0 (``<metric>_zero``) and at the grid's largest
    eps (``<metric>_max``).
    """

    chosen: tuple[float, float]
    rows: pd.DataFrame

    def paired(self, first: str, second: str, *, n_boot: int = 1000) -> Estimate:
        """The mean of ``first - second`` over the episodes, with its bootstrap interval.

        :param first: a column of ``rows`` (e.g. ``"reward_best"``).
        :param second: the column subtracted (e.g. ``"reward_zero"``).
        :param n_boot: bootstrap replicates.
        """
        diff = (self.rows[first] - self.rows[second]).rename("diff").to_frame()
        row = summarize(diff.assign(perturbation="paired"), by=("perturbation",),
                        metrics=("diff",), n_boot=n_boot).iloc[0]
        return Estimate.of(row, "diff")

    def mean(self, column: str) -> float:
        """The mean of ``column`` over the episodes.

        :param column: a column of ``rows``.
        """
        return float(self.rows[column].mean())

    @property
    def chosen_text(self) -> str:
        """The two choices, for a page."""
        first, second = self.chosen
        return f"{first:g} m" if first == second else f"{first:g} / {second:g} m"


def _outcomes(rows: pd.DataFrame, eps: float) -> pd.DataFrame:
    """The ``METRICS`` of ``rows`` at ``eps``, one row per ``(seed, episode)``, as floats."""
    picked = rows.loc[np.isclose(rows["eps"].to_numpy(), eps), ["seed", "episode", *METRICS]]
    return picked.astype({m: np.float64 for m in METRICS}).set_index(["seed", "episode"])


def cross_fit(rows: pd.DataFrame, kind: str, magnitude: float, eps_max: float) -> CrossFit:
    """Two-fold cross-fitting of the best eps of ``kind`` at ``magnitude`` (module docstring).

    :param rows: sweep rows (``with_unperturbed`` for magnitude 0) with ``eps``, ``seed``,
        ``episode``, ``reward`` and the other ``METRICS``.
    :param kind: the perturbation kind.
    :param magnitude: its magnitude (m).
    :param eps_max: the grid's largest eps.
    """
    check_rows(rows, ["perturbation", "magnitude", "eps", "seed", "episode", *METRICS])
    at_point = rows[(rows["perturbation"] == kind) & np.isclose(rows["magnitude"], magnitude)]
    if at_point.empty:
        raise ValueError(f"no sweep rows for {kind} {magnitude:g}")
    halves = split_episodes(at_point)
    chosen, parts = [], []
    for choose, judge in (halves, halves[::-1]):
        means = choose.groupby("eps")["reward"].mean()  # sorted by eps: ties go to the smallest
        best = float(means.idxmax())
        chosen.append(best)
        parts.append(pd.concat([_outcomes(judge, best).add_suffix("_best"),
                                _outcomes(judge, 0.0).add_suffix("_zero"),
                                _outcomes(judge, eps_max).add_suffix("_max")], axis=1))
    judged = pd.concat(parts).reset_index()
    if judged.isna().any().any():
        raise ValueError(f"{kind} {magnitude:g}: not every eps played the same episodes")
    return CrossFit((chosen[0], chosen[1]), judged)


def strongest_gain(fits: Mapping[float, CrossFit]) -> tuple[Judgement, dict]:
    """Is CARRL's collision reduction largest at the strongest non-zero magnitude of a kind?

    The gain at a magnitude is the cross-fitted collision rate at eps = 0 minus at the best eps
    (``cross_fit``). Judged by ``largest`` over the non-zero magnitudes; with fewer than two,
    "not reproduced" (nothing to compare). Returns the judgement and the gains by magnitude.

    :param fits: one kind's ``cross_fit`` by magnitude (magnitude 0, if given, is left out).
    """
    gains = {m: fit.mean("collided_zero") - fit.mean("collided_best")
             for m, fit in sorted(fits.items()) if m > 0}
    if len(gains) < 2:
        return Judgement(NOT, "needs at least two non-zero magnitudes to compare: not "
                              "reproduced (cannot be shown)"), gains
    return largest(gains, max(gains)), gains


def line_beats_step(magnitudes: Sequence[float], best: Sequence[float]) -> bool:
    """A straight line fits ``best`` (vs ``magnitudes``) at least as well as the best single step.

    The step is the best two-level fit (one level below a split point, one above, every split
    tried); the line is the least-squares line. False for a constant ``best`` (nothing to fit).

    :param magnitudes: the perturbation magnitudes, increasing, at least three.
    :param best: the best eps at each.
    """
    x = np.asarray(magnitudes, dtype=np.float64)
    y = np.asarray(best, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape or len(x) < MIN_LINE_MAGNITUDES:
        raise ValueError(f"need {MIN_LINE_MAGNITUDES} or more magnitudes and as many best eps, "
                         f"got {x.shape} and {y.shape}")
    if np.any(np.diff(x) <= 0):
        raise ValueError(f"magnitudes must increase, got {x.tolist()}")
    if np.ptp(y) == 0:
        return False
    slope, intercept = np.polyfit(x, y, 1)
    line_sse = float(np.sum((y - (slope * x + intercept)) ** 2))
    step_sse = min(float(np.sum((y[:k] - y[:k].mean()) ** 2) + np.sum((y[k:] - y[k:].mean()) ** 2))
                   for k in range(1, len(y)))
    return line_sse <= step_sse


def paired_reward_loss(frame: pd.DataFrame, before: tuple[str, float, float],
                       after: tuple[str, float, float], *, n_boot: int = 1000) -> Estimate:
    """Reward at ``before`` minus at ``after`` (each ``(kind, magnitude, eps)``), paired by episode.

    The points of a sweep play the same episodes (common random numbers), so the difference is
    taken per ``(seed, episode)`` and its mean bootstrapped (``summarize``).

    :param frame: sweep rows with ``perturbation``, ``magnitude``, ``eps``, ``seed``,
        ``episode`` and ``reward``.
    :param before: the point whose reward comes first.
    :param after: the point whose reward is subtracted.
    :param n_boot: bootstrap replicates.
    """
    check_rows(frame, ["perturbation", "magnitude", "eps", "seed", "episode", "reward"])

    def rewards(where: tuple[str, float, float]) -> pd.Series:
        kind, magnitude, eps = where
        rows = frame[(frame["perturbation"] == kind) & np.isclose(frame["magnitude"], magnitude)
                     & np.isclose(frame["eps"], eps)]
        if rows.empty:
            raise ValueError(f"no sweep rows at {kind} {magnitude:g}, eps {eps:g}")
        return rows.set_index(["seed", "episode"])["reward"]

    first, second = rewards(before), rewards(after)
    if not first.index.sort_values().equals(second.index.sort_values()):
        raise ValueError(f"{before} and {after} did not play the same episodes: cannot pair them")
    loss = (first - second.reindex(first.index)).rename("loss").reset_index()
    row = summarize(loss.assign(perturbation="paired"), by=("perturbation",),
                    metrics=("loss",), n_boot=n_boot).iloc[0]
    return Estimate.of(row, "loss")


def fig3_claims(frame: pd.DataFrame, grid: RobustnessGrid, *,
                n_boot: int = 1000) -> list[Claim]:
    """The Fig. 3 page's claims from the sweep's rows ``frame`` (its ``"none"`` rows included).

    :param frame: sweep rows (``perturbation``, ``magnitude``, ``eps``, ``seed``, ``episode`` and
        the outcome columns of ``carrl.experiments.stats.METRICS``).
    :param grid: the page's grid (its named and strongest magnitudes and largest eps).
    :param n_boot: bootstrap replicates of every point's interval (``summarize``'s).
    """
    est = Estimate.of
    rows = with_unperturbed(frame)
    summary = summarize(rows, n_boot=n_boot)
    named = [("fgst", m) for m in grid.named_fgst] + [("uniform", m) for m in grid.named_uniform]
    eps_max = max(grid.eps)
    held = "chosen on one half of the episodes and judged on the other, both ways"
    points = {("none", 0.0), *named, *grid.strongest.items(),
              *(("fgst", m) for m in grid.fgst), *(("uniform", m) for m in grid.uniform)}
    fits = {(kind, m): cross_fit(rows, kind, m, eps_max) for kind, m in sorted(points)}
    zero_ref = Estimate.exact(0.0)
    claims = []
    base = point(summary, "none", 0.0, 0.0)
    for kind, m in grid.strongest.items():
        nominal = point(summary, kind, m, 0.0)
        claims.append(Claim.judged(
            "Fig. 3a/c", CLAIMS["fig3_nominal"],
            f"{kind} {m:g} m: collisions {est(nominal, 'collided').text(100, 1, ' %')} vs "
            f"{est(base, 'collided').text(100, 1, ' %')} unperturbed (ε = 0)",
            higher_than(est(nominal, "collided"), est(base, "collided")),
            "nominal DQN's collisions under the strongest named magnitude vs unperturbed"))
    for metric, quote, rule, compare in (
            ("collided", CLAIMS["fig3_collisions"], lower_than, "collisions"),
            ("reward", CLAIMS["fig3_reward"], higher_than, "reward")):
        for kind, m in named:
            fit = fits[kind, m]
            change = fit.paired(f"{metric}_best", f"{metric}_zero", n_boot=n_boot)
            in_sample = best_row(summary, kind, m)
            scale, digits, unit = (100, 1, " %") if metric == "collided" else (1, 3, "")
            claims.append(Claim.judged(
                "Fig. 3a/c" if metric == "collided" else "Fig. 3b/d", quote,
                f"{kind} {m:g} m, cross-fitted: {compare} "
                f"{scale * fit.mean(f'{metric}_zero'):.{digits}f}{unit} at ε = 0, "
                f"{scale * fit.mean(f'{metric}_best'):.{digits}f}{unit} at best ε = "
                f"{fit.chosen_text}; paired change "
                f"{change.text(scale, digits, ' pp' if metric == 'collided' else '')}; "
                f"in-sample best ε = {in_sample['eps']:g} m: "
                f"{est(in_sample, metric).text(scale, digits, unit)}",
                rule(change, zero_ref),
                f"the paired change in {compare} from ε = 0 to the best ε ({held}), vs 0"))
    for kind in grid.strongest:
        judgement, gains = strongest_gain({m: fit for (k, m), fit in fits.items() if k == kind})
        claims.append(Claim.judged(
            "Fig. 3a/c", CLAIMS["fig3_strongest"],
            f"{kind}, cross-fitted: collision reduction (ε = 0 -> best ε), percentage points: "
            + (", ".join(f"{m:g} m: {100 * g:.1f}" for m, g in gains.items()) or "none"),
            judgement,
            f"collision reduction (best ε {held}) at the grid's strongest non-zero {kind} "
            "magnitude among its non-zero magnitudes"))
    unperturbed = ("none", 0.0, 0.0)
    drop = paired_reward_loss(frame, unperturbed, ("none", 0.0, UNPERTURBED_EPS), n_boot=n_boot)
    drastic = {f"the nominal DQN's loss under {kind} {m:g} m": paired_reward_loss(
        frame, unperturbed, (kind, m, 0.0), n_boot=n_boot) for kind, m in grid.strongest.items()}
    claims.append(Claim.judged(
        "Fig. 3b/d", CLAIMS["fig3_unperturbed"],
        f"reward CARRL gives up at ε = {UNPERTURBED_EPS:g} m without perturbation: "
        f"{drop.text()}; " + "; ".join(f"{name}: {loss.text()}" for name, loss in drastic.items())
        + " (all paired by episode)",
        lower_than_all(drop, drastic),
        f"CARRL's unperturbed reward loss at ε = {UNPERTURBED_EPS:g} m vs the nominal DQN's "
        "loss under the strongest perturbations (the paragraph's \"drastically\")"))
    for kind, m in [("none", 0.0), *grid.strongest.items()]:
        fit = fits[kind, m]
        fall = fit.paired("reward_max", "reward_best", n_boot=n_boot)
        claims.append(Claim.judged(
            "Fig. 3b/d", CLAIMS["fig3_runs_away"],
            f"{kind} {m:g} m, cross-fitted: reward {fit.mean('reward_best'):.3f} at best ε = "
            f"{fit.chosen_text}, {fit.mean('reward_max'):.3f} at ε = {eps_max:g} m (timeouts "
            f"{100 * fit.mean('timed_out_max'):.1f} %), paired change {fall.text()}; "
            f"in-sample best ε = {best_row(summary, kind, m)['eps']:g} m",
            lower_than(fall, zero_ref),
            f"the paired change in reward from the best ε ({held}) to ε = {eps_max:g} m, "
            "vs 0"))
    return claims


def _nonzero_fit(table: pd.DataFrame, kind: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The non-zero magnitudes of ``kind``, their best eps, and the best eps at magnitude 0."""
    rows = table[table["perturbation"] == kind].sort_values("magnitude")
    zero = rows[rows["magnitude"] == 0]
    nonzero = rows[rows["magnitude"] > 0]
    return (nonzero["magnitude"].to_numpy(dtype=np.float64),
            nonzero["best_eps"].to_numpy(dtype=np.float64),
            float(zero["best_eps"].iloc[0]) if len(zero) else float("nan"))


def fig4_claims(frame: pd.DataFrame, *, n_boot: int = 2000, seed: int = 0) -> tuple[
        list[Claim], pd.DataFrame]:
    """The Fig. 4 page's claims, judged on the non-zero magnitudes, and their Pearson r.

    Fig. 4a (FGST): ``correlated`` on the non-zero magnitudes' r, and "not reproduced" unless
    there are ``MIN_LINE_MAGNITUDES`` of them and ``line_beats_step``. Fig. 4b (noise):
    ``uncorrelated`` on the non-zero magnitudes, and "not reproduced" where the best eps is 0 at
    every one of them (CARRL does not help under noise at any magnitude: there is no defending
    eps to correlate, a separate finding stated in the row). Returns the claims and the r table
    (``carrl.experiments.stats.best_eps_bootstrap``'s, on the non-zero magnitudes).

    :param frame: sweep rows (as for ``best_eps_bootstrap``; magnitude-0 copies are optional).
    :param n_boot: bootstrap replicates.
    :param seed: the replicates' seed.
    """
    rows = with_unperturbed(frame)
    full = best_eps_bootstrap(rows, n_boot=n_boot, seed=seed).table
    nonzero = best_eps_bootstrap(rows[rows["magnitude"] > 0], n_boot=n_boot, seed=seed)
    r = nonzero.r.set_index("perturbation")

    def r_of(kind: str) -> Estimate | None:
        row = r.loc[kind]
        if row["magnitudes"] < 2 or not np.isfinite(row["r"]):
            return None
        return Estimate(row["r"], row["r_lo"], row["r_hi"])

    claims = []
    mags, best, at_zero = _nonzero_fit(full, "fgst")
    r_fgst = r_of("fgst")
    too_few = len(mags) < MIN_LINE_MAGNITUDES or r_fgst is None
    line = not too_few and line_beats_step(mags, best)
    if too_few:
        judgement = Judgement(NOT, f"needs at least {MIN_LINE_MAGNITUDES} non-zero magnitudes "
                                   "to judge a line: not reproduced (cannot be shown)")
        ours = f"{len(mags)} non-zero magnitude(s)"
    else:
        base = correlated(r_fgst, THRESHOLDS["fig4_correlated"].reproduced)
        judgement = base if line else Judgement(NOT, base.rule)
        slope, intercept = np.polyfit(mags, best, 1)
        ours = (f"Pearson r = {r_fgst.text(digits=2)} on the {len(mags)} non-zero magnitudes; "
                f"a line {'fits at least as well as' if line else 'fits worse than'} one step; "
                f"their line gives ε = {intercept:.3f} m at magnitude 0, the unperturbed best ε "
                f"is {at_zero:g} m")
    claims.append(Claim(
        "Fig. 4a", CLAIMS["fig4_fgst"], ours,
        "Pearson's r of best ε vs eps_adv on the non-zero FGST magnitudes: "
        + judgement.rule + "; and a step fitting better than the line: not reproduced",
        judgement.verdict))
    mags_n, best_n, _ = _nonzero_fit(full, "uniform")
    r_noise = r_of("uniform")
    never = len(best_n) > 0 and bool(np.all(best_n == 0))
    if r_noise is None or never:
        judgement = Judgement(NOT, "no correlation to judge: not reproduced")
        ours = ("CARRL does not help under noise at any non-zero magnitude (best ε = 0 at every "
                "one): there is no defending ε to correlate" if never else
                f"{len(mags_n)} non-zero magnitude(s): no correlation to judge")
    else:
        judgement = uncorrelated(r_noise, THRESHOLDS["fig4_uncorrelated"].reproduced)
        ours = (f"Pearson r = {r_noise.text(digits=2)} on the {len(mags_n)} non-zero magnitudes "
                f"(best ε {', '.join(f'{b:g}' for b in best_n)} m)")
    claims.append(Claim(
        "Fig. 4b", CLAIMS["fig4_noise"], ours,
        "Pearson's r of best ε vs sigma on the non-zero noise magnitudes: " + judgement.rule
        + "; best ε = 0 at every non-zero magnitude: not reproduced", judgement.verdict))
    return claims, nonzero.r

