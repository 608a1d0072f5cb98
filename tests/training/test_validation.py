"""carrl.training.validation: the greedy rewards that selection sees, on held-out seeds only."""

from __future__ import annotations

import numpy as np
import pytest

from carrl.domains.cartpole.env import CARTPOLE_NOISE_SIGMA
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.models import load_model
from carrl.training.validation import validation_rewards


def test_rewards_per_sigma_are_the_sweeps_episodes_on_validation_seeds() -> None:
    model = load_model("cartpole")
    out = validation_rewards(model, (0.0, CARTPOLE_NOISE_SIGMA), seeds=(100, 101),
                             episodes_per_seed=3)
    assert set(out) == {0.0, CARTPOLE_NOISE_SIGMA} and all(len(v) == 6 for v in out.values())
    rows = sweep(SweepConfig(model, "cartpole", perturbations={"uniform": [CARTPOLE_NOISE_SIGMA]},
                             seeds=(100, 101), episodes=3), cache=False, progress=False)
    # exact on any CPU: rewards are whole numbers (steps balanced)
    np.testing.assert_array_equal(out[CARTPOLE_NOISE_SIGMA], rows.sort_values(["seed", "episode"])
                                  ["reward"].to_numpy())


def test_evaluation_seeds_and_bad_sigmas_are_refused() -> None:
    model = load_model("cartpole")
    with pytest.raises(ValueError, match="evaluation seeds"):
        validation_rewards(model, seeds=(0,))
    with pytest.raises(ValueError, match="sigmas"):
        validation_rewards(model, (-0.1,), seeds=(100,), episodes_per_seed=1)
    with pytest.raises(ValueError, match="episodes_per_seed"):
        validation_rewards(model, seeds=(100,), episodes_per_seed=0)
