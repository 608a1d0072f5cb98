"""Steps per second: single gymnasium env vs the batched numpy env (N = 1, 64, 512).

Why: evaluation sweeps run hundreds of thousands of episodes; the batched twin must make that
cheap. Target: batched at N = 512 >= 50x the single env's steps/s with "noncoop". "orca" steps
pyrvo once per episode in a Python loop; "adversarial" (ours, c = -0.5) is RVO2's step in numpy
over the batch (``opponents.rvo2_numpy``).
All numbers come from one run on one thread, measured side by side; a "step" is one episode
advancing by dt (finished, frozen episodes are not counted). Two RL-agent policies:
"random" (uniform actions: many episodes run to their time limit, so a batch spends its last
steps on few running episodes, the worst case) and "goal" (turn towards the goal, like a trained
agent: episodes end at the goal or in a collision). Each figure is the best of ``--repeats``
interleaved measurements (the machine is shared; the best is the least disturbed).

    .venv/bin/python benchmarks/bench_env.py [--seconds 1.0] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from carrl.domains.collision_avoidance import (
    ACTIONS,
    BatchedCollisionAvoidance,
    CollisionAvoidanceEnv,
    test_cases,
)


def choose(policy: str, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Actions (B,) for observations (B, 11): uniform random, or the turn closest to the goal."""
    if policy == "random":
        return rng.integers(0, len(ACTIONS), size=len(obs))
    return np.argmin(np.abs(obs[:, 2:3] + ACTIONS[None, :]), axis=1)


def single_steps_per_s(opponent: str, policy: str, seconds: float) -> float:
    env = CollisionAvoidanceEnv(opponent=opponent)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            obs, _, term, trunc, _ = env.step(int(choose(policy, obs[None], rng)[0]))
            steps += 1
            if term or trunc:
                obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def batched_steps_per_s(opponent: str, policy: str, n: int, seconds: float) -> float:
    rng = np.random.default_rng(0)
    batch = BatchedCollisionAvoidance(test_cases(n, seed=0, opponent=opponent), opponent)
    steps, elapsed = 0, 0.0
    while elapsed < seconds:
        obs = batch.reset()
        t0 = time.perf_counter()
        while batch.active.any():
            steps += int(batch.active.sum())
            obs, *_ = batch.step(choose(policy, obs, rng))
        elapsed += time.perf_counter() - t0
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per figure")
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs = [("single", 0)] + [(f"batched N={n}", n) for n in (1, 64, 512)]
    print(f"{'policy':>7} {'opponent':>9} {'env':>14} {'steps/s':>12} {'x single':>9}")
    for policy in ("random", "goal"):
        for opponent in ("noncoop", "orca", "adversarial"):
            best = [0.0] * len(configs)
            for _ in range(args.repeats):  # interleaved: load changes hit every config alike
                for k, (_, n) in enumerate(configs):
                    rate = (single_steps_per_s(opponent, policy, args.seconds) if n == 0
                            else batched_steps_per_s(opponent, policy, n, args.seconds))
                    best[k] = max(best[k], rate)
            for k, (label, _) in enumerate(configs):
                print(f"{policy:>7} {opponent:>9} {label:>14} {best[k]:12,.0f} "
                      f"{best[k] / best[0]:9.1f}")


if __name__ == "__main__":
    main()
