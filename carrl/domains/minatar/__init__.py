"""MinAtar Breakout (ours, beyond the paper): image observations, a convolutional Q-network.

An optional domain: MinAtar is GPL-3.0, carrl MIT, so MinAtar is the extra ``carrl[minatar]``
(``pip install carrl[minatar]``), never a core dependency. Importing this package without it
raises an ``ImportError`` saying so (``carrl.domains.minatar.env`` is the one module that imports
MinAtar); ``carrl.domains.get_domain("minatar-breakout")`` imports it on first use.

Episode ``(s, e)`` is the MinAtar Breakout game of reset seed ``episode_seed(s, e)``, sticky
actions 0.1 and difficulty ramping on (the MinAtar paper's setting), the full 6-action set. The
observation is the ``4 x 10 x 10`` occupancy image (paddle, ball, trail, brick) flattened in
NCHW order (400 values in {0, 1}); the perturbation model ``PIXELS`` adds the error to every pixel
directly, in the image's units (an L_inf ``eps`` of 0.1 lets each pixel be off by 0.1). The
score is the reward (one point a brick); ``collided`` is the game's end (the ball was lost),
``timed_out`` a cut at ``max_steps`` decisions (option, default 1,000), ``reached_goal`` never.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from carrl import ENV_IDS
from carrl.domains import Domain, register_domain, with_defaults
from carrl.domains.single_env import single_env_vec
from carrl.threats.sensor import DirectSensor

# MinAtar first: without the extra, every import of this package (and so loading the shipped
# model, whose archive names .agent's classes) fails here, before any submodule is imported.
from .env import GAMES, MINATAR_VERSION, MinAtarEnv, picture

# isort: split
from .agent import PAPER_DQN, MinAtarCNN, PaperEpsilon, make_minatar_dqn
from .batched import MinAtarBatch, episode_seed

__all__ = ["ACTIONS", "CHANNELS", "DEFAULT_MAX_STEPS", "DOMAIN", "ENV_ID", "GAMES",
           "IMAGE_SHAPE", "MINATAR_VERSION", "OBS_NAMES", "PAPER_DQN", "PIXELS", "MinAtarBatch",
           "MinAtarCNN", "MinAtarEnv", "PaperEpsilon", "episode_seed", "make_minatar_dqn",
           "picture"]

ENV_ID = ENV_IDS["minatar-breakout"]
CHANNELS = ("paddle", "ball", "trail", "brick")
"""Breakout's image channels, in MinAtar's order."""
IMAGE_SHAPE = (len(CHANNELS), 10, 10)
ACTIONS = ("noop", "left", "up", "right", "down", "fire")
"""MinAtar's full action set; in Breakout only ``left`` and ``right`` move the paddle, the other
four are the same no-op (the paper trains on all six)."""
OBS_NAMES = tuple(f"{c}[{r},{k}]" for c in CHANNELS for r in range(10) for k in range(10))
PIXELS = DirectSensor("pixels", len(OBS_NAMES), range(len(OBS_NAMES)))
"""The pixel perturbation: an error on every pixel of every channel, in the image's units."""
DEFAULT_MAX_STEPS = 1000
"""Evaluation episodes are cut here (a greedy agent could rally for ever: bricks respawn); the
shipped DQN's longest of 100 greedy episodes took 162 frames."""


def _check_options(given: Mapping[str, Any]) -> dict[str, Any]:
    opts = with_defaults("minatar-breakout", given, {"max_steps": DEFAULT_MAX_STEPS})
    steps = opts["max_steps"]
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"max_steps must be a positive integer (frames), got {steps!r}")
    opts["max_steps"] = int(steps)
    return opts


def _make_batch(seeds: np.ndarray, episodes: np.ndarray,
                opts: Mapping[str, Any]) -> tuple[MinAtarBatch, dict[str, Any]]:
    keys = [(int(s), int(e)) for s, e in zip(seeds, episodes, strict=True)]
    return MinAtarBatch(keys, "breakout", opts["max_steps"]), {
        "opponent": ["none"] * len(keys), "blocked": np.zeros(len(keys), dtype=bool)}


def _train_env(env_kwargs: Mapping[str, Any], n_envs: int, seed: int,
               single_env: bool) -> VecEnv:
    """``carrl/MinAtar-Breakout-v0`` in SB3's ``DummyVecEnv`` (the paper trains on one env)."""
    return single_env_vec(ENV_ID, env_kwargs, seed)


def _selection_batch(seed: int, episodes: int, env_kwargs: Mapping[str, Any]) -> MinAtarBatch:
    return MinAtarBatch([(seed, e) for e in range(episodes)], "breakout")


DOMAIN = Domain(
    name="minatar-breakout",
    env_id=ENV_ID,
    obs_names=OBS_NAMES,
    n_actions=len(ACTIONS),
    sensors={PIXELS.name: PIXELS},
    make_batch=_make_batch,
    check_options=_check_options,
    make_train_env=_train_env,
    make_dqn=make_minatar_dqn,
    selection_batch=_selection_batch,
    selection_score=lambda result: float(result.reward.mean()),
    default_action=0,
    notes="ours, beyond the paper: MinAtar Breakout (GPL-3.0 extra carrl[minatar]), 4x10x10 "
          "binary images, the MinAtar paper's conv DQN; errors on every pixel",
)
register_domain(DOMAIN)
