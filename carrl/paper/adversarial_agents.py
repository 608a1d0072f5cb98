"""Beyond the paper (ours): CARRL against an agent whose *behaviour* is adversarial.

CARRL certifies the RL agent against errors in what it observes. The reference environment also
has an agent that attacks through what it does: the anti-collaborative ORCA agent
(``carrl.domains.collision_avoidance.opponents.adversarial``, opponent ``"adversarial"``), which
with collaboration coefficient ``c < 0`` tries to collide with probability ``|c|`` each second.
This module holds the page's protocol and its rule:

- **Grid** (``adversarial_grid(mode)``): the Fig. 3 eps grid of the mode, ``c`` in
  ``COEFFICIENTS``, without sensor error and under FGST at the paper's strongest named magnitude,
  on the paper's cases (every episode against the adversarial agent).
- **Selection**: CARRL's eps for each ``(c, perturbation)`` is the one with the highest mean
  reward on held-out episodes (generated cases of the validation seeds,
  ``carrl.experiments.seeds``), never on the judged ones (``select_eps``).
- **Rule** (``verdict``): per ``(c, perturbation)``, the reward difference CARRL(eps*) - DQN,
  paired by episode (the same case and the same draws of the adversary, common random numbers)
  on the evaluation episodes, with its 95 % percentile-bootstrap interval: "helps" if the
  interval lies above 0, "hurts" if below, "no clear effect" otherwise (eps* = 0 is the DQN
  itself, a difference of exactly 0).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from carrl.experiments.seeds import VALIDATION_SEEDS
from carrl.experiments.stats import mean_interval
from carrl.experiments.sweep import SweepConfig
from carrl.figures import KIND_LABELS, band, dodges
from carrl.paper.protocol import check_mode, grid

__all__ = [
    "COEFFICIENTS",
    "OUTCOMES",
    "AdversarialGrid",
    "adversarial_curves",
    "adversarial_grid",
    "paired_effects",
    "select_eps",
    "sweep_configs",
    "verdict",
]

COEFFICIENTS = (-0.25, -0.5, -1.0)
"""The collaboration coefficients of the page: adversarial a quarter, half, all of the time."""
OUTCOMES = ("helps", "hurts", "no clear effect")
"""What ``verdict`` can return."""


@dataclass(frozen=True)
class AdversarialGrid:
    """The page's grid of one mode: eps x c x perturbation, evaluation and selection episodes."""

    eps: tuple[float, ...]
    coefficients: tuple[float, ...]
    fgst: float
    seeds: tuple[int, ...]
    episodes: int
    selection_seeds: tuple[int, ...]
    selection_episodes: int

    @property
    def perturbations(self) -> dict[str, list[float]]:
        """None and FGST at ``fgst`` m, as a sweep's ``perturbations``."""
        return {"none": [0.0], "fgst": [self.fgst]}


def adversarial_grid(mode: str) -> AdversarialGrid:
    """The grid of ``mode``: the Fig. 3 eps grid and evaluation episodes of that mode, FGST at
    its strongest named magnitude; selection on as many validation episodes per seed, on two
    validation seeds in full mode (one otherwise). Smoke mode (the test suite's) plays only
    ``c = -1``: an episode batch costs its longest episode's steps, whatever its size.

    :param mode: one of ``carrl.paper.protocol.MODES``.
    """
    g = grid(check_mode(mode))
    n_selection = 2 if mode == "full" else 1
    coefficients = (COEFFICIENTS[-1],) if mode == "smoke" else COEFFICIENTS
    return AdversarialGrid(eps=g.eps, coefficients=coefficients, fgst=g.strongest["fgst"],
                           seeds=g.seeds, episodes=g.episodes,
                           selection_seeds=VALIDATION_SEEDS[:n_selection],
                           selection_episodes=g.episodes)


def sweep_configs(mode: str, model: Any = "collision-avoidance") -> dict[tuple[float, str],
                                                                          SweepConfig]:
    """The page's sweeps: ``{(c, "evaluation" | "selection"): SweepConfig}``.

    Evaluation: the paper's cases of the evaluation seeds; selection: generated cases of the
    validation seeds. Both against the adversarial agent only.

    :param mode: one of ``carrl.paper.protocol.MODES``.
    :param model: the network CARRL defends (a shipped name, a path or a model).
    """
    g = adversarial_grid(mode)
    out = {}
    for c in g.coefficients:
        for role, seeds, episodes, cases in (
                ("evaluation", g.seeds, g.episodes, "paper"),
                ("selection", g.selection_seeds, g.selection_episodes, "generated")):
            out[c, role] = SweepConfig(model, "collision-avoidance", eps=g.eps,
                                       perturbations=g.perturbations, seeds=seeds,
                                       episodes=episodes, env={"cases": cases,
                                                               "opponent": "adversarial",
                                                               "adversarial_c": c})
    return out


def select_eps(selection: pd.DataFrame) -> dict[str, float]:
    """CARRL's eps per perturbation kind: the highest mean reward of ``selection``'s rows (the
    smallest such eps on a tie).

    :param selection: sweep rows of the selection episodes (one ``c``).
    """
    means = selection.groupby(["perturbation", "eps"])["reward"].mean()
    out = {}
    for kind, per_eps in means.groupby(level="perturbation"):
        per_eps = per_eps.droplevel("perturbation").sort_index()
        out[str(kind)] = float(per_eps.idxmax())  # idxmax: the first (smallest) eps of a tie
    return out


def verdict(lo: float, hi: float) -> str:
    """The page's rule on the 95 % interval of the paired reward difference CARRL - DQN.

    :param lo: the interval's lower end.
    :param hi: its upper end.
    """
    if not lo <= hi:
        raise ValueError(f"an interval needs lo <= hi, got [{lo}, {hi}]")
    if lo > 0:
        return "helps"
    if hi < 0:
        return "hurts"
    return "no clear effect"


def _paired(rows: pd.DataFrame, kind: str, eps: float, metric: str) -> np.ndarray:
    """``metric`` per episode of perturbation ``kind`` at ``eps``, ordered by episode key."""
    sel = rows[(rows["perturbation"] == kind) & (rows["eps"] == eps)]
    return sel.sort_values(["seed", "episode"])[metric].to_numpy(dtype=np.float64)


def paired_effects(evaluation: pd.DataFrame, eps_star: Mapping[str, float], *,
                   seed: int = 0) -> pd.DataFrame:
    """Per perturbation kind: the DQN, CARRL at ``eps_star[kind]``, their paired differences in
    reward, collisions and timeouts with 95 % bootstrap intervals, and ``verdict`` on the
    reward's.

    :param evaluation: sweep rows of the evaluation episodes (one ``c``).
    :param eps_star: CARRL's eps per kind (``select_eps`` on other episodes).
    :param seed: the bootstrap's seed.
    """
    out = []
    for kind, eps in eps_star.items():
        keys = [rows[["seed", "episode"]].sort_values(["seed", "episode"]).to_numpy()
                for rows in (evaluation[(evaluation["perturbation"] == kind)
                                        & (evaluation["eps"] == e)] for e in (0.0, eps))]
        if len(keys[0]) == 0 or not np.array_equal(keys[0], keys[1]):
            raise ValueError(f"the DQN's and CARRL's episodes of {kind!r} (eps {eps}) are not "
                             "the same episodes: a paired difference needs both")
        row: dict[str, Any] = {"perturbation": kind, "eps_star": eps, "n": len(keys[0])}
        for metric in ("reward", "collided", "timed_out"):
            dqn, carrl = (_paired(evaluation, kind, e, metric) for e in (0.0, eps))
            row[f"dqn_{metric}"] = float(dqn.mean())
            row[f"carrl_{metric}"] = float(carrl.mean())
            mean, lo, hi = mean_interval(carrl - dqn, seed=seed)
            row[f"diff_{metric}_mean"], row[f"diff_{metric}_lo"], row[f"diff_{metric}_hi"] = \
                mean, lo, hi
        row["verdict"] = verdict(row["diff_reward_lo"], row["diff_reward_hi"])
        out.append(row)
    return pd.DataFrame(out)


def adversarial_curves(summary: pd.DataFrame, eps_star: Mapping[tuple[float, str], float],
                       panel_size: tuple[float, float] = (4.3, 3.2)) -> Figure:
    """Collisions and reward vs CARRL's eps, one line per ``c``, a row per perturbation; the
    chosen eps of each line circled.

    :param summary: ``summarize`` of the evaluation rows by ``c``, perturbation, magnitude, eps.
    :param eps_star: the chosen eps per ``(c, kind)``.
    :param panel_size: one panel's ``(width, height)`` in inches.
    """
    kinds = [k for k in ("none", "fgst") if k in set(summary["perturbation"])]
    metrics = (("collided", "collisions (%)", 100.0), ("reward", "reward", 1.0))
    coefficients = sorted(summary["c"].unique(), reverse=True)
    colors = sns.color_palette("rocket_r", len(coefficients) + 1)[1:]
    width, height = panel_size
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(width * len(metrics), height * len(kinds)), layout="constrained")
        axes = fig.subplots(len(kinds), len(metrics), squeeze=False)
    letters = iter("abcdefgh")
    for r, kind in enumerate(kinds):
        rows = summary[summary["perturbation"] == kind]
        magnitude = float(rows["magnitude"].iloc[0])
        title = "no sensor error" if kind == "none" else \
            f"{KIND_LABELS.get(kind, kind)} {magnitude:g} m"
        for col, (metric, label, scale) in enumerate(metrics):
            ax = axes[r, col]
            shifts = dodges(len(coefficients), rows["eps"])
            for color, dodge, c in zip(colors, shifts, coefficients, strict=True):
                line = rows[rows["c"] == c].sort_values("eps")
                band(ax, line["eps"], line[f"{metric}_mean"], line[f"{metric}_lo"],
                     line[f"{metric}_hi"], f"c = {c:g}", color, scale, dodge)
                star = line[line["eps"] == eps_star[c, kind]]
                ax.plot(star["eps"] + dodge, scale * star[f"{metric}_mean"], "o", ms=11,
                        mfc="none", mec=color, mew=1.6)
            ax.set_xlabel("CARRL's robustness eps (m)")
            ax.set_ylabel(label)
            ax.set_title(f"({next(letters)}) {label.split(' (')[0]}, {title}",
                         fontsize="medium")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=len(coefficients),
               title="adversarial agent (circled: the eps chosen on the selection episodes)",
               fontsize="small", title_fontsize="small")
    return fig
