"""The other agent's policy: one small interface, a registry of names, and the "mixed" cycle.

An ``Opponent`` maps the batched true state to the other agent's commands ``(speed, dheading)``
for a set of episodes. The environments own the dynamics; an opponent only decides. The built-in
opponents (``opponent_policies``: static, noncoop, orca; ``ga3c_cadrl``: ga3c) register
themselves here when ``carrl.domains.collision_avoidance`` is imported.

Extension point (how a learned opponent such as GA3C-CADRL plugs in)::

    from carrl.domains.collision_avoidance.opponents.base import Opponent, register_opponent

    class GA3COpponent(Opponent):
        name = "ga3c"
        def commands(self, state, idx):
            obs = carrl.domains.collision_avoidance.dynamics.observe(state, ego=1)[idx]   # what
            agent 1 sees ...                                                   # network -> action
            return speed, dheading                                # arrays (len(idx),)

    register_opponent("ga3c", GA3COpponent)

``MIXED_CYCLE`` is the paper's evaluation cycle (by name, so this module imports no opponent).
``register_opponent`` also appends the name to ``OPPONENTS`` (a list, updated in place), so every
env accepts it at once. Options for an opponent's constructor travel through the envs'
``opponent_options={"ga3c": {...}}`` keyword.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from carrl.domains.collision_avoidance.dynamics import State

__all__ = [
    "MIXED_CYCLE",
    "OPPONENTS",
    "OPPONENT_CLASSES",
    "Opponent",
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

    def reset(self, state: State, idx: np.ndarray, keys: np.ndarray | None = None) -> None:
        """Hook called when episodes ``idx`` start (for opponents that keep memory or draw).

        :param state: the batch's state.
        :param idx: the episodes starting.
        :param keys: ``(len(idx), 2)`` their episode keys ``(seed, episode)``: an opponent that
            draws at random seeds its draws with them, so an episode's draws do not depend on
            its batch.
        """

    def commands(self, state: State, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The other agent's ``(speed, dheading)`` in episodes ``idx`` from the pre-move state.

        :param state: the batch's true state.
        :param idx: the episodes to command (this opponent's, running, agent 1 moving).
        """
        raise NotImplementedError


OPPONENT_CLASSES: dict[str, type[Opponent]] = {}
OPPONENTS: list[str] = ["mixed"]
"""Valid opponent names (the registered ones plus "mixed"); updated by ``register_opponent``."""
MIXED_CYCLE: tuple[str, ...] = ("static", "noncoop", "orca", "ga3c")
"""Under "mixed", case ``i`` faces ``MIXED_CYCLE[i % len(MIXED_CYCLE)]`` (as the paper's eval)."""


def register_opponent(name: str, cls: type[Opponent]) -> None:
    """Make ``cls`` available under ``name`` in every environment.

    :param name: a new or existing name (not empty, not "mixed").
    :param cls: an ``Opponent`` subclass, called with the env's ``opponent_options[name]``.
    """
    if not isinstance(name, str) or not name or name == "mixed":
        raise ValueError(f"invalid opponent name {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Opponent)):
        raise TypeError(f"opponent class must subclass Opponent, got {cls!r}")
    OPPONENT_CLASSES[name] = cls
    if name not in OPPONENTS:
        OPPONENTS.insert(len(OPPONENTS) - 1, name)  # keep "mixed" last



def check_opponent(name: Any, allow_mixed: bool = True) -> str:
    """Return ``name`` if it is a valid opponent, else a ``ValueError`` listing the valid ones.

    :param name: the name to check.
    :param allow_mixed: whether "mixed" is valid.
    """
    valid = OPPONENTS if allow_mixed else [n for n in OPPONENTS if n != "mixed"]
    if not isinstance(name, str) or name not in valid:
        raise ValueError(f"unknown opponent {name!r}; valid opponents: {', '.join(valid)}")
    return name


def opponents_for_cases(opponent: str | Sequence[str], case_indices: Iterable[int]) -> list[str]:
    """Resolve ``opponent`` (a name, "mixed", or one name per case) to one concrete name per case.

    Under "mixed", case index ``i`` gets ``MIXED_CYCLE[i % len(MIXED_CYCLE)]``.

    :param opponent: a name, "mixed", or one name (or "mixed") per case.
    :param case_indices: the cases' indices.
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
    """Instantiate the opponent registered under ``name`` (not "mixed") with ``options``.

    :param name: a registered opponent name.
    :param options: the class's constructor keywords.
    """
    check_opponent(name, allow_mixed=False)
    return OPPONENT_CLASSES[name](**options)
