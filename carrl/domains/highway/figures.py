"""Figures of the highway domain (ours); each returns a ``Figure`` (save with ``save_figure``).

``highway_trajectories``: recorded episodes (``carrl.domains.highway.rollouts``) drawn on the road,
one panel each, e.g. the DQN and CARRL on the same episode under the same noise. ``highway_curves``:
crash rate, speed and reward vs CARRL's eps, one line per sweep (scalar or per-component eps) and
perturbation magnitude, with the 95 % bootstrap intervals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from carrl.domains.highway.recording import CAR_HALF_SIZE, LANE_WIDTH, LANES
from carrl.domains.highway.rollouts import HighwayEpisode
from carrl.figures import (
    AGENT_COLORS,
    perturbation_panels,
)
from carrl.figures import KIND_LABELS as _KIND_LABELS
from carrl.figures import MAGNITUDE_SYMBOL as _MAGNITUDE_SYMBOL
from carrl.figures import METRIC_LABELS as _METRIC_LABELS

__all__ = ["highway_curves", "highway_trajectories", "snapshot_times"]

_EGO, _OTHER = AGENT_COLORS
_LABELS = {**_METRIC_LABELS, "collided": ("crashes (% of episodes)", 100.0)}


def _car(ax, xy: np.ndarray, color: str, alpha: float, fill: bool = True) -> None:
    (hx, hy) = CAR_HALF_SIZE
    ax.add_patch(Rectangle((xy[0] - hx, xy[1] - hy), 2 * hx, 2 * hy, color=color, alpha=alpha,
                           fill=fill, lw=0.8))


def _road(ax, x_lo: float, x_hi: float) -> None:
    for y in np.arange(LANES + 1) * LANE_WIDTH - LANE_WIDTH / 2:
        edge = y in (-LANE_WIDTH / 2, LANES * LANE_WIDTH - LANE_WIDTH / 2)
        ax.plot([x_lo, x_hi], [y, y], color="0.55", lw=1.0 if edge else 0.7,
                ls="-" if edge else (0, (6, 6)))
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(LANES * LANE_WIDTH - LANE_WIDTH / 2 + 0.6, -LANE_WIDTH / 2 - 0.6)


def snapshot_times(episodes: Sequence[HighwayEpisode], n: int) -> list[int]:
    """``n`` decision times from 0 to the last decision of the longest episode, evenly spaced.

    :param episodes: the recorded episodes.
    :param n: the number of times wanted (fewer where they coincide).
    """
    last = max(e.steps for e in episodes) - 1
    return sorted({int(round(t)) for t in np.linspace(0, max(last, 0), n)})


def highway_trajectories(
    episodes: Sequence[HighwayEpisode],
    labels: Sequence[str],
    *,
    times: Sequence[int] | None = None,
    n_times: int = 4,
    behind: float = 30.0,
    ahead: float = 80.0,
    columns: int = 2,
) -> Figure:
    """Snapshots of each episode (a block of rows) at the same decision times, on the road.

    Each panel shows ``behind`` + ``ahead`` metres of road around the ego car (blue) before the
    decision: every other car where it really is (red), the sensed positions of the 4 observed
    cars (black crosses) with CARRL's eps boxes around them (dashed: where CARRL assumed the true
    centres to lie), the ego car's path so far and the action it then took. An episode that
    ended earlier shows its last state (crash: a star). ``times`` default: ``snapshot_times``.

    :param episodes: the recorded episodes (``highway_rollout``), one row each.
    :param labels: one row label per episode.
    :param times: decision indices >= 0, one column each (default ``snapshot_times``).
    :param n_times: the number of default times.
    :param behind: metres of road shown behind the ego car.
    :param ahead: metres of road shown ahead of it.
    :param columns: snapshots per row: the times of one episode wrap onto further rows, so the
        figure fits a page's column at a readable text size (2: about 9 inches wide).
    """
    if len(episodes) == 0 or len(episodes) != len(labels):
        raise ValueError("need one label per episode")
    if isinstance(columns, bool) or not isinstance(columns, int) or columns < 1:
        raise ValueError(f"columns must be an integer >= 1, got {columns!r}")
    times = snapshot_times(episodes, n_times) if times is None else [int(t) for t in times]
    if not times or min(times) < 0:
        raise ValueError(f"times must be non-negative decision indices, got {times}")
    columns = min(columns, len(times))
    per_episode = -(-len(times) // columns)  # rows of snapshots per episode
    with sns.axes_style("white"):
        fig = Figure(figsize=(4.6 * columns, 1.6 * per_episode * len(episodes) + 0.8),
                     layout="constrained")
        axes = fig.subplots(per_episode * len(episodes), columns, squeeze=False)
        for row in range(len(episodes)):  # the wrapped block's empty panels
            for i in range(len(times), per_episode * columns):
                axes[row * per_episode + i // columns, i % columns].set_visible(False)
        for row, (episode, label) in enumerate(zip(episodes, labels, strict=True)):
            v = episode.vehicles
            for i, t_want in enumerate(times):
                col = i % columns
                ax = axes[row * per_episode + i // columns, col]
                ended = t_want >= episode.steps
                t = min(t_want, episode.steps)  # the final state once the episode has ended
                ego = v[t, 0, :2]
                _road(ax, ego[0] - behind, ego[0] + ahead)
                ax.plot(v[: t + 1, 0, 0], v[: t + 1, 0, 1], color=_EGO, lw=1.5, alpha=0.6)
                for car in range(1, v.shape[1]):
                    if -behind - 5 < v[t, car, 0] - ego[0] < ahead + 5:
                        _car(ax, v[t, car, :2], _OTHER, 0.55)
                _car(ax, ego, _EGO, 0.9)
                if not ended:
                    present = episode.present[t]
                    for (cx, cy), (ex, ey) in zip(episode.sensed[t][present],
                                                  episode.eps[t][present], strict=True):
                        ax.plot(cx, cy, "x", color="k", ms=5)
                        if ex > 0 or ey > 0:
                            ax.add_patch(Rectangle((cx - ex, cy - ey), 2 * ex, 2 * ey,
                                                   fill=False, ls="--", lw=0.8, color="k"))
                    what = f"t = {t} s: {episode.action_names[t]}"
                else:
                    what = f"t = {t} s: {episode.outcome}"
                    if episode.outcome == "crashed":
                        ax.plot(*ego, "*", color="gold", mec="k", ms=14)
                ax.set_title(what, fontsize=12)  # 12 pt at the column width: the body's 16 px
                ax.set_yticks([0, 4, 8])
                ax.tick_params(labelsize=10)
                if col == 0:
                    ax.set_ylabel(f"{label}\ny (m)", fontsize=12)
            axes[row * per_episode, columns - 1].annotate(
                f"{episode.outcome} after {episode.steps} s, {episode.speed:.1f} m/s",
                (1.02, 0.5), xycoords="axes fraction", rotation=90, va="center",
                fontsize=10)
        fig.supxlabel("x along the road (m); ego car blue, other cars red, sensed positions x, "
                      "CARRL's eps boxes dashed", fontsize=12)
    return fig


def highway_curves(
    summary: pd.DataFrame,
    kinds: Sequence[str] = ("none", "uniform", "fgst", "pgd"),
    metrics: Sequence[str] = ("collided", "speed", "reward"),
    *,
    sweep_labels: Mapping[str, str] | None = None,
    xlabel: str = "CARRL eps (m)",
) -> Figure:
    """Metrics vs CARRL's eps: rows ``kinds``, columns ``metrics``.

    ``summary``: ``carrl.experiments.stats.summarize(rows, by=("sweep", "perturbation", "magnitude",
    "eps"))`` of the shipped highway rows. One line per sweep and magnitude (solid: the first
    sweep, dashed: the others; ``sweep_labels`` names them in the legend).

    :param summary: the summary described above.
    :param kinds: the perturbation kinds, one row of panels each.
    :param metrics: the metrics, one column each.
    :param sweep_labels: sweep name -> legend name (default the sweep's name).
    :param xlabel: the x axis label.
    """
    fig, panels = perturbation_panels(summary, kinds, metrics,
                                      keys=("sweep", "perturbation", "magnitude", "eps"),
                                      panel_size=(4.3, 3.0), labels=_LABELS)
    sweeps = list(dict.fromkeys(summary["sweep"]))
    names = {s: s for s in sweeps} | dict(sweep_labels or {})
    for panel in panels:
        ax, kind, metric, scale = panel.ax, panel.kind, panel.metric, panel.scale
        for color, magnitude in zip(panel.colors, panel.magnitudes, strict=True):
            for i, sweep in enumerate(sweeps):
                line = panel.rows[(panel.rows["magnitude"] == magnitude)
                                  & (panel.rows["sweep"] == sweep)].sort_values("eps")
                if line.empty:
                    continue
                mean = line[f"{metric}_mean"].to_numpy() * scale
                err = np.stack([mean - line[f"{metric}_lo"].to_numpy() * scale,
                                line[f"{metric}_hi"].to_numpy() * scale - mean])
                text = names[sweep] if kind == "none" else \
                    f"{_MAGNITUDE_SYMBOL[kind]} = {magnitude:g} m, {names[sweep]}"
                ax.errorbar(line["eps"] * (1 + 0.02 * i), mean, yerr=err, color=color,
                            ls="-" if i == 0 else "--", marker="o" if i == 0 else "s",
                            ms=4, capsize=2, label=text)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(panel.label)
        ax.set_title(f"({panel.letter}) {panel.label.split(' (')[0]}, "
                     f"{_KIND_LABELS.get(kind, kind)}", fontsize="medium")
        if panel.col == 0:
            ax.legend(fontsize="x-small")
    return fig
