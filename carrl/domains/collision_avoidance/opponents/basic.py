"""The built-in opponents of the paper: static, non-cooperative, and ORCA (pyrvo's RVO2).

Each is an ``Opponent`` (``carrl.domains.collision_avoidance.opponents.base``) registered under its
name on import. The fourth, GA3C-CADRL, lives in ``ga3c_cadrl`` with its weights. The rules follow
the reference environment (see the book's page on the environment).
"""

from __future__ import annotations

import math

import numpy as np
import pyrvo

from carrl.domains.collision_avoidance.dynamics import DT, State, ego_frame, wrap
from carrl.domains.collision_avoidance.opponents.base import Opponent, register_opponent

__all__ = ["ORCA", "ORCA_TIME_HORIZON", "NonCooperative", "Static", "displacement_command"]

ORCA_TIME_HORIZON = 1.0
"""ORCA's time horizon (s) by default: the setting the paper's network was trained against in the
reference environment (whose own default, 5 s, is one keyword away)."""


class Static(Opponent):
    """Never moves; counts as done from the start and can still be hit."""

    name = "static"
    moves = False

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Zero speed and turn (never called: ``moves`` is False).

        :param state: the batch's true state.
        :param idx: the episodes to command.
        """
        return np.zeros(len(idx)), np.zeros(len(idx))


class NonCooperative(Opponent):
    """Heads straight at its goal at its preferred speed, ignoring the RL agent.

    Command ``[pref_speed, -heading_ego_frame]`` (points exactly at its goal).
    """

    name = "noncoop"

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(pref_speed, -heading_ego_frame)`` of agent 1 in episodes ``idx``.

        :param state: the batch's true state.
        :param idx: the episodes to command.
        """
        _, _, _, heading_ego = ego_frame(
            state.pos[idx, 1], state.goal[idx, 1], state.heading[idx, 1]
        )
        return state.pref_speed[idx, 1].copy(), -heading_ego


class ORCA(Opponent):
    """ORCA via pyrvo's RVO2: one simulator step per env step with both agents in it.

    Both agents get radius ``1.05 r`` and max speed = preferred speed, the RL agent its true
    position and velocity; preferred velocities point at the goals at the preferred speed. The
    command is derived from the simulator's new position of agent 1: heading of the displacement,
    speed ``|displacement| / dt``; a heading change beyond pi/6 becomes a turn of +-pi/6 in place
    (speed 0). One shared 2-agent simulator serves every episode: all its inputs are set before
    each step, so nothing carries over between episodes.

    :param time_horizon: ORCA's time horizon (s) for agents and obstacles, > 0.
    """

    name = "orca"
    max_turn = np.pi / 6
    radius_factor = 1.05

    def __init__(self, time_horizon: float = ORCA_TIME_HORIZON) -> None:
        if not math.isfinite(time_horizon) or time_horizon <= 0:
            raise ValueError(f"ORCA time_horizon must be a positive number, got {time_horizon}")
        self.time_horizon = float(time_horizon)
        self._sim = pyrvo.RVOSimulator(
            DT, math.inf, 2, self.time_horizon, self.time_horizon, 0.0, 0.0
        )
        self._sim.add_agent((0.0, 0.0))
        self._sim.add_agent((0.0, 0.0))

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One RVO2 step per episode ``idx``; the command that reaches its new position (class
            docstring).

        :param state: the batch's true state.
        :param idx: the episodes to command.
        """
        new_pos = np.empty((len(idx), 2))
        sim = self._sim
        # plain Python floats per episode: far cheaper than numpy scalars in this loop
        pos, vel = state.pos[idx].tolist(), state.vel[idx].tolist()
        to_goal = (state.goal[idx] - state.pos[idx]).tolist()
        speed = state.pref_speed[idx].tolist()
        radius = (self.radius_factor * state.radius[idx]).tolist()
        for k in range(len(idx)):
            for a in (0, 1):
                gx, gy = to_goal[k][a]
                norm = math.hypot(gx, gy)
                scale = speed[k][a] / norm if norm > 0 else 0.0
                sim.set_agent_max_speed(a, speed[k][a])
                sim.set_agent_radius(a, radius[k][a])
                sim.set_agent_position(a, pos[k][a])
                sim.set_agent_velocity(a, vel[k][a])
                sim.set_agent_pref_velocity(a, (gx * scale, gy * scale))
            sim.do_step()
            p = sim.get_agent_position(1)
            new_pos[k] = (p.x, p.y)
        return displacement_command(new_pos, state.pos[idx, 1], state.heading[idx, 1],
                                    self.max_turn)


def displacement_command(new_pos: np.ndarray, pos: np.ndarray, heading: np.ndarray,
                         max_turn: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference's RVO agents' command to reach RVO2's new position: ``(speed, dheading)``.

    Heading of the displacement, speed ``|displacement| / dt``; a heading change beyond
    ``max_turn`` becomes a turn of ``+-max_turn`` in place (speed 0). A zero displacement has
    heading 0 (``arctan2(0, 0)``), as in the reference.

    :param new_pos: (k, 2) the position after the RVO2 step.
    :param pos: (k, 2) the position before it.
    :param heading: (k,) the current heading.
    :param max_turn: the largest heading change taken while moving (rad).
    """
    disp = new_pos - pos
    dheading = wrap(np.arctan2(disp[:, 1], disp[:, 0]) - heading)
    speed = np.hypot(disp[:, 0], disp[:, 1]) / DT
    too_sharp = np.abs(dheading) > max_turn
    dheading = np.where(too_sharp, np.sign(dheading) * max_turn, dheading)
    return np.where(too_sharp, 0.0, speed), dheading



for _cls in (Static, NonCooperative, ORCA):
    register_opponent(_cls.name, _cls)
