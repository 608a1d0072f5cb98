"""The pedestrian collision-avoidance domain of the paper (REFERENCE.md section 2).

- ``CollisionAvoidanceEnv``: the gymnasium env (``carrl/CollisionAvoidance-v0``).
- ``BatchedCollisionAvoidance``: N fixed episodes at once (evaluation sweeps).
- ``CollisionAvoidanceVecEnv``: an SB3 ``VecEnv`` with auto-reset (training).
- ``test_cases(n, seed)``: the reproducible case generator.
- opponents ("static", "noncoop", "orca", "mixed"; extension point in ``opponents.py``).
"""

from .batched import (
    BatchedCollisionAvoidance,
    CollisionAvoidanceVecEnv,
    Trajectory,
    observation_space,
    observed_position,
)
from .collision_avoidance import CollisionAvoidanceEnv
from .dynamics import (
    ACTIONS,
    DT,
    GOAL_TOLERANCE,
    OBS_NAMES,
    OTHER_POSITION,
    RL_SPEED,
    SENSED_POSITION,
)
from .opponents import (
    MIXED_CYCLE,
    OPPONENTS,
    Opponent,
    check_opponent,
    make_opponent,
    register_opponent,
)
from .test_cases import draw_case, test_cases

__all__ = [
    "ACTIONS",
    "BatchedCollisionAvoidance",
    "CollisionAvoidanceEnv",
    "CollisionAvoidanceVecEnv",
    "DT",
    "GOAL_TOLERANCE",
    "MIXED_CYCLE",
    "OBS_NAMES",
    "OPPONENTS",
    "OTHER_POSITION",
    "SENSED_POSITION",
    "Opponent",
    "RL_SPEED",
    "Trajectory",
    "check_opponent",
    "draw_case",
    "make_opponent",
    "observation_space",
    "observed_position",
    "register_opponent",
    "test_cases",
]
