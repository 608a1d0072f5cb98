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
# The paper (Sec. 4): "querying the policy took ~20 ms. One forward pass with certified bounds
# took ~2 ms, which compares to a forward pass of our nominal DQN of ~1 ms. In our
# implementation, we inefficiently query the network once for each of the 11 actions. The
# runtime could be reduced by parallelizing the action queries."
#
# We measure the same quantities on this machine, on one CPU thread, for the shipped
# 11-64-64-11 collision-avoidance DQN and real observations: the nominal forward pass; IBP,
# Fast-Lin and CROWN bounding all 11 actions in one batched pass (what `carrl.bounds.q_bounds`
# does); CROWN queried once per action, 11 calls, as the paper did; and a whole CARRL decision
# (`CARRLPolicy.predict`: bounds, argmax and the certified-action flag). Each at batch 1 (one
# agent deciding) and batch 1024 (a batched evaluation sweep).

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "collision-avoidance"  # a shipped model name or an SB3 .zip path
eps: float = 0.1  # m, robustness radius on the other agent's observed position

# %%
# %matplotlib inline
import platform
import time

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.bounds import prepare, q_bounds
from carrl.defense import CARRLPolicy, eps_vector
from carrl.envs import OBS_NAMES, OTHER_POSITION, BatchedCollisionAvoidance, test_cases
from carrl.models import load_model
from carrl.networks import linear_relu_layers, q_network
from carrl.plots import runtime_bars, save_figure

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
repeats = {"smoke": {1: 5, 1024: 2}, "quick": {1: 300, 1024: 30},
           "full": {1: 2000, 1024: 200}}[mode]
net = q_network(load_model(model_name)).eval()
prepared = prepare(net)
eps_vec = eps_vector(eps, len(OBS_NAMES), OTHER_POSITION)
policy = CARRLPolicy(net, eps_vec, method="crown")
cases = test_cases(1024, seed=0, opponent="mixed")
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


per_action = [prepare(single_action_net(a)) for a in range(prepared.n_outputs)]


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
rows = []
for batch in (1, 1024):
    obs = torch.as_tensor(observations[:batch])
    obs_np = observations[:batch]
    candidates = {
        "nominal forward": lambda obs=obs: net(obs),
        "IBP, all actions": lambda obs=obs: q_bounds(prepared, obs, eps_vec, method="ibp"),
        "Fast-Lin, all actions":
            lambda obs=obs: q_bounds(prepared, obs, eps_vec, method="fast-lin"),
        "CROWN, all actions": lambda obs=obs: q_bounds(prepared, obs, eps_vec, method="crown"),
        "CROWN, 11 queries (paper's way)": lambda obs=obs: [
            q_bounds(single, obs, eps_vec, method="crown") for single in per_action],
        "CARRL decision (predict)": lambda obs=obs_np: policy.predict(obs),
    }
    with torch.no_grad():
        for what, fn in candidates.items():
            rows.append({"what": what, "batch": batch, "ms": median_ms(fn, repeats[batch])})
timings = pd.DataFrame(rows)
fig = runtime_bars(timings)
save_figure(fig, out_dir, "07_runtime")
fig

# %%
order = list(dict.fromkeys(timings["what"]))
table = timings.pivot(index="what", columns="batch", values="ms").loc[order]
nominal = table.loc["nominal forward"]
table.columns = [f"batch {b}: ms per call" for b in table.columns]
table["batch 1: x nominal"] = table.iloc[:, 0] / nominal[1]
table["batch 1024: x nominal"] = table.iloc[:, 1] / nominal[1024]
table["batch 1024: us per observation"] = 1e3 * table.iloc[:, 1] / 1024
display(table.round(3))

# %% [markdown]
# ## Compared with the paper

# %%
ms = timings.set_index(["what", "batch"])["ms"]
paper = pd.DataFrame(
    {
        "paper (ms)": [1.0, 2.0, 20.0],
        "ours, batch 1 (ms)": [ms["nominal forward", 1], ms["CROWN, all actions", 1],
                               ms["CARRL decision (predict)", 1]],
        "ours, 11 queries (ms)": [np.nan, np.nan, ms["CROWN, 11 queries (paper's way)", 1]],
    },
    index=["nominal forward pass", "forward pass with certified bounds", "one CARRL decision"],
)
display(paper.round(3))
speedup = ms["CROWN, 11 queries (paper's way)", 1] / ms["CROWN, all actions", 1]
display(Markdown(
    f"Measured in this run on {platform.processor() or platform.machine()}, one torch thread, "
    f"{mode} mode ({repeats[1]} repetitions at batch 1). Bounding all 11 actions in one pass "
    f"instead of 11 separate queries is **{speedup:.1f}x** faster at batch 1, the "
    f"parallelisation the paper suggested; a whole CARRL decision costs "
    f"**{ms['CARRL decision (predict)', 1] / ms['nominal forward', 1]:.1f}x** a nominal forward "
    f"pass (paper: ~20x). At batch 1024, a certified decision costs "
    f"**{1e3 * ms['CARRL decision (predict)', 1024] / 1024:.1f} us** per observation. "
    f"Absolute numbers depend on the machine; the ratios are the comparison that travels."))
