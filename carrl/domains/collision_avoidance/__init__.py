"""The pedestrian collision-avoidance domain of the paper (the book's environment page has the
reference environment's rules). Importing the package registers its ``Domain``.

- ``CollisionAvoidanceEnv``: the gymnasium env (``carrl/CollisionAvoidance-v0``).
- ``BatchedCollisionAvoidance``: N fixed episodes at once (evaluation);
  ``CollisionAvoidanceVecEnv``: an SB3 ``VecEnv`` with auto-reset (training).
- ``paper_cases(seed, n)``: the paper's own test cases; ``test_cases(n, seed)``: our generator.
- opponents ("static", "noncoop", "orca", "ga3c", "mixed", and ours: "adversarial", the
  reference environment's anti-collaborative ORCA agent; extension point in ``opponents.base``).
- ``SENSED_POSITION``: what the sensor gets wrong (the other agent's position; the gap follows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from carrl import ENV_IDS
from carrl.domains import Domain, register_domain, with_defaults

from .baselines import BASELINES, inflate_radius
from .batched import (
    BatchedCollisionAvoidance,
    CollisionAvoidanceVecEnv,
    Trajectory,
    observation_space,
)
from .cases import (
    N_CASES,
    N_SEED_FILES,
    PAPER_CASES_PATH,
    blocked_goal,
    draw_case,
    paper_cases,
    test_cases,
)
from .dynamics import (
    ACTIONS,
    DT,
    GOAL_TOLERANCE,
    OBS_NAMES,
    OTHER_POSITION,
    RL_SPEED,
)
from .env import CollisionAvoidanceEnv
from .opponents import (
    MIXED_CYCLE,
    OPPONENTS,
    Opponent,
    check_opponent,
    make_opponent,
    opponents_for_cases,
    register_opponent,
)
from .opponents.adversarial import ADVERSARIAL_C
from .opponents.basic import ORCA_TIME_HORIZON
from .opponents.ga3c import WEIGHTS_PATH as GA3C_WEIGHTS
from .sensor import INDEPENDENT_GAP, PAPER_LITERAL, POSITION_ONLY, SENSED_POSITION, SENSORS

ENV_ID = ENV_IDS["collision-avoidance"]
"""The gymnasium id of the single env (registered by ``import carrl``)."""

__all__ = [
    "ACTIONS",
    "DOMAIN",
    "ENV_ID",
    "BatchedCollisionAvoidance",
    "CollisionAvoidanceEnv",
    "CollisionAvoidanceVecEnv",
    "DT",
    "GOAL_TOLERANCE",
    "BASELINES",
    "INDEPENDENT_GAP",
    "MIXED_CYCLE",
    "OBS_NAMES",
    "OPPONENTS",
    "OTHER_POSITION",
    "PAPER_LITERAL",
    "POSITION_ONLY",
    "RL_SPEED",
    "SENSED_POSITION",
    "SENSORS",
    "Opponent",
    "Trajectory",
    "blocked_goal",
    "inflate_radius",
    "check_opponent",
    "draw_case",
    "make_opponent",
    "observation_space",
    "opponents_for_cases",
    "paper_cases",
    "register_opponent",
    "test_cases",
]

CASE_SOURCES = ("paper", "generated")
_CA_DEFAULTS = {"cases": "paper", "opponent": "mixed", "time_ratio": 8.0,
                "orca_time_horizon": ORCA_TIME_HORIZON, "adversarial_c": ADVERSARIAL_C}
"""The options of a sweep's ``env``; ``adversarial_c`` is the "adversarial" opponent's
collaboration coefficient (``opponents.adversarial``), used only where that opponent plays."""


def _ca_options(given: Mapping[str, Any]) -> dict[str, Any]:
    opts = with_defaults("collision-avoidance", given, _CA_DEFAULTS)
    if opts["cases"] not in CASE_SOURCES:
        raise ValueError(f"cases must be one of {CASE_SOURCES}, got {opts['cases']!r}")
    check_opponent(opts["opponent"])
    for key in ("time_ratio", "orca_time_horizon"):
        value = opts[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not (
                math.isfinite(value) and value > 0):
            raise ValueError(f"{key} must be a positive number, got {value!r}")
        opts[key] = float(value)
    c = opts["adversarial_c"]
    if isinstance(c, bool) or not isinstance(c, int | float) or not (
            math.isfinite(c) and -1 <= c <= 1):
        raise ValueError(f"adversarial_c must be a number in [-1, 1], got {c!r}")
    opts["adversarial_c"] = float(c)
    return opts


def _ca_keys(seeds: tuple[int, ...], episodes: int, opts: Mapping[str, Any]) -> None:
    """The paper's cases are seed files 0-4 of 500 cases each; generated cases have no limit."""
    if opts["cases"] != "paper":
        return
    bad = [s for s in seeds if not 0 <= s < N_SEED_FILES]
    if bad or episodes > N_CASES:
        raise ValueError(f"the paper's cases are seeds 0-{N_SEED_FILES - 1} x {N_CASES} "
                         f"episodes, got seeds {list(seeds)} x {episodes} episodes; choose "
                         "seeds and episodes within them, or env={'cases': 'generated'}")


def _ca_batch(seeds: np.ndarray, episodes: np.ndarray,
              opts: Mapping[str, Any]) -> tuple[BatchedCollisionAvoidance, dict[str, Any]]:
    """Episode ``(s, e)``: case ``e`` of seed ``s``; its opponent cycles with ``e``; the key
    ``(s, e)`` seeds the opponent's draws."""
    names = opponents_for_cases(opts["opponent"], episodes)
    cases = np.empty((len(seeds), 2, 6))
    for s in np.unique(seeds):
        rows = np.flatnonzero(seeds == s)
        n = int(episodes[rows].max()) + 1
        if opts["cases"] == "paper":
            if not 0 <= s < N_SEED_FILES or n > N_CASES:
                raise ValueError(f"the paper's cases are seeds 0-{N_SEED_FILES - 1} x "
                                 f"{N_CASES} episodes, got seed {s}, episode {n - 1}")
            cases[rows] = paper_cases(int(s), n)[episodes[rows]]
        else:
            cases[rows] = test_cases(n, int(s), opts["opponent"])[episodes[rows]]
    env = BatchedCollisionAvoidance(
        cases, names, time_ratio=opts["time_ratio"], orca_time_horizon=opts["orca_time_horizon"],
        opponent_options={"adversarial": {"c": opts["adversarial_c"]}},
        keys=np.stack([seeds, episodes], axis=1).astype(np.int64))
    static = np.array([name == "static" for name in names])
    return env, {"opponent": names, "blocked": static & blocked_goal(cases)}


def _train_env(env_kwargs: Mapping[str, Any], n_envs: int, seed: int,
               single_env: bool) -> VecEnv:
    """The batched SB3 ``VecEnv`` of ``n_envs`` episodes, or (``single_env``) the gymnasium env
    in SB3's ``DummyVecEnv`` (the training benchmark's baseline)."""
    if not single_env:
        return CollisionAvoidanceVecEnv(n_envs, seed=seed, **env_kwargs)

    def single() -> gym.Env:
        env = gym.make(ENV_ID, **env_kwargs)
        env.reset(seed=seed)
        return env

    return DummyVecEnv([single])


def _selection_batch(seed: int, episodes: int,
                     env_kwargs: Mapping[str, Any]) -> BatchedCollisionAvoidance:
    """Generated cases of ``seed`` against the mixed cycle, the evaluation time limit and the
    training's ORCA time horizon."""
    cases = test_cases(episodes, seed=seed, opponent="mixed")
    horizon = env_kwargs.get("orca_time_horizon", ORCA_TIME_HORIZON)
    return BatchedCollisionAvoidance(cases, "mixed", orca_time_horizon=horizon)


def _selection_score(result: Any) -> float:
    """Goal rate minus collision rate: reaching goals by bumping into others scores low."""
    return float(result.reached_goal.mean() - result.collided.mean())


DOMAIN = Domain(
    name="collision-avoidance",
    env_id=ENV_ID,
    obs_names=OBS_NAMES,
    n_actions=len(ACTIONS),
    sensors=SENSORS,
    make_batch=_ca_batch,
    check_options=_ca_options,
    check_keys=_ca_keys,
    make_train_env=_train_env,
    selection_batch=_selection_batch,
    selection_score=_selection_score,
    data_files=(PAPER_CASES_PATH, GA3C_WEIGHTS),
    baselines=BASELINES,
    default_action=len(ACTIONS) // 2,
    notes=f"opponents: {', '.join(o for o in OPPONENTS if o != 'mixed')}; "
          f"mixed cycles {', '.join(MIXED_CYCLE)} by case index",
)
register_domain(DOMAIN)
