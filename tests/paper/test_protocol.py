"""carrl.paper.protocol: the full mode is the paper's protocol, the Fig. 3 and Fig. 4 pages share
one sweep configuration, the swap scenarios have the geometry they claim, and the "paper" label is
given only when the parameters equal the paper's."""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest
from repo import ROOT  # tests/repo.py

from carrl.domains.collision_avoidance.cases import paths_conflict
from carrl.domains.collision_avoidance.sensor import SENSED_POSITION
from carrl.paper.protocol import (
    CARTPOLE_CLAIMS,
    CARTPOLE_SETTING,
    CLAIMS,
    MODES,
    PAPER_SETTING,
    THRESHOLDS,
    RobustnessGrid,
    check_mode,
    fig3_config,
    grid,
    paper_label,
    setting_differences,
    swaps,
    with_unperturbed,
)


def test_full_mode_is_the_papers_protocol() -> None:
    g = grid("full")
    assert g.seeds == (0, 1, 2, 3, 4) and g.episodes == 100
    assert {0.17, 0.23} <= set(g.fgst) and {0.28, 0.55} <= set(g.uniform)
    assert g.named_fgst == (0.17, 0.23) and g.named_uniform == (0.28, 0.55)
    assert g.eps[0] == 0.0 and 0.1 in g.eps and max(g.eps) >= 0.3
    config = fig3_config("full")
    assert config.method == "fast-lin" and config.p == math.inf
    assert config.sensor == SENSED_POSITION.name
    assert config.options["cases"] == "paper" and config.options["opponent"] == "mixed"
    assert config.n_episodes == len(g.eps) * (1 + len(g.fgst) + len(g.uniform)) * 500


def test_every_mode_s_grid_is_pinned() -> None:
    """The grids the book's timings, the docs and the verdicts are about (a change is a
    deliberate edit of this test too)."""
    full, quick, smoke = grid("full"), grid("quick"), grid("smoke")
    assert full.eps == (0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4)
    assert full.fgst == (0.05, 0.1, 0.17, 0.23, 0.3) and full.uniform == (0.1, 0.28, 0.4, 0.55)
    assert quick.eps == (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)
    assert quick.fgst == (0.1, 0.17, 0.23) and quick.uniform == (0.28, 0.55)
    assert (quick.seeds, quick.episodes) == ((0, 1), 50)
    assert smoke.eps == (0.0, 0.1) and smoke.fgst == (0.23,) and smoke.uniform == (0.55,)
    assert (smoke.seeds, smoke.episodes) == ((0,), 8)


@pytest.mark.parametrize("mode", MODES)
def test_fig3_and_fig4_share_one_configuration(mode: str) -> None:
    assert fig3_config(mode) == fig3_config(mode)  # the same cache key on both pages
    crown = fig3_config(mode, method="crown", perturbations=grid(mode).named_perturbations())
    assert crown.eps == fig3_config(mode).eps and crown.method == "crown"
    assert set(crown.perturbations) <= set(fig3_config(mode).perturbations)


def test_modes_are_checked() -> None:
    assert check_mode("quick") == "quick"
    for bad in ("fast", None, 3):
        with pytest.raises(ValueError, match="mode must be one of"):
            check_mode(bad)
    with pytest.raises(ValueError, match="mode must be one of"):
        grid("paper")


def test_a_grid_refuses_inconsistent_values() -> None:
    good = dict(eps=(0.0, 0.1), fgst=(0.2,), uniform=(0.3,), named_fgst=(0.2,),
                named_uniform=(0.3,), seeds=(0,), episodes=2, comparison_eps=(0.0,))
    RobustnessGrid(**good)
    for change, match in (({"eps": (0.1, 0.0)}, "sorted"), ({"eps": (0.1, 0.2)}, "start at 0"),
                          ({"named_fgst": (0.5,)}, "named magnitudes"),
                          ({"comparison_eps": (0.0, 0.3)}, "subset")):
        with pytest.raises(ValueError, match=match):
            RobustnessGrid(**(good | change))


def test_with_unperturbed_copies_the_none_rows_into_each_kind() -> None:
    frame = pd.DataFrame({"perturbation": ["none", "fgst", "uniform"],
                          "magnitude": [0.0, 0.2, 0.3], "eps": [0.0, 0.0, 0.0],
                          "reward": [1.0, 0.5, 0.6]})
    out = with_unperturbed(frame)
    assert len(out) == 5
    zero = out[(out["magnitude"] == 0.0)].set_index("perturbation")["reward"]
    assert zero.to_dict() == {"none": 1.0, "fgst": 1.0, "uniform": 1.0}
    with pytest.raises(ValueError, match="no 'none' rows"):
        with_unperturbed(frame.iloc[1:])


@pytest.mark.parametrize("mode", MODES)
def test_swaps_are_head_on_with_the_papers_radii(mode: str) -> None:
    protocol = swaps(mode)
    canonical = protocol.canonical()
    (sx, sy, gx, gy, v0, r0), (ox, oy, hx, hy, v1, r1) = canonical
    assert (sy, gy, oy, hy) == (0.0, 0.0, 0.0, 0.0)  # one line: head-on
    assert (ox, oy, hx, hy) == (gx, gy, sx, sy)  # each starts on the other's goal
    assert r0 == r1 == 0.5 and v0 == v1 == 1.0
    family = protocol.family()
    assert len(family) == len(protocol.offsets) * len(protocol.speeds)
    assert np.all(family[:, :, 5] == 0.5)
    offsets = family[:, 1, 1]
    assert np.all(np.abs(offsets) < family[:, 0, 5] + family[:, 1, 5])  # straight paths collide
    assert np.all(paths_conflict(family))
    assert 0.0 in set(offsets) and 1.0 in set(family[:, 1, 4])  # the canonical is a member
    assert np.all(family[:, 1, 1] == family[:, 1, 3])  # the other agent moves along x only
    assert protocol.family(radius=0.3)[:, :, 5].max() == 0.3


def test_paper_label_only_for_the_papers_setting() -> None:
    same = {"seeds": 5, "episodes": 100, "method": "fast-lin", "eps_fig6": [0, 0.1, 0.2, 0.3,
                                                                             0.4, 1.0]}
    assert setting_differences(same) == []
    assert paper_label(same) == "paper"
    label = paper_label({"seeds": 2, "episodes": 50, "method": "fast-lin"})
    assert label.startswith("paper (for another setting: ")
    assert "seeds = 2 (paper: 5)" in label and "episodes = 50 (paper: 100)" in label
    assert "method" not in label
    assert paper_label({"sigma_fig5": 0.3}) != "paper"
    with pytest.raises(ValueError, match="not part of the paper's setting"):
        paper_label({"n_jobs": 2})


def test_cartpole_paper_label() -> None:
    same = {"seeds": 5, "episodes": 100, "sigma": 0.25, "eps": 0.05, "method": "fast-lin",
            "p": math.inf, "net_arch": (4, 4)}
    assert paper_label(same, CARTPOLE_SETTING) == "paper"
    label = paper_label({**same, "sigma": 0.3}, CARTPOLE_SETTING)
    assert "sigma = 0.3 (paper: 0.25)" in label
    with pytest.raises(ValueError, match="not part of the paper's setting"):
        paper_label({"cases": "paper"}, CARTPOLE_SETTING)
    assert set(CARTPOLE_CLAIMS) >= {"noise", "carrl", "vector_eps"}


def test_full_mode_parameters_get_the_paper_label() -> None:
    g = grid("full")
    label = paper_label({"model": "collision-avoidance", "seeds": len(g.seeds),
                         "episodes": g.episodes, "opponent": "mixed", "method": "fast-lin",
                         "cases": "paper"})
    assert label == "paper"
    assert PAPER_SETTING["sigma_fig5"] == 0.4 and PAPER_SETTING["radius"] == 0.5


def test_every_quoted_claim_is_checked_by_a_page() -> None:
    notebooks = ROOT / "notebooks"
    sources = "".join(path.read_text() for path in notebooks.glob("[0-9][0-9]_*.py"))
    # The Fig. 3 and Fig. 4 pages judge their claims with the rules of this module:
    assert "robustness_claims import" in sources
    sources += (ROOT / "carrl" / "paper" / "robustness_claims.py").read_text()
    for name, quote in CLAIMS.items():
        assert len(quote) > 20
        assert f'CLAIMS["{name}"]' in sources, name


def test_every_threshold_is_stated_once_with_its_source_and_used() -> None:
    notebooks = ROOT / "notebooks"
    sources = "".join(path.read_text() for path in notebooks.glob("[0-9][0-9]_*.py"))
    sources += (ROOT / "carrl" / "paper" / "robustness_claims.py").read_text()
    for name, threshold in THRESHOLDS.items():
        assert len(threshold.source) > 30, name
        assert f'THRESHOLDS["{name}"]' in sources, name
        if threshold.partly is not None:
            assert threshold.pair == (threshold.reproduced, threshold.partly)
    # no rule on a page takes a number of its own
    assert not re.search(r"\b(at_most|at_least)\([^,()]*(\([^()]*\))?[^,()]*,\s*[0-9]", sources)
    with pytest.raises(ValueError, match="one bound only"):
        _ = THRESHOLDS["typical"].pair
