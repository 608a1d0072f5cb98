"""Figure helpers shared by every page: the house style, labels, saving, panel grids.

Every figure function returns a ``matplotlib.figure.Figure``; pages save them with
``save_figure``. Domain figures live in their domain (``carrl.domains.<name>.figures``), the
paper's in ``carrl.paper.figures``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from pandas.io.formats.style import Styler

from carrl.io import atomic_write

__all__ = ["AGENT_COLORS", "KIND_LABELS", "MAGNITUDE_SYMBOL", "METRIC_LABELS", "Panel", "band",
           "dodges", "interval_table", "perturbation_panels", "require_columns", "save_figure",
           "table"]

AGENT_COLORS = ("#1f77b4", "#d62728")  # RL agent blue, other agent red


METRIC_LABELS = {
    "collided": ("collisions (% of episodes)", 100.0),
    "reached_goal": ("goal reached (% of episodes)", 100.0),
    "timed_out": ("timed out (% of episodes)", 100.0),
    "certified_rate": ("certified decisions (%)", 100.0),
    "reward": ("reward per episode", 1.0),
    "steps": ("episode length (steps)", 1.0),
    "speed": ("mean speed (m/s)", 1.0),
}


KIND_LABELS = {"fgst": "FGST attack", "pgd": "PGD attack", "uniform": "uniform noise",
                "none": "no perturbation"}


MAGNITUDE_SYMBOL = {"fgst": "eps_adv", "pgd": "eps_adv", "uniform": "sigma", "none": ""}


def table(frame: pd.DataFrame, labels: Mapping[str, str] | None = None,
          digits: int | Mapping[str, int] = 3, index: bool = False) -> Styler:
    """A DataFrame as a page shows it: readable column names, rounded floats, no row numbers.

    Why one function: every page's tables look alike, and what a reader sees is decided in one
    place rather than by each notebook's ``round`` and ``set_index``. Text is never cut (a
    Styler shows whole cells), and the book's stylesheet scrolls a wide table inside the page.

    :param frame: the table; its columns are renamed by ``labels`` (others are kept as named)
    :param labels: column name -> heading a reader understands, e.g. ``{"ci_lo": "95% CI low"}``
    :param digits: decimals shown for float columns (and float index levels): one number for
        all, or per column or index level (by the shown heading; those not named get 3)
    :param index: keep the row index (only where it is a meaningful label, not 0, 1, 2, ...)
    """
    if not isinstance(frame, pd.DataFrame):
        raise TypeError(f"table needs a pandas DataFrame, got {type(frame).__name__}")
    shown = frame.rename(columns=dict(labels or {}))
    per_column = dict(digits) if isinstance(digits, Mapping) else {}
    levels = [str(n) for n in shown.index.names if n is not None] if index else []
    unknown = sorted(set(per_column) - {str(c) for c in shown.columns} - set(levels))
    if unknown:
        raise ValueError(f"digits names column(s) {unknown} that the table does not have; "
                         f"it has {[str(c) for c in shown.columns]}")
    default = 3 if isinstance(digits, Mapping) else digits
    if any(not isinstance(d, int) or d < 0 for d in (default, *per_column.values())):
        raise ValueError(f"digits must be integers >= 0, got {digits!r}")
    styler = shown.style
    for column in shown.columns:
        if pd.api.types.is_float_dtype(shown[column]):
            styler = styler.format(precision=per_column.get(str(column), default),
                                   subset=[column], na_rep="–")
        elif shown[column].isna().any():  # a missing label or verdict: a dash, never "nan"
            styler = styler.format(na_rep="–", subset=[column])
    if not index:
        return styler.hide(axis="index")
    for level, name in enumerate(shown.index.names):
        values = shown.index.get_level_values(level)
        if pd.api.types.is_float_dtype(values):
            styler = styler.format_index(precision=per_column.get(str(name), default), axis=0,
                                         level=level)
    return styler


def interval_table(summary: pd.DataFrame, by: Sequence[str], metrics: Sequence[str],
                   labels: Mapping[str, tuple[str, float]] | None = None) -> pd.DataFrame:
    """Each metric of a ``summarize`` table as two readable columns: the mean and its interval.

    Rates become percentages with one decimal (``METRIC_LABELS``), other metrics keep three
    decimals; the interval is text ``[lo, hi]`` in the same unit. Why: the
    ``<metric>_mean/_lo/_hi`` columns are for code, and three of them per metric do not fit a
    page.

    :param summary: ``carrl.experiments.stats.summarize`` output.
    :param by: the columns that name a row (kept first, as they are).
    :param metrics: the metrics to show, in order.
    :param labels: ``metric -> (heading, scale)`` for metrics ``METRIC_LABELS`` lacks.
    """
    known = {**METRIC_LABELS, **dict(labels or {})}
    unknown = [m for m in metrics if m not in known]
    if unknown:
        raise ValueError(f"no heading for metric(s) {unknown}: pass labels={{name: (heading, "
                         f"scale)}}")
    require_columns(summary, [*by, *(f"{m}_{p}" for m in metrics for p in ("mean", "lo", "hi"))],
                    "the summary")
    shown = summary[list(by)].copy()
    for metric in metrics:
        heading, scale = known[metric]
        decimals = 1 if scale == 100.0 else 3
        lo, hi = scale * summary[f"{metric}_lo"], scale * summary[f"{metric}_hi"]
        shown[heading] = (scale * summary[f"{metric}_mean"]).round(decimals)
        shown[f"{heading}: 95 % CI"] = [
            "–" if np.isnan(a) or np.isnan(b) else f"[{a:.{decimals}f}, {b:.{decimals}f}]"
            for a, b in zip(lo, hi, strict=True)]
    return shown.reset_index(drop=True)


def require_columns(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    """A table a plot reads has these columns and rows (else a ValueError naming them).

    :param df: the table.
    :param columns: the columns it must have.
    :param what: its name in the error message.
    """
    missing = [column for column in columns if column not in df.columns]
    if missing:
        raise ValueError(f"{what} lacks column(s) {missing}; has {list(df.columns)}")
    if df.empty:
        raise ValueError(f"{what} is empty")


def save_figure(fig: Figure, out_dir: str | os.PathLike[str], name: str, dpi: int = 200) -> Path:
    """Save ``fig`` as ``out_dir/figures/<name>.png`` (atomically) and return the path.

    Why: the book embeds the executed notebooks' outputs; the PNG files let a reader take a
    figure without opening a notebook, and the notebook tests check that they were written.

    :param fig: the figure.
    :param out_dir: the run's output folder (the PNG goes to its ``figures/``).
    :param name: the file stem: no ``/``, not starting with ``.``.
    :param dpi: the PNG's resolution.
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"figure name must be a plain file stem, got {name!r}")
    path = Path(out_dir) / "figures" / f"{name}.png"
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight",
                                                      format="png"))


def band(ax: Axes, x: pd.Series, mean: pd.Series, lo: pd.Series, hi: pd.Series,
          label: str, color: object, scale: float, dodge: float = 0.0) -> None:
    """Means joined by a line, with their intervals as error bars (shifted by ``dodge`` in x so
    that the bars of neighbouring lines do not hide each other).

    :param ax: the axes to draw on.
    :param x: the x values.
    :param mean: the means.
    :param lo: the intervals' lower ends.
    :param hi: the intervals' upper ends.
    :param label: the legend label.
    :param color: the matplotlib colour.
    :param scale: multiplies ``mean``, ``lo`` and ``hi`` (100: fractions shown as percent).
    :param dodge: the x shift, in x units.
    """
    mean, lo, hi = (scale * np.asarray(v, dtype=float) for v in (mean, lo, hi))
    err = np.vstack([mean - lo, hi - mean]).clip(min=0)
    ax.errorbar(np.asarray(x, dtype=float) + dodge, mean, yerr=err, marker="o", ms=4, lw=1.6,
                elinewidth=0.9, capsize=2, color=color, label=label)


def dodges(n: int, x: pd.Series) -> np.ndarray:
    """Small symmetric x offsets for ``n`` lines over the range of ``x``.

    :param n: the number of lines.
    :param x: the x values they share (offsets scale with their range).
    """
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

    Checks that ``summary`` (``carrl.experiments.stats.summarize`` output) has ``keys``, the
    metrics' ``_mean/_lo/_hi`` columns and rows for every kind; each panel carries its kind's rows,
    their magnitudes in order with one colour each, and the metric's label and scale (``labels``,
    default the sweep metrics'), so every curve figure of a sweep reads the same way.

    :param summary: ``summarize`` output.
    :param kinds: the perturbation kinds, one row of panels each.
    :param metrics: the metrics, one column each.
    :param keys: the columns ``summary`` must have besides the metrics'.
    :param panel_size: one panel's ``(width, height)`` in inches.
    :param labels: metric -> ``(axis label, scale)`` (default ``METRIC_LABELS``).
    """
    needed = [*keys, *(f"{m}_{s}" for m in metrics for s in ("mean", "lo", "hi"))]
    require_columns(summary, needed, "summary")
    unknown = [kind for kind in kinds if kind not in set(summary["perturbation"])]
    if unknown:
        raise ValueError(f"summary has no rows for perturbation(s) {unknown}")
    labels = METRIC_LABELS if labels is None else labels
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
