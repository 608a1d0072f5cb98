"""Collision-avoidance episodes with every step kept: for trajectory figures and recordings.

``rollout`` runs N episodes through the one episode runner
(``carrl.experiments.episodes.run_episodes``) with recording on, and returns ``Trajectories``: true
and observed positions, observations, Q-values and certified bounds per step (paper Figs. 5 and 6,
the rerun recordings).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carrl.domains.collision_avoidance import ACTIONS, BatchedCollisionAvoidance, Trajectory
from carrl.domains.collision_avoidance.batched import outcome
from carrl.domains.collision_avoidance.dynamics import validate_cases, world_position
from carrl.domains.collision_avoidance.opponents.basic import ORCA_TIME_HORIZON
from carrl.experiments.episodes import as_policy, run_episodes
from carrl.threats.perturbations import Perturbation

__all__ = ["Trajectories", "rollout"]


@dataclass(frozen=True)
class Trajectories:
    """Per-step record of N collision-avoidance episodes run in lockstep (``rollout``).

    T is the number of steps until the last episode ended; step ``t`` of episode ``i`` is a real
    decision only where ``active[t, i]`` (ended episodes are frozen; their later entries repeat
    the final state with reward 0).

    - ``positions`` (T + 1, N, 2, 2): true positions of [RL agent, other agent], ``[0]`` = start.
    - ``true_obs``, ``observed_obs`` (T, N, 11): what the env computed / what the agent saw.
    - ``observed_other`` (T, N, 2): the other agent's *observed* position in the world frame.
    - ``q_values`` (T, N, A): nominal Q-values of the observed obs; ``q_lower``, ``q_upper``
      (T, N, A): the policy's certified bounds (equal to ``q_values`` at eps = 0).
    - ``actions`` (T, N) int, ``certified`` (T, N) bool, ``rewards`` (T, N), ``active`` (T, N).
    - ``certificate`` (T, N): each decision's solution certificate, a certified bound on the value
      the choice can give up (``carrl.policy.Decision``; 0 where certified).
    - ``cases`` (N, 2, 6), ``opponents`` (N names); final ``reached_goal``, ``collided``,
      ``timed_out`` (N,) bool and ``steps`` (N,) int.
    """

    positions: np.ndarray
    true_obs: np.ndarray
    observed_obs: np.ndarray
    observed_other: np.ndarray
    q_values: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    actions: np.ndarray
    certified: np.ndarray
    rewards: np.ndarray
    active: np.ndarray
    cases: np.ndarray
    opponents: list[str]
    reached_goal: np.ndarray
    collided: np.ndarray
    timed_out: np.ndarray
    steps: np.ndarray
    certificate: np.ndarray

    @property
    def outcomes(self) -> list[str]:
        """Per episode: "goal", "collision", "timeout" (or "running")."""
        return [outcome(g, c, t) for g, c, t in
                zip(self.reached_goal, self.collided, self.timed_out, strict=True)]

    def closest_gap(self) -> np.ndarray:
        """Per episode, the smallest surface gap (m) between the agents over its steps."""
        rel = self.positions[:, :, 1] - self.positions[:, :, 0]
        gap = np.linalg.norm(rel, axis=-1) - self.cases[None, :, 0, 5] - self.cases[None, :, 1, 5]
        alive = np.concatenate([np.ones((1, len(self.cases)), bool), self.active], axis=0)
        return np.where(alive, gap, np.inf).min(axis=0)

    def episodes(self, indices: Sequence[int] | None = None) -> list[Trajectory]:
        """One ``Trajectory`` per episode (all, or ``indices``), for the plots.

        :param indices: the episodes (None: all).
        """
        n = len(self.cases)
        picked = range(n) if indices is None else [int(i) for i in indices]
        out = []
        for i in picked:
            if not 0 <= i < n:
                raise ValueError(f"episode index {i} out of range [0, {n})")
            t = int(self.steps[i])
            observed = np.full((t + 1, 2), np.nan)
            observed[:t] = self.observed_other[:t, i]
            out.append(Trajectory(positions=self.positions[: t + 1, i].copy(),
                                  radii=self.cases[i, :, 5].copy(),
                                  goals=self.cases[i, :, 2:4].copy(),
                                  opponent=self.opponents[i], outcome=self.outcomes[i],
                                  observed=observed))
        return out


def rollout(
    policy: Any,
    cases: np.ndarray,
    opponents: str | Sequence[str],
    perturbation: Perturbation | None = None,
    *,
    keys: np.ndarray | None = None,
    eps: Any = None,
    time_ratio: float = 8.0,
    orca_time_horizon: float = ORCA_TIME_HORIZON,
    opponent_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> Trajectories:
    """Run N collision-avoidance episodes with full per-step records (see ``Trajectories``).

    The same call gives the same episodes, and a sweep's episode ``(s, e)`` is replayed with key
    ``(s, e)``; one batch can play the same case at several ``eps`` (Fig. 6).

    :param policy: a ``CARRLPolicy`` (its bounds and certified flags are recorded) or a DQN
        (played nominally).
    :param cases: ``(N, 2, 6)`` test cases.
    :param opponents: one opponent name, "mixed", or one name per case.
    :param perturbation: what the sensor gets wrong (None: nothing).
    :param keys: ``(N, 2)`` episode keys of the noise streams and of the opponents' draws
        (default ``(0, i)``).
    :param eps: the policy's radius per episode, ``(N,)`` or ``(N, k)`` sensor errors (default
        the policy's own).
    :param time_ratio: the time limit over the straight-line travel time.
    :param orca_time_horizon: ORCA's time horizon (s).
    :param opponent_options: ``{name: constructor kwargs}`` (e.g. ``{"adversarial": {"c": -1}}``).
    """
    carrl = as_policy(policy)
    if eps is not None and np.ndim(eps) == 1:  # one value per episode: a column (N, 1)
        eps = np.asarray(eps, dtype=np.float64)[:, None]
    cases = validate_cases(cases)
    env = BatchedCollisionAvoidance(cases, opponents, time_ratio=time_ratio,
                                    orca_time_horizon=orca_time_horizon,
                                    opponent_options=opponent_options, keys=keys)
    result = run_episodes(env, carrl, perturbation, keys=keys, eps=eps,
                          default_action=len(ACTIONS) // 2, record=True,
                          record_info=("positions",))
    rec = result.record
    assert rec is not None
    positions = np.concatenate([cases[None, :, :, 0:2], rec.info["positions"]], axis=0)
    observed_other = world_position(positions[:-1, :, 0], cases[None, :, 0, 2:4],
                                    rec.observed_obs.astype(np.float64))
    return Trajectories(
        positions=positions,
        true_obs=rec.true_obs,
        observed_obs=rec.observed_obs,
        observed_other=observed_other,
        q_values=rec.q_values,
        q_lower=rec.q_lower,
        q_upper=rec.q_upper,
        actions=rec.actions,
        certified=rec.certified,
        rewards=rec.rewards,
        active=rec.active,
        cases=cases,
        opponents=[str(name) for name in env.opponent_names],
        reached_goal=result.reached_goal,
        collided=result.collided,
        timed_out=result.timed_out,
        steps=result.steps,
        certificate=rec.certificate,
    )
