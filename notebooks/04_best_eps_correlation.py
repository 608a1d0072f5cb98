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
# the FGST attack the best ε is *linearly correlated* with the attack magnitude `eps_adv`,
# while (b) under uniform noise there is *no such correlation*: "an adversary chooses an input
# state on the perimeter of the ε-ball, whereas uniform noise samples from inside the ε-ball".
#
# We compute the same from the Fig. 3 sweep: the same `SweepConfig` (`carrl.paper.protocol`), so it
# is read from the sweep cache when the Fig. 3 page ran first. **Bounds: Fast-Lin** (the paper's),
# L∞ ball, the paper's own test cases, 5 x 100 episodes per point in `full` mode. Magnitude 0 of
# both kinds is the unperturbed sweep. Intervals come from a paired bootstrap over the evaluation
# episodes (`carrl.experiments.stats`: each replicate resamples the episodes once for every grid
# point, since every point plays the same episodes, and recomputes every best ε and Pearson's r).
# Ties go to the smallest ε; a best ε that is the same at every magnitude counts as r = 0 (no linear
# relation).
#
# **The claims are judged on the non-zero magnitudes** (`carrl.paper.robustness_claims`): magnitude
# 0 has nothing to defend against (best ε near 0), and a line anchored there makes a correlation
# out of a single step (a best ε of 0 at 0 and 0.05 m and 0.05 at every larger FGST magnitude gives
# r = 0.80 with magnitude 0). Fig. 4a also asks that a straight line fit the best ε at least as
# well as the best single step, and says whether magnitude 0 lies on the line; Fig. 4b reports
# "CARRL does not help under noise at any magnitude" as its own finding, not as "no correlation".

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (minutes) or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
opponent: str = "mixed"  # "mixed" (the paper's cycle), "static", "noncoop", "orca" or "ga3c"
n_jobs: int = 2  # joblib workers for the sweep (1: in this process)
n_boot: int = 2000  # bootstrap replicates for the intervals

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.domains.collision_avoidance import PAPER_LITERAL, SENSED_POSITION
from carrl.experiments.stats import best_eps_bootstrap
from carrl.experiments.sweep import sweep
from carrl.figures import save_figure, table
from carrl.paper.claims import claims_markdown, write_record
from carrl.paper.figures import best_eps_vs_magnitude
from carrl.paper.protocol import (
    check_mode,
    fig3_config,
    grid,
    paper_label,
    with_unperturbed,
)
from carrl.paper.robustness_claims import fig4_claims

check_mode(mode)
torch.set_num_threads(1)
GRID = grid(mode)
config = fig3_config(mode, model_name, opponent=opponent)
df = sweep(config, n_jobs=n_jobs, progress=False)
frame = with_unperturbed(df)
best = best_eps_bootstrap(frame, n_boot=n_boot, seed=0)
best_nb = best_eps_bootstrap(frame[~frame["blocked"]], n_boot=n_boot, seed=0)
setting = {"model": model_name, "seeds": len(GRID.seeds), "episodes": GRID.episodes,
           "opponent": opponent, "method": config.method, "cases": "paper"}
paper_column = paper_label({**setting, "sensor": SENSED_POSITION.name})

# %% [markdown]
# ## Fig. 4: best ε vs perturbation magnitude (Fast-Lin)

# %%
fig = best_eps_vs_magnitude(best.table, ("fgst", "uniform"))
save_figure(fig, out_dir, "04_fig4_best_eps")
fig

# %%
shown = best.table.merge(best_nb.table[["perturbation", "magnitude", "best_eps"]],
                         on=["perturbation", "magnitude"], suffixes=("", " without blocked"))
BEST_LABELS = {"magnitude": "magnitude (m)", "best_eps": "best ε (m)",
               "best_eps_lo": "best ε, 95 % CI low (m)", "best_eps_hi": "best ε, 95 % CI high (m)",
               "best_reward": "reward at best ε", "n": "episodes per point",
               "best_eps without blocked": "best ε without blocked (m)"}
display(table(shown, BEST_LABELS, digits={"magnitude (m)": 2, "best ε (m)": 3}))


# %% [markdown]
# ## The paper's claims, computed

# %%
claims, r_nonzero = fig4_claims(df, n_boot=n_boot, seed=0)
claims_nb, _ = fig4_claims(df[~df["blocked"]], n_boot=n_boot, seed=0)
display(Markdown(claims_markdown(claims, paper_column, {
    "ours without blocked": [c.ours for c in claims_nb],
    "verdict without blocked": [c.verdict for c in claims_nb]})))
display(Markdown("Pearson's r on every magnitude (magnitude 0 included, as a line through it "
                 "would be drawn) and on the non-zero magnitudes only (what the claims judge):"))
correlations = pd.concat([best.r.assign(fitted="every magnitude"),
                          r_nonzero.assign(fitted="non-zero magnitudes")])
display(table(correlations[["perturbation", "fitted", "magnitudes", "r", "r_lo", "r_hi",
                            "slope", "intercept"]],
              {"fitted": "magnitudes fitted", "magnitudes": "number of magnitudes",
               "r": "Pearson's r", "r_lo": "r, 95 % CI low", "r_hi": "r, 95 % CI high",
               "slope": "slope (best ε per m of magnitude)", "intercept": "intercept (m)"},
              digits=2))
display(Markdown(
    f"{len(GRID.seeds)} x {GRID.episodes} episodes per point ({mode} mode"
    + ("; the paper's protocol)." if mode == "full" else
       "; the paper's protocol is `mode = \"full\"`: fewer episodes give wider intervals).")
    + " The argmax of a noisy reward curve is itself noisy: see the intervals of the best ε."))

# %% [markdown]
# ## The paper-literal column: ε on the position only
#
# The same from the Fig. 3 page's paper-literal sweep (ε on `p_par, p_orth`, nothing on the gap
# the perturbation moves with them; read from the sweep cache): only this column is the paper's
# setting.

# %%
literal = sweep(fig3_config(mode, model_name, opponent=opponent, sensor=PAPER_LITERAL.name),
                n_jobs=n_jobs, progress=False)
best_literal = best_eps_bootstrap(with_unperturbed(literal), n_boot=n_boot, seed=0)
fig = best_eps_vs_magnitude(best_literal.table, ("fgst", "uniform"))
save_figure(fig, out_dir, "04_fig4_paper_literal")
fig

# %%
display(table(best_literal.table, BEST_LABELS, digits={"magnitude (m)": 2, "best ε (m)": 3}))
claims_literal, r_literal = fig4_claims(literal, n_boot=n_boot, seed=0)
display(Markdown(claims_markdown(
    claims_literal, paper_label({**setting, "sensor": PAPER_LITERAL.name}),
    {"verdict, our ball (above)": [c.verdict for c in claims]})))

# %%
record = write_record(out_dir, "04_best_eps_correlation", {
    "mode": mode,
    "method": config.method,
    "n_boot": n_boot,
    "best_eps": best.table,
    "best_eps_without_blocked": best_nb.table,
    "correlation": best.r,
    "correlation_without_blocked": best_nb.r,
    "correlation_nonzero": r_nonzero.astype(object).where(r_nonzero.notna(), None),
    "claims_without_blocked": [c.verdict for c in claims_nb],
    "paper_column": paper_column,
    "paper_literal": {"best_eps": best_literal.table,
                      "correlation_nonzero": r_literal.astype(object).where(r_literal.notna(),
                                                                           None),
                      "claims": [{"verdict": c.verdict, "ours": c.ours} for c in claims_literal]},
}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`04_best_eps_correlation.json <records/04_best_eps_correlation.json>`.
