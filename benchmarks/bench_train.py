"""Training steps per second: the single gymnasium env vs the batched env, side by side.

Why: the collision-avoidance DQN trains on 8 episodes at once (``CollisionAvoidanceVecEnv``);
this measures what that buys over SB3's ``DummyVecEnv`` around the single gymnasium env. Both
runs do the same work per transition (one gradient step per 4 transitions in the
collision-avoidance config: ``train_freq=4`` with 1 env, ``train_freq=1, gradient_steps=2``
with 8) and start learning at once (``learning_starts=0``), so the ratio is the env's. One torch
thread (the machine is shared); the ratio is what carries over. ``--json PATH`` also writes the
result for a model card (``carrl card collision-avoidance --ship --benchmark PATH``).

    .venv/bin/python benchmarks/bench_train.py [--config collision-avoidance] [--steps 3000]
        [--seed 0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from typing import Any

import torch

from carrl.io import atomic_write_text
from carrl.training.train import CONFIGS, build_model, get_config, make_train_env


def bench(name: str, steps: int = 3_000, seed: int = 0) -> dict[str, Any]:
    """Steps/s of config ``name`` with the single env and with its batched env, and the ratio."""
    config = get_config(name)
    torch.set_num_threads(1)
    per_transition = config.dqn["gradient_steps"] / (config.dqn["train_freq"] * config.n_envs)
    single_freq = max(1, round(1 / per_transition))
    variants = {
        "single": replace(
            config,
            n_envs=1,
            dqn={**config.dqn, "train_freq": single_freq, "gradient_steps": 1},
        ),
        "batched": config,
    }
    out: dict[str, Any] = {"steps": int(steps), "n_envs_batched": config.n_envs}
    for label, variant in variants.items():
        variant = replace(variant, dqn={**variant.dqn, "learning_starts": 0})
        env = make_train_env(variant, seed, single_env=label == "single")
        try:
            model = build_model(variant, seed, env)
            start = time.perf_counter()
            model.learn(total_timesteps=int(steps))
            wall = time.perf_counter() - start
        finally:
            env.close()
        out[f"{label}_steps_per_s"] = round(model.num_timesteps / wall, 1)
    out["speedup"] = round(out["batched_steps_per_s"] / out["single_steps_per_s"], 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="collision-avoidance", choices=sorted(CONFIGS))
    parser.add_argument("--steps", type=int, default=3_000, help="training steps per side")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the result to this JSON file")
    args = parser.parse_args()
    result = bench(args.config, args.steps, args.seed)
    print(f"{args.config}: {result['steps']} training steps per side, one torch thread")
    print(f"  single env (1)         {result['single_steps_per_s']:8.0f} steps/s")
    print(f"  batched env ({result['n_envs_batched']})        "
          f"{result['batched_steps_per_s']:8.0f} steps/s")
    print(f"  ratio batched / single {result['speedup']:8.2f} x")
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
        print(f"written to {args.json}")


if __name__ == "__main__":
    main()
