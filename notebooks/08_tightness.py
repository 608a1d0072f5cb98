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
# # How tight are the certified bounds?
#
# *Beyond the paper.* CARRL acts on a lower bound of each Q-value over the ε-box; a loose bound
# makes the agent more conservative than the ball itself justifies. The paper relies on
# Fast-Lin, whose bounds its authors report to lie within about 10 % (at most 35 %) of LP-based
# bounds. Here we measure, on states from real episodes of the shipped DQN, how far below the
# *exact* minimum (a mixed-integer program, `carrl.exact.exact_q_bounds`) each relaxation's
# lower bound lies, as ε grows: interval bound propagation (IBP), Fast-Lin and CROWN.
#
# Two measures per state, action and ε: the absolute gap `exact - lower` (Q units), and the
# relative gap `(exact - lower) / (Q(s) - exact)`: how much further than the true worst case
# the bound drops below the nominal value Q(s) (0 = exact; 0.1 = "within 10 %").

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "collision-avoidance"  # a shipped model name or an SB3 .zip path
seed: int = 0  # seed of the test cases and of the states drawn from them

# %%
# %matplotlib inline
import time

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.ball import Ball
from carrl.bounds import prepare, q_bounds
from carrl.defense import eps_vector
from carrl.envs import OBS_NAMES, OTHER_POSITION, test_cases
from carrl.evaluate import rollout
from carrl.exact import exact_q_bounds
from carrl.models import load_model
from carrl.networks import q_network
from carrl.plots import bound_tightness, save_figure

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
n_states = {"smoke": 1, "quick": 6, "full": 40}[mode]
eps_values = {"smoke": [0.1], "quick": [0.02, 0.05, 0.1, 0.2, 0.4],
              "full": [0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6]}[mode]
model = load_model(model_name)
net = q_network(model)
prepared = prepare(net)

# %% [markdown]
# ## States from real episodes
#
# The nominal DQN drives 20 test cases (seed `seed`, mixed opponents); we draw `n_states`
# decisions taken within 2 m (surface gap) of the other agent, where the bounds matter.

# %%
traj = rollout(model, test_cases(20, seed=seed, opponent="mixed"), "mixed", seed=seed)
t_idx, e_idx = np.nonzero(traj.active & (traj.true_obs[..., 10] < 2.0))
pick = np.random.default_rng(seed).choice(len(t_idx), size=min(n_states, len(t_idx)),
                                          replace=False)
states = traj.observed_obs[t_idx[pick], e_idx[pick]]
display(Markdown(f"{len(states)} states from {len(np.unique(e_idx[pick]))} episodes; "
                 f"surface gaps {[round(float(g), 2) for g in states[:, 10]]} m."))

# %%
rows, timing = [], {"exact (MILP)": 0.0, "crown": 0.0, "fast-lin": 0.0, "ibp": 0.0}
with torch.no_grad():
    nominal = net(torch.as_tensor(states)).numpy()
for eps in eps_values:
    eps_vec = eps_vector(eps, len(OBS_NAMES), OTHER_POSITION)
    start = time.perf_counter()
    exact = exact_q_bounds(prepared, Ball(states, eps_vec)).lower.numpy()
    timing["exact (MILP)"] += time.perf_counter() - start
    drop = nominal - exact
    for method in ("ibp", "fast-lin", "crown"):
        start = time.perf_counter()
        lower = q_bounds(prepared, states, eps_vec, method=method).lower.numpy()
        timing[method] += time.perf_counter() - start
        gap = exact - lower
        for s, a in np.ndindex(gap.shape):
            rows.append({"eps": eps, "method": method, "state": s, "action": a,
                         "gap": max(gap[s, a], 1e-7),  # floor for the log scale
                         "relative_gap": max(gap[s, a], 1e-7) / drop[s, a]
                         if drop[s, a] > 1e-6 else np.nan})
gaps = pd.DataFrame(rows)
assert (gaps["gap"] >= -1e-5).all(), "a relaxation's bound lies above the exact minimum"
fig = bound_tightness(gaps.dropna())
save_figure(fig, out_dir, "08_tightness")
fig

# %%
summary = gaps.groupby(["method", "eps"]).agg(
    mean_gap=("gap", "mean"), median_relative_gap=("relative_gap", "median"),
    within_10pct=("relative_gap", lambda x: float(np.mean(x.dropna() <= 0.1))),
).unstack("method")
display(summary.round(3))

# %% [markdown]
# ## What it costs

# %%
n_bounds = len(states) * len(eps_values)
cost = pd.Series({k: 1e3 * v / n_bounds for k, v in timing.items()},
                 name="ms per state (all 11 actions)")
display(cost.to_frame().round(3))
crown = gaps[gaps["method"] == "crown"]
fast_lin = gaps[gaps["method"] == "fast-lin"]
display(Markdown(
    f"Over all states, actions and ε here, CROWN's lower bound is within 10 % of the exact drop "
    f"in **{np.mean(crown['relative_gap'].dropna() <= 0.1):.0%}** of the cases, Fast-Lin's in "
    f"**{np.mean(fast_lin['relative_gap'].dropna() <= 0.1):.0%}** (the paper's cited figure: "
    f"Fast-Lin within ~10 % of LP-based bounds; the exact minimum is a stricter reference than "
    f"an LP relaxation). The MILP costs "
    f"**{cost['exact (MILP)'] / cost['crown']:.0f}x** CROWN's time per state: fine for "
    f"measuring, far too slow to act on every step."))
