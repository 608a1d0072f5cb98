"""CARRL: certified adversarial robustness for deep reinforcement learning.

Importing the package registers the gymnasium environment ids under ``carrl/`` (``ENV_IDS``);
the environments themselves are imported only when one is made.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_IDS = {"collision-avoidance": "carrl/CollisionAvoidance-v0", "highway": "carrl/Highway-v0",
           "minatar-breakout": "carrl/MinAtar-Breakout-v0"}
"""The gymnasium ids of carrl's own environments, by domain (CartPole is gymnasium's)."""
_ENTRY_POINTS = {
    "collision-avoidance": "carrl.domains.collision_avoidance.env:CollisionAvoidanceEnv",
    "highway": "carrl.domains.highway.env:HighwayDriving",  # imports highway-env when made
}
_MINATAR = "carrl.domains.minatar.env:MinAtarEnv"  # the extra carrl[minatar]; made: imports it
MINATAR_IDS = {game: "carrl/MinAtar-" + game.title().replace("_", "") + "-v0" for game in
               ("asterix", "breakout", "freeway", "seaquest", "space_invaders")}
"""Every MinAtar game as ``carrl/MinAtar-<Game>-v0`` (full action set, sticky actions 0.1);
making one without the extra raises an ImportError naming ``pip install carrl[minatar]``."""

for _name, _env_id in ENV_IDS.items():
    if _env_id not in registry and _name in _ENTRY_POINTS:
        register(id=_env_id, entry_point=_ENTRY_POINTS[_name])
for _game, _env_id in MINATAR_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_MINATAR, kwargs={"game": _game})
