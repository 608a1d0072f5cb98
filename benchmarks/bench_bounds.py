"""Speed and tightness of carrl.certify on the shipped collision-avoidance Q-network, side by side.

Prints median times (one CPU thread) at batch 1 and batch 1024 on observations the shipped
11-64-64-11 DQN meets in the paper's test cases, with the sensor error the paper perturbs (the
other agent's position, ``SENSED_POSITION``): the nominal forward pass (torch, float32, as SB3
predicts), IBP, Fast-Lin and CROWN for all 11 actions in one pass on the prepared network
(``bound_arrays``, rounding margin included) in float32 and float64, beside Fast-Lin and CROWN
through the numpy transform (``relaxation_kernel(..., compiled=False)``: what the compiled kernel
of two-hidden-layer nets replaces, measured in the same rounds), the CARRL policy's whole
decision (``CARRLPolicy.decide_checked``: ball, bounds, argmax, certificate; and with the joint
solution certificate, float64), ``q_bounds`` (which
also builds and checks the ``Ball``), and the paper's way (one call per action, each recomputing
the intermediate bounds); the ratios to the nominal pass and the targets; then the mean bound
width of each method next to the exact (MILP) width.

    .venv/bin/python benchmarks/bench_bounds.py [--balls 20] [--eps 0.1] [--rounds 15]

Timings interleave the candidates round by round, so load from other processes hits all of them
alike. ``--clock process`` (the default) counts this process's CPU time, which other processes
on a shared machine disturb far less than the wall clock (``--clock wall``).
"""

from __future__ import annotations

import os

# One thread for numpy's BLAS too (torch.set_num_threads covers torch only); before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from carrl.certify import TECHNIQUES, prepare, q_bounds
from carrl.certify.exact import exact_q_bounds
from carrl.certify.kernel import bound_arrays
from carrl.certify.linear import CROWN, FAST_LIN, relaxation_kernel
from carrl.certify.network import q_network
from carrl.certify.techniques import KERNELS
from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.models import load_model
from carrl.policy import CARRLPolicy

CLOCKS = {"process": time.process_time, "wall": time.perf_counter}
TARGETS = {1: 3.0, 1024: 30.0}
"""CROWN for all 11 actions on the prepared float32 net, at most this many nominal passes."""


def observations(net: nn.Sequential, n: int) -> np.ndarray:
    """``n`` observations the DQN meets: the paper's cases (seed file 0), stepped greedily."""
    env = BatchedCollisionAvoidance(paper_cases(0, 100), "noncoop")
    obs, seen = env.reset(), []
    while sum(len(o) for o in seen) < n and env.active.any():
        seen.append(obs[env.active])
        with torch.no_grad():
            actions = net(torch.as_tensor(obs)).argmax(dim=1).numpy()
        obs = env.step(actions)[0]
    return np.concatenate(seen)[:n].astype(np.float64)


def one_action_network(net: nn.Sequential, action: int) -> nn.Sequential:
    """The network with only Q-value ``action`` left (the paper bounds one action per call)."""
    last = nn.Linear(net[-1].in_features, 1)
    with torch.no_grad():
        last.weight.copy_(net[-1].weight[action : action + 1])
        last.bias.copy_(net[-1].bias[action : action + 1])
    return nn.Sequential(*list(net)[:-1], last)


def median_times(
    candidates: dict[str, Callable[[], object]], calls: int, rounds: int, clock: Callable[[], float]
) -> dict[str, float]:
    """Median seconds per call over ``rounds`` interleaved rounds of ``calls`` calls each."""
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    for fn in candidates.values():  # warm-up
        for _ in range(max(1, calls // 10)):
            fn()
    for _ in range(rounds):
        for name, fn in candidates.items():
            start = clock()
            for _ in range(calls):
                fn()
            samples[name].append((clock() - start) / calls)
    return {name: float(np.median(v)) for name, v in samples.items()}


def speed_table(net: nn.Sequential, obs: np.ndarray, eps: float, calls: int, rounds: int,
                clock: Callable[[], float]) -> dict[str, float]:
    """Time every candidate on the balls of ``obs`` and print them with their ratio to nominal."""
    errors = SENSED_POSITION.errors(eps)
    ball = SENSED_POSITION.ball(obs, errors, math.inf)
    obs32 = torch.as_tensor(obs, dtype=torch.float32)
    nets = {"float32": prepare(net, torch.float32), "float64": prepare(net, torch.float64)}
    policies = {name: CARRLPolicy(net, eps, sensor=SENSED_POSITION, method="crown",
                                  dtype=prepared.dtype) for name, prepared in nets.items()}
    joint = CARRLPolicy(net, eps, sensor=SENSED_POSITION, method="crown", certificate="joint")
    per_action = [prepare(one_action_network(net, a)) for a in range(11)]

    def nominal() -> torch.Tensor:
        with torch.no_grad():
            return net(obs32)

    candidates: dict[str, Callable[[], object]] = {"nominal forward (torch)": nominal}
    for dtype, prepared in nets.items():
        for method, kernel in KERNELS.items():
            candidates[f"{method}, 11 actions, {dtype}"] = (
                lambda p=prepared, k=kernel: bound_arrays(p, ball, *k))
        for relaxation in (FAST_LIN, CROWN):  # the numpy transform, which the compiled replaces
            numpy_kernel = relaxation_kernel(relaxation, compiled=False)
            candidates[f"{relaxation.name}, {dtype}, numpy"] = (
                lambda p=prepared, k=numpy_kernel, label=relaxation.label:
                bound_arrays(p, ball, k, label))
    for dtype, policy in policies.items():
        candidates[f"CARRL decision, crown, {dtype}"] = (
            lambda p=policy: p.decide_checked(obs, errors))
    candidates["CARRL decision, crown, joint cert."] = (  # float64, + the difference bounds
        lambda: joint.decide_checked(obs, errors))
    candidates["q_bounds crown (+ Ball)"] = (
        lambda: q_bounds(nets["float32"], obs, ball.eps, math.inf, "crown"))
    candidates["crown, 11 calls (paper)"] = (
        lambda: [TECHNIQUES["crown"](pa, ball) for pa in per_action])
    times = median_times(candidates, calls, rounds, clock)
    base = times["nominal forward (torch)"]
    print(f"\nbatch {len(obs)}: median per call over {rounds} rounds of {calls} calls")
    print(f"  {'':34s} {'time':>10s} {'x nominal':>10s}")
    for name, t in times.items():
        print(f"  {name:34s} {t * 1e3:8.4f} ms {t / base:9.1f}x")
    return times


def tightness(net: nn.Sequential, obs: np.ndarray, eps: float) -> None:
    """Mean width of each method's bounds vs the exact width (two MILPs per Q-value)."""
    ball = SENSED_POSITION.ball(obs, SENSED_POSITION.errors(eps), math.inf)
    start = time.perf_counter()
    exact = exact_q_bounds(net, ball)
    milp_s = time.perf_counter() - start
    exact_lower, exact_upper = exact.lower.numpy(), exact.upper.numpy()
    exact_width = exact_upper - exact_lower
    print(f"\ntightness on {len(obs)} balls ({2 * exact_lower.size} MILPs, {milp_s:.1f} s): "
          f"mean over all {exact_lower.size} Q-values")
    header = ("width", "/ exact", "exact - lower", "upper - exact")
    print(f"  {'':10s} {header[0]:>10s} {header[1]:>8s} {header[2]:>14s} {header[3]:>14s}")
    print(f"  {'exact':10s} {exact_width.mean():10.5f} {1.0:8.2f} {0.0:14.5f} {0.0:14.5f}")
    lowers = {}
    for method, technique in TECHNIQUES.items():
        b = technique(net, ball)
        lower, upper = b.lower.double().numpy(), b.upper.double().numpy()
        lowers[method] = lower
        width = upper - lower
        print(f"  {method:10s} {width.mean():10.5f} {width.mean() / exact_width.mean():8.2f} "
              f"{(exact_lower - lower).mean():14.5f} {(upper - exact_upper).mean():14.5f}")
        assert np.all(lower <= exact_lower + 1e-4) and np.all(upper >= exact_upper - 1e-4)
    better = int((lowers["crown"] > lowers["fast-lin"]).sum())
    worse = int((lowers["crown"] < lowers["fast-lin"]).sum())
    print(f"  CROWN lower bound tighter than Fast-Lin on {better}/{lowers['crown'].size} "
          f"Q-values, looser on {worse}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--balls", type=int, default=20, help="balls for the MILP comparison")
    parser.add_argument("--eps", type=float, default=0.1,
                        help="L_inf sensor error of the other agent's position (m)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="process")
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = CLOCKS[args.clock]
    net = q_network(load_model("collision-avoidance"))
    obs = observations(net, 1024)
    print(f"shipped collision-avoidance DQN (11-64-64-11, float32), 1 thread, L_inf sensor "
          f"error {args.eps} m on the other agent's position, {args.clock} time")
    tables = {1: speed_table(net, obs[:1], args.eps, 200, args.rounds, clock),
              1024: speed_table(net, obs, args.eps, 5, args.rounds, clock)}
    print("\ntargets (CROWN, all 11 actions, prepared float32 net, x nominal forward)")
    for batch, target in TARGETS.items():
        times = tables[batch]
        ratio = times["crown, 11 actions, float32"] / times["nominal forward (torch)"]
        print(f"  batch {batch}: {ratio:.1f}x (<= {target:g}x: "
              f"{'met' if ratio <= target else 'MISSED'})")
    small = tables[1]
    print(f"  paper's way vs batched actions at batch 1: "
          f"{small['crown, 11 calls (paper)'] / small['crown, 11 actions, float32']:.1f}x")
    if args.balls:
        tightness(net, obs[:: len(obs) // args.balls][: args.balls], args.eps)


if __name__ == "__main__":
    main()
