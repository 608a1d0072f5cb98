"""The pedestrian collision-avoidance domain of the paper, and CartPole (see the book's
environment page for the reference environment's rules).

- ``CollisionAvoidanceEnv``: the gymnasium env (``carrl/CollisionAvoidance-v0``).
- ``BatchedCollisionAvoidance``: N fixed episodes at once (evaluation);
  ``CollisionAvoidanceVecEnv``: an SB3 ``VecEnv`` with auto-reset (training).
- ``paper_cases(seed, n)``: the paper's own test cases; ``test_cases(n, seed)``: our generator.
- opponents ("static", "noncoop", "orca", "ga3c", "mixed"; extension point in ``opponents.py``).
- ``SENSED_POSITION``: what the sensor gets wrong (the other agent's position; the gap follows).
- ``CartPoleBatch`` (``carrl.envs.cartpole``): the paper's CartPole, N episodes at once.
"""

from . import ga3c_cadrl, opponent_policies  # noqa: F401  (register "static" ... "ga3c")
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
)
from .opponents import (
    MIXED_CYCLE,
    OPPONENTS,
    Opponent,
    check_opponent,
    make_opponent,
    opponents_for_cases,
    register_opponent,
)
from .paper_test_cases import blocked_goal, paper_cases
from .sensing import INDEPENDENT_GAP, POSITION_ONLY, SENSED_POSITION, SENSORS
from .test_cases import draw_case, test_cases

__all__ = [
    "ACTIONS",
    "BatchedCollisionAvoidance",
    "CollisionAvoidanceEnv",
    "CollisionAvoidanceVecEnv",
    "DT",
    "GOAL_TOLERANCE",
    "INDEPENDENT_GAP",
    "MIXED_CYCLE",
    "OBS_NAMES",
    "OPPONENTS",
    "OTHER_POSITION",
    "POSITION_ONLY",
    "RL_SPEED",
    "SENSED_POSITION",
    "SENSORS",
    "Opponent",
    "Trajectory",
    "blocked_goal",
    "check_opponent",
    "draw_case",
    "make_opponent",
    "observation_space",
    "observed_position",
    "opponents_for_cases",
    "paper_cases",
    "register_opponent",
    "test_cases",
]
