"""carrl.train: smoke training runs, reproducibility, the shipped models and their cards."""

from __future__ import annotations

import csv
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from carrl import train as T
from carrl.networks import linear_relu_layers

SMOKE_STEPS = 1_500


def _smoke_config() -> T.TrainConfig:
    """The CartPole config, short: learning starts early and selection runs twice."""
    base = T.get_config("cartpole")
    return replace(
        base,
        dqn={**base.dqn, "learning_starts": 200, "train_freq": 64, "gradient_steps": 8},
        select_every=700,
        select_episodes=2,
    )


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory: pytest.TempPathFactory) -> list[T.TrainResult]:
    """Two runs with the same seed and one with another, in separate folders."""
    root = tmp_path_factory.mktemp("train")
    config = _smoke_config()
    return [
        T.train(config, seed=seed, steps=SMOKE_STEPS, out=root / name)
        for name, seed in (("a", 3), ("b", 3), ("c", 4))
    ]


def _weights(path: Path) -> list[torch.Tensor]:
    return [t for pair in linear_relu_layers(T.load_model(path)) for t in pair]


def test_smoke_run_writes_loadable_model_log_and_record(smoke_runs: list[T.TrainResult]) -> None:
    result = smoke_runs[0]
    assert result.model_path.name == "cartpole_dqn.zip"
    model = T.load_model(result.model_path)
    assert model.num_timesteps >= SMOKE_STEPS
    assert [tuple(w.shape) for w, _ in linear_relu_layers(model)] == [(4, 4), (4, 4), (2, 4)]

    with result.log_path.open() as handle:
        rows = list(csv.DictReader(handle))
    assert rows, "no training episode logged"
    assert set(T.EpisodeLog.FIELDS) <= set(rows[0])
    lengths = [int(r["length"]) for r in rows]
    rewards = [float(r["reward"]) for r in rows]
    assert lengths == [int(r) for r in rewards]  # CartPole: +1 per step
    assert max(lengths) <= T.CARTPOLE_MAX_STEPS
    assert sum(lengths) <= result.total_timesteps
    assert int(rows[-1]["timesteps"]) <= result.total_timesteps

    record = json.loads(result.record_path.read_text())
    assert record["seed"] == 3
    assert record["total_timesteps"] == result.total_timesteps
    assert record["config"]["net_arch"] == [4, 4]
    assert record["steps_per_s"] > 0
    selection = record["selection"]
    assert [step for step, _ in selection["history"]][-1] == result.total_timesteps
    assert selection["best_step"] in [step for step, _ in selection["history"]]


def test_same_seed_same_final_weights(smoke_runs: list[T.TrainResult]) -> None:
    first, again, other = (_weights(r.model_path) for r in smoke_runs)
    assert all(torch.equal(x, y) for x, y in zip(first, again, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(first, other, strict=True))
    log_a = smoke_runs[0].log_path.read_text()
    assert log_a == smoke_runs[1].log_path.read_text()


def test_selection_keeps_the_best_scoring_checkpoint(tmp_path: Path) -> None:
    config = _smoke_config()
    result = T.train(config, seed=5, steps=SMOKE_STEPS, out=tmp_path)
    record = json.loads(result.record_path.read_text())["selection"]
    scores = dict((step, score) for step, score in record["history"])
    assert record["best_score"] == max(scores.values())
    model = T.load_model(result.model_path)
    assert T.selection_score(model, config, config.select_episodes) == record["best_score"]


def test_no_sb3_tmp_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """SB3 makes /tmp/SB3-<time> per learn() unless its logger is replaced; ours is."""
    fake_tmp = tmp_path / "tmp"
    fake_tmp.mkdir()
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(fake_tmp))
    T.train(_smoke_config(), seed=0, steps=300, out=tmp_path / "out")
    assert list(fake_tmp.iterdir()) == []
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "cartpole_dqn.zip",
        "cartpole_dqn_training.json",
        "cartpole_dqn_training_log.csv",
    ]


def test_cli_trains_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert T.main(["cartpole", "--steps", "300", "--seed", "1", "--out", str(tmp_path)]) == 0
    assert "cartpole" in capsys.readouterr().out
    assert json.loads((tmp_path / "cartpole_dqn_training.json").read_text())["seed"] == 1


# ---------------------------------------------------------------------------- bad input


def test_unknown_config_name() -> None:
    with pytest.raises(ValueError, match="unknown training config 'pong'.*cartpole"):
        T.get_config("pong")
    with pytest.raises(ValueError, match="unknown training config"):
        T.train("pong", steps=10)
    with pytest.raises(SystemExit):
        T.main(["pong"])


@pytest.mark.parametrize("steps", [0, -5, 2.5, True])
def test_bad_steps(steps: object) -> None:
    with pytest.raises(ValueError, match="steps"):
        T.train("cartpole", steps=steps)  # type: ignore[arg-type]


def test_bad_seed() -> None:
    with pytest.raises(ValueError, match="seed"):
        T.train("cartpole", seed=-1, steps=10)


def test_missing_model_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="model file not found"):
        T.load_model(tmp_path / "nothing.zip")
    with pytest.raises(FileNotFoundError, match="known config names"):
        T.load_model("cart-pole")


def test_missing_shipped_model(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(T, "MODELS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="python -m carrl.train cartpole"):
        T.load_model("cartpole")


def test_corrupt_model_file(tmp_path: Path, smoke_runs: list[T.TrainResult]) -> None:
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"this is not a zip archive")
    with pytest.raises(ValueError, match="not an SB3 model archive"):
        T.load_model(garbage)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(smoke_runs[0].model_path.read_bytes()[:2000])
    with pytest.raises(ValueError, match="garbage|truncated|not an SB3|not a loadable"):
        T.load_model(truncated)
    with pytest.raises(TypeError, match="config name or a path"):
        T.load_model(42)  # type: ignore[arg-type]


def test_truncated_zip_keeps_central_directory(tmp_path: Path) -> None:
    """A valid zip whose members are not an SB3 model: ValueError, not a KeyError deep in SB3."""
    import zipfile

    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("hello.txt", "not a model")
    with pytest.raises(ValueError, match="not a loadable SB3 DQN model"):
        T.load_model(path)


# ---------------------------------------------------------------------------- shipped models

PAPER_ARCH = {"cartpole": (4, [4, 4], 2), "collision-avoidance": (11, [64, 64], 11)}


@pytest.mark.parametrize("name", sorted(PAPER_ARCH))
def test_shipped_model_has_paper_architecture(name: str) -> None:
    n_in, hidden, n_out = PAPER_ARCH[name]
    model = T.load_model(name)
    shapes = [tuple(w.shape) for w, _ in linear_relu_layers(model)]
    dims = [n_in, *hidden, n_out]
    assert shapes == [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
    assert type(model.policy).__name__ == "DQNPolicy"  # plain MlpPolicy, non-dueling
    assert np.isclose(model.gamma, T.get_config(name).dqn["gamma"])


def test_bench_compares_single_and_batched_env() -> None:
    result = T.bench("collision-avoidance", steps=160)
    assert result["n_envs_batched"] == T.get_config("collision-avoidance").n_envs > 1
    assert result["single_steps_per_s"] > 0 and result["batched_steps_per_s"] > 0
    assert np.isclose(
        result["speedup"], result["batched_steps_per_s"] / result["single_steps_per_s"], rtol=0.02
    )


# ---------------------------------------------------------------------------- model cards


def _card(name: str) -> dict:
    return json.loads((T.MODELS_DIR / f"{T.get_config(name).stem}.json").read_text())


@pytest.mark.parametrize("name", sorted(PAPER_ARCH))
def test_card_describes_the_shipped_file(name: str) -> None:
    import hashlib
    from dataclasses import asdict

    card = _card(name)
    stem = T.get_config(name).stem
    model_path = T.MODELS_DIR / f"{stem}.zip"
    assert card["sha256"] == hashlib.sha256(model_path.read_bytes()).hexdigest()
    assert card["config"] == json.loads(json.dumps(asdict(T.get_config(name))))
    assert card["training"]["seed"] == T.get_config(name).seed
    assert (T.MODELS_DIR / f"{stem}.md").read_text() == T.render_card(card)
    assert (T.MODELS_DIR / f"{stem}_training_log.csv").is_file()
    assert card["evaluation"]["seeds"] == [0, 1, 2, 3, 4]
    assert card["evaluation"]["episodes_per_seed"] == 100


def _recompute(name: str, perturbation: str, magnitude: float, eps: float, episodes: int):
    from carrl.evaluate import sweep

    grid = T.CARD_EVALUATION[name]
    return sweep(
        T.MODELS_DIR / f"{T.get_config(name).stem}.zip",
        grid["env_id"],
        [eps],
        [(perturbation, magnitude)],
        seeds=(0,),
        episodes_per_seed=episodes,
        cache=False,
        progress=False,
    )


@pytest.mark.parametrize("name", sorted(PAPER_ARCH))
def test_card_nominal_numbers_recomputed_exactly(name: str) -> None:
    """No perturbation, eps = 0 is deterministic: seed 0's mean must match the card exactly."""
    card = _card(name)
    point = T.find_point(card, "none", 0.0, 0.0)
    df = _recompute(name, "none", 0.0, 0.0, card["evaluation"]["episodes_per_seed"])
    for metric in T.CARD_METRICS:
        assert df[metric].astype(float).mean() == pytest.approx(point[metric]["per_seed"]["0"])


@pytest.mark.parametrize("name", sorted(PAPER_ARCH))
def test_card_perturbed_numbers_agree_within_confidence(name: str) -> None:
    """A small fresh sample (seed 0, 20 episodes) under the card's perturbation, for the nominal
    DQN and the largest CARRL eps, lies within 4 standard errors of the card's means."""
    card = _card(name)
    grid = T.CARD_EVALUATION[name]
    kind, magnitudes = next((k, m) for k, m in grid["perturbations"].items() if k != "none")
    n = 20
    for eps in (0.0, max(grid["eps_values"])):
        point = T.find_point(card, kind, magnitudes[0], eps)
        df = _recompute(name, kind, magnitudes[0], eps, n)
        for metric in T.CARD_METRICS:
            values = df[metric].astype(float)
            scale = 200.0 if name == "cartpole" else 1.25  # metric range, for a floor on std
            if metric != "reward":
                scale = 1.0
            std = max(point[metric]["std"], 0.05 * scale)
            assert abs(values.mean() - point[metric]["mean"]) <= 4 * std / np.sqrt(n), (
                f"{metric} at eps={eps}: sample {values.mean():.3f}, card {point[metric]['mean']}"
            )
