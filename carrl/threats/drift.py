"""Noise whose size changes during an episode, and an on-line estimate of that size (ours).

A fixed robustness radius fits one noise level; a sensor whose error grows and shrinks (rain,
occlusion, a failing unit) calls for a radius that follows it. ``ScheduledNoise`` is
``UniformNoise`` with a per-step half-width ``sigma_t``, drawn from the same per-episode streams
(so an episode's noise at ``sigma_t`` is its constant-``sigma`` noise rescaled step by step).
``switching_sigmas`` and ``ramp_sigmas`` make the two schedules of the adaptive-eps page.

``SigmaEstimator`` estimates ``sigma`` from what the agent senses alone. If the true sensed
quantity moves at constant velocity over three steps, its second difference vanishes, and the
observed second difference ``r_t = y_t - 2 y_{t-1} + y_{t-2}`` is ``e_t - 2 e_{t-1} + e_{t-2}`` for
the errors ``e``. Independent ``U[-sigma, sigma]`` errors have variance ``sigma^2 / 3``, so
``E[r^2] = (1 + 4 + 1) sigma^2 / 3 = 2 sigma^2`` and ``sigma_hat = sqrt(mean r^2 / 2)`` over a
window of steps and the error components. Real motion is not exactly constant (the agents turn,
and the ego frame turns with the agent), which biases ``sigma_hat`` upwards by the true second
difference; the tests and the page measure how much.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from carrl.threats.perturbations import UniformNoise
from carrl.threats.sensor import Sensor

__all__ = ["ScheduledNoise", "SigmaEstimator", "ramp_sigmas", "switching_sigmas"]


def _nonnegative(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def _steps(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def switching_sigmas(low: float, high: float, period: int, steps: int) -> np.ndarray:
    """``(steps,)`` half-widths alternating ``low`` and ``high`` every ``period`` steps.

    :param low: the first (and every other) level.
    :param high: the other level.
    :param period: steps per level (collision avoidance: 2 s are 10 steps of 0.2 s).
    :param steps: the schedule's length (later steps keep its last value).
    """
    low, high = _nonnegative("low", low), _nonnegative("high", high)
    period, steps = _steps("period", period), _steps("steps", steps)
    return np.where((np.arange(steps) // period) % 2 == 0, low, high).astype(np.float64)


def ramp_sigmas(start: float, end: float, steps: int) -> np.ndarray:
    """``(steps,)`` half-widths from ``start`` to ``end`` linearly (a slow drift).

    :param start: the first step's half-width.
    :param end: the last step's.
    :param steps: the schedule's length (later steps keep ``end``).
    """
    start, end = _nonnegative("start", start), _nonnegative("end", end)
    return np.linspace(start, end, _steps("steps", steps, 2))


class ScheduledNoise(UniformNoise):
    """``delta_t ~ sigma_t * U[-1, 1]^k``: ``UniformNoise`` with a half-width per step.

    ``sigmas[t]`` at step ``t`` (the last entry after the schedule ends); the streams are
    ``UniformNoise``'s (``(seed, s, e)`` per episode key).

    :param sigmas: ``(T,)`` half-widths >= 0, one per step, in the sensor's units.
    :param sensor: the domain's sensor.
    :param seed: the non-negative seed shared by every episode's stream.
    """

    def __init__(self, sigmas: Any, sensor: Sensor, seed: int = 0) -> None:
        schedule = np.asarray(sigmas, dtype=np.float64)
        if schedule.ndim != 1 or not len(schedule) or not np.all(np.isfinite(schedule)) \
                or np.any(schedule < 0):
            raise ValueError("sigmas must be a non-empty 1-D array of finite half-widths >= 0")
        super().__init__(1.0, sensor, seed)
        self.sigmas = schedule

    def sigma_at(self, step: int) -> float:
        """The half-width of step ``step`` (the oracle's knowledge).

        :param step: the episode step, >= 0.
        """
        return float(self.sigmas[min(int(step), len(self.sigmas) - 1)])

    def errors(self, obs: np.ndarray, rows: np.ndarray | None = None,
               step: int = 0) -> np.ndarray:
        """``sigma_step`` times the streams' draws of step ``step`` (``UniformNoise.errors``).

        :param obs: ``(B, n_obs)`` true observations.
        :param rows: the rows of ``start``'s keys ``obs`` belongs to (None: all, in order).
        :param step: the episodes' step.
        """
        return self.sigma_at(step) * super().errors(obs, rows, step)

    def __repr__(self) -> str:
        return (f"ScheduledNoise({len(self.sigmas)} steps, sigma {self.sigmas.min():g}.."
                f"{self.sigmas.max():g}, sensor={self.sensor.name!r}, seed={self.seed})")


class SigmaEstimator:
    """On-line ``sigma`` of uniform sensor noise from the sensed quantity (module docstring).

    ``start(n)`` opens ``n`` episodes; ``update(observed, rows)`` takes the step's observations of
    the running rows and returns their current estimates ``(len(rows),)``: ``prior`` until a row
    has three observations, then ``sqrt(mean r^2 / 2)`` over its last ``window`` second
    differences and every error component.

    :param sensor: the sensor whose moved observation entries (``sensor.moved``) are watched.
    :param window: second differences per estimate (>= 1).
    :param prior: the estimate before there is any data.
    """

    def __init__(self, sensor: Sensor, window: int = 10, prior: float = 0.0) -> None:
        if not isinstance(sensor, Sensor):
            raise TypeError(f"sensor must be a carrl.threats.sensor.Sensor, got {type(sensor)}")
        self.columns = np.asarray(sensor.moved)
        self.window = _steps("window", window)
        self.prior = _nonnegative("prior", prior)
        self._history: np.ndarray | None = None
        self._count: np.ndarray | None = None

    def start(self, n: int) -> None:
        """Forget everything and open ``n`` episodes.

        :param n: the number of episodes (rows).
        """
        n = _steps("n", n)
        self._history = np.zeros((n, self.window + 2, len(self.columns)))
        self._count = np.zeros(n, dtype=np.int64)

    def update(self, observed: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Add one step's observations of ``rows`` and return their estimates.

        :param observed: ``(len(rows), n_obs)`` what the agent sensed this step.
        :param rows: the episodes (rows of ``start``) the observations belong to.
        """
        if self._history is None or self._count is None:
            raise RuntimeError("call start(n) before update")
        rows = np.asarray(rows)
        values = np.asarray(observed, dtype=np.float64)[:, self.columns]
        if len(values) != len(rows):
            raise ValueError(f"{len(values)} observations but {len(rows)} rows")
        history = self._history[rows]
        history[:, :-1] = history[:, 1:]  # the newest last
        history[:, -1] = values
        self._history[rows] = history
        self._count[rows] += 1
        second = history[:, 2:] - 2 * history[:, 1:-1] + history[:, :-2]  # (B, window, k)
        have = np.minimum(self._count[rows] - 2, self.window)  # valid differences, newest last
        valid = np.arange(self.window)[None, :] >= self.window - have[:, None]
        squares = (np.square(second) * valid[:, :, None]).sum(axis=(1, 2))
        n_terms = have * len(self.columns)
        with np.errstate(invalid="ignore", divide="ignore"):
            estimate = np.sqrt(squares / np.maximum(n_terms, 1) / 2)
        return np.where(have > 0, estimate, self.prior)
