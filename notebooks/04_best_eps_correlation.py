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
# # Which ε to choose? (Fig. 4)
#
# The paper's Fig. 4 takes, for every perturbation magnitude of Fig. 3, the robustness ε that
# maximises the mean reward, `eps_best = argmax_eps R(eps, eps_adv)`, and finds that (a) under
# the FGST attack the best ε *grows linearly* with the attack magnitude `eps_adv`, while (b)
# under uniform noise there is *no such correlation*: "an adversary chooses an input state on
# the perimeter of the ε-ball, whereas uniform noise samples from inside the ε-ball".
#
# We compute the same from the Fig. 3 sweep (same grid, read from the sweep cache when the
# Fig. 3 page ran first), with a bootstrap interval of the argmax (episodes resampled within each
# grid point) and a least-squares line with Pearson's r. Ties go to the smallest ε.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # figures and recordings go here (from the repo root)
model_name: str = "collision-avoidance"  # a shipped model name or an SB3 .zip path
opponent: str = "mixed"  # "static", "noncoop", "orca", "ga3c" or "mixed" (cycled)

# %%
# %matplotlib inline
import numpy as np
import torch
from IPython.display import Markdown, display

from carrl.evaluate import FIG3_GRID, best_eps, sweep
from carrl.plots import best_eps_vs_magnitude, save_figure

if mode not in ("smoke", "quick", "full"):
    raise ValueError(f"unknown mode {mode!r}")
torch.set_num_threads(1)
# The grid of the Fig. 3 and Fig. 4 pages (one definition: 04 hits 03's sweep cache).
GRID = FIG3_GRID[mode]
df = sweep(model_name, "carrl/CollisionAvoidance-v0", GRID["eps"],
           {"fgst": GRID["fgst"], "uniform": GRID["uniform"]}, seeds=GRID["seeds"],
           episodes_per_seed=GRID["episodes"], opponent=opponent, method="crown", progress=False)
best = best_eps(df, metric="reward")

# %% [markdown]
# ## Fig. 4: best ε vs perturbation magnitude

# %%
fig = best_eps_vs_magnitude(best, ("fgst", "uniform"))
save_figure(fig, out_dir, "04_fig4_best_eps")
fig

# %%
display(best[["perturbation", "magnitude", "best_eps", "best_eps_lo", "best_eps_hi",
              "best_reward"]].round(3).set_index(["perturbation", "magnitude"]))


# %%
def pearson(kind: str) -> float:
    rows = best[best["perturbation"] == kind]
    x, y = rows["magnitude"].to_numpy(float), rows["best_eps"].to_numpy(float)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


r_fgst, r_noise = pearson("fgst"), pearson("uniform")
display(Markdown(
    f"Pearson's r between the magnitude and the best ε: **{r_fgst:.2f}** under FGST "
    f"(paper: a linear correlation), **{r_noise:.2f}** under uniform noise (paper: none). "
    f"(NaN: the best ε does not vary over the grid.) The argmax of a noisy reward curve is itself "
    f"noisy, see the intervals; with {len(GRID['seeds'])} x {GRID['episodes']} episodes per point "
    + ("this is a quick-mode estimate, too noisy to confirm or refute the paper's correlation on "
       "its own; `make figures FULL=1` runs the paper's 5 x 100." if mode != "full"
       else "(the paper's protocol).")))
