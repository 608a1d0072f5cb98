"""Policies of the other agent: static, noncoop, orca (pyrvo's RVO2), and the "mixed" cycle.

One small interface: an ``Opponent`` maps the batched true state to the other agent's commands
``(speed, dheading)`` for a set of episodes. The environments own the dynamics; an opponent only
decides. A registry maps names to classes.

Extension point (how a learned opponent such as GA3C-CADRL plugs in)::

    from carrl.envs.opponents import Opponent, register_opponent

    class GA3COpponent(Opponent):
        name = "ga3c"
        def commands(self, state, idx):
            obs = carrl.envs.dynamics.observe(state, ego=1)[idx]   # what agent 1 sees
            ...                                                   # network -> action
            return speed, dheading                                # arrays (len(idx),)

    register_opponent("ga3c", GA3COpponent)

and append ``"ga3c"`` to ``MIXED_CYCLE`` if it should take part in the "mixed" evaluation cycle.
``register_opponent`` also appends the name to ``OPPONENTS`` (a list, updated in place), so every
env accepts it at once. Options for an opponent's constructor travel through the envs'
``opponent_options={"ga3c": {...}}`` keyword.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from .dynamics import DT, State, ego_frame, wrap

__all__ = [
    "MIXED_CYCLE",
    "OPPONENTS",
    "OPPONENT_CLASSES",
    "NonCooperative",
    "ORCA",
    "Opponent",
    "Static",
    "check_opponent",
    "make_opponent",
    "opponents_for_cases",
    "register_opponent",
]


class Opponent:
    """Decides the other agent's (agent 1's) commands from the true state.

    ``moves = False`` marks an opponent that never moves (its agent starts stopped and
    ``commands`` is never called). ``commands`` is called once per env step with the indices of
    the episodes that use this opponent, are still running and whose agent 1 has not stopped; it
    sees the pre-move state and returns ``(speed, dheading)``, float arrays of ``len(idx)``.
    """

    name: str = ""
    moves: bool = True

    def reset(self, state: State, idx: np.ndarray) -> None:
        """Hook called when episodes ``idx`` start (for opponents that keep memory)."""

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class Static(Opponent):
    """Never moves; counts as done from the start and can still be hit."""

    name = "static"
    moves = False

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(len(idx)), np.zeros(len(idx))


class NonCooperative(Opponent):
    """Heads straight at its goal at its preferred speed, ignoring the RL agent.

    Command ``[pref_speed, -heading_ego_frame]`` (points exactly at its goal).
    """

    name = "noncoop"

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    """

    name = "orca"
    max_turn = np.pi / 6
    radius_factor = 1.05

    def __init__(self, time_horizon: float = 5.0) -> None:
        import pyrvo  # imported here so the other opponents work without it

        if not math.isfinite(time_horizon) or time_horizon <= 0:
            raise ValueError(f"ORCA time_horizon must be a positive number, got {time_horizon}")
        self.time_horizon = float(time_horizon)
        self._sim = pyrvo.RVOSimulator(
            DT, math.inf, 2, self.time_horizon, self.time_horizon, 0.0, 0.0
        )
        self._sim.add_agent((0.0, 0.0))
        self._sim.add_agent((0.0, 0.0))

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        disp = new_pos - state.pos[idx, 1]
        dheading = wrap(np.arctan2(disp[:, 1], disp[:, 0]) - state.heading[idx, 1])
        speed = np.hypot(disp[:, 0], disp[:, 1]) / DT
        too_sharp = np.abs(dheading) > self.max_turn
        dheading = np.where(too_sharp, np.sign(dheading) * self.max_turn, dheading)
        speed = np.where(too_sharp, 0.0, speed)
        return speed, dheading


OPPONENT_CLASSES: dict[str, type[Opponent]] = {}
OPPONENTS: list[str] = ["mixed"]
"""Valid opponent names (the registered ones plus "mixed"); updated by ``register_opponent``."""
MIXED_CYCLE: tuple[str, ...] = ("static", "noncoop", "orca", "ga3c")
"""Under "mixed", case ``i`` faces ``MIXED_CYCLE[i % len(MIXED_CYCLE)]`` (as the paper's eval)."""


def register_opponent(name: str, cls: type[Opponent]) -> None:
    """Make ``cls`` available under ``name`` in every environment."""
    if not isinstance(name, str) or not name or name == "mixed":
        raise ValueError(f"invalid opponent name {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Opponent)):
        raise TypeError(f"opponent class must subclass Opponent, got {cls!r}")
    OPPONENT_CLASSES[name] = cls
    if name not in OPPONENTS:
        OPPONENTS.insert(len(OPPONENTS) - 1, name)  # keep "mixed" last


for _cls in (Static, NonCooperative, ORCA):
    register_opponent(_cls.name, _cls)

from . import ga3c_cadrl  # noqa: E402, F401  (registers "ga3c": GA3C-CADRL, weights in data/)


def check_opponent(name: Any, allow_mixed: bool = True) -> str:
    """Return ``name`` if it is a valid opponent, else a ``ValueError`` listing the valid ones."""
    valid = OPPONENTS if allow_mixed else [n for n in OPPONENTS if n != "mixed"]
    if not isinstance(name, str) or name not in valid:
        raise ValueError(f"unknown opponent {name!r}; valid opponents: {', '.join(valid)}")
    return name


def opponents_for_cases(opponent: str | Sequence[str], case_indices: Iterable[int]) -> list[str]:
    """Resolve ``opponent`` (a name, "mixed", or one name per case) to one concrete name per case.

    Under "mixed", case index ``i`` gets ``MIXED_CYCLE[i % len(MIXED_CYCLE)]``.
    """
    indices = [int(i) for i in case_indices]
    if isinstance(opponent, str):
        names = [opponent] * len(indices)
    else:
        names = list(opponent)
        if len(names) != len(indices):
            raise ValueError(f"expected {len(indices)} opponent names, got {len(names)}")
    out = []
    for name, i in zip(names, indices, strict=True):
        check_opponent(name)
        out.append(MIXED_CYCLE[i % len(MIXED_CYCLE)] if name == "mixed" else name)
    return out


def make_opponent(name: str, **options: Any) -> Opponent:
    """Instantiate the opponent registered under ``name`` (not "mixed") with ``options``."""
    check_opponent(name, allow_mixed=False)
    return OPPONENT_CLASSES[name](**options)
