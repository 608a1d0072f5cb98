"""carrl.cards: the shipped cards describe the shipped files; a card is rewritten from a model."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from carrl import cards as C
from carrl import models as M
from carrl.evaluate import sweep
from carrl.io import sha256_file
from carrl.train import get_config, train

NAMES = sorted(M.SHIPPED)
BENCHMARK = {
    "steps": 100,
    "n_envs_batched": 8,
    "single_steps_per_s": 500.0,
    "batched_steps_per_s": 1000.0,
    "speedup": 2.0,
}


def _card(name: str) -> dict:
    return json.loads(M.shipped(name).files().card.read_text())


@pytest.mark.parametrize("name", NAMES)
def test_card_describes_the_shipped_file(name: str) -> None:
    card = _card(name)
    files = M.shipped(name).files()
    assert card["sha256"] == sha256_file(files.model)
    assert card["config"] == json.loads(json.dumps(asdict(get_config(name))))
    assert card["training"]["seed"] == get_config(name).seed
    markdown = files.card_markdown.read_text()
    assert markdown == C.render_card(card)
    assert "issue" not in markdown.lower()
    assert files.log.is_file()
    assert card["evaluation"]["seeds"] == [0, 1, 2, 3, 4]
    assert card["evaluation"]["episodes_per_seed"] == 100


def _recompute(name: str, perturbation: str, magnitude: float, eps: float, episodes: int):
    grid = C.CARD_EVALUATION[name]
    return sweep(
        M.shipped(name).files().model,
        grid["env_id"],
        [eps],
        [(perturbation, magnitude)],
        seeds=(0,),
        episodes_per_seed=episodes,
        cache=False,
        progress=False,
    )


@pytest.mark.parametrize("name", NAMES)
def test_card_nominal_numbers_recomputed_exactly(name: str) -> None:
    """No perturbation, eps = 0 is deterministic: seed 0's mean must match the card exactly."""
    card = _card(name)
    point = C.find_point(card, "none", 0.0, 0.0)
    df = _recompute(name, "none", 0.0, 0.0, card["evaluation"]["episodes_per_seed"])
    for metric in C.CARD_METRICS:
        assert df[metric].astype(float).mean() == pytest.approx(point[metric]["per_seed"]["0"])


@pytest.mark.parametrize("name", NAMES)
def test_card_perturbed_numbers_agree_within_confidence(name: str) -> None:
    """A small fresh sample (seed 0, 20 episodes) under the card's perturbation, for the nominal
    DQN and the largest CARRL eps, lies within 4 standard errors of the card's means."""
    card = _card(name)
    grid = C.CARD_EVALUATION[name]
    kind, magnitudes = next((k, m) for k, m in grid["perturbations"].items() if k != "none")
    n = 20
    for eps in (0.0, max(grid["eps_values"])):
        point = C.find_point(card, kind, magnitudes[0], eps)
        df = _recompute(name, kind, magnitudes[0], eps, n)
        for metric in C.CARD_METRICS:
            values = df[metric].astype(float)
            scale = 200.0 if name == "cartpole" else 1.25  # metric range, for a floor on std
            if metric != "reward":
                scale = 1.0
            std = max(point[metric]["std"], 0.05 * scale)
            assert abs(values.mean() - point[metric]["mean"]) <= 4 * std / np.sqrt(n), (
                f"{metric} at eps={eps}: sample {values.mean():.3f}, card {point[metric]['mean']}"
            )


def test_ship_then_card_makes_the_shipped_name_load_again(shipped_copy: Path) -> None:
    """The release cycle on a copy of the package data: retrain over it, re-card, load."""
    train("cartpole", seed=1, steps=300, ship=True)
    with pytest.raises(ValueError, match="does not match its card"):
        M.load_model("cartpole")
    markdown = C.write_card("cartpole", seeds=(0,), episodes_per_seed=2, benchmark=BENCHMARK)
    files = M.shipped("cartpole").files()
    assert markdown == files.card_markdown
    M.load_model("cartpole")
    card = json.loads(files.card.read_text())
    assert card["sha256"] == sha256_file(files.model)
    assert card["training"]["seed"] == 1 and card["benchmark"] == BENCHMARK
    assert markdown.read_text() == C.render_card(card)
    assert "Speed-up of the batched env: 2.00 x" in markdown.read_text()
    # The card's numbers are those of a sweep of the new file (seed 0, 2 episodes per point).
    grid = C.CARD_EVALUATION["cartpole"]
    df = sweep(files.model, grid["env_id"], grid["eps_values"], grid["perturbations"],
               seeds=(0,), episodes_per_seed=2, cache=False, progress=False)
    means = df.groupby(["perturbation", "magnitude", "eps"])["reward"].mean()
    for (kind, magnitude, eps), mean in means.items():
        assert C.find_point(card, kind, magnitude, eps)["reward"]["mean"] == pytest.approx(mean)
    # Re-rendering the markdown alone reproduces it from the JSON.
    markdown.write_text("edited by hand")
    assert C.render_markdown("cartpole").read_text() == C.render_card(card)


def test_bad_benchmark_and_missing_card(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="benchmark lacks"):
        C.write_card("cartpole", tmp_path, benchmark={"steps": 1})
    with pytest.raises(TypeError, match="mapping"):
        C.write_card("cartpole", tmp_path, benchmark=[1, 2])  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match="carrl card cartpole"):
        C.render_markdown("cartpole", tmp_path)
    with pytest.raises(ValueError, match="unknown"):
        C.write_card("pong", tmp_path)
