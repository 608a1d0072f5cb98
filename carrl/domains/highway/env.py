"""Highway driving (highway-env), a domain beyond the paper (ours): env, layout and sensor.

The ego car drives on a 3-lane highway among 20 IDM-driven cars (``highway-fast-v0``, the env of
highway-env's documented DQN baseline; 1 decision per second, 30 s episodes, 5 meta-actions
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER). CARRL's threat is the paper's one made concrete for
driving: the *other cars' sensed positions* are wrong.

Observation (``OBSERVATION``, written out in full so that no library default can drift): the
``Kinematics`` table of ``V = 5`` rows (the ego car, then the 4 nearest cars ahead or at most
10 m behind, by lane distance; missing rows are all zero) and the features ``presence, x, y,
vx, vy``, flattened row by row into 25 values (``OBS_NAMES``: ``ego_presence, ego_x, ...,
veh1_x, ...``). Choices, and why:

- ``absolute=False``: the other rows are relative to the ego car (``x_i - x_ego`` etc.), so a
  position error of ``d`` metres adds ``d`` metres to exactly one entry (a linear sensor map).
  The ego row keeps its own absolute state (road position, lane ``y``, velocity).
- ``normalize=True`` with the ranges of ``FEATURES_RANGE`` in metres and m/s, mapped to
  ``[-1, 1]``: ``x`` in ``[-200, 200]`` m (200 m is highway-env's perception distance, so a
  sensed car's true ``x`` is never out of range), ``y`` in ``[-12, 12]`` m (3 lanes of 4 m;
  relative offsets are at most about 8 m), ``vx, vy`` in ``[-80, 80]`` m/s (twice the top speed).
  These are the values highway-env computes by default for this road, fixed here.
- ``clip=True`` (the library's default, so the baseline's observation is unchanged). For the
  other cars it never bites on a true observation (the ranges above contain every true value); it
  bites on the ego row's absolute road position ``ego_x`` (which passes 200 m early in every
  episode and then reads 1; not a sensed quantity of another car) and on a *perturbed* position
  pushed beyond the range. ``HighwaySensor.observe`` clips as the env does, so the sensor map is
  linear except there, and clipping is 1-Lipschitz, so CARRL's radius stays sound.

``HighwaySensor`` (``SENSED_POSITIONS``): an error ``delta`` in metres on the ``(x, y)`` of every
other car (rows 1..4, 8 components, longitudinal then lateral per car) moves only present rows.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers BASE_ENV_ID)
import numpy as np
import torch

from carrl import ENV_IDS
from carrl.threats.sensor import Sensor, as_delta

__all__ = [
    "ACTIONS",
    "BASE_ENV_ID",
    "ENV_CONFIG",
    "ENV_ID",
    "FEATURES",
    "FEATURES_RANGE",
    "IDLE",
    "N_ACTIONS",
    "OBSERVATION",
    "OBS_NAMES",
    "OTHER_POSITIONS",
    "PRESENCE",
    "SENSED_POSITIONS",
    "VEHICLES",
    "HighwayDriving",
    "HighwaySensor",
]

ENV_ID = ENV_IDS["highway"]
"""Our gymnasium id: ``BASE_ENV_ID`` with ``ENV_CONFIG`` and a flat ``Box(25)`` observation."""
BASE_ENV_ID = "highway-fast-v0"
VEHICLES = 5
"""Rows of the observation table: the ego car and the 4 nearest other cars."""
FEATURES = ("presence", "x", "y", "vx", "vy")
FEATURES_RANGE: dict[str, tuple[float, float]] = {
    "x": (-200.0, 200.0),
    "y": (-12.0, 12.0),
    "vx": (-80.0, 80.0),
    "vy": (-80.0, 80.0),
}
"""Physical range (metres, m/s) mapped to ``[-1, 1]`` per feature (module docstring)."""
OBSERVATION: dict[str, Any] = {
    "type": "Kinematics",
    "vehicles_count": VEHICLES,
    "features": list(FEATURES),
    "features_range": {k: list(v) for k, v in FEATURES_RANGE.items()},
    "absolute": False,
    "normalize": True,
    "clip": True,
    "order": "sorted",
    "see_behind": False,
}
"""highway-env's ``Kinematics`` observation config, every option that matters spelled out."""
ENV_CONFIG: dict[str, Any] = {"observation": OBSERVATION}
"""Overrides of ``BASE_ENV_ID``'s defaults (only the observation: the rest is the baseline's)."""
ACTIONS: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""highway-env's ``DiscreteMetaAction`` meta-actions, by index."""
N_ACTIONS = len(ACTIONS)
IDLE = ACTIONS.index("IDLE")
OBS_NAMES: tuple[str, ...] = tuple(
    f"{'ego' if row == 0 else f'veh{row}'}_{feature}"
    for row in range(VEHICLES)
    for feature in FEATURES
)
"""The flattened layout, row by row: ``ego_presence, ego_x, ..., veh4_vy`` (25 names)."""
PRESENCE: tuple[int, ...] = tuple(OBS_NAMES.index(f"veh{r}_presence") for r in range(1, VEHICLES))
"""Indices of the other cars' presence flags (1 present, 0 an empty row)."""
OTHER_POSITIONS: tuple[int, ...] = tuple(
    OBS_NAMES.index(f"veh{r}_{f}") for r in range(1, VEHICLES) for f in ("x", "y")
)
"""Indices the sensor error moves: ``veh1_x, veh1_y, ..., veh4_x, veh4_y``."""


def _scale(feature: str) -> float:
    low, high = FEATURES_RANGE[feature]
    return 2.0 / (high - low)


def _action_index(action: Any) -> int:
    """``action`` as a meta-action index, checked as the collision-avoidance env checks its own
    (gymnasium's ``Discrete.contains``, raised as a ``ValueError`` that lists the actions)."""
    arr = np.asarray(action)
    index = int(arr.reshape(-1)[0]) if arr.size == 1 and arr.dtype.kind in "iu" else -1
    if not 0 <= index < N_ACTIONS:
        names = ", ".join(f"{i} {name}" for i, name in enumerate(ACTIONS))
        raise ValueError(f"action must be an integer in [0, {N_ACTIONS}) ({names}), "
                         f"got {action!r}")
    return index


class HighwayDriving(gym.ObservationWrapper):
    """``BASE_ENV_ID`` with ``ENV_CONFIG``, observed as a flat float32 ``Box(25)``.

    Registered as ``carrl/Highway-v0``; ``config`` entries override ``ENV_CONFIG`` (e.g.
    ``duration``), ``render_mode`` is passed on. The bounds are honest: presence in ``[0, 1]``,
    the normalised features in ``[-1, 1]`` (the observation clips).

    :param config: entries overriding ``ENV_CONFIG`` (e.g. ``duration``).
    :param render_mode: gymnasium's render mode, passed on.
    """

    def __init__(self, config: dict[str, Any] | None = None, render_mode: str | None = None):
        full = {**ENV_CONFIG, **(config or {})}
        super().__init__(gym.make(BASE_ENV_ID, config=full, render_mode=render_mode))
        low = np.full((VEHICLES, len(FEATURES)), -1.0, dtype=np.float32)
        low[:, 0] = 0.0
        self.observation_space = gym.spaces.Box(
            low=low.ravel(), high=np.ones(low.size, dtype=np.float32), dtype=np.float32
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """The ``Kinematics`` table flattened row by row to 25 float32 values.

        :param observation: highway-env's ``(5, 5)`` observation.
        """
        return np.asarray(observation, dtype=np.float32).reshape(-1)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """highway-env's step; ``info`` also gets ``collided`` and ``reached_goal`` (the names of
        the other domains: crashed, and survived to the time limit without a crash).

        :param action: a meta-action index in ``[0, 5)`` (``ACTIONS``); anything else raises
            ``ValueError`` (highway-env would raise ``KeyError`` for 5 and act on 2.5 or None).
        """
        obs, reward, terminated, truncated, info = super().step(_action_index(action))
        crashed = bool(info.get("crashed", False))
        info["collided"] = crashed
        info["reached_goal"] = bool(truncated) and not crashed
        return obs, float(reward), bool(terminated), bool(truncated), info

    @property
    def ego_speed(self) -> float:
        """The ego car's speed (m/s)."""
        return float(self.unwrapped.vehicle.speed)


class HighwaySensor(Sensor):
    """The other cars' sensed ``(x, y)`` are off by ``delta`` metres; nothing else moves.

    ``delta`` has ``k = 8`` components, ``(d_x, d_y)`` per other car (rows 1..4, in the order of
    ``OTHER_POSITIONS``), converted to observation units by ``scale`` (``1/200`` per metre for
    ``x``, ``1/12`` for ``y``). An absent car (presence 0) has no position to mis-sense: its row
    stays zero. The rows keep their order (the error moves a reported position; it does not
    re-rank the cars) and the presence flags are true, so CARRL knows which rows can move.

    ``eps`` (metres) is a scalar, a pair ``(longitudinal, lateral)`` shared by every car (the
    paper's per-dimension eps, made concrete: a metre sideways is a third of a lane) or one value
    per component. For ``p = inf`` it bounds each component, ``|d_j| <= eps_j``; for ``p = 1, 2``
    the weighted norm of the whole error, ``||delta / eps||_p <= 1``.

    Work in float64 (as ``observe_np`` does on a float64 array): a float32 observation rounds the
    moved entry by up to ``2**-25``, which is ``5e-5`` of the radius of a 0.1 m error (``0.1 / 200``
    in observation units), more than ``Ball.contains``' relative slack of ``1e-6``.

    :param clip: clip the moved entries to ``[-1, 1]`` as the env's observation does.
    """

    name = "sensed-positions"
    n_obs = len(OBS_NAMES)
    moved = OTHER_POSITIONS
    scale = np.array([_scale(OBS_NAMES[i].split("_")[1]) for i in OTHER_POSITIONS])

    def __init__(self, clip: bool = bool(OBSERVATION["clip"])) -> None:
        self.clip = bool(clip)
        self._moved_t = torch.as_tensor(self.moved)
        self._presence_t = torch.as_tensor(np.repeat(PRESENCE, 2))

    def errors(self, eps: Any, rows: int = 1) -> np.ndarray:
        """``eps`` as ``(1 or rows, 8)`` metres; a ``(longitudinal, lateral)`` pair (or one pair
        per row) applies to every car (``Sensor.errors`` otherwise).

        :param eps: the error radius in metres.
        :param rows: the number of observations, for per-row errors.
        """
        if isinstance(eps, np.ndarray | list | tuple):
            e = np.asarray(eps)
            if e.shape == (2,) and self.k != 2:
                eps = np.tile(e, VEHICLES - 1)
            elif e.ndim == 2 and e.shape[1] == 2:
                eps = np.tile(e, (1, VEHICLES - 1))
        return super().errors(eps, rows)

    def present(self, obs: np.ndarray) -> np.ndarray:
        """Bool ``(B, 8)``: the moved entry belongs to a present car.

        :param obs: ``(B, 25)`` or ``(25,)`` observations.
        """
        obs = self._check_obs(np.asarray(obs))
        return obs[:, np.repeat(PRESENCE, 2)] > 0.5

    def observe(self, obs: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """The present cars' positions moved by ``delta * scale`` (clipped if ``clip``); the rest as
            is.

        :param obs: ``(B, 25)`` true observations.
        :param delta: a scalar or ``(B, 8)`` errors in metres.
        """
        if obs.ndim != 2 or obs.shape[1] != self.n_obs:
            raise ValueError(f"obs must have shape (B, {self.n_obs}), got {tuple(obs.shape)}")
        d = as_delta(delta, obs.shape[0], self.k, obs)
        idx = self._moved_t.to(obs.device)
        present = (obs[:, self._presence_t.to(obs.device)] > 0.5).to(obs.dtype)
        scale = torch.as_tensor(self.scale, dtype=obs.dtype, device=obs.device)
        moved = obs[:, idx] + present * d * scale
        if self.clip:
            moved = moved.clamp(-1.0, 1.0)
        out = obs.clone()
        out[:, idx] = moved
        return out

    def checked_radius(self, obs: np.ndarray, errors: np.ndarray, p: float) -> np.ndarray:
        """``eps * scale`` on the present cars' ``x, y``, 0 elsewhere, for every ``p``.

        The observed entry is ``clip(true + d * scale)`` and the true one lies inside the clip
        range, so ``|observed - true| <= |d| * scale`` entry by entry (clipping is 1-Lipschitz)
        and ``||(true - observed) / radius||_p <= ||delta / eps||_p <= 1``.

        :param obs: ``(B, 25)`` observations (their presence flags are read).
        :param errors: ``(1 or B, 8)`` error radii in metres, from ``errors``.
        :param p: the error's norm (the radius is the same for every ``p``).
        """
        present = self.present(obs)
        out = np.zeros((len(present), self.n_obs))
        radius = errors * self.scale
        out[:, list(self.moved)] = np.where(present, radius, 0.0)
        return out

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        if obs.ndim == 1:
            obs = obs[None, :]
        if obs.ndim != 2 or obs.shape[1] != self.n_obs:
            raise ValueError(f"obs must have shape (B, {self.n_obs}), got {obs.shape}")
        return obs


SENSED_POSITIONS = HighwaySensor()
"""The perturbation model of the highway domain (module docstring)."""

