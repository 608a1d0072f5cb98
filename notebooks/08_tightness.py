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
# *Beyond the paper.* CARRL acts on a lower bound of each Q-value over the ball; a loose bound makes
# the agent more conservative than the ball itself justifies. The paper relies on Fast-Lin, whose
# bounds its authors report to lie within about 10 % (at most 35 %) of LP-based bounds. Here we
# measure, on states from real episodes of the shipped DQN (the paper's test cases), how far each
# relaxation's bounds lie from the *exact* extremes (a mixed-integer program,
# `carrl.certify.exact.exact_q_bounds`, minimum and maximum of every Q-value over the ball) as ε
# grows: Fast-Lin (the paper's), and as our extensions CROWN and interval bound propagation (IBP).
# The ball is the sensed-position model's (ε on `p_par, p_orth`, √2 ε on the gap).
#
# Two measures per state, action, side and ε: the absolute gap (`exact min - lower`, or
# `upper - exact max`, in Q units), and the relative gap: the absolute one divided by the true
# swing (`Q(s) - exact min`, or `exact max - Q(s)`): 0 = exact; 0.1 = "within 10 %". The
# exact program is a stricter reference than an LP relaxation.

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (a minute) or "full" (a few minutes)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
seed: int = 0  # the paper's seed file (0-4) of the episodes the states come from

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import math
import time

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.certify import TECHNIQUES as BOUND_METHODS
from carrl.certify.ball import Ball
from carrl.certify.exact import exact_q_bounds
from carrl.certify.network import q_network
from carrl.domains.collision_avoidance import SENSED_POSITION, paper_cases
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import Claim, Estimate, at_most, claims_markdown, write_record
from carrl.paper.figures import bound_tightness
from carrl.paper.protocol import THRESHOLDS, check_mode

check_mode(mode)
torch.set_num_threads(1)
n_states = {"smoke": 1, "quick": 4, "full": 8}[mode]
eps_values = {"smoke": [0.1], "quick": [0.05, 0.1, 0.2], "full": [0.02, 0.05, 0.1, 0.2]}[mode]
net = q_network(load_model(model_name))
METHODS = {"fast-lin": "Fast-Lin (paper)", "crown": "CROWN (ours)", "ibp": "IBP (ours)"}

# %% [markdown]
# ## States from real episodes
#
# The nominal DQN drives the first 20 cases of the paper's seed file `seed` (opponents cycling
# by case index); we draw `n_states` decisions taken within 2 m (surface gap) of the other agent,
# where the bounds matter.

# %%
traj = rollout(net, paper_cases(seed, 20), "mixed")
t_idx, e_idx = np.nonzero(traj.active & (traj.true_obs[..., 10] < 2.0))
pick = np.random.default_rng(seed).choice(len(t_idx), size=min(n_states, len(t_idx)),
                                          replace=False)
states = traj.observed_obs[t_idx[pick], e_idx[pick]]
display(Markdown(f"{len(states)} states from {len(np.unique(e_idx[pick]))} episodes; "
                 f"surface gaps {[round(float(g), 2) for g in states[:, 10]]} m."))

# %%
rows, timing = [], dict.fromkeys(["exact (MILP)", *METHODS], 0.0)
with torch.no_grad():
    nominal = net(torch.as_tensor(states)).double().numpy()
for eps in eps_values:
    ball = Ball(states, SENSED_POSITION.radius(states, eps, math.inf))
    start = time.perf_counter()
    exact = exact_q_bounds(net, ball)
    timing["exact (MILP)"] += time.perf_counter() - start
    lo_x, hi_x = exact.lower.numpy(), exact.upper.numpy()
    for method, label in METHODS.items():
        start = time.perf_counter()
        bounds = BOUND_METHODS[method](net, ball, torch.float64)  # the relaxation, not rounding
        timing[method] += time.perf_counter() - start
        for side, gap, swing in (
                ("lower", lo_x - bounds.lower.double().numpy(), nominal - lo_x),
                ("upper", bounds.upper.double().numpy() - hi_x, hi_x - nominal)):
            for s, a in np.ndindex(gap.shape):
                rows.append({"eps": eps, "method": label, "side": side, "state": s, "action": a,
                             "gap": max(gap[s, a], 1e-7),  # a floor for the log scale
                             "relative_gap": max(gap[s, a], 1e-7) / swing[s, a]
                             if swing[s, a] > 1e-6 else np.nan})
gaps = pd.DataFrame(rows)
worst = float(gaps["gap"].min())
if worst < -1e-5:
    raise AssertionError(f"a relaxation's bound lies inside the exact extremes by {-worst}")
fig = bound_tightness(gaps[gaps["side"] == "lower"].dropna())
save_figure(fig, out_dir, "08_tightness")
fig

# %% [markdown]
# Lower bounds (what CARRL acts on) above; the table has both sides: the median relative gap
# and the share of (state, action) pairs within 10 % of the exact value, per method and ε.

# %%
summary = gaps.dropna().groupby(["side", "method", "eps"]).agg(
    median_relative_gap=("relative_gap", "median"),
    within_10pct=("relative_gap", lambda x: float(np.mean(x <= 0.1))),
    mean_gap=("gap", "mean")).reset_index()
shown = summary.assign(**{"median relative gap (%)": 100 * summary["median_relative_gap"],
                          "within 10 % of exact (% of cases)": 100 * summary["within_10pct"]})
display(table(shown.rename(columns={"side": "bound", "eps": "ε (m)"}).pivot_table(
    index=["bound", "ε (m)"], columns="method",
    values=["median relative gap (%)", "within 10 % of exact (% of cases)"]), digits=1,
    index=True))

# %% [markdown]
# ## The paper's figure for Fast-Lin, and what it costs
#
# Rule: Fast-Lin's median relative gap of the lower bound over all states, actions and ε at
# most 10 % (reproduced), at most 35 % (partly), more: not reproduced, with a bootstrap 95 %
# interval over the (state, action, ε) cases (`carrl.paper.protocol.THRESHOLDS["tightness"]`:
# 35 % is the largest gap to LP-based bounds the Fast-Lin paper reports). Note the reference:
# the exact extremes, not an LP relaxation, so our gaps can only be larger than the paper's.

# %%
lower = gaps[(gaps["side"] == "lower")].dropna()
fast = lower[lower["method"] == METHODS["fast-lin"]]["relative_gap"].to_numpy()
rng = np.random.default_rng(seed)
boot = np.median(fast[rng.integers(0, len(fast), size=(2000, len(fast)))], axis=1)
median = Estimate(float(np.median(fast)), *map(float, np.percentile(boot, [2.5, 97.5])))
crown = lower[lower["method"] == METHODS["crown"]].set_index(["eps", "state", "action"])
fl = lower[lower["method"] == METHODS["fast-lin"]].set_index(["eps", "state", "action"])
tighter = int((crown["gap"] < fl.loc[crown.index, "gap"] - 1e-9).sum())
looser = int((crown["gap"] > fl.loc[crown.index, "gap"] + 1e-9).sum())
claims = [Claim.judged(
    "Sec. 1 (Fast-Lin)", "its bound has been shown to be within 10% error of the true bound",
    f"median {100 * median.mean:.1f} % [{100 * median.lo:.1f}, {100 * median.hi:.1f}]",
    at_most(median, *THRESHOLDS["tightness"].pair),
    "Fast-Lin's median relative gap of the lower bound")]
display(Markdown(claims_markdown(claims)))
n_bounds = len(states) * len(eps_values)
cost = pd.Series({("exact (MILP)" if k.startswith("exact") else METHODS[k]): 1e3 * v / n_bounds
                  for k, v in timing.items()}, name="ms per state (all 11 actions)")
display(table(cost.to_frame().rename_axis("method"), index=True))
display(Markdown(
    f"CROWN's lower bound is tighter than Fast-Lin's in **{tighter}** of {len(crown)} cases and "
    f"looser in **{looser}** (ours). The exact program costs "
    f"**{cost['exact (MILP)'] / cost[METHODS['fast-lin']]:.0f}x** Fast-Lin's time per state "
    "(minimum and maximum): fine for measuring, far too slow to act on every step."))
record = write_record(out_dir, "08_tightness", {
    "summary": summary.fillna(-1.0), "fast_lin_median_relative_gap": median.mean,
    "crown_tighter": tighter, "crown_looser": looser, "n_cases": len(crown),
    "ms_per_state": cost.to_dict(), "worst_gap": worst}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`08_tightness.json <records/08_tightness.json>`.
