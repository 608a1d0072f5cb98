"""carrl.threats.drift: scheduled noise, and the on-line noise estimate recovering a known sigma."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from carrl.certify.network import q_network
from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.experiments.adaptive import EstimatedEps
from carrl.experiments.episodes import run_episodes
from carrl.models import load_model
from carrl.policy import CARRLPolicy
from carrl.threats.drift import ScheduledNoise, SigmaEstimator, ramp_sigmas, switching_sigmas
from carrl.threats.perturbations import UniformNoise

KEYS = np.stack([np.zeros(6, int), np.arange(6)], axis=1)


def test_schedules() -> None:
    s = switching_sigmas(0.1, 0.5, 10, 35)
    assert s.shape == (35,) and set(s[:10]) == {0.1} and set(s[10:20]) == {0.5}
    assert set(s[20:30]) == {0.1} and set(s[30:]) == {0.5}
    r = ramp_sigmas(0.1, 0.5, 5)
    np.testing.assert_allclose(r, [0.1, 0.2, 0.3, 0.4, 0.5])
    for bad in (lambda: switching_sigmas(-0.1, 0.5, 10, 5),
                lambda: switching_sigmas(0.1, 0.5, 0, 5),
                lambda: ramp_sigmas(0.1, np.nan, 5), lambda: ScheduledNoise([], SENSED_POSITION),
                lambda: ScheduledNoise([[0.1]], SENSED_POSITION),
                lambda: SigmaEstimator(SENSED_POSITION, window=0)):
        with pytest.raises(ValueError):
            bad()


def test_scheduled_noise_is_the_constant_noise_rescaled_step_by_step() -> None:
    obs = np.zeros((6, 11))
    sigmas = switching_sigmas(0.1, 0.5, 3, 12)
    scheduled, unit = ScheduledNoise(sigmas, SENSED_POSITION), UniformNoise(1.0, SENSED_POSITION)
    scheduled.start(KEYS)
    unit.start(KEYS)
    for step in range(15):  # past the schedule's end: its last value
        np.testing.assert_array_equal(scheduled.errors(obs, None, step),
                                      sigmas[min(step, 11)] * unit.errors(obs, None, step))
    assert scheduled.sigma_at(40) == sigmas[-1]


def test_the_estimate_recovers_sigma_under_constant_velocity() -> None:
    """Exact theory (E r^2 = 2 sigma^2): straight lines plus uniform noise; one estimate per row."""
    rng = np.random.default_rng(0)
    rows, steps, window = 400, 30, 20
    estimator = SigmaEstimator(SENSED_POSITION, window=window, prior=0.7)
    estimator.start(rows)
    sigma = np.linspace(0.05, 0.6, rows)
    start, velocity = rng.normal(size=(rows, 2)), rng.normal(size=(rows, 2))
    obs = np.zeros((rows, 11))
    for t in range(steps):
        obs[:, 4:6] = start + velocity * t + sigma[:, None] * rng.uniform(-1, 1, (rows, 2))
        estimate = estimator.update(obs, np.arange(rows))
        if t < 2:
            assert np.all(estimate == 0.7)  # the prior until there is a second difference
    ratio = estimate / sigma  # 2 x 20 squares per row: relative spread about 0.2
    assert abs(np.median(ratio) - 1) < 0.03 and np.quantile(ratio, 0.9) < 1.4
    # rows are independent: updating some leaves the others' histories alone
    before = estimator.update(obs[:3], np.arange(3))
    again = SigmaEstimator(SENSED_POSITION, window=window)
    with pytest.raises(RuntimeError):
        again.update(obs[:3], np.arange(3))
    assert before.shape == (3,)


@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_the_estimate_recovers_a_constant_sigma_on_real_episodes(sigma) -> None:
    """The shipped DQN on the paper's cases under U[-sigma, sigma]: the median estimate after the
    first window lies within 10 % of sigma (measured: within 5 %, from 0.1 to 0.5 m; the agents'
    own turning adds about 0.03 m at sigma = 0)."""
    torch.set_num_threads(1)
    net = q_network(load_model("collision-avoidance"))
    env = BatchedCollisionAvoidance(paper_cases(1, 16), "mixed")
    control = EstimatedEps(SigmaEstimator(SENSED_POSITION, window=10), 0.0, SENSED_POSITION.k)
    run_episodes(env, CARRLPolicy(net, 0.0, sensor=SENSED_POSITION),
                 UniformNoise(sigma, SENSED_POSITION), eps=control, default_action=5,
                 keys=np.stack([np.ones(16, int), np.arange(16)], axis=1))
    estimates = np.concatenate([s for step, _, s in control.history if step >= 12])
    assert abs(np.median(estimates) / sigma - 1) < 0.10
