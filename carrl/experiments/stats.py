"""Statistics of sweep rows: one percentile bootstrap, summaries, and the best-eps rule.

One bootstrap serves every interval in carrl (``resample_indices``: episodes drawn with
replacement, ``default_rng(seed)``; ``percentile_interval``): the per-point summaries
(``summarize``, the model cards, the study's tables) and the paired bootstrap of Fig. 4's
best eps (``best_eps_bootstrap``).

Fig. 4 and why paired: every grid point of a sweep plays the same episodes (episode ``(s, e)`` is
the same test case, and under noise the same noise stream, at every eps and magnitude: common
random numbers). The unit of sampling is therefore the episode key, and a bootstrap replicate
resamples the keys once, for every grid point together; the best eps of each magnitude and
Pearson's r over the magnitudes are recomputed on each replicate. A constant best eps (every
magnitude has the same) has no linear relation with the magnitude and counts as r = 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["BestEps", "best_eps_bootstrap", "bootstrap_means", "check_rows", "interval_text",
           "mean_interval", "METRIC_LABELS", "METRICS", "nominal_and_best", "RATES", "pearson",
           "percentile_interval", "resample_indices", "summary_text", "summarize"]

METRICS = ("reward", "collided", "reached_goal", "timed_out", "steps", "certified_rate")
"""The per-episode metrics ``summarize`` reports by default (a sweep's outcome columns)."""
RATES = frozenset({"reached_goal", "collided", "timed_out", "certified_rate"})
"""The metrics that are shares of episodes or steps: shown in % (model cards, ``carrl sweep``)."""
METRIC_LABELS = {"reward": "reward", "reached_goal": "goal %", "collided": "collision %"}
"""Column headings of the metrics in printed tables (the model cards' own)."""


def resample_indices(rng: np.random.Generator, n: int, n_boot: int) -> np.ndarray:
    """``(n_boot, n)`` row indices: ``n_boot`` resamples of ``n`` items with replacement.

    :param rng: the generator (``default_rng(seed)``: every interval is seeded).
    :param n: items per sample.
    :param n_boot: replicates.
    """
    return rng.integers(0, n, size=(n_boot, n))


def bootstrap_means(values: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """The means of ``n_boot`` resamples of the rows of ``values`` ``(n, k)``: ``(n_boot, k)``.

    :param values: one row per episode, one column per metric.
    :param n_boot: replicates.
    :param rng: the generator.
    """
    return values[resample_indices(rng, len(values), n_boot)].mean(axis=1)


def percentile_interval(samples: np.ndarray, ci: float = 0.95) -> np.ndarray:
    """The central ``ci`` percentile interval of ``samples`` along the first axis: ``(2, ...)``.

    :param samples: bootstrap replicates (first axis).
    :param ci: the coverage, in (0, 1).
    """
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    return np.percentile(samples, [(1 - ci) / 2 * 100, (1 + ci) / 2 * 100], axis=0)


def mean_interval(values: Any, seed: int = 0, n_boot: int = 1000,
                  ci: float = 0.95) -> tuple[float, float, float]:
    """The mean of ``values`` and its percentile-bootstrap interval: ``(mean, lo, hi)``.

    :param values: one number per episode.
    :param seed: the generator's seed.
    :param n_boot: replicates.
    :param ci: the coverage.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1, 1)
    lo, hi = percentile_interval(bootstrap_means(x, n_boot, np.random.default_rng(seed)), ci)
    return float(x.mean()), float(lo[0]), float(hi[0])


def check_rows(df: pd.DataFrame, needed: Iterable[str]) -> None:
    """Raise ``ValueError`` unless ``df`` has the ``needed`` columns and at least one row.

    :param df: a sweep's rows.
    :param needed: the columns it must have.
    """
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise ValueError(f"DataFrame lacks columns {missing}; expected a sweep's rows")
    if df.empty:
        raise ValueError("DataFrame is empty")


def summarize(
    df: pd.DataFrame,
    by: Sequence[str] = ("perturbation", "magnitude", "eps"),
    metrics: Sequence[str] = METRICS,
    *,
    ci: float = 0.95,
    n_boot: int = 1000,
    seed: int = 0,
) -> pd.DataFrame:
    """Mean and percentile-bootstrap ``ci`` interval of each metric per grid point.

    One row per group of ``by`` (add ``"opponent"`` to split the mixed opponents), with ``n``
    and ``<metric>_mean``, ``<metric>_lo``, ``<metric>_hi``. Episodes are resampled with
    replacement within the group (``n_boot`` times, from ``default_rng(seed)``).

    :param df: a sweep's rows.
    :param by: the grouping columns.
    :param metrics: the columns summarised.
    :param ci: the intervals' coverage, in (0, 1).
    :param n_boot: bootstrap replicates, >= 1.
    :param seed: the resampling seed.
    """
    check_rows(df, [*by, *metrics])
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    rng = np.random.default_rng(seed)
    rows = []
    for key, group in df.groupby(list(by), sort=True):
        vals = group[list(metrics)].to_numpy(dtype=np.float64)
        lo, hi = percentile_interval(bootstrap_means(vals, int(n_boot), rng), ci)
        row = dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True))
        row["n"] = len(vals)
        for j, m in enumerate(metrics):
            row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = vals[:, j].mean(), lo[j], hi[j]
        rows.append(row)
    return pd.DataFrame(rows)


def nominal_and_best(summary: pd.DataFrame, metric: str, higher_is_better: bool
                     ) -> list[tuple[Any, float, pd.Series, pd.Series, bool]]:
    """Per perturbation and magnitude of ``summary``: ``(kind, magnitude, nominal, best, apart)``.

    ``nominal`` is the row at eps = 0 (the DQN), ``best`` the row of the eps > 0 with the best
    mean ``metric`` (ties: the smallest eps), ``apart`` whether their intervals are disjoint
    with ``best`` on the better side. The eps is chosen on the episodes it is shown on (in
    sample, as the paper's Fig. 3 does), so the comparison is optimistic for CARRL.

    :param summary: ``summarize`` output with ``perturbation``, ``magnitude`` and ``eps``.
    :param metric: the metric compared (its ``_mean``, ``_lo`` and ``_hi`` columns).
    :param higher_is_better: True for a score, False for a rate to cut (crashes).
    """
    check_rows(summary, ["perturbation", "magnitude", "eps", f"{metric}_mean", f"{metric}_lo",
                         f"{metric}_hi"])
    out = []
    for (kind, magnitude), point in summary.groupby(["perturbation", "magnitude"], sort=False):
        nominal = point[point["eps"] == 0].iloc[0]
        best = point[point["eps"] > 0].sort_values(
            [f"{metric}_mean", "eps"], ascending=[not higher_is_better, True]).iloc[0]
        apart = best[f"{metric}_lo"] > nominal[f"{metric}_hi"] if higher_is_better \
            else best[f"{metric}_hi"] < nominal[f"{metric}_lo"]
        out.append((kind, float(magnitude), nominal, best, bool(apart)))
    return out


def interval_text(mean: float, lo: float, hi: float, percent: bool, digits: int) -> str:
    """``mean [lo, hi]`` with ``digits`` decimals, times 100 for a rate (``percent``): how the
    model cards and ``carrl sweep`` print an estimate.

    :param mean: the estimate.
    :param lo: its interval's lower end.
    :param hi: its upper end.
    :param percent: show the three in % (a rate in [0, 1]).
    :param digits: decimals shown.
    """
    scale = 100.0 if percent else 1.0
    return f"{mean * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def summary_text(summary: pd.DataFrame, metrics: Sequence[str], digits: int = 3) -> pd.DataFrame:
    """``summarize``'s table for printing: one ``mean [lo, hi]`` column per metric, rates in %
    with one decimal (as the model cards), other metrics with ``digits`` decimals.

    :param summary: the output of ``summarize`` for ``metrics``.
    :param metrics: the metrics summarised, in column order.
    :param digits: decimals of the metrics that are not rates.
    """
    check_rows(summary, [f"{m}_{part}" for m in metrics for part in ("mean", "lo", "hi")])
    keep = [c for c in summary.columns if not any(c.startswith(f"{m}_") for m in metrics)]
    out = summary[keep].copy()
    for m in metrics:
        percent = m in RATES
        out[METRIC_LABELS.get(m, f"{m} %" if percent else m)] = [
            interval_text(row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"], percent,
                          1 if percent else digits)
            for _, row in summary.iterrows()
        ]
    return out


def pearson(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Pearson's r of ``x`` (m,) with each row of ``y`` (..., m); 0 where ``y`` is constant.

    :param x: ``(m,)`` values, m >= 2, not constant.
    :param y: ``(..., m)`` values.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or y.shape[-1] != x.shape[0] or len(x) < 2:
        raise ValueError(f"need x (m,) with m >= 2 and y (..., m), got {x.shape}, {y.shape}")
    if np.ptp(x) == 0:
        raise ValueError("x is constant: the correlation is undefined")
    dx = x - x.mean()
    dy = y - y.mean(axis=-1, keepdims=True)
    sy = np.sqrt((dy * dy).sum(axis=-1))
    cov = (dy * dx).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(sy > 0, cov / (np.sqrt((dx * dx).sum()) * np.where(sy > 0, sy, 1.0)), 0.0)
    return np.clip(r, -1.0, 1.0)


@dataclass(frozen=True)
class BestEps:
    """Result of ``best_eps_bootstrap``.

    ``table``: one row per (perturbation, magnitude) with ``best_eps``, ``best_eps_lo``,
    ``best_eps_hi`` (the replicates' percentile interval), ``best_reward`` and ``n`` (episodes).
    ``r``: per perturbation kind, Pearson's r of best eps vs magnitude on the data, and ``r_lo``,
    ``r_hi`` (percentile interval over the replicates, widened to contain ``r`` where the argmax's
    bias puts it outside); ``slope``, ``intercept``: least squares. A kind with a single magnitude
    has no correlation: NaN.
    """

    table: pd.DataFrame
    r: pd.DataFrame


def _reward_cube(df: pd.DataFrame, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rewards (magnitudes, eps, keys) of one kind, with its magnitudes and eps values."""
    rows = df[df["perturbation"] == kind]
    mags = np.sort(rows["magnitude"].unique())
    eps = np.sort(rows["eps"].unique())
    keys = rows[["seed", "episode"]].drop_duplicates().sort_values(["seed", "episode"])
    index = pd.MultiIndex.from_frame(keys)
    cube = np.empty((len(mags), len(eps), len(index)))
    for i, m in enumerate(mags):
        for j, e in enumerate(eps):
            point = rows[(rows["magnitude"] == m) & (rows["eps"] == e)]
            series = point.set_index(["seed", "episode"])["reward"]
            if len(series) != len(index) or not series.index.is_unique:
                raise ValueError(f"{kind} {m:g}, eps {e:g}: every grid point must hold the same "
                                 "episodes once each (a full sweep)")
            cube[i, j] = series.reindex(index).to_numpy(np.float64)
    if np.isnan(cube).any():
        raise ValueError(f"{kind}: grid points hold different episodes")
    return cube, mags, eps


def best_eps_bootstrap(
    df: pd.DataFrame,
    kinds: Sequence[str] = ("fgst", "uniform"),
    *,
    n_boot: int = 2000,
    ci: float = 0.95,
    seed: int = 0,
) -> BestEps:
    """The best eps per magnitude and Pearson's r per kind, with paired bootstrap intervals.

    Ties go to the smallest eps (the least conservative policy). The same resampled keys serve
    every kind.

    :param df: sweep rows (``perturbation``, ``magnitude``, ``eps``, ``seed``, ``episode``,
        ``reward``) in which every grid point of each kind holds the same episode keys (add the
        unperturbed rows as magnitude 0 with ``carrl.paper.protocol.with_unperturbed`` first).
    :param kinds: the perturbation kinds.
    :param n_boot: bootstrap replicates, >= 1.
    :param ci: the intervals' coverage, in (0, 1).
    :param seed: the replicates' seed (``default_rng(seed)``).
    """
    needed = ["perturbation", "magnitude", "eps", "seed", "episode", "reward"]
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise ValueError(f"DataFrame lacks columns {missing}")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    rng = np.random.default_rng(seed)
    cubes = {}
    for kind in kinds:
        if not (df["perturbation"] == kind).any():
            raise ValueError(f"no rows for perturbation {kind!r}")
        cubes[kind] = _reward_cube(df, kind)
    n_keys = {c[0].shape[2] for c in cubes.values()}
    if len(n_keys) != 1:
        raise ValueError("the kinds hold different numbers of episodes")
    (n,) = n_keys
    draws = resample_indices(rng, n, n_boot)  # the same replicates for every kind
    weights = np.stack([np.bincount(row, minlength=n) for row in draws]) / n
    # (n_boot, n): each replicate's mean is a weighted mean of the episodes
    table_rows, r_rows = [], []
    for kind, (cube, mags, eps) in cubes.items():
        means = cube.mean(axis=2)  # (mags, eps)
        best = eps[means.argmax(axis=1)]  # argmax picks the first (smallest eps) on ties
        boot_means = np.einsum("mek,bk->bme", cube, weights)
        boot_best = eps[boot_means.argmax(axis=2)]  # (n_boot, mags)
        lo, hi = percentile_interval(boot_best, ci)
        for i, m in enumerate(mags):
            table_rows.append({"perturbation": kind, "magnitude": float(m),
                               "best_eps": float(best[i]), "best_eps_lo": float(lo[i]),
                               "best_eps_hi": float(hi[i]), "best_reward": float(means[i].max()),
                               "n": int(n)})
        if len(mags) >= 2:
            r = float(pearson(mags, best))
            r_lo, r_hi = percentile_interval(pearson(mags, boot_best), ci)
            slope, intercept = np.polyfit(mags, best, 1)
        else:
            r = r_lo = r_hi = slope = intercept = float("nan")
        r_rows.append({"perturbation": kind, "r": r, "r_lo": float(min(r_lo, r)),
                       "r_hi": float(max(r_hi, r)), "slope": float(slope),
                       "intercept": float(intercept), "magnitudes": len(mags)})
    return BestEps(table=pd.DataFrame(table_rows), r=pd.DataFrame(r_rows))
