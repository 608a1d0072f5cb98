"""CARRL: certified adversarial robustness for deep reinforcement learning.

Importing the package registers the gymnasium environment ids under ``carrl/``.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

if "carrl/CollisionAvoidance-v0" not in registry:
    register(
        id="carrl/CollisionAvoidance-v0",
        entry_point="carrl.envs.collision_avoidance:CollisionAvoidanceEnv",
    )

if "carrl/Highway-v0" not in registry:  # highway-env is imported only when the env is made
    register(id="carrl/Highway-v0", entry_point="carrl.envs.highway:HighwayDriving")
