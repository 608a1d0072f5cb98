"""The book's figure functions in carrl.figures: they draw labelled axes from tidy tables and
refuse tables that lack what they need (the notebooks exercise them on real data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from carrl import figures
from carrl.paper import figures as plots


def _summary(kinds=("fgst", "uniform"), eps=(0.0, 0.1, 0.2)) -> pd.DataFrame:
    rows = []
    for kind in kinds:
        for magnitude in (0.1, 0.2):
            for e in eps:
                row = {"perturbation": kind, "magnitude": magnitude, "eps": e}
                for metric in ("collided", "reward"):
                    row |= {f"{metric}_mean": 0.5 - e, f"{metric}_lo": 0.4 - e,
                            f"{metric}_hi": 0.6 - e}
                rows.append(row)
    return pd.DataFrame(rows)


def _labelled(fig: Figure) -> None:
    assert isinstance(fig, Figure)
    for ax in fig.axes:
        if ax.get_visible() and ax.has_data():
            assert ax.get_ylabel()
            # a twin axis (e.g. the exploration rate) shares the x label of its sibling
            siblings = ax.get_shared_x_axes().get_siblings(ax)
            assert any(other.get_xlabel() for other in siblings)


def test_robustness_vs_eps_has_one_panel_per_kind_and_metric() -> None:
    fig = plots.robustness_vs_eps(_summary())
    assert len(fig.axes) == 4
    _labelled(fig)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "robustness eps (m)"
    assert "collisions" in ax.get_ylabel()
    # collision rates are drawn in percent, one line with error bars per magnitude
    assert len(ax.containers) == 2
    data_line, _, (bars,) = ax.containers[0].lines
    np.testing.assert_allclose(data_line.get_ydata(), [50.0, 40.0, 30.0])
    assert len(bars.get_segments()) == 3
    with pytest.raises(ValueError, match="no rows for perturbation"):
        plots.robustness_vs_eps(_summary(kinds=("fgst",)), kinds=("pgd",))
    with pytest.raises(ValueError, match="lacks column"):
        plots.robustness_vs_eps(_summary().drop(columns="reward_lo"))


def test_metric_vs_eps_draws_reference_points() -> None:
    fig = plots.metric_vs_eps(_summary(kinds=("uniform",)), "reward", [(0.05, 0.3, "paper")])
    _labelled(fig)
    crosses = [line for line in fig.axes[0].get_lines() if line.get_marker() == "X"]
    assert len(fig.axes[0].containers) == 2  # two magnitudes
    assert len(crosses) == 1


def test_best_eps_vs_magnitude_fits_a_line_and_reports_r() -> None:
    best = pd.DataFrame({
        "perturbation": ["fgst"] * 3 + ["uniform"] * 3,
        "magnitude": [0.1, 0.2, 0.3] * 2,
        "best_eps": [0.05, 0.1, 0.15, 0.1, 0.1, 0.1],
    })
    best["best_eps_lo"], best["best_eps_hi"] = best["best_eps"] - 0.02, best["best_eps"] + 0.02
    fig = plots.best_eps_vs_magnitude(best)
    _labelled(fig)
    assert fig.axes[0].get_title().endswith("r = 1.00")
    assert "r =" not in fig.axes[1].get_title()  # constant best eps: r undefined, not drawn
    with pytest.raises(ValueError, match="no best-eps rows"):
        plots.best_eps_vs_magnitude(best, kinds=("pgd",))


def test_other_book_figures_and_save_figure(tmp_path: Path) -> None:
    table = pd.DataFrame([{"method": m, "action": a, "value": float(a) - k}
                          for k, m in enumerate(("nominal", "crown")) for a in range(3)])
    _labelled(plots.q_bounds_per_action(table, actions_deg=[-30, 0, 30]))
    with pytest.raises(ValueError, match="action labels"):
        plots.q_bounds_per_action(table, actions_deg=[0])
    timings = pd.DataFrame({"what": ["a", "b"] * 2, "batch": [1, 1, 8, 8], "ms": [1, 2, 3, 4]})
    _labelled(plots.runtime_bars(timings))
    gaps = pd.DataFrame({"eps": [0.1, 0.1, 0.2, 0.2], "method": ["crown", "ibp"] * 2,
                         "gap": [1e-4, 1e-1, 1e-3, 2e-1], "relative_gap": [0.01, 1, 0.02, 2]})
    fig = plots.bound_tightness(gaps)
    _labelled(fig)
    log = pd.DataFrame({"timesteps": [10, 20], "exploration_rate": [1.0, 0.5],
                        "mean_reward_100": [0.0, 1.0], "goal_rate_100": [0.1, 0.5],
                        "collision_rate_100": [0.5, 0.2]})
    _labelled(plots.training_curves({"collision-avoidance": log, "cartpole": log}))
    with pytest.raises(ValueError, match="no training logs"):
        plots.training_curves({})
    path = figures.save_figure(fig, tmp_path, "tightness")
    assert path == tmp_path / "figures" / "tightness.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["tightness.png"]
    with pytest.raises(ValueError, match="plain file stem"):
        figures.save_figure(fig, tmp_path, "../escape")


def test_table_renames_rounds_and_hides_row_numbers():
    frame = pd.DataFrame({"ci_lo": [0.123456, 2.0], "policy": ["nominal", "CARRL"]}, index=[31, 43])
    html = figures.table(frame, {"ci_lo": "95% CI low"}, digits=2).to_html()
    assert "95% CI low" in html and "ci_lo" not in html
    assert "0.12" in html and "0.1234" not in html
    assert ">31<" not in html and ">43<" not in html
    assert ">31<" in figures.table(frame, index=True).to_html()
    with pytest.raises(TypeError, match="DataFrame"):
        figures.table(frame.to_dict())
    with pytest.raises(ValueError, match="digits"):
        figures.table(frame, digits=-1)


def test_table_shows_a_missing_label_as_a_dash_never_nan():
    frame = pd.DataFrame({"metric": ["reward", "collided"], "verdict": ["helps", np.nan],
                          "value": [0.5, np.nan]})
    html = figures.table(frame).to_html()
    assert ">nan<" not in html and html.count(">–<") == 2 and ">helps<" in html


def test_table_digits_per_column():
    frame = pd.DataFrame({"eps": [0.05, 0.1], "collisions %": [12.3456, 7.0], "r": [0.98765, 1.0]})
    html = figures.table(frame, digits={"eps": 2, "collisions %": 1}).to_html()
    assert "0.05" in html and "12.3<" in html and "12.35" not in html
    assert "0.988" in html  # columns not named keep 3 decimals
    with pytest.raises(ValueError, match="does not have"):
        figures.table(frame, digits={"epsilon": 2})
    indexed = figures.table(frame.set_index("eps"), digits={"eps": 2}, index=True).to_html()
    assert ">0.05<" in indexed and "0.050000" not in indexed  # float index levels too
    with pytest.raises(ValueError, match="digits"):
        figures.table(frame, digits={"eps": -1})


def test_interval_table_shows_rates_in_percent_with_their_interval():
    summary = pd.DataFrame({"policy": ["DQN", "CARRL"], "collided_mean": [0.5, 0.125],
                            "collided_lo": [0.25, 0.0], "collided_hi": [0.75, np.nan],
                            "closest_gap_mean": [0.1234, 0.5], "closest_gap_lo": [0.1, 0.4],
                            "closest_gap_hi": [0.2, 0.6]})
    shown = figures.interval_table(summary, ["policy"], ["collided", "closest_gap"],
                                   {"closest_gap": ("closest gap (m)", 1.0)})
    assert list(shown.columns) == ["policy", "collisions (% of episodes)",
                                   "collisions (% of episodes): 95 % CI", "closest gap (m)",
                                   "closest gap (m): 95 % CI"]
    assert list(shown["collisions (% of episodes)"]) == [50.0, 12.5]
    assert list(shown["collisions (% of episodes): 95 % CI"]) == ["[25.0, 75.0]", "–"]
    assert shown["closest gap (m): 95 % CI"][0] == "[0.100, 0.200]"
    with pytest.raises(ValueError, match="no heading"):
        figures.interval_table(summary, ["policy"], ["closest_gap"])
    with pytest.raises(ValueError, match="lacks column"):
        figures.interval_table(summary, ["policy"], ["reward"])
