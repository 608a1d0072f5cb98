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
# # Beyond the paper: CARRL on highway driving
#
# *Our extension; the paper has no driving domain.* The paper's threat is a robot among other
# agents whose sensed positions are wrong. Here the robot is a car: highway-env's
# `highway-fast-v0` (3 lanes, 20 IDM-driven cars, one decision per second for 30 s, five
# meta-actions `LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER`), driven by an SB3 DQN trained on
# the `Kinematics` observation of the ego car and the 4 nearest cars (presence, x, y, vx, vy).
# Noise and attacks move **the other cars' sensed x, y** (metres, `SENSED_POSITIONS`), nothing
# else; CARRL's ball covers exactly those 8 inputs.
#
# The observation scales x by 1/200 m and y by 1/12 m, so one metre sideways is 16 times larger
# an input change than one metre along the road, and a metre sideways is a quarter of a lane.
# This makes the paper's contribution (ii), a per-dimension ε, concrete. Two settings:
#
# - **iso**: sensor errors bounded by the same metres along (x) and across (y) the road; CARRL
#   with a scalar ε (metres on both axes);
# - **aniso**: a sensor four times more precise across the road than along it (a camera: range
#   is the hard part), errors of 4 m along and 1 m across. To cover them a scalar ε must be 4 m
#   on both axes; the per-component ε = (4 m, 1 m) covers exactly the error the sensor makes.
#
# The full-mode rows (5 seeds x 100 episodes per point, about an hour on two cores) ship with
# the package (`carrl/data/results/highway.parquet`); this page **recomputes a subset of them
# live** and stops, naming the command that regenerates them, if any row differs.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full"
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
noise_sigma: float = 4.0  # uniform noise (m, iso) of the trajectory picture and the recording

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.domains.highway.env import SENSED_POSITIONS
from carrl.domains.highway.figures import highway_curves, highway_trajectories
from carrl.domains.highway.recording import record_highway
from carrl.domains.highway.rollouts import highway_rollout
from carrl.experiments.results import RESULTS, load_results, regenerate_command, verify_results
from carrl.experiments.stats import interval_text, nominal_and_best, summarize
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import write_record
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
SPEC = RESULTS["highway"]
# What is recomputed live: the first episode of these seeds, at every grid point of these kinds.
VERIFY = {
    "smoke": {"seeds": (0,), "kinds": ("pgd",)},
    "quick": {"seeds": (0,), "kinds": None},
    "full": {"seeds": (0, 1), "kinds": None},
}[mode]
rows, sidecar = load_results("highway")
verification = verify_results("highway", episodes=1, seeds=VERIFY["seeds"],
                              kinds=VERIFY["kinds"], shipped_rows=rows)
fresh, checked = verification.rows, verification.comparison
where = "every grid point" if VERIFY["kinds"] is None else \
    "the " + ", ".join(VERIFY["kinds"]) + " points"
display(Markdown(
    f"Shipped rows: {len(rows):,} episodes from model sha256 `{sidecar['model_sha256'][:12]}`, "
    f"carrl {sidecar['carrl_version']}, commit `{(sidecar['git_commit'] or 'unknown')[:10]}`. "
    f"**Verified:** {len(fresh)} of them recomputed now ({mode} mode: the first episode of "
    f"seed(s) {list(VERIFY['seeds'])} at {where}): {checked.values:,} values compared, outcomes "
    f"exactly and floats within their rounding (largest relative difference "
    f"{checked.max_rel_diff:.1e}), {checked.ties} near-tie decisions, {checked.tie_divergent} "
    f"tie-divergent episodes, no mismatch. Regenerate all with "
    f"`{regenerate_command('highway')}`."))

# %% [markdown]
# ## Crash rate, speed and reward vs ε (iso)
#
# Rows: no perturbation, uniform noise `U[-σ, σ]` on each sensed coordinate (a fresh draw every
# decision, the same draws for every ε), FGST and PGD (10 steps) on the nominal network, each
# bounded by `eps_adv` metres per coordinate. Error bars: 95 % bootstrap intervals over the 500
# episodes of each point.

# %%
by = ["sweep", "perturbation", "magnitude", "eps"]
metrics = ["collided", "reward", "speed", "certified_rate", "steps"]
summary = summarize(rows, by=by, metrics=metrics)
iso = summary[summary["sweep"] == "iso"]
fig = highway_curves(iso, sweep_labels={"iso": "scalar eps"},
                     xlabel="CARRL eps (m, along and across the road)")
save_figure(fig, out_dir, "09_highway_curves")
fig

# %% [markdown]
# ## Crash rate of the DQN vs CARRL's best ε, per perturbation (iso)
#
# For every perturbation: the nominal DQN (ε = 0) and the ε with the lowest mean crash rate,
# with their 95 % intervals. *Lower* says whether the two intervals are disjoint (computed, not
# typed).

# %%
def pct(row: pd.Series, m: str = "collided") -> str:
    return interval_text(row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"], True, 1)


point_rows, record_points = [], []
for kind, magnitude, dqn, best, lower in nominal_and_best(iso, "collided", False):
    point_rows.append({
        "perturbation": kind, "magnitude (m)": magnitude, "DQN crashes % [95 % CI]": pct(dqn),
        "best ε (m)": best["eps"], "CARRL crashes % [95 % CI]": pct(best),
        "CARRL lower (intervals apart)": "yes" if lower else "no",
        "DQN speed (m/s)": dqn["speed_mean"], "CARRL speed (m/s)": best["speed_mean"],
        "DQN reward": dqn["reward_mean"], "CARRL reward": best["reward_mean"],
    })
    record_points.append({
        "perturbation": kind, "magnitude": float(magnitude),
        "dqn_crash_rate": float(dqn["collided_mean"]),
        "dqn_crash_ci95": [float(dqn["collided_lo"]), float(dqn["collided_hi"])],
        "best_eps": float(best["eps"]), "carrl_crash_rate": float(best["collided_mean"]),
        "carrl_crash_ci95": [float(best["collided_lo"]), float(best["collided_hi"])],
        "carrl_lower": lower, "dqn_speed": float(dqn["speed_mean"]),
        "carrl_speed": float(best["speed_mean"]),
    })
display(table(pd.DataFrame(point_rows).set_index(["perturbation", "magnitude (m)"]),
              digits={"best ε (m)": 2, "DQN speed (m/s)": 1, "CARRL speed (m/s)": 1,
                      "DQN reward": 1, "CARRL reward": 1}, index=True))

# %% [markdown]
# ## Scalar vs per-component ε (aniso)
#
# Errors of up to 4 m along the road and 1 m across it. The scalar ε of 4 m covers them but also
# assumes every car may be 4 m off sideways (a lane); the per-component ε (4 m, 1 m) covers
# exactly what the sensor gets wrong. Crash rate, speed, reward and the fraction of certified
# decisions, with 95 % intervals:

# %%
ANISO = {"aniso/dqn": "DQN (eps 0)", "aniso/scalar": "CARRL, scalar eps 4 m",
         "aniso/per-component": "CARRL, eps (4 m, 1 m)"}
aniso = summary[summary["sweep"].isin(list(ANISO))].copy()
aniso["policy"] = aniso["sweep"].map(ANISO)
aniso_table = pd.DataFrame({
    "perturbation": aniso["perturbation"], "policy": aniso["policy"],
    "crashes % [95 % CI]": [pct(r) for _, r in aniso.iterrows()],
    "speed (m/s) [95 % CI]": [f"{r['speed_mean']:.1f} [{r['speed_lo']:.1f}, {r['speed_hi']:.1f}]"
                    for _, r in aniso.iterrows()],
    "reward": aniso["reward_mean"].round(1),
    "certified %": (100 * aniso["certified_rate_mean"]).round(1),
}).sort_values(["perturbation", "policy"])
display(table(aniso_table.set_index(["perturbation", "policy"]), digits=1, index=True))
aniso_at = aniso.set_index(["perturbation", "sweep"])
aniso_record = {f"{k}|{s}": {"crash_rate": float(r["collided_mean"]),
                             "crash_ci95": [float(r["collided_lo"]), float(r["collided_hi"])],
                             "speed": float(r["speed_mean"]), "reward": float(r["reward_mean"])}
                for (k, s), r in aniso_at.iterrows()}
verdicts = []
for kind in ("uniform", "pgd"):
    dqn, sc, pc = (aniso_at.loc[(kind, s)] for s in ANISO)
    verdicts.append(
        f"- {kind}: the per-component ε crashes in {100 * pc['collided_mean']:.1f} % (DQN "
        f"{100 * dqn['collided_mean']:.1f} %, scalar {100 * sc['collided_mean']:.1f} %) at "
        f"{pc['speed_mean']:.1f} m/s (scalar {sc['speed_mean']:.1f} m/s): "
        + ("safer than the DQN" if pc["collided_hi"] < dqn["collided_lo"] else
           "not clearly safer than the DQN")
        + ", and " + ("faster than the scalar ε" if pc["speed_lo"] > sc["speed_hi"] else
                      "not clearly faster than the scalar ε") + ".")
display(Markdown("\n".join(verdicts)))

# %% [markdown]
# ## One episode, the same noise: the DQN vs CARRL
#
# An episode where the DQN crashes under uniform noise of σ = `noise_sigma` m (iso) and CARRL
# (the best ε under that noise) does not, found in the shipped rows and driven again here
# with the same episode key and the same noise draws. Snapshots at the same decisions: where
# each car really is, where the sensor put the 4 observed ones, and CARRL's ε boxes.

# %%
model = load_model(SPEC.model)
noisy = rows[(rows["sweep"] == "iso") & (rows["perturbation"] == "uniform")
             & (rows["magnitude"] == noise_sigma)]
if noisy.empty:
    raise ValueError(f"no shipped rows for uniform noise sigma={noise_sigma}; shipped: "
                     f"{sorted(rows.loc[rows.perturbation == 'uniform', 'magnitude'].unique())}")
point = summary[(summary["sweep"] == "iso") & (summary["perturbation"] == "uniform")
                & (summary["magnitude"] == noise_sigma) & (summary["eps"] > 0)]
eps_pic = float(point.sort_values(["collided_mean", "eps"]).iloc[0]["eps"])
wide = noisy.pivot_table(index=["seed", "episode"], columns="eps", values="collided")
chosen = wide[(wide[0.0] == 1) & (wide[eps_pic] == 0)]
key = chosen.index[0] if len(chosen) else wide.index[0]
noise = UniformNoise(noise_sigma, SENSED_POSITIONS)
dqn_ep = highway_rollout(model, [key], noise)[0]
carrl_ep = highway_rollout(CARRLPolicy(model, eps_pic, sensor=SENSED_POSITIONS), [key], noise)[0]
for episode, eps in ((dqn_ep, 0.0), (carrl_ep, eps_pic)):  # the replay is the shipped episode
    shipped_row = noisy[(noisy["seed"] == key[0]) & (noisy["episode"] == key[1])
                        & (noisy["eps"] == eps)].iloc[0]
    if (episode.outcome == "crashed") != bool(shipped_row["collided"]) or not np.isclose(
            episode.reward, shipped_row["reward"]):
        raise RuntimeError(f"the replayed episode {key} (eps={eps}) differs from the shipped "
                           f"row; regenerate with `{regenerate_command('highway')}`")
labels = ["DQN (eps = 0)", f"CARRL eps = {eps_pic:g} m"]
fig = highway_trajectories([dqn_ep, carrl_ep], labels, n_times=4 if mode == "smoke" else 6)
save_figure(fig, out_dir, "09_highway_trajectories")
display(Markdown(f"Episode {key[1]} of seed {key[0]}: the DQN {dqn_ep.outcome} after "
                 f"{dqn_ep.steps} s, CARRL {carrl_ep.outcome} after {carrl_ep.steps} s."))
fig

# %% [markdown]
# ## Recording
#
# The same two episodes as one rerun recording (`recordings/09_highway_noise.rrd`), played
# below by the rerun web viewer: for `dqn/` and `carrl/`, the true cars, the sensed positions
# and CARRL's ε boxes on the road, and per decision each meta-action's nominal Q-value (`q/`)
# and certified lower bound (`q_lower/`, CARRL only), one line per meta-action
# (`q/LANE_LEFT` ... `q/SLOWER`). Scrub the `step` timeline at the bottom of the viewer.

# %%
recording = record_highway(Path(out_dir) / "recordings" / "09_highway_noise.rrd",
                           [dqn_ep, carrl_ep], ["dqn", "carrl"])
display(Markdown(f"`{recording.name}`: {recording.stat().st_size / 1e3:.0f} kB."))

# %% [markdown]
# ```{rerun-viewer} recordings/09_highway_noise.rrd
# ```

# %%
nominal_point = summary[(summary["sweep"] == "iso") & (summary["perturbation"] == "none")
                        & (summary["eps"] == 0)].iloc[0]
key_numbers = {
    "mode": mode,
    "verified_rows": len(fresh),
    "verification": checked.summary(),
    "verified": {"seeds": list(VERIFY["seeds"]), "kinds": VERIFY["kinds"]},
    "shipped_rows": len(rows),
    "model_sha256": sidecar["model_sha256"],
    "nominal": {m: {"mean": float(nominal_point[f"{m}_mean"]),
                    "ci95": [float(nominal_point[f"{m}_lo"]), float(nominal_point[f"{m}_hi"])]}
                for m in ("collided", "reward", "speed")},
    "best_eps": record_points,
    "aniso": aniso_record,
    "picture": {"key": [int(k) for k in key], "sigma": noise_sigma, "eps": eps_pic,
                "dqn": dqn_ep.outcome, "carrl": carrl_ep.outcome},
    "recording": recording.name,
}
write_record(out_dir, "09_highway", key_numbers)
display(Markdown(
    f"Nominal DQN: crash rate {pct(nominal_point)} %, mean speed "
    f"{nominal_point['speed_mean']:.1f} m/s, reward {nominal_point['reward_mean']:.1f}."))

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`09_highway.json <records/09_highway.json>`.
