"""N collision-avoidance episodes stepped at once with numpy, and its SB3 ``VecEnv``.

``BatchedCollisionAvoidance`` is the evaluation-style batch: N fixed episodes, an ended episode
stays frozen (reward 0, flags stay set). ``CollisionAvoidanceVecEnv`` wraps the same machinery for
training: auto-reset from freshly drawn test cases. Both use
``carrl.domains.collision_avoidance.dynamics``, as the single gymnasium env does, so all three
produce identical episodes for the same case and actions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from . import dynamics as dyn
from .cases import draw_case
from .opponents.adversarial import check_keys
from .opponents.base import Opponent, make_opponent, opponents_for_cases
from .opponents.basic import ORCA_TIME_HORIZON

__all__ = [
    "BatchedCollisionAvoidance",
    "CollisionAvoidanceVecEnv",
    "Trajectory",
    "observation_space",
    "outcome",
]

COLLISION_REWARD = -0.25
GOAL_REWARD = 1.0
GETTING_CLOSE_RANGE = 0.2


def observation_space() -> gym.spaces.Box:
    """The 11-value observation's ``Box``, with honest (mostly unbounded) limits.

    Distances, radii and speeds are >= 0 but not bounded above (a user case may use any radius
    or speed); the heading in the ego frame lies in [-pi, pi]; positions, velocities and the
    surface gap (negative when overlapping) are unbounded.
    """
    inf = np.inf
    low = np.array([0, 0, -np.pi, 0, -inf, -inf, -inf, -inf, 0, 0, -inf], dtype=np.float32)
    high = np.array([inf, inf, np.pi, inf, inf, inf, inf, inf, inf, inf, inf], dtype=np.float32)
    return gym.spaces.Box(low=low, high=high, dtype=np.float32)


@dataclass(frozen=True)
class Trajectory:
    """One recorded episode, for plots: positions of both agents at every step.

    ``positions`` (T + 1, 2, 2) includes the start; ``observed`` (T + 1, 2), when recorded, is
    the other agent's position as the RL agent perceived it before each decision (NaN where
    nothing was recorded); ``outcome`` is "goal", "collision", "timeout" or "running".
    """

    positions: np.ndarray
    radii: np.ndarray
    goals: np.ndarray
    opponent: str
    outcome: str
    observed: np.ndarray | None = None


OUTCOMES = ("goal", "collision", "timeout")
"""How a finished episode ends (``outcome``), in the order tables list them."""


def outcome(reached_goal: bool, collided: bool, timed_out: bool) -> str:
    """How an episode ended, by the environment's precedence (a goal beats a collision).

    :param reached_goal: the RL agent reached its goal.
    :param collided: the agents collided.
    :param timed_out: the RL agent's time ran out.
    :return: "goal", "collision", "timeout" or "running".
    """
    if reached_goal:
        return "goal"
    if collided:
        return "collision"
    return "timeout" if timed_out else "running"


def _check_actions(actions: Any, n: int) -> np.ndarray:
    arr = np.asarray(actions)
    if arr.shape == () and n == 1:
        arr = arr.reshape(1)
    if arr.shape != (n,):
        raise ValueError(f"actions must have shape ({n},), got {arr.shape}")
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise ValueError(f"actions must be integers in [0, 10], got dtype {arr.dtype}")
    if np.any((arr < 0) | (arr >= len(dyn.ACTIONS))):
        raise ValueError(f"actions must be integers in [0, 10], got {arr[(arr < 0) | (arr > 10)]}")
    return arr.astype(np.int64)


class BatchedCollisionAvoidance:
    """N independent two-agent episodes with fixed test cases, stepped with numpy.

    ``reset()`` returns observations (N, 11) float32; ``step(actions)`` returns ``(obs, reward,
    terminated, truncated, info)``, arrays of length N. An episode that has ended stays frozen:
    reward 0, its flags stay set, its state no longer changes. ``active`` tells which are still
    running. The two shaping terms are off by default (sparse reward); with either on, each
    step's reward is clipped to [-0.25, 1] as the reference env did.

    :param cases: ``(N, 2, 6)`` test cases in the ``test_cases`` format.
    :param opponents: one name for all, "mixed" (case i faces
        ``MIXED_CYCLE[case_indices[i] % len]``) or a list of N names.
    :param time_ratio: the time limit over the straight-line travel time, > 0.
    :param orca_time_horizon: ORCA's time horizon (s), also the "adversarial" agent's.
    :param opponent_options: ``{name: constructor kwargs}`` for the opponents.
    :param getting_close_penalty: the reference env's ``-0.1 - gap/2`` when the surface gap is
        at most 0.2 m.
    :param time_penalty: subtracted from each step's reward, >= 0.
    :param record: keep every step's positions for ``trajectories()``.
    :param case_indices: the cases' indices for "mixed" (default ``0 .. N - 1``).
    :param keys: ``(N, 2)`` the episodes' keys ``(seed, episode)``, non-negative ints, which
        seed the draws of opponents that draw (the "adversarial" agent); default
        ``(0, case_indices)``.
    """

    def __init__(
        self,
        cases: np.ndarray,
        opponents: str | Sequence[str] = "noncoop",
        time_ratio: float = 8.0,
        *,
        orca_time_horizon: float = ORCA_TIME_HORIZON,
        opponent_options: Mapping[str, Mapping[str, Any]] | None = None,
        getting_close_penalty: bool = False,
        time_penalty: float = 0.0,
        record: bool = False,
        case_indices: Sequence[int] | None = None,
        keys: np.ndarray | None = None,
    ) -> None:
        self.cases = dyn.validate_cases(cases).copy()  # ours: reset_episodes writes into it
        n = self.cases.shape[0]
        if n == 0:
            raise ValueError("need at least one test case")
        if not np.isfinite(time_ratio) or time_ratio <= 0:
            raise ValueError(f"time_ratio must be a positive finite number, got {time_ratio}")
        if not np.isfinite(time_penalty) or time_penalty < 0:
            raise ValueError(f"time_penalty must be >= 0, got {time_penalty}")
        self.time_ratio = float(time_ratio)
        self.getting_close_penalty = bool(getting_close_penalty)
        self.time_penalty = float(time_penalty)
        self.record = bool(record)
        self._options: dict[str, dict[str, Any]] = {
            name: {"time_horizon": orca_time_horizon} for name in ("orca", "adversarial")}
        for name, opts in (opponent_options or {}).items():
            self._options.setdefault(name, {}).update(opts)
        indices = np.arange(n) if case_indices is None else np.asarray(case_indices)
        if indices.shape != (n,):
            raise ValueError(f"case_indices must have length {n}, got shape {indices.shape}")
        self.opponent_names = np.array(opponents_for_cases(opponents, indices), dtype=object)
        self.keys = check_keys(np.stack([np.zeros(n, np.int64), indices], axis=1)
                               if keys is None else keys, n).copy()
        self._opponents: dict[str, Opponent] = {}
        for name in dict.fromkeys(self.opponent_names):
            self._get_opponent(name)
        self.n = n
        self.state: dyn.State | None = None

    # -- opponents ---------------------------------------------------------------------------
    def _get_opponent(self, name: str) -> Opponent:
        if name not in self._opponents:
            self._opponents[name] = make_opponent(name, **self._options.get(name, {}))
        return self._opponents[name]

    def _static_mask(self, names: np.ndarray) -> np.ndarray:
        return np.array([not self._get_opponent(nm).moves for nm in names], dtype=bool)

    @property
    def max_steps(self) -> int:
        """An upper bound on any episode's length in steps (the RL agent's time limits)."""
        start, goal, speed = self.cases[:, 0, 0:2], self.cases[:, 0, 2:4], self.cases[:, 0, 4]
        limit = np.maximum(
            self.time_ratio * (np.linalg.norm(goal - start, axis=1) - dyn.GOAL_TOLERANCE) / speed,
            dyn.DT)
        return int(np.ceil(limit.max() / dyn.DT)) + 1

    # -- episode control ---------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Start all N episodes from their cases; returns observations (N, 11) float32."""
        n = self.n
        self.state = dyn.initial_state(
            self.cases, self.time_ratio, self._static_mask(self.opponent_names)
        )
        self.reached_goal = np.zeros(n, dtype=bool)
        self.collided = np.zeros(n, dtype=bool)
        self.timed_out = np.zeros(n, dtype=bool)
        self.episode_step = np.zeros(n, dtype=np.int64)
        self._history: list[np.ndarray] = [self.state.pos.copy()] if self.record else []
        self._observed: list[np.ndarray] = []
        for name, opp in self._opponents.items():
            idx = np.flatnonzero(self.opponent_names == name)
            if len(idx):
                opp.reset(self.state, idx, self.keys[idx])
        self._obs = dyn.observe(self.state)
        return self._obs.copy()

    def reset_episodes(
        self, idx: np.ndarray, cases: np.ndarray, opponents: Sequence[str], keys: np.ndarray
    ) -> np.ndarray:
        """Restart episodes ``idx`` with new ``cases`` (k, 2, 6) and concrete ``opponents``.

        Used by the auto-resetting ``VecEnv``; returns the new observations (k, 11).

        :param idx: ``(k,)`` the episodes to restart.
        :param cases: ``(k, 2, 6)`` their new cases.
        :param opponents: ``k`` registered opponent names (not "mixed").
        :param keys: ``(k, 2)`` the new episodes' keys ``(seed, episode)``.
        """
        self._require_reset()
        if self.record:
            raise RuntimeError("reset_episodes is for unrecorded batches (record=False)")
        idx = np.asarray(idx, dtype=np.int64)
        cases = dyn.validate_cases(cases)
        if "mixed" in list(opponents):
            raise ValueError("reset_episodes needs concrete opponent names, not 'mixed'")
        names = np.array(opponents_for_cases(list(opponents), range(len(idx))), dtype=object)
        if cases.shape[0] != len(idx) or len(names) != len(idx):
            raise ValueError("reset_episodes needs one case and one opponent per index")
        keys = check_keys(keys, len(idx))
        fresh = dyn.initial_state(cases, self.time_ratio, self._static_mask(names))
        s = self.state
        s.put(idx, fresh)
        self.cases[idx] = cases
        self.opponent_names[idx] = names
        self.keys[idx] = keys
        for flag in (self.reached_goal, self.collided, self.timed_out):
            flag[idx] = False
        self.episode_step[idx] = 0
        for name in dict.fromkeys(names):
            sel = names == name
            self._get_opponent(name).reset(s, idx[sel], keys[sel])
        self._obs[idx] = dyn.observe(s.take(idx))
        return self._obs[idx].copy()

    def _require_reset(self) -> dyn.State:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        return self.state

    @property
    def done(self) -> np.ndarray:
        """Bool (N,): the episode has ended (goal, collision or time limit)."""
        return self.reached_goal | self.collided | self.timed_out

    @property
    def active(self) -> np.ndarray:
        """Bool (N,): the episode is still running."""
        return ~self.done

    # -- stepping ----------------------------------------------------------------------------
    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Advance every running episode by one step with the RL agent's ``actions`` (N,) int.

        :param actions: ``(N,)`` action indices in ``[0, 10]`` (ended episodes' are ignored).
        """
        s = self._require_reset()
        actions = _check_actions(actions, self.n)
        run = self.active
        run_idx = np.flatnonzero(run)
        k = len(run_idx)
        reward = np.zeros(self.n)
        if k:
            speed = np.zeros((k, 2))
            dheading = np.zeros((k, 2))
            moving = np.ones((k, 2), dtype=bool)
            speed[:, 0] = dyn.RL_SPEED
            dheading[:, 0] = dyn.ACTIONS[actions[run_idx]]
            moving[:, 1] = ~s.stopped[run_idx, 1]
            names = self.opponent_names[run_idx]
            for name, opp in self._opponents.items():
                sel = np.flatnonzero(moving[:, 1] & (names == name))
                if len(sel):
                    sp, dh = opp.commands(s, run_idx[sel])
                    speed[sel, 1] = sp
                    dheading[sel, 1] = dh
            dyn.apply_commands(s, run_idx, speed, dheading, moving)
            self.episode_step[run_idx] += 1

            sub = s if k == self.n else s.take(run_idx)  # only running episodes change
            goal = dyn.at_goal(sub)
            gap = dyn.surface_gap(sub)
            reached = goal[:, 0]
            collided = ~reached & (gap <= 0)
            timed_out = ~reached & ~collided & (sub.time_left[:, 0] <= 0)
            s.stopped[run_idx, 1] |= goal[:, 1] | (sub.time_left[:, 1] <= 0)
            r = np.zeros(k)
            r[reached] = GOAL_REWARD
            r[collided] = COLLISION_REWARD
            if self.getting_close_penalty or self.time_penalty:
                if self.getting_close_penalty:
                    close = ~reached & ~collided & (gap <= GETTING_CLOSE_RANGE)
                    r[close] += -0.1 - gap[close] / 2
                r -= self.time_penalty
                r = np.clip(r, COLLISION_REWARD, GOAL_REWARD)
            reward[run_idx] = r
            self.reached_goal[run_idx] = reached
            self.collided[run_idx] = collided
            self.timed_out[run_idx] = timed_out
            self._obs[run_idx] = dyn.observe(sub)
            if self.record:
                self._history.append(s.pos.copy())
        terminated = self.reached_goal | self.collided
        info = {
            "reached_goal": self.reached_goal.copy(),
            "collided": self.collided.copy(),
            "timed_out": self.timed_out.copy(),
            "positions": s.pos.copy(),
            "opponent": self.opponent_names.copy(),
            "episode_step": self.episode_step.copy(),
        }
        return self._obs.copy(), reward, terminated, self.timed_out.copy(), info

    # -- recording ---------------------------------------------------------------------------
    def record_observation(self, obs: np.ndarray) -> None:
        """Remember the (possibly perturbed) observation the RL agent acts on this step.

        Call it before ``step``; ``trajectories()`` then reports the other agent's perceived
        position per step. Only with ``record=True``.

        :param obs: ``(N, 11)`` the observations the agent acts on.
        """
        s = self._require_reset()
        if not self.record:
            raise RuntimeError("record_observation needs record=True")
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.n, 11):
            raise ValueError(f"observations must have shape ({self.n}, 11), got {obs.shape}")
        step = len(self._history) - 1
        while len(self._observed) < step:
            self._observed.append(np.full((self.n, 2), np.nan))
        seen = dyn.world_position(s.pos[:, 0], s.goal[:, 0], np.asarray(obs, np.float64))
        seen[~self.active] = np.nan
        if len(self._observed) == step:
            self._observed.append(seen)
        else:
            self._observed[step] = seen

    def trajectories(self) -> list[Trajectory]:
        """The recorded episodes so far, one ``Trajectory`` each (needs ``record=True``)."""
        s = self._require_reset()
        if not self.record:
            raise RuntimeError("trajectories() needs record=True")
        hist = np.stack(self._history)  # (T + 1, N, 2, 2)
        obs_hist = None
        if self._observed:
            obs_hist = np.full((hist.shape[0], self.n, 2), np.nan)
            obs_hist[: len(self._observed)] = np.stack(self._observed)
        out = []
        for i in range(self.n):
            length = int(self.episode_step[i]) + 1
            out.append(
                Trajectory(
                    positions=hist[:length, i].copy(),
                    radii=s.radius[i].copy(),
                    goals=s.goal[i].copy(),
                    opponent=str(self.opponent_names[i]),
                    outcome=outcome(self.reached_goal[i], self.collided[i], self.timed_out[i]),
                    observed=None if obs_hist is None else obs_hist[:length, i].copy(),
                )
            )
        return out


class CollisionAvoidanceVecEnv(VecEnv):
    """SB3 ``VecEnv`` of ``num_envs`` episodes with auto-reset from fresh test cases (training).

    Cases are drawn in sequence from ``default_rng(seed)`` (so ``test_cases(k, seed)`` are the
    first k episodes); under ``opponent="mixed"`` the k-th drawn case faces
    ``MIXED_CYCLE[k % len]``; its episode key is ``(seed, k)``. On an episode's end, ``infos[i]``
    carries ``terminal_observation`` and ``TimeLimit.truncated`` (SB3's conventions) and the slot
    restarts at once.

    :param num_envs: the number of episode slots, >= 1.
    :param opponent: an opponent name, "mixed", or one name per slot.
    :param seed: the integer seed of the case stream.
    :param time_ratio: the time limit over the straight-line travel time.
    :param env_kwargs: passed to ``BatchedCollisionAvoidance`` (``orca_time_horizon``, shaping).
    """

    def __init__(
        self,
        num_envs: int,
        opponent: str | Sequence[str] = "mixed",
        seed: int = 0,
        time_ratio: float = 8.0,
        **env_kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        opponents_for_cases(opponent, [0])  # validates the name early
        self.opponent = opponent
        self.time_ratio = time_ratio
        self._env_kwargs = env_kwargs
        self._seed = int(seed)
        self.render_mode = None
        self._rng = np.random.default_rng(self._seed)
        self._case_count = 0
        self._batch = self._new_batch(num_envs)
        super().__init__(num_envs, observation_space(), gym.spaces.Discrete(len(dyn.ACTIONS)))
        self._actions: np.ndarray | None = None

    def _draw(self, k: int) -> tuple[np.ndarray, list[str], np.ndarray]:
        count = np.arange(self._case_count, self._case_count + k)
        names = opponents_for_cases(self.opponent, count)
        cases = np.stack([draw_case(self._rng, name)[0] for name in names])
        self._case_count += k
        return cases, names, np.stack([np.full(k, self._seed), count], axis=1)

    def _new_batch(self, n: int) -> BatchedCollisionAvoidance:
        cases, names, keys = self._draw(n)
        return BatchedCollisionAvoidance(cases, names, self.time_ratio, keys=keys,
                                         **self._env_kwargs)

    @property
    def batch(self) -> BatchedCollisionAvoidance:
        """The underlying batch (true state, current cases and opponents)."""
        return self._batch

    def reset(self) -> np.ndarray:
        """Draw ``num_envs`` fresh cases (re-seeded if ``seed()`` was called) and start them."""
        if self._seeds[0] is not None:
            self._seed = int(self._seeds[0])
            self._rng = np.random.default_rng(self._seed)
            self._case_count = 0
            self._batch = self._new_batch(self.num_envs)
        elif self._batch.state is not None:  # a reset after play: fresh cases
            self._batch = self._new_batch(self.num_envs)
        self._reset_seeds()
        self._reset_options()
        obs = self._batch.reset()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """SB3's ``step_async``: keep ``actions`` for ``step_wait``.

        :param actions: ``num_envs`` action indices.
        """
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("step_async must be called before step_wait")
        obs, reward, terminated, truncated, info = self._batch.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        ended = np.flatnonzero(dones)
        for i in ended:
            infos[i] = {
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                "is_success": bool(info["reached_goal"][i]),
                "reached_goal": bool(info["reached_goal"][i]),
                "collided": bool(info["collided"][i]),
                "timed_out": bool(info["timed_out"][i]),
                "opponent": str(info["opponent"][i]),
            }
        if len(ended):
            cases, names, keys = self._draw(len(ended))
            obs[ended] = self._batch.reset_episodes(ended, cases, names, keys)
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release (no subprocesses)."""

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """SB3's ``get_attr``: the attribute of this one object, once per index.

        :param attr_name: the attribute.
        :param indices: the env indices (None: all).
        """
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """SB3's ``set_attr``: set the attribute on this object (shared by every index).

        :param attr_name: the attribute.
        :param value: its new value.
        :param indices: ignored: the envs share one object.
        """
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """SB3's ``env_method``: call this object's method once per index.

        :param method_name: the method.
        :param method_args: its positional arguments.
        :param indices: the env indices (None: all).
        :param method_kwargs: its keyword arguments.
        """
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """SB3's ``env_is_wrapped``: False for every index (no gymnasium wrappers inside).

        :param wrapper_class: the wrapper asked about.
        :param indices: the env indices (None: all).
        """
        return [False for _ in self._get_indices(indices)]
