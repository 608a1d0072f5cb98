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
# # Beyond the paper: an agent whose behaviour is adversarial
#
# *Our extension; the paper has no such agent.* CARRL certifies the RL agent against errors in
# what it **observes**: the other agent's sensed position may be off by up to ε. Here the other
# agent attacks through what it **does**. The reference environment (gym-collision-avoidance,
# `RVOPolicy`, on the mit-acl fork of RVO2) has an *anti-collaborative* ORCA agent, defined by a
# collaboration coefficient `c` (`carrl.domains.collision_avoidance.opponents.adversarial`,
# opponent `"adversarial"`; its RVO2 step in numpy, `rvo2_numpy`, equals the fork's C++ bit for
# bit on the test suite's recorded steps, and pyrvo's ORCA at `c = 0.5`):
#
# - `c = 0.5` is standard ORCA; `0 < c < 0.5` does less than its half of the avoidance; `c = 0`
#   is non-cooperative (its goal velocity, through RVO2);
# - `c < 0`: every second (`RVO_ANTI_COLLAB_T = 1` s of its own clock) it draws the
#   **adversarial** regime with probability `|c|`, else the non-cooperative one. Adversarial: it
#   drops its goal, takes the preferred velocity `v_o + |c| (p_o - p) / |p_o - p|` and the two
#   legs of the velocity obstacle *facing inward*, so RVO2's linear program picks a velocity that
#   heads into the RL agent;
# - in every regime its heading changes by at most π/6 per step (a sharper turn is a turn in
#   place), as the paper's other ORCA agents.
#
# **The question.** Does certified robustness to *observation* error help against *behaviour*
# that is adversarial? CARRL's ε-ball makes the agent keep a margin around where it sees the
# other agent; that margin may also help against an agent that comes at it, or cost goals.
#
# **Protocol** (`carrl.paper.adversarial_agents`): the shipped nominal DQN, and CARRL (Fast-Lin
# on an L∞ ball, the paper's method) on it, over the Fig. 3 ε grid; every episode against the
# adversarial agent with `c` ∈ {-0.25, -0.5, -1}; without sensor error and under the FGST attack
# at the paper's strongest named magnitude; the paper's own test cases, 5 seeds x 100 episodes
# per point in `full` mode (the same episodes, and the same draws of the adversary, at every ε).
#
# **The rule, stated before the numbers.** For each `c` and perturbation, CARRL's ε\* is the ε
# with the highest mean reward on *other* episodes: generated cases of the validation seeds
# (100, 101), never the judged ones. On the judged episodes the reward difference CARRL(ε\*) −
# DQN is paired by episode, with a 95 % percentile-bootstrap interval: CARRL **helps** if the
# interval lies above 0, **hurts** if below, and has **no clear effect** otherwise (ε\* = 0 is
# the DQN itself). Reward is the paper's: +1 at the goal, -0.25 on collision, 0 on a timeout.
# The collision difference is shown beside it with its interval; it does not enter the verdict.

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (minutes) or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
n_jobs: int = 2  # joblib workers for the sweeps (1: in this process)

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import time

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.domains.collision_avoidance.dynamics import DT
from carrl.domains.collision_avoidance.opponents.basic import ORCA_TIME_HORIZON
from carrl.domains.collision_avoidance.opponents.rvo2_numpy import orca_step
from carrl.experiments.stats import summarize
from carrl.experiments.sweep import sweep
from carrl.figures import save_figure, table
from carrl.paper.adversarial_agents import (
    adversarial_curves,
    adversarial_grid,
    paired_effects,
    select_eps,
    sweep_configs,
)
from carrl.paper.claims import write_record
from carrl.paper.protocol import check_mode

check_mode(mode)
torch.set_num_threads(1)
GRID = adversarial_grid(mode)
configs = sweep_configs(mode, model_name)
start = time.perf_counter()
jobs = 1 if mode == "smoke" else n_jobs  # smoke: in-process (workers would take longest)
frames = {key: sweep(config, n_jobs=jobs, progress=False).assign(c=key[0])
          for key, config in configs.items()}
seconds = time.perf_counter() - start
evaluation = pd.concat([f for (c, role), f in frames.items() if role == "evaluation"],
                       ignore_index=True)
selection = pd.concat([f for (c, role), f in frames.items() if role == "selection"],
                      ignore_index=True)
display(Markdown(
    f"{len(evaluation):,} judged episodes ({mode} mode): {len(GRID.eps)} values of ε x "
    f"{len(GRID.coefficients)} values of c x 2 perturbations (none, FGST {GRID.fgst:g} m) x "
    f"{len(GRID.seeds)} seeds x {GRID.episodes} episodes of the paper's cases, and "
    f"{len(selection):,} selection episodes (generated cases, validation seeds "
    f"{list(GRID.selection_seeds)}); {seconds:.0f} s here (or read from the sweep cache)."))

# %% [markdown]
# ## What the adversary does
#
# One RVO2 step of the adversarial regime on 20,000 random separated pairs (positions in an 8 m
# square, radii 0.2-0.8 m, speeds 0.5-2 m/s, random velocities): both inward legs pass through
# `v_o + (p_o - p)`, not through the velocity obstacle's apex `v_o`, so the feasible set is the
# cone shifted by the relative position; the preferred velocity `v_o + |c| (p_o - p) / |p_o - p|`
# lies inside it only when the centres are at most `|c|` metres apart. Mostly the linear program
# is infeasible, and RVO2's fallback (`linearProgram3`) returns a velocity at full speed that
# least violates the legs. The table counts how often, and how often `|c|` changes the chosen
# velocity at all: past the regime's probability, `c` barely matters.

# %%
rng = np.random.default_rng(0)
n_pairs = 20_000
pos = rng.uniform(-4, 4, (n_pairs, 2, 2))
vel = rng.normal(0, 1.0, (n_pairs, 2, 2))
radius = 1.05 * rng.uniform(0.2, 0.8, (n_pairs, 2))
vmax = rng.uniform(0.5, 2.0, n_pairs)
rel = pos[:, 0] - pos[:, 1]
apart = np.hypot(rel[:, 0], rel[:, 1]) > radius.sum(axis=1)
chosen = {}
step_rows = []
for c in GRID.coefficients:
    _, v, infeasible = orca_step(pos, vel, np.zeros((n_pairs, 2)), radius, vmax, c,
                                 ORCA_TIME_HORIZON, DT)
    chosen[c] = v
    full_speed = np.abs(np.hypot(v[:, 0], v[:, 1]) - vmax) < 1e-5 * vmax
    step_rows.append({"c": c, "separated pairs": int(apart.sum()),
                      "LP infeasible %": 100 * infeasible[apart].mean(),
                      "at full speed %": 100 * full_speed[apart].mean()})
for c in GRID.coefficients[1:]:
    differs = np.any(chosen[c] != chosen[GRID.coefficients[0]], axis=1)[apart]
    step_rows[GRID.coefficients.index(c)][f"velocity differs from c = "
                                          f"{GRID.coefficients[0]:g} %"] = 100 * differs.mean()
step_table = pd.DataFrame(step_rows).set_index("c")
display(table(step_table, digits=1, index=True))

# %% [markdown]
# ## Collisions and reward vs ε, per c
#
# Every episode against the adversarial agent; top row without sensor error, bottom row under
# FGST on the nominal network. Error bars: 95 % bootstrap intervals over the episodes of each
# point; the circle on each line is the ε chosen on the selection episodes.

# %%
summary = summarize(evaluation, by=("c", "perturbation", "magnitude", "eps"))
eps_star = {}
for c in GRID.coefficients:
    for kind, eps in select_eps(selection[selection["c"] == c]).items():
        eps_star[c, kind] = eps
fig = adversarial_curves(summary, eps_star)
save_figure(fig, out_dir, "10_adversarial_curves")
fig

# %% [markdown]
# ## The verdict: CARRL(ε\*) against the DQN, paired by episode
#
# Per `c` and perturbation: ε\* (chosen on the selection episodes), the DQN's and CARRL's mean
# reward, collision and timeout rates on the judged episodes, the paired differences with their
# 95 % intervals, and the rule's verdict (on the reward difference).

# %%
effects = []
for c in GRID.coefficients:
    part = paired_effects(evaluation[evaluation["c"] == c],
                          {k: eps_star[c, k] for k in ("none", "fgst")})
    effects.append(part.assign(c=c))
effects = pd.concat(effects, ignore_index=True)


def interval(row: pd.Series, metric: str, scale: float, digits: int) -> str:
    m, lo, hi = (scale * row[f"diff_{metric}_{s}"] for s in ("mean", "lo", "hi"))
    return f"{m:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


shown = pd.DataFrame({
    "c": effects["c"],
    "sensor error": effects["perturbation"].map({"none": "none", "fgst": f"FGST {GRID.fgst:g} m"}),
    "ε* (m)": effects["eps_star"],
    "DQN reward": effects["dqn_reward"],
    "CARRL reward": effects["carrl_reward"],
    "Δ reward [95 % CI]": [interval(r, "reward", 1, 3) for _, r in effects.iterrows()],
    "DQN collisions %": 100 * effects["dqn_collided"],
    "CARRL collisions %": 100 * effects["carrl_collided"],
    "Δ collisions % [95 % CI]": [interval(r, "collided", 100, 1) for _, r in effects.iterrows()],
    "DQN timeouts %": 100 * effects["dqn_timed_out"],
    "CARRL timeouts %": 100 * effects["carrl_timed_out"],
    "verdict": effects["verdict"],
}).set_index(["c", "sensor error"])
display(table(shown, digits={"ε* (m)": 3, "DQN reward": 3, "CARRL reward": 3,
                             "DQN collisions %": 1, "CARRL collisions %": 1,
                             "DQN timeouts %": 1, "CARRL timeouts %": 1}, index=True))


PHRASES = {"helps": "**helps**", "no clear effect": "has **no clear effect**",
           "hurts": "**hurts**"}


def sentence(kind: str) -> str:
    rows = effects[effects["perturbation"] == kind]
    parts = []
    for outcome, phrase in PHRASES.items():
        cs = rows.loc[rows["verdict"] == outcome, "c"].tolist()
        if cs:
            parts.append(f"{phrase} for c = {', '.join(f'{c:g}' for c in cs)}")
    return "; it ".join(parts)


answer = (
    "**Answer, by the rule above.** Against adversarial behaviour alone (no sensor error), "
    f"certified robustness to observation error {sentence('none')}. Against adversarial "
    f"behaviour *and* the FGST attack on the observations, it {sentence('fgst')}.")


def fewer_collisions(kind: str) -> str:
    rows = effects[effects["perturbation"] == kind]
    groups = {"lower": rows["diff_collided_hi"] < 0, "higher": rows["diff_collided_lo"] > 0}
    groups["not clearly different"] = ~(groups["lower"] | groups["higher"])
    return "; ".join(f"{what} for c = {', '.join(f'{c:g}' for c in rows.loc[mask, 'c'])}"
                     for what, mask in groups.items() if mask.any())


collisions = (
    "Collisions (beside the verdict, by the same kind of interval): without sensor error, "
    f"CARRL's collision rate is {fewer_collisions('none')}; under FGST it is "
    f"{fewer_collisions('fgst')}. The reward is goals - 0.25 x collisions: a collision "
    "avoided adds 1.25 if the episode reaches the goal instead and 0.25 if it times out; the "
    "timeout columns show which.")
display(Markdown(answer + "\n\n" + collisions))

# %% [markdown]
# ## Deviations from the reference environment
#
# - **Draws**: the regime is drawn from the episode's own generator,
#   `default_rng([seed, episode, tag])`, not from numpy's global one, so an episode's draws do
#   not depend on its batch; the rule and its probability are the reference's.
# - **Time horizon 1 s** (carrl's ORCA setting, the one the paper's network was trained
#   against; the reference's default is 5 s, an option of the opponent).
# - **Two agents**: the adversary's only neighbour is the RL agent (exact for this domain: the
#   reference's neighbour distance is infinite). At its goal its preferred velocity is 0 (the
#   reference's is NaN there) and it stops, as every other agent of the domain.
# - **The network never met this agent**: the shipped DQN was trained against the paper's
#   mixed cycle; CARRL is applied to it unchanged, with the paper's sensor model (ε on the
#   sensed position).
# - The selection episodes are generated cases (the paper's case files hold seeds 0-4 only).

# %%
def plain_effect(row: pd.Series) -> dict:
    out = {"c": float(row["c"]), "perturbation": row["perturbation"],
           "eps_star": float(row["eps_star"]), "n": int(row["n"]), "verdict": row["verdict"]}
    for metric in ("reward", "collided", "timed_out"):
        out[f"dqn_{metric}"] = float(row[f"dqn_{metric}"])
        out[f"carrl_{metric}"] = float(row[f"carrl_{metric}"])
        out[f"diff_{metric}"] = [float(row[f"diff_{metric}_{s}"]) for s in ("mean", "lo", "hi")]
    return out


selection_means = selection.groupby(["c", "perturbation", "eps"])["reward"].mean()
record = {
    "mode": mode,
    "grid": {"eps": list(GRID.eps), "coefficients": list(GRID.coefficients),
             "fgst": GRID.fgst, "seeds": list(GRID.seeds), "episodes": GRID.episodes,
             "selection_seeds": list(GRID.selection_seeds),
             "selection_episodes": GRID.selection_episodes},
    "episodes": len(evaluation),
    "selection_episodes_total": len(selection),
    "seconds": seconds,
    "selection_reward": [{"c": float(c), "perturbation": k, "eps": float(e),
                          "reward": float(v)} for (c, k, e), v in selection_means.items()],
    "effects": [plain_effect(r) for _, r in effects.iterrows()],
    "curves": summary[["c", "perturbation", "eps", "n", "collided_mean", "collided_lo",
                       "collided_hi", "reward_mean", "reward_lo", "reward_hi"]],
    "adversary_step": step_rows,
    "answer": answer,
    "collisions": collisions,
}
record_path = write_record(out_dir, "10_adversarial_agents", record)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`10_adversarial_agents.json <records/10_adversarial_agents.json>`.
