"""N fixed MinAtar episodes stepped together, in the shape of the other domains' batches.

MinAtar is not vectorised: ``MinAtarBatch`` holds one ``MinAtarEnv`` per episode and steps the
running ones in turn (a Breakout frame costs ~20 us, far below a decision's bounds). Episode
``(s, e)`` is reset with ``episode_seed(s, e)`` (a ``SeedSequence`` of the key, the highway
domain's rule), so any split of the episodes over batches or processes replays the
same episodes; an ended episode stays frozen (reward 0, its flags kept).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .env import MinAtarEnv

__all__ = ["MinAtarBatch", "episode_seed"]


def episode_seed(seed: int, episode: int) -> int:
    """MinAtar's reset seed for episode ``episode`` of evaluation seed ``seed``: independent
    streams per key, no collisions between seeds however many episodes each has.

    :param seed: the evaluation seed, >= 0.
    :param episode: the episode index, >= 0.
    """
    if min(seed, episode) < 0:
        raise ValueError(f"seed and episode must be >= 0, got {(seed, episode)}")
    return int(np.random.SeedSequence((int(seed), int(episode))).generate_state(1, np.uint32)[0])


class MinAtarBatch:
    """N MinAtar episodes with fixed reset seeds; observations flattened ``(N, C * H * W)``.

    The flat order is torch's NCHW ``flatten`` of the ``(C, H, W)`` image, the order the
    network's leading ``nn.Unflatten`` undoes. ``info``: ``collided`` (the game ended: Breakout's
    ball was lost), ``timed_out`` (cut at ``max_steps``), ``reached_goal`` (always False: a
    MinAtar game has no goal, its score is the reward), ``episode_step``.

    :param keys: one ``(seed, episode)`` pair per episode.
    :param game: the MinAtar game.
    :param max_steps: the episode's step limit (truncation, counted as ``timed_out``).
    """

    def __init__(self, keys: Sequence[tuple[int, int]], game: str = "breakout",
                 max_steps: int = 1000) -> None:
        if isinstance(keys, str | bytes) or len(keys) == 0:
            raise ValueError("need at least one episode key (seed, episode)")
        self.keys = [(int(s), int(e)) for s, e in keys]
        self.seeds = [episode_seed(s, e) for s, e in self.keys]
        self.n = len(self.keys)
        self.max_steps = int(max_steps)
        self.envs = [MinAtarEnv(game, max_episode_steps=self.max_steps) for _ in self.keys]
        self.shape = self.envs[0].observation_space.shape
        self.n_obs = int(np.prod(self.shape))
        self.n_actions = int(self.envs[0].action_space.n)
        self._obs: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        """Start every episode from its seed; observations ``(N, C * H * W)`` float32."""
        self._obs = np.stack([env.reset(seed=s)[0].reshape(-1)
                              for env, s in zip(self.envs, self.seeds, strict=True)])
        self.collided = np.zeros(self.n, dtype=bool)
        self.timed_out = np.zeros(self.n, dtype=bool)
        self.reached_goal = np.zeros(self.n, dtype=bool)
        self.episode_step = np.zeros(self.n, dtype=np.int64)
        return self._obs.copy()

    @property
    def done(self) -> np.ndarray:
        """Bool (N,): the episode has ended."""
        if self._obs is None:
            raise RuntimeError("call reset() before using the batch")
        return self.collided | self.timed_out

    @property
    def active(self) -> np.ndarray:
        """Bool (N,): the episode is still running."""
        return ~self.done

    def step(self, actions: np.ndarray):
        """One frame of every running episode.

        :param actions: ``(N,)`` action indices (those of ended episodes are ignored).
        :return: ``(obs, reward, terminated, truncated, info)``, arrays of length N; zeros and
            False for episodes that had already ended.
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.n,) or not np.isin(actions, np.arange(self.n_actions)).all():
            raise ValueError(f"actions must be N = {self.n} integers in [0, {self.n_actions})")
        was = self.active
        reward = np.zeros(self.n)
        terminated = np.zeros(self.n, dtype=bool)
        truncated = np.zeros(self.n, dtype=bool)
        for i in np.flatnonzero(was):
            obs, reward[i], terminated[i], truncated[i], _ = self.envs[i].step(int(actions[i]))
            self._obs[i] = obs.reshape(-1)
        self.episode_step += was
        self.collided |= terminated
        self.timed_out |= truncated
        info = {"collided": self.collided.copy(), "timed_out": self.timed_out.copy(),
                "reached_goal": self.reached_goal.copy(),
                "episode_step": self.episode_step.copy()}
        return self._obs.copy(), reward, terminated, truncated, info
