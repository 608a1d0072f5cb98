"""The adversarial-agent page's protocol and rule (ours), on worlds where each verdict is true."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from carrl.experiments.seeds import EVALUATION_SEEDS, VALIDATION_SEEDS
from carrl.paper.adversarial_agents import (
    COEFFICIENTS,
    OUTCOMES,
    adversarial_grid,
    paired_effects,
    select_eps,
    sweep_configs,
    verdict,
)
from carrl.paper.protocol import grid


def rows(reward_by_eps: dict[float, np.ndarray], kind: str = "none",
         collided_by_eps: dict[float, np.ndarray] | None = None) -> pd.DataFrame:
    """Sweep-like rows: one per (eps, episode), two seeds."""
    out = []
    for eps, reward in reward_by_eps.items():
        n = len(reward)
        collided = np.zeros(n, bool) if collided_by_eps is None else collided_by_eps[eps]
        out.append(pd.DataFrame({"perturbation": kind, "eps": eps, "seed": np.arange(n) % 2,
                                 "episode": np.arange(n) // 2, "reward": reward,
                                 "collided": collided, "timed_out": ~collided & (reward == 0)}))
    return pd.concat(out, ignore_index=True)


def test_the_rule_returns_every_verdict() -> None:
    assert verdict(0.01, 0.2) == "helps"
    assert verdict(-0.2, -0.01) == "hurts"
    assert verdict(-0.1, 0.1) == verdict(0.0, 0.0) == verdict(0.0, 0.3) == "no clear effect"
    assert set(OUTCOMES) == {"helps", "hurts", "no clear effect"}
    with pytest.raises(ValueError, match="lo <= hi"):
        verdict(0.2, 0.1)


@pytest.mark.parametrize(("shift", "expected"), [(0.3, "helps"), (-0.3, "hurts"),
                                                 (0.0, "no clear effect")])
def test_paired_effects_on_worlds_where_carrl_helps_hurts_or_not(shift: float,
                                                                  expected: str) -> None:
    """The DQN's reward varies a lot between episodes; CARRL's differs by ``shift`` on each
    episode plus small noise: pairing by episode sees the shift."""
    rng = np.random.default_rng(1)
    dqn = rng.choice([-0.25, 0.0, 1.0], 200)
    carrl = dqn + shift + rng.normal(0, 0.05, 200)
    world = rows({0.0: dqn, 0.1: carrl})
    (effect,) = paired_effects(world, {"none": 0.1}).to_dict("records")
    assert effect["verdict"] == expected and effect["n"] == 200
    assert effect["diff_reward_lo"] <= effect["diff_reward_mean"] <= effect["diff_reward_hi"]
    assert effect["diff_reward_mean"] == pytest.approx(shift, abs=0.02)
    # the difference of two means against the mean of the differences: float64 sums of 200
    # terms below 1.5 in size, each within 200 roundings of 2^-53 of the sum's magnitude
    assert effect["carrl_reward"] - effect["dqn_reward"] == pytest.approx(
        effect["diff_reward_mean"], abs=4 * 200 * 2.0**-53 * 1.5)


def test_eps_star_zero_is_the_dqn_itself() -> None:
    world = rows({0.0: np.array([1.0, -0.25, 0.0, 1.0]), 0.1: np.array([1.0, 1.0, 1.0, 1.0])})
    (effect,) = paired_effects(world, {"none": 0.0}).to_dict("records")
    assert effect["diff_reward_mean"] == effect["diff_reward_lo"] == effect["diff_reward_hi"] == 0
    assert effect["verdict"] == "no clear effect"


def test_unpaired_episodes_are_refused() -> None:
    world = rows({0.0: np.zeros(6), 0.1: np.zeros(6)})
    with pytest.raises(ValueError, match="not the same episodes"):
        paired_effects(world.iloc[:-1], {"none": 0.1})


def test_selection_picks_the_best_mean_reward_smallest_on_a_tie() -> None:
    selection = pd.concat([
        rows({0.0: np.zeros(4), 0.1: np.full(4, 0.5), 0.2: np.full(4, 0.5)}, "none"),
        rows({0.0: np.full(4, 0.3), 0.1: np.zeros(4), 0.2: np.full(4, 0.2)}, "fgst"),
    ], ignore_index=True)
    assert select_eps(selection) == {"none": 0.1, "fgst": 0.0}


def test_selection_and_judged_episodes_are_apart() -> None:
    """eps* is chosen on generated cases of validation seeds, judged on the paper's cases of the
    evaluation seeds: never the same episodes."""
    for mode in ("smoke", "quick", "full"):
        g = adversarial_grid(mode)
        assert set(g.selection_seeds) <= set(VALIDATION_SEEDS)
        assert not set(g.selection_seeds) & set(EVALUATION_SEEDS)
        assert g.eps == grid(mode).eps and g.fgst == grid(mode).strongest["fgst"]
        configs = sweep_configs(mode, "collision-avoidance")
        assert {c for c, _ in configs} == set(g.coefficients)
        for (c, role), config in configs.items():
            opts = config.options
            assert opts["opponent"] == "adversarial" and opts["adversarial_c"] == c
            assert opts["cases"] == ("paper" if role == "evaluation" else "generated")
            assert config.seeds == (g.seeds if role == "evaluation" else g.selection_seeds)
    full = adversarial_grid("full")
    assert full.coefficients == COEFFICIENTS and full.seeds == EVALUATION_SEEDS
    assert full.episodes == 100 and len(full.selection_seeds) == 2
