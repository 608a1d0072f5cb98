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
# # Training the nominal DQNs
#
# CARRL is an add-on at execution time: it needs a trained Deep Q-Network and never changes it.
# This page shows how the two shipped models (`collision_avoidance_dqn.zip` and
# `cartpole_dqn.zip`, package data in `carrl/data/models/`) learned, from the CSV logs written
# during training (`carrl train NAME`, `make ship`). Nothing is retrained here, in any mode.
#
# The paper's collision-avoidance DQN: non-dueling, 2 hidden layers of 64 units, learning rate
# 2.05e-4, epsilon-greedy exploration over the first 49.7 % of training down to 0.054852, replay
# buffer 152e3, 4e5 steps, target network updated every 1e4 steps. Its CartPole DQN has 2 hidden
# layers of 4 units and reached a reward of 199 (of at most 200) without noise.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
models_dir: str = ""  # "": the shipped models; or a run folder written by `carrl train`

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import json
from pathlib import Path

import pandas as pd
from IPython.display import Markdown, display

from carrl.figures import save_figure, table
from carrl.models import MODELS_DIR
from carrl.paper.claims import write_record
from carrl.paper.figures import training_curves
from carrl.training.train import CONFIGS

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
models = Path(models_dir) if models_dir else MODELS_DIR
logs, records = {}, {}
for name in ("collision-avoidance", "cartpole"):
    stem = CONFIGS[name].stem
    logs[name] = pd.read_csv(models / f"{stem}_training_log.csv")
    record_path = models / f"{stem}_training.json"
    records[name] = json.loads(record_path.read_text()) if record_path.is_file() else {}

# %% [markdown]
# ## The training runs
#
# Configuration, seed and wall time of each run on the machine that trained it, from the JSON
# record written beside each model (the model cards `carrl/data/models/*.md` have the evaluation
# numbers).

# %%
rows = []
for name, record in records.items():
    config = CONFIGS[name]
    rows.append(
        {
            "model": name,
            "hidden layers": " x ".join(str(width) for width in config.net_arch),
            "learning rate": config.dqn["learning_rate"],
            "steps": record.get("total_timesteps", int(logs[name]["timesteps"].max())),
            "episodes": len(logs[name]),
            "seed": record.get("seed", config.seed),
            "wall time (min)": round(record["wall_time_s"] / 60, 1) if record else None,
            "steps/s": record.get("steps_per_s"),
        }
    )
rows_runs = rows
display(table(pd.DataFrame(rows).set_index("model"), digits={"learning rate": 5, "steps/s": 0},
              index=True))

# %% [markdown]
# ## Learning curves
#
# Rolling means over the last 100 training episodes (exploration still on, so they understate the
# greedy policy). Collision avoidance: the goal rate rises and the collision rate falls as the
# exploration rate decays; CartPole: the episode reward approaches the 200-step cap.

# %%
fig = training_curves(logs)
save_figure(fig, out_dir, "02_training_curves")
fig

# %% [markdown]
# ## The greedy policies (from the model cards)
#
# Exploration off, the paper's protocol (5 seeds x 100 episodes, `carrl.experiments.sweep.sweep`),
# no perturbation, as recorded in each model's card (`carrl/data/models/*.json`, regenerated from
# the shipped files by `carrl card NAME --ship`). Means with 95 % bootstrap intervals.

# %%
def fmt(stat: dict, scale: float = 1.0) -> str:
    lo, hi = stat["ci95"]
    return f"{scale * stat['mean']:.3g} [{scale * lo:.3g}, {scale * hi:.3g}]"


for name in logs:
    card = json.loads((models / f"{CONFIGS[name].stem}.json").read_text())
    rows = []
    for point in card["evaluation"]["points"]:
        if point["perturbation"] == "none" and point["eps"] == 0.0:
            row = {"opponent": point["opponent"], "episodes": point["n"],
                   "reward": fmt(point["reward"])}
            if name == "cartpole":  # reward = steps balanced; "goal" = balanced to the cap
                row["balanced all 200 steps (%)"] = fmt(point["reached_goal"], 100)
            else:
                row["goal reached (%)"] = fmt(point["reached_goal"], 100)
                row["collisions (%)"] = fmt(point["collided"], 100)
            rows.append(row)
    display(Markdown(f"**{name}**"), table(pd.DataFrame(rows).set_index("opponent"), index=True))

# %%
final = {name: log.tail(100) for name, log in logs.items()}
ca, cp = final["collision-avoidance"], final["cartpole"]
display(
    Markdown(
        f"Over the last 100 training episodes the collision-avoidance agent reached its goal in "
        f"**{ca['reached_goal'].mean():.0%}** and collided in **{ca['collided'].mean():.0%}** of "
        f"the episodes (with exploration rate {ca['exploration_rate'].iloc[-1]:.3f}); the CartPole "
        f"agent balanced for **{cp['reward'].mean():.0f}** steps on average (paper: 199 for the "
        f"greedy policy); the greedy numbers are in the table above."
    )
)

# %%
record = write_record(out_dir, "02_training", {
    "mode": mode,
    "runs": rows_runs,
    "final_100": {name: {"episodes": len(log), "reward": float(log["reward"].mean()),
                         "reached_goal": float(log["reached_goal"].mean()),
                         "collided": float(log["collided"].mean())}
                  for name, log in final.items()},
})

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`02_training.json <records/02_training.json>`.
