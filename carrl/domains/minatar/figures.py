"""Figures of the MinAtar domain (ours); each returns a ``Figure`` (save with ``save_figure``).

``minatar_curves``: the Fig. 3-style curves, score and certified-decision rate vs CARRL's eps,
one row of panels per perturbation, one line per magnitude, with 95 % bootstrap intervals.
``training_curve``: the shipped DQN's training return beside the MinAtar paper's DQN curve.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from carrl.figures import MAGNITUDE_SYMBOL, METRIC_LABELS, perturbation_panels

__all__ = ["minatar_curves", "training_curve"]

_LABELS = {**METRIC_LABELS, "reward": ("score (bricks per episode)", 1.0)}


def minatar_curves(summary: pd.DataFrame,
                   kinds: Sequence[str] = ("none", "uniform", "fgst", "pgd"),
                   metrics: Sequence[str] = ("reward", "certified_rate")) -> Figure:
    """Metrics vs CARRL's eps (pixel units): rows ``kinds``, columns ``metrics``.

    :param summary: ``carrl.experiments.stats.summarize(rows, by=("perturbation", "magnitude",
        "eps"))`` of the shipped MinAtar rows.
    :param kinds: the perturbation kinds, one row of panels each.
    :param metrics: the metrics, one column each.
    """
    fig, panels = perturbation_panels(summary, kinds, metrics, panel_size=(4.3, 2.8),
                                      labels=_LABELS)
    for panel in panels:
        ax, kind, metric, scale = panel.ax, panel.kind, panel.metric, panel.scale
        for color, magnitude in zip(panel.colors, panel.magnitudes, strict=True):
            line = panel.rows[panel.rows["magnitude"] == magnitude].sort_values("eps")
            mean = line[f"{metric}_mean"].to_numpy() * scale
            err = np.stack([mean - line[f"{metric}_lo"].to_numpy() * scale,
                            line[f"{metric}_hi"].to_numpy() * scale - mean])
            text = "no perturbation" if kind == "none" else \
                f"{MAGNITUDE_SYMBOL[kind]} = {magnitude:g}"
            ax.errorbar(line["eps"], mean, yerr=err, color=color, marker="o", ms=4, capsize=2,
                        label=text)
        ax.set_xlabel("CARRL eps (pixel units, L_inf)")
        ax.set_ylabel(panel.label)
        ax.set_title(f"({panel.letter}) {kind}", loc="left", fontsize=11)
        if panel.col == 0:
            ax.legend(fontsize=8)
    return fig


def training_curve(log: pd.DataFrame, paper: Mapping[int, float]) -> Figure:
    """The training log's mean return of the last 100 episodes vs frames, and the paper's.

    :param log: the shipped training log (``timesteps``, ``mean_reward_100``).
    :param paper: frames -> the MinAtar paper's DQN return at those frames.
    """
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(6.5, 3.4), layout="constrained")
        ax = fig.subplots()
    ax.plot(log["timesteps"], log["mean_reward_100"], lw=1.2,
            label="ours (1 run, mean of the last 100 training episodes)")
    ax.plot(list(paper), list(paper.values()), "o--", color="0.3", ms=4,
            label="MinAtar paper's DQN (30-run mean, read off its figure)")
    ax.set_xlabel("frames")
    ax.set_ylabel("return per episode")
    ax.legend(fontsize=8, loc="upper left")
    return fig
