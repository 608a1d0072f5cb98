"""The two-agent pedestrian collision-avoidance env as a gymnasium ``Env`` (the paper's domain).

The RL agent must reach its goal past another agent (static, non-cooperative or ORCA). It is the
batched env with N = 1 (``carrl.domains.collision_avoidance.batched``), so both produce identical
episodes. Registered as ``gymnasium.make("carrl/CollisionAvoidance-v0", opponent=...)`` on ``import
carrl``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from carrl.domains.collision_avoidance.figures import draw_trajectory

from . import dynamics as dyn
from .batched import BatchedCollisionAvoidance, Trajectory, observation_space
from .cases import draw_case
from .opponents.adversarial import check_keys
from .opponents.base import check_opponent, opponents_for_cases
from .opponents.basic import ORCA_TIME_HORIZON

__all__ = ["CollisionAvoidanceEnv"]

_OPTION_KEYS = {"agents", "opponent", "episode_key"}


class CollisionAvoidanceEnv(gym.Env):
    """Single-episode collision avoidance: ``Discrete(11)`` heading changes, 11-value obs.

    ``reset(seed=s)`` restarts the case stream (the k-th episode is ``test_cases(k + 1, s)[k]``);
    ``reset(options={"agents": [[sx, sy, gx, gy, pref_speed, radius], [...]], "opponent":
    "orca"})`` plays an exact scenario. Reward: +1 at the goal, -0.25 on collision, else 0.
    The k-th episode since ``reset(seed=s)`` has the episode key ``(s, k)`` (an opponent that
    draws, "adversarial", seeds its draws with it); ``options={"episode_key": (s, e)}`` sets it,
    to replay episode ``e`` of seed ``s`` of a sweep.

    :param opponent: "static", "noncoop", "orca", any registered name, or "mixed" (the episode
        after the k-th reset since seeding faces ``MIXED_CYCLE[k % len]``).
    :param time_ratio: sets the time limit ``ratio * (dist - 0.2) / pref_speed``, > 0.
    :param render_mode: None or "rgb_array" (agents, goals and paths so far, and after
        ``set_perception(obs, eps)`` the perceived other agent and its eps-box).
    :param orca_time_horizon: as ``BatchedCollisionAvoidance``'s.
    :param opponent_options: as ``BatchedCollisionAvoidance``'s.
    :param getting_close_penalty: shaping, as ``BatchedCollisionAvoidance``'s.
    :param time_penalty: shaping, as ``BatchedCollisionAvoidance``'s.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / dyn.DT))}
    reset_options = frozenset(_OPTION_KEYS)
    """The options ``reset`` takes (``PerturbedObservation`` forwards ``episode_key``)."""

    def __init__(
        self,
        opponent: str = "noncoop",
        time_ratio: float = 8.0,
        render_mode: str | None = None,
        *,
        orca_time_horizon: float = ORCA_TIME_HORIZON,
        opponent_options: Mapping[str, Mapping[str, Any]] | None = None,
        getting_close_penalty: bool = False,
        time_penalty: float = 0.0,
    ) -> None:
        super().__init__()
        self.opponent = check_opponent(opponent)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unsupported render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        if not np.isfinite(time_ratio) or time_ratio <= 0:
            raise ValueError(f"time_ratio must be a positive finite number, got {time_ratio}")
        self.render_mode = render_mode
        self.time_ratio = float(time_ratio)
        self._batch_kwargs: dict[str, Any] = {
            "orca_time_horizon": orca_time_horizon,
            "opponent_options": opponent_options,
            "getting_close_penalty": getting_close_penalty,
            "time_penalty": time_penalty,
        }
        self.observation_space = observation_space()
        self.action_space = gym.spaces.Discrete(len(dyn.ACTIONS))
        self._case_rng: np.random.Generator | None = None
        self._key_seed = 0
        self.case_index = -1
        self._batch: BatchedCollisionAvoidance | None = None
        self._perception: tuple[np.ndarray, np.ndarray | None] | None = None
        self._figure: Any = None

    @property
    def batch(self) -> BatchedCollisionAvoidance:
        """The N = 1 batch holding the true state (``batch.state``)."""
        if self._batch is None:
            raise RuntimeError("call reset() first")
        return self._batch

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the next episode: the next drawn case, or ``options["agents"]`` (class docstring).

        :param seed: restarts the case stream (and gymnasium's ``np_random``).
        :param options: ``"agents"`` (a ``(2, 6)`` case), ``"opponent"`` and ``"episode_key"``
            (``(seed, episode)``, non-negative ints); nothing else.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; valid: {sorted(_OPTION_KEYS)}"
            )
        if seed is not None or self._case_rng is None:
            self._case_rng = np.random.default_rng(seed)
            # the episode keys' seed: reset's seed, or (unseeded) one drawn from the entropy
            # that seeded gymnasium's np_random
            self._key_seed = int(seed) if seed is not None else \
                int(self.np_random.integers(2**31))
            self.case_index = -1
        if "agents" in options:
            try:
                case = np.asarray(options["agents"], dtype=np.float64)
            except (TypeError, ValueError):
                case = np.empty(0)  # ragged rows: reported below
            if case.shape != (2, 6):
                raise ValueError(
                    "options['agents'] must be two rows [sx, sy, gx, gy, pref_speed, radius], "
                    f"got shape {case.shape}"
                )
            dyn.validate_cases(case)
        key = np.array([[self._key_seed, self.case_index + 1]])
        if "episode_key" in options:
            key = check_keys(np.asarray(options["episode_key"]).reshape(1, -1), 1)
        name = opponents_for_cases(options.get("opponent", self.opponent), [self.case_index + 1])[0]
        if "agents" not in options:
            case = draw_case(self._case_rng, name)[0]  # static opponents get static cases
        self.case_index += 1  # only once the options are known to be valid
        self._batch = BatchedCollisionAvoidance(
            case[None], name, self.time_ratio, record=True,
            keys=key, **self._batch_kwargs
        )
        obs = self._batch.reset()[0]
        self._perception = None
        return obs, self._info(self._batch.state.pos[0], name)

    def _info(self, positions: np.ndarray, name: str) -> dict[str, Any]:
        b = self.batch
        return {
            "reached_goal": bool(b.reached_goal[0]),
            "collided": bool(b.collided[0]),
            "timed_out": bool(b.timed_out[0]),
            "positions": positions.copy(),
            "opponent": name,
            "case_index": self.case_index,
        }

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step of the episode; ``RuntimeError`` if it has already ended.

        :param action: an action index in ``[0, 10]`` (5: straight ahead).
        """
        b = self.batch
        act = _action_index(action)
        if b.done[0]:
            raise RuntimeError("episode has ended; call reset()")
        if self._perception is not None:
            b.record_observation(self._perception[0][None])
        obs, reward, terminated, truncated, info = b.step(np.array([act]))
        self._perception = None
        return (
            obs[0],
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            self._info(info["positions"][0], str(info["opponent"][0])),
        )

    def set_perception(self, observed_obs: np.ndarray, eps: Any = None) -> None:
        """Tell the env what the agent perceives now (e.g. an attacked observation).

        Shown by ``render()`` and recorded in ``trajectory()``.

        :param observed_obs: ``(11,)`` the observation the policy acts on.
        :param eps: the certified radius to draw around the perceived position: a scalar,
            ``(11,)`` or ``(2,)`` for the other agent's position (None: no box).
        """
        obs = np.asarray(observed_obs, dtype=np.float64).reshape(-1)
        if obs.shape != (11,) or not np.all(np.isfinite(obs)):
            raise ValueError(f"observed_obs must be 11 finite values, got shape {obs.shape}")
        box = None
        if eps is not None:
            e = np.asarray(eps, dtype=np.float64)
            if e.shape == ():
                box = np.array([float(e), float(e)])
            elif e.shape == (11,):
                box = e[list(dyn.OTHER_POSITION)].copy()
            elif e.shape == (2,):
                box = e.copy()
            else:
                raise ValueError(f"eps must be a scalar, (2,) or (11,), got shape {e.shape}")
            if not np.all(np.isfinite(box)) or np.any(box < 0):
                raise ValueError(f"eps must be finite and >= 0, got {box}")
        self._perception = (obs, box)

    def trajectory(self) -> Trajectory:
        """The current episode so far (positions of both agents at every step)."""
        return self.batch.trajectories()[0]

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        if self._figure is None:
            self._figure = Figure(figsize=(5, 5), dpi=80)
            FigureCanvasAgg(self._figure)
        fig = self._figure
        fig.clear()
        ax = fig.add_subplot(1, 1, 1)
        b = self.batch
        perceived = box = None
        if self._perception is not None:
            state = b.state
            perceived = dyn.world_position(state.pos[:, 0], state.goal[:, 0],
                                           self._perception[0][None].astype(np.float64))[0]
            box = self._perception[1]
        _, e_par, _, _ = dyn.ego_frame(b.state.pos[:, 0], b.state.goal[:, 0], b.state.heading[:, 0])
        frame_angle = float(np.arctan2(e_par[0, 1], e_par[0, 0]))
        traj = self.trajectory()
        draw_trajectory(
            ax, traj, perceived=perceived, eps_box=box, frame_angle=frame_angle,
            limits=_limits(b.cases[0], traj.positions.reshape(-1, 2)),
        )
        fig.tight_layout()
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[..., :3])

    def close(self) -> None:
        self._figure = None


def _limits(case: np.ndarray, visited: np.ndarray) -> tuple[float, float, float, float]:
    """Square view around the starts, goals and every position visited so far."""
    pts = np.concatenate([case[:, 0:2], case[:, 2:4], visited])
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    half = float(np.max(pts.max(axis=0) - pts.min(axis=0))) / 2 + 1.0 + float(case[:, 5].max())
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def _action_index(action: Any) -> int:
    arr = np.asarray(action)
    if arr.size != 1 or arr.dtype.kind not in "iu":
        raise ValueError(f"action must be an integer in [0, 10], got {action!r}")
    a = int(arr.reshape(-1)[0])
    if not 0 <= a < len(dyn.ACTIONS):
        raise ValueError(f"action must be an integer in [0, 10], got {a}")
    return a
