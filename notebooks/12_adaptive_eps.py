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
# # A robustness radius that follows the noise
#
# *Beyond the paper (ours).* The paper fixes CARRL's ε per experiment and shows (Fig. 4) that
# the best ε grows with the noise. A real sensor's noise changes during an episode. Here the
# other agent's sensed position carries uniform noise `U[-σ_t, σ_t]` whose half-width
# **switches** between 0.1 and 0.5 m every 2 s (10 steps), or **ramps** slowly from 0.1 to
# 0.5 m over 30 s, and three CARRL agents (Fast-Lin, the paper's) meet the same episodes:
#
# - **fixed ε**: the best single ε of a grid (0 to 0.3 m; Fig. 3's quick grid);
# - **estimated**: `ε_t = κ σ̂_t`, with `σ̂_t` estimated on-line from what the agent senses: the
#   second difference of the sensed position, `r_t = y_t - 2 y_{t-1} + y_{t-2}`, vanishes for a
#   position moving at constant velocity and has `E[r²] = 2σ²` under the noise, so
#   `σ̂ = sqrt(mean r² / 2)` over the last 10 steps (`carrl.threats.drift.SigmaEstimator`);
# - **oracle**: `ε_t = κ σ_t`, knowing the schedule (what no real agent has: the ceiling).
#
# ε and κ are chosen by mean reward on **held-out** episodes (the paper's seed file 1), and all
# three are judged on other episodes (seed files 0, 2, 3, 4 in full mode), paired by episode:
# every agent meets the same cases and the same noise draws.

# %% tags=["parameters"]
mode: str = "full"  # "smoke" (seconds), "quick" (a minute) or "full" (4 x 100 test episodes)
out_dir: str = "book/_generated"  # folder for figures/ and records/
model_name: str = "collision-avoidance"  # a shipped model name or the path of an SB3 .zip
window: int = 10  # the estimator's second differences per estimate (steps of 0.2 s)
n_jobs: int = 2  # joblib workers, one per noise schedule (smoke mode: in-process)

# %%
# %matplotlib inline
# %config InlineBackend.figure_formats = ["retina"]
import joblib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch
from IPython.display import Markdown, display

from carrl.certify.network import q_network
from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.experiments.adaptive import EstimatedEps, OracleEps
from carrl.experiments.episodes import run_episodes
from carrl.experiments.stats import mean_interval
from carrl.figures import save_figure, table
from carrl.models import load_model
from carrl.paper.claims import write_record
from carrl.paper.protocol import check_mode, grid
from carrl.policy import CARRLPolicy
from carrl.threats.drift import ScheduledNoise, SigmaEstimator, ramp_sigmas, switching_sigmas
from carrl.threats.perturbations import UniformNoise

check_mode(mode)
torch.set_num_threads(1)
net = q_network(load_model(model_name))
EPS_GRID = grid("smoke" if mode == "smoke" else "quick").eps  # the best lies at 0.05-0.1 m
SCALES = {"smoke": (0.5, 1.0), "quick": (0.25, 0.5, 1.0), "full": (0.25, 0.5, 1.0)}[mode]
n_episodes = {"smoke": 8, "quick": 40, "full": 100}[mode]
test_seeds = {"smoke": (0,), "quick": (0, 2), "full": (0, 2, 3, 4)}[mode]
HELD_OUT = 1
workers = 1 if mode == "smoke" else n_jobs
HORIZON = 400  # schedule steps (80 s, longer than any episode; later steps keep the last value)
NOISE = {"switching": switching_sigmas(0.1, 0.5, 10, HORIZON),
         "ramp": np.concatenate([ramp_sigmas(0.1, 0.5, 150), np.full(HORIZON - 150, 0.5)])}
policy = CARRLPolicy(net, 0.0, sensor=SENSED_POSITION)  # Fast-Lin; eps given per run


def run(seeds, sigmas, eps=0.0, control=None):
    """Every episode of ``seeds`` under the schedule ``sigmas``, one row per episode.

    ``eps``: a number, or ``(R, k)`` per-episode errors (the batch then repeats the cases once
    per block of rows); ``control``: ``noise -> EpsController`` instead.
    """
    cases = np.concatenate([paper_cases(s, n_episodes) for s in seeds])
    keys = np.stack([np.repeat(seeds, n_episodes), np.tile(np.arange(n_episodes), len(seeds))], 1)
    repeat = len(eps) // len(cases) if isinstance(eps, np.ndarray) else 1
    env = BatchedCollisionAvoidance(np.tile(cases, (repeat, 1, 1)), "mixed")
    noise = ScheduledNoise(sigmas, SENSED_POSITION)
    result = run_episodes(env, policy, noise, eps=eps if control is None else control(noise),
                          keys=np.tile(keys, (repeat, 1)), default_action=5)
    return pd.DataFrame({"seed": np.tile(keys[:, 0], repeat),
                         "episode": np.tile(keys[:, 1], repeat), "reward": result.reward,
                         "collided": result.collided.astype(float)})


def estimated(scale):
    return lambda noise: EstimatedEps(SigmaEstimator(SENSED_POSITION, window), scale,
                                      SENSED_POSITION.k)


def oracle(scale):
    return lambda noise: OracleEps(noise, scale)


# %% [markdown]
# ## Choosing ε and κ on held-out episodes
#
# Mean reward on the held-out seed file for every ε of the grid and every κ; the best of each
# agent is kept for the test episodes.

# %%
def choose(name, sigmas):
    """The held-out rewards of every ε and κ of one noise schedule, and each agent's best."""
    n = n_episodes
    column = np.repeat(np.asarray(EPS_GRID, dtype=np.float64), n)[:, None]
    fixed = run((HELD_OUT,), sigmas, column * np.ones(SENSED_POSITION.k)).assign(
        eps=np.repeat(EPS_GRID, n))
    means = fixed.groupby("eps")["reward"].mean()
    rows = [{"noise": name, "agent": "fixed ε", "value": e, "reward": r} for e, r in means.items()]
    best = {"fixed ε": float(means.idxmax())}
    for agent, make in (("estimated", estimated), ("oracle", oracle)):
        rewards = {k: run((HELD_OUT,), sigmas, control=make(k))["reward"].mean()
                   for k in SCALES}
        rows += [{"noise": name, "agent": agent, "value": k, "reward": r}
                 for k, r in rewards.items()]
        best[agent] = float(max(rewards, key=rewards.get))
    return rows, best


chosen = joblib.Parallel(n_jobs=workers)(joblib.delayed(choose)(name, sigmas)
                                         for name, sigmas in NOISE.items())
selection = pd.DataFrame([row for rows, _ in chosen for row in rows])
choice = {(name, agent): value for name, (_, best) in zip(NOISE, chosen, strict=True)
          for agent, value in best.items()}
display(table(pd.DataFrame([{"noise": n, "agent": a, "chosen ε (m) or κ": v}
                            for (n, a), v in choice.items()]), digits=3))

# %% [markdown]
# ## On the test episodes, paired by episode
#
# Collisions and reward of each agent, and the paired differences against the fixed ε (95 %
# bootstrap intervals over episodes). Rule: an adaptive agent *helps* where the interval of its
# reward difference lies above 0, *hurts* where below, else no difference is shown.

# %%
def test_runs(name, sigmas):
    """The three agents on the test episodes of one noise schedule."""
    return {"fixed ε": run(test_seeds, sigmas, choice[name, "fixed ε"]),
            "estimated": run(test_seeds, sigmas, control=estimated(choice[name, "estimated"])),
            "oracle": run(test_seeds, sigmas, control=oracle(choice[name, "oracle"]))}


tested = joblib.Parallel(n_jobs=workers)(joblib.delayed(test_runs)(name, sigmas)
                                         for name, sigmas in NOISE.items())
results, paired = [], []
for name, runs in zip(NOISE, tested, strict=True):
    for agent, df in runs.items():
        for metric in ("collided", "reward"):
            mean, lo, hi = mean_interval(df[metric])
            results.append({"noise": name, "agent": agent, "metric": metric, "mean": mean,
                            "lo": lo, "hi": hi, "n": len(df)})
    for agent in ("estimated", "oracle"):
        for metric in ("collided", "reward"):
            diff = runs[agent][metric].to_numpy() - runs["fixed ε"][metric].to_numpy()
            mean, lo, hi = mean_interval(diff)
            verdict = None
            if metric == "reward":
                verdict = "helps" if lo > 0 else "hurts" if hi < 0 else "no difference shown"
            paired.append({"noise": name, "agent": agent, "metric": metric, "difference": mean,
                           "lo": lo, "hi": hi, "verdict": verdict})
results, paired_rows = pd.DataFrame(results), paired
paired = pd.DataFrame(paired_rows)
fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
for ax, metric, label in zip(axes, ("collided", "reward"), ("collisions", "reward"),
                             strict=True):
    for i, name in enumerate(NOISE):
        part = results[(results["noise"] == name) & (results["metric"] == metric)]
        x = np.arange(len(part)) + 0.25 * (i - 0.5)
        ax.errorbar(x, part["mean"], yerr=[part["mean"] - part["lo"], part["hi"] - part["mean"]],
                    fmt="o", capsize=3, label=name)
        ax.set_xticks(np.arange(len(part)), part["agent"])
    ax.set_title(label, fontsize=12)
axes[0].legend(fontsize=10)
fig.tight_layout()
save_figure(fig, out_dir, "12_adaptive_eps")
fig

# %%
shown = paired.assign(interval=[f"[{lo:+.3f}, {hi:+.3f}]" for lo, hi in
                                zip(paired["lo"], paired["hi"], strict=True)])
display(table(shown[["noise", "agent", "metric", "difference", "interval", "verdict"]],
              labels={"difference": "minus fixed ε", "interval": "95 % interval"}, digits=3))
fewer = shown[(shown["metric"] == "collided") & (shown["hi"] < 0)]
display(Markdown(
    "By the rule on reward: " + "; ".join(
        f"{r.agent} under {r.noise} noise **{r.verdict}**"
        for r in shown[shown["metric"] == "reward"].itertuples())
    + ". Fewer collisions than the fixed ε, interval excluding 0: "
    + (", ".join(f"{r.agent} under {r.noise} noise ({100 * r.difference:+.1f} pp)"
                 for r in fewer.itertuples()) if len(fewer) else "none") + "."))

# %% [markdown]
# ## Does the estimator see the noise?
#
# Under constant noise `U[-σ, σ]` (the nominal DQN driving the first test seed file's
# episodes), the median and 10-90 % range of `σ̂` after its first window. The agents' own
# turning adds a little (the motion is not exactly constant-velocity).

# %%
recovery = []
for sigma in {"smoke": (0.3,), "quick": (0.1, 0.5), "full": (0.1, 0.3, 0.5)}[mode]:
    control = estimated(0.0)(None)
    cases = paper_cases(test_seeds[0], n_episodes)
    keys = np.stack([np.full(n_episodes, test_seeds[0]), np.arange(n_episodes)], 1)
    run_episodes(BatchedCollisionAvoidance(cases, "mixed"), policy,
                 UniformNoise(sigma, SENSED_POSITION), eps=control, keys=keys, default_action=5)
    values = np.concatenate([s for step, _, s in control.history if step >= window + 2])
    recovery.append({"sigma": sigma, "median": float(np.median(values)),
                     "p10": float(np.quantile(values, 0.1)),
                     "p90": float(np.quantile(values, 0.9)), "estimates": len(values)})
recovery = pd.DataFrame(recovery)
display(table(recovery, labels={"sigma": "σ (m)", "median": "median σ̂ (m)", "p10": "10 %",
                                "p90": "90 %"}, digits=3))
worst = float((recovery["median"] / recovery["sigma"] - 1).abs().max())
display(Markdown(f"The median estimate is within **{100 * worst:.0f} %** of the true σ."))
record = write_record(out_dir, "12_adaptive_eps", {
    "mode": mode, "test_episodes": len(test_seeds) * n_episodes,
    "choice": [{"noise": n, "agent": a, "value": v} for (n, a), v in choice.items()],
    "selection": selection, "results": results, "paired": paired_rows, "recovery": recovery,
    "recovery_worst_relative": worst})

# %% [markdown]
# Key numbers of this page, as the test suite checks them (JSON):
# {download}`12_adaptive_eps.json <records/12_adaptive_eps.json>`.
