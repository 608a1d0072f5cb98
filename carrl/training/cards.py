"""Model cards: what each trained model is, how it was trained and how it scores, generated.

A card is a JSON file of numbers computed from the model archive (an evaluation sweep over the
card's grid, ``CARDS[name]``, with per-point means, bootstrap intervals and per-seed means) plus
its markdown rendering (``carrl.training.card_text``); nothing in it is typed by hand. The JSON
also records the archive's sha256, which ``carrl.models.load_model`` checks before it loads a
shipped model. A model that is one of the CartPole study's networks also gets the study's
selection rule and its place among the study's networks: the caller passes it
(``carrl.study.results.study_position``; ``carrl card`` does). ``carrl card NAME`` is the command
line (it cards a copy of a shipped model unless ``--ship``).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import stable_baselines3
import torch

from carrl.certify.network import linear_relu_layers
from carrl.certify.rounding import Tolerance, gamma
from carrl.domains import get_domain
from carrl.domains.cartpole.env import CARTPOLE_NOISE_SIGMA
from carrl.experiments.compare import TIES_COLUMN, Comparison, compare_records
from carrl.experiments.stats import summarize
from carrl.experiments.sweep import SweepConfig, row_tolerances, sweep
from carrl.io import atomic_write_text, ensure_writable, sha256_file
from carrl.models import ModelFiles, load_model, shipped, shipping_folder
from carrl.training.card_text import (
    PAPER_OPPONENTS,
    UNBLOCKED,
    CardSpec,
    cartpole_bar,
    collision_avoidance_bar,
    find_point,
    highway_bar,
    minatar_bar,
)
from carrl.training.card_text import render_card as render_with
from carrl.training.train import get_config, new_run_folder

__all__ = [
    "BENCHMARK_KEYS",
    "CARDS",
    "CARD_METRICS",
    "card_config",
    "card_episodes",
    "card_metrics",
    "card_points",
    "check_benchmark",
    "copy_of_shipped",
    "find_point",
    "render_card",
    "render_markdown",
    "verify_card",
    "write_card",
]

CARDS: dict[str, CardSpec] = {
    "cartpole": CardSpec(
        domain="cartpole", eps_values=(0.0, 0.01, 0.02, 0.05),
        perturbations={"none": [0.0], "uniform": [CARTPOLE_NOISE_SIGMA]}, bar=cartpole_bar,
        labels={"reached_goal": "balanced 200 %", "collided": "fell %"},
        rates="balanced and fell rates", digits=1),
    "collision-avoidance": CardSpec(
        domain="collision-avoidance", eps_values=(0.0, 0.05, 0.1, 0.15, 0.2),
        perturbations={"none": [0.0], "fgst": [0.23], "uniform": [0.55]},
        bar=collision_avoidance_bar,
        text=(" The paper's own test cases (seed file k, its first cases in order, the other "
              "agent's policy cycling with the case index). Noise and attacks move the other "
              "agent's sensed position (`carrl.domains.collision_avoidance.SENSED_POSITION`: "
              "`p_par`, `p_orth`, and the gap `dist_to_other` recomputed from them); CARRL's "
              "`eps` is the assumed position error in metres.")),
    "highway": CardSpec(
        domain="highway", eps_values=(0.0,),
        perturbations={"none": [0.0], "uniform": [4.0]}, bar=highway_bar,
        # 10 episodes per seed (50 per point, not the sweeps' 500): highway-env steps ~50
        # times per second; the CARRL curves are the shipped sweep rows (5 x 100 per point)
        episodes_per_seed=10,
        labels={"reached_goal": "survived 30 s %", "collided": "crashed %",
                "speed": "speed m/s"},
        rates="survival and crash rates", ship="make ship-highway",
        text=(" Ours, beyond the paper: episode e of seed s is the highway-env episode of reset "
              "seed `episode_seed(s, e)`; noise moves the other cars' sensed x and y "
              "(`carrl.domains.highway.env.SENSED_POSITIONS`, metres); crashed: the ego car hit "
              "another car, survived: it drove the 30 s without a crash; speed: the ego car's "
              "mean speed. The CARRL curves over eps, noise and attacks (5 x 100 episodes per "
              "point) are the shipped sweep rows of the highway notebook.")),
    "minatar-breakout": CardSpec(
        domain="minatar-breakout", eps_values=(0.0,),
        perturbations={"none": [0.0], "uniform": [0.2]}, bar=minatar_bar,
        # 20 episodes per seed (100 per point): the CARRL curves over eps, noise and attacks
        # (5 x 100 episodes per point) are the shipped sweep rows of the MinAtar page
        episodes_per_seed=20,
        labels={"reward": "score", "collided": "game over %",
                "reached_goal": "goal % (Breakout has none)"},
        rates="game-over rates", ship="carrl train minatar-breakout --ship",
        network="`CnnPolicy` with the MinAtar paper's conv extractor `MinAtarCNN`, non-dueling",
        digits=2,
        text=(" Ours, beyond the paper: MinAtar Breakout (the optional extra carrl[minatar], "
              "GPL-3.0); episode e of seed s is the game of reset seed `episode_seed(s, e)`, "
              "sticky actions 0.1; score: bricks broken; game over: the ball was lost (every "
              "episode ends so, or at 1,000 frames). Noise adds to every pixel of the 4x10x10 "
              "image. The CARRL curves over eps, noise and attacks (5 x 100 episodes per point) "
              "are the shipped sweep rows of the MinAtar page.")),
}
"""Every shipped model's card: its grid (the quality bar's points) and how it is written."""


CARD_METRICS = ("reward", "reached_goal", "collided")
"""The metrics of every card; a domain's own (``Domain.metrics``, e.g. highway's ``speed``) add."""


def card_metrics(domain: str) -> tuple[str, ...]:
    """``CARD_METRICS`` and the domain's own per-episode metrics.

    :param domain: the domain's name.
    """
    return CARD_METRICS + tuple(get_domain(domain).metrics)


def _spec(name: str) -> CardSpec:
    if name not in CARDS:
        raise ValueError(f"unknown model {name!r} for a card; known: {sorted(CARDS)}")
    return CARDS[name]


def card_episodes(name: str) -> int:
    """Episodes per seed and point of model ``name``'s card.

    :param name: a shipped model's name.
    """
    return _spec(name).episodes_per_seed


def render_card(card: Mapping[str, Any]) -> str:
    """The markdown of ``card`` (its JSON), by its model's ``CardSpec``.

    :param card: the card.
    """
    return render_with(card, _spec(card["config"]["name"]))


def card_points(df: pd.DataFrame, seed: int = 0) -> list[dict[str, Any]]:
    """Per grid point (and per opponent): mean, 95 % bootstrap CI, std and per-seed means.

    Groups: "all" episodes; "all, not blocked" (without the episodes whose static other agent
    stands on the RL agent's goal); each opponent; "static+noncoop+orca" (not blocked).
    Metrics: ``card_metrics`` of the rows' domain.

    :param df: a card's sweep rows (one domain).
    :param seed: the bootstrap seed (``summarize``).
    """
    domains = df["domain"].unique()
    if len(domains) != 1:
        raise ValueError(f"a card describes one domain; the rows have {list(domains)}")
    metrics = card_metrics(str(domains[0]))
    groups = [("all", df)]
    if df["blocked"].any():
        groups.append((UNBLOCKED, df[~df["blocked"]]))
    if df["opponent"].nunique() > 1:
        groups += [(str(o), g) for o, g in df.groupby("opponent", sort=True)]
        paper = df[df["opponent"].isin(PAPER_OPPONENTS) & ~df["blocked"]]
        if len(paper) and paper["opponent"].nunique() < df["opponent"].nunique():
            groups.append(("+".join(PAPER_OPPONENTS), paper))
    points = []
    by = ["perturbation", "magnitude", "eps"]
    for opponent, group in groups:
        summary = summarize(group, by=by, metrics=metrics, seed=seed)
        for _, row in summary.iterrows():
            key = {k: row[k] for k in by}
            sel = group[
                (group["perturbation"] == key["perturbation"])
                & (group["magnitude"] == key["magnitude"])
                & (group["eps"] == key["eps"])
            ]
            point: dict[str, Any] = {
                "perturbation": str(key["perturbation"]),
                "magnitude": float(key["magnitude"]),
                "eps": float(key["eps"]),
                "opponent": opponent,
                "n": int(row["n"]),
            }
            for m in metrics:
                values = sel[m].to_numpy(dtype=np.float64)
                point[m] = {
                    "mean": float(row[f"{m}_mean"]),
                    "ci95": [float(row[f"{m}_lo"]), float(row[f"{m}_hi"])],
                    "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
                    "per_seed": {
                        str(k): float(v) for k, v in sel.groupby("seed")[m].mean().items()
                    },
                }
            points.append(point)
    return points




def _point_tolerances(df: pd.DataFrame) -> dict[str, Tolerance]:
    """Per metric, how far a card number recomputed from ``df`` may be from the shipped one.

    A card number is a float64 mean, bootstrap percentile, standard deviation (two passes) or
    per-seed mean over at most ``len(df)`` episodes of values of magnitude at most ``scale``
    (the largest ``|value|`` of the metric in the rows): ``2 gamma_{2 len(df)} scale``, plus
    what each episode's value may carry itself (``carrl.experiments.sweep.row_tolerances``).
    """
    n = 2 * len(df) + 2
    rows = row_tolerances(str(df["domain"].iloc[0]), int(df["steps"].max()))
    out = {}
    for metric in card_metrics(str(df["domain"].iloc[0])):
        scale = float(np.abs(df[metric].to_numpy(np.float64)).max(initial=0.0))
        per_row = rows.get(metric, Tolerance())
        g = 2 * gamma(n, np.float64) + per_row.rtol
        out[metric] = Tolerance(atol=g * scale + per_row.atol, rtol=g, derivation=(
            f"float64 aggregates of <= {len(df)} episodes: 2 gamma_{n} x {scale:g} (+ the "
            f"episodes' own: {per_row.derivation or 'exact'})"))
    return out


def verify_card(card: Mapping[str, Any], df: pd.DataFrame) -> Comparison:
    """Compare a card's evaluation with its recomputation from the sweep rows ``df``.

    ``carrl.experiments.compare``'s rule on every number of every point: the labels and counts
    exactly, the floats within ``_point_tolerances``; a point whose numbers differ and whose
    episodes made near-tie decisions is tie-divergent (its tie episodes counted), not a mismatch.

    :param card: the card (its JSON).
    :param df: the sweep of the card's grid (``card_config``) on the card's model.
    """
    recomputed = card_points(df)
    shipped = card["evaluation"]["points"]
    if len(recomputed) != len(shipped):
        out = Comparison("card points")
        out.mismatches.append(f"card points: {len(shipped)} shipped, {len(recomputed)} "
                              "recomputed")
        return out
    tolerances = _point_tolerances(df)
    ties = df[TIES_COLUMN] if TIES_COLUMN in df else pd.Series(0, index=df.index)
    out = Comparison("card points", ties=int(ties.sum()))
    for i, (old, new) in enumerate(zip(shipped, recomputed, strict=True)):
        point = compare_records(
            f"card point {i} ({old.get('perturbation')} {old.get('magnitude')} eps "
            f"{old.get('eps')} {old.get('opponent')})", old, new,
            lambda path: tolerances.get(path.split(".")[0], Tolerance()))
        group = (df["perturbation"] == new["perturbation"]) & \
            (df["magnitude"] == new["magnitude"]) & (df["eps"] == new["eps"])
        group_ties = int((ties[group] > 0).sum())
        if point.mismatches and group_ties:
            point.notes, point.mismatches = point.mismatches, []
            point.tie_divergent = group_ties
        point.ties = 0
        out = out.merge(point)
    out.rows = len(recomputed)
    return out


BENCHMARK_KEYS = (
    "steps", "n_envs_batched", "single_steps_per_s", "batched_steps_per_s", "speedup"
)
"""What a card's benchmark section needs (``benchmarks/bench_train.py --json`` writes them)."""


def check_benchmark(benchmark: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The card's benchmark section from ``benchmark`` (``BENCHMARK_KEYS``), checked; None stays
    None. Raises ``TypeError``/``ValueError`` for anything else.

    :param benchmark: what ``benchmarks/bench_train.py --json`` wrote, or None.
    """
    if benchmark is None:
        return None
    if not isinstance(benchmark, Mapping):
        raise TypeError(f"benchmark must be a mapping, got {type(benchmark).__name__}")
    missing = [key for key in BENCHMARK_KEYS if key not in benchmark]
    if missing:
        raise ValueError(f"benchmark lacks {missing}; expected the keys {list(BENCHMARK_KEYS)}")
    return {key: benchmark[key] for key in BENCHMARK_KEYS}


def card_config(name: str, model: Any, seeds: Sequence[int] = (0, 1, 2, 3, 4),
                episodes_per_seed: int | None = None) -> SweepConfig:
    """The sweep a card reports for model ``name`` (the paper's cases and Fast-Lin bounds).

    :param name: a key of ``CARDS``.
    :param model: the model swept (anything ``SweepConfig`` accepts: a name, path or object).
    :param seeds: the evaluation seeds.
    :param episodes_per_seed: episodes per seed (default the card's own, ``card_episodes``).
    """
    spec = _spec(name)
    episodes = spec.episodes_per_seed if episodes_per_seed is None else episodes_per_seed
    return SweepConfig(model, spec.domain, eps=spec.eps_values,
                       perturbations=spec.perturbations, seeds=tuple(seeds),
                       episodes=episodes, method="fast-lin")


def _writable_files(name: str, models_dir: str | os.PathLike[str] | None) -> ModelFiles:
    """Model ``name``'s files in ``models_dir`` (default: the shipped ones), checked writable."""
    paths = shipped(name).files(models_dir)
    if models_dir is None:
        shipping_folder()
    else:
        ensure_writable(paths.folder)
    return paths


def copy_of_shipped(name: str) -> Path:
    """A new run folder (``runs/<name>-card-<time>`` in the per-user cache) holding copies of
    the shipped model ``name``'s files (archive, training record and log, card JSON and
    markdown): ``carrl card`` re-evaluates the copy, so that the package data changes only when
    asked (``--ship``).

    :param name: a shipped model's name.
    :return: the new folder.
    """
    source = shipped(name).files()
    folder = new_run_folder(f"{name}-card")
    copy = ModelFiles(folder, source.stem)
    for part in ("model", "log", "record", "card", "card_markdown"):
        if getattr(source, part).is_file():
            shutil.copyfile(getattr(source, part), getattr(copy, part))
    return folder


def write_card(
    name: str,
    models_dir: str | os.PathLike[str] | None = None,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    episodes_per_seed: int | None = None,
    benchmark: Mapping[str, Any] | None = None,
    study: Mapping[str, Any] | None = None,
) -> Path:
    """Evaluate the model in ``models_dir`` with ``sweep`` and write its card (JSON + markdown).

    The JSON holds every number of the card (the test suite recomputes them from the shipped
    zip), including the archive's sha256 that ``carrl.models.load_model`` checks; the markdown is
    rendered from it.

    :param name: a key of ``CARDS`` (and of the shipped models).
    :param models_dir: the shipped models (default, package data) or a run folder of ``train``.
    :param seeds: the evaluation seeds.
    :param episodes_per_seed: episodes per seed (default the card's own, ``card_episodes``).
    :param benchmark: the training-speed measurement of ``benchmarks/bench_train.py`` to show
        (``BENCHMARK_KEYS``), or None: keep the benchmark section of the card being replaced
        when that card describes the same archive (same sha256), else no such section (a new
        archive was trained by another run than the one measured).
    :param study: the model's place in the CartPole study (``carrl.study.results.study_position``),
        or None.
    :return: the markdown card's path.
    """
    config = get_config(name)
    paths = _writable_files(name, models_dir)
    benchmark = check_benchmark(benchmark)
    model = load_model(paths.model)
    record = json.loads(paths.record.read_text()) if paths.record.is_file() else None
    grid = _spec(name).grid()
    del grid["episodes_per_seed"]
    sweep_config = card_config(name, paths.model, seeds, episodes_per_seed)
    digest = sha256_file(paths.model)
    previous = json.loads(paths.card.read_text()) if paths.card.is_file() else {}
    if benchmark is None and previous.get("sha256") == digest:
        benchmark = previous.get("benchmark")
    df = sweep(sweep_config, cache=False, progress=False)
    card = {
        "model": paths.model.name,
        "sha256": digest,
        "config": asdict(config),
        "architecture": [[int(w.shape[1]), int(w.shape[0])] for w, _ in linear_relu_layers(model)],
        "training": record,
        "benchmark": benchmark,
        "evaluation": {
            "function": "carrl.experiments.sweep.sweep",
            **grid,
            "seeds": [int(s) for s in seeds],
            "episodes_per_seed": int(sweep_config.episodes),
            "method": "fast-lin",
            "p": "inf",
            "points": card_points(df),
        },
        "study": None if study is None else json.loads(json.dumps(study)),
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
        },
    }
    atomic_write_text(paths.card, json.dumps(card, indent=1) + "\n")
    return render_markdown(name, models_dir)


def render_markdown(name: str, models_dir: str | os.PathLike[str] | None = None) -> Path:
    """Rewrite the markdown card of ``name`` from its JSON (no evaluation), return its path.

    For a change of the card's wording: the numbers stay those of the last evaluation.

    :param name: a key of ``CARDS``.
    :param models_dir: the folder of the card (default the shipped models').
    """
    paths = _writable_files(name, models_dir)
    if not paths.card.is_file():
        where = "--ship" if models_dir is None else f"--folder {paths.folder}"
        raise FileNotFoundError(f"no card to render at {paths.card}; run `carrl card {name} "
                                f"{where}`")
    atomic_write_text(paths.card_markdown, render_card(json.loads(paths.card.read_text())))
    return paths.card_markdown




















