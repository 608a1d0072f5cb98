"""CartPole as the paper ran it: gymnasium's CartPole-v1 capped at 200 steps, N episodes at once.

``CartPoleBatch`` plays N fixed episodes in lockstep on gymnasium's vectorised CartPole; an ended
episode stays frozen (its auto-reset is ignored), the shape every batch env of the package has.
Episode ``j`` of seed ``s`` starts from row ``j`` of ``default_rng(s).uniform(-0.05, 0.05, (., 4))``
(CartPole's own reset distribution), so an episode is the same whichever batch it runs in.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from carrl.threats.sensor import DirectSensor

__all__ = ["CARTPOLE_MAX_STEPS", "CARTPOLE_NOISE_SIGMA", "CARTPOLE_SENSOR", "OBS_NAMES",
           "CartPoleBatch", "initial_states"]

CARTPOLE_MAX_STEPS = 200
"""The paper's episodes are capped at 200 steps (the reward is the number of steps balanced)."""
OBS_NAMES = ("cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity")
CARTPOLE_SENSOR = DirectSensor("all-state", len(OBS_NAMES), range(len(OBS_NAMES)))
"""The paper's CartPole perturbation: noise on all four observations, nothing derived."""
CARTPOLE_NOISE_SIGMA = 0.25
"""The paper's CartPole noise: uniform, sigma = 0.25 on all four observations (Sec. 5.2)."""


def initial_states(seed: int, episodes: Sequence[int] | np.ndarray) -> np.ndarray:
    """Start states ``(len(episodes), 4)`` of episodes ``episodes`` of seed ``seed``.

    :param seed: the episodes' seed.
    :param episodes: non-negative episode indices (row ``j`` of the seed's draw is episode ``j``).
    """
    idx = np.asarray(episodes, dtype=np.int64)
    if idx.ndim != 1 or (idx < 0).any():
        raise ValueError(f"episodes must be non-negative indices, got {episodes!r}")
    n = int(idx.max()) + 1 if len(idx) else 0
    return np.random.default_rng(int(seed)).uniform(-0.05, 0.05, size=(n, 4))[idx]


class CartPoleBatch:
    """N fixed CartPole episodes, capped at 200 steps; ended episodes stay frozen.

    ``info``: ``reached_goal`` = balanced for all 200 steps, ``collided`` = the pole fell or the
    cart left the track before, ``timed_out`` = False (the cap is the goal).

    :param init_states: ``(N, 4)`` finite start states, one row per episode.
    """

    n_actions = 2
    max_steps = CARTPOLE_MAX_STEPS

    def __init__(self, init_states: np.ndarray) -> None:
        init = np.asarray(init_states, dtype=np.float64)
        if init.ndim != 2 or init.shape[1] != 4 or len(init) == 0 or not np.isfinite(init).all():
            raise ValueError(f"init_states must be a finite (N, 4) array, got {init.shape}")
        self.init = init
        self.n = len(init)
        self.env = CartPoleVectorEnv(num_envs=self.n, max_episode_steps=CARTPOLE_MAX_STEPS)
        self.reached_goal = np.zeros(self.n, dtype=bool)
        self.collided = np.zeros(self.n, dtype=bool)
        self.timed_out = np.zeros(self.n, dtype=bool)
        self._started = False

    @property
    def done(self) -> np.ndarray:
        """Bool (N,): the episode has ended."""
        return self.reached_goal | self.collided

    @property
    def active(self) -> np.ndarray:
        """Bool (N,): the episode is still running."""
        return ~self.done

    def reset(self) -> np.ndarray:
        """Start every episode from its initial state; observations (N, 4) float32."""
        self.env.reset(seed=0)
        self.env.state = self.init.T.copy()
        self.reached_goal[:] = False
        self.collided[:] = False
        self._started = True
        return self.init.astype(np.float32)

    def step(self, actions: np.ndarray):
        """One step of every running episode; ``actions`` (N,) in {0, 1}.

        :param actions: ``(N,)`` actions in {0, 1} (those of ended episodes are ignored).
        :return: ``(obs, reward, terminated, truncated, info)``; reward and flags are 0 / False for
            episodes that had already ended.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.n,) or not np.isin(actions, (0, 1)).all():
            raise ValueError(f"actions must be N = {self.n} values in {{0, 1}}")
        was = self.active
        obs, reward, terminated, truncated, _ = self.env.step(actions.astype(np.int64))
        reward = np.where(was, reward, 0.0)
        self.collided |= was & terminated
        self.reached_goal |= was & truncated & ~terminated
        info = {"reached_goal": self.reached_goal.copy(), "collided": self.collided.copy(),
                "timed_out": self.timed_out.copy()}
        return obs, reward, was & terminated, was & truncated, info


def reset_states(seeds: Sequence[int], episodes: int) -> np.ndarray:
    """Start states of ``gym.make("CartPole-v1").reset(seed=s * 10_000 + e)``, ``(n, 4)``.

    The held-out episodes of checkpoint selection (``Domain.selection_batch``).

    :param seeds: the seeds ``s``.
    :param episodes: episodes ``e = 0 .. episodes - 1`` per seed.
    """
    env = gym.make("CartPole-v1", max_episode_steps=CARTPOLE_MAX_STEPS)
    starts = []
    for seed in seeds:
        for episode in range(episodes):
            env.reset(seed=int(seed) * 10_000 + episode)
            starts.append(np.array(env.unwrapped.state, dtype=np.float64))
    env.close()
    return np.stack(starts)
