"""carrl.experiments.stats: the best eps per magnitude and its correlation with the magnitude, on
constructed sweeps whose answer is known, and the paired bootstrap's intervals."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from carrl.experiments import stats
from carrl.experiments.stats import best_eps_bootstrap, pearson

EPS = (0.0, 0.1, 0.2, 0.3)


def _sweep(best_of: dict[str, dict[float, float]], n: int = 40, noise: float = 0.05,
           seed: int = 1) -> pd.DataFrame:
    """Sweep rows whose mean reward peaks at ``best_of[kind][magnitude]``, per-episode noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for kind, peaks in best_of.items():
        for magnitude, peak in peaks.items():
            for eps in EPS:
                reward = 1.0 - 2.0 * abs(eps - peak) + noise * rng.standard_normal(n)
                rows.append(pd.DataFrame({"perturbation": kind, "magnitude": magnitude,
                                          "eps": eps, "seed": np.arange(n) // 20,
                                          "episode": np.arange(n) % 20, "reward": reward}))
    return pd.concat(rows, ignore_index=True)


def test_interval_text_and_summary_text_print_rates_in_percent() -> None:
    assert stats.interval_text(0.544875, 0.5, 0.6, True, 1) == "54.5 [50.0, 60.0]"
    assert stats.interval_text(193.25, 190.0, 196.5, False, 3) == "193.250 [190.000, 196.500]"
    df = pd.DataFrame({"eps": [0.0, 0.0, 0.1, 0.1], "reward": [1.0, 0.0, 1.0, 1.0],
                       "collided": [1.0, 0.0, 0.0, 0.0]})
    summary = stats.summarize(df, by=["eps"], metrics=["reward", "collided"], n_boot=50)
    text = stats.summary_text(summary, ["reward", "collided"], digits=2)
    assert list(text.columns) == ["eps", "n", "reward", "collision %"]
    assert text["collision %"].iloc[0].startswith("50.0 [") and \
        text["reward"].iloc[1] == "1.00 [1.00, 1.00]"
    with pytest.raises(ValueError):
        stats.summary_text(summary, ["reached_goal"])


def test_pearson_matches_numpy_and_treats_constant_as_zero() -> None:
    x = np.array([0.0, 0.1, 0.2, 0.3])
    y = np.array([[0.0, 0.05, 0.2, 0.2], [0.3, 0.2, 0.1, 0.0], [0.1, 0.1, 0.1, 0.1]])
    r = pearson(x, y)
    assert r[0] == pytest.approx(np.corrcoef(x, y[0])[0, 1])
    assert r[1] == pytest.approx(-1.0)
    assert r[2] == 0.0
    with pytest.raises(ValueError, match="constant"):
        pearson(np.ones(3), np.arange(3.0))
    with pytest.raises(ValueError, match="m >= 2"):
        pearson(np.ones(1), np.ones(1))


def test_linear_best_eps_is_found_with_a_tight_interval() -> None:
    df = _sweep({"fgst": {0.0: 0.0, 0.1: 0.1, 0.2: 0.2, 0.3: 0.3},
                 "uniform": {0.0: 0.1, 0.1: 0.1, 0.2: 0.1, 0.3: 0.1}})
    result = best_eps_bootstrap(df, n_boot=300, seed=0)
    fgst = result.table[result.table["perturbation"] == "fgst"]
    assert fgst["best_eps"].tolist() == [0.0, 0.1, 0.2, 0.3]
    assert (fgst["best_eps_lo"] == fgst["best_eps"]).all()  # noise far below the peak's drop
    assert (fgst["best_eps_hi"] == fgst["best_eps"]).all()
    assert (fgst["n"] == 40).all()
    r = result.r.set_index("perturbation")
    assert r.loc["fgst", "r"] == pytest.approx(1.0)
    assert r.loc["fgst", "slope"] == pytest.approx(1.0)
    assert r.loc["fgst", "intercept"] == pytest.approx(0.0, abs=1e-12)
    assert r.loc["uniform", "r"] == 0.0  # constant best eps: no linear relation
    assert r.loc["uniform", "r_lo"] == r.loc["uniform", "r_hi"] == 0.0


def test_noisy_argmax_gets_a_wide_interval_and_is_reproducible() -> None:
    flat = _sweep({"fgst": {0.0: 0.0, 0.2: 0.2}, "uniform": {0.0: 0.0, 0.2: 0.0}}, noise=3.0)
    a = best_eps_bootstrap(flat, n_boot=300, seed=0)
    b = best_eps_bootstrap(flat, n_boot=300, seed=0)
    pd.testing.assert_frame_equal(a.table, b.table)
    pd.testing.assert_frame_equal(a.r, b.r)
    assert (a.table["best_eps_hi"] - a.table["best_eps_lo"]).max() > 0
    r = a.r.set_index("perturbation")
    assert (r["r_lo"] <= r["r"]).all() and (r["r"] <= r["r_hi"]).all()


def test_ties_go_to_the_smallest_eps() -> None:
    df = _sweep({"fgst": {0.0: 0.0, 0.1: 0.1}, "uniform": {0.0: 0.0, 0.1: 0.0}}, noise=0.0)
    df.loc[df["eps"] > 0.15, "reward"] = 1.0  # ties with each peak
    table = best_eps_bootstrap(df, n_boot=10).table.set_index(["perturbation", "magnitude"])
    assert table.loc[("fgst", 0.1), "best_eps"] == 0.1
    assert table.loc[("uniform", 0.0), "best_eps"] == 0.0


def test_the_sweep_must_hold_the_same_episodes_everywhere() -> None:
    df = _sweep({"fgst": {0.0: 0.0, 0.1: 0.1}, "uniform": {0.0: 0.0, 0.1: 0.1}})
    with pytest.raises(ValueError, match="same episodes"):
        best_eps_bootstrap(df.drop(index=3), n_boot=10)
    with pytest.raises(ValueError, match="no rows for perturbation"):
        best_eps_bootstrap(df, kinds=("pgd",), n_boot=10)
    with pytest.raises(ValueError, match="lacks columns"):
        best_eps_bootstrap(df.drop(columns="reward"), n_boot=10)
    with pytest.raises(ValueError, match="n_boot"):
        best_eps_bootstrap(df, n_boot=0)


def synthetic() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for mag in (0.1, 0.3):
        for eps in (0.0, 0.1, 0.2, 0.3):
            best = 1.0 - abs(eps - mag)  # reward peaks at eps = magnitude
            for k in range(400):
                rows.append({"domain": "collision-avoidance", "opponent": "noncoop",
                             "perturbation": "fgst", "magnitude": mag, "eps": eps,
                             "seed": k // 100, "episode": k % 100,
                             "reward": float(rng.random() < best), "collided": False,
                             "reached_goal": True, "timed_out": False, "steps": 10,
                             "certified_rate": 0.5})
    return pd.DataFrame(rows)


def test_the_interval_labelled_95_percent_is_a_95_percent_one() -> None:
    """The percentile-bootstrap interval of a mean of n = 400 normal values has half-width
    1.96 s / sqrt(n) (up to O(1/n)). One bootstrap of 1000 replicates estimates each end with a
    Monte-Carlo error of about 3 % of that; the mean over 25 seeds, about 0.6 %. So 3 % (five of
    those errors) separates it from a 90 % interval (1.645 / 1.96 = 0.84) and a 99 % one (1.31)."""
    values = np.random.default_rng(5).normal(2.0, 3.0, size=400)
    df = pd.DataFrame({"perturbation": "none", "magnitude": 0.0, "eps": 0.0, "reward": values})
    widths = []
    for seed in range(25):
        row = stats.summarize(df, metrics=("reward",), seed=seed).iloc[0]
        widths.append((row.reward_hi - row.reward_lo) / 2)
    expected = 1.96 * values.std(ddof=0) / np.sqrt(len(values))
    assert abs(np.mean(widths) / expected - 1) < 0.03, np.mean(widths) / expected
    ninety = stats.summarize(df, metrics=("reward",), ci=0.90, seed=0).iloc[0]
    assert (ninety.reward_hi - ninety.reward_lo) / 2 / expected < 0.9


def test_summarize_bootstrap_interval() -> None:
    df = synthetic()
    s = stats.summarize(df)
    assert len(s) == 8 and (s.n == 400).all()
    assert (s.reward_lo <= s.reward_mean).all() and (s.reward_mean <= s.reward_hi).all()
    assert (s.steps_lo == 10).all() and (s.steps_hi == 10).all()  # constant metric
    pd.testing.assert_frame_equal(s, stats.summarize(df))  # seeded
    with pytest.raises(ValueError):
        stats.summarize(df.drop(columns="reward"))
    with pytest.raises(ValueError):
        stats.summarize(df.iloc[:0])


def test_nominal_and_best_picks_the_best_eps_and_says_whether_the_intervals_part() -> None:
    rows = []
    for eps, mean, half in ((0.0, 0.5, 0.05), (0.1, 0.7, 0.05), (0.2, 0.7, 0.01), (0.3, 0.2, 0.1)):
        rows.append({"perturbation": "pgd", "magnitude": 0.02, "eps": eps, "reward_mean": mean,
                     "reward_lo": mean - half, "reward_hi": mean + half})
    for eps, mean in ((0.0, 0.5), (0.1, 0.52)):
        rows.append({"perturbation": "none", "magnitude": 0.0, "eps": eps, "reward_mean": mean,
                     "reward_lo": mean - 0.05, "reward_hi": mean + 0.05})
    summary = pd.DataFrame(rows)
    (kind, m, nominal, best, apart), (_, _, _, flat, overlap) = stats.nominal_and_best(
        summary, "reward", True)
    assert (kind, m, nominal["eps"], best["eps"], apart) == ("pgd", 0.02, 0.0, 0.1, True)
    assert flat["eps"] == 0.1 and not overlap  # 0.52 +- 0.05 overlaps 0.5 +- 0.05
    (_, _, _, worst, below), _ = stats.nominal_and_best(summary, "reward", False)
    assert worst["eps"] == 0.3 and below  # lowest mean; 0.2 + 0.1 lies below 0.5 - 0.05
    with pytest.raises(ValueError, match="lacks columns"):
        stats.nominal_and_best(summary, "collided", False)
