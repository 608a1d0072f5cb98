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
# The paper's main result. A sensor error moves the other agent's *sensed position*: either the
# targeted fast gradient sign attack FGST on the nominal network (magnitude `eps_adv`: the
# sensed position is pushed to the corner of the `eps_adv` box that makes the nominally worst
# action look best) or uniform noise `U[-sigma, sigma]` on each coordinate. CARRL with
# robustness radius ε acts on certified lower bounds of the Q-values over the ε-box around what
# it observes; ε = 0 is the nominal DQN. Reward is the sparse episode reward: +1 at the goal,
# -0.25 on collision, 0 on a timeout.
#
# **Protocol** (`carrl.paper.protocol`, the paper's Sec. 5.1 in `full` mode): every point averages
# 5 seeds x 100 episodes of the paper's own test cases (seed file k, its first 100 cases in
# order), the other agent's policy cycling with the case index over static, non-cooperative,
# ORCA and GA3C-CADRL; the same episodes at every point (common random numbers).
# **Bounds: Fast-Lin** (the paper's relaxation, eqs. 2-3 and 6-10) on an L∞ ball, for every
# figure and
# claim on this page unless a section says otherwise; CROWN (our extension) and PGD (ours) have
# their own sections.
#
# **What is perturbed** (`carrl.domains.collision_avoidance.SENSED_POSITION`): the other agent's
# ego-frame position `p_par, p_orth`; the surface gap `dist_to_other` that the observation derives
# from it is recomputed from the moved position, so every observation is one a real sensor could
# produce. CARRL's box covers it: ε on `p_par, p_orth` and √2 ε on the gap (the gap moves by at most
# the position error's Euclidean length).

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (minutes) or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
opponent: str = "mixed"  # "mixed" (the paper's cycle), "static", "noncoop", "orca" or "ga3c"
n_jobs: int = 2  # joblib workers for the sweeps (1: in this process)

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import math

import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.domains.collision_avoidance import MIXED_CYCLE, PAPER_LITERAL, SENSED_POSITION
from carrl.experiments.stats import summarize
from carrl.experiments.sweep import sweep
from carrl.figures import interval_table, save_figure, table
from carrl.paper.claims import Claim, claims_markdown, differs_beyond_chance, write_record
from carrl.paper.figures import robustness_vs_eps
from carrl.paper.protocol import (
    CLAIMS,
    check_mode,
    fig3_config,
    grid,
    paper_label,
    with_unperturbed,
)
from carrl.paper.robustness_claims import best_row, fig3_claims, point
from carrl.training.train import CONFIGS

check_mode(mode)
torch.set_num_threads(1)
GRID = grid(mode)
POINT = ["perturbation", "magnitude", "eps"]
config = fig3_config(mode, model_name, opponent=opponent)
df = sweep(config, n_jobs=n_jobs, progress=False)
summary = with_unperturbed(summarize(df))
summary_nb = with_unperturbed(summarize(df[~df["blocked"]]))
blocked = df.groupby(POINT)["blocked"].sum()
per_point = df.groupby(POINT).size()
setting = {"model": model_name, "seeds": len(GRID.seeds), "episodes": GRID.episodes,
           "opponent": opponent, "method": config.method, "cases": "paper"}
paper_column = paper_label({**setting, "sensor": SENSED_POSITION.name})
display(Markdown(
    f"{len(df):,} episodes ({mode} mode): {len(GRID.eps)} values of ε x "
    f"{len(config.perturbations)} perturbations (none, FGST {list(GRID.fgst)} m, noise "
    f"{list(GRID.uniform)} m) x {len(GRID.seeds)} seeds x {GRID.episodes} episodes. "
    "Opponents: " + (", ".join(MIXED_CYCLE) + " by case index" if opponent == "mixed"
                     else opponent) + f". Bounds: {config.method}. "
    f"In every point, **{int(blocked.max())} of {int(per_point.max())}** episodes put a static "
    "other agent on (or within both radii of) the RL agent's goal, where no policy can arrive "
    "(column `blocked`); they are kept, as in the paper's evaluation, and the tables below also "
    "give the numbers without them."))

# %% [markdown]
# ## Fig. 3: collisions and reward vs ε (Fast-Lin)
#
# (a, b) under the FGST attack, (c, d) under uniform noise, one line per magnitude (the
# magnitude-0 line of both rows is the unperturbed sweep); error bars are 95 % bootstrap
# intervals of the mean over episodes (lines are shifted slightly sideways so that their bars
# stay visible).

# %%
fig = robustness_vs_eps(summary, ("fgst", "uniform"), ("collided", "reward"))
save_figure(fig, out_dir, "03_fig3_robustness_vs_eps")
fig


# %% [markdown]
# ## Key numbers, with and without the blocked episodes
#
# For the unperturbed sweep and the magnitudes the paper names: the nominal DQN (ε = 0), CARRL
# at the reward-maximising ε of the grid ("best ε"), and at the largest ε of the grid.

# %%
NAMED = [("none", 0.0)] + [("fgst", m) for m in GRID.named_fgst] + \
    [("uniform", m) for m in GRID.named_uniform]
EPS_MAX = max(GRID.eps)


def key_numbers(s: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for kind, m in NAMED:
        nominal, best, last = point(s, kind, m, 0.0), best_row(s, kind, m), \
            point(s, kind, m, EPS_MAX)
        rows.append({"perturbation": kind, "magnitude (m)": m, "n": int(nominal["n"]),
                     "collisions % (ε=0)": 100 * nominal["collided_mean"],
                     "best ε (m)": best["eps"],
                     "collisions % (best ε)": 100 * best["collided_mean"],
                     f"collisions % (ε={EPS_MAX:g})": 100 * last["collided_mean"],
                     "reward (ε=0)": nominal["reward_mean"],
                     "reward (best ε)": best["reward_mean"],
                     f"reward (ε={EPS_MAX:g})": last["reward_mean"],
                     f"timeouts % (ε={EPS_MAX:g})": 100 * last["timed_out_mean"]})
    return pd.DataFrame(rows)


numbers_all = key_numbers(summary).assign(episodes="all")
numbers_nb = key_numbers(summary_nb).assign(episodes="without blocked")
key_table = pd.concat([numbers_all, numbers_nb]).set_index(
    ["episodes", "perturbation", "magnitude (m)"])
display(table(key_table, digits={c: 1 if "%" in c else 2 if "ε" in c else 3
                                 for c in key_table.columns}, index=True))


# %% [markdown]
# ## The paper's claims, computed
#
# Each claim is decided by the rule in its row (`carrl.paper.robustness_claims.fig3_claims`), on
# all episodes (as the paper counted them); the last column applies the same rule without the
# blocked episodes. "Best ε" is the reward-maximising ε of the grid, the paper's `eps_best`
# (Fig. 4), **chosen on one half of the episodes and judged on the other, then the other way
# round** (two-fold cross-fitting; the halves are alternating blocks of four, one turn of the
# opponent cycle, so both meet every opponent equally often): every episode is judged once, at the
# ε chosen without it. Chosen and judged on the same episodes, "the reward rises at the best ε"
# could only fail where ε = 0 is itself the best. The changes it is judged by (from ε = 0 to the
# best ε, from the best ε to the largest) are **paired by episode** (every point plays the same
# episodes), with paired 95 % bootstrap intervals; the two choices are shown as "a / b m" where
# they differ, and the in-sample best ε (chosen on all episodes, as in the key numbers above)
# beside them. The claim that the defense matters most under strong
# perturbations compares the *non-zero* magnitudes only (magnitude 0 gains nothing by definition)
# and is judged at the strongest one of our grid (the paper names 0.23 m and 0.55 m; our FGST grid
# goes on to 0.3 m). "CARRL only marginally reduces the reward under no perturbations" has no
# threshold of its own: the reward CARRL gives up at ε = 0.1 m (unperturbed, paired by episode)
# must lie below what the same paragraph calls drastic, the nominal DQN's reward loss under each
# strongest perturbation (paired by episode too).

# %%
claims = fig3_claims(df, GRID)
unblocked = df[~df["blocked"]]
claims_nb = fig3_claims(unblocked, GRID)
display(Markdown(claims_markdown(
    claims, paper_column, {"verdict without blocked": [c.verdict for c in claims_nb]})
    + ("" if mode == "full" else f"\n\n({mode} mode: few episodes per point, so wide "
       "intervals; the paper's protocol is `mode = \"full\"`.)")))

# %% [markdown]
# ## The paper-literal column: ε on the position only
#
# The paper: "ε is here non-zero for position and zero for other inputs". Taken literally, the
# ball leaves the gap `dist_to_other` as sensed, although the perturbation moves it with the
# position (`carrl.domains.collision_avoidance.PAPER_LITERAL`): the same sweep, every ε of the
# grid, with that ball, and the same claims by the same rules. Only this column is the paper's
# setting; ours (above) covers the gap by √2 ε, which the literal ball misses, so its bounds
# certify nothing where the gap moved. At ε = 0 both are the nominal DQN (checked, episode by
# episode).

# %%
literal = sweep(fig3_config(mode, model_name, opponent=opponent, sensor=PAPER_LITERAL.name),
                n_jobs=n_jobs, progress=False)
summary_literal = with_unperturbed(summarize(literal))
nominal_rows = [f[f["eps"] == 0].sort_values([*POINT, "seed", "episode"]).reset_index(drop=True)
                for f in (df, literal)]
literal_nominal_same = all(nominal_rows[0][c].equals(nominal_rows[1][c])
                           for c in ("collided", "reached_goal", "steps", "reward"))
if not literal_nominal_same:
    raise RuntimeError("at eps = 0 the paper-literal sweep must repeat the nominal episodes")
fig = robustness_vs_eps(summary_literal, ("fgst", "uniform"), ("collided", "reward"))
save_figure(fig, out_dir, "03_fig3_paper_literal")
fig

# %%
literal_numbers = key_numbers(summary_literal).set_index(["perturbation", "magnitude (m)"])
display(table(literal_numbers, digits={c: 1 if "%" in c else 2 if "ε" in c else 3
                                       for c in literal_numbers.columns}, index=True))
claims_literal = fig3_claims(literal, GRID)
display(Markdown(claims_markdown(
    claims_literal, paper_label({**setting, "sensor": PAPER_LITERAL.name}),
    {"verdict, our ball (above)": [c.verdict for c in claims]})))

# %% [markdown]
# ## Our extension: CROWN bounds beside Fast-Lin
#
# CROWN (Zhang et al. 2018) chooses the lower slope of every unstable ReLU adaptively instead
# of Fast-Lin's fixed `u / (u - l)`; its bounds are usually tighter. Does that change the
# collision curves? The same episodes at the paper's named magnitudes, Fast-Lin vs CROWN:
# per point the difference in collisions (percentage points, paired by episode, 95 % interval)
# and how many episodes end differently.

# %%
crown_config = fig3_config(mode, model_name, opponent=opponent, method="crown",
                           perturbations=GRID.named_perturbations())
df_crown = sweep(crown_config, n_jobs=n_jobs, progress=False)
paired = df_crown.merge(df, on=[*POINT, "seed", "episode"], suffixes=("_crown", "_fastlin"))
if len(paired) != len(df_crown):
    raise RuntimeError("the CROWN sweep's episodes are not a subset of the Fast-Lin sweep's")
paired["diff"] = paired["collided_crown"].astype(float) - paired["collided_fastlin"]
paired["changed"] = ((paired["collided_crown"] != paired["collided_fastlin"])
                     | (paired["reached_goal_crown"] != paired["reached_goal_fastlin"]))
crown_summary = summarize(paired, by=POINT, metrics=("diff", "changed", "collided_fastlin",
                                                     "collided_crown"))
crown_table = pd.DataFrame({
    "perturbation": crown_summary["perturbation"],
    "magnitude (m)": crown_summary["magnitude"],
    "ε (m)": crown_summary["eps"],
    "collisions % Fast-Lin": 100 * crown_summary["collided_fastlin_mean"],
    "collisions % CROWN": 100 * crown_summary["collided_crown_mean"],
    "CROWN - Fast-Lin (pp)": 100 * crown_summary["diff_mean"],
    "interval (pp)": [f"[{100 * lo:.1f}, {100 * hi:.1f}]" for lo, hi in
                      zip(crown_summary["diff_lo"], crown_summary["diff_hi"], strict=True)],
    "episodes ending differently %": 100 * crown_summary["changed_mean"],
})
display(table(crown_table.pivot_table(index="ε (m)", columns=["perturbation", "magnitude (m)"],
                                      values="CROWN - Fast-Lin (pp)"),
              digits={"ε (m)": 2}, index=True).format(precision=1, na_rep="–"))
separated = crown_summary[(crown_summary["diff_lo"] > 0) | (crown_summary["diff_hi"] < 0)]
by_chance = math.ceil(0.05 * len(crown_summary))  # 95 % intervals: 1 in 20 excludes 0 by chance
nominal_same = bool((paired.loc[paired["eps"] == 0, "diff"] == 0).all())
display(Markdown(
    f"Over {len(crown_summary)} points, the largest difference in collisions is "
    f"**{100 * crown_summary['diff_mean'].abs().max():.1f} percentage points**; "
    f"**{len(separated)}** points have a paired interval that excludes 0 (listed below; about "
    f"{by_chance} would by chance alone); {100 * paired['changed'].mean():.1f} % of the "
    f"episodes end differently overall (at ε = 0 both are the nominal DQN: identical episodes: "
    f"{nominal_same}). "
    + ("CROWN does not change the collision curves beyond what chance gives."
       if len(separated) <= by_chance else
       "CROWN changes the collision curves at more points than chance would.")))
if len(separated):
    display(table(crown_table.loc[separated.index], digits={
        c: 1 if "%" in c or "pp" in c else 2 for c in crown_table.select_dtypes("number").columns}))

# %% [markdown]
# ## Fig. 1's contrast: CARRL vs inflating the other agent's radius
#
# Fig. 1's caption: CARRL "is different from simply inflating the obstacle radius, since the
# action values contain information about environment dynamics". That simple defence, run on
# the same episodes at the named magnitudes and every ε
# (`carrl.domains.collision_avoidance.inflate_radius`): the nominal DQN shown the other agent
# larger by the most its sensed position can be off (√2 ε, what CARRL's ball puts on the gap),
# the gap shrunk by as much. Differences are inflated minus CARRL, paired by episode. The rule:
# the two differ if more points than chance gives (binomial at 5 %) have a paired reward
# interval that excludes 0; at ε = 0 both are the nominal DQN (checked, episode by episode).

# %%
inflated = sweep(fig3_config(mode, model_name, opponent=opponent,
                             perturbations=GRID.named_perturbations())
                 .replace(defense="inflated-radius"), n_jobs=n_jobs, progress=False)
contrast = inflated.merge(df, on=[*POINT, "seed", "episode"], suffixes=("_inflated", "_carrl"))
if len(contrast) != len(inflated):
    raise RuntimeError("the inflated-radius episodes are not a subset of the Fig. 3 sweep's")
for metric in ("collided", "reward"):
    for side in ("inflated", "carrl"):
        contrast[f"{metric}_{side}"] = contrast[f"{metric}_{side}"].astype(float)
    contrast[f"{metric}_diff"] = contrast[f"{metric}_inflated"] - contrast[f"{metric}_carrl"]
contrast["ends differently"] = (contrast["steps_inflated"] != contrast["steps_carrl"]) | (
    contrast["collided_diff"] != 0) | (contrast["reached_goal_inflated"]
                                       != contrast["reached_goal_carrl"])
at_zero = contrast[contrast["eps"] == 0]
inflated_nominal_same = bool(not at_zero["ends differently"].any()
                             and (at_zero["reward_diff"] == 0).all())
if not inflated_nominal_same:
    raise RuntimeError("at eps = 0 the inflated-radius policy must be the nominal DQN")
contrast_summary = summarize(contrast, by=POINT, metrics=(
    "collided_carrl", "collided_inflated", "collided_diff", "reward_carrl", "reward_inflated",
    "reward_diff", "ends differently"))
display(table(interval_table(contrast_summary, POINT, [
    "collided_carrl", "collided_inflated", "reward_carrl", "reward_inflated", "reward_diff"],
    labels={"collided_carrl": ("collisions % CARRL", 100.0),
            "collided_inflated": ("collisions % inflated radius", 100.0),
            "reward_carrl": ("reward CARRL", 1.0), "reward_inflated": ("reward inflated", 1.0),
            "reward_diff": ("reward, inflated - CARRL", 1.0)}),
    labels={"magnitude": "magnitude (m)", "eps": "ε (m)"},
    digits={"ε (m)": 3, "magnitude (m)": 2, "collisions % CARRL": 1,
            "collisions % inflated radius": 1}))
robust_points = contrast_summary[contrast_summary["eps"] > 0]
reward_separated = robust_points[(robust_points["reward_diff_lo"] > 0)
                                 | (robust_points["reward_diff_hi"] < 0)]
inflate_judgement = differs_beyond_chance(len(reward_separated), len(robust_points))
inflated_better = int((reward_separated["reward_diff_mean"] > 0).sum())
ends_differently = 100 * contrast.loc[contrast["eps"] > 0, "ends differently"].mean()
inflate_claim = Claim.judged(
    "Fig. 1", CLAIMS["fig1_inflate"],
    f"{len(reward_separated)} of {len(robust_points)} points (ε > 0) with a paired reward "
    f"interval excluding 0 (inflated better at {inflated_better}, CARRL better at "
    f"{len(reward_separated) - inflated_better}); {ends_differently:.1f} % of the episodes "
    "end differently",
    inflate_judgement, "CARRL vs the inflated-radius DQN, paired by episode, at ε > 0")
display(Markdown(claims_markdown([inflate_claim], paper_column)))

# %% [markdown]
# ## Beyond the paper: PGD (Fast-Lin)
#
# The peers (SA-DQN, RADIAL-RL, WocaR-RL) evaluate against projected gradient descent: FGST's
# targeted loss, iterated (10 steps) and projected onto the `eps_adv` box of the position
# error, through the same sensor model; a stronger attack than FGST's single step. At the
# paper's named FGST magnitudes:

# %%
pgd_config = fig3_config(mode, model_name, opponent=opponent,
                         perturbations={"pgd": list(GRID.named_fgst)})
df_pgd = sweep(pgd_config, n_jobs=n_jobs, progress=False)
summary_pgd = summarize(df_pgd)
fig = robustness_vs_eps(pd.concat([summary_pgd, with_unperturbed(summary, ("pgd",))
                                   .query("perturbation == 'pgd'")]),
                        ("pgd",), ("collided", "reward"))
save_figure(fig, out_dir, "03_pgd_robustness_vs_eps")
fig

# %%
attack_rows = []
for m in GRID.named_fgst:
    for kind, s in (("fgst", summary), ("pgd", summary_pgd)):
        nominal, best = point(s, kind, m, 0.0), best_row(s, kind, m)
        attack_rows.append({"attack": kind, "eps_adv (m)": m,
                            "collisions % (ε=0)": 100 * nominal["collided_mean"],
                            "best ε (m)": best["eps"],
                            "collisions % (best ε)": 100 * best["collided_mean"],
                            "reward (ε=0)": nominal["reward_mean"],
                            "reward (best ε)": best["reward_mean"]})
attacks = pd.DataFrame(attack_rows).set_index(["eps_adv (m)", "attack"])
display(table(attacks, digits={c: 1 if "%" in c else 2 if "ε" in c else 3
                               for c in attacks.columns}, index=True))

# %% [markdown]
# ## Why the gap moves with the position: other sensor models (comparison only)
#
# **Not the default.** The same sweep (Fast-Lin) at the strongest named magnitudes with two
# other conventions: `position-only` moves `p_par, p_orth` and leaves the gap true (an
# observation no sensor could produce: the gap tells the network the true distance; CARRL's ε
# on the two coordinates only), and `independent-gap` moves the gap by its own, independent
# error (CARRL's ε on all three). Collisions in %:

# %%
strongest = {kind: [m] for kind, m in GRID.strongest.items()}
sensor_frames = {"sensed-position (default)": df[
    df["eps"].isin(GRID.comparison_eps)
    & df[["perturbation", "magnitude"]].apply(tuple, axis=1).isin(
        [(k, m[0]) for k, m in strongest.items()])]}
for sensor in ("position-only", "independent-gap"):
    sensor_frames[sensor] = sweep(
        fig3_config(mode, model_name, opponent=opponent, sensor=sensor, perturbations=strongest,
                    eps=GRID.comparison_eps), n_jobs=n_jobs, progress=False)
sensor_rows = [
    {"sensor model": name, "perturbation": f"{kind} {magnitude:g} m", "ε (m)": eps,
     "collisions %": 100 * collided}
    for name, frame in sensor_frames.items()
    for kind, magnitude, eps, collided in summarize(frame)[
        ["perturbation", "magnitude", "eps", "collided_mean"]].itertuples(index=False)
]
sensor_table = pd.DataFrame(sensor_rows)
display(table(sensor_table.pivot_table(index="ε (m)", columns=["perturbation", "sensor model"],
                                       values="collisions %"),
              digits={"ε (m)": 2}, index=True).format(precision=1, na_rep="–"))

# %% [markdown]
# ## The ORCA agent's time horizon: 1 s here, 5 s in training (a deviation, measured)
#
# Every page evaluates against an ORCA agent with a 1 s time horizon, the reference environment's
# when the paper's network was trained; the shipped network was trained, and its checkpoint
# chosen, against the 5 s horizon of its training configuration. Here the same episodes without
# perturbation and at the strongest perturbations, at the ε of the comparison above, are played
# once more with the ORCA agent at the training's horizon. Only the episodes that meet ORCA (one
# in four) can change; the page checks that every other episode ends exactly as before.
# Differences are 5 s minus 1 s, paired by episode, with 95 % intervals.

# %%
TRAINING_HORIZON = CONFIGS["collision-avoidance"].env_kwargs["orca_time_horizon"]
horizon_points = {"none": [0.0], **strongest}
at_training_horizon = sweep(
    fig3_config(mode, model_name, opponent=opponent, perturbations=horizon_points,
                eps=GRID.comparison_eps, orca_time_horizon=TRAINING_HORIZON),
    n_jobs=n_jobs, progress=False)
horizon = at_training_horizon.merge(df, on=[*POINT, "seed", "episode"], suffixes=("_5s", "_1s"))
if len(horizon) != len(at_training_horizon):
    raise RuntimeError("the 5 s sweep's episodes are not a subset of the Fig. 3 sweep's")
ENDINGS = ("collided", "reached_goal", "timed_out", "steps")
others = horizon[horizon["opponent_1s"] != "orca"]
non_orca_identical = all((others[f"{c}_5s"] == others[f"{c}_1s"]).all() for c in ENDINGS)
if not non_orca_identical:
    raise RuntimeError("episodes that never meet ORCA changed with ORCA's time horizon")
for metric in ("collided", "reward"):
    for side in ("1s", "5s"):
        horizon[f"{metric}_{side}"] = horizon[f"{metric}_{side}"].astype(float)
    horizon[f"{metric}_diff"] = horizon[f"{metric}_5s"] - horizon[f"{metric}_1s"]
meeting_orca = horizon[horizon["opponent_1s"] == "orca"]
horizon_summary = pd.concat([
    summarize(frame, by=POINT, metrics=("collided_1s", "collided_5s", "collided_diff",
                                        "reward_1s", "reward_5s", "reward_diff"))
    .assign(episodes=name)
    for name, frame in (("all", horizon), ("meeting ORCA", meeting_orca))
])
display(table(interval_table(horizon_summary, ["episodes", *POINT], [
    "collided_1s", "collided_5s", "collided_diff", "reward_diff"], labels={
        "collided_1s": ("collisions % (1 s)", 100.0), "collided_5s": ("collisions % (5 s)", 100.0),
        "collided_diff": ("5 s - 1 s (pp)", 100.0), "reward_diff": ("reward, 5 s - 1 s", 1.0)}),
    labels={"magnitude": "magnitude (m)", "eps": "ε (m)"},
    digits={"ε (m)": 2, "magnitude (m)": 2, "collisions % (1 s)": 1, "collisions % (5 s)": 1,
            "5 s - 1 s (pp)": 1}))
over_all = horizon_summary[horizon_summary["episodes"] == "all"]
changed = over_all[(over_all["collided_diff_lo"] > 0) | (over_all["collided_diff_hi"] < 0)]
display(Markdown(
    f"{len(others):,} episodes that never meet ORCA end identically (checked). The largest "
    f"change in collisions over all episodes is **"
    f"{100 * over_all['collided_diff_mean'].abs().max():.1f} percentage points**; "
    f"{len(changed)} of {len(over_all)} points have a paired interval that excludes 0."))

# %%
record = write_record(out_dir, "03_robustness_vs_eps", {
    "mode": mode,
    "method": config.method,
    "grid": {"eps": GRID.eps, "fgst": GRID.fgst, "uniform": GRID.uniform,
             "seeds": GRID.seeds, "episodes": GRID.episodes},
    "episodes": len(df),
    "blocked_per_point": int(blocked.max()),
    "episodes_per_point": int(per_point.max()),
    "curves": summary[[*POINT, "n", "collided_mean", "collided_lo", "collided_hi",
                       "reward_mean", "reward_lo", "reward_hi", "timed_out_mean"]],
    "curves_without_blocked": summary_nb[[*POINT, "n", "collided_mean", "reward_mean"]],
    "key_numbers": key_table.reset_index(),
    "crown_vs_fastlin": crown_summary[[*POINT, "n", "collided_fastlin_mean",
                                       "collided_crown_mean", "diff_mean", "diff_lo", "diff_hi",
                                       "changed_mean"]],
    "crown_nominal_identical": nominal_same,
    "attacks": attacks.reset_index(),
    "inflated_radius": {"nominal_identical": inflated_nominal_same,
                        "points": contrast_summary[[*POINT, "n", "collided_carrl_mean",
                                                    "collided_inflated_mean", "reward_diff_mean",
                                                    "reward_diff_lo", "reward_diff_hi",
                                                    "ends differently_mean"]],
                        "claim": {"verdict": inflate_claim.verdict, "ours": inflate_claim.ours,
                                  "rule": inflate_claim.rule}},
    "sensor_models": sensor_table,
    "orca_horizon": {"training_s": TRAINING_HORIZON, "non_orca_identical": non_orca_identical,
                     "points": horizon_summary[["episodes", *POINT, "n", "collided_1s_mean",
                                                "collided_5s_mean", "collided_diff_mean",
                                                "collided_diff_lo", "collided_diff_hi",
                                                "reward_diff_mean"]]},
    "claims_without_blocked": [c.verdict for c in claims_nb],
    "paper_literal": {"nominal_identical": literal_nominal_same,
                      "curves": summary_literal[[*POINT, "n", "collided_mean", "reward_mean"]],
                      "key_numbers": literal_numbers.reset_index(),
                      "claims": [{"verdict": c.verdict, "ours": c.ours} for c in claims_literal]},
    "paper_column": paper_column,
}, claims)

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`03_robustness_vs_eps.json <records/03_robustness_vs_eps.json>`.
