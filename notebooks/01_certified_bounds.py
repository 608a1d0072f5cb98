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
# # Certified bounds on one real state
#
# The paper's Fig. 1 gives the intuition: an adversary (or sensor noise) shifts the observed
# position of the other agent; a nominal DQN trusts the observation and takes the action that
# looks best, while CARRL assumes the true position can be anywhere in the ε-box around the
# observation and takes the action whose *guaranteed worst-case* value is best.
#
# Here we do it on a real decision of the shipped collision-avoidance DQN: we run the nominal
# DQN on test cases while uniform noise corrupts the other agent's observed position, pick the
# first decision (close to the other agent) where CARRL would act differently, and show the
# ε-box, the nominal Q-values and the certified lower bounds of every action from each bound
# method: interval bound propagation (IBP), Fast-Lin (the paper's relaxation), CROWN, and the
# exact minimum by mixed-integer programming (MILP).

# %% tags=["parameters"]
mode = "quick"
out_dir = "book/_generated"
model_name = "collision-avoidance"
eps = 0.2  # m, robustness radius on the other agent's observed position (p_par, p_orth)
sigma = 0.3  # m, uniform noise on the same two observations
opponent = "noncoop"
seed = 0

# %%
# %matplotlib inline
from dataclasses import replace

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display
from matplotlib.figure import Figure

from carrl.attacks import UniformNoise
from carrl.ball import Ball
from carrl.bounds import q_bounds
from carrl.defense import eps_vector
from carrl.envs import ACTIONS, OBS_NAMES, OTHER_POSITION, test_cases
from carrl.evaluate import rollout
from carrl.exact import exact_q_bounds
from carrl.networks import q_network
from carrl.plots import draw_trajectory, q_bounds_per_action, save_figure
from carrl.train import load_model

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
n_cases = {"smoke": 4, "quick": 20, "full": 20}[mode]
model = load_model(model_name)
net = q_network(model)
eps_vec = eps_vector(eps, len(OBS_NAMES), OTHER_POSITION)

# %% [markdown]
# ## Finding a decision where the defense matters
#
# The nominal DQN drives `n_cases` test cases (seed `seed`) against a non-cooperative agent
# with uniform noise of ±`sigma` on the observed position. Among its decisions taken within 1 m
# (surface gap) of the other agent we take the first one where the certified lower bounds rank
# the actions differently from the nominal Q-values (the closest approach if there is none).

# %%
cases = test_cases(n_cases, seed=seed)
traj = rollout(model, cases, opponent, UniformNoise(sigma, OTHER_POSITION, seed=seed), seed=seed)
t_idx, e_idx = np.nonzero(traj.active & (traj.true_obs[..., 10] < 1.0))
if len(t_idx):
    observed = torch.as_tensor(traj.observed_obs[t_idx, e_idx])
    lower = q_bounds(net, observed, eps_vec, method="crown").lower
    differs = (lower.argmax(1) != torch.as_tensor(traj.q_values[t_idx, e_idx]).argmax(1)).numpy()
    k = int(np.argmax(differs)) if differs.any() else 0
    step, episode = int(t_idx[k]), int(e_idx[k])
else:  # no close encounter at all (smoke mode): closest approach
    gap = np.where(traj.active, traj.true_obs[..., 10], np.inf)
    step, episode = (int(v) for v in np.unravel_index(np.argmin(gap), gap.shape))
obs = traj.observed_obs[step, episode]
true_obs = traj.true_obs[step, episode]
display(pd.DataFrame({"true": true_obs, "observed": obs}, index=OBS_NAMES).round(3))
display(Markdown(f"Test case {episode} (seed {seed}), decision {step}: the other agent is "
                 f"observed {np.hypot(*(obs[4:6] - true_obs[4:6])):.2f} m away from where it is."))

# %% [markdown]
# ## The scene
#
# The RL agent (blue) and the other agent (red) up to this decision; the dashed circle is where
# the RL agent *sees* the other agent, the black square the ε-box CARRL guards against (drawn
# in the agent's ego frame: one side along the direction to its goal).

# %%
(whole,) = traj.episodes([episode])
so_far = replace(whole, positions=whole.positions[: step + 1],
                 observed=whole.observed[: step + 1], outcome="running")
agent_pos, goal = traj.positions[step, episode, 0], cases[episode, 0, 2:4]
frame = float(np.arctan2(*(goal - agent_pos)[::-1]))
fig = Figure(figsize=(5.5, 5.0), layout="constrained")
ax = fig.subplots()
draw_trajectory(ax, so_far, perceived=traj.observed_other[step, episode],
                eps_box=eps_vec[list(OTHER_POSITION)], frame_angle=frame)
ax.set_title(f"case {episode}, decision {step}: eps = {eps} m, noise ±{sigma} m")
save_figure(fig, out_dir, "01_scene")
fig

# %% [markdown]
# ## Nominal Q-values and certified lower bounds per action
#
# Every bound is a guaranteed lower bound on `min Q(s, a)` over the ε-box; the exact minimum
# (MILP) is the best any such bound can be. IBP is cheap but loose; Fast-Lin and CROWN are
# linear relaxations and come much closer. The ring marks each curve's best action.

# %%
nominal_q = traj.q_values[step, episode]
rows = [{"method": "nominal", "action": a, "value": v} for a, v in enumerate(nominal_q)]
for method in ("ibp", "fast-lin", "crown"):
    lower = q_bounds(net, obs, eps_vec, method=method).lower[0].numpy()
    rows += [{"method": method, "action": a, "value": v} for a, v in enumerate(lower)]
exact = exact_q_bounds(net, Ball(obs, eps_vec)).lower[0].numpy()
rows += [{"method": "exact (MILP)", "action": a, "value": v} for a, v in enumerate(exact)]
table = pd.DataFrame(rows)
fig = q_bounds_per_action(table, actions_deg=np.degrees(ACTIONS))
fig.axes[0].set_title(f"Q-values of decision {step} of case {episode}, eps = {eps} m")
save_figure(fig, out_dir, "01_bounds_per_action")
fig

# %%
wide = table.pivot(index="action", columns="method", values="value")[
    ["nominal", "exact (MILP)", "crown", "fast-lin", "ibp"]]
wide.index = [f"{a} ({d:+.0f} deg)" for a, d in zip(wide.index, np.degrees(ACTIONS), strict=True)]
display(wide.round(3))

# %% [markdown]
# ## Are the bounds sound here?
#
# A sanity check on this state: the minimum of Q over 20,000 points sampled uniformly in the
# ε-box (plus its 4 corners) must lie above every certified lower bound, and above the exact
# minimum up to the sampling's reach.

# %%
rng = np.random.default_rng(seed)
samples = np.repeat(obs[None], 20_004, axis=0)
samples[:20_000, list(OTHER_POSITION)] += rng.uniform(-eps, eps, size=(20_000, 2))
samples[20_000:, list(OTHER_POSITION)] += eps * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
with torch.no_grad():
    sampled_min = net(torch.as_tensor(samples, dtype=torch.float32)).min(0).values.numpy()
crown = wide["crown"].to_numpy()
check = pd.DataFrame({"sampled min": sampled_min, "exact min": exact, "crown": crown})
assert np.all(check["crown"] <= check["exact min"] + 1e-4)
assert np.all(check["exact min"] <= check["sampled min"] + 1e-4)
display(Markdown(
    f"Largest gap between the sampled and the exact minimum: "
    f"**{(check['sampled min'] - check['exact min']).max():.4f}**; between the exact minimum "
    f"and CROWN's bound: **{(check['exact min'] - check['crown']).max():.4f}** (Q units)."))

# %% [markdown]
# ## The two decisions

# %%
nominal_action = int(np.argmax(nominal_q))
carrl_action = int(np.argmax(crown))
display(Markdown(
    f"The nominal DQN turns **{np.degrees(ACTIONS[nominal_action]):+.0f} degrees** (action "
    f"{nominal_action}); CARRL with eps = {eps} m (CROWN bounds) turns "
    f"**{np.degrees(ACTIONS[carrl_action]):+.0f} degrees** (action {carrl_action}). "
    + ("They differ: the action that looks best for the observed position is not the one that is "
       "best in the worst case over the box." if nominal_action != carrl_action else
       "On this state both agree.")))
