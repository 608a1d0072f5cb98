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
# # How much can CARRL's choice give up? A certificate per decision
#
# *Beyond the paper (ours).* The journal version of the paper adds "a certificate of solution
# quality"; we do not have its text, so the definitions here are ours, derived on the method
# page ("A certificate of solution quality"). CARRL takes `a_c = argmax_a L(a)`, where
# `L(a) <= Q(s, a) <= U(a)` for every state `s` in the ε-ball around the observation. Since the
# true state is in the ball, what the choice can lose against the best action `a*` there is
# bounded:
#
# - **independent certificate** `max_a U(a) - max_a L(a)` (free: the bounds CARRL already has);
# - **joint certificate** `max(0, max_{b != a_c} min(U(b) - L(a_c), -M_L(a_c, b)))`, with
#   `M_L(a_c, b)` a lower bound of `Q(a_c) - Q(b)` over the ball from *one* relaxation of the
#   difference (the spec rows `e_{a_c} - e_b` folded into the last layer,
#   `carrl.certify.margins`), so that the two Q-values cannot take their worst cases at different
#   states. It costs one more back-substitution per decision.
#
# Both are 0 where the choice is certified (no state in the ball makes another action better).
# Units: Q-values, the DQN's expected discounted return (the episode reward is +1 at the goal,
# -0.25 on collision). The ball is the sensed-position model's (ε on `p_par, p_orth`, √2 ε on the
# gap), as on the Fig. 3 page.

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (a minute) or "full" (the paper's protocol)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
n_jobs: int = 2  # joblib workers (the sweeps, the exact programs; smoke mode: in-process)
seed: int = 0  # the paper's seed file (0-4) of the episodes the decisions come from

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]

import time

import joblib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.certify.ball import Ball
from carrl.certify.exact import exact_differences
from carrl.certify.network import q_network
from carrl.domains.collision_avoidance import SENSED_POSITION, paper_cases
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.experiments.sweep import sweep
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import write_record
from carrl.paper.protocol import check_mode, fig3_config, grid
from carrl.policy import CARRLPolicy, solution_certificate
from carrl.threats.perturbations import UniformNoise
from carrl.threats.suboptimality import worst_differences

check_mode(mode)
torch.set_num_threads(1)
GRID = grid(mode)
net = q_network(load_model(model_name))
METHODS = {"fast-lin": "Fast-Lin (paper)", "crown": "CROWN (ours)"}
n_actions = int(net[-1].out_features)
MILP_FEASIBILITY = 1e-6  # HiGHS's feasibility tolerances: how far an MILP optimum may be off
n_cases = {"smoke": 4, "quick": 12, "full": 16}[mode]
exact_eps = {"smoke": [0.1], "quick": [0.05, 0.1], "full": [0.05, 0.1, 0.2]}[mode]
n_exact = {"smoke": 1, "quick": 3, "full": 4}[mode]
workers = 1 if mode == "smoke" else n_jobs  # smoke: starting workers costs more than it saves

# %% [markdown]
# ## Along the Fig. 3 episodes
#
# The Fig. 3 sweep records each episode's mean and largest certificate (independent kind):
# these are its rows, all `seeds x episodes` per point (the sweep cache of the Fig. 3 page,
# not rerun), for Fast-Lin over the whole grid and CROWN at the paper's named magnitudes.
# Per ε: the median over episodes of the per-episode mean certificate, with its 10-90 %
# range across episodes.

# %%
frames = {
    "fast-lin": sweep(fig3_config(mode, model_name), n_jobs=workers, progress=False),
    "crown": sweep(fig3_config(mode, model_name, method="crown",
                               perturbations=GRID.named_perturbations()),
                   n_jobs=workers, progress=False),
}
rows = pd.concat([df.assign(method=m) for m, df in frames.items()], ignore_index=True)
POINT = ["method", "perturbation", "magnitude", "eps"]
distribution = rows.groupby(POINT).agg(
    n=("certificate_mean", "size"),
    median_mean=("certificate_mean", "median"),
    p10_mean=("certificate_mean", lambda x: float(np.quantile(x, 0.1))),
    p90_mean=("certificate_mean", lambda x: float(np.quantile(x, 0.9))),
    median_max=("certificate_max", "median"),
    max_max=("certificate_max", "max"),
    collided=("collided", "mean"),
    reward=("reward", "mean")).reset_index()
if distribution.loc[distribution["eps"] == 0, "max_max"].max() > 1e-9:
    raise AssertionError("a nominal (eps = 0) decision carries a certificate: a near tie?")
SHOWN = [("none", 0.0), ("fgst", GRID.strongest["fgst"]), ("uniform", GRID.strongest["uniform"])]
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
for ax, (method, label) in zip(axes, METHODS.items(), strict=True):
    for kind, magnitude in SHOWN:
        part = distribution[(distribution["method"] == method)
                            & (distribution["perturbation"] == kind)
                            & (distribution["magnitude"] == magnitude)]
        name = "unperturbed" if kind == "none" else f"{kind} {magnitude:g} m"
        line, = ax.plot(part["eps"], part["median_mean"], marker="o", label=name)
        ax.fill_between(part["eps"], part["p10_mean"], part["p90_mean"], alpha=0.15,
                        color=line.get_color())
    ax.set_title(label, fontsize=12)
    ax.set_xlabel("ε (m)", fontsize=12)
axes[0].set_ylabel("per-episode mean certificate (Q)", fontsize=12)
axes[0].legend(fontsize=10)
fig.tight_layout()
save_figure(fig, out_dir, "11_certificate_vs_eps")
fig

# %%
shown = distribution[distribution["eps"] > 0].assign(
    point=lambda d: [("unperturbed" if k == "none" else f"{k} {m:g}")
                     for k, m in zip(d["perturbation"], d["magnitude"], strict=True)])
shown = shown[[(k, m) in SHOWN for k, m in zip(shown["perturbation"], shown["magnitude"],
                                                strict=True)]]
display(table(shown.pivot_table(index="eps", columns=["method", "point"],
                                values="median_mean").rename_axis("ε (m)"), digits=3,
              index=True))

# %% [markdown]
# ## What the certificate says about what happened
#
# A certificate bounds the value of one decision, not the episode's outcome; still, an episode
# whose decisions could each give up much should end worse more often. Per method, over every
# episode with ε > 0: the mean certificate by outcome, and the probability that a collided
# episode had a larger largest certificate than one that did not collide (the area under the
# ROC curve, 0.5 = no relation), with the rank correlation between the mean certificate and the
# reward lost against reaching the goal (`1 - reward`).

# %%
def auc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """P(X > Y) + P(X = Y) / 2 for X from ``positive``, Y from ``negative`` (None if empty)."""
    if not len(positive) or not len(negative):
        return None
    ranks = pd.Series(np.concatenate([positive, negative])).rank().to_numpy()
    u = ranks[: len(positive)].sum() - len(positive) * (len(positive) + 1) / 2
    return float(u / (len(positive) * len(negative)))


relation = []
for method, df in frames.items():
    robust = df[df["eps"] > 0]
    outcome = np.select([robust["collided"], robust["reached_goal"]], ["collision", "goal"],
                        "timeout")
    means = robust.groupby(outcome)["certificate_mean"].mean()
    lost = 1.0 - robust["reward"]
    relation.append({
        "method": METHODS[method], "episodes": len(robust),
        **{kind: float(means[kind]) if kind in means else None
           for kind in ("goal", "collision", "timeout")},
        "auc_collision": auc(robust.loc[robust["collided"], "certificate_max"].to_numpy(),
                             robust.loc[~robust["collided"], "certificate_max"].to_numpy()),
        "spearman_lost_reward": float(robust["certificate_mean"].rank().corr(lost.rank()))
        if lost.nunique() > 1 else None})
display(table(pd.DataFrame(relation), labels={
    "goal": "mean cert. (goal)", "collision": "mean cert. (collision)",
    "timeout": "mean cert. (timeout)", "auc_collision": "AUC: collision vs max cert.",
    "spearman_lost_reward": "rank corr. with lost reward"}, digits=3))

# %% [markdown]
# ## Joint vs independent, decision by decision
#
# CARRL at every ε of the grid drives the first `n_cases` cases of the paper's seed file
# `seed` (the opponents cycling by case), unperturbed and under the strongest named noise; every
# decision carries both certificates. Tightening = `1 - joint / independent` where the
# independent one is positive.

# %%
eps_grid = [e for e in GRID.eps if e > 0]
cases = np.tile(paper_cases(seed, n_cases), (len(eps_grid), 1, 1))
eps_column = np.repeat(eps_grid, n_cases)
decisions, trajectories = [], {}
start = time.perf_counter()
for method in METHODS:
    policy = CARRLPolicy(net, 0.0, sensor=SENSED_POSITION, method=method, certificate="joint")
    for kind, perturbation in (("none", None),
                               ("uniform", UniformNoise(GRID.strongest["uniform"],
                                                        SENSED_POSITION))):
        traj = rollout(policy, cases, "mixed", perturbation, eps=eps_column,
                       keys=np.stack([np.full(len(cases), seed), np.tile(np.arange(n_cases),
                                                                         len(eps_grid))], 1))
        trajectories[method, kind] = traj
        t, e = np.nonzero(traj.active)
        lower, upper = traj.q_lower[t, e].astype(np.float64), traj.q_upper[t, e]
        decisions.append(pd.DataFrame({
            "method": method, "perturbation": kind, "eps": eps_column[e],
            "independent": solution_certificate(lower, upper, traj.certified[t, e]),
            "joint": traj.certificate[t, e]}))
decisions = pd.concat(decisions, ignore_index=True)
rollout_s = time.perf_counter() - start
if (decisions["joint"] > decisions["independent"]).any():
    raise AssertionError("a joint certificate above the independent one")
uncertified = decisions[decisions["independent"] > 0]
tightness = uncertified.assign(ratio=uncertified["joint"] / uncertified["independent"]).groupby(
    ["method", "eps"]).agg(decisions=("ratio", "size"), mean_independent=("independent", "mean"),
                           mean_joint=("joint", "mean"), median_ratio=("ratio", "median"),
                           joint_zero=("joint", lambda x: float(np.mean(x == 0)))).reset_index()
fig, ax = plt.subplots(figsize=(6, 3.6))
for method, label in METHODS.items():
    part = tightness[tightness["method"] == method]
    line, = ax.plot(part["eps"], part["mean_independent"], marker="o", ls="--",
                    label=f"{label}: independent")
    ax.plot(part["eps"], part["mean_joint"], marker="s", color=line.get_color(),
            label=f"{label}: joint")
ax.set_xlabel("ε (m)", fontsize=12)
ax.set_ylabel("mean certificate (Q)", fontsize=12)
ax.legend(fontsize=9)
fig.tight_layout()
save_figure(fig, out_dir, "11_joint_vs_independent")
fig

# %%
display(table(tightness.assign(method=tightness["method"].map(METHODS)), labels={
    "eps": "ε (m)", "decisions": "uncertified decisions", "mean_independent": "mean independent",
    "mean_joint": "mean joint", "median_ratio": "median joint / independent",
    "joint_zero": "joint = 0 (share)"}, digits=3))
overall = {m: float(np.median(uncertified.loc[uncertified["method"] == m, "joint"]
                              / uncertified.loc[uncertified["method"] == m, "independent"]))
           for m in METHODS}
display(Markdown(
    "Over every uncertified decision the joint certificate is, in the median, "
    + ", ".join(f"**{100 * overall[m]:.0f} %** of the independent one for {METHODS[m]}"
                for m in METHODS)
    + "; it is never larger (by construction, and for Fast-Lin also by the proof on the method "
    "page)."))

# %% [markdown]
# ## Against the exact sub-optimality
#
# How close are the certificates to the truth? For `n_exact` decisions per ε (taken within 2 m
# of the other agent, where the bounds matter, from the unperturbed Fast-Lin episodes above,
# among those the joint certificate does not already prove optimal), the exact
# `max_{s in ball} [max_b Q(s, b) - Q(s, a_c)]` by one mixed-integer program per action `b`
# (`carrl.certify.exact.exact_differences`), and what sampling and PGD on each difference find
# inside the ball (`carrl.threats.suboptimality.worst_differences`, a lower estimate). Every
# row must read independent >= joint >= exact >= attack; the tightness is `exact /
# certificate` (1 = the certificate is the truth).

# %%
def exact_rows(method: str, eps: float, index: int, state: np.ndarray) -> dict:
    """Both certificates, the exact sub-optimality and the attack's, for one decision."""
    policy = CARRLPolicy(net, eps, sensor=SENSED_POSITION, method=method, certificate="joint")
    d = policy.decide(state[None])
    ball = Ball(state[None], policy.radius(state[None]))
    exact, _ = exact_differences(net, ball, d.actions)
    found = worst_differences(net, ball, d.actions, steps=40, restarts=3, seed=index)
    return {"method": method, "eps": eps, "state": index,
            "independent": float(solution_certificate(d.lower, d.upper, d.certified)[0]),
            "joint": float(d.certificate[0]), "exact": float(exact.max()),
            "attack": float(found.max())}


traj = trajectories["fast-lin", "none"]
jobs = []
for eps in exact_eps:
    t, e = np.nonzero(traj.active & (traj.true_obs[..., 10] < 2.0) & (traj.certificate > 0)
                      & (eps_column[None, :] == eps))
    pick = np.random.default_rng(seed).choice(len(t), size=min(n_exact, len(t)), replace=False)
    for i, k in enumerate(pick):
        state = traj.observed_obs[t[k], e[k]].astype(np.float64)
        jobs += [joblib.delayed(exact_rows)(method, eps, i, state) for method in METHODS]
if not jobs:
    raise ValueError(f"no decision within 2 m at eps {exact_eps}: choose eps values of the grid")
start = time.perf_counter()
exact = pd.DataFrame(joblib.Parallel(n_jobs=workers)(jobs))
exact_s = time.perf_counter() - start
tol = MILP_FEASIBILITY
chain = ((exact["independent"] >= exact["joint"]) & (exact["joint"] >= exact["exact"] - tol)
         & (exact["exact"] >= exact["attack"] - tol))
if not chain.all():
    raise AssertionError(f"a certificate below the exact sub-optimality:\n{exact[~chain]}")
positive = exact[exact["joint"] > 0]
exact_summary = exact.groupby(["method", "eps"]).agg(
    decisions=("exact", "size"), independent=("independent", "mean"), joint=("joint", "mean"),
    exact=("exact", "mean"), attack=("attack", "mean")).reset_index()
ratios = {m: {"exact_over_joint": float(np.median(p["exact"] / p["joint"])) if len(p) else None,
              "exact_over_independent": float(np.median(p["exact"] / p["independent"]))
              if len(p) else None}
          for m, p in ((m, positive[positive["method"] == m]) for m in METHODS)}
display(table(exact_summary.assign(method=exact_summary["method"].map(METHODS)), labels={
    "eps": "ε (m)", "independent": "mean independent", "joint": "mean joint",
    "exact": "mean exact (MILP)", "attack": "mean attack (PGD)"}, digits=4))
display(Markdown(
    f"All {len(exact)} decisions satisfy independent >= joint >= exact >= attack. Median "
    "tightness (exact / certificate, over decisions with a positive joint certificate): "
    + "; ".join(f"{METHODS[m]}: joint **{r['exact_over_joint']:.2f}**, independent "
                f"**{r['exact_over_independent']:.2f}**" for m, r in ratios.items()
                if r["exact_over_joint"] is not None)
    + ". The attack found the exact value in "
    f"**{int((exact['exact'] - exact['attack'] <= 1e-4).sum())}** of {len(exact)} decisions. "
    f"Cost on this machine: the episodes of the previous section {rollout_s:.0f} s, the "
    f"{len(exact) * (n_actions - 1)} exact programs {exact_s:.0f} s ({workers} worker(s))."))

record = write_record(out_dir, "11_solution_certificate", {
    "mode": mode, "episodes_per_point": len(GRID.seeds) * GRID.episodes,
    "distribution": distribution, "relation": relation, "tightness": tightness,
    "median_joint_over_independent": overall, "decisions": len(decisions),
    "exact": exact, "exact_ratios": ratios,
    "seconds": {"episodes": rollout_s, "exact": exact_s}})

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`11_solution_certificate.json <records/11_solution_certificate.json>`.
