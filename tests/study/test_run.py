"""carrl.study.run, .diagnosis and .distribution: the many-networks CartPole study."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from nets import tiny_cartpole_config  # tests/nets.py
from scipy import stats
from torch import nn

from carrl.io import sha256_file
from carrl.study import run as S
from carrl.study.diagnosis import diagnose, greedy_states, input_gradients, nominal_states
from carrl.study.distribution import (
    distribution_summary,
    median_recovery,
    per_network,
    recovery_correlation,
    recovery_fraction,
    recovery_table,
)
from carrl.training.train import get_config


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("study")
    runs = S.train_networks(tiny_cartpole_config(400), [0, 1], folder, workers=2, progress=False)
    assert [r["seed"] for r in runs] == [0, 1]
    return folder


@pytest.mark.slow
def test_training_runner_resumes_and_keeps_one_config(run_dir: Path) -> None:
    config = tiny_cartpole_config(400)
    digests = {s: sha256_file(run_dir / f"seed_{s:02d}" / "cartpole_dqn.zip") for s in (0, 1)}
    runs = S.train_networks(config, [0, 1, 2], run_dir, workers=1, progress=False)
    assert [r["seed"] for r in runs] == [2]  # 0 and 1 were skipped
    for s, digest in digests.items():
        assert sha256_file(run_dir / f"seed_{s:02d}" / "cartpole_dqn.zip") == digest
    assert json.loads((run_dir / "study.json").read_text())["seeds"] == [0, 1, 2]
    assert S.load_study_config(run_dir) == config
    with pytest.raises(ValueError, match="another config"):
        S.train_networks(replace(config, total_timesteps=500), [3], run_dir, progress=False)


@pytest.mark.slow  # the module's slow fixture
def test_validate_select_and_ship(run_dir: Path, tmp_path: Path) -> None:
    table = S.validate_networks(run_dir, episodes_per_seed=2, progress=False)
    assert {0, 1} <= set(table["seed"])  # (seed 2 too when the resume test ran first)
    assert (run_dir / "networks.csv").is_file()
    assert table["validation_episodes"].eq(2).all()
    assert ((table["clean"] >= 1) & (table["clean"] <= 200)).all()
    assert (table["asymmetry"] >= 1).all()
    result = S.select_network(table, threshold=0)
    assert result["selected_seed"] in set(table["seed"])
    (run_dir / "selection.json").write_text(json.dumps(result))
    written = S.ship(run_dir, tmp_path / "models")
    assert [p.name for p in written][0] == "cartpole_dqn.zip"
    source = run_dir / f"seed_{result['selected_seed']:02d}" / "cartpole_dqn.zip"
    assert sha256_file(written[0]) == sha256_file(source)
    with pytest.raises(FileExistsError, match="--force"):
        S.ship(run_dir, tmp_path / "models")
    records = S.export_records(run_dir, tmp_path / "records")
    assert sorted(p.name for p in records) == sorted(S.RECORDS)
    assert json.loads(records[-1].read_text())["selected_seed"] == result["selected_seed"]
    with pytest.raises(ValueError, match="lacks"):
        S.export_records(tmp_path / "records" / "nothing", tmp_path / "x")


def _expected_selection(df: pd.DataFrame, threshold: float) -> int:
    ok = [(row.noisy, row.seed) for row in df.itertuples() if row.clean >= threshold]
    ok.sort()
    return int(ok[(len(ok) - 1) // 2][1])


@pytest.mark.parametrize("n", [7, 8, 24])
def test_selection_rule_on_synthetic_tables(n: int) -> None:
    rng = np.random.default_rng(n)
    df = pd.DataFrame({
        "seed": rng.permutation(100)[:n],
        "clean": rng.choice([150.0, 195.0, 199.5, 200.0], size=n),
        "noisy": np.round(rng.uniform(100, 200, size=n)),  # rounding makes ties likely
    })
    df.loc[0, "clean"] = 200.0  # at least one eligible network
    result = S.select_network(df)
    assert result["selected_seed"] == _expected_selection(df, 195.0)
    eligible = df[df["clean"] >= 195]
    assert sorted(result["eligible_seeds"]) == sorted(eligible["seed"])
    chosen_noisy = df.loc[df["seed"] == result["selected_seed"], "noisy"].iloc[0]
    below = (eligible["noisy"] < chosen_noisy).sum()
    above = (eligible["noisy"] > chosen_noisy).sum()
    assert below <= len(eligible) // 2 and above <= len(eligible) // 2 + 1


def test_selection_rule_refuses_when_nothing_qualifies() -> None:
    df = pd.DataFrame({"seed": [0, 1], "clean": [150.0, 194.9], "noisy": [100.0, 120.0]})
    with pytest.raises(ValueError, match="selects none"):
        S.select_network(df)
    with pytest.raises(ValueError, match="lacks column"):
        S.select_network(df.drop(columns="noisy"))


def _tiny_net(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 4), nn.ReLU(), nn.Linear(4, 4), nn.ReLU(), nn.Linear(4, 2))


def test_diagnosis_matches_finite_differences() -> None:
    net = _tiny_net(0)
    states = np.random.default_rng(1).normal(0, 0.5, size=(64, 4)).astype(np.float32)
    values, grads = input_gradients(net, states)
    h = 1e-3
    x = torch.as_tensor(states, dtype=torch.float64)
    net64 = _tiny_net(0).double()
    fd = np.zeros_like(grads, dtype=np.float64)
    with torch.no_grad():
        for i in range(4):
            step = torch.zeros(4, dtype=torch.float64)
            step[i] = h
            fd[:, :, i] = ((net64(x + step) - net64(x - step)) / (2 * h)).numpy()
        q = net64(x).numpy()
    # Central differences straddle a ReLU kink only rarely; the bulk must agree closely.
    close = np.isclose(grads, fd, atol=1e-3).all(axis=(1, 2))
    assert close.mean() >= 0.9
    np.testing.assert_allclose(values, q, atol=1e-5)
    result = diagnose(net, states)
    sens = np.abs(fd[close]).sum(axis=2).mean(axis=0)
    got = np.abs(grads[close]).sum(axis=2).mean(axis=0)
    np.testing.assert_allclose(got, sens, rtol=1e-3)
    full = np.abs(grads).sum(axis=2).mean(axis=0)
    np.testing.assert_allclose(result["sensitivity"], full, rtol=1e-6)
    assert result["asymmetry"] == pytest.approx(full.max() / full.min())
    assert result["sensitivity_ratio"] == pytest.approx(full[0] / full[1])
    assert result["action_gap"] == pytest.approx(np.median(np.abs(q[:, 0] - q[:, 1])), abs=1e-5)
    assert sum(result["action_share"]) == pytest.approx(1.0)


def test_nominal_states_start_from_the_sweep_initial_states() -> None:
    net = _tiny_net(2)
    states = nominal_states(net, seeds=(100,), episodes_per_seed=3)
    inits = np.random.default_rng(100).uniform(-0.05, 0.05, (3, 4)).astype(np.float32)
    np.testing.assert_allclose(states[0], inits[0])
    assert 3 <= len(states) <= 600
    with pytest.raises(ValueError, match="episodes_per_seed"):
        nominal_states(net, episodes_per_seed=0)


def test_greedy_states_are_gymnasiums_cartpole_played_step_by_step() -> None:
    """The batched play visits what gymnasium's own CartPole-v1 visits, episode by episode."""
    net = _tiny_net(3)
    states, ties = greedy_states(net, seeds=(100, 101), episodes_per_seed=3)
    double = copy.deepcopy(net).double()
    env = gym.make("CartPole-v1", max_episode_steps=200)
    expected = []
    for seed in (100, 101):
        for init in np.random.default_rng(seed).uniform(-0.05, 0.05, (3, 4)):
            env.reset(seed=0)
            env.unwrapped.state = init.copy()
            obs, done = init.astype(np.float32), False
            while not done:
                expected.append(obs)
                with torch.no_grad():
                    action = int(double(torch.as_tensor(obs, dtype=torch.float64)).argmax())
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
    # Exact on any CPU: both envs run gymnasium's same float64 formulas through the same numpy
    # ufuncs (elementwise, so a batch of N rounds each episode as a batch of 1 does), and the
    # actions are discrete (float64 decisions, none of them a near tie).
    assert ties == 0
    np.testing.assert_array_equal(states, np.asarray(expected, dtype=np.float32))


EPS = (0.005, 0.01, 0.02, 0.05, 0.1)


def _synthetic_table(n: int, seed: int = 0) -> tuple[pd.DataFrame, dict[int, dict[str, float]]]:
    """Per-network rows as the evaluation will write them, and the truth they were built from."""
    rng = np.random.default_rng(seed)
    rows, truth = [], {}
    for net in range(n):
        nominal = float(rng.uniform(190, 200))
        noisy = float(nominal - rng.uniform(0, 60)) if net else nominal  # network 0: no loss
        asym = float(rng.uniform(1, 3))
        truth[net] = {"nominal": nominal, "noisy": noisy, "asymmetry": asym}
        info = {"asymmetry": asym, "action_gap": float(rng.uniform(0, 0.2))}
        for kind in ("scalar", "scaled"):
            rows.append({"seed": net, "perturbation": "none", "eps_kind": kind, "eps": 0.0,
                         "reward_mean": nominal, "reward_lo": nominal - 1,
                         "reward_hi": nominal + 1, **info})
            rows.append({"seed": net, "perturbation": "uniform", "eps_kind": kind, "eps": 0.0,
                         "reward_mean": noisy, "reward_lo": noisy - 3, "reward_hi": noisy + 3,
                         **info})
            for eps in EPS:
                carrl = float(rng.uniform(noisy - 30, 200))
                truth[net][(kind, eps)] = carrl
                rows.append({"seed": net, "perturbation": "uniform", "eps_kind": kind,
                             "eps": eps, "reward_mean": carrl, "reward_lo": carrl - 3,
                             "reward_hi": carrl + 3, **info})
    return pd.DataFrame(rows), truth


def test_distribution_summaries_on_a_synthetic_table() -> None:
    table, truth = _synthetic_table(12)
    long = recovery_table(table)
    assert len(long) == 12 * 2 * len(EPS)
    for row in long.itertuples():
        t = truth[row.seed]
        loss = t["nominal"] - t["noisy"]
        expected = (t[(row.eps_kind, row.eps)] - t["noisy"]) / loss if loss >= 1 else np.nan
        np.testing.assert_allclose(row.recovery, expected, equal_nan=True)

    nets = per_network(table, "scalar")
    assert list(nets["seed"]) == list(range(12))
    for row in nets.itertuples():
        carrl = {eps: truth[row.seed][("scalar", eps)] for eps in EPS}
        assert row.best_carrl == max(carrl.values())
        assert row.best_eps == max(carrl, key=carrl.get)
        assert row.carrl_paper == carrl[0.05]

    rec = nets["recovery_paper"].to_numpy()
    defined = rec[~np.isnan(rec)]
    k, n = int((defined >= 0.5).sum()), len(defined)
    frac = recovery_fraction(nets)
    assert (frac["k"], frac["n"], frac["excluded"]) == (k, n, 1)
    alpha = 0.05  # Clopper-Pearson from the beta quantiles, independently of binomtest
    lo = stats.beta.ppf(alpha / 2, k, n - k + 1) if k > 0 else 0.0
    hi = stats.beta.ppf(1 - alpha / 2, k + 1, n - k) if k < n else 1.0
    np.testing.assert_allclose(frac["ci"], [lo, hi], rtol=1e-6)

    medians = median_recovery(long)
    for row in medians.itertuples():
        values = long[(long["eps_kind"] == row.eps_kind) & (long["eps"] == row.eps)]["recovery"]
        assert row.median == pytest.approx(np.nanmedian(values))
        assert row.n == values.notna().sum()

    corr = recovery_correlation(nets)
    ok = nets.dropna(subset=["recovery_paper"])
    ranks = [stats.rankdata(ok[c]) for c in ("asymmetry", "recovery_paper")]
    assert corr["n"] == len(ok)
    assert corr["rho"] == pytest.approx(np.corrcoef(*ranks)[0, 1])

    summary = distribution_summary(table)
    json.dumps(summary)
    assert set(summary["kinds"]) == {"scalar", "scaled"}
    assert summary["kinds"]["scalar"]["recovers_half"]["k"] == k


def test_distribution_rejects_bad_tables() -> None:
    table, _ = _synthetic_table(3)
    with pytest.raises(ValueError, match="lacks columns"):
        recovery_table(table.drop(columns="eps_kind"))
    with pytest.raises(ValueError, match="unknown eps_kind"):
        recovery_table(table.assign(eps_kind="vector"))
    bad = table.copy()
    bad.loc[(bad["perturbation"] == "none") & (bad["eps_kind"] == "scaled"), "reward_mean"] = 1.0
    with pytest.raises(ValueError, match="disagree"):
        recovery_table(bad)
    with pytest.raises(ValueError, match="eps = 0.07"):
        per_network(table, paper_eps=0.07)


def test_parse_seeds_and_cli_help() -> None:
    assert S.parse_seeds("0-3,8,2") == [0, 1, 2, 3, 8]
    for bad in ("3-1", "a", "-2"):
        with pytest.raises(ValueError, match="seeds must"):
            S.parse_seeds(bad)
    for argv in (["--help"], ["train", "--help"], ["select", "--help"], ["summarize", "--help"]):
        with pytest.raises(SystemExit) as exit_info:
            S.main(argv)
        assert exit_info.value.code == 0


def test_study_config_from_a_search_record(tmp_path: Path) -> None:
    record = {
        "best": {"number": 3, "value": 150.0,
                 "params": {"learning_rate": 3e-3, "train_freq": 16, "gamma": 0.98}},
        "settings": {"base": "cartpole", "steps": 1234, "select_every": 500,
                     "select_episodes": 3},
    }
    path = tmp_path / "search.json"
    path.write_text(json.dumps(record))
    config, source = S.study_config(path)
    assert config.total_timesteps == 1234 and config.select_every == 500
    assert config.dqn["learning_rate"] == 3e-3 and config.dqn["gradient_steps"] == 8
    assert source["trial"] == 3 and source["sha256"] == sha256_file(path)
    path.write_text(json.dumps({**record, "best": None}))
    with pytest.raises(ValueError, match="no completed best trial"):
        S.study_config(path)


def test_summarize_cli_writes_the_summary(tmp_path: Path) -> None:
    table, _ = _synthetic_table(5, seed=3)
    table.to_csv(tmp_path / "results.csv", index=False)
    assert S.main(["summarize", str(tmp_path / "results.csv"), "--out",
                   str(tmp_path / "summary.json")]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads(json.dumps(distribution_summary(table)))


def test_correlation_interval_and_point_columns() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(size=30)
    nets = pd.DataFrame({"asymmetry": x, "recovery_paper": -x + rng.normal(0, 0.5, 30)})
    corr = recovery_correlation(nets)
    rho, n = corr["rho"], corr["n"]
    half = stats.norm.ppf(0.975) * np.sqrt((1 + rho**2 / 2) / (n - 3))
    np.testing.assert_allclose(corr["ci"], np.tanh(np.arctanh(rho) + np.array([-half, half])))
    assert corr["ci"][0] < rho < corr["ci"][1] < 0
    assert np.isnan(recovery_correlation(nets.iloc[:3])["ci"]).all()
    constant = nets.assign(asymmetry=1.0)
    assert np.isnan(recovery_correlation(constant)["rho"])
    # Per-point columns (n, balanced, magnitude) are not carried as network constants.
    table, _ = _synthetic_table(3)
    table = table.assign(n=500, balanced=np.linspace(0, 1, len(table)), magnitude=0.25)
    long = recovery_table(table)
    assert not {"n", "balanced", "magnitude"} & set(long.columns)
    assert {"asymmetry", "action_gap"} <= set(per_network(table).columns)


def test_tuned_config_is_the_shipped_search_and_selection() -> None:
    searched, _ = S.study_config(S.DATA_DIR / "search.json")
    tuned = get_config("cartpole")
    for field in ("dqn", "net_arch", "total_timesteps", "select_every", "select_episodes"):
        assert getattr(tuned, field) == getattr(searched, field), field
    recorded = S.load_study_config(S.DATA_DIR)
    assert recorded.dqn == tuned.dqn
    selection = json.loads((S.DATA_DIR / "selection.json").read_text())
    assert tuned.seed == selection["selected_seed"]
    networks = pd.read_csv(S.DATA_DIR / "networks.csv")
    assert S.select_network(networks)["selected_seed"] == selection["selected_seed"]
