"""First evaluation of a highway DQN on ``HighwayBatch``: nominal, and under uniform position noise.

A one-off check (the sweep runner replaces it): the greedy DQN drives ``seeds x episodes`` fixed
episodes per noise level. Noise ``sigma`` (metres, ``"2"`` for both axes or ``"5:1"`` for
longitudinal:lateral) moves each present other car's sensed ``x, y`` by ``U[-sigma, sigma]``
through ``SENSED_POSITIONS``, a fresh draw every step from the episode's own stream
``default_rng((seed, episode, 1))``, so every noise level sees the same episodes and any split of
episodes draws the same noise. Writes ``episodes.csv`` (one row per episode) and ``summary.json``
(means with 95 % bootstrap intervals, episodes/s of this one process) into ``--out``::

    python tools/highway_eval.py --model /path/highway_dqn.zip --out /path/eval
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from stable_baselines3 import DQN

from carrl.envs.highway import SENSED_POSITIONS
from carrl.envs.highway_batch import HighwayBatch
from carrl.evaluate import summarize
from carrl.io import atomic_write_text
from carrl.train import load_model

METRICS = ("reward", "collided", "reached_goal", "steps", "mean_speed")


def parse_sigma(text: str) -> tuple[float, float]:
    """``"2"`` -> (2, 2); ``"5:1"`` -> (5, 1) metres (longitudinal, lateral)."""
    parts = [float(v) for v in text.split(":")]
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not all(np.isfinite(parts)) or min(parts) < 0:
        raise ValueError(f"sigma must be 'S' or 'SX:SY' with finite values >= 0, got {text!r}")
    return parts[0], parts[1]


def run_block(model: DQN, keys: Sequence[tuple[int, int]], sigma: tuple[float, float],
              config: dict | None = None) -> pd.DataFrame:
    """Drive the episodes ``keys`` greedily under noise ``sigma``; one row per episode."""
    batch = HighwayBatch(list(keys), config=config)
    obs = batch.reset()
    rngs = [np.random.default_rng((seed, episode, 1)) for seed, episode in keys]
    reward = np.zeros(batch.n)
    bound = np.tile(np.asarray(sigma, dtype=np.float64), 4)
    while batch.active.any():
        run = np.flatnonzero(batch.active)
        seen = obs[run]
        if bound.any():
            delta = np.stack([rngs[i].uniform(-1.0, 1.0, size=8) for i in run]) * bound
            seen = SENSED_POSITIONS.observe_np(seen, delta)
        actions = np.zeros(batch.n, dtype=np.int64)
        actions[run] = np.asarray(model.predict(seen, deterministic=True)[0]).reshape(-1)
        obs, r, _, _, _ = batch.step(actions)
        reward += r
    batch.close()
    return pd.DataFrame({
        "seed": [k[0] for k in keys],
        "episode": [k[1] for k in keys],
        "sigma_x": sigma[0],
        "sigma_y": sigma[1],
        "reward": reward,
        "collided": batch.collided.astype(float),
        "reached_goal": batch.reached_goal.astype(float),
        "steps": batch.episode_step.astype(float),
        "mean_speed": batch.mean_speed,
    })


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="highway", help="config name or SB3 .zip path")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per seed")
    parser.add_argument("--sigma", nargs="+", default=["0", "1", "2", "5"])
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model = load_model(args.model)
    keys = [(s, e) for s in args.seeds for e in range(args.episodes)]
    frames, timing = [], []
    for text in args.sigma:
        sigma = parse_sigma(text)
        start = time.perf_counter()
        frames.append(run_block(model, keys, sigma))
        wall = time.perf_counter() - start
        steps = float(frames[-1]["steps"].sum())
        timing.append({"sigma": list(sigma), "wall_s": wall, "episodes_per_s": len(keys) / wall,
                       "steps_per_s": steps / wall})
        print(f"sigma {sigma}: {len(keys)} episodes in {wall:.1f} s, crash rate "
              f"{frames[-1]['collided'].mean():.3f}", flush=True)
    df = pd.concat(frames, ignore_index=True)
    out = Path(args.out)
    atomic_write_text(out / "episodes.csv", df.to_csv(index=False))
    table = summarize(df, by=("sigma_x", "sigma_y"), metrics=METRICS)
    summary = {"model": str(args.model), "seeds": args.seeds, "episodes_per_seed": args.episodes,
               "points": table.to_dict(orient="records"), "timing": timing,
               "torch_threads": torch.get_num_threads()}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print(table.to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
