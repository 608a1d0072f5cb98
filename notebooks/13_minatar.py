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
# # Beyond the paper: CARRL on images (MinAtar Breakout)
#
# *Our extension; the paper's observations are short state vectors.* Here the observation is an
# image: MinAtar Breakout (Young & Tian 2019), a 10 x 10 grid with 4 binary channels (paddle,
# ball, trail, bricks), played by the MinAtar paper's DQN: one 3 x 3 convolution with 16
# channels, a 128-unit layer, 6 Q-values (SB3 `CnnPolicy` with the extractor `MinAtarCNN`,
# trained here for 250,000 frames). Noise and attacks move **every pixel** (`PIXELS`), bounded
# in L_inf in the image's own units (a pixel is 0 or 1): ε = 0.01 lets each of the 400 values be
# off by 0.01. CARRL's ball is the same L_inf ball; its bounds go through the convolution,
# which `carrl.certify` lowers to its exact dense matrix (1024 x 400) when the network is
# prepared.
#
# MinAtar is **GPL-3.0**, carrl MIT: MinAtar is the optional extra `carrl[minatar]`
# (`pip install carrl[minatar]`), not a dependency of the package. `make book` and `make test`
# install it (the lock pins `minatar==1.0.15`), so this page runs in the book; a redistributed
# bundle that includes MinAtar (a Docker image, say) must follow GPL-3.0 for it (see the
# README).
#
# The full-mode rows (5 seeds x 100 episodes per point; a certified decision on this network
# costs ~8 ms, about half an hour on one core) ship with the package
# (`carrl/data/results/minatar.parquet`); this page **recomputes a subset of them live** and
# stops, naming the command that regenerates them, if any row differs.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full"
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
attack_eps: float = 0.01  # PGD eps_adv (pixel units) of the recorded episode

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.certify import q_bounds
from carrl.certify.network import q_network
from carrl.domains.minatar import PIXELS, MinAtarBatch
from carrl.domains.minatar.agent import PAPER_BREAKOUT_CURVE, RANDOM_SCORE
from carrl.domains.minatar.figures import minatar_curves, training_curve
from carrl.domains.minatar.recording import minatar_rollout, record_minatar
from carrl.experiments.results import RESULTS, load_results, regenerate_command, verify_results
from carrl.experiments.stats import interval_text, nominal_and_best, summarize
from carrl.figures import save_figure, table
from carrl.models import load_model, shipped
from carrl.paper.claims import write_record
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import make_perturbation

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
SPEC = RESULTS["minatar"]
model = load_model(SPEC.model)
# What is recomputed live: the first episodes of these seeds, at every grid point of these kinds.
VERIFY = {
    "smoke": {"seeds": (0,), "episodes": 1, "kinds": ("pgd",)},
    "quick": {"seeds": (0,), "episodes": 1, "kinds": None},
    "full": {"seeds": (0, 1, 2, 3, 4), "episodes": 2, "kinds": None},
}[mode]

# %% [markdown]
# ## The DQN and its training, beside the MinAtar paper's curve
#
# The paper's hyperparameters (its `examples/dqn.py`: replay 100k, batch 32, one update a frame,
# target copy every 1,000, ε 1 → 0.1 over 100k frames after 5,000 random ones, centered RMSProp
# 2.5e-4, Huber loss, no clipping), full 6-action set, sticky actions 0.1, one run (seed 0).
# The paper trains 5M frames; 250k is what one CPU thread here learns in an hour. Its curve
# plots the mean return of the last 100 *training* episodes (ε-greedy), as our log does.
# **Rule**: our run *matches* the paper's curve at a number of frames if it is within 1 return
# unit of it (the figure is read to ±0.2; one run's spread about a 30-run mean is ~0.7, the
# standard deviation of our five evaluation seeds' means); otherwise it is *below* or *above*.

# %%
log = pd.read_csv(shipped(SPEC.model).files().log)
ours = {f: float(log.loc[log["timesteps"] <= f, "mean_reward_100"].iloc[-1])
        for f in PAPER_BREAKOUT_CURVE}
verdicts = {f: "matches" if abs(ours[f] - p) <= 1.0 else ("below" if ours[f] < p else "above")
            for f, p in PAPER_BREAKOUT_CURVE.items()}
display(table(pd.DataFrame({"frames": list(PAPER_BREAKOUT_CURVE),
                            "ours (last 100 episodes)": list(ours.values()),
                            "MinAtar paper's DQN": list(PAPER_BREAKOUT_CURVE.values()),
                            "verdict": list(verdicts.values())}), digits=2))
fig = training_curve(log, PAPER_BREAKOUT_CURVE)
save_figure(fig, out_dir, "13_minatar_training")
fig

# %% [markdown]
# ## Verified shipped rows

# %%
rows, sidecar = load_results("minatar")
verification = verify_results("minatar", episodes=VERIFY["episodes"], seeds=VERIFY["seeds"],
                              kinds=VERIFY["kinds"], shipped_rows=rows)
fresh, checked = verification.rows, verification.comparison
where = "every grid point" if VERIFY["kinds"] is None else \
    "the " + ", ".join(VERIFY["kinds"]) + " points"
display(Markdown(
    f"Shipped rows: {len(rows):,} episodes from model sha256 `{sidecar['model_sha256'][:12]}`, "
    f"carrl {sidecar['carrl_version']}, commit `{(sidecar['git_commit'] or 'unknown')[:10]}`. "
    f"**Verified:** {len(fresh)} of them recomputed now ({mode} mode: the first "
    f"{VERIFY['episodes']} episode(s) of seed(s) {list(VERIFY['seeds'])} at {where}): "
    f"{checked.values:,} values compared, outcomes exactly and floats within their rounding "
    f"(largest relative difference {checked.max_rel_diff:.1e}), {checked.ties} near-tie "
    f"decisions, {checked.tie_divergent} tie-divergent episodes, no mismatch. Regenerate all "
    f"with `{regenerate_command('minatar')}`."))

# %% [markdown]
# ## Score and certified decisions vs ε (Fig. 3, on pixels)
#
# Rows: no perturbation, uniform noise `U[-σ, σ]` on every pixel (a fresh draw every frame, the
# same draws for every ε), FGST and PGD (10 steps) on the nominal network, each bounded by
# `eps_adv` per pixel. Columns: the score (bricks per episode) and the fraction of decisions
# whose action is certified (its lower bound above every other action's upper bound). Error
# bars: 95 % bootstrap intervals over the 500 episodes of each point.

# %%
summary = summarize(rows, by=["perturbation", "magnitude", "eps"],
                    metrics=["reward", "certified_rate", "steps"])
fig = minatar_curves(summary)
save_figure(fig, out_dir, "13_minatar_curves")
fig

# %% [markdown]
# For every perturbation: the nominal DQN (ε = 0) and CARRL's ε with the highest mean score,
# with 95 % intervals. *Higher* says whether the two intervals are disjoint (computed, not
# typed). The ε is chosen on the same episodes it is shown on (as the paper's Fig. 3 does), so
# "best ε" is optimistic.

# %%
def interval(row: pd.Series, m: str = "reward") -> str:
    return interval_text(row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"], False, 2)


point_rows, record_points = [], []
for kind, magnitude, dqn, best, higher in nominal_and_best(summary, "reward", True):
    point_rows.append({
        "perturbation": kind, "magnitude": magnitude, "DQN score [95 % CI]": interval(dqn),
        "best ε": best["eps"], "CARRL score [95 % CI]": interval(best),
        "CARRL higher (intervals apart)": "yes" if higher else "no",
        "CARRL certified %": 100 * best["certified_rate_mean"],
    })
    record_points.append({
        "perturbation": kind, "magnitude": float(magnitude),
        "dqn_score": float(dqn["reward_mean"]),
        "dqn_ci95": [float(dqn["reward_lo"]), float(dqn["reward_hi"])],
        "best_eps": float(best["eps"]), "carrl_score": float(best["reward_mean"]),
        "carrl_ci95": [float(best["reward_lo"]), float(best["reward_hi"])],
        "carrl_higher": higher, "carrl_certified": float(best["certified_rate_mean"]),
    })
display(table(pd.DataFrame(point_rows).set_index(["perturbation", "magnitude"]),
              digits={"best ε": 3, "CARRL certified %": 1}, index=True))

# %% [markdown]
# ## How loose the bounds are on this network
#
# On frames of greedy play: the mean gap between each action's nominal Q-value and its certified
# lower bound (IBP, Fast-Lin, the paper's, and CROWN), beside the lowest Q-value found among 200
# random corners of the same ball (an upper bound on the exact minimum, which the MILP cannot
# reach on this network's 1,152 ReLUs): the gap between the two is at most the relaxation's
# looseness. `benchmarks/bench_minatar.py` measures it against the exact MILP on a small conv
# net.

# %%
batch = MinAtarBatch([(0, e) for e in range(4 if mode == "smoke" else 16)])
frames, obs = [], batch.reset()
for _ in range(5):
    frames.append(obs[batch.active])
    actions, _ = model.predict(obs.reshape(-1, 4, 10, 10), deterministic=True)
    obs = batch.step(actions)[0]
frames = np.concatenate(frames).astype(np.float64)
net = q_network(model)
with torch.no_grad():
    q = net(torch.as_tensor(frames, dtype=torch.float32)).double().numpy()
rng = np.random.default_rng(0)
loose_rows = []
for eps in [e for e in SPEC.sweeps["pixels"]["eps"] if e > 0 and (mode != "smoke" or e == 0.01)]:
    corners = frames[:, None] + eps * rng.choice([-1.0, 1.0], size=(len(frames), 200,
                                                                     frames.shape[1]))
    with torch.no_grad():
        sampled = net(torch.as_tensor(corners.reshape(-1, frames.shape[1]),
                                      dtype=torch.float32)).double().numpy()
    sampled_min = sampled.reshape(len(frames), 200, -1).min(axis=1)
    row = {"ε": eps, "frames": len(frames),
           "Q − sampled min": float((q - sampled_min).mean())}
    for method in ("ibp", "fast-lin", "crown"):
        lower = q_bounds(model, frames, eps, method=method, dtype=torch.float64).lower.numpy()
        if np.any(lower > sampled_min + 1e-6):
            raise RuntimeError(f"{method} lower bound above a sampled Q-value: unsound")
        row[f"Q − Q_L, {method}"] = float((q - lower).mean())
    loose_rows.append(row)
display(table(pd.DataFrame(loose_rows), digits=3))

# %% [markdown]
# ## Recording: one attacked episode, the DQN and CARRL
#
# An episode under PGD with `eps_adv` = `attack_eps` from the shipped rows where CARRL (the ε
# that matches the attack) scores more than the DQN (else the first), driven again here with
# the same episode key: per frame the true image, the image the attacked sensor reported, the
# perturbation (reported minus true), CARRL's eps box as an image of per-pixel radii, and each
# action's nominal Q-value (`q/`) and certified lower bound (`q_lower/`, CARRL only). Both
# replays are checked against the shipped rows (score and length exactly).

# %%
attacked_rows = rows[(rows["perturbation"] == "pgd") & (rows["magnitude"] == attack_eps)]
if attacked_rows.empty:
    raise ValueError(f"no shipped PGD rows with eps_adv={attack_eps}; shipped: "
                     f"{sorted(rows.loc[rows.perturbation == 'pgd', 'magnitude'].unique())}")
eps_rec = min((e for e in SPEC.sweeps["pixels"]["eps"] if e > 0),
              key=lambda e: abs(e - attack_eps))
wide = attacked_rows.pivot_table(index=["seed", "episode"], columns="eps", values="reward")
chosen = wide[wide[eps_rec] > wide[0.0]]
key = chosen.index[0] if len(chosen) else wide.index[0]
attack = make_perturbation("pgd", attack_eps, PIXELS, net=net, seed=0)
dqn_ep = minatar_rollout(model, [key], attack)[0]
carrl_ep = minatar_rollout(CARRLPolicy(model, eps_rec, sensor=PIXELS), [key], attack)[0]
for episode, eps in ((dqn_ep, 0.0), (carrl_ep, eps_rec)):
    shipped_row = attacked_rows[(attacked_rows["seed"] == key[0])
                                & (attacked_rows["episode"] == key[1])
                                & (attacked_rows["eps"] == eps)].iloc[0]
    if episode.steps != shipped_row["steps"] or episode.reward != shipped_row["reward"]:
        raise RuntimeError(f"the replayed episode {key} (eps={eps}) differs from the shipped "
                           f"row; regenerate with `{regenerate_command('minatar')}`")
recording = record_minatar(Path(out_dir) / "recordings" / "13_minatar_pgd.rrd",
                           [dqn_ep, carrl_ep], ["dqn", "carrl"])
display(Markdown(
    f"Episode {key[1]} of seed {key[0]} under PGD, eps_adv = {attack_eps:g}: the DQN scored "
    f"{dqn_ep.reward:g} in {dqn_ep.steps} frames, CARRL (ε = {eps_rec:g}) {carrl_ep.reward:g} "
    f"in {carrl_ep.steps}. `{recording.name}`: {recording.stat().st_size / 1e3:.0f} kB."))

# %% [markdown]
# ```{rerun-viewer} recordings/13_minatar_pgd.rrd
# ```

# %%
nominal = summary[(summary["perturbation"] == "none") & (summary["eps"] == 0)].iloc[0]
key_numbers = {
    "mode": mode,
    "verified_rows": len(fresh),
    "verification": checked.summary(),
    "verified": {"seeds": list(VERIFY["seeds"]), "episodes": VERIFY["episodes"],
                 "kinds": VERIFY["kinds"]},
    "shipped_rows": len(rows),
    "model_sha256": sidecar["model_sha256"],
    "training": {"ours": {str(f): v for f, v in ours.items()},
                 "paper": {str(f): v for f, v in PAPER_BREAKOUT_CURVE.items()},
                 "verdicts": {str(f): v for f, v in verdicts.items()}},
    "nominal": {"mean": float(nominal["reward_mean"]),
                "ci95": [float(nominal["reward_lo"]), float(nominal["reward_hi"])]},
    "random_score": RANDOM_SCORE,
    "best_eps": record_points,
    "looseness": loose_rows,
    "recording": {"file": recording.name, "key": [int(k) for k in key], "eps": eps_rec,
                  "attack_eps": attack_eps, "dqn": [dqn_ep.reward, dqn_ep.steps],
                  "carrl": [carrl_ep.reward, carrl_ep.steps]},
}
write_record(out_dir, "13_minatar", key_numbers)
display(Markdown(
    f"Nominal greedy DQN: score {interval(nominal)} per episode (random play: {RANDOM_SCORE:g})."))

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`13_minatar.json <records/13_minatar.json>`.
