"""Speed and tightness of carrl.bounds on the paper's 11-64-64-11 Q-network, side by side.

Prints median times (one CPU thread) at batch 1 and batch 1024 of: the nominal forward pass, IBP,
Fast-Lin and CROWN for all 11 actions in one pass, and the paper's way (one bound call per action,
each recomputing the intermediate bounds); the ratios certified / nominal; then the mean bound
width of each method next to the exact (MILP) width on random balls.

    .venv/bin/python benchmarks/bench_bounds.py [--balls 50] [--eps 0.1] [--all-inputs]

Timings interleave the candidates round by round, so load from other processes hits all of them
alike; the ratios are the numbers to read on a shared machine.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from carrl.bounds import exact_q_lower, prepare, q_bounds

OTHER_POSITION = (4, 5)  # the inputs the paper perturbs (carrl.envs.OTHER_POSITION)


def paper_network(seed: int = 0) -> nn.Sequential:
    """11-64-64-11 ReLU MLP in float32 with torch's default initialisation (as SB3 builds it)."""
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Linear(11, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 11)
    )


def one_action_network(net: nn.Sequential, action: int) -> nn.Sequential:
    last = nn.Linear(net[-1].in_features, 1)
    with torch.no_grad():
        last.weight.copy_(net[-1].weight[action : action + 1])
        last.bias.copy_(net[-1].bias[action : action + 1])
    return nn.Sequential(*list(net)[:-1], last)


def median_times(
    candidates: dict[str, Callable[[], object]], calls: int, rounds: int
) -> dict[str, float]:
    """Median seconds per call over ``rounds`` interleaved rounds of ``calls`` calls each."""
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    for fn in candidates.values():  # warm-up
        for _ in range(max(1, calls // 10)):
            fn()
    for _ in range(rounds):
        for name, fn in candidates.items():
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            samples[name].append((time.perf_counter() - start) / calls)
    return {name: float(np.median(v)) for name, v in samples.items()}


def speed_table(net: nn.Sequential, eps: np.ndarray, batch: int, calls: int, rounds: int):
    rng = np.random.default_rng(batch)
    obs = torch.as_tensor(rng.normal(size=(batch, 11)), dtype=torch.float32)
    prepared = prepare(net)
    per_action = [prepare(one_action_network(net, a)) for a in range(11)]

    def nominal():
        with torch.no_grad():
            return net(obs)

    candidates: dict[str, Callable[[], object]] = {"nominal forward": nominal}
    for method in ("ibp", "fast-lin", "crown"):
        candidates[f"{method}, all 11 actions"] = (
            lambda m=method: q_bounds(prepared, obs, eps, math.inf, m)
        )
    for method in ("fast-lin", "crown"):
        candidates[f"{method}, 11 calls (paper)"] = (
            lambda m=method: [q_bounds(pa, obs, eps, math.inf, m) for pa in per_action]
        )
    times = median_times(candidates, calls, rounds)
    base = times["nominal forward"]
    print(f"\nbatch {batch}: median per call over {rounds} rounds of {calls} calls")
    print(f"  {'':28s} {'time':>10s} {'x nominal':>10s}")
    for name, t in times.items():
        print(f"  {name:28s} {t * 1e3:8.3f} ms {t / base:9.1f}x")
    return times


def tightness(net: nn.Sequential, eps: np.ndarray, balls: int) -> None:
    """Mean width of each method's bounds vs the exact width from two MILPs per Q-value."""
    rng = np.random.default_rng(123)
    obs = rng.normal(size=(balls, 11))
    negated = nn.Sequential(*list(net)[:-1], nn.Linear(64, 11))
    with torch.no_grad():
        negated[-1].weight.copy_(-net[-1].weight)
        negated[-1].bias.copy_(-net[-1].bias)
    start = time.perf_counter()
    exact_lower = exact_q_lower(net, obs, eps, p=math.inf)
    exact_upper = -exact_q_lower(negated, obs, eps, p=math.inf)
    milp_s = time.perf_counter() - start
    exact_width = exact_upper - exact_lower
    print(f"\ntightness on {balls} random L_inf balls ({2 * exact_lower.size} MILPs, "
          f"{milp_s:.1f} s): mean over all {exact_lower.size} Q-values")
    print(f"  {'':10s} {'width':>10s} {'/ exact':>8s} {'exact - lower':>14s}")
    print(f"  {'exact':10s} {exact_width.mean():10.5f} {1.0:8.2f} {0.0:14.5f}")
    lowers = {}
    for method in ("ibp", "fast-lin", "crown"):
        b = q_bounds(net, obs, eps, math.inf, method)
        lower, upper = b.lower.double().numpy(), b.upper.double().numpy()
        lowers[method] = lower
        width = upper - lower
        print(f"  {method:10s} {width.mean():10.5f} {width.mean() / exact_width.mean():8.2f} "
              f"{(exact_lower - lower).mean():14.5f}")
        assert np.all(lower <= exact_lower + 1e-4) and np.all(upper >= exact_upper - 1e-4)
    better = int((lowers["crown"] > lowers["fast-lin"] + 1e-7).sum())
    worse = int((lowers["crown"] < lowers["fast-lin"] - 1e-7).sum())
    print(f"  CROWN lower bound tighter than Fast-Lin on {better}/{lowers['crown'].size} "
          f"Q-values, looser on {worse}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--balls", type=int, default=50, help="balls for the MILP comparison")
    parser.add_argument("--eps", type=float, default=0.1, help="L_inf radius per moving input")
    parser.add_argument("--all-inputs", action="store_true",
                        help="perturb all 11 inputs instead of the other agent's position")
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    net = paper_network()
    eps = np.zeros(11, dtype=np.float32)
    eps[list(range(11)) if args.all_inputs else list(OTHER_POSITION)] = args.eps
    moving = "all 11 inputs" if args.all_inputs else "inputs 4, 5 (other agent's position)"
    print(f"11-64-64-11 ReLU MLP, float32, 1 thread, L_inf eps = {args.eps} on {moving}")
    small = speed_table(net, eps, batch=1, calls=200, rounds=args.rounds)
    large = speed_table(net, eps, batch=1024, calls=5, rounds=args.rounds)
    crown1, nominal1 = small["crown, all 11 actions"], small["nominal forward"]
    crown_big, nominal_big = large["crown, all 11 actions"], large["nominal forward"]
    print("\ntargets")
    print(f"  CROWN batch 1: {crown1 * 1e3:.3f} ms (< 0.3 ms: "
          f"{'met' if crown1 < 3e-4 else 'MISSED'}), {crown1 / nominal1:.1f}x nominal "
          f"(<= 5x: {'met' if crown1 <= 5 * nominal1 else 'MISSED'})")
    print(f"  CROWN batch 1024: {crown_big / nominal_big:.1f}x nominal "
          f"(<= 40x: {'met' if crown_big <= 40 * nominal_big else 'MISSED'})")
    print(f"  paper's way vs batched actions at batch 1: "
          f"{small['crown, 11 calls (paper)'] / crown1:.1f}x slower")
    if args.balls:
        tightness(net, eps, args.balls)


if __name__ == "__main__":
    main()
