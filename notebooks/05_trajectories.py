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
# # Trajectories: DQN vs CARRL (Fig. 5) and caution growing with ε (Fig. 6)
#
# The paper's Fig. 5: "an agent tries to switch positions with a dynamic, non-cooperative
# obstacle, while position observations are distorted with uniform noise within ±0.4 m (each
# agent has radius 0.5 m)"; the nominal DQN collides, CARRL with ε = 0.1 reaches its goal.
# Fig. 6: the same kind of encounter observed without noise, CARRL with ε in
# {0, 0.1, 0.2, 0.3, 0.4, 1.0}: the larger ε, the wider the berth, until at ε = 1 the agent
# "runs away" and never reaches its goal.
#
# **The scenario is the paper's description, not a case searched for**: the canonical head-on swap
# (`carrl.domains.collision_avoidance.cases.swap_case`: the agents start 5 m apart on one line, each
# with the other's start as its goal, the other agent non-cooperative at the RL agent's 1 m/s, both
# radii 0.5 m). What the description leaves open is varied over a family (our extension,
# `carrl.paper.protocol.swaps`): lateral offsets of the other agent's line across the band where the
# straight paths collide, and the other agent's speed over the test cases' range; under noise each
# family case is played with several noise streams. We report how often the paper's picture holds
# over the family.
#
# **Bounds: Fast-Lin** (the paper's), L∞ ball. **Noise**: on the other agent's sensed position
# (`carrl.domains.collision_avoidance.SENSED_POSITION`: the gap follows the moved position). Every
# shown episode is also written as a [rerun](https://rerun.io) recording (end of the page).

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (minutes) or "full" (the largest family)
out_dir: str = "book/_generated"  # folder for figures/, records/ and recordings/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
sigma: float = 0.4  # m, Fig. 5: uniform noise U[-sigma, sigma] on each sensed coordinate
eps_fig5: float = 0.1  # m, Fig. 5: CARRL's robustness radius
eps_fig6: list = [0.0, 0.1, 0.2, 0.3, 0.4, 1.0]  # m, Fig. 6: CARRL's radii (no noise)
radius: float = 0.5  # m, both agents' radius
seed: int = 0  # noise stream of the canonical swap (episode key (seed, 0))

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
import torch
from IPython.display import Markdown, display
from matplotlib.figure import Figure

from carrl.domains.collision_avoidance import DT, SENSED_POSITION
from carrl.domains.collision_avoidance.batched import OUTCOMES
from carrl.domains.collision_avoidance.figures import trajectories
from carrl.domains.collision_avoidance.recording import record_rollout
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.experiments.stats import summarize
from carrl.figures import interval_table, save_figure, table
from carrl.models import load_model
from carrl.paper.claims import (
    Claim,
    Estimate,
    both_hold,
    claims_markdown,
    increasing,
    lower_than,
    write_record,
)
from carrl.paper.protocol import CLAIMS, check_mode, paper_label, swaps
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise

check_mode(mode)
torch.set_num_threads(1)
SWAPS = swaps(mode)
eps6 = np.asarray(eps_fig6, dtype=float)
if eps6.ndim != 1 or len(eps6) < 2 or eps6[0] != 0 or np.any(np.diff(eps6) <= 0):
    raise ValueError(f"eps_fig6 must be increasing values starting at 0, got {eps_fig6}")
model = load_model(model_name)
recordings = Path(out_dir) / "recordings"
paper_column = paper_label({"model": model_name, "sigma_fig5": sigma, "eps_fig5": eps_fig5,
                            "eps_fig6": tuple(eps_fig6), "radius": radius,
                            "sensor": SENSED_POSITION.name})


canonical = SWAPS.canonical(radius)
display(table(pd.DataFrame(canonical, index=["RL agent", "other agent"],
                           columns=["start x (m)", "start y (m)", "goal x (m)", "goal y (m)",
                                    "speed (m/s)", "radius (m)"]), digits=2, index=True))

# %% [markdown]
# ## Fig. 5: DQN vs CARRL under noise, on the canonical swap
#
# The DQN and CARRL (ε = `eps_fig5`) see the *same* noise draws (one stream, episode key
# `(seed, 0)`). Discs every 5 steps (fading in with time), stars the goals, crosses where the
# RL agent *saw* the other agent at each step.

# %%
noise = UniformNoise(sigma, SENSED_POSITION, seed=0)
carrl5 = CARRLPolicy(model, eps_fig5, sensor=SENSED_POSITION)
key = np.array([[seed, 0]])
clean5 = rollout(model, canonical[None], "noncoop")
dqn5 = rollout(model, canonical[None], "noncoop", noise, keys=key)
carrl5_runs = rollout(carrl5, canonical[None], "noncoop", noise, keys=key)
fig = trajectories(dqn5.episodes() + carrl5_runs.episodes(),
                   titles=[f"(a) DQN, noise ±{sigma:g} m",
                           f"(b) CARRL ε = {eps_fig5:g} m, noise ±{sigma:g} m"],
                   ncols=2, panel_size=4.5)
save_figure(fig, out_dir, "05_fig5_dqn_vs_carrl")
fig

# %%
canonical5 = pd.DataFrame({
    "outcome": [clean5.outcomes[0], dqn5.outcomes[0], carrl5_runs.outcomes[0]],
    "closest surface gap (m)": [clean5.closest_gap()[0], dqn5.closest_gap()[0],
                                carrl5_runs.closest_gap()[0]],
    "steps": [int(clean5.steps[0]), int(dqn5.steps[0]), int(carrl5_runs.steps[0])],
}, index=["DQN, no noise", f"DQN, noise ±{sigma:g} m", f"CARRL ε = {eps_fig5:g} m, same noise"])
display(table(canonical5, index=True))
picture = bool(dqn5.collided[0] and carrl5_runs.reached_goal[0])
display(Markdown(
    "On the canonical swap the paper's picture (DQN collides, CARRL reaches the goal) "
    + ("**holds**." if picture else "**does not hold** with this noise stream.")))

# %% [markdown]
# ## Fig. 5 over the family of swaps
#
# Every family case (offsets x speeds) with `noise_seeds` noise streams, DQN and CARRL on the
# same draws. Counts of the joint outcomes, then each policy's rates (95 % bootstrap intervals).

# %%
family = SWAPS.family(radius)
n_family, n_noise = len(family), SWAPS.noise_seeds
cases5 = np.tile(family, (n_noise, 1, 1))
keys5 = np.stack([np.repeat(np.arange(n_noise), n_family), np.tile(np.arange(n_family), n_noise)],
                 axis=1)
dqn_f = rollout(model, cases5, "noncoop", noise, keys=keys5)
carrl_f = rollout(carrl5, cases5, "noncoop", noise, keys=keys5)
joint = pd.crosstab(pd.Series(dqn_f.outcomes, name="DQN"),
                    pd.Series(carrl_f.outcomes, name=f"CARRL ε = {eps_fig5:g}"))
joint = joint.reindex(index=OUTCOMES, columns=OUTCOMES, fill_value=0)  # every outcome, even if 0
display(table(joint, index=True))
rates5 = summarize(pd.DataFrame({
    "policy": ["DQN"] * len(cases5) + [f"CARRL ε = {eps_fig5:g}"] * len(cases5),
    "collided": np.concatenate([dqn_f.collided, carrl_f.collided]),
    "reached_goal": np.concatenate([dqn_f.reached_goal, carrl_f.reached_goal]),
    "timed_out": np.concatenate([dqn_f.timed_out, carrl_f.timed_out]),
}), by=("policy",), metrics=("collided", "reached_goal", "timed_out"))
display(table(interval_table(rates5, ["policy"], ["collided", "reached_goal", "timed_out"])))
holds = int((dqn_f.collided & carrl_f.reached_goal).sum())
reverse = int((carrl_f.collided & dqn_f.reached_goal).sum())
display(Markdown(
    f"Over {len(cases5)} episodes ({n_family} swaps x {n_noise} noise streams), "
    f"**{holds}** show the paper's picture (DQN collides, CARRL reaches the goal) and "
    f"**{reverse}** the reverse (CARRL collides, DQN reaches the goal)."))

# %% [markdown]
# ## Fig. 6: more ε, more caution (no noise), on the canonical swap
#
# The canonical swap observed exactly; CARRL with each ε (one batch, one ε per episode). The
# ε-box now only stands for uncertainty the agent assumes, not for any actual error.

# %%
base = CARRLPolicy(model, 0.0, sensor=SENSED_POSITION)
runs6 = rollout(base, np.repeat(canonical[None], len(eps6), axis=0), "noncoop", eps=eps6)
episodes6 = [replace(e, observed=None) for e in runs6.episodes()]
# Frame: both starts and goals with 1.5 m around them along the line, 2.5 m to each side (room
# for a wide berth); a run-away path leaves it.
corners = canonical[:, 0:4].reshape(-1, 2)
(x0, y0), (x1, y1) = corners.min(axis=0) - [1.5, 2.5], corners.max(axis=0) + [1.5, 2.5]
left = [bool(np.any((e.positions < [x0, y0]) | (e.positions > [x1, y1]))) for e in episodes6]
fig = trajectories(episodes6, ncols=3, panel_size=3.6, limits=(x0, x1, y0, y1),
                   titles=[f"ε = {e:g} m" + (" (leaves the frame)" if out else "")
                           for e, out in zip(eps6, left, strict=True)])
save_figure(fig, out_dir, "05_fig6_conservatism")
fig

# %%
gaps6 = runs6.closest_gap()
canonical6 = pd.DataFrame({
    "ε (m)": eps6,
    "closest surface gap (m)": gaps6,
    "outcome": runs6.outcomes,
    "steps": runs6.steps,
    "time to goal (s)": np.where(runs6.reached_goal, runs6.steps * DT, np.nan),
}).set_index("ε (m)")
display(table(canonical6.assign(**{"time to goal (s)": [
    f"{t:.1f}" if np.isfinite(t) else "never" for t in canonical6["time to goal (s)"]]}),
    index=True))

# %% [markdown]
# ## Fig. 6 over the family of swaps
#
# Every family case (offsets x speeds, no noise) at every ε: the closest surface gap, how often
# the agent reaches its goal, and the time it takes when it does (95 % bootstrap intervals over
# the family's cases).

# %%
cases6 = np.repeat(family, len(eps6), axis=0)
e6 = np.tile(eps6, n_family)
family6 = rollout(base, cases6, "noncoop", eps=e6)
rows6 = pd.DataFrame({"perturbation": "none", "magnitude": 0.0, "eps": e6,
                      "closest_gap": family6.closest_gap(),
                      "reached_goal": family6.reached_goal.astype(float),
                      "collided": family6.collided.astype(float),
                      "time_to_goal": np.where(family6.reached_goal, family6.steps * DT, np.nan)})
summary6 = summarize(rows6, metrics=("closest_gap", "reached_goal", "collided"))
time6 = rows6.groupby("eps")["time_to_goal"].mean()  # over the episodes that reach the goal
summary6["time_to_goal_mean"] = summary6["eps"].map(time6)
with sns.axes_style("whitegrid"):
    fig = Figure(figsize=(10.0, 3.6), layout="constrained")
    ax_gap, ax_goal = fig.subplots(1, 2)
    for ax, metric, scale, label in ((ax_gap, "closest_gap", 1.0, "closest surface gap (m)"),
                                     (ax_goal, "reached_goal", 100.0, "goal reached (%)")):
        mean = scale * summary6[f"{metric}_mean"]
        err = scale * np.vstack([summary6[f"{metric}_mean"] - summary6[f"{metric}_lo"],
                                 summary6[f"{metric}_hi"] - summary6[f"{metric}_mean"]])
        ax.errorbar(summary6["eps"], mean, yerr=err, marker="o", capsize=3)
        ax.set_xlabel("robustness ε (m)")
        ax.set_ylabel(label)
    ax_gap.set_title(f"(a) closest gap over {n_family} swaps", fontsize="medium")
    ax_goal.set_title(f"(b) goal rate over {n_family} swaps", fontsize="medium")
save_figure(fig, out_dir, "05_fig6_family")
fig

# %%
shown6 = interval_table(summary6.rename(columns={"eps": "ε (m)"}), ["ε (m)"],
                        ["closest_gap", "reached_goal", "collided"],
                        {"closest_gap": ("closest surface gap (m)", 1.0)})
shown6["mean time to goal, when reached (s)"] = [
    f"{t:.1f}" if np.isfinite(t) else "never" for t in summary6["time_to_goal_mean"]]
display(table(shown6, digits={"ε (m)": 2}))


# %% [markdown]
# ## Fig. 6 with the noise of Fig. 5 (the paper's text)
#
# The paper's text says Fig. 6 has "the same uniform noise addition" as Fig. 5; its caption says
# the obstacle "is observed without noise", which the sections above follow. The text's reading:
# the same family of swaps at every ε, each with the `noise_seeds` noise streams of Fig. 5 (±
# `sigma` on the sensed position), CARRL on the same draws at every ε.

# %%
cases6n = np.tile(cases6, (n_noise, 1, 1))
e6n = np.tile(e6, n_noise)
keys6n = np.stack([np.repeat(np.arange(n_noise), len(cases6)), np.tile(np.arange(len(cases6)),
                                                                       n_noise)], axis=1)
noisy6 = rollout(base, cases6n, "noncoop", noise, keys=keys6n, eps=e6n)
summary6n = summarize(pd.DataFrame({
    "perturbation": "uniform", "magnitude": sigma, "eps": e6n,
    "closest_gap": noisy6.closest_gap(), "reached_goal": noisy6.reached_goal.astype(float),
    "collided": noisy6.collided.astype(float)}), metrics=("closest_gap", "reached_goal",
                                                         "collided"))
both6 = pd.concat([summary6.assign(observation="no noise (the caption)"),
                   summary6n.assign(observation=f"noise ±{sigma:g} m (the text)")])
display(table(interval_table(both6.rename(columns={"eps": "ε (m)"}), ["observation", "ε (m)"],
                             ["closest_gap", "reached_goal", "collided"],
                             {"closest_gap": ("closest surface gap (m)", 1.0)}),
              digits={"ε (m)": 2}))

# %% [markdown]
# ## The paper's claims, computed
#
# Fig. 6's caution is judged over the ε below 1 m (the paper's 0-0.4 m), its run-away at the
# largest ε of `eps_fig6` when that is above 0.4 m.

# %%
def fig56_claims() -> list[Claim]:
    est = Estimate.of
    rate = rates5.set_index("policy")
    dqn_rate = est(rate.loc["DQN"], "collided")
    carrl_rate = est(rate.loc[f"CARRL ε = {eps_fig5:g}"], "collided")
    family_lower = lower_than(carrl_rate, dqn_rate).verdict == "reproduced"
    claims = [Claim.judged(
        "Fig. 5", CLAIMS["fig5"],
        f"canonical swap: DQN {dqn5.outcomes[0]}, CARRL {carrl5_runs.outcomes[0]}; family: "
        f"collisions DQN {dqn_rate.text(100, 1, ' %')}, CARRL {carrl_rate.text(100, 1, ' %')}, "
        f"paper's picture in {holds} of {len(cases5)}",
        both_hold(picture, family_lower, "canonical swap: DQN collides, CARRL reaches the goal",
                  "family: CARRL's collision rate below the DQN's, 95 % intervals apart"),
        "the canonical swap and the family")]
    cautious = eps6 < 1.0
    claims.append(Claim.judged(
        "Fig. 6", CLAIMS["fig6_caution"],
        "canonical swap, closest gap (m) per ε: "
        + ", ".join(f"{e:g}: {g:.2f}" for e, g in zip(eps6[cautious], gaps6[cautious],
                                                       strict=True)),
        increasing([Estimate.exact(g) for g in gaps6[cautious]]),
        "canonical swap: closest gap along ε < 1 m"))
    family_gaps = [est(row, "closest_gap") for _, row in summary6[cautious].iterrows()]
    claims.append(Claim.judged(
        "Fig. 6", CLAIMS["fig6_caution"],
        "family, mean closest gap (m) per ε: "
        + ", ".join(f"{e:g}: {g.text(digits=2)}" for e, g in zip(eps6[cautious], family_gaps,
                                                               strict=True)),
        increasing(family_gaps), "family: mean closest gap along ε < 1 m"))
    noisy_gaps = [est(row, "closest_gap") for _, row in summary6n[cautious].iterrows()]
    claims.append(Claim.judged(
        "Fig. 6 (text)", CLAIMS["fig6_caution"],
        f"family with the Fig. 5 noise (±{sigma:g} m), mean closest gap (m) per ε: "
        + ", ".join(f"{e:g}: {g.text(digits=2)}" for e, g in zip(eps6[cautious], noisy_gaps,
                                                               strict=True)),
        increasing(noisy_gaps), "family under the text's noise: mean closest gap along ε < 1 m"))
    if eps6[-1] > 0.4:
        goal_first, goal_last = est(summary6.iloc[0], "reached_goal"), \
            est(summary6.iloc[-1], "reached_goal")
        claims.append(Claim.judged(
            "Fig. 6f", CLAIMS["fig6_eps1"],
            f"ε = {eps6[-1]:g} m: canonical swap {runs6.outcomes[-1]}; family goal rate "
            f"{goal_last.text(100, 1, ' %')} vs {goal_first.text(100, 1, ' %')} at ε = 0",
            both_hold(not bool(runs6.reached_goal[-1]),
                      lower_than(goal_last, goal_first).verdict == "reproduced",
                      f"canonical swap: no goal at ε = {eps6[-1]:g} m",
                      "family: goal rate below ε = 0's, 95 % intervals apart"),
            f"ε = {eps6[-1]:g} m on the canonical swap and the family"))
    return claims


claims = fig56_claims()
display(Markdown(claims_markdown(claims, paper_column)))

# %% [markdown]
# ## Recordings
#
# Each canonical-swap episode above as a rerun recording in `recordings/` beside the figures,
# played below by the rerun web viewer (choose the recording in the list; scrub the `step`
# timeline at the bottom of the viewer). The scene shows both agents' true discs, the observed
# disc and the ε-box; the plots beside it each action's nominal Q-value and its certified
# (Fast-Lin) lower bound, one line per action named by its heading change (`-30deg` ...
# `0deg`, straight ahead, ... `30deg`), and the chosen action as its heading change in degrees.

# %%
written = [
    record_rollout(recordings / "fig5_dqn.rrd", dqn5, 0, 0.0, bounds=False),
    record_rollout(recordings / "fig5_carrl.rrd", carrl5_runs, 0, eps_fig5),
]
for k, e in enumerate(eps6):
    written.append(record_rollout(recordings / f"fig6_eps_{e:g}.rrd", runs6, k, float(e)))
display(table(pd.DataFrame({"recording": [p.name for p in written],
                            "size (kB)": [p.stat().st_size / 1e3 for p in written]}), digits=1))

# %% [markdown]
# ```{rerun-viewer} recordings/fig5_dqn.rrd recordings/fig5_carrl.rrd recordings/fig6_eps_*.rrd
# ```

# %%
record = write_record(out_dir, "05_trajectories", {
    "mode": mode,
    "method": carrl5.method,
    "scenario": {"canonical": canonical, "offsets": SWAPS.offsets, "speeds": SWAPS.speeds,
                 "noise_seeds": n_noise, "sigma": sigma, "eps_fig5": eps_fig5,
                 "eps_fig6": eps6},
    "fig5_canonical": canonical5.reset_index(names="run"),
    "fig5_picture_holds": picture,
    "fig5_family_joint": {f"{d} / {c}": int(((np.array(dqn_f.outcomes) == d)
                                             & (np.array(carrl_f.outcomes) == c)).sum())
                          for d in ("goal", "collision", "timeout")
                          for c in ("goal", "collision", "timeout")},
    "fig5_family_rates": rates5,
    "fig5_family_episodes": len(cases5),
    "fig6_canonical": canonical6.reset_index().replace({np.nan: None}),
    "fig6_family": summary6.replace({np.nan: None}),
    "fig6_family_cases": n_family,
    "fig6_family_noisy": summary6n.replace({np.nan: None}),
    "nominal_clean": {"closest_gap": float(clean5.closest_gap()[0]),
                      "steps": int(clean5.steps[0]), "outcome": clean5.outcomes[0]},
    "recordings": [p.name for p in written],
    "paper_column": paper_column,
}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`05_trajectories.json <records/05_trajectories.json>`.
