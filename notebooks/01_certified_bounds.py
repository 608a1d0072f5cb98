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
# Here we do it on a real decision of the shipped collision-avoidance DQN. The nominal DQN drives
# the paper's own test cases while uniform noise corrupts the other agent's *sensed position*
# (`carrl.domains.collision_avoidance.SENSED_POSITION`: `p_par, p_orth` move and the gap
# `dist_to_other` is recomputed from the moved position). We pick the first decision close to the
# other agent where CARRL would act differently, and show the ε-box, the nominal Q-values and the
# certified lower bounds of every action. **CARRL's decision uses Fast-Lin**, the paper's relaxation
# (eqs. 2-3 and 6-10); beside it, as our extensions, interval bound propagation (IBP, cheap and
# loose) and CROWN (adaptive lower slopes), and the exact minimum over the box by mixed-integer
# programming (MILP), the best any such bound can be.
#
# The ball CARRL bounds over is the sensor model's covering box (`SENSED_POSITION.radius`): ε on
# `p_par, p_orth` and √2 ε on the gap, since the gap moves by at most the position error's
# Euclidean length.

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" or "full" (same here: one state)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
eps: float = 0.2  # m, CARRL's robustness radius on the other agent's sensed position
sigma: float = 0.3  # m, uniform noise on the same position while the DQN drives
opponent: str = "noncoop"  # "noncoop", "static", "orca", "ga3c" or "mixed"
seed: int = 0  # the paper's seed file (0-4) the cases come from; also the sampling seed

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import math
from dataclasses import replace

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display
from matplotlib.figure import Figure

from carrl.certify import q_bounds
from carrl.certify.ball import Ball
from carrl.certify.exact import exact_q_bounds
from carrl.certify.network import q_network
from carrl.domains.collision_avoidance import ACTIONS, OBS_NAMES, SENSED_POSITION, paper_cases
from carrl.domains.collision_avoidance.figures import draw_trajectory
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import write_record
from carrl.paper.figures import q_bounds_per_action
from carrl.paper.protocol import check_mode
from carrl.threats.perturbations import UniformNoise

check_mode(mode)
torch.set_num_threads(1)
n_cases = {"smoke": 4, "quick": 20, "full": 20}[mode]
model = load_model(model_name)
net = q_network(model)
GAP = OBS_NAMES.index("dist_to_other")
MOVED = [*SENSED_POSITION.moved, GAP]  # the entries a position error moves

# %% [markdown]
# ## Finding a decision where the defense matters
#
# The nominal DQN drives the first `n_cases` cases of the paper's seed file `seed` against the
# `opponent` with uniform noise of ±`sigma` on the sensed position. Among its decisions taken
# within 1 m (surface gap) of the other agent we take the first one where Fast-Lin's lower
# bounds rank the actions differently from the nominal Q-values (the closest approach if there
# is none).

# %%
cases = paper_cases(seed, n_cases)
traj = rollout(model, cases, opponent, UniformNoise(sigma, SENSED_POSITION, seed=seed))
t_idx, e_idx = np.nonzero(traj.active & (traj.true_obs[..., GAP] < 1.0))
if len(t_idx):
    observed = traj.observed_obs[t_idx, e_idx].astype(np.float64)
    radii = SENSED_POSITION.radius(observed, eps, math.inf)
    lower = q_bounds(net, observed, radii, method="fast-lin", dtype=torch.float64).lower
    differs = (lower.argmax(1) != torch.as_tensor(traj.q_values[t_idx, e_idx]).argmax(1)).numpy()
    k = int(np.argmax(differs)) if differs.any() else 0
    step, episode = int(t_idx[k]), int(e_idx[k])
else:  # no close encounter at all (smoke mode): the closest approach
    gap = np.where(traj.active, traj.true_obs[..., GAP], np.inf)
    step, episode = (int(v) for v in np.unravel_index(np.argmin(gap), gap.shape))
obs = traj.observed_obs[step, episode].astype(np.float64)
true_obs = traj.true_obs[step, episode].astype(np.float64)
radius = SENSED_POSITION.radius(obs[None], eps, math.inf)[0]
display(table(pd.DataFrame({"true": true_obs, "observed": obs, "CARRL's radius": radius},
                           index=OBS_NAMES), index=True))
display(Markdown(
    f"Case {episode} of seed file {seed} (against {traj.opponents[episode]}), decision {step}: "
    f"the other agent is sensed {np.hypot(*(obs[4:6] - true_obs[4:6])):.2f} m away from where "
    f"it is; the true observation lies in CARRL's box: "
    f"{bool(np.all(np.abs(true_obs - obs) <= radius + 1e-5))}."))

# %% [markdown]
# ## The scene
#
# The RL agent (blue) and the other agent (red) up to this decision; the dashed circle is where
# the RL agent *senses* the other agent, the black square the ε-box on its position (drawn in
# the agent's ego frame: one side along the direction to its goal).

# %%
(whole,) = traj.episodes([episode])
so_far = replace(whole, positions=whole.positions[: step + 1],
                 observed=whole.observed[: step + 1], outcome="running")
agent_pos, goal = traj.positions[step, episode, 0], cases[episode, 0, 2:4]
frame = float(np.arctan2(*(goal - agent_pos)[::-1]))
fig = Figure(figsize=(5.5, 5.0), layout="constrained")
ax = fig.subplots()
draw_trajectory(ax, so_far, perceived=traj.observed_other[step, episode],
                eps_box=radius[list(SENSED_POSITION.moved)], frame_angle=frame)
ax.set_title(f"case {episode}, decision {step}: ε = {eps:g} m, noise ±{sigma:g} m")
save_figure(fig, out_dir, "01_scene")
fig

# %% [markdown]
# ## Nominal Q-values and certified lower bounds per action
#
# Every bound is a guaranteed lower bound on `min Q(s, a)` over the box; the exact minimum
# (MILP) is the best any such bound can be. The ring marks each curve's best action; CARRL takes
# Fast-Lin's.

# %%
nominal_q = traj.q_values[step, episode].astype(np.float64)
bounds = {method: q_bounds(net, obs, radius, method=method,
                           dtype=torch.float64).lower[0].numpy()  # as the policy decides
          for method in ("fast-lin", "crown", "ibp")}
bounds["exact (MILP)"] = exact_q_bounds(net, Ball(obs, radius)).lower[0].numpy()
labels = {"fast-lin": "Fast-Lin (paper)", "crown": "CROWN (ours)", "ibp": "IBP (ours)",
          "exact (MILP)": "exact (MILP)"}
rows = [{"method": "nominal", "action": a, "value": v} for a, v in enumerate(nominal_q)]
rows += [{"method": labels[m], "action": a, "value": v}
         for m, values in bounds.items() for a, v in enumerate(values)]
q_values = pd.DataFrame(rows)
fig = q_bounds_per_action(q_values, actions_deg=np.degrees(ACTIONS))
fig.axes[0].set_title(f"Q-values of decision {step} of case {episode}, ε = {eps:g} m")
save_figure(fig, out_dir, "01_bounds_per_action")
fig

# %%
wide = q_values.pivot(index="action", columns="method", values="value")[
    ["nominal", "exact (MILP)", "Fast-Lin (paper)", "CROWN (ours)", "IBP (ours)"]]
wide.index = [f"{a} ({d:+.0f} deg)" for a, d in zip(wide.index, np.degrees(ACTIONS), strict=True)]
display(table(wide, index=True))

# %% [markdown]
# ## Are the bounds sound here?
#
# A check on this state. Two sets of 20,000 points: *sensor-consistent* observations (a
# position error drawn in the ε-box, the gap recomputed: what the truth can be) and points
# drawn uniformly in the whole box CARRL bounds over (a superset), plus the box's corners. The
# minimum of Q over either set must lie above the exact minimum over the box, and the exact
# minimum above every certified lower bound.

# %%
rng = np.random.default_rng(seed)
errors = rng.uniform(-eps, eps, size=(20_000, SENSED_POSITION.k))
consistent = SENSED_POSITION.observe_np(np.repeat(obs[None], len(errors), axis=0), errors)
box = np.repeat(obs[None], 20_000 + 8, axis=0)
box[:20_000, MOVED] += rng.uniform(-1, 1, size=(20_000, 3)) * radius[MOVED]
signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
box[20_000:, MOVED] += signs * radius[MOVED]
with torch.no_grad():
    sampled = {name: net(torch.as_tensor(points, dtype=torch.float32)).min(0).values.double()
               .numpy() for name, points in (("sensor-consistent", consistent), ("box", box))}
check = pd.DataFrame({"sampled min (sensor-consistent)": sampled["sensor-consistent"],
                      "sampled min (box)": sampled["box"], **bounds})
sound = {m: bool(np.all(bounds[m] <= bounds["exact (MILP)"] + 1e-4))
         for m in ("fast-lin", "crown", "ibp")}
sound["exact (MILP)"] = bool(np.all(bounds["exact (MILP)"] <= np.minimum(
    sampled["box"], sampled["sensor-consistent"]) + 1e-4))
if not all(sound.values()):
    raise AssertionError(f"a bound is not sound on this state: {sound}")
display(table(check.set_axis(wide.index), {m: f"{labels[m]} lower bound" for m in bounds},
             index=True))
display(Markdown(
    "Every bound is below the exact minimum and the exact minimum below both sampled minima. "
    f"Largest gap between the sampled (box) and the exact minimum: "
    f"**{(sampled['box'] - bounds['exact (MILP)']).max():.4f}**; between the exact minimum and "
    f"Fast-Lin's bound: **{(bounds['exact (MILP)'] - bounds['fast-lin']).max():.4f}**, "
    f"CROWN's: **{(bounds['exact (MILP)'] - bounds['crown']).max():.4f}** (Q units)."))

# %% [markdown]
# ## The two decisions

# %%
nominal_action = int(np.argmax(nominal_q))
carrl_action = int(np.argmax(bounds["fast-lin"]))
display(Markdown(
    f"The nominal DQN turns **{np.degrees(ACTIONS[nominal_action]):+.0f} degrees** (action "
    f"{nominal_action}); CARRL with ε = {eps:g} m (Fast-Lin bounds) turns "
    f"**{np.degrees(ACTIONS[carrl_action]):+.0f} degrees** (action {carrl_action}). "
    + ("They differ: the action that looks best for the sensed position is not the one that is "
       "best in the worst case over the box." if nominal_action != carrl_action else
       "On this state both agree.")))

# %%
record = write_record(out_dir, "01_certified_bounds", {
    "mode": mode,
    "case": episode,
    "step": step,
    "observed": obs,
    "true": true_obs,
    "radius": radius,
    "nominal_q": nominal_q,
    "lower_bounds": bounds,
    "sampled_min": sampled,
    "sound": sound,
    "nominal_action": nominal_action,
    "carrl_action": carrl_action,
    "true_in_box": bool(np.all(np.abs(true_obs - obs) <= radius + 1e-5)),
})

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`01_certified_bounds.json <records/01_certified_bounds.json>`.
