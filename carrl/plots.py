"""Figure functions for the notebooks (seaborn/matplotlib); each returns a ``Figure``.

``trajectories`` draws finished collision-avoidance episodes in the style of the paper's
Fig. 5/6: both agents' paths, their discs at regular times (fading in with time), goals, and
when recorded the other agent's perceived (noisy/attacked) positions. ``draw_trajectory`` is the
single-axis primitive, also used by the env's ``render()``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon

from carrl.io import atomic_write

if TYPE_CHECKING:
    from carrl.envs.batched import Trajectory

__all__ = [
    "AGENT_COLORS",
    "draw_trajectory",
    "trajectories",
    # the book's figures (below)
    "best_eps_vs_magnitude",
    "bound_tightness",
    "metric_vs_eps",
    "q_bounds_per_action",
    "robustness_vs_eps",
    "runtime_bars",
    "save_figure",
    "training_curves",
]

AGENT_COLORS = ("#1f77b4", "#d62728")  # RL agent blue, other agent red
_OUTCOME_TEXT = {"goal": "reached goal", "collision": "collision", "timeout": "timeout",
                 "running": "running"}


def draw_trajectory(
    ax: Axes,
    traj: Trajectory,
    *,
    circle_every: int = 5,
    perceived: np.ndarray | None = None,
    eps_box: np.ndarray | None = None,
    frame_angle: float = 0.0,
    limits: tuple[float, float, float, float] | None = None,
    legend: bool = True,
) -> Axes:
    """Draw one episode on ``ax``: paths, discs every ``circle_every`` steps, goals.

    ``perceived`` (2,) marks where the RL agent currently believes the other agent is, with
    ``eps_box`` (2,) the half-widths of its certified box in the RL agent's ego frame (rotated
    by ``frame_angle``). Recorded perceptions in ``traj.observed`` are drawn as small crosses.
    """
    if circle_every < 1:
        raise ValueError(f"circle_every must be >= 1, got {circle_every}")
    pos = np.asarray(traj.positions)
    steps = pos.shape[0]
    labels = ("RL agent", "other agent")
    for a in (0, 1):
        color = AGENT_COLORS[a]
        ax.plot(pos[:, a, 0], pos[:, a, 1], color=color, lw=1.5, label=labels[a])
        shown = sorted(set(range(0, steps, circle_every)) | {steps - 1})
        for t in shown:
            alpha = 0.15 + 0.6 * t / max(steps - 1, 1)
            ax.add_patch(Circle(pos[t, a], traj.radii[a], facecolor=color, edgecolor=color,
                                alpha=alpha, lw=0.8))
        ax.add_patch(Circle(pos[-1, a], traj.radii[a], fill=False, edgecolor=color, lw=1.5))
        ax.plot(*traj.goals[a], marker="*", ms=12, color=color, mec="k", mew=0.5, ls="none")
    if traj.observed is not None:
        seen = np.asarray(traj.observed)
        ok = np.all(np.isfinite(seen), axis=1)
        if ok.any():
            ax.plot(seen[ok, 0], seen[ok, 1], "x", color=AGENT_COLORS[1], ms=4, alpha=0.6,
                    label="perceived other")
    if perceived is not None:
        p = np.asarray(perceived, dtype=float)
        ax.add_patch(Circle(p, traj.radii[1], fill=False, ls="--", edgecolor="k", lw=1.0))
        if eps_box is not None:
            c, s = np.cos(frame_angle), np.sin(frame_angle)
            e_par, e_orth = np.array([c, s]), np.array([-s, c])
            hx, hy = float(eps_box[0]), float(eps_box[1])
            corners = [p + sx * hx * e_par + sy * hy * e_orth
                       for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
            ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="k", lw=1.0))
    ax.set_aspect("equal")
    if limits is not None:
        ax.set_xlim(limits[0], limits[1])
        ax.set_ylim(limits[2], limits[3])
    else:
        ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if legend:
        ax.legend(loc="upper right", fontsize="x-small", framealpha=0.7)
    return ax


def trajectories(
    trajs: Trajectory | Sequence[Trajectory],
    titles: Sequence[str] | None = None,
    *,
    ncols: int | None = None,
    circle_every: int = 5,
    panel_size: float = 3.5,
    limits: tuple[float, float, float, float] | None = None,
) -> Figure:
    """One panel per finished episode (paper Fig. 5/6 style); returns the ``Figure``.

    ``titles`` (one per episode) default to the outcome; the outcome is always appended.
    All panels share their axis limits so paths compare at a glance: ``limits``
    ``(xmin, xmax, ymin, ymax)`` if given (a path that runs away is then cut at the frame),
    else the extent of all paths and goals.
    """

    items = [trajs] if not isinstance(trajs, Sequence) else list(trajs)
    if not items:
        raise ValueError("need at least one trajectory")
    if titles is not None and len(titles) != len(items):
        raise ValueError(f"expected {len(items)} titles, got {len(titles)}")
    ncols = ncols or min(len(items), 3)
    nrows = -(-len(items) // ncols)
    pts = np.concatenate(
        [np.concatenate([t.positions.reshape(-1, 2), t.goals]) for t in items]
    )
    margin = 0.3 + max(float(np.max(t.radii)) for t in items)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    if limits is not None:
        lo, hi = np.array(limits[0::2], dtype=float), np.array(limits[1::2], dtype=float)
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(panel_size * ncols, panel_size * nrows), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False)
        for k, ax in enumerate(axes.flat):
            if k >= len(items):
                ax.set_axis_off()
                continue
            t = items[k]
            draw_trajectory(ax, t, circle_every=circle_every,
                            limits=(lo[0], hi[0], lo[1], hi[1]), legend=(k == 0))
            outcome = f"{_OUTCOME_TEXT.get(t.outcome, t.outcome)} (vs {t.opponent})"
            ax.set_title(f"{titles[k]}: {outcome}" if titles is not None else outcome,
                         fontsize="small")
    return fig


# --------------------------------------------------------------------------------------------
# Figures of the book's notebooks (the book engineer's section). Same conventions as above:
# each function builds a fresh ``Figure`` (no pyplot state) from a tidy DataFrame and labels
# every axis with its unit; the notebooks choose parameters, call these and ``save_figure``.

_METRIC_LABELS = {
    "collided": ("collisions (% of episodes)", 100.0),
    "reached_goal": ("goal reached (% of episodes)", 100.0),
    "timed_out": ("timed out (% of episodes)", 100.0),
    "certified_rate": ("certified decisions (%)", 100.0),
    "reward": ("reward per episode", 1.0),
    "steps": ("episode length (steps)", 1.0),
    "speed": ("mean speed (m/s)", 1.0),
}
_KIND_LABELS = {"fgst": "FGST attack", "pgd": "PGD attack", "uniform": "uniform noise",
                "none": "no perturbation"}
_MAGNITUDE_SYMBOL = {"fgst": "eps_adv", "pgd": "eps_adv", "uniform": "sigma", "none": ""}


def require_columns(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    """A table a plot reads has these columns and rows (else a ValueError naming them)."""
    missing = [column for column in columns if column not in df.columns]
    if missing:
        raise ValueError(f"{what} lacks column(s) {missing}; has {list(df.columns)}")
    if df.empty:
        raise ValueError(f"{what} is empty")


def save_figure(fig: Figure, out_dir: str | os.PathLike[str], name: str, dpi: int = 130) -> Path:
    """Save ``fig`` as ``out_dir/figures/<name>.png`` (atomically) and return the path.

    Why: the book embeds the executed notebooks' outputs; the PNG files let a reader take a
    figure without opening a notebook, and the notebook tests check that they were written.
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"figure name must be a plain file stem, got {name!r}")
    path = Path(out_dir) / "figures" / f"{name}.png"
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight",
                                                      format="png"))


def training_curves(logs: Mapping[str, pd.DataFrame]) -> Figure:
    """Learning curves from ``carrl.train``'s per-episode CSV logs, one panel per model.

    ``logs`` maps a config name to its log. Collision avoidance shows the rolling goal and
    collision rates, CartPole the rolling episode reward; both the exploration rate (dashed,
    right axis).
    """

    if not logs:
        raise ValueError("no training logs given")
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(6.0 * len(logs), 3.8), layout="constrained")
        axes = fig.subplots(1, len(logs), squeeze=False)[0]
        for ax, (name, log) in zip(axes, logs.items(), strict=True):
            require_columns(log, ("timesteps", "exploration_rate", "mean_reward_100"), name)
            steps = log["timesteps"] / 1e3
            if name != "cartpole" and {"goal_rate_100", "collision_rate_100"} <= set(log.columns):
                ax.plot(steps, 100 * log["goal_rate_100"], label="goal reached")
                ax.plot(steps, 100 * log["collision_rate_100"], label="collision")
                timeout = 1 - log["goal_rate_100"] - log["collision_rate_100"]
                ax.plot(steps, 100 * timeout, label="timeout", color="0.35", lw=1)
                ax.set_ylabel("episodes, rolling mean of 100 (%)")
                ax.set_ylim(-2, 102)
            else:
                ax.plot(steps, log["mean_reward_100"], label="episode reward")
                ax.set_ylabel("reward (steps balanced), rolling mean of 100")
            twin = ax.twinx()
            twin.plot(steps, log["exploration_rate"], color="0.55", ls="--", lw=1,
                      label="exploration rate")
            twin.set_ylabel("exploration rate (probability)", color="0.4")
            twin.set_ylim(0, 1.02)
            twin.grid(False)
            ax.set_xlabel("training steps (thousands)")
            ax.set_title(name)
            lines = ax.get_lines() + twin.get_lines()
            ax.legend(lines, [line.get_label() for line in lines], loc="center right",
                      fontsize="small")
    return fig


def q_bounds_per_action(table: pd.DataFrame, actions_deg: Sequence[float] | None = None) -> Figure:
    """Nominal Q-values and certified lower bounds per action on one state (notebook 01).

    ``table``: one row per (method, action) with columns ``method`` (``"nominal"``, ``"ibp"``,
    ``"fast-lin"``, ``"crown"``, ``"exact"``, ...), ``action`` (index) and ``value``.
    ``actions_deg`` labels the x axis with each action's heading change in degrees. The nominal
    argmax and the argmax of every lower bound are marked.
    """

    require_columns(table, ("method", "action", "value"), "q-value table")
    methods = list(dict.fromkeys(table["method"]))
    palette = dict(zip(methods, sns.color_palette("colorblind", len(methods)), strict=True))
    markers = dict(zip(methods, "o^sDvP*X", strict=False))
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(8.0, 4.2), layout="constrained")
        ax = fig.subplots()
        for method in methods:
            rows = table[table["method"] == method].sort_values("action")
            style = {"lw": 2.2, "ls": "-"} if method == "nominal" else {"lw": 1.0, "ls": ":"}
            ax.plot(rows["action"], rows["value"], marker=markers[method], color=palette[method],
                    label=method, ms=6, **style)
            best = rows.loc[rows["value"].idxmax()]
            ax.plot(best["action"], best["value"], marker="o", ms=15, mfc="none",
                    mec=palette[method], mew=1.8)
        ticks = sorted(table["action"].unique())
        ax.set_xticks(ticks)
        if actions_deg is not None:
            if len(actions_deg) != len(ticks):
                raise ValueError(f"need {len(ticks)} action labels, got {len(actions_deg)}")
            ax.set_xticklabels([f"{a:+.0f}" for a in actions_deg])
            ax.set_xlabel("action: heading change (degrees; + = left)")
        else:
            ax.set_xlabel("action index")
        ax.set_ylabel("Q-value / certified lower bound (expected return)")
        ax.legend(title="ring = argmax", fontsize="small", ncols=2)
    return fig


def _band(ax: Axes, x: pd.Series, mean: pd.Series, lo: pd.Series, hi: pd.Series,
          label: str, color: object, scale: float, dodge: float = 0.0) -> None:
    """Means joined by a line, with their intervals as error bars (shifted by ``dodge`` in x so
    that the bars of neighbouring lines do not hide each other)."""
    mean, lo, hi = (scale * np.asarray(v, dtype=float) for v in (mean, lo, hi))
    err = np.vstack([mean - lo, hi - mean]).clip(min=0)
    ax.errorbar(np.asarray(x, dtype=float) + dodge, mean, yerr=err, marker="o", ms=4, lw=1.6,
                elinewidth=0.9, capsize=2, color=color, label=label)


def _dodges(n: int, x: pd.Series) -> np.ndarray:
    """Small symmetric x offsets for ``n`` lines over the range of ``x``."""
    span = float(np.ptp(np.asarray(x, dtype=float))) or 1.0
    return (np.arange(n) - (n - 1) / 2) * 0.006 * span


@dataclass(frozen=True)
class Panel:
    """One panel of a perturbation x metric grid: its axes and the summary rows it shows."""

    ax: Axes
    kind: str
    metric: str
    col: int
    letter: str
    label: str
    scale: float
    rows: pd.DataFrame
    magnitudes: list[float]
    colors: list[tuple[float, float, float]]


def perturbation_panels(
    summary: pd.DataFrame,
    kinds: Sequence[str],
    metrics: Sequence[str],
    *,
    keys: Sequence[str] = ("perturbation", "magnitude", "eps"),
    panel_size: tuple[float, float] = (4.3, 3.2),
    labels: Mapping[str, tuple[str, float]] | None = None,
) -> tuple[Figure, list[Panel]]:
    """A figure with a row of panels per perturbation kind and a column per metric.

    Checks that ``summary`` (``carrl.evaluate.summarize`` output) has ``keys``, the metrics'
    ``_mean/_lo/_hi`` columns and rows for every kind; each panel carries its kind's rows, their
    magnitudes in order with one colour each, and the metric's label and scale (``labels``,
    default the sweep metrics'), so every curve figure of a sweep reads the same way.
    """
    needed = [*keys, *(f"{m}_{s}" for m in metrics for s in ("mean", "lo", "hi"))]
    require_columns(summary, needed, "summary")
    unknown = [kind for kind in kinds if kind not in set(summary["perturbation"])]
    if unknown:
        raise ValueError(f"summary has no rows for perturbation(s) {unknown}")
    labels = _METRIC_LABELS if labels is None else labels
    width, height = panel_size
    letters = iter("abcdefghijklmnopqrstuvwxyz")
    panels = []
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(width * len(metrics), height * len(kinds)), layout="constrained")
        axes = fig.subplots(len(kinds), len(metrics), squeeze=False)
    for row, kind in enumerate(kinds):
        rows = summary[summary["perturbation"] == kind]
        magnitudes = sorted(rows["magnitude"].unique())
        colors = sns.color_palette("rocket_r", len(magnitudes) + 1)[1:]
        for col, metric in enumerate(metrics):
            label, scale = labels.get(metric, (metric, 1.0))
            panels.append(Panel(axes[row, col], kind, metric, col, next(letters), label, scale,
                                rows, magnitudes, colors))
    return fig, panels


def robustness_vs_eps(
    summary: pd.DataFrame,
    kinds: Sequence[str] = ("fgst", "uniform"),
    metrics: Sequence[str] = ("collided", "reward"),
    *,
    panel_size: tuple[float, float] = (4.3, 3.2),
) -> Figure:
    """The paper's Fig. 3: each metric vs the robustness ``eps``, one line per magnitude.

    ``summary`` is ``carrl.evaluate.summarize(df)`` (columns ``perturbation``, ``magnitude``,
    ``eps``, ``<metric>_mean/_lo/_hi``); rows of panels are ``kinds``, columns ``metrics``.
    Error bars are the 95 % bootstrap intervals.
    """

    fig, panels = perturbation_panels(summary, kinds, metrics, panel_size=panel_size)
    for panel in panels:
        ax = panel.ax
        dodges = _dodges(len(panel.magnitudes), panel.rows["eps"])
        for color, dodge, magnitude in zip(panel.colors, dodges, panel.magnitudes, strict=True):
            line = panel.rows[panel.rows["magnitude"] == magnitude].sort_values("eps")
            _band(ax, line["eps"], line[f"{panel.metric}_mean"], line[f"{panel.metric}_lo"],
                  line[f"{panel.metric}_hi"], f"{magnitude:g} m", color, panel.scale, dodge)
        ax.set_xlabel("robustness eps (m)")
        ax.set_ylabel(panel.label)
        ax.set_title(f"({panel.letter}) {panel.label.split(' (')[0]} under "
                     f"{_KIND_LABELS.get(panel.kind, panel.kind)}", fontsize="medium")
        ax.legend(title=_MAGNITUDE_SYMBOL.get(panel.kind, "magnitude"), fontsize="small",
                  title_fontsize="small")
    return fig


def metric_vs_eps(
    summary: pd.DataFrame,
    metric: str = "reward",
    reference: Sequence[tuple[float, float, str]] = (),
    *,
    ylabel: str | None = None,
) -> Figure:
    """One panel: ``metric`` vs ``eps``, a line (95 % error bars) per perturbation and magnitude.

    For CartPole (notebook 06), where the paper gives single numbers rather than curves:
    ``reference`` holds ``(eps, value, label)`` points drawn as black crosses (the paper's).
    """

    needed = ["perturbation", "magnitude", "eps"] + [f"{metric}_{s}" for s in ("mean", "lo", "hi")]
    require_columns(summary, needed, "summary")
    label, scale = _METRIC_LABELS.get(metric, (metric, 1.0))
    groups = list(summary.groupby(["perturbation", "magnitude"], sort=True))
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(6.5, 4.0), layout="constrained")
        ax = fig.subplots()
        colors = sns.color_palette("colorblind", len(groups))
        dodges = _dodges(len(groups), summary["eps"])
        for color, dodge, ((kind, magnitude), rows) in zip(colors, dodges, groups, strict=True):
            rows = rows.sort_values("eps")
            name = _KIND_LABELS.get(kind, kind)
            if kind != "none":
                name += f", {_MAGNITUDE_SYMBOL.get(kind, 'magnitude')} = {magnitude:g}"
            _band(ax, rows["eps"], rows[f"{metric}_mean"], rows[f"{metric}_lo"],
                  rows[f"{metric}_hi"], name, color, scale, dodge)
        for eps, value, text in reference:
            ax.plot(eps, value, "kX", ms=9)
            ax.annotate(text, (eps, value), xytext=(6, 4), textcoords="offset points",
                        fontsize="small")
        ax.set_xlabel("robustness eps (observation units)")
        ax.set_ylabel(ylabel or label)
        ax.legend(fontsize="small")
    return fig


def best_eps_vs_magnitude(best: pd.DataFrame, kinds: Sequence[str] = ("fgst", "uniform")) -> Figure:
    """The paper's Fig. 4: the reward-maximising ``eps`` vs the perturbation magnitude.

    ``best`` is ``carrl.evaluate.best_eps(df)`` (columns ``perturbation``, ``magnitude``,
    ``best_eps``, ``best_eps_lo``, ``best_eps_hi``). Each panel shows a least-squares line and
    Pearson's r (undefined, and not drawn, when either variable is constant).
    """

    require_columns(best, ("perturbation", "magnitude", "best_eps", "best_eps_lo",
                            "best_eps_hi"), "best-eps table")
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(5.0 * len(kinds), 3.8), layout="constrained")
        axes = fig.subplots(1, len(kinds), squeeze=False)[0]
        for letter, ax, kind in zip("abcdef", axes, kinds, strict=False):
            rows = best[best["perturbation"] == kind].sort_values("magnitude")
            if rows.empty:
                raise ValueError(f"no best-eps rows for perturbation {kind!r}")
            x, y = rows["magnitude"].to_numpy(float), rows["best_eps"].to_numpy(float)
            err = np.vstack([y - rows["best_eps_lo"], rows["best_eps_hi"] - y]).clip(min=0)
            ax.errorbar(x, y, yerr=err, fmt="o", capsize=3, label="best eps (95 % interval)")
            title = f"({letter}) {_KIND_LABELS.get(kind, kind)}"
            if len(x) >= 2 and np.ptp(x) > 0 and np.ptp(y) > 0:
                slope, intercept = np.polyfit(x, y, 1)
                r = float(np.corrcoef(x, y)[0, 1])
                grid = np.linspace(x.min(), x.max(), 50)
                ax.plot(grid, slope * grid + intercept, "--", color="0.3",
                        label=f"fit: {slope:.2f} x + {intercept:.2f}")
                title += f", r = {r:.2f}"
            ax.set_title(title, fontsize="medium")
            symbol = _MAGNITUDE_SYMBOL.get(kind, "magnitude")
            ax.set_xlabel(f"perturbation magnitude {symbol} (m)")
            ax.set_ylabel("reward-maximising eps (m)")
            ax.legend(fontsize="small")
    return fig


def runtime_bars(timings: pd.DataFrame) -> Figure:
    """Per-decision run time of each way of computing the action (notebook 07).

    ``timings``: columns ``what`` (e.g. "nominal forward", "CROWN, 11 separate queries"),
    ``batch`` (observations per call) and ``ms`` (median milliseconds per call); one panel per
    batch size, log scale.
    """

    require_columns(timings, ("what", "batch", "ms"), "timings")
    batches = sorted(timings["batch"].unique())
    order = list(dict.fromkeys(timings["what"]))
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(5.5 * len(batches), 0.45 * len(order) + 1.6), layout="constrained")
        axes = fig.subplots(1, len(batches), squeeze=False)[0]
        for ax, batch in zip(axes, batches, strict=True):
            rows = timings[timings["batch"] == batch]
            sns.barplot(data=rows, y="what", x="ms", order=order, ax=ax, color="#4c72b0")
            for patch, value in zip(ax.patches, rows.set_index("what").loc[order, "ms"],
                                    strict=False):
                ax.annotate(f"{value:.3g} ms", (patch.get_width(), patch.get_y() + 0.5),
                            xytext=(3, 0), textcoords="offset points", va="center",
                            fontsize="small")
            ax.set_xscale("log")
            ax.set_xlabel("median time per call (ms, log scale)")
            ax.set_ylabel("computation")
            ax.set_title(f"batch of {batch} observation{'s' if batch > 1 else ''}")
            ax.margins(x=0.25)
    return fig


def bound_tightness(gaps: pd.DataFrame) -> Figure:
    """How far each relaxation's lower bound lies below the exact minimum, vs ``eps`` (nb 08).

    ``gaps``: one row per (state, action, eps, method) with columns ``eps``, ``method``, ``gap``
    (exact minimum minus the method's lower bound, >= 0) and ``relative_gap`` (``gap`` divided
    by the exact drop ``Q(s) - exact minimum``: 0.1 = the bound drops 10 % further than the true
    worst case). Means with seeded 95 % bootstrap intervals (seaborn), log scales.
    """

    require_columns(gaps, ("eps", "method", "gap", "relative_gap"), "gap table")
    with sns.axes_style("whitegrid"):
        fig = Figure(figsize=(11.0, 4.0), layout="constrained")
        ax_gap, ax_ratio = fig.subplots(1, 2)
        common = {"data": gaps, "x": "eps", "hue": "method", "style": "method", "markers": True,
                  "errorbar": ("ci", 95), "n_boot": 500, "seed": 0}
        sns.lineplot(y="gap", ax=ax_gap, **common)
        ax_gap.set_yscale("log")
        ax_gap.set_ylabel("exact minimum - lower bound (Q units, log scale)")
        ax_gap.set_title("(a) absolute gap to the exact minimum", fontsize="medium")
        sns.lineplot(y="relative_gap", ax=ax_ratio, legend=False, **common)
        ax_ratio.axhline(0.1, color="0.3", lw=0.9, ls="--")
        ax_ratio.annotate("10 %", (ax_ratio.get_xlim()[0], 0.1), xytext=(4, 3),
                          textcoords="offset points", fontsize="small", color="0.3")
        ax_ratio.set_yscale("log")
        ax_ratio.set_ylabel("gap / (Q - exact minimum), log scale")
        ax_ratio.set_title("(b) gap relative to the true worst-case drop", fontsize="medium")
        for ax in (ax_gap, ax_ratio):
            ax.set_xlabel("robustness eps (m)")
    return fig
