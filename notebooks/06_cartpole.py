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
# # CartPole under observation noise
#
# The paper's second domain: CartPole, reward = steps balanced, at most 200. Its DQN (2 hidden
# layers of 4 units) balanced for **199** steps without noise; under uniform noise
# `U[-0.25, 0.25]` on *all four* observations it dropped to **141**; CARRL with ε = 0.05
# (on all four observations) recovered **180** under the same noise.
#
# We sweep ε for the shipped CartPole DQN without noise and with σ = 0.25, the
# same seeds and noise draws for every ε (common random numbers), Fast-Lin bounds (the paper's).

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "cartpole"  # a shipped model ("cartpole") or an SB3 .zip path
sigma: float = 0.25  # uniform noise on all four observations (the paper: 0.25)

# %%
# %matplotlib inline
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.evaluate import SweepConfig, summarize, sweep
from carrl.plots import metric_vs_eps, save_figure

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
GRID = {
    "smoke": {"eps": [0.0, 0.05], "seeds": (0,), "episodes": 4},
    "quick": {"eps": [0.0, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15], "seeds": (0, 1),
              "episodes": 50},
    "full": {"eps": [0.0, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2],
             "seeds": (0, 1, 2, 3, 4), "episodes": 100},
}[mode]
df = sweep(SweepConfig(model_name, "cartpole", eps=GRID["eps"],
                       perturbations={"none": [0.0], "uniform": [sigma]}, seeds=GRID["seeds"],
                       episodes=GRID["episodes"], method="fast-lin"), progress=False)
summary = summarize(df)

# %%
paper = [(0.0, 199, "paper: DQN, no noise"), (0.0, 141, "paper: DQN, noise"),
         (0.05, 180, "paper: CARRL eps=0.05, noise")]
fig = metric_vs_eps(summary, "reward", paper, ylabel="reward (steps balanced, max 200)")
fig.axes[0].set_title(f"CartPole: {len(GRID['seeds'])} seeds x {GRID['episodes']} episodes "
                      "per point")
save_figure(fig, out_dir, "06_cartpole_reward_vs_eps")
fig

# %%
at = summary.set_index(["perturbation", "eps"])
best = summary[summary["perturbation"] == "uniform"].sort_values("reward_mean").iloc[-1]


def cell(kind: str, eps: float) -> str:
    row = at.loc[(kind, eps)]
    return f"{row['reward_mean']:.0f} [{row['reward_lo']:.0f}, {row['reward_hi']:.0f}]"


eps_carrl = 0.05 if 0.05 in GRID["eps"] else max(GRID["eps"])
comparison = pd.DataFrame(
    {"paper": [199, 141, 180],
     "ours (mean [95 % CI])": [cell("none", 0.0), cell("uniform", 0.0),
                               cell("uniform", eps_carrl)]},
    index=["DQN, no noise", f"DQN, noise sigma={sigma}", f"CARRL eps={eps_carrl}, noise"],
)
display(comparison)
nominal_noisy = at.loc[("uniform", 0.0), "reward_mean"]
display(Markdown(
    f"Under noise, the best ε of the grid is **{best['eps']:g}** with a mean reward of "
    f"**{best['reward_mean']:.0f}** (the nominal DQN: {nominal_noisy:.0f}). "
    f"Without noise: {at.loc[('none', 0.0), 'reward_mean']:.0f} at ε = 0 vs "
    f"{at.loc[('none', eps_carrl), 'reward_mean']:.0f} at ε = {eps_carrl} (the paper reports "
    f"CARRL's effect without noise only for collision avoidance: a marginal reward loss)."))
