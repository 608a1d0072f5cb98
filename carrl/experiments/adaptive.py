"""Robustness radii that follow the noise during an episode (ours): estimated, or known.

``run_episodes(..., eps=controller)`` asks an ``EpsController`` for CARRL's sensor errors at
every step. ``EstimatedEps`` sets ``eps_t = scale * sigma_hat_t`` from an on-line estimate of the
noise's half-width (``carrl.threats.drift.SigmaEstimator``: what the agent itself senses);
``OracleEps`` sets ``eps_t = scale * sigma_t`` from the schedule the noise follows, which a real
agent cannot know (the ceiling an estimator is measured against). ``scale`` is the multiplier of
the noise level, chosen like a fixed ``eps`` on held-out episodes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from carrl.threats.drift import ScheduledNoise, SigmaEstimator

__all__ = ["EstimatedEps", "OracleEps"]


def _scale(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value) or value < 0:
        raise ValueError(f"scale must be a finite number >= 0, got {value!r}")
    return float(value)


class EstimatedEps:
    """``eps_t = scale * sigma_hat_t`` on every error component, per episode.

    :param estimator: the on-line noise estimate (its sensor's components).
    :param scale: the multiplier, >= 0.
    :param k: the number of sensor error components (the policy's sensor's ``k``).
    """

    def __init__(self, estimator: SigmaEstimator, scale: float, k: int) -> None:
        if not isinstance(estimator, SigmaEstimator):
            raise TypeError(f"estimator must be a SigmaEstimator, got {type(estimator).__name__}")
        self.estimator, self.scale, self.k = estimator, _scale(scale), int(k)
        self.history: list[tuple[int, np.ndarray, np.ndarray]] = []  # (step, rows, sigma_hat)

    def start(self, n: int) -> None:
        """Open ``n`` episodes (the estimator forgets the last run).

        :param n: the number of episodes.
        """
        self.estimator.start(n)
        self.history = []

    def errors(self, observed: np.ndarray, rows: np.ndarray, step: int) -> np.ndarray:
        """``(len(rows), k)`` errors from the estimate after this step's observations.

        :param observed: ``(len(rows), n_obs)`` what the running rows sense.
        :param rows: their episode indices.
        :param step: the step (kept with the estimates in ``history``).
        """
        sigma = self.estimator.update(observed, rows)
        self.history.append((int(step), np.asarray(rows).copy(), sigma.copy()))
        return np.repeat(self.scale * sigma[:, None], self.k, axis=1)


class OracleEps:
    """``eps_t = scale * sigma_t`` from the noise's own schedule (not available to a real agent).

    :param noise: the scheduled noise the episodes run under.
    :param scale: the multiplier, >= 0.
    """

    def __init__(self, noise: ScheduledNoise, scale: float) -> None:
        if not isinstance(noise, ScheduledNoise):
            raise TypeError(f"noise must be a ScheduledNoise, got {type(noise).__name__}")
        self.noise, self.scale = noise, _scale(scale)

    def start(self, n: int) -> None:
        """Nothing to remember: the schedule is known.

        :param n: the number of episodes (unused).
        """

    def errors(self, observed: np.ndarray, rows: np.ndarray, step: int) -> np.ndarray:
        """``(len(rows), k)``: ``scale * sigma_step`` everywhere.

        :param observed: unused.
        :param rows: the running rows.
        :param step: the step.
        """
        return np.full((len(rows), self.noise.sensor.k), self.scale * self.noise.sigma_at(step))
