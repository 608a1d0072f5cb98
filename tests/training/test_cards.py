"""carrl.training.cards: the shipped cards describe the shipped files; cards are rewritten."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pandas as pd
import pytest

from carrl import models as M
from carrl.experiments import results as R
from carrl.experiments.sweep import sweep
from carrl.io import sha256_file
from carrl.training import cards as C
from carrl.training.train import get_config, train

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
    assert card["evaluation"]["episodes_per_seed"] == C.card_episodes(name)
    # highway: 50 per point; MinAtar: 100 per point (its curves are the shipped rows)
    assert C.card_episodes(name) == {"highway": 10, "minatar-breakout": 20}.get(name, 100)


def _card_rows_from_shipped_highway(config) -> pd.DataFrame:
    """The card's sweep rows, taken from the shipped highway table (same episodes, same code)."""
    iso = R.RESULTS["highway"].sweeps["iso"]
    for key in ("domain", "method", "p", "sensor", "env", "pgd_steps"):
        assert getattr(config, key) == getattr(R.RESULTS["highway"].configs()["iso"], key)
    assert set(config.eps) <= set(iso["eps"])
    rows = R.load_results("highway")[0]
    keep = (rows["sweep"] == "iso") & rows["eps"].isin(config.eps) \
        & rows["seed"].isin(config.seeds) & (rows["episode"] < config.episodes) \
        & pd.Series(list(zip(rows["perturbation"], rows["magnitude"], strict=True)),
                    index=rows.index).isin(config.perturbations)
    df = rows[keep].drop(columns="sweep")
    assert len(df) == config.n_episodes
    order = {pair: i for i, pair in enumerate(config.perturbations)}
    df = df.assign(_o=[order[(k, m)] for k, m in zip(df.perturbation, df.magnitude,
                                                       strict=True)])
    return df.sort_values(["_o", "eps", "seed", "episode"]).drop(columns="_o").reset_index(
        drop=True)


TRAINING_FIELDS = ("env", "net_arch", "total_timesteps", "dqn", "n_envs", "env_kwargs",
                   "select_every", "select_episodes")
"""What decides what a training run trains (the notes and the base seed do not)."""


@pytest.mark.parametrize("name", NAMES)
def test_the_card_s_training_section_is_the_training_record(name: str) -> None:
    """The card quotes the record; the record's settings are the model's config, field by field
    (a setting a record leaves implicit would be read with today's default, not the one the
    run had)."""
    card = _card(name)
    record = json.loads(M.shipped(name).files().record.read_text())
    assert card["training"] == record
    trained, config = record["config"], card["config"]
    for field in TRAINING_FIELDS:
        assert trained[field] == config[field], field
    assert record["seed"] == config["seed"]


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_every_card_number_is_recomputed(name: str) -> None:
    """Every point of the card (all perturbations, eps, opponents; means, intervals, standard
    deviations, per-seed means) equals a fresh sweep of the shipped file, by
    carrl.experiments.compare's rule (counts exactly, floats within their rounding): a number edited
    by hand, or computed by other code, fails here.

    The highway card's episodes (eps 0, no noise and 4 m of noise, 10 per seed) are the first
    episodes of the shipped highway rows' iso sweep, whose live recomputation
    (tests/experiments/test_results.py) verifies them: the card is recomputed from those rows, which
    saves highway-env's 100 slow episodes here."""
    if name == "minatar-breakout":
        pytest.importorskip("minatar", reason="pip install carrl[minatar]")
    card = _card(name)
    evaluation = card["evaluation"]
    config = C.card_config(name, M.shipped(name).files().model, evaluation["seeds"],
                           evaluation["episodes_per_seed"])
    if name == "highway":
        df = _card_rows_from_shipped_highway(config)
    else:
        df = sweep(config, cache=False, progress=False)
    comparison = C.verify_card(card, df)
    assert comparison.ok, comparison.message()
    assert comparison.values > 100 * len(evaluation["points"]) / 10
    assert comparison.tie_divergent == 0 and comparison.ties == 0  # float64 decisions
    edited = json.loads(json.dumps(card))
    edited["evaluation"]["points"][-1]["reward"]["mean"] += 1e-9  # far above float64 rounding
    assert not C.verify_card(edited, df).ok


@pytest.mark.parametrize("name", NAMES)
def test_quality_bar_lines_come_from_the_card(name: str) -> None:
    card = _card(name)
    edited = json.loads(json.dumps(card))
    point = C.find_point(edited, "none", 0.0, 0.0)
    point["collided"]["mean"] = 0.0  # a number changed in the JSON changes the markdown
    point["reward"]["mean"] += 1.0
    assert C.render_card(edited) != C.render_card(card)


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
    df = sweep(C.card_config("cartpole", files.model, (0,), 2), cache=False, progress=False)
    assert C.verify_card(card, df).ok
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
