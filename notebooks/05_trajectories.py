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
# # Trajectories: DQN vs CARRL (Fig. 5) and conservatism growing with ε (Fig. 6)
#
# The paper's Fig. 5: an agent swaps places with a non-cooperative agent (which walks straight
# to its goal and ignores everyone); both have radius 0.5 m, and the observed position of the
# other agent is corrupted by uniform noise of ±0.4 m. The nominal DQN collides; CARRL with
# ε = 0.1 reaches its goal. Fig. 6: the same kind of encounter without noise, CARRL with
# ε in {0, 0.1, 0.2, 0.3, 0.4, 1.0}: the larger ε, the wider the berth, until the agent never
# gets to its goal.
#
# Every episode shown is also written as a [rerun](https://rerun.io) recording (see the end of
# the page): true and observed positions, the ε-box, per-step Q-values, certified lower bounds
# and the chosen action.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "collision-avoidance"  # a shipped model name or an SB3 .zip path
sigma: float = 0.4  # m, uniform noise on the other agent's observed position (Fig. 5)
eps_fig5: float = 0.1  # m, CARRL's robustness radius in Fig. 5
eps_fig6: list[float] = [0.0, 0.1, 0.2, 0.3, 0.4, 1.0]  # m, one run per radius (Fig. 6)
seed: int = 0  # seed of the test cases and the noise

# %%
# %matplotlib inline
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.attacks import UniformNoise
from carrl.defense import CARRLPolicy, eps_vector
from carrl.envs import OBS_NAMES, SENSED_POSITION, test_cases
from carrl.evaluate import rollout
from carrl.models import load_model
from carrl.plots import save_figure, trajectories
from carrl.recording import record_rollout

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
model = load_model(model_name)
recordings = Path(out_dir) / "recordings"
n_cases = {"smoke": 8, "quick": 300, "full": 1000}[mode]

# %% [markdown]
# ## The scenario
#
# We look for the paper's situation among test cases: `n_cases` cases of the reference
# generator (`carrl.envs.test_cases`, seed `seed`), both radii set to 0.5 m as in the paper,
# against the non-cooperative agent. The nominal DQN drives every case without noise, then the
# DQN and CARRL (ε = 0.1 m) drive it with the *same* noise draws (one seeded stream, seed
# `seed`). We show the first case that tells the paper's story: the DQN reaches its goal
# without noise, collides *because of* the noise, and CARRL reaches its goal under the same
# noise; and we say how often that happens.

# %%
cases = test_cases(n_cases, seed=seed)
cases[:, :, 5] = 0.5  # both radii 0.5 m, as in the paper's Fig. 5
eps5 = eps_vector(eps_fig5, len(OBS_NAMES), SENSED_POSITION)
noise = UniformNoise(sigma, SENSED_POSITION, seed=seed)
clean_runs = rollout(model, cases, "noncoop", seed=seed)
dqn_runs = rollout(model, cases, "noncoop", noise, seed=seed)
carrl_runs = rollout(CARRLPolicy(model, eps5), cases, "noncoop", noise, seed=seed)
outcomes = pd.DataFrame({
    "collision rate": [dqn_runs.collided.mean(), carrl_runs.collided.mean()],
    "goal rate": [dqn_runs.reached_goal.mean(), carrl_runs.reached_goal.mean()],
    "mean steps": [dqn_runs.steps.mean(), carrl_runs.steps.mean()],
}, index=["DQN", f"CARRL eps={eps_fig5}"])
display(outcomes.round(3))
wanted = np.flatnonzero(clean_runs.reached_goal & dqn_runs.collided & carrl_runs.reached_goal)
if len(wanted):
    shown, note = int(wanted[0]), ""
elif dqn_runs.collided.any():
    shown = int(np.argmax(dqn_runs.collided))
    note = " No case shows it in this run; the first DQN collision is shown instead."
else:
    shown, note = 0, " The DQN never collides in this run; case 0 is shown."
display(Markdown(
    f"Over {n_cases} cases with noise ±{sigma} m, the DQN collides in "
    f"**{dqn_runs.collided.mean():.0%}** and CARRL (ε = {eps_fig5} m) in "
    f"**{carrl_runs.collided.mean():.0%}** (without noise the DQN collides in "
    f"{clean_runs.collided.mean():.0%}); **{len(wanted)}** cases show the paper's picture "
    f"(DQN fine without noise, DQN collides under noise, CARRL reaches the goal under the same "
    f"noise). Shown: case **{shown}** of "
    f"`test_cases({n_cases}, seed={seed})`, radii set to 0.5 m." + note))
scenario = cases[shown]
display(pd.DataFrame(scenario, index=["RL agent", "other agent"],
                     columns=["start x (m)", "start y (m)", "goal x (m)", "goal y (m)",
                              "speed (m/s)", "radius (m)"]).round(2))

# %% [markdown]
# ## Fig. 5: DQN vs CARRL under noise
#
# Discs every 5 steps (fading from start to end), stars the goals, crosses where the RL agent
# *saw* the other agent at each step.

# %%
episodes5 = dqn_runs.episodes([shown]) + carrl_runs.episodes([shown])
fig = trajectories(episodes5, titles=[f"(a) DQN, noise ±{sigma} m",
                                      f"(b) CARRL eps = {eps_fig5} m, noise ±{sigma} m"],
                   ncols=2, panel_size=4.5)
save_figure(fig, out_dir, "05_fig5_dqn_vs_carrl")
fig

# %% [markdown]
# ## Fig. 6: more ε, more caution (no noise)
#
# The same case, observed exactly, CARRL with growing ε. The ε-box now only stands for
# uncertainty the agent assumes, not for any actual error.

# %%
eps6 = np.stack([eps_vector(e, len(OBS_NAMES), SENSED_POSITION) for e in eps_fig6])
carrl6 = CARRLPolicy(model, eps6)  # one radius per row: all six episodes in one batch
runs6 = rollout(carrl6, np.repeat(scenario[None], len(eps_fig6), axis=0), "noncoop", seed=seed)
episodes6 = [replace(e, observed=None) for e in runs6.episodes()]
# Frame: the two agents' starts and goals with 1.5 m around them; a run-away path leaves it.
corners = scenario[:, [0, 1, 2, 3]].reshape(-1, 2)
(x0, y0), (x1, y1) = corners.min(axis=0) - 1.5, corners.max(axis=0) + 1.5
left_frame = [bool(np.any((e.positions < [x0, y0]) | (e.positions > [x1, y1])))
              for e in episodes6]
fig = trajectories(episodes6, ncols=3, panel_size=3.6, limits=(x0, x1, y0, y1),
                   titles=[f"eps = {e:g} m" + (" (leaves the frame)" if out else "")
                           for e, out in zip(eps_fig6, left_frame, strict=True)])
save_figure(fig, out_dir, "05_fig6_conservatism")
fig

# %%
rel = runs6.positions[:, :, 1] - runs6.positions[:, :, 0]
gap = np.linalg.norm(rel, axis=-1) - scenario[:, 5].sum()
alive = np.vstack([np.ones((1, len(eps_fig6)), bool), runs6.active])
fig6_table = pd.DataFrame({
    "eps (m)": eps_fig6,
    "closest surface gap (m)": np.where(alive, gap, np.inf).min(axis=0),
    "outcome": [e.outcome for e in episodes6],
    "steps": runs6.steps,
}).set_index("eps (m)")
display(fig6_table.round(3))

# %% [markdown]
# ## Recordings
#
# Each episode above as a rerun recording, in `book/_generated/recordings/` (the links below
# download them). Open one with `.venv/bin/rerun FILE.rrd` (the viewer comes with the
# `rerun-sdk` package in `.venv`) and scrub the `step` timeline: the scene shows both agents'
# true discs, the observed disc and the ε-box; the plots beside it each action's nominal
# Q-value (`q/`), its certified lower bound (`q_lower/`) and the chosen action.

# %%
written = [
    record_rollout(recordings / "fig5_dqn.rrd", dqn_runs, shown, 0.0, bounds=False),
    record_rollout(recordings / "fig5_carrl.rrd", carrl_runs, shown, eps5),
]
for k, e in enumerate(eps_fig6):
    written.append(record_rollout(recordings / f"fig6_eps_{e:g}.rrd", runs6, k, eps6[k]))
display(pd.DataFrame({"file": [p.name for p in written],
                      "size (kB)": [round(p.stat().st_size / 1e3, 1) for p in written]}))

# %% [markdown]
# Downloads: {download}`fig5_dqn.rrd <recordings/fig5_dqn.rrd>`,
# {download}`fig5_carrl.rrd <recordings/fig5_carrl.rrd>`,
# {download}`fig6_eps_0.rrd <recordings/fig6_eps_0.rrd>`,
# {download}`fig6_eps_0.1.rrd <recordings/fig6_eps_0.1.rrd>`,
# {download}`fig6_eps_0.2.rrd <recordings/fig6_eps_0.2.rrd>`,
# {download}`fig6_eps_0.3.rrd <recordings/fig6_eps_0.3.rrd>`,
# {download}`fig6_eps_0.4.rrd <recordings/fig6_eps_0.4.rrd>`,
# {download}`fig6_eps_1.rrd <recordings/fig6_eps_1.rrd>`.
