"""Speed of CARRL's certified decision on the shipped MinAtar Breakout conv DQN, side by side.

Needs the optional extra carrl[minatar] (environment.lock installs it). Prints median times (one
CPU thread) at batch 1 and 1024 on frames the shipped DQN meets in greedy play, with an L_inf
ball of ``--eps`` on every pixel: the nominal forward pass (SB3's ``q_net`` on ``(B, 4, 10, 10)``
float32 images), IBP, Fast-Lin and CROWN for all 6 actions on the prepared (dense-lowered)
network in float32 and float64, and the CARRL policy's whole decision (``decide_checked``:
ball, Fast-Lin in float64 as the sweeps run it, argmax, certificate), each as a ratio to the
nominal pass. Then where the time goes: the dense products the relaxation's back-substitution
does through the lowered conv (``A @ W_conv`` with ``A`` the second layer's 2 x 128 rows per
ball) against the same product done as a transposed convolution, the structured alternative;
and a cProfile of Fast-Lin at batch 64. Last, bound tightness against the exact MILP on a small
conv net (the MinAtar net's 1,152 ReLUs are beyond the MILP).

    .venv/bin/python benchmarks/bench_minatar.py [--eps 0.01] [--rounds 5] [--balls 10]

``--clock process`` (the default) counts this process's CPU time, which other processes on a
shared machine disturb far less than the wall clock.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import math  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

# the same interleaved timing as the MLP benchmark (run as a script: benchmarks/ is on the path)
from bench_bounds import CLOCKS, median_times  # noqa: E402
from torch import nn  # noqa: E402

from carrl.certify import TECHNIQUES, prepare  # noqa: E402
from carrl.certify.ball import Ball  # noqa: E402
from carrl.certify.exact import exact_q_bounds  # noqa: E402
from carrl.certify.kernel import bound_arrays  # noqa: E402
from carrl.certify.techniques import KERNELS  # noqa: E402
from carrl.models import load_model  # noqa: E402
from carrl.policy import CARRLPolicy  # noqa: E402

try:
    from carrl.domains.minatar import PIXELS, MinAtarBatch
except ImportError as error:
    raise SystemExit(f"bench_minatar: {error}") from error


def frames(model, n: int) -> np.ndarray:
    """``n`` flat observations of greedy play (episodes of seed 0), the states the DQN meets."""
    batch = MinAtarBatch([(0, e) for e in range(64)])
    obs, seen = batch.reset(), []
    while sum(len(o) for o in seen) < n and batch.active.any():
        seen.append(obs[batch.active])
        actions, _ = model.predict(obs.reshape(-1, 4, 10, 10), deterministic=True)
        obs = batch.step(actions)[0]
    return np.concatenate(seen)[:n].astype(np.float64)


def speed_table(model, obs: np.ndarray, eps: float, calls: int, rounds: int,
                clock: Callable[[], float]) -> dict[str, float]:
    """Time every candidate on the balls of ``obs``; print them with their ratio to nominal."""
    images = torch.as_tensor(obs.reshape(-1, 4, 10, 10), dtype=torch.float32)
    ball = Ball(obs, np.full(obs.shape[1], eps), math.inf)
    nets = {"float32": prepare(model, torch.float32), "float64": prepare(model, torch.float64)}
    policy = CARRLPolicy(model, eps, sensor=PIXELS, method="fast-lin")
    errors = PIXELS.errors(eps)

    def nominal() -> torch.Tensor:
        with torch.no_grad():
            return model.q_net(images)

    candidates: dict[str, Callable[[], object]] = {"nominal forward (SB3 q_net)": nominal}
    for dtype, prepared in nets.items():
        for method, kernel in KERNELS.items():
            candidates[f"{method}, 6 actions, {dtype}"] = (
                lambda p=prepared, k=kernel: bound_arrays(p, ball, *k))
    candidates["CARRL decision, fast-lin, float64"] = lambda: policy.decide_checked(obs, errors)
    times = median_times(candidates, calls, rounds, clock)
    base = times["nominal forward (SB3 q_net)"]
    print(f"\nbatch {len(obs)}: median per call over {rounds} rounds of {calls} calls")
    print(f"  {'':36s} {'time':>11s} {'per ball':>11s} {'x nominal':>10s}")
    for name, t in times.items():
        print(f"  {name:36s} {t * 1e3:8.3f} ms {t * 1e3 / len(obs):8.4f} ms {t / base:9.1f}x")
    return times


def where_the_time_goes(model, obs: np.ndarray, eps: float, clock: Callable[[], float]) -> None:
    """The back-substitution's big product through the lowered conv, dense vs as a conv."""
    prepared = prepare(model, torch.float64)
    conv = model.q_net.features_extractor.cnn[0]
    dense = torch.tensor(prepared.W[1], dtype=torch.float64)  # the lowered conv (a copy)
    batch, n_rows = 64, 128
    rows = torch.randn(batch, n_rows, dense.shape[0], dtype=torch.float64)
    kernel = conv.weight.detach().double()
    as_maps = rows.reshape(batch * n_rows, 16, 8, 8)

    def dense_product() -> torch.Tensor:
        return rows @ dense

    def transposed_conv() -> torch.Tensor:
        return F.conv_transpose2d(as_maps, kernel)

    np.testing.assert_allclose(dense_product().reshape(-1, 400).numpy(),
                               transposed_conv().reshape(-1, 400).numpy(), atol=1e-9)
    times = median_times({"dense": dense_product, "conv_transpose2d": transposed_conv}, 1, 5,
                         clock)
    macs = batch * n_rows * dense.shape[0] * dense.shape[1]
    print(f"\nwhere the time goes: A @ W_conv for {batch} balls (A: the 128 rows of the second "
          f"layer's bounds, Fast-Lin's one slope per neuron; CROWN has 2 x 128), W_conv: the "
          f"lowered conv, {dense.shape[0]} x {dense.shape[1]}, "
          f"{100 * (dense != 0).double().mean():.0f} % non-zero): {macs / 1e9:.2f} G "
          "multiply-adds dense")
    for name, t in times.items():
        print(f"  {name:18s} {t * 1e3 / batch:8.3f} ms per ball")
    ball = Ball(obs[:batch], np.full(obs.shape[1], eps), math.inf)
    profile = cProfile.Profile()
    profile.enable()
    bound_arrays(prepared, ball, *KERNELS["fast-lin"])
    profile.disable()
    out = io.StringIO()
    pstats.Stats(profile, stream=out).sort_stats("tottime").print_stats(6)
    print(f"\ncProfile of Fast-Lin, float64, {batch} balls (top 6 by own time):")
    print("\n".join(line for line in out.getvalue().splitlines()
                    if line.strip() and not line.startswith(("   Ordered", "         "))))


def small_conv_net() -> nn.Sequential:
    """A MinAtar-shaped net small enough for the MILP: 2x5x5 -> conv 4@3x3 -> 12 -> 6."""
    torch.manual_seed(0)
    return nn.Sequential(nn.Unflatten(1, (2, 5, 5)), nn.Conv2d(2, 4, 3), nn.ReLU(), nn.Flatten(),
                         nn.Linear(36, 12), nn.ReLU(), nn.Linear(12, 6)).double()


def tightness(balls: int, eps: float) -> None:
    """Mean width of each method's bounds vs the exact (MILP) width on ``small_conv_net``."""
    net = small_conv_net()
    rng = np.random.default_rng(0)
    obs = (rng.uniform(size=(balls, 50)) < 0.3).astype(np.float64)
    ball = Ball(obs, np.full(50, eps), math.inf)
    start = time.perf_counter()
    exact = exact_q_bounds(net, ball)
    milp_s = time.perf_counter() - start
    lo, hi = exact.lower.numpy(), exact.upper.numpy()
    width = (hi - lo).mean()
    print(f"\ntightness, small conv net (2x5x5 -> conv 4@3x3 -> 12 -> 6, random weights), "
          f"{balls} binary images, L_inf eps {eps} ({2 * lo.size} MILPs, {milp_s:.1f} s)")
    print(f"  {'':10s} {'width':>10s} {'/ exact':>8s}")
    print(f"  {'exact':10s} {width:10.5f} {1.0:8.2f}")
    for method, technique in TECHNIQUES.items():
        b = technique(net, ball)
        lower, upper = b.lower.double().numpy(), b.upper.double().numpy()
        assert np.all(lower <= lo + 1e-6) and np.all(upper >= hi - 1e-6)
        print(f"  {method:10s} {(upper - lower).mean():10.5f} "
              f"{(upper - lower).mean() / width:8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--eps", type=float, default=0.01, help="L_inf radius on every pixel")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--balls", type=int, default=3, help="balls for the MILP comparison")
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="process")
    parser.add_argument("--batch", type=int, default=1024, help="the large batch")
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = CLOCKS[args.clock]
    model = load_model("minatar-breakout")
    obs = frames(model, args.batch)
    print(f"shipped MinAtar Breakout DQN (conv 4->16 3x3, 1024 -> 128 -> 6, float32), 1 thread, "
          f"L_inf eps {args.eps} on every pixel, {args.clock} time")
    tables = {1: speed_table(model, obs[:1], args.eps, 20, args.rounds, clock),
              args.batch: speed_table(model, obs, args.eps, 1, args.rounds, clock)}
    print("\nratios to the nominal pass (Fast-Lin, float32; the CARRL decision, float64):")
    for batch, times in tables.items():
        base = times["nominal forward (SB3 q_net)"]
        print(f"  batch {batch}: {times['fast-lin, 6 actions, float32'] / base:.0f}x, "
              f"{times['CARRL decision, fast-lin, float64'] / base:.0f}x")
    where_the_time_goes(model, obs, args.eps, clock)
    if args.balls:
        tightness(args.balls, 0.05)


if __name__ == "__main__":
    main()
