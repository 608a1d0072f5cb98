# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Runtime of a certified decision
#
# The paper (Sec. 5.1): "querying the policy took ~20 ms. One forward pass with certified bounds
# took ~2 ms, which compares to a forward pass of our nominal DQN of ~1 ms. In our
# implementation, we inefficiently query the network once for each of the 11 actions. The
# runtime could be reduced by parallelizing the action queries."
#
# We measure the same quantities on this machine, on one CPU thread, for the shipped
# 11-64-64-11 collision-avoidance DQN and real observations (the paper's test cases): the
# nominal forward pass; Fast-Lin (the paper's bounds) and, as our extensions, CROWN and IBP,
# bounding all 11 actions in one batched pass (`carrl.certify`); Fast-Lin queried once per
# action, 11 calls, as the paper did; and a whole CARRL decision with Fast-Lin
# (`CARRLPolicy.predict`: the ball, the bounds, the argmax and the certified-action flag). Each
# at batch 1 (one agent deciding) and batch 1024 (a batched evaluation sweep). The ball is the
# sensed-position model's: ε on `p_par, p_orth`, √2 ε on the gap. The bounds run in numpy
# (`carrl.certify`), the nominal forward pass in torch (the network's `torch.nn` layers): the
# ratios below therefore also hold the two libraries' different overheads per call, which weigh
# most at batch 1 (see the page on what differs from the paper).

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" or "full" (more repetitions)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
eps: float = 0.1  # m, CARRL's radius on the other agent's sensed position

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import math
import platform
import time

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display
from threadpoolctl import threadpool_limits

from carrl.certify import TECHNIQUES as BOUND_METHODS
from carrl.certify import prepare
from carrl.certify.ball import Ball
from carrl.certify.network import linear_relu_layers, q_network
from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import Claim, Estimate, at_most, claims_markdown, write_record
from carrl.paper.figures import runtime_bars
from carrl.paper.protocol import THRESHOLDS, check_mode
from carrl.policy import CARRLPolicy

check_mode(mode)
torch.set_num_threads(1)
threadpool_limits(limits=1)  # numpy's BLAS on one thread too, like torch: one core per decision
repeats = {"smoke": {1: 5, 1024: 2}, "quick": {1: 300, 1024: 30},
           "full": {1: 2000, 1024: 200}}[mode]
net = q_network(load_model(model_name)).eval()
policy = CARRLPolicy(net, eps, sensor=SENSED_POSITION, method="fast-lin")
cases = np.concatenate([paper_cases(seed, 205) for seed in range(5)])[:1024]
observations = BatchedCollisionAvoidance(cases, "mixed").reset()


def single_action_net(action: int) -> torch.nn.Sequential:
    """The DQN restricted to one output: what the paper queried 11 times per decision."""
    layers = linear_relu_layers(net)
    modules: list[torch.nn.Module] = []
    for index, (weight, bias) in enumerate(layers):
        last = index == len(layers) - 1
        rows = slice(action, action + 1) if last else slice(None)
        linear = torch.nn.Linear(weight.shape[1], weight[rows].shape[0])
        with torch.no_grad():
            linear.weight.copy_(weight[rows])
            linear.bias.copy_(bias[rows])
        modules += [linear] if last else [linear, torch.nn.ReLU()]
    return torch.nn.Sequential(*modules)


per_action = [single_action_net(a) for a in range(11)]


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in milliseconds, after 3 warm-up calls."""
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


# %%
NUMPY_FORWARD = "nominal forward in numpy (the bounds' arithmetic)"
prepared = prepare(net)  # the bounds' snapshot of the weights; its forward pass is numpy's
LABELS = {"fast-lin": "Fast-Lin, all actions (paper's bounds)",
          "crown": "CROWN, all actions (ours)", "ibp": "IBP, all actions (ours)"}
rows = []
for batch in (1, 1024):
    obs_np = observations[:batch]
    obs = torch.as_tensor(obs_np)
    ball = Ball(obs_np, SENSED_POSITION.radius(obs_np, eps, math.inf))
    candidates = {"nominal forward": lambda obs=obs: net(obs),
                  NUMPY_FORWARD: lambda obs=obs_np: prepared.forward(obs)}
    for method, label in LABELS.items():
        candidates[label] = lambda ball=ball, fn=BOUND_METHODS[method]: fn(net, ball)
    candidates["Fast-Lin, 11 queries (paper's way)"] = lambda ball=ball: [
        BOUND_METHODS["fast-lin"](single, ball) for single in per_action]
    candidates["CARRL decision (predict)"] = lambda obs=obs_np: policy.predict(obs)
    with torch.no_grad():
        for what, fn in candidates.items():
            rows.append({"what": what, "batch": batch, "ms": median_ms(fn, repeats[batch])})
timings = pd.DataFrame(rows)
fig = runtime_bars(timings)
save_figure(fig, out_dir, "07_runtime")
fig

# %%
order = list(dict.fromkeys(timings["what"]))
timing_table = timings.pivot(index="what", columns="batch", values="ms").loc[order]
nominal = timing_table.loc["nominal forward"]
timing_table.columns = [f"batch {b}: ms per call" for b in timing_table.columns]
timing_table["batch 1: x nominal"] = timing_table.iloc[:, 0] / nominal[1]
timing_table["batch 1024: x nominal"] = timing_table.iloc[:, 1] / nominal[1024]
timing_table["batch 1024: us per observation"] = 1e3 * timing_table.iloc[:, 1] / 1024
display(table(timing_table.rename_axis("computation"),
              digits={c: 1 if "x nominal" in c else 3 for c in timing_table.columns},
              index=True))
numpy_ratio = {batch: timing_table.loc[NUMPY_FORWARD].iloc[i] / nominal[batch]
               for i, batch in enumerate((1, 1024))}
display(Markdown(
    "The ratios are to torch's forward pass (what SB3's `predict` runs), while the bounds run "
    "in numpy. The same forward pass in numpy, on the bounds' snapshot of the weights, takes "
    f"**{numpy_ratio[1]:.2f}x** torch's time at batch 1 and **{numpy_ratio[1024]:.2f}x** at "
    "batch 1024: that much of every ratio above is the two libraries' overhead per call, not "
    "the bounds' work."))

# %% [markdown]
# ## Compared with the paper
#
# Absolute times depend on the machine (the paper's is not stated); the *ratios* are what
# travels, so the claims below compare ratios. Rules: the certified pass costs at most the
# paper's 2x a nominal pass (reproduced; at most 4x: partly); one decision at most the paper's
# 20x (reproduced; at most 40x: partly); one pass over all actions is faster than the paper's
# 11 queries (reproduced if at least 5x faster; partly if faster at all). Each threshold and
# where it comes from: `carrl.paper.protocol.THRESHOLDS` ("partly" at twice an approximate
# number of the paper is our convention for its "~", `PARTLY_FACTOR`).

# %%
ms = timings.set_index(["what", "batch"])["ms"]
pass_ratio = ms[LABELS["fast-lin"], 1] / ms["nominal forward", 1]
decision_ratio = ms["CARRL decision (predict)", 1] / ms["nominal forward", 1]
queries_ratio = ms["Fast-Lin, 11 queries (paper's way)", 1] / ms[LABELS["fast-lin"], 1]
comparison = pd.DataFrame(
    {"paper (ms)": [1.0, 2.0, 20.0],
     "ours, batch 1 (ms)": [ms["nominal forward", 1], ms[LABELS["fast-lin"], 1],
                            ms["CARRL decision (predict)", 1]],
     "paper: x nominal": [1.0, 2.0, 20.0],
     "ours: x nominal": [1.0, pass_ratio, decision_ratio]},
    index=["nominal forward pass", "forward pass with certified bounds (Fast-Lin)",
           "one CARRL decision"])
display(table(comparison, digits=1, index=True))
claims = [
    Claim.judged("Sec. 5.1 runtime", "One forward pass with certified bounds took ~2ms, which "
                 "compares to a forward pass of our nominal DQN of ~1ms",
                 f"{pass_ratio:.1f}x nominal",
                 at_most(Estimate.exact(pass_ratio), *THRESHOLDS["runtime_pass"].pair, "x"),
                 "Fast-Lin pass / nominal pass, batch 1"),
    Claim.judged("Sec. 5.1 runtime", "querying the policy took ~20ms",
                 f"{decision_ratio:.1f}x nominal",
                 at_most(Estimate.exact(decision_ratio), *THRESHOLDS["runtime_decision"].pair, "x"),
                 "CARRL decision / nominal pass, batch 1"),
    Claim.judged("Sec. 5.1 runtime", "The runtime could be reduced by parallelizing the action "
                 "queries", f"{queries_ratio:.1f}x faster",
                 at_most(Estimate.exact(1.0 / queries_ratio), *THRESHOLDS["runtime_queries"].pair),
                 "time of one pass over all actions / time of 11 queries, batch 1"),
]
display(Markdown(claims_markdown(claims)))
display(Markdown(
    f"Measured in this run on {platform.processor() or platform.machine()}, one torch thread, "
    f"{mode} mode ({repeats[1]} repetitions at batch 1). Bounding all 11 actions in one pass "
    f"instead of 11 separate queries is **{queries_ratio:.1f}x** faster at batch 1, the "
    f"parallelisation the paper suggested; a whole CARRL decision costs "
    f"**{decision_ratio:.1f}x** a nominal forward pass (paper: ~20x). At batch 1024, a "
    f"certified decision costs **{1e3 * ms['CARRL decision (predict)', 1024] / 1024:.1f} us** "
    "per observation."))

# %% [markdown]
# ## Larger networks
#
# The paper (Sec. 5.1): the runtime "should remain low for larger networks, as [Weng et al.
# 2018] shows that the runtime scales linearly with the network size". We time one CARRL
# decision (Fast-Lin, all 11 actions, batch 1, the same ball) on networks of the same inputs and
# outputs with two hidden layers of 64 to 1024 neurons (random weights: the cost does not depend
# on them beyond which neurons are undecided), and fit `time ∝ size^k` in log-log over the
# number of weights. Rule: `k` at most 1.2 (linear, with 0.2 for timing noise on a shared CPU):
# reproduced; at most 2: partly (polynomial); more: not reproduced
# (`THRESHOLDS["runtime_scaling"]`).

# %%
WIDTHS = {"smoke": (64, 256), "quick": (64, 128, 256, 512), "full": (64, 128, 256, 512, 1024)}[
    mode]
size_repeats = {"smoke": 3, "quick": 20, "full": 50}[mode]
obs1 = observations[:1]
size_rows = []
for width in WIDTHS:
    with torch.random.fork_rng():
        torch.manual_seed(width)
        wide = torch.nn.Sequential(torch.nn.Linear(obs1.shape[1], width), torch.nn.ReLU(),
                                   torch.nn.Linear(width, width), torch.nn.ReLU(),
                                   torch.nn.Linear(width, 11))
    decide = CARRLPolicy(wide, eps, sensor=SENSED_POSITION, method="fast-lin")
    weights = sum(p.numel() for p in wide.parameters() if p.ndim == 2)
    size_rows.append({"hidden layers": f"{width} x {width}", "weights": weights,
                      "ms per decision": median_ms(lambda d=decide: d.predict(obs1), size_repeats)})
sizes = pd.DataFrame(size_rows)
exponent = float(np.polyfit(np.log(sizes["weights"]), np.log(sizes["ms per decision"]), 1)[0])
display(table(sizes, digits={"ms per decision": 3}))
claims.append(Claim.judged(
    "Sec. 5.1 runtime", "should remain low for larger networks, as [Weng et al. 2018] shows "
    "that the runtime scales linearly with the network size",
    f"time ∝ weights^{exponent:.2f} from {sizes['weights'].iloc[0]:,} to "
    f"{sizes['weights'].iloc[-1]:,} weights",
    at_most(Estimate.exact(exponent), *THRESHOLDS["runtime_scaling"].pair),
    "the exponent k of a CARRL decision's time against the number of weights"))
display(Markdown(claims_markdown(claims[-1:])))

# %%
record = write_record(out_dir, "07_runtime", {
    "timings": timings, "pass_ratio": pass_ratio, "decision_ratio": decision_ratio,
    "queries_ratio": queries_ratio, "sizes": sizes, "size_exponent": exponent,
    "numpy_forward_ratio": {f"batch {b}": r for b, r in numpy_ratio.items()}}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`07_runtime.json <records/07_runtime.json>`.
