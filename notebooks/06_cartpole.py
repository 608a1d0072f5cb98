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
# # CartPole: the paper's three numbers, and the distribution over networks
#
# The paper's second domain (Sec. 5.2): CartPole, reward = steps balanced (at most 200), a DQN
# with 2 hidden layers of 4 units whose "hyperparameters [...] were found via Bayesian
# Optimization". Without noise it balanced **199** steps; under uniform noise σ = 0.25 on *all
# four* observations **141**; CARRL with ε = 0.05 recovered **180** under the same noise.
#
# One 2 x 4 network cannot tell whether that effect is typical or luck, so we reproduce the paper's
# *procedure* as a study (`carrl.training.tuning`, `carrl.study`): a Bayesian-optimisation
# search of the DQN hyperparameters on the nominal validation reward (not on CARRL's result), 24
# networks (training seeds 0-23) of the best configuration, and one network shipped, chosen by a
# rule fixed before any CARRL result and on validation seeds 100-104, never the evaluation seeds.
# Every network is then evaluated at the paper's protocol: seeds 0-4 x 100 episodes per point, the
# same episodes and noise draws at every ε (common random numbers), CARRL with the paper's Fast-Lin
# bounds on an L∞ ball, ε in {0.005, 0.01, 0.02, 0.05, 0.1}; both with the same ε on every
# observation (scalar) and with a per-dimension ε (the paper's contribution ii), see below.
#
# This page renders from the shipped per-network results (`carrl/data/cartpole_study/`), without
# retraining or re-evaluating 24 networks, but **verifies** them first: the whole table is
# recomputed from the shipped episodes, and a part of the episodes is rerun live from the
# shipped weights (in `full` mode every point of the shipped network, with its validation and
# diagnosis). Any difference stops the page with the command that regenerates the files.

# %% tags=["parameters"]
mode: str = "full"  # "smoke", "quick" or "full": how much of the shipped results is rerun live
out_dir: str = "book/_generated"  # figures/ and records/ go here (from the repo root)
n_jobs: int = 1  # joblib workers of the live reruns (1: in this process)

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import math

import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.experiments.cache import weights_digest
from carrl.figures import save_figure, table
from carrl.models import load_model, shipped
from carrl.paper.claims import (
    Claim,
    Estimate,
    at_least,
    claims_markdown,
    higher_than,
    holds_typically,
    lower_than,
    matches_paper,
    rank_correlated,
    write_record,
)
from carrl.paper.protocol import (
    CARTPOLE_CLAIMS,
    CARTPOLE_NUMBERS,
    CARTPOLE_SETTING,
    CARTPOLE_SOLVED,
    PAPER_PRECISION,
    THRESHOLDS,
    check_mode,
    paper_label,
)
from carrl.study.distribution import (
    median_recovery,
    per_network,
    recovery_correlation,
    recovery_fraction,
    recovery_table,
)
from carrl.study.evaluate import EVAL_EPS, PAPER_EPS
from carrl.study.figures import (
    distribution_strip,
    recovery_vs_diagnosis,
    reward_vs_eps_per_network,
    scalar_vs_scaled,
)
from carrl.study.results import check_table, load_study, replay
from carrl.training.train import get_config

check_mode(mode)
torch.set_num_threads(1)
results = load_study()
protocol = results.protocol
config = get_config("cartpole")
SHIPPED = results.selected_seed
PAPER = CARTPOLE_NUMBERS

# %% [markdown]
# ## Verification of the shipped results
#
# The shipped network must be the study's selected one (same archive digest), the table must be
# what the code computes from the shipped episodes, and the episodes what the shipped weights
# give when rerun. The two other networks rerun here are fixed by their results: those with the
# highest and the lowest recovery at ε = 0.05.

# %%
model_file = shipped("cartpole").files().model
# the card's digest check; then the weights are the study's (its archive of them differs in
# its zip timestamps)
if weights_digest(load_model("cartpole")) != results.network_record(SHIPPED)["weights_sha256"]:
    raise ValueError(f"the shipped model {model_file} is not the study's selected network "
                     f"(seed {SHIPPED}); ship it with `python -m carrl.study ship --run-dir RUN "
                     "--to carrl/data/models --force` and `carrl card cartpole --ship`")
if config.seed != SHIPPED:
    raise ValueError(f"CONFIGS['cartpole'].seed is {config.seed}, the selection says {SHIPPED}")
scalar_all = per_network(results.table, "scalar", PAPER_EPS)
by_recovery = scalar_all.dropna(subset=["recovery_paper"]).sort_values("recovery_paper")
others = [int(by_recovery["seed"].iloc[-1]), int(by_recovery["seed"].iloc[0])]
others = [s for s in dict.fromkeys(others) if s != SHIPPED]
# the table's rows recomputed from the shipped episodes: all of them (smoke: the shipped
# network's and the first other's; the unit tests recompute all)
table_seeds = [SHIPPED, others[0]] if mode == "smoke" else None
table_check = check_table(results, table_seeds)
rows_checked = table_check.rows
LIVE = {  # (evaluation seeds, episodes per seed) of the shipped network, then of the others
    "smoke": (((0,), 3), ((0,), 2)),
    "quick": (((0, 1), 20), ((0,), 10)),
    "full": ((protocol.seeds, protocol.episodes), ((0,), 20)),
}[mode]
checks = [replay(results, [SHIPPED], *LIVE[0], n_jobs=n_jobs, diagnosis=mode == "full"),
          replay(results, others[: 1 if mode == "smoke" else 2], *LIVE[1], n_jobs=n_jobs)]
verification = pd.concat(checks, ignore_index=True)
display(table(verification, {
    "seed": "network (seed)", "episodes": "episodes rerun", "eval_seeds": "evaluation seeds",
    "episodes_per_seed": "episodes per seed", "values": "values compared",
    "max_rel_diff": "largest relative difference", "near_ties": "near-tie decisions",
    "tie_divergent": "tie-divergent episodes", "differ": "mismatches",
    "diagnosis": "diagnosis recomputed"}).format("{:.1e}", subset=["largest relative difference"]))
display(Markdown(
    ("All " if table_seeds is None else f"For networks {table_seeds}: ")
    + f"{rows_checked} rows of the table ({table_check.values:,} values) recomputed from the "
    f"shipped episodes, and {int(verification['episodes'].sum())} episodes rerun live: rewards "
    f"exactly equal, floats within their rounding (largest relative difference "
    f"{max(table_check.max_rel_diff, verification['max_rel_diff'].max()):.1e}), "
    f"{int(verification['near_ties'].sum())} near-tie decisions, "
    f"{int(verification['tie_divergent'].sum())} tie-divergent episodes, no mismatch."))

# %% [markdown]
# ## The paper's three numbers
#
# The paper's column is labelled "paper" only where our parameters are its setting. "Networks"
# are the **eligible** ones: those that balance (clean validation reward >= 195, the selection
# rule's threshold; the paper's DQN scored 199); the population was fixed before the
# evaluation. Medians with their quartiles over networks.

# %%
paper_column = paper_label({"seeds": len(protocol.seeds), "episodes": protocol.episodes,
                            "sigma": protocol.sigma, "eps": PAPER_EPS,
                            "method": protocol.method, "p": math.inf,
                            "net_arch": tuple(config.net_arch)}, CARTPOLE_SETTING)
eligible = results.table[results.table["eligible"].astype(bool)]
scalar = per_network(eligible, "scalar", PAPER_EPS)
scaled = per_network(eligible, "scaled", PAPER_EPS)
long = recovery_table(eligible)
long_all = recovery_table(results.table)
by_point = results.table.set_index(["seed", "perturbation", "eps_kind", "eps"]).sort_index()


def point(seed: int, perturbation: str, eps: float, kind: str = "scalar") -> Estimate:
    row = by_point.loc[(seed, perturbation, kind, eps)]
    return Estimate(row["reward_mean"], row["reward_lo"], row["reward_hi"])


def spread(values: pd.Series) -> str:
    q25, q50, q75 = np.quantile(values.to_numpy(np.float64), [0.25, 0.5, 0.75])
    return f"{q50:.1f} [{q25:.1f}, {q75:.1f}]"


mine = {"nominal": point(SHIPPED, "none", 0.0), "noisy": point(SHIPPED, "uniform", 0.0),
        "carrl_paper": point(SHIPPED, "uniform", PAPER_EPS)}
three = pd.DataFrame({
    paper_column: [PAPER[k] for k in mine],
    f"shipped network (seed {SHIPPED}), mean [95 % CI]": [mine[k].text(digits=1) for k in mine],
    f"{len(scalar)} eligible networks, median [quartiles]": [spread(scalar[k]) for k in mine],
    f"all {len(scalar_all)} networks, median [quartiles]": [spread(scalar_all[k]) for k in mine],
}, index=["DQN, no noise", f"DQN, uniform noise σ = {protocol.sigma:g}",
          f"CARRL ε = {PAPER_EPS:g}, same noise"])
display(table(three, index=True))

# %%
fig = distribution_strip(scalar, SHIPPED, PAPER)
fig.axes[0].set_title(f"{len(scalar)} eligible networks, {len(protocol.seeds)} x "
                      f"{protocol.episodes} episodes per point", fontsize="medium")
save_figure(fig, out_dir, "06_cartpole_distribution")
fig

# %% [markdown]
# ## Reward under noise against ε, one line per network
#
# Left: the same ε on all four observations (the paper's). Right: the per-dimension ε of the
# paper's contribution (ii), `ε_i = ε · scale_i`, with `scale_i` proportional to observation
# i's standard deviation over the network's own nominal validation episodes, normalised so the
# four scales average 1 (the same mean radius as the scalar ε). ε = 0 is the nominal DQN under
# the noise; the red line is the shipped network.

# %%
fig = reward_vs_eps_per_network(long, SHIPPED, [(0.0, PAPER["noisy"], "paper: DQN"),
                                                (PAPER_EPS, PAPER["carrl_paper"], "paper: CARRL")])
save_figure(fig, out_dir, "06_cartpole_reward_vs_eps")
fig

# %%
frac = {kind: recovery_fraction(per_network(eligible, kind, PAPER_EPS)) for kind in
        ("scalar", "scaled")}
frac_best = recovery_fraction(scalar, "best_recovery")
medians = median_recovery(long)
shown = scalar[["seed", "nominal", "noisy", "best_eps", "best_carrl", "carrl_paper",
                "recovery_paper"]].merge(
    scaled[["seed", "carrl_paper", "recovery_paper"]], on="seed",
    suffixes=("", " (per-dim.)"))
NETWORK_LABELS = {"nominal": "DQN, no noise", "noisy": "DQN, noise", "best_eps": "best ε",
                  "best_carrl": "CARRL at best ε", "carrl_paper": f"CARRL ε = {PAPER_EPS:g}",
                  "recovery_paper": f"recovery at ε = {PAPER_EPS:g}",
                  "carrl_paper (per-dim.)": f"CARRL per-dim. ε = {PAPER_EPS:g}",
                  "recovery_paper (per-dim.)": f"recovery, per-dim. ε = {PAPER_EPS:g}"}
display(Markdown("Rewards are steps balanced per episode (mean over the episodes):"))
display(table(shown.set_index("seed").rename_axis("network (seed)"), NETWORK_LABELS,
              digits={"best ε": 2, **{v: 1 for k, v in NETWORK_LABELS.items()
                                       if "recovery" not in k and k != "best_eps"}},
              index=True))
display(table(medians.pivot(index="eps", columns="eps_kind", values="median")
              .rename(columns=lambda k: f"median recovery, {k} ε").rename_axis("ε"),
              index=True))
f = frac["scalar"]
display(Markdown(
    f"**CARRL at ε = {PAPER_EPS:g} recovers at least half of the noise loss for {f['k']} of "
    f"{f['n']} eligible networks** (share {f['fraction']:.2f}, 95 % Clopper-Pearson interval "
    f"[{f['ci'][0]:.2f}, {f['ci'][1]:.2f}]); with the per-dimension ε for {frac['scaled']['k']} "
    f"of {frac['scaled']['n']}; even at each network's best ε of the grid (chosen on the "
    f"evaluation episodes, so optimistic) for {frac_best['k']} of {frac_best['n']}. Recovery is "
    "(CARRL − noisy DQN) / (nominal − noisy DQN): 1 recovers the whole loss, below 0 CARRL is "
    "worse than no defense."))

# %% [markdown]
# ## Scalar against per-dimension ε
#
# One point per eligible network and ε: CARRL's gain over the noisy DQN (in steps) with the
# per-dimension ε against the scalar one (above the diagonal: the per-dimension ε does better;
# above 0: it beats the DQN).

# %%
fig = scalar_vs_scaled(long, EVAL_EPS)
save_figure(fig, out_dir, "06_cartpole_scalar_vs_scaled")
scale_columns = [c for c in eligible.columns if c.startswith("eps_scale_")]
scales = eligible.groupby("seed")[scale_columns].first()
display(table(scales.describe().loc[["mean", "min", "max"]]
              .rename(columns=lambda c: f"scale of {c.removeprefix('eps_scale_')}"), index=True))
pair = long[long["eps"] == PAPER_EPS].pivot(index="seed", columns="eps_kind", values="recovery")
difference = (pair["scaled"] - pair["scalar"]).dropna()
rng = np.random.default_rng(0)
boot = np.median(rng.choice(difference.to_numpy(), size=(4000, len(difference))), axis=1)
diff = Estimate(float(np.median(difference)), *np.percentile(boot, [2.5, 97.5]))
display(Markdown(
    f"The observations' scales differ by a factor of ~"
    f"{scales.mean().max() / scales.mean().min():.0f}: "
    f"{scales.mean().idxmin().removeprefix('eps_scale_').replace('_', ' ')} varies least, so "
    "the per-dimension ε puts the smallest radius on it and the largest on "
    f"{scales.mean().idxmax().removeprefix('eps_scale_').replace('_', ' ')}. "
    f"Median paired difference of recovery at ε = {PAPER_EPS:g} (per-dimension − scalar): "
    f"{diff.text(digits=3)} (bootstrap over networks)."))
fig

# %% [markdown]
# ## Diagnosis: does the action-sensitivity asymmetry explain who recovers?
#
# The hypothesis from one network: where one action's Q-value is much more input-sensitive than the
# other's and the action gap is small, CARRL's max-min rule acts as a near-constant push towards the
# less sensitive action and hurts. Per network, on the observations it acts on in noisy validation
# episodes (`carrl.study.diagnosis.noisy_states`): the asymmetry (larger over smaller mean L1
# input-gradient norm of the two Q-values), the median action gap, and how often CARRL at ε = 0.05
# switches the greedy action towards the less sensitive one. The same on clean (nominal) validation
# states is in the table. Spearman's ρ over the eligible networks with a Fisher-z interval; several
# columns are tested, so a single interval excluding 0 is weak evidence.

# %%
diagnoses = [("asymmetry_noisy", "asymmetry (noisy observations)"),
             ("action_gap_noisy", "median action gap (noisy observations)"),
             ("switch_to_less_sensitive", "CARRL's switches to the less sensitive action")]
fig = recovery_vs_diagnosis(scalar, diagnoses, shipped_seed=SHIPPED)
save_figure(fig, out_dir, "06_cartpole_diagnosis")
columns = ["asymmetry_noisy", "action_gap_noisy", "switch_rate", "switch_to_less_sensitive",
           "asymmetry", "action_gap"]
correlations = pd.DataFrame([
    {"eps": kind, **recovery_correlation(per_network(eligible, kind, PAPER_EPS), x)}
    for kind in ("scalar", "scaled") for x in columns])
correlations[["ci_lo", "ci_hi"]] = pd.DataFrame(correlations.pop("ci").tolist())
display(table(correlations.drop(columns=["y", "confidence"]), {
    "eps": "ε", "x": "compared with recovery", "n": "networks", "rho": "Spearman's ρ",
    "p": "p-value", "ci_lo": "ρ, 95 % CI low", "ci_hi": "ρ, 95 % CI high"}, digits=2))
strongest = correlations.loc[correlations["rho"].abs().idxmax()]
display(Markdown(
    f"The strongest rank correlation is with `{strongest['x']}` ({strongest['eps']} ε): ρ = "
    f"{strongest['rho']:.2f} [{strongest['ci_lo']:.2f}, {strongest['ci_hi']:.2f}]; "
    + ("positive: the networks whose CARRL switches go more often to the less sensitive "
       "action lose *less*, against the hypothesis' direction. "
       if strongest["x"] == "switch_to_less_sensitive" and strongest["rho"] > 0 else "")
    + f"With {len(correlations)} correlations tested, the chance that at least one interval "
    f"excludes 0 by chance alone is about {1 - 0.95 ** len(correlations):.0%} (were they "
    "independent)."))
fig

# %% [markdown]
# ## The paper's claims, computed

# %%
hypothesis = correlations[(correlations["eps"] == "scalar")
                          & (correlations["x"] == "asymmetry_noisy")].iloc[0]
rho = Estimate(hypothesis["rho"], hypothesis["ci_lo"], hypothesis["ci_hi"])
share = {kind: Estimate(frac[kind]["fraction"], *frac[kind]["ci"]) for kind in frac}
claims = [
    Claim.judged("Sec. 5.2", CARTPOLE_CLAIMS["nominal"],
                 f"{mine['nominal'].text(digits=1)} (paper {PAPER['nominal']:g})",
                 at_least(mine["nominal"], CARTPOLE_SOLVED, PAPER["carrl_paper"]),
                 "the shipped network's nominal reward"),
    Claim.judged("Sec. 5.2", CARTPOLE_CLAIMS["noise"],
                 f"{mine['noisy'].text(digits=1)} vs {mine['nominal'].text(digits=1)} (paper "
                 f"{PAPER['noisy']:g} vs {PAPER['nominal']:g})",
                 matches_paper(mine["noisy"], PAPER["noisy"], PAPER_PRECISION,
                               lower_than(mine["noisy"], mine["nominal"])),
                 "the shipped network under noise (its reward, and against its nominal reward)"),
    Claim.judged("Sec. 5.2", CARTPOLE_CLAIMS["carrl"],
                 f"{mine['carrl_paper'].text(digits=1)} vs {mine['noisy'].text(digits=1)} "
                 f"(paper {PAPER['carrl_paper']:g} vs {PAPER['noisy']:g})",
                 matches_paper(mine["carrl_paper"], PAPER["carrl_paper"], PAPER_PRECISION,
                               higher_than(mine["carrl_paper"], mine["noisy"])),
                 "the shipped network: CARRL at ε = 0.05 (its reward, and against the DQN, both "
                 "under noise)"),
    Claim.judged("Sec. 5.2", CARTPOLE_CLAIMS["generalize"],
                 f"{frac['scalar']['k']} of {frac['scalar']['n']} networks recover half the "
                 f"loss ({share['scalar'].text(digits=2)})",
                 holds_typically(share["scalar"], frac["scalar"]["k"],
                                 THRESHOLDS["typical"].reproduced),
                 "share of eligible networks where CARRL at ε = 0.05 recovers >= half of the "
                 "noise loss, Clopper-Pearson interval"),
    Claim.judged("Sec. 1 (ii)", CARTPOLE_CLAIMS["vector_eps"],
                 f"{frac['scaled']['k']} of {frac['scaled']['n']} networks recover half the "
                 f"loss ({share['scaled'].text(digits=2)}); median paired difference to scalar "
                 f"ε {diff.text(digits=3)}",
                 holds_typically(share["scaled"], frac["scaled"]["k"],
                                 THRESHOLDS["typical"].reproduced),
                 "share of eligible networks where the per-dimension ε = 0.05 recovers >= half "
                 "of the noise loss"),
    Claim.judged("ours", "(our hypothesis, not the paper's) the less a network's two Q-values "
                 "differ in input sensitivity, the more CARRL recovers",
                 f"Spearman ρ = {rho.text(digits=2)} (n = {int(hypothesis['n'])})",
                 rank_correlated(rho, negative=True, strong=THRESHOLDS["rank_strong"].reproduced),
                 "recovery at ε = 0.05 against the asymmetry on noisy observations, eligible "
                 "networks"),
]
display(Markdown(claims_markdown(claims, paper_column)))
at_paper = long[(long["eps_kind"] == "scalar") & (long["eps"] == PAPER_EPS)]
gain = at_paper["carrl"] - at_paper["noisy"]
above = at_paper[at_paper["carrl_lo"] > at_paper["noisy"]]  # interval above the DQN's mean
best_gain = scalar["best_carrl"] - scalar["noisy"]
k_half = frac["scalar"]["k"]
verdict = dict(zip(mine, (claim.verdict for claim in claims[:3]), strict=True))  # in order
display(Markdown(
    f"**The finding.** On the shipped network the paper's nominal number is "
    f"{verdict['nominal']} ({mine['nominal'].mean:.0f}; paper {PAPER['nominal']:g}), its drop "
    f"under noise {verdict['noisy']} ({mine['noisy'].mean:.0f}; paper {PAPER['noisy']:g}) and "
    f"CARRL's recovery {verdict['carrl_paper']} ({mine['carrl_paper'].mean:.0f}; paper "
    f"{PAPER['carrl_paper']:g}). Over the "
    f"{len(at_paper)} eligible networks, CARRL at ε = {PAPER_EPS:g} under the noise beats the "
    f"DQN on average for {int((gain > 0).sum())} (with its interval above the DQN's mean for "
    f"{len(above)}: seeds {sorted(int(s) for s in above['seed']) or 'none'}), recovers half "
    f"the loss for {k_half}, and the median network loses {-np.median(gain):.0f} steps to it. "
    f"At each network's best ε of the grid (optimistic) the median gain is "
    f"{np.median(best_gain):+.1f} steps, the largest {best_gain.max():+.1f}. "
    + ("The paper's CartPole effect does not appear in this population: at most a small gain "
       "for a few networks." if k_half == 0 else
       f"The paper's effect holds for {k_half} of {frac['scalar']['n']} networks only.")))
free = eligible[(eligible["perturbation"] == "none") & (eligible["eps_kind"] == "scalar")]
free = free.pivot(index="seed", columns="eps", values="reward_mean")
display(Markdown(
    f"Without noise, CARRL at ε = {PAPER_EPS:g} keeps a mean of at least 199.5 steps for "
    f"{int((free[PAPER_EPS] >= 199.5).sum())} of {len(free)} eligible networks (median "
    f"{free[PAPER_EPS].median():.1f}; at ε = 0.1: {free[0.1].median():.1f}): CARRL's caution "
    f"costs the other {int((free[PAPER_EPS] < 199.5).sum())} reward even where there is no noise "
    "to defend against."))

# %%
record = write_record(out_dir, "06_cartpole", {
    "mode": mode,
    "paper": PAPER,
    "paper_column": paper_column,
    "protocol": protocol.record(),
    "selected_seed": SHIPPED,
    "shipped": {k: {"mean": v.mean, "lo": v.lo, "hi": v.hi} for k, v in mine.items()},
    "verification": verification,
    "rows_checked": rows_checked,
    "n_networks": len(scalar_all),
    "n_eligible": len(scalar),
    "networks": shown.replace({np.nan: None}),
    "recovers_half": frac,
    "recovers_half_best_eps": frac_best,
    "median_recovery": medians,
    "scaled_minus_scalar": {"mean": diff.mean, "lo": diff.lo, "hi": diff.hi},
    "correlations": correlations.replace({np.nan: None}),
    "carrl_without_noise": free.reset_index().rename(columns=str),
}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`06_cartpole.json <records/06_cartpole.json>`.
