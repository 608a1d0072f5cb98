"""The other agent's policies: the interface and registry (``base``), the paper's static,
non-cooperative and ORCA agents (``basic``), GA3C-CADRL (``ga3c``) and the reference
environment's anti-collaborative ORCA agent (``adversarial``, ours: an extension beyond the paper,
on ``rvo2_numpy``), each registered by name when this package is imported. The extension point
is ``base``'s docstring."""

from . import adversarial, basic, ga3c  # noqa: F401  (register the built-in opponents)
from .base import (
    MIXED_CYCLE,
    OPPONENT_CLASSES,
    OPPONENTS,
    Opponent,
    check_opponent,
    make_opponent,
    opponents_for_cases,
    register_opponent,
)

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
