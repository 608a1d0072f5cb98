"""Figures of the CartPole study: the distribution over networks, one mark per network.

Each function takes the study's per-network results (``carrl.study.distribution.recovery_table`` /
``per_network`` output) and returns a ``Figure``; the paper's single numbers are drawn as black
crosses, the shipped (selected) network in red.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from carrl.figures import require_columns

__all__ = ["distribution_strip", "recovery_vs_diagnosis", "reward_vs_eps_per_network",
           "scalar_vs_scaled"]

SHIPPED_COLOR = "#d62728"
KIND_TITLES = {"scalar": "scalar eps (all four observations)",
               "scaled": "per-dimension eps (proportional to each observation's std)"}



def reward_vs_eps_per_network(long: pd.DataFrame, shipped_seed: int | None = None,
                              paper: Sequence[tuple[float, float, str]] = ()) -> Figure:
    """Reward under noise vs eps, one thin line per network (eps 0: the noisy DQN), per eps kind.

    The thick black line is the median over networks.

    :param long: ``recovery_table`` rows (``seed, eps_kind, eps, noisy, carrl``).
    :param shipped_seed: the shipped network's seed, highlighted (None: none).
    :param paper: ``(eps, value, label)`` of the paper's values, drawn as crosses.
    """
    require_columns(long, ["seed", "eps_kind", "eps", "noisy", "carrl"], "recovery table")
    kinds = [k for k in KIND_TITLES if k in set(long["eps_kind"])]
    eps = np.sort(long["eps"].unique())
    grid = np.concatenate([[0.0], eps])
    x = np.arange(len(grid))
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(5.2 * len(kinds), 4.0), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, len(kinds), sharey=True))
        for ax, kind in zip(axes, kinds, strict=True):
            rows = long[long["eps_kind"] == kind]
            curves = []
            for seed, net in rows.groupby("seed", sort=True):
                net = net.set_index("eps").reindex(eps)
                y = np.concatenate([[net["noisy"].iloc[0]], net["carrl"].to_numpy()])
                curves.append(y)
                mine = seed == shipped_seed
                ax.plot(x, y, color=SHIPPED_COLOR if mine else "0.55", lw=2.2 if mine else 0.8,
                        alpha=1.0 if mine else 0.6, zorder=3 if mine else 1,
                        label=f"shipped network (seed {seed})" if mine else None)
            ax.plot(x, np.median(np.array(curves), axis=0), color="k", lw=2.5,
                    label=f"median of {len(curves)} networks", zorder=2)
            for e, value, text in paper:
                ax.plot(np.interp(e, grid, x), value, "kX", ms=9, zorder=4)
                ax.annotate(text, (np.interp(e, grid, x), value), xytext=(5, 4),
                            textcoords="offset points", fontsize="small")
            ax.set_xticks(x, [f"{g:g}" for g in grid])
            ax.set_xlabel("CARRL eps (0: the nominal DQN)")
            ax.set_title(KIND_TITLES[kind], fontsize="medium")
            ax.legend(fontsize="small", loc="lower left")
        axes[0].set_ylabel("reward under noise sigma = 0.25 (max 200)")
    return fig


def distribution_strip(networks: pd.DataFrame, shipped_seed: int | None = None,
                       paper: dict[str, float] | None = None) -> Figure:
    """One point per network for nominal, noisy, CARRL at the paper's eps and the best CARRL.

    :param networks: ``per_network`` rows.
    :param shipped_seed: the shipped network's seed, highlighted (None: none).
    :param paper: the paper's value per column, drawn as crosses (None: none).
    """
    columns = {"nominal": "DQN, no noise", "noisy": "DQN, noise", "carrl_paper":
               "CARRL eps = 0.05, noise", "best_carrl": "CARRL best eps, noise"}
    require_columns(networks, ["seed", *columns], "per-network table")
    rng = np.random.default_rng(0)  # jitter only
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(7.0, 4.0), layout="constrained")
        ax = fig.subplots()
        for i, column in enumerate(columns):
            values = networks[column].to_numpy(np.float64)
            jitter = rng.uniform(-0.12, 0.12, len(values))
            mine = (networks["seed"] == shipped_seed).to_numpy()
            ax.plot(i + jitter[~mine], values[~mine], "o", color="0.45", ms=5, alpha=0.7,
                    label="one network" if i == 0 else None)
            if mine.any():
                ax.plot(i + jitter[mine], values[mine], "o", color=SHIPPED_COLOR, ms=8,
                        label="shipped network" if i == 0 else None)
            ax.plot([i - 0.25, i + 0.25], [np.median(values)] * 2, color="k", lw=2,
                    label="median" if i == 0 else None)
            if paper and column in paper:
                ax.plot(i + 0.32, paper[column], "kX", ms=10,
                        label="paper" if column == next(iter(paper)) else None)
        ax.set_xticks(range(len(columns)), list(columns.values()), fontsize="small")
        ax.set_ylabel("mean reward (max 200)")
        ax.legend(fontsize="small", loc="lower left")
    return fig


def recovery_vs_diagnosis(networks: pd.DataFrame, xs: Sequence[tuple[str, str]],
                          y: str = "recovery_paper",
                          shipped_seed: int | None = None) -> Figure:
    """Recovery at the paper's eps against diagnosis columns, one point per network and panel.

    The dashed line is recovery 0.5 (half the loss).

    :param networks: ``per_network`` rows.
    :param xs: ``(column, axis label)`` pairs, one panel each.
    :param y: the recovery column.
    :param shipped_seed: the shipped network's seed, highlighted (None: none).
    """
    require_columns(networks, ["seed", y, *[c for c, _ in xs]], "per-network table")
    with sns.axes_style("whitegrid"):
        # about 10 inches for three panels and 12 pt labels: at a page's column width the text
        # is as large as the body text
        fig = Figure(figsize=(3.3 * len(xs), 3.8), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, len(xs), sharey=True))
        for ax, (column, label) in zip(axes, xs, strict=True):
            mine = (networks["seed"] == shipped_seed).to_numpy()
            ax.plot(networks.loc[~mine, column], networks.loc[~mine, y], "o", color="0.35")
            ax.plot(networks.loc[mine, column], networks.loc[mine, y], "o", color=SHIPPED_COLOR,
                    ms=8, label="shipped network" if mine.any() else None)
            ax.axhline(0.5, ls="--", color="k", lw=0.8)
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlabel(textwrap.fill(label, 24), fontsize=12)
            ax.tick_params(labelsize=11)
        axes[0].set_ylabel(textwrap.fill("share of the noise loss recovered, eps = 0.05", 28),
                           fontsize=12)
        if (networks["seed"] == shipped_seed).any():
            axes[0].legend(fontsize="small")
    return fig


def scalar_vs_scaled(long: pd.DataFrame, eps: Sequence[float]) -> Figure:
    """CARRL's gain over the noisy DQN (steps) with the per-dimension eps against the scalar eps,
    one point per network and eps (in steps rather than recovery shares, which a network with a
    small noise loss blows up).

    :param long: ``recovery_table`` rows of both eps kinds.
    :param eps: the eps values shown, each present for both kinds.
    """
    require_columns(long, ["seed", "eps_kind", "eps", "noisy", "carrl"], "recovery table")
    gain = long.assign(gain=long["carrl"] - long["noisy"])
    wide = gain.pivot_table(index=["seed", "eps"], columns="eps_kind", values="gain")
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(4.8, 4.5), layout="constrained")
        ax = fig.subplots()
        colors = sns.color_palette("viridis", len(eps))
        for color, e in zip(colors, eps, strict=True):
            rows = wide.xs(e, level="eps")
            ax.plot(rows["scalar"], rows["scaled"], "o", color=color, label=f"eps = {e:g}",
                    alpha=0.8)
        lims = [float(np.nanmin(wide.to_numpy())), float(np.nanmax(wide.to_numpy()))]
        ax.plot(lims, lims, "k--", lw=0.8)
        ax.axhline(0, color="k", lw=0.6)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_xlabel("CARRL - noisy DQN (steps), scalar eps")
        ax.set_ylabel("CARRL - noisy DQN (steps), per-dimension eps")
        ax.legend(fontsize="small")
    return fig
