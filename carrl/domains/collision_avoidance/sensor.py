"""What the RL agent's sensor gets wrong in the collision-avoidance domain: the other agent's
position, and everything the observation derives from it.

``SENSED_POSITION`` is the perturbation model of every sweep, notebook, benchmark, model card and
recording: an error ``delta = (d_par, d_orth)`` (metres, ego frame) moves the other agent's sensed
position ``p = (p_par, p_orth)`` (observation entries 4 and 5), and the surface gap
``dist_to_other`` (entry 10, ``|p| - combined_radius``) is recomputed from the moved position.
Velocities, radii and the agent's own state are unaffected.

Why CARRL's ball covers it: the gap moves by ``| |p + delta| - |p| | <= |delta|_2`` (triangle
inequality). For an L_inf sensor error ``|delta_i| <= eps_i`` that is at most
``sqrt(eps_par^2 + eps_orth^2)`` (``sqrt(2) eps`` for a scalar ``eps``), so the true observation
lies in the L_inf box of radii ``(eps_par, eps_orth, sqrt(eps_par^2 + eps_orth^2))`` on entries
(4, 5, 10) around what the agent observes. For p = 2 and p = 1 the radii are ``sqrt(2)`` and
``2`` times the L_inf ones on the position and ``sqrt(2) max(eps)`` and ``2 max(eps)`` on the gap
(``SensedPosition.radius`` derives each; the tests check containment by sampling and attacking).

``PAPER_LITERAL`` is the paper's words taken literally ("eps is here non-zero for position and
zero for other inputs"): the same perturbation as ``SENSED_POSITION``, but CARRL's ball is eps on
``p_par, p_orth`` and zero on the gap. Its ball misses true states whose gap differs from the
observed one (by up to ``sqrt(2) eps``), so its bounds certify nothing there; the Fig. 3 and
Fig. 4 pages run it beside ours as the paper-literal column.

Two other models stay available, by name, for the comparison on the Fig. 3 page only:
``POSITION_ONLY`` moves ``p_par, p_orth`` and leaves the gap true (an observation no sensor could
produce: the gap then tells the network the true distance), and ``INDEPENDENT_GAP`` moves all
three entries by independent errors.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from carrl.threats.sensor import DirectSensor, Sensor, as_delta

from .dynamics import OBS_NAMES, OTHER_POSITION

__all__ = ["INDEPENDENT_GAP", "PAPER_LITERAL", "POSITION_ONLY", "SENSED_POSITION", "SENSORS",
           "PaperLiteral", "SensedPosition"]

_GAP = OBS_NAMES.index("dist_to_other")
_PAR, _ORTH = OTHER_POSITION


class SensedPosition(Sensor):
    """The other agent's position as sensed: ``p_par, p_orth`` move, the gap follows them.

    ``observe`` returns the true observation with ``p + delta`` in entries 4, 5 and the gap
    ``gap + |p + delta| - |p|`` in entry 10: exactly ``|p + delta| - combined_radius`` up to the
    float32 rounding of the true observation, and exactly the true observation at ``delta = 0``.
    """

    name = "sensed-position"
    n_obs = len(OBS_NAMES)
    moved = OTHER_POSITION
    scale = np.ones(2)

    def observe(self, obs: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """``obs`` with ``p + delta`` in entries 4, 5 and the gap moved with them (class docstring).

        :param obs: ``(B, 11)`` true observations.
        :param delta: a scalar or ``(B, 2)`` position errors (m).
        """
        d = as_delta(delta, obs.shape[0], 2, obs)
        p = obs[:, _PAR:_ORTH + 1]
        moved = p + d
        shift = torch.linalg.vector_norm(moved, dim=1) - torch.linalg.vector_norm(p, dim=1)
        return torch.cat([obs[:, :_PAR], moved, obs[:, _ORTH + 1:_GAP],
                          (obs[:, _GAP] + shift)[:, None], obs[:, _GAP + 1:]], dim=1)

    def checked_radius(self, obs: np.ndarray, errors: np.ndarray, p: float) -> np.ndarray:
        """Radii of entries 4, 5 and 10 for ``p`` (derived in the module docstring), 0 elsewhere.

        :param obs: ``(B, 11)`` observations (only their number is used).
        :param errors: ``(1 or B, 2)`` error radii (m) from ``errors``.
        :param p: the error's norm: 1, 2 or inf.
        """
        out = np.zeros((len(obs), self.n_obs))
        if p == math.inf:
            out[:, _PAR:_ORTH + 1] = errors
            out[:, _GAP] = np.hypot(errors[:, 0], errors[:, 1])
        else:
            factor = math.sqrt(2.0) if p == 2.0 else 2.0
            out[:, _PAR:_ORTH + 1] = factor * errors
            out[:, _GAP] = factor * errors.max(axis=1)
        return out


class PaperLiteral(SensedPosition):
    """``SensedPosition``'s perturbation with the paper's literal ball: nothing on the gap.

    ``observe`` is ``SensedPosition``'s (the gap follows the sensed position); the ball is eps on
    ``p_par, p_orth`` only (module docstring: it does not contain every true state).
    """

    name = "paper-literal"

    def checked_radius(self, obs: np.ndarray, errors: np.ndarray, p: float) -> np.ndarray:
        """``SensedPosition``'s radii on entries 4 and 5, zero on the gap and elsewhere.

        :param obs: ``(B, 11)`` observations (only their number is used).
        :param errors: ``(1 or B, 2)`` error radii (m) from ``errors``.
        :param p: the error's norm: 1, 2 or inf.
        """
        out = super().checked_radius(obs, errors, p)
        out[:, _GAP] = 0.0
        return out


SENSED_POSITION = SensedPosition()
"""The perturbation model of the collision-avoidance domain (module docstring)."""
POSITION_ONLY = DirectSensor("position-only", len(OBS_NAMES), OTHER_POSITION)
"""Comparison only: ``p_par, p_orth`` move, the gap stays true (not a physical sensor)."""
INDEPENDENT_GAP = DirectSensor("independent-gap", len(OBS_NAMES), (*OTHER_POSITION, _GAP))
"""Comparison only: ``p_par, p_orth`` and the gap move by independent errors."""
PAPER_LITERAL = PaperLiteral()
"""The paper-literal column: ``SENSED_POSITION``'s perturbation, a ball with nothing on the gap."""
SENSORS = {s.name: s for s in (SENSED_POSITION, PAPER_LITERAL, POSITION_ONLY, INDEPENDENT_GAP)}
"""The collision-avoidance sensor models by name (the default first)."""
