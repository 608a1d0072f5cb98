"""carrl.study.evaluate and .results: every network at the protocol, shipped and verified."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from nets import tiny_cartpole_config  # tests/nets.py

from carrl.certify.network import q_network
from carrl.experiments.cache import weights_digest
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.models import load_model
from carrl.models import shipped as shipped_model
from carrl.study import evaluate as E
from carrl.study import run as S
from carrl.study.diagnosis import carrl_switches, noisy_states
from carrl.study.distribution import RESULT_COLUMNS, distribution_summary, per_network
from carrl.study.results import (
    StudyResultsMismatch,
    check_table,
    load_study,
    replay,
    study_position,
)
from carrl.training.train import get_config

TINY = E.EvalProtocol(seeds=(0,), episodes=3)  # what the CLI call below runs
POINTS = 2 * len(E.EVAL_EPS + (0,)) + len(E.EVAL_EPS + (0,))  # scalar none + noise, scaled


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two tiny networks, validated, selected and evaluated on 1 seed x 3 episodes."""
    folder = tmp_path_factory.mktemp("study-eval")
    S.train_networks(tiny_cartpole_config(300), [0, 1], folder, workers=1, progress=False)
    S.validate_networks(folder, episodes_per_seed=2, progress=False)
    assert S.main(["select", "--run-dir", str(folder), "--threshold", "0"]) == 0
    assert S.main(["evaluate", "--run-dir", str(folder), "--episodes", "3", "--eval-seeds", "0",
                   "--no-progress"]) == 0
    return folder


@pytest.mark.slow
def test_evaluate_writes_the_expected_table(run_dir: Path) -> None:
    table = pd.read_csv(run_dir / "evaluation.csv")
    episodes = pd.read_parquet(run_dir / "evaluation_episodes.parquet")
    record = json.loads((run_dir / "evaluation.json").read_text())
    assert set(RESULT_COLUMNS) <= set(table.columns)
    assert len(table) == 2 * POINTS and table["n"].eq(3).all()
    assert len(episodes) == 2 * POINTS * 3
    assert record["protocol"] == TINY.record()
    selected = json.loads((run_dir / "selection.json").read_text())["selected_seed"]
    assert table.loc[table["selected"], "seed"].unique().tolist() == [selected]
    for seed in (0, 1):
        model = run_dir / f"seed_{seed:02d}" / "cartpole_dqn.zip"
        net_record = record["networks"][str(seed)]
        assert net_record["weights_sha256"] == weights_digest(load_model(model))
        scale = np.array(net_record["eps_scale"])
        assert scale.mean() == pytest.approx(1.0) and (scale >= 0).all()
        rows = table[table["seed"] == seed]
        assert rows["eps_scale_pole_angle"].nunique() == 1
        # Each point's mean is that of an independent sweep of the same episodes.
        for kind, config in (
            ("scalar", SweepConfig(str(model), "cartpole", eps=(0.0, 0.05),
                                   perturbations={"none": [0.0], "uniform": [0.25]},
                                   seeds=(0,), episodes=3)),
            ("scaled", SweepConfig(str(model), "cartpole", eps=(0.05,),
                                   perturbations={"uniform": [0.25]}, seeds=(0,), episodes=3,
                                   eps_scale=tuple(scale))),
        ):
            fresh = sweep(config, cache=False, progress=False)
            for (pert, eps), group in fresh.groupby(["perturbation", "eps"]):
                (mean,) = rows[(rows["eps_kind"] == kind) & (rows["perturbation"] == pert)
                               & np.isclose(rows["eps"], eps)]["reward_mean"]
                assert mean == pytest.approx(group["reward"].mean())
    # The distribution functions take the table as written.
    summary = distribution_summary(table)
    assert set(summary["kinds"]) == {"scalar", "scaled"}


@pytest.mark.slow  # the module's slow fixture
def test_evaluate_resumes_per_network(run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = (run_dir / "evaluation.csv").read_text()

    def fail(*args, **kwargs):
        raise AssertionError("an evaluated network was evaluated again")

    monkeypatch.setattr(E, "evaluate_network", fail)
    table = E.evaluate_networks(run_dir, TINY, progress=False)
    assert table.to_csv(index=False) == before
    with pytest.raises(ValueError, match="not validated"):
        E.evaluate_networks(run_dir, TINY, progress=False, seeds=[7])


@pytest.fixture(scope="module")
def shipped(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("shipped-study")
    names = {p.name for p in S.export_records(run_dir, folder)}
    assert set(E.EVAL_RECORDS) <= names
    return folder


@pytest.mark.slow
def test_verification_passes_on_fresh_files_and_catches_tampering(shipped: Path,
                                                                   tmp_path: Path) -> None:
    results = load_study(shipped)
    assert check_table(results).rows == 2 * POINTS
    report = replay(results, [0, 1], episodes=2, diagnosis=True)
    assert report["episodes"].eq(POINTS * 2).all() and report["differ"].eq(0).all()

    edited = tmp_path / "edited"
    shutil.copytree(shipped, edited)
    table = pd.read_csv(edited / "evaluation.csv")
    row = table.index[(table["seed"] == 1) & (table["perturbation"] == "uniform")][0]
    table.loc[row, "reward_mean"] += 1.0
    table.to_csv(edited / "evaluation.csv", index=False)
    with pytest.raises(StudyResultsMismatch, match="seed=1.*reward_mean.*carrl.study evaluate"):
        check_table(load_study(edited))

    shutil.copy(shipped / "evaluation.csv", edited / "evaluation.csv")
    episodes = pd.read_parquet(edited / "evaluation_episodes.parquet")
    hit = episodes.index[(episodes["seed"] == 0) & (episodes["eval_seed"] == 0)
                         & (episodes["episode"] == 1)][0]
    episodes.loc[hit, "reward"] += 1
    episodes.to_parquet(edited / "evaluation_episodes.parquet", index=False)
    tampered = load_study(edited)
    with pytest.raises(StudyResultsMismatch, match="table"):
        check_table(tampered)
    with pytest.raises(StudyResultsMismatch, match=r"eval_seed=0, episode=1\] reward"):
        replay(tampered, [0], episodes=2)
    replay(tampered, [1], episodes=2)  # the other network's episodes are intact

    weights = dict(np.load(shipped / "weights.npz"))
    weights["seed_00/w0"] = weights["seed_00/w0"] + 1e-3
    np.savez(edited / "weights.npz", **weights)
    with pytest.raises(StudyResultsMismatch, match="weights of network 0"):
        load_study(edited).network(0)


@pytest.mark.slow  # the module's slow fixture
def test_weights_round_trip_and_study_position(run_dir: Path, shipped: Path) -> None:
    results = load_study(shipped)
    for seed in (0, 1):
        model = run_dir / f"seed_{seed:02d}" / "cartpole_dqn.zip"
        net = results.network(seed)
        assert weights_digest(net) == weights_digest(q_network(load_model(model)))
    sha = results.network_record(1)["weights_sha256"]
    position = study_position(sha, shipped)
    assert position["seed"] == 1 and position["n_networks"] == 2
    nets = per_network(results.table, "scalar")
    for key, column in (("nominal", "nominal"), ("carrl_paper_eps", "carrl_paper")):
        q = position["quantities"][key]
        assert q["value"] == nets.set_index("seed").loc[1, column]
        assert q["below"] + q["above"] <= q["n"] - 1
    assert study_position("0" * 64, shipped) is None
    assert study_position(sha, shipped / "nothing") is None


def test_protocol_and_scale_checks() -> None:
    with pytest.raises(ValueError, match="eps must be positive"):
        E.EvalProtocol(eps=(0.0, 0.05))
    with pytest.raises(ValueError, match="evaluation seeds"):
        E.EvalProtocol(scale_seeds=(0, 100))
    with pytest.raises(ValueError, match="subset"):
        E.subset(E.EvalProtocol(), (7,), 10)
    config = E.EvalProtocol().sweep_configs("cartpole", (2.0, 1.0, 0.5, 0.5))
    assert config["scalar"].eps == (0.0, *E.EVAL_EPS) and config["scalar"].eps_scale is None
    assert config["scaled"].eps_scale == (2.0, 1.0, 0.5, 0.5)
    assert config["scaled"].perturbations == (("uniform", 0.25),)


def test_noisy_states_and_carrl_switches() -> None:
    net = q_network(load_model("cartpole"))
    states = noisy_states(net, 0.25, (100,), 2)
    again = noisy_states(net, 0.25, (100,), 2)
    np.testing.assert_array_equal(states, again)  # seeded per episode key
    clean_start = np.random.default_rng(100).uniform(-0.05, 0.05, (2, 4))
    assert not np.allclose(states[0], clean_start[0])  # the first observation is noisy
    assert np.abs(states[0] - clean_start[0]).max() <= 0.25 + 1e-6
    with pytest.raises(ValueError, match="evaluation seeds"):
        noisy_states(net, 0.25, (0,), 2)
    none = carrl_switches(net, states, 0.0, [1.0, 2.0])
    assert none["switch_rate"] == 0 and np.isnan(none["switch_to_less_sensitive"])
    some = carrl_switches(net, states, 0.5, [1.0, 2.0])
    assert 0 < some["switch_rate"] <= 1 and 0 <= some["switch_to_less_sensitive"] <= 1


@pytest.mark.slow
def test_the_shipped_results_are_what_the_code_computes() -> None:
    """The shipped table from the shipped episodes; a part of the episodes rerun live; the
    shipped model is the selected network and its card's study section is recomputed."""
    results = load_study()
    table = check_table(results)
    assert table.ok and table.rows == len(results.table) and table.values > 10 * table.rows
    seed = results.selected_seed
    one = check_table(results, [seed])  # one network's rows, as the page's smoke run checks
    assert one.ok and one.rows == (results.table["seed"] == seed).sum() < table.rows
    with pytest.raises(ValueError, match="seeds must be some of the study's networks"):
        check_table(results, [99])
    assert get_config("cartpole").seed == seed
    report = replay(results, [seed, 0], eval_seeds=(1,), episodes=4)
    assert report["differ"].eq(0).all() and report["tie_divergent"].eq(0).all()
    assert (report["values"] == report["episodes"]).all()  # one reward per episode
    files = shipped_model("cartpole").files()
    record = results.network_record(seed)
    # the same weights (the study's archive of them differs in its zip timestamps)
    assert weights_digest(load_model("cartpole")) == record["weights_sha256"]
    card = json.loads(files.card.read_text())
    assert card["study"] == json.loads(json.dumps(study_position(record["weights_sha256"])))
    # The card's sweep and the study's evaluation are the same episodes: the same means.
    rows = results.table[(results.table["seed"] == seed)
                         & (results.table["eps_kind"] == "scalar")].set_index(
        ["perturbation", "eps"])
    for point in card["evaluation"]["points"]:
        mean = rows.loc[(point["perturbation"], point["eps"]), "reward_mean"]
        assert point["reward"]["mean"] == pytest.approx(mean, abs=1e-9)
