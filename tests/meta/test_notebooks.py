"""Every notebook runs end to end in smoke mode (papermill, the venv's python3 kernel), and the
paper-figure notebooks' key numbers (their JSON records) hold what the pages claim to show.

Why: the book is the artefact's face; a notebook that breaks when the package changes must fail
``make test``, not the next ``make book``; and a page that runs but draws an empty curve, a
table of the wrong shape or a number that contradicts another must fail too. Smoke mode keeps
each run to seconds. Each notebook runs once per test run (``tests/meta/conftest.py``:
the browser test builds the book from the same pages), its kernels sharing one fresh sweep
cache per test process.
"""

from __future__ import annotations

import importlib.util
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import nbformat
import numpy as np
import pandas as pd
import pytest
from repo import ROOT  # tests/repo.py

from carrl.experiments.results import load_results as load_shipped_rows
from carrl.models import shipped as shipped_model
from carrl.paper.adversarial_agents import adversarial_grid, verdict
from carrl.paper.claims import VERDICTS
from carrl.paper.protocol import grid, swaps
from carrl.study.results import load_study
from carrl.training.train import CONFIGS

_spec = importlib.util.spec_from_file_location("build_book", ROOT / "tools" / "build_book.py")
build_book = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_book)

SOURCES = build_book.notebook_sources()


def _finite_everywhere(value: Any, where: str = "numbers") -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _finite_everywhere(item, f"{where}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _finite_everywhere(item, f"{where}[{i}]")
    elif isinstance(value, float):
        assert math.isfinite(value), where


def _rows(numbers: dict, name: str, **match: Any) -> list[dict]:
    return [row for row in numbers[name] if all(row[k] == v for k, v in match.items())]


def _check_claims(claims: list[dict], expected: int) -> None:
    assert len(claims) == expected
    for claim in claims:
        assert claim["verdict"] in VERDICTS
        assert claim["paper"] and claim["ours"] and claim["rule"]


def check_01(numbers: dict, claims: list[dict], out: Path) -> None:
    bounds = {k: np.array(v) for k, v in numbers["lower_bounds"].items()}
    assert set(bounds) == {"fast-lin", "crown", "ibp", "exact (MILP)"}
    nominal = np.array(numbers["nominal_q"])
    assert nominal.shape == (11,) and all(b.shape == (11,) for b in bounds.values())
    exact = bounds["exact (MILP)"]
    for method in ("fast-lin", "crown", "ibp"):
        assert np.all(bounds[method] <= exact + 1e-4), method
    for sampled in numbers["sampled_min"].values():
        assert np.all(exact <= np.array(sampled) + 1e-4)
        assert np.all(np.array(sampled) <= nominal + 1e-6)  # the observation itself is a sample
    assert all(numbers["sound"].values()) and numbers["true_in_box"]
    radius = np.array(numbers["radius"])
    assert radius[4] == radius[5] > 0 and radius[10] == pytest.approx(math.sqrt(2) * radius[4])
    assert np.count_nonzero(radius) == 3  # only the sensed position and the gap move
    assert numbers["carrl_action"] == int(np.argmax(bounds["fast-lin"]))
    assert numbers["nominal_action"] == int(np.argmax(nominal))


def check_02(numbers: dict, claims: list[dict], out: Path) -> None:
    """The page's runs and final rates are the shipped logs' and records'."""
    assert numbers["mode"] == "smoke" and claims == []
    for name, config in CONFIGS.items():
        if name in ("highway", "minatar-breakout"):  # their own pages show their training
            continue
        files = shipped_model(name).files()
        log = pd.read_csv(files.log)
        record = json.loads(files.record.read_text())
        (run,) = [row for row in numbers["runs"] if row["model"] == name]
        assert run["seed"] == record["seed"] == config.seed
        assert run["steps"] == record["total_timesteps"] and run["episodes"] == len(log)
        final = numbers["final_100"][name]
        assert final["episodes"] == 100
        assert final["reward"] == pytest.approx(log.tail(100)["reward"].mean(), rel=1e-12)
    assert (out / "figures" / "02_training_curves.png").is_file()


def check_03(numbers: dict, claims: list[dict], out: Path) -> None:
    g = grid("smoke")
    assert numbers["mode"] == "smoke" and numbers["method"] == "fast-lin"
    per_point = len(g.seeds) * g.episodes
    assert numbers["episodes_per_point"] == per_point
    assert numbers["episodes"] == per_point * len(g.eps) * (1 + len(g.fgst) + len(g.uniform))
    assert 0 <= numbers["blocked_per_point"] <= per_point
    curves = numbers["curves"]  # none, fgst, uniform and the two magnitude-0 copies
    assert len(curves) == len(g.eps) * (3 + len(g.fgst) + len(g.uniform))
    for row in curves:
        assert row["n"] == per_point
        assert 0 <= row["collided_lo"] <= row["collided_mean"] <= row["collided_hi"] <= 1
        assert -0.25 <= row["reward_lo"] <= row["reward_mean"] <= row["reward_hi"] <= 1
    for eps in g.eps:  # the magnitude-0 curves are the unperturbed episodes
        (none,) = _rows(numbers, "curves", perturbation="none", eps=eps)
        for kind in ("fgst", "uniform"):
            (zero,) = _rows(numbers, "curves", perturbation=kind, magnitude=0.0, eps=eps)
            assert zero["collided_mean"] == none["collided_mean"]
    assert len(numbers["curves_without_blocked"]) == len(curves)
    named = len(g.named_fgst) + len(g.named_uniform)
    _check_claims(claims, 2 + 2 * named + 2 + 1 + 3)
    assert len(numbers["claims_without_blocked"]) == len(claims)
    assert len(numbers["key_numbers"]) == 2 * (1 + named)  # all and without blocked
    # CROWN (ours) beside Fast-Lin: at eps = 0 both are the nominal DQN, episode by episode.
    crown = numbers["crown_vs_fastlin"]
    assert len(crown) == len(g.eps) * (1 + named)
    assert numbers["crown_nominal_identical"] is True
    # The paper-literal ball: the same grid and claims; at eps = 0 the same nominal episodes.
    literal = numbers["paper_literal"]
    assert literal["nominal_identical"] is True
    assert len(literal["curves"]) == len(curves) and len(literal["claims"]) == len(claims)
    for row in literal["curves"]:
        if row["eps"] == 0:
            (ours,) = _rows(numbers, "curves", perturbation=row["perturbation"],
                            magnitude=row["magnitude"], eps=0.0)
            assert row["collided_mean"] == ours["collided_mean"]
    # Fig. 1's inflated radius: the nominal DQN at eps = 0, a verdict from the stated rule.
    inflated = numbers["inflated_radius"]
    assert inflated["nominal_identical"] is True
    assert len(inflated["points"]) == len(g.eps) * (1 + named)
    assert inflated["claim"]["verdict"] in ("reproduced", "partly", "not reproduced")
    assert "binomial" in inflated["claim"]["rule"]
    # ORCA at the training's 5 s horizon: only the episodes that meet ORCA can end differently.
    horizon = numbers["orca_horizon"]
    assert horizon["training_s"] == 5.0 and horizon["non_orca_identical"] is True
    assert {r["episodes"] for r in horizon["points"]} == {"all", "meeting ORCA"}
    for row in horizon["points"]:
        assert row["collided_diff_lo"] <= row["collided_diff_mean"] <= row["collided_diff_hi"]
        if row["eps"] == 0 and row["perturbation"] == "none" and row["episodes"] == "all":
            assert row["n"] == per_point
    for row in crown:
        if row["eps"] == 0:
            assert row["diff_mean"] == row["changed_mean"] == 0
            assert row["collided_crown_mean"] == row["collided_fastlin_mean"]
        (fastlin,) = _rows(numbers, "curves", perturbation=row["perturbation"],
                           magnitude=row["magnitude"], eps=row["eps"])
        assert row["collided_fastlin_mean"] == fastlin["collided_mean"]
    # PGD (ours) is at least as harmful to the nominal DQN as FGST at the same magnitude.
    for magnitude in g.named_fgst:
        (fgst,) = _rows(numbers, "attacks", attack="fgst", **{"eps_adv (m)": magnitude})
        (pgd,) = _rows(numbers, "attacks", attack="pgd", **{"eps_adv (m)": magnitude})
        assert pgd["collisions % (ε=0)"] >= fgst["collisions % (ε=0)"]
        assert pgd["reward (ε=0)"] <= fgst["reward (ε=0)"]
    # The sensor-model comparison: the default's rows are the Fig. 3 sweep's.
    sensors = numbers["sensor_models"]
    assert {row["sensor model"] for row in sensors} == {
        "sensed-position (default)", "position-only", "independent-gap"}
    assert len(sensors) == 3 * 2 * len(g.comparison_eps)
    for row in sensors:
        if row["sensor model"].startswith("sensed-position"):
            kind, magnitude = row["perturbation"].split()[0], g.strongest[
                row["perturbation"].split()[0]]
            (fig3,) = _rows(numbers, "curves", perturbation=kind, magnitude=magnitude,
                            eps=row["ε (m)"])
            assert row["collisions %"] == pytest.approx(100 * fig3["collided_mean"])
    assert numbers["paper_column"].startswith("paper (for another setting")  # smoke != paper
    assert "sensor = 'sensed-position' (paper: 'paper-literal')" in numbers["paper_column"]
    assert (out / "figures" / "03_fig3_robustness_vs_eps.png").is_file()
    assert (out / "figures" / "03_fig3_paper_literal.png").is_file()
    assert (out / "figures" / "03_pgd_robustness_vs_eps.png").is_file()


def check_04(numbers: dict, claims: list[dict], out: Path) -> None:
    g = grid("smoke")
    best = numbers["best_eps"]
    assert len(best) == 2 + len(g.fgst) + len(g.uniform)  # magnitude 0 of each kind added
    for row in best:
        assert row["best_eps"] in g.eps and row["best_eps_lo"] <= row["best_eps_hi"]
        assert row["best_eps_lo"] in g.eps and row["best_eps_hi"] in g.eps
        assert row["n"] == len(g.seeds) * g.episodes
    zero = [row["best_reward"] for row in best if row["magnitude"] == 0]
    assert len(zero) == 2 and zero[0] == zero[1]  # both kinds' magnitude 0: the same episodes
    correlation = {row["perturbation"]: row for row in numbers["correlation"]}
    assert set(correlation) == {"fgst", "uniform"}
    for row in correlation.values():
        assert -1 <= row["r_lo"] <= row["r"] <= row["r_hi"] <= 1
        assert row["magnitudes"] >= 2
    _check_claims(claims, 2)
    literal = numbers["paper_literal"]  # the paper-literal ball: the same table and claims
    assert len(literal["best_eps"]) == len(best) and len(literal["claims"]) == 2
    assert all(row["best_eps"] in g.eps for row in literal["best_eps"])
    # The claims judge the non-zero magnitudes only (smoke: one each, so nothing to correlate).
    nonzero = {row["perturbation"]: row for row in numbers["correlation_nonzero"]}
    for kind, claim in zip(("fgst", "uniform"), claims, strict=True):
        row = nonzero[kind]
        assert row["magnitudes"] == len(getattr(g, kind))
        if row["r"] is None:
            assert claim["verdict"] == "not reproduced"
        else:
            assert f"{row['r']:.2f}" in claim["ours"] or "does not help" in claim["ours"]
    assert len(numbers["best_eps_without_blocked"]) == len(best)


def check_05(numbers: dict, claims: list[dict], out: Path) -> None:
    protocol = swaps("smoke")
    n_family = len(protocol.offsets) * len(protocol.speeds)
    n5 = n_family * protocol.noise_seeds
    assert numbers["fig5_family_episodes"] == n5
    assert sum(numbers["fig5_family_joint"].values()) == n5
    rates = {row["policy"]: row for row in numbers["fig5_family_rates"]}
    assert len(rates) == 2 and all(row["n"] == n5 for row in rates.values())
    canonical5 = {row["run"]: row for row in numbers["fig5_canonical"]}
    assert len(canonical5) == 3
    clean = numbers["nominal_clean"]
    assert canonical5["DQN, no noise"]["steps"] == clean["steps"]
    fig6 = numbers["fig6_canonical"]
    eps6 = numbers["scenario"]["eps_fig6"]
    assert [row["ε (m)"] for row in fig6] == eps6 and len(eps6) == 6
    # eps = 0 is the nominal DQN: the same episode as the DQN without noise.
    assert fig6[0]["steps"] == clean["steps"] and fig6[0]["outcome"] == clean["outcome"]
    assert fig6[0]["closest surface gap (m)"] == pytest.approx(clean["closest_gap"], abs=1e-12)
    for row in fig6:
        assert math.isfinite(row["closest surface gap (m)"]) and row["steps"] > 0
        assert (row["time to goal (s)"] is None) == (row["outcome"] != "goal")
    # The direction of Fig. 6 on the canonical swap (the same scenario in every mode).
    assert fig6[4]["closest surface gap (m)"] > fig6[0]["closest surface gap (m)"]
    family6 = numbers["fig6_family"]
    assert [row["eps"] for row in family6] == eps6
    assert all(row["n"] == n_family == numbers["fig6_family_cases"] for row in family6)
    noisy6 = numbers["fig6_family_noisy"]  # the text's reading: the Fig. 5 noise on Fig. 6
    assert [row["eps"] for row in noisy6] == eps6
    assert all(row["n"] == n_family * protocol.noise_seeds for row in noisy6)
    _check_claims(claims, 5)
    assert len(numbers["recordings"]) == 2 + len(eps6)
    for name in numbers["recordings"]:
        assert (out / "recordings" / name).stat().st_size > 1000


def check_06(numbers: dict, claims: list[dict], out: Path) -> None:
    results = load_study()
    seed = results.selected_seed
    assert numbers["mode"] == "smoke" and numbers["selected_seed"] == seed
    assert numbers["paper_column"] == "paper"  # the shipped table is at the paper's protocol
    table = results.table.set_index(["seed", "perturbation", "eps_kind", "eps"])
    for key, (perturbation, eps) in {"nominal": ("none", 0.0), "noisy": ("uniform", 0.0),
                                     "carrl_paper": ("uniform", 0.05)}.items():
        row = table.loc[(seed, perturbation, "scalar", eps)]
        assert numbers["shipped"][key] == {"mean": row["reward_mean"], "lo": row["reward_lo"],
                                           "hi": row["reward_hi"]}
    points = len(results.table) // results.table["seed"].nunique()  # points per network
    verification = numbers["verification"]
    assert [row["episodes"] for row in verification] == [points * 3, points * 2]
    assert verification[0]["seed"] == seed and all(row["differ"] == 0 for row in verification)
    assert all(row["tie_divergent"] == 0 and row["near_ties"] == 0 for row in verification)
    others = {row["seed"] for row in verification[1:]}  # smoke: the table rows of these two
    assert numbers["rows_checked"] == results.table["seed"].isin({seed, *others}).sum() > 0
    eligible = results.table.groupby("seed")["eligible"].first()
    assert numbers["n_networks"] == len(eligible) and numbers["n_eligible"] == eligible.sum()
    assert len(numbers["networks"]) == eligible.sum()
    for row in numbers["networks"]:
        expected = (row["carrl_paper"] - row["noisy"]) / (row["nominal"] - row["noisy"])
        assert row["recovery_paper"] == pytest.approx(expected)
        assert row["best_carrl"] >= row["carrl_paper"]
    for kind in ("scalar", "scaled"):
        frac = numbers["recovers_half"][kind]
        assert frac["n"] == eligible.sum() - frac["excluded"] and 0 <= frac["k"] <= frac["n"]
        assert 0 <= frac["ci"][0] <= frac["fraction"] <= frac["ci"][1] <= 1
    _check_claims(claims, 6)
    scalar = numbers["recovers_half"]["scalar"]
    assert f"{scalar['k']} of {scalar['n']} networks" in claims[3]["ours"]
    for name in ("distribution", "reward_vs_eps", "scalar_vs_scaled", "diagnosis"):
        assert (out / "figures" / f"06_cartpole_{name}.png").is_file()


def check_07(numbers: dict, claims: list[dict], out: Path) -> None:
    timings = numbers["timings"]
    assert {row["batch"] for row in timings} == {1, 1024}
    assert len(timings) == 2 * 7 and all(row["ms"] > 0 for row in timings)
    ms = {(row["what"], row["batch"]): row["ms"] for row in timings}
    for batch in (1, 1024):  # bounds cost more than the nominal pass they bound
        assert ms["Fast-Lin, all actions (paper's bounds)", batch] > ms["nominal forward", batch]
    assert numbers["queries_ratio"] > 1  # one pass over all actions beats 11 queries
    sizes = numbers["sizes"]  # larger networks: more weights, and the fit made from them
    weights = [row["weights"] for row in sizes]
    assert len(weights) >= 2 and weights == sorted(set(weights))
    assert all(row["ms per decision"] > 0 for row in sizes)
    assert math.isfinite(numbers["size_exponent"])
    _check_claims(claims, 4)


def check_08(numbers: dict, claims: list[dict], out: Path) -> None:
    assert numbers["worst_gap"] >= -1e-5  # no relaxation cuts inside the exact extremes
    summary = numbers["summary"]
    assert {row["side"] for row in summary} == {"lower", "upper"}
    assert {row["method"] for row in summary} == {"Fast-Lin (paper)", "CROWN (ours)",
                                                  "IBP (ours)"}
    for row in summary:
        assert row["mean_gap"] > 0 and 0 <= row["within_10pct"] <= 1
    by = {(row["side"], row["method"]): row["mean_gap"] for row in summary}
    assert by["lower", "IBP (ours)"] > by["lower", "Fast-Lin (paper)"]  # IBP is the loosest
    assert numbers["crown_tighter"] + numbers["crown_looser"] <= numbers["n_cases"]
    _check_claims(claims, 1)


def check_09(numbers: dict, claims: list[dict], out: Path) -> None:
    rows, sidecar = load_shipped_rows("highway")
    assert numbers["mode"] == "smoke" and numbers["verified"] == {"seeds": [0], "kinds": ["pgd"]}
    assert numbers["shipped_rows"] == len(rows)
    assert numbers["model_sha256"] == sidecar["model_sha256"]
    first = rows[(rows["seed"] == 0) & (rows["episode"] == 0)]
    assert numbers["verified_rows"] == (first["perturbation"] == "pgd").sum() > 0
    checked = numbers["verification"]
    assert checked["rows"] == numbers["verified_rows"] and checked["mismatches"] == 0
    assert checked["tie_divergent"] == 0 and checked["values"] > checked["rows"]
    iso = rows[rows["sweep"] == "iso"]
    nominal = iso[(iso["perturbation"] == "none") & (iso["eps"] == 0)]
    assert numbers["nominal"]["collided"]["mean"] == pytest.approx(nominal["collided"].mean())
    groups = iso.groupby(["perturbation", "magnitude"])
    assert len(numbers["best_eps"]) == groups.ngroups
    for point in numbers["best_eps"]:
        group = groups.get_group((point["perturbation"], point["magnitude"]))
        crash = group.groupby("eps")["collided"].mean()
        assert point["dqn_crash_rate"] == pytest.approx(crash[0.0])
        assert point["best_eps"] > 0
        assert point["carrl_crash_rate"] == pytest.approx(crash[crash.index > 0].min())
        for rate, (lo, hi) in ((point["dqn_crash_rate"], point["dqn_crash_ci95"]),
                               (point["carrl_crash_rate"], point["carrl_crash_ci95"])):
            assert lo <= rate <= hi
        assert point["carrl_lower"] == (point["carrl_crash_ci95"][1] < point["dqn_crash_ci95"][0])
    aniso = rows[rows["sweep"] != "iso"]
    expected = {f"{k}|{s}" for k, s in aniso[["perturbation", "sweep"]].drop_duplicates()
                .itertuples(index=False)}
    assert set(numbers["aniso"]) == expected
    picture = numbers["picture"]
    episode = iso[(iso["perturbation"] == "uniform") & (iso["magnitude"] == picture["sigma"])
                  & (iso["seed"] == picture["key"][0]) & (iso["episode"] == picture["key"][1])]
    for policy, eps in (("dqn", 0.0), ("carrl", picture["eps"])):
        collided = bool(episode.loc[episode["eps"] == eps, "collided"].iloc[0])
        assert picture[policy] == ("crashed" if collided else "survived")
    assert claims == []
    for name in ("curves", "trajectories"):
        assert (out / "figures" / f"09_highway_{name}.png").is_file()
    assert (out / "recordings" / numbers["recording"]).stat().st_size > 1000


def check_10(numbers: dict, claims: list[dict], out: Path) -> None:
    g = adversarial_grid("smoke")
    assert numbers["mode"] == "smoke" and numbers["grid"]["eps"] == list(g.eps)
    assert numbers["grid"]["coefficients"] == list(g.coefficients)
    per_point = len(g.seeds) * g.episodes
    points = len(g.eps) * len(g.coefficients) * 2  # none and FGST
    assert numbers["episodes"] == per_point * points
    assert numbers["selection_episodes_total"] == len(g.selection_seeds) * \
        g.selection_episodes * points
    curves = numbers["curves"]
    assert len(curves) == points
    for row in curves:
        assert row["n"] == per_point
        assert 0 <= row["collided_lo"] <= row["collided_mean"] <= row["collided_hi"] <= 1
        assert -0.25 <= row["reward_lo"] <= row["reward_mean"] <= row["reward_hi"] <= 1
    effects = numbers["effects"]
    assert {(e["c"], e["perturbation"]) for e in effects} == {
        (c, k) for c in g.coefficients for k in ("none", "fgst")}
    for effect in effects:
        c, kind = effect["c"], effect["perturbation"]
        # eps* is the selection episodes' best mean reward (the smallest eps on a tie)
        chosen = _rows(numbers, "selection_reward", c=c, perturbation=kind)
        best = max(r["reward"] for r in chosen)
        assert effect["eps_star"] == min(r["eps"] for r in chosen if r["reward"] == best)
        mean, lo, hi = effect["diff_reward"]
        assert lo <= mean <= hi and effect["verdict"] == verdict(lo, hi)
        assert effect["n"] == per_point
        # the same episodes' mean, summed in another order: per_point roundings of 2^-53
        sums = 4 * per_point * 2.0**-53
        for policy, eps in (("dqn", 0.0), ("carrl", effect["eps_star"])):
            (curve,) = _rows(numbers, "curves", c=c, perturbation=kind, eps=eps)
            assert effect[f"{policy}_reward"] == pytest.approx(curve["reward_mean"], abs=sums)
            assert effect[f"{policy}_collided"] == pytest.approx(curve["collided_mean"],
                                                                 abs=sums)
        if effect["eps_star"] == 0:
            assert effect["diff_reward"] == [0.0, 0.0, 0.0]
        assert f"c = {c:g}" in numbers["answer"]
    assert len(numbers["adversary_step"]) == len(g.coefficients)
    assert claims == []
    assert (out / "figures" / "10_adversarial_curves.png").is_file()


def check_11(numbers: dict, claims: list[dict], out: Path) -> None:
    """The certificate page: its distribution is the Fig. 3 smoke grid's; every decision's joint
    certificate is at most its independent one; independent >= joint >= exact >= attack."""
    g = grid("smoke")
    per_point = len(g.seeds) * g.episodes
    assert numbers["mode"] == "smoke" and numbers["episodes_per_point"] == per_point
    distribution = numbers["distribution"]
    fast_lin = [row for row in distribution if row["method"] == "fast-lin"]
    crown = [row for row in distribution if row["method"] == "crown"]
    assert len(fast_lin) == len(g.eps) * (1 + len(g.fgst) + len(g.uniform))
    assert len(crown) == len(g.eps) * (1 + len(g.named_fgst) + len(g.named_uniform))
    for row in distribution:
        assert row["n"] == per_point and 0 <= row["collided"] <= 1
        assert 0 <= row["p10_mean"] <= row["median_mean"] <= row["p90_mean"] <= row["max_max"]
        if row["eps"] == 0:  # the nominal DQN: every decision certified (no near ties here)
            assert row["max_max"] == 0
    assert any(row["median_mean"] > 0 for row in distribution if row["eps"] > 0)
    assert {row["method"] for row in numbers["relation"]} == {"Fast-Lin (paper)", "CROWN (ours)"}
    for row in numbers["relation"]:
        assert row["auc_collision"] is None or 0 <= row["auc_collision"] <= 1
    for row in numbers["tightness"]:
        assert 0 <= row["mean_joint"] <= row["mean_independent"] and row["median_ratio"] <= 1
        assert 0 <= row["joint_zero"] <= 1 and row["decisions"] > 0
    assert all(0 <= ratio <= 1 for ratio in numbers["median_joint_over_independent"].values())
    exact = numbers["exact"]
    assert {row["method"] for row in exact} == {"fast-lin", "crown"}
    for row in exact:
        assert row["independent"] >= row["joint"] >= row["exact"] - 1e-6
        assert row["exact"] >= row["attack"] - 1e-6 and row["joint"] > 0
    for ratios in numbers["exact_ratios"].values():
        assert 0 <= ratios["exact_over_independent"] <= ratios["exact_over_joint"] <= 1 + 1e-6
    assert claims == []
    for name in ("certificate_vs_eps", "joint_vs_independent"):
        assert (out / "figures" / f"11_{name}.png").is_file()


def check_12(numbers: dict, claims: list[dict], out: Path) -> None:
    """The adaptive-eps page: choices from the grids, on held-out episodes; paired differences
    consistent with the agents' means; verdicts by the stated rule; the estimate recovers sigma."""
    g = grid("smoke")
    assert numbers["mode"] == "smoke" and numbers["test_episodes"] == 8
    for row in numbers["choice"]:
        assert row["value"] in (g.eps if row["agent"] == "fixed ε" else (0.5, 1.0))
        rewards = [r["reward"] for r in numbers["selection"]
                   if r["noise"] == row["noise"] and r["agent"] == row["agent"]]
        (best,) = [r["reward"] for r in numbers["selection"] if r["noise"] == row["noise"]
                   and r["agent"] == row["agent"] and r["value"] == row["value"]]
        assert best == max(rewards)  # the held-out maximum
    means = {(r["noise"], r["agent"], r["metric"]): r for r in numbers["results"]}
    for row in numbers["results"]:
        assert row["lo"] <= row["mean"] <= row["hi"] and row["n"] == 8
    for row in numbers["paired"]:
        expected = (means[row["noise"], row["agent"], row["metric"]]["mean"]
                    - means[row["noise"], "fixed ε", row["metric"]]["mean"])
        assert row["difference"] == pytest.approx(expected, abs=1e-12)
        assert row["lo"] <= row["difference"] <= row["hi"]
        if row["metric"] == "reward":
            assert row["verdict"] == ("helps" if row["lo"] > 0 else "hurts" if row["hi"] < 0
                                      else "no difference shown")
    (recovered,) = numbers["recovery"]
    assert recovered["p10"] <= recovered["median"] <= recovered["p90"]
    assert numbers["recovery_worst_relative"] < 0.15
    assert claims == []
    assert (out / "figures" / "12_adaptive_eps.png").is_file()


def check_13(numbers: dict, claims: list[dict], out: Path) -> None:
    """MinAtar (ours): verified shipped rows, the training comparison, the curves' points."""
    rows, sidecar = load_shipped_rows("minatar")
    assert numbers["mode"] == "smoke" and claims == []
    assert numbers["verified"] == {"seeds": [0], "episodes": 1, "kinds": ["pgd"]}
    assert numbers["shipped_rows"] == len(rows) == 5 * 100 * 4 * 7
    assert numbers["model_sha256"] == sidecar["model_sha256"]
    first = rows[(rows["seed"] == 0) & (rows["episode"] == 0)]
    assert numbers["verified_rows"] == (first["perturbation"] == "pgd").sum() == 8
    checked = numbers["verification"]
    assert checked["rows"] == numbers["verified_rows"] and checked["mismatches"] == 0
    assert checked["tie_divergent"] == 0 and checked["values"] > checked["rows"]
    log = pd.read_csv(shipped_model("minatar-breakout").files().log)
    training = numbers["training"]
    for frames, paper in training["paper"].items():
        ours = log.loc[log["timesteps"] <= int(frames), "mean_reward_100"].iloc[-1]
        assert training["ours"][frames] == pytest.approx(ours, rel=1e-12)
        gap = ours - paper
        assert training["verdicts"][frames] == (
            "matches" if abs(gap) <= 1 else ("below" if gap < 0 else "above"))
    nominal = rows[(rows["perturbation"] == "none") & (rows["eps"] == 0)]
    assert numbers["nominal"]["mean"] == pytest.approx(nominal["reward"].mean())
    lo, hi = numbers["nominal"]["ci95"]
    assert lo <= numbers["nominal"]["mean"] <= hi and lo > 2 * numbers["random_score"]
    groups = rows.groupby(["perturbation", "magnitude"])
    assert len(numbers["best_eps"]) == groups.ngroups == 7
    for point in numbers["best_eps"]:
        score = groups.get_group((point["perturbation"], point["magnitude"])).groupby(
            "eps")["reward"].mean()
        assert point["dqn_score"] == pytest.approx(score[0.0])
        assert point["best_eps"] > 0
        assert point["carrl_score"] == pytest.approx(score[score.index > 0].max())
        assert point["carrl_higher"] == (point["carrl_ci95"][0] > point["dqn_ci95"][1])
    for row in numbers["looseness"]:  # tighter relaxations, never above the sampled minimum
        assert row["Q − Q_L, ibp"] >= row["Q − Q_L, fast-lin"] >= row["Q − sampled min"] > 0
        assert row["Q − Q_L, crown"] >= row["Q − sampled min"]
    recording = numbers["recording"]
    key = rows[(rows["perturbation"] == "pgd") & (rows["magnitude"] == recording["attack_eps"])
               & (rows["seed"] == recording["key"][0]) & (rows["episode"] == recording["key"][1])]
    for policy, eps in (("dqn", 0.0), ("carrl", recording["eps"])):
        row = key[key["eps"] == eps].iloc[0]
        assert recording[policy] == [row["reward"], row["steps"]]
    for name in ("training", "curves"):
        assert (out / "figures" / f"13_minatar_{name}.png").is_file()
    assert (out / "recordings" / recording["file"]).stat().st_size > 1000


RECORD_CHECKS: dict[str, Callable[[dict, list[dict], Path], None]] = {
    "01_certified_bounds": check_01,
    "02_training": check_02,
    "03_robustness_vs_eps": check_03,
    "04_best_eps_correlation": check_04,
    "05_trajectories": check_05,
    "06_cartpole": check_06,
    "07_runtime": check_07,
    "08_tightness": check_08,
    "09_highway": check_09,
    "10_adversarial_agents": check_10,
    "11_solution_certificate": check_11,
    "12_adaptive_eps": check_12,
    "13_minatar": check_13,
}


def test_every_notebook_is_found() -> None:
    assert len(SOURCES) == 13, [path.name for path in SOURCES]


@pytest.mark.notebook
@pytest.mark.parametrize("source", SOURCES, ids=[path.stem for path in SOURCES])
def test_notebook_runs_in_smoke_mode(source: Path,
                                    smoke_notebook: Callable[[Path], Path]) -> None:
    out = smoke_notebook(source)  # executed once per run (tests/meta/conftest.py)
    notebook = nbformat.read(out / f"{source.stem}.ipynb", as_version=4)
    errors = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.get("output_type") == "error"
    ]
    assert not errors
    # Every notebook shows at least one figure, and saves it as PNG for the book.
    images = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if "image/png" in output.get("data", {})
    ]
    assert images, f"{source.name} displayed no figure"
    assert list((out / "figures").glob("*.png")), f"{source.name} saved no PNG"
    record = json.loads((out / "records" / f"{source.stem}.json").read_text())
    assert record["name"] == source.stem
    _finite_everywhere(record["numbers"])
    RECORD_CHECKS[source.stem](record["numbers"], record["claims"], out)


def test_every_notebook_has_record_checks() -> None:
    """Every page writes a record and has a check here (and no check names a missing page)."""
    assert set(RECORD_CHECKS) == {path.stem for path in SOURCES}


def test_present_folds_the_injected_parameters_and_hides_code() -> None:
    notebook = nbformat.v4.new_notebook()
    notebook.cells = [
        nbformat.v4.new_markdown_cell("# Title"),
        nbformat.v4.new_code_cell('mode = "quick"\neps = 0.1  # m\nseed = 0',
                                  metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell('# Parameters\nmode = "full"\neps = 0.2\nout_dir = "x"\n',
                                  metadata={"tags": ["injected-parameters"]}),
        nbformat.v4.new_code_cell("print(mode)"),
    ]
    shown = build_book.present(notebook)
    assert len(shown.cells) == 3
    assert shown.cells[1].source.splitlines() == [
        'mode = "full"', "eps = 0.2  # m", "seed = 0", 'out_dir = "x"'
    ]
    assert shown.cells[1].metadata["tags"] == ["parameters"]
    assert shown.cells[2].metadata["tags"] == ["hide-input"]
    assert shown.cells[0].metadata["tags"] == []


def test_present_keeps_typed_parameter_lines() -> None:
    notebook = nbformat.v4.new_notebook()
    notebook.cells = [
        nbformat.v4.new_code_cell('mode: str = "full"  # "smoke", "quick" or "full"\n'
                                  "eps: float = 0.1  # m", metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell('# Parameters\nmode = "smoke"\n',
                                  metadata={"tags": ["injected-parameters"]}),
    ]
    shown = build_book.present(notebook)
    assert shown.cells[0].source.splitlines() == [
        'mode: str = "smoke"  # "smoke", "quick" or "full"', "eps: float = 0.1  # m"]


def test_unknown_mode_and_notebook_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode must be one of"):
        build_book.execute(SOURCES[0], tmp_path, mode="fast")
    with pytest.raises(ValueError, match="unknown notebook"):
        build_book.notebook_sources(["99_nothing"])
