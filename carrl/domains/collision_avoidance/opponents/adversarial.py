"""The reference environment's anti-collaborative ORCA agent, registered as opponent "adversarial".

Why: an extension beyond the paper (ours). CARRL certifies robustness to errors in what the RL
agent *observes*; this agent attacks through its *behaviour* instead. It follows
gym-collision-avoidance's ``RVOPolicy.find_next_action`` with the mit-acl RVO2 fork's
collaboration coefficient ``c`` (``collabCoeff_``), one RVO2 step per env step computed by
``rvo2_numpy.orca_step`` (RVO2's float32 arithmetic, bit for bit):

- ``c > 0``: ORCA with the half-plane through ``v + c u`` (``c = 0.5`` is standard ORCA, equal to
  the pyrvo ``"orca"`` opponent; ``0 < c < 0.5`` does less than its half of the avoidance);
- ``c = 0``: non-cooperative, no constraint: the goal velocity clipped to max speed;
- ``c < 0``: at agent time ``t`` with ``round(t % T, 3) < dt`` or ``round(T - t % T, 3) < dt``
  (``T = RVO_ANTI_COLLAB_T = 1`` s: steps 0, 5, 10, ... at dt = 0.2 s) it draws the adversarial
  regime with probability ``|c|``, else the non-cooperative one (coefficient 0), and keeps it
  until the next draw. Adversarial: preferred velocity ``v_o + |c| unit(p_o - p)`` and the two
  legs of the velocity obstacle facing inward, so RVO2's linear program picks a velocity that
  heads into the other agent.

In every regime the command is the heading of RVO2's displacement and ``|displacement| / dt``; a
turn beyond pi/6 becomes a turn of +-pi/6 in place at speed 0 (``displacement_command``).

Draws come from ``numpy.random.default_rng([seed, episode, STREAM_TAG])`` per episode, from the
episode keys given at reset, so an episode's draws do not depend on its batch (the reference
draws from the global ``np.random.choice``; the decision rule and its probability are the same).
"""

from __future__ import annotations

import math

import numpy as np

from carrl.domains.collision_avoidance.dynamics import DT, State
from carrl.domains.collision_avoidance.opponents.base import Opponent, register_opponent
from carrl.domains.collision_avoidance.opponents.basic import (
    ORCA,
    ORCA_TIME_HORIZON,
    displacement_command,
)
from carrl.domains.collision_avoidance.opponents.rvo2_numpy import orca_step

__all__ = ["ADVERSARIAL_C", "RVO_ANTI_COLLAB_T", "STREAM_TAG", "AdversarialORCA", "check_keys",
           "redraw_due"]

ADVERSARIAL_C = -0.5
"""The collaboration coefficient by default: adversarial half of the time."""
RVO_ANTI_COLLAB_T = 1.0
"""Seconds between regime draws (the reference's ``Config.RVO_ANTI_COLLAB_T``)."""
STREAM_TAG = 0x41445652
"""Third word of each episode's seed (``"ADVR"``): keeps these draws apart from other streams
seeded by the same ``(seed, episode)``."""


def redraw_due(t: np.ndarray, period: float, dt: float) -> np.ndarray:
    """Where the reference redraws the regime, per agent time ``t`` (``RVOPolicy`` l. 82-83).

    Both rounded tests are kept, so the accumulated round-off of ``t`` (a sum of dt) lands on
    the same steps as in the reference.

    :param t: (k,) agent time (s): the sum of dt over the steps it has moved.
    :param period: the time between draws (s).
    :param dt: the env time step (s).
    """
    phase = t % period
    return (np.round(phase, 3) < dt) | (np.round(period - phase, 3) < dt)


def check_keys(keys: object, k: int) -> np.ndarray:
    """``keys`` as an int array ``(k, 2)`` of non-negative ``(seed, episode)``, else ``ValueError``.

    :param keys: the episode keys.
    :param k: how many episodes they name.
    """
    arr = np.asarray(keys)
    if arr.shape != (k, 2) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"episode keys must be integers of shape ({k}, 2) (seed, episode), "
                         f"got {arr.dtype}{arr.shape}")
    if np.any(arr < 0):
        raise ValueError("episode keys (seed, episode) must be non-negative")
    return arr.astype(np.int64)


class AdversarialORCA(Opponent):
    """ORCA with collaboration coefficient ``c``; for ``c < 0`` the reference's random adversary.

    ``adversarial`` (bool, one per env slot) is the regime in force: set by the draws in
    ``commands``, cleared by ``reset``. With ``c < 0``, ``reset`` needs the episode keys.

    :param c: the collaboration coefficient in [-1, 1] (``|c|`` is a probability when negative).
    :param time_horizon: ORCA's time horizon (s), > 0 (carrl's ORCA default, 1 s).
    :param anti_collab_t: seconds between regime draws when ``c < 0``, > 0.
    :param dtype: ``np.float32`` (RVO2's numbers, bit for bit) or ``np.float64`` (the same
        algorithm without float32 rounding).
    """

    name = "adversarial"
    max_turn = ORCA.max_turn
    radius_factor = ORCA.radius_factor

    def __init__(self, c: float = ADVERSARIAL_C, time_horizon: float = ORCA_TIME_HORIZON,
                 anti_collab_t: float = RVO_ANTI_COLLAB_T, dtype: type = np.float32) -> None:
        if isinstance(c, bool) or not isinstance(c, int | float | np.floating | np.integer):
            raise TypeError(f"collaboration coefficient c must be a number, got {c!r}")
        if not (math.isfinite(c) and -1 <= c <= 1):
            raise ValueError(f"collaboration coefficient c must be in [-1, 1] (0.5: ORCA, 0: "
                             f"non-cooperative, < 0: adversarial with probability |c|), got {c}")
        for label, value in (("time_horizon", time_horizon), ("anti_collab_t", anti_collab_t)):
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{label} must be a positive number, got {value}")
        if dtype not in (np.float32, np.float64):
            raise TypeError(f"dtype must be np.float32 or np.float64, got {dtype!r}")
        self.c = float(c)
        self.time_horizon = float(time_horizon)
        self.anti_collab_t = float(anti_collab_t)
        self.dtype = dtype
        # the reference's np.random.choice([True, False], p=[1-|c|, |c|]) picks non-coop iff
        # u < cdf[0]
        p_noncoop = 1.0 - abs(self.c)
        self._threshold = p_noncoop / (p_noncoop + abs(self.c))
        self.adversarial = np.zeros(0, dtype=bool)
        self._t = np.zeros(0)
        self._rngs: list[np.random.Generator | None] = []

    def _grow(self, n: int) -> None:
        extra = n - len(self._t)
        if extra > 0:
            self.adversarial = np.concatenate([self.adversarial, np.zeros(extra, dtype=bool)])
            self._t = np.concatenate([self._t, np.zeros(extra)])
            self._rngs.extend([None] * extra)

    def reset(self, state: State, idx: np.ndarray, keys: np.ndarray | None = None) -> None:
        """Start episodes ``idx``: agent time 0, non-cooperative until the first draw.

        :param state: the batch's state (its size).
        :param idx: (k,) the env slots starting an episode.
        :param keys: (k, 2) non-negative ints ``(seed, episode)`` naming each episode; needed
            when ``c < 0``.
        """
        idx = np.asarray(idx, dtype=np.int64)
        self._grow(max(state.n, int(idx.max()) + 1 if len(idx) else 0))
        self._t[idx] = 0.0
        self.adversarial[idx] = False
        if self.c >= 0:
            return
        if keys is None:
            raise ValueError("the adversarial opponent with c < 0 draws per episode: reset "
                             "needs the episode keys (seed, episode)")
        for slot, (seed, episode) in zip(idx.tolist(), check_keys(keys, len(idx)).tolist(),
                                         strict=True):
            self._rngs[slot] = np.random.default_rng([seed, episode, STREAM_TAG])

    def _coefficients(self, idx: np.ndarray) -> np.ndarray:
        """The coefficient in force per episode after this step's draws (``c < 0``)."""
        for slot in idx[redraw_due(self._t[idx], self.anti_collab_t, DT)].tolist():
            rng = self._rngs[slot]
            if rng is None:
                raise RuntimeError(f"episode slot {slot} was not reset with episode keys")
            self.adversarial[slot] = not rng.random() < self._threshold
        return np.where(self.adversarial[idx], self.c, 0.0)

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One RVO2 step for agent 1 of episodes ``idx`` from the pre-move state.

        :param state: the batch's true state.
        :param idx: (k,) the episodes whose agent 1 moves this step.
        """
        idx = np.asarray(idx, dtype=np.int64)
        if len(idx) and int(idx.max()) >= len(self._t):
            raise RuntimeError("commands called for an episode slot that was never reset")
        c = self._coefficients(idx) if self.c < 0 else self.c
        pos = state.pos[idx]
        to_goal = state.goal[idx, 1] - pos[:, 1]
        norm = np.hypot(to_goal[:, 0], to_goal[:, 1])
        speed = state.pref_speed[idx, 1]
        scale = np.where(norm > 0, speed / np.where(norm > 0, norm, 1.0), 0.0)
        new_pos, _, _ = orca_step(pos, state.vel[idx], to_goal * scale[:, None],
                                  self.radius_factor * state.radius[idx], speed, c,
                                  self.time_horizon, DT, self.dtype)
        self._t[idx] += DT
        return displacement_command(new_pos, pos[:, 1], state.heading[idx, 1], self.max_turn)


register_opponent(AdversarialORCA.name, AdversarialORCA)
