"""The SB3 training env of a domain that steps one gymnasium env at a time (highway, MinAtar)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

__all__ = ["single_env_vec"]


def single_env_vec(env_id: str, env_kwargs: Mapping[str, Any], seed: int) -> VecEnv:
    """``gym.make(env_id, **env_kwargs)`` in SB3's ``DummyVecEnv``, its actions and resets seeded.

    :param env_id: the registered gymnasium id.
    :param env_kwargs: the env's keyword arguments (the training config's).
    :param seed: seeds the env's action space and its first reset.
    """

    def one() -> gym.Env:
        env = gym.make(env_id, **env_kwargs)
        env.action_space.seed(seed)
        return env

    venv = DummyVecEnv([one])
    venv.seed(seed)
    return venv
