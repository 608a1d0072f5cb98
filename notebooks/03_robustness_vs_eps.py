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
# # Robustness vs ε under attacks and noise (Fig. 3)
#
# The paper's main result. The other agent's observed position is perturbed, either by the
# targeted fast gradient sign attack FGST on the nominal network (magnitude `eps_adv`: the
# observation is pushed to the corner of the `eps_adv` box that makes the nominally worst action
# look best) or by uniform noise `U[-sigma, sigma]`. CARRL with robustness radius ε acts on
# certified lower bounds over the ε-box around what it observes; ε = 0 is the nominal DQN.
#
# The paper (Fig. 3, 5 seeds x 100 episodes per point): *collisions fall as ε grows* under every
# perturbation; *the reward rises for ε below about 0.1-0.2 m and drops beyond*, where the agent
# becomes so cautious that it "runs away" and times out; the gain is largest under the strongest
# perturbations (the curves `eps_adv = 0.23 m`, `sigma = 0.55 m`); and CARRL costs little
# reward without perturbation. Reward here is the sparse episode reward: +1 at the goal,
# -0.25 on collision, 0 on a timeout.
#
# Opponents: the paper's evaluation cycle (`mixed`: the other agent's policy cycles with the case
# index over `carrl.envs.MIXED_CYCLE`, listed below). CARRL uses CROWN bounds with the L∞ ball.
#
# What is perturbed: the other agent's position *as sensed*, `carrl.envs.SENSED_POSITION`: its
# two ego-frame coordinates `p_par`, `p_orth` and the surface gap `dist_to_other` that the
# observation computes from them; CARRL's ε covers the same three inputs. The paper perturbs
# "the other agent's position"; perturbing only the two coordinates leaves the gap telling the
# network the true distance. The last section measures that variant: the attack then barely
# hurts the nominal DQN and CARRL has nothing to correct.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "collision-avoidance"  # a shipped model name or an SB3 .zip path
opponent: str = "mixed"  # "static", "noncoop", "orca", "ga3c" or "mixed" (cycled)

# %%
# %matplotlib inline
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.envs import MIXED_CYCLE
from carrl.evaluate import FIG3_GRID, summarize, sweep
from carrl.plots import robustness_vs_eps, save_figure

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
# The grid of the Fig. 3 and Fig. 4 pages (one definition: 04 hits 03's sweep cache).
GRID = FIG3_GRID[mode]
common = {"seeds": GRID["seeds"], "episodes_per_seed": GRID["episodes"], "opponent": opponent,
          "method": "crown", "progress": False}
df = sweep(model_name, "carrl/CollisionAvoidance-v0", GRID["eps"],
           {"fgst": GRID["fgst"], "uniform": GRID["uniform"]}, **common)
summary = summarize(df)
display(Markdown(
    f"{len(df):,} episodes: {len(GRID['eps'])} values of ε x "
    f"{len(GRID['fgst']) + len(GRID['uniform'])} perturbations x {len(GRID['seeds'])} seeds x "
    f"{GRID['episodes']} episodes ({mode} mode; the paper's protocol is 5 x 100 per point, "
    f"`make figures FULL=1`). Opponents: "
    + (", ".join(MIXED_CYCLE) + " by case index." if opponent == "mixed" else f"{opponent}.")))

# %% [markdown]
# ## Fig. 3: collisions and reward vs ε
#
# (a, b) under the FGST attack, (c, d) under uniform noise, one line per magnitude; the error
# bars are 95 % bootstrap confidence intervals of the mean over episodes (lines are shifted
# slightly sideways so that their bars stay visible).

# %%
fig = robustness_vs_eps(summary, ("fgst", "uniform"), ("collided", "reward"))
save_figure(fig, out_dir, "03_fig3_robustness_vs_eps")
fig

# %% [markdown]
# ## The paper's claims, checked on these numbers
#
# For each perturbation: collisions and reward of the nominal DQN (ε = 0), of CARRL at the
# reward-maximising ε, and at the largest ε of the grid.

# %%
def claims(summary: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (kind, magnitude), g in summary.groupby(["perturbation", "magnitude"]):
        g = g.sort_values("eps")
        nominal, last = g.iloc[0], g.iloc[-1]
        best = g.loc[g["reward_mean"].idxmax()]
        rows.append({
            "perturbation": kind, "magnitude (m)": magnitude,
            "collisions % (ε=0)": 100 * nominal["collided_mean"],
            "best ε (m)": best["eps"],
            "collisions % (best ε)": 100 * best["collided_mean"],
            f"collisions % (ε={last['eps']:g})": 100 * last["collided_mean"],
            "reward (ε=0)": nominal["reward_mean"],
            "reward (best ε)": best["reward_mean"],
            f"reward (ε={last['eps']:g})": last["reward_mean"],
        })
    return pd.DataFrame(rows).set_index(["perturbation", "magnitude (m)"])


table = claims(summary)
display(table.round({c: 1 if c.startswith("collisions") else 3 for c in table.columns}))
strong = table.loc[("fgst", max(GRID["fgst"]))]
display(Markdown(
    f"Under the strongest FGST attack of the grid (eps_adv = {max(GRID['fgst'])} m) the nominal "
    f"DQN collides in **{strong['collisions % (ε=0)']:.0f} %** of the episodes; CARRL at "
    f"ε = {strong['best ε (m)']:g} m in **{strong['collisions % (best ε)']:.0f} %**, with "
    f"reward {strong['reward (ε=0)']:.2f} -> {strong['reward (best ε)']:.2f}. "
    + ("Quick mode uses few episodes per point: differences within the error bars are noise; "
       "the full mode narrows them." if mode != "full" else "")))

# %% [markdown]
# ## Beyond the paper: the same under PGD
#
# The peers (SA-DQN, RADIAL-RL, WocaR-RL) evaluate against projected gradient descent, the
# iterated FGST projected onto the `eps_adv` box: a stronger attack than FGST's single step.

# %%
pgd_magnitudes = {"smoke": [0.23], "quick": [0.17, 0.23], "full": [0.1, 0.17, 0.23, 0.3]}[mode]
df_pgd = sweep(model_name, "carrl/CollisionAvoidance-v0", GRID["eps"], {"pgd": pgd_magnitudes},
               pgd_steps=10, **common)
summary_pgd = summarize(df_pgd)
fig = robustness_vs_eps(summary_pgd, ("pgd",), ("collided", "reward"))
save_figure(fig, out_dir, "03_pgd_robustness_vs_eps")
fig

# %%
both = pd.concat([table, claims(summary_pgd)])
attack_rows = both.loc[["fgst", "pgd"]]
attack_rows = attack_rows[attack_rows.index.get_level_values(1).isin(pgd_magnitudes)]
display(attack_rows[["collisions % (ε=0)", "best ε (m)", "collisions % (best ε)",
                     "reward (ε=0)", "reward (best ε)"]].round(3))

# %% [markdown]
# ## Why the gap is perturbed with the position
#
# The same sweep with only the two position coordinates perturbed (and ε on those two only),
# at the strongest magnitudes of the grid. The observation's gap `dist_to_other` stays true, and
# the trained network leans on it.

# %%
from carrl.envs import OTHER_POSITION

strongest = {"fgst": [max(GRID["fgst"])], "uniform": [max(GRID["uniform"])]}
variants = {
    "position + gap (default)": summarize(df[df.magnitude.isin(sum(strongest.values(), []))
                                             & df.perturbation.isin(list(strongest))]),
    "position only": summarize(sweep(model_name, "carrl/CollisionAvoidance-v0", GRID["eps"],
                                     strongest, perturbed=OTHER_POSITION, **common)),
}
rows = [
    {"perturbed": name, "perturbation": f"{kind} {magnitude:g} m", "ε (m)": eps,
     "collisions %": 100 * collided}
    for name, summary_v in variants.items()
    for kind, magnitude, eps, collided in summary_v[
        ["perturbation", "magnitude", "eps", "collided_mean"]].itertuples(index=False)
]
display(pd.DataFrame(rows).pivot_table(index="ε (m)", columns=["perturbed", "perturbation"],
                                       values="collisions %").round(1))
