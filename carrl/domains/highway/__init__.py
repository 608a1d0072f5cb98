"""The highway-driving domain (ours, beyond the paper), registered for the sweeps.

Imported by ``carrl.domains.get_domain("highway")`` on first use (it imports highway-env).
Episode ``(s, e)`` is ``HighwayBatch``'s episode of reset seed ``episode_seed(s, e)``; the
perturbation model is ``SENSED_POSITIONS`` (errors in metres on the other cars' ``x, y``, a
``(longitudinal, lateral)`` pair per car, so ``SweepConfig(eps_scale=...)`` gives per-component
eps); the per-episode metric is the ego car's mean ``speed`` (m/s). Ended rows are sent IDLE.

Option ``duration``: the episode's time limit in decisions (1 per second; the baseline's 30 s by
default). Shorter episodes are for tests; the trained model and its results use the default.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from carrl.domains import Domain, register_domain, with_defaults
from carrl.domains.highway.batched import HighwayBatch
from carrl.domains.highway.env import ENV_ID, IDLE, N_ACTIONS, OBS_NAMES, SENSED_POSITIONS
from carrl.domains.single_env import single_env_vec

__all__ = ["DEFAULT_DURATION", "DOMAIN", "OPPONENT"]

DEFAULT_DURATION = 30
"""``highway-fast-v0``'s episode length in decisions (its ``duration`` of 30 s at 1 Hz)."""
OPPONENT = "idm"
"""What drives the other cars (highway-env's IDM + MOBIL vehicles), the sweeps' ``opponent``."""


def _check_options(given: Mapping[str, Any]) -> dict[str, Any]:
    opts = with_defaults("highway", given, {"duration": DEFAULT_DURATION})
    duration = opts["duration"]
    if isinstance(duration, bool) or not isinstance(duration, int | np.integer) or duration < 1:
        raise ValueError(f"duration must be a positive integer (decisions), got {duration!r}")
    opts["duration"] = int(duration)
    return opts


def _make_batch(seeds: np.ndarray, episodes: np.ndarray,
                opts: Mapping[str, Any]) -> tuple[HighwayBatch, dict[str, Any]]:
    """Episode ``(s, e)`` of every row; nothing is blocked, the other cars are IDM-driven."""
    config = {} if opts["duration"] == DEFAULT_DURATION else {"duration": opts["duration"]}
    keys = [(int(s), int(e)) for s, e in zip(seeds, episodes, strict=True)]
    return HighwayBatch(keys, config=config), {
        "opponent": [OPPONENT] * len(keys),
        "blocked": np.zeros(len(keys), dtype=bool),
    }


def _train_env(env_kwargs: Mapping[str, Any], n_envs: int, seed: int,
               single_env: bool) -> VecEnv:
    """``carrl/Highway-v0`` in SB3's ``DummyVecEnv`` (highway-env steps one env at a time)."""
    return single_env_vec(ENV_ID, env_kwargs, seed)


def _selection_batch(seed: int, episodes: int, env_kwargs: Mapping[str, Any]) -> HighwayBatch:
    """The domain's default episodes ``(seed, e)``, as trained."""
    batch, _ = _make_batch(np.full(episodes, seed), np.arange(episodes), _check_options({}))
    return batch


DOMAIN = Domain(
    name="highway",
    env_id=ENV_ID,
    obs_names=OBS_NAMES,
    n_actions=N_ACTIONS,
    sensors={SENSED_POSITIONS.name: SENSED_POSITIONS},
    make_batch=_make_batch,
    check_options=_check_options,
    metrics=("speed",),
    make_train_env=_train_env,
    selection_batch=_selection_batch,
    # highway-env's own objective (per-step speed and lane reward in [0, 1]; a crash ends the
    # episode, forfeiting the rest); it favours speed over safety (see the highway config)
    selection_score=lambda result: float(result.reward.mean()),
    default_action=IDLE,
    # highway-env's step: kinematic bicycle updates of every car (~10 float64 operations each),
    # IDM and lane-change rules (~10), then the reward, a weighted sum of ~5 terms of the ego
    # car's speed and lane mapped to [0, 1]: about 30 roundings per step, accumulated over the
    # episode's steps (a first-order count; the dynamics are stable, errors do not grow).
    roundings_per_step=30,
    notes="ours, beyond the paper: highway-env's highway-fast-v0 with a fixed Kinematics "
          "observation; sensor errors in metres on the other cars' x (longitudinal), y (lateral)",
)
register_domain(DOMAIN)
