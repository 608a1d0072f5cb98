"""Defences that are not CARRL, for comparison: what they show the DQN instead of the observation.

The paper's Fig. 1 says CARRL "is different from simply inflating the obstacle radius, since the
action values contain information about environment dynamics". ``inflate_radius`` is that simple
defence: the other agent drawn larger by the most its sensed position can be off, so the larger
disc around the sensed position contains the other agent wherever it truly is in the error box.
``carrl.policy.TransformedDQN`` acts on it; the sweeps run it as ``SweepConfig(defense=...)``.
"""

from __future__ import annotations

import math

import numpy as np

from .dynamics import OBS_NAMES

__all__ = ["BASELINES", "inflate_radius"]

_OTHER_RADIUS = OBS_NAMES.index("other_radius")
_COMBINED = OBS_NAMES.index("combined_radius")
_GAP = OBS_NAMES.index("dist_to_other")


def inflate_radius(obs: np.ndarray, errors: np.ndarray, p: float) -> np.ndarray:
    """``obs`` with the other agent's radius grown by ``||errors||_2``, and the gap recomputed.

    An L_inf position error with radii ``(e_par, e_orth)`` moves the other agent by at most
    ``sqrt(e_par^2 + e_orth^2)`` (``sqrt(2) eps`` for a scalar ``eps``: the amount CARRL's ball
    widens the gap by), so ``other_radius`` and ``combined_radius`` grow by it and the surface
    gap ``dist_to_other = |p| - combined_radius`` shrinks by it. Nothing else changes.

    :param obs: ``(B, 11)`` observations.
    :param errors: ``(1 or B, 2)`` checked position-error radii (m).
    :param p: the error's norm; only ``inf`` (the paper's box) is defined here.
    """
    if p != math.inf:
        raise ValueError(f"inflate_radius is defined for an L_inf position error (the paper's "
                         f"box), got p = {p}; use p = math.inf")
    if errors.ndim != 2 or errors.shape[1] != 2 or errors.shape[0] not in (1, len(obs)):
        raise ValueError(f"errors must have shape (1, 2) or ({len(obs)}, 2), got {errors.shape}")
    grow = np.hypot(errors[:, 0], errors[:, 1])
    out = np.array(obs, dtype=np.float64, copy=True)
    out[:, _OTHER_RADIUS] += grow
    out[:, _COMBINED] += grow
    out[:, _GAP] -= grow
    return out


BASELINES = {"inflated-radius": inflate_radius}
"""The collision-avoidance baselines by name (``Domain.baselines``)."""
