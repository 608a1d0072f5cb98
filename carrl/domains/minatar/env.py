"""MinAtar games as gymnasium environments with channels-first float32 image observations.

MinAtar (Young & Tian 2019) is GPL-3.0 and an optional extra of carrl (``pip install
carrl[minatar]``): this module is the only one of the package that imports it, and it raises an
``ImportError`` saying so when it is absent.

Why not MinAtar's own gymnasium envs (``minatar.gym``)? In minatar 1.0.15 (the PyPI release)
they are not registered on import (``minatar.gym.register_envs()`` must be called; gymnasium 1.x
ignores the package's entry point), their ``reset`` never calls ``super().reset(seed=...)``, so
gymnasium's ``check_env`` fails on them, and their observations are ``(10, 10, C)`` ``bool``,
channels-last, which ``nn.Conv2d`` does not take as is. Here the observation is the game state
permuted to ``(C, 10, 10)`` and cast to float32 in {0, 1}: exactly the tensor the MinAtar paper's
DQN feeds its network (its ``get_state``), so an L_inf ball in this space is a ball in the
network's input units, and SB3 applies no ``/255`` (the Box is float32, not a uint8 image).

Everything else is MinAtar's ``Environment``: sticky actions with probability 0.1 and difficulty
ramping (the paper's defaults), the full 6-action set (the paper's results use it; ``minimal=True``
gives the game's minimal set), no time limit unless ``max_episode_steps`` is given. One numpy
``RandomState`` drives the game and the sticky-action coin; ``reset(seed=s)`` reseeds it, and
every reset starts from the no-op as the last action (MinAtar keeps the previous episode's).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

try:
    from minatar import Environment
except ImportError as error:  # the optional, GPL-3.0 extra
    raise ImportError(
        "the MinAtar domain needs the optional extra MinAtar (GPL-3.0): pip install "
        "carrl[minatar] (or pip install minatar==1.0.15)") from error

__all__ = ["GAMES", "MINATAR_VERSION", "MinAtarEnv", "picture"]

MINATAR_VERSION = "1.0.15"
"""The MinAtar release this domain is written and tested against (environment.lock pins it)."""
GAMES = ("asterix", "breakout", "freeway", "seaquest", "space_invaders")

# One colour per channel for rgb_array rendering (background black).
_PALETTE = np.array(
    [[0, 0, 0], [230, 159, 0], [86, 180, 233], [0, 158, 115], [240, 228, 66], [0, 114, 178],
     [213, 94, 0], [204, 121, 167], [255, 255, 255], [128, 128, 128], [170, 68, 0]],
    dtype=np.uint8,
)


class MinAtarEnv(gym.Env[np.ndarray, np.int64]):
    """One MinAtar game; observations ``(C, 10, 10)`` float32 in {0, 1}.

    :param game: one of ``GAMES``.
    :param sticky_action_prob: probability of repeating the previous action (MinAtar's 0.1).
    :param difficulty_ramping: MinAtar's difficulty ramping (on in the paper).
    :param minimal: use the game's minimal action set instead of all 6 actions.
    :param max_episode_steps: truncate episodes after this many steps (``None``: never).
    :param render_mode: ``None`` or ``"rgb_array"`` (a ``(10, 10, 3)`` uint8 picture).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        game: str = "breakout",
        sticky_action_prob: float = 0.1,
        difficulty_ramping: bool = True,
        minimal: bool = False,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if game not in GAMES:
            raise ValueError(f"unknown MinAtar game {game!r}; expected one of {GAMES}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not 0.0 <= float(sticky_action_prob) <= 1.0:
            raise ValueError(f"sticky_action_prob must be in [0, 1], got {sticky_action_prob}")
        if max_episode_steps is not None and (isinstance(max_episode_steps, bool) or not
                                              isinstance(max_episode_steps, int) or
                                              max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive int or None, got "
                             f"{max_episode_steps!r}")
        self.game_name = game
        self.game = Environment(game, sticky_action_prob=sticky_action_prob,
                                difficulty_ramping=difficulty_ramping)
        self.action_set = (list(self.game.minimal_action_set()) if minimal
                           else list(range(self.game.num_actions())))
        h, w, c = self.game.state_shape()
        self.observation_space = spaces.Box(0.0, 1.0, shape=(c, h, w), dtype=np.float32)
        self.action_space = spaces.Discrete(len(self.action_set))
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self._steps = 0

    def _obs(self) -> np.ndarray:
        return np.ascontiguousarray(self.game.state().transpose(2, 0, 1), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; a ``seed`` reseeds MinAtar's RandomState (game and sticky actions).

        :param seed: seed for this and later episodes (``None``: continue the current stream).
        :param options: unused.
        """
        super().reset(seed=seed)
        if seed is not None:
            self.game.seed(int(seed))
        # MinAtar's reset keeps the previous episode's last action, which a sticky action can
        # repeat at the first frame; a fresh Environment starts from action 0, so every episode
        # does here: an episode is a function of its seed alone.
        self.game.last_action = 0
        self.game.reset()
        self._steps = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Play one frame.

        :param action: an index into ``action_set``.
        """
        reward, terminated = self.game.act(self.action_set[int(action)])
        self._steps += 1
        truncated = (self.max_episode_steps is not None and not terminated
                     and self._steps >= self.max_episode_steps)
        return self._obs(), float(reward), bool(terminated), bool(truncated), {}

    def render(self) -> np.ndarray | None:
        """The state as a ``(10, 10, 3)`` picture (channel ``k`` in colour ``k + 1``)."""
        if self.render_mode != "rgb_array":
            return None
        return picture(self._obs())


def picture(image: np.ndarray) -> np.ndarray:
    """A ``(C, H, W)`` occupancy image as an ``(H, W, 3)`` uint8 picture, channel ``k`` in colour
    ``k + 1`` (the highest occupied channel wins), black where nothing is.

    :param image: ``(C, H, W)`` values in {0, 1} (anything above 0.5 counts as occupied).
    """
    occupied = np.asarray(image) > 0.5
    index = np.amax(occupied * np.arange(1, occupied.shape[0] + 1)[:, None, None], axis=0)
    return _PALETTE[index % len(_PALETTE)]
