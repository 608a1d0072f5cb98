"""carrl.experiments.adaptive: radii that follow the noise, through run_episodes' controller."""

from __future__ import annotations

import numpy as np
import pytest
from sweep_checks import ca_net  # tests/sweep_checks.py

from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.experiments.adaptive import EstimatedEps, OracleEps
from carrl.experiments.episodes import run_episodes
from carrl.policy import CARRLPolicy
from carrl.threats.drift import ScheduledNoise, SigmaEstimator, switching_sigmas
from carrl.threats.perturbations import UniformNoise

N = 8
KEYS = np.stack([np.zeros(N, int), np.arange(N)], axis=1)


def _run(net, noise, eps):
    env = BatchedCollisionAvoidance(paper_cases(0, N), "noncoop")
    return run_episodes(env, CARRLPolicy(net, 0.0, sensor=SENSED_POSITION), noise, eps=eps,
                        keys=KEYS, default_action=5, record=True)


def test_the_oracle_of_a_constant_schedule_is_the_fixed_eps() -> None:
    net = ca_net()
    noise = ScheduledNoise(np.full(5, 0.3), SENSED_POSITION)
    oracle = _run(net, noise, OracleEps(noise, 2.0))
    fixed = _run(net, UniformNoise(0.3, SENSED_POSITION), 0.6)
    np.testing.assert_array_equal(oracle.steps, fixed.steps)
    np.testing.assert_array_equal(oracle.record.actions, fixed.record.actions)
    np.testing.assert_array_equal(oracle.reward, fixed.reward)


def test_the_estimated_eps_follows_the_estimator_step_by_step() -> None:
    net = ca_net()
    noise = ScheduledNoise(switching_sigmas(0.1, 0.5, 10, 200), SENSED_POSITION)
    control = EstimatedEps(SigmaEstimator(SENSED_POSITION, window=5, prior=0.2), 0.5,
                           SENSED_POSITION.k)
    result = _run(net, noise, control)
    # replay the estimator on the recorded observations: the same estimates, in the same order
    replay = SigmaEstimator(SENSED_POSITION, window=5, prior=0.2)
    replay.start(N)
    record = result.record
    for t, (step, rows, sigma) in enumerate(control.history):
        assert step == t and np.array_equal(rows, np.flatnonzero(record.active[t]))
        np.testing.assert_array_equal(sigma, replay.update(record.observed_obs[t, rows], rows))
    assert control.history[0][2].tolist() == [0.2] * N  # the prior first
    zero = _run(net, noise, EstimatedEps(SigmaEstimator(SENSED_POSITION), 0.0, 2))
    nominal = _run(net, noise, 0.0)
    np.testing.assert_array_equal(zero.record.actions, nominal.record.actions)
    with pytest.raises(ValueError, match="scale"):
        EstimatedEps(SigmaEstimator(SENSED_POSITION), -1.0, 2)
    with pytest.raises(TypeError):
        OracleEps(UniformNoise(0.1, SENSED_POSITION), 1.0)
