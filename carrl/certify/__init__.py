"""The method: certified bounds on every Q-value over an input set (paper Sec. 3 and 4).

Every technique has one shape, ``bounds = technique(net, ball)`` with ``ball = Ball(center, eps,
p)``: ``ibp``, ``fast_lin`` (the paper's) and ``crown`` return ``QBounds(lower, upper, margin)``
with ``lower <= Q(s, a) <= upper`` for every ``s`` in the ball and every action ``a``, the
rounding margin included; ``exact_q_bounds`` (a MILP) gives the true extremes for small networks.
``q_bounds(net, obs, eps, p, method)`` builds the ball and dispatches by name (``TECHNIQUES``,
``techniques``).

Networks: ``Linear``/``ReLU`` stacks, conv nets (``Conv2d`` lowered once to its dense matrix, so
every technique and the MILP run unchanged; the ball is over the flat NCHW observation) and SB3
DQNs as their ``q_net`` computes them, preprocessing included.

Modules: ``ball`` (the input set and its concretisation), ``network`` (networks converted and
snapshotted once), ``lowering`` (conv layers as dense matrices, the layer rules), ``sb3`` (SB3's
``QNetwork`` as one ``Sequential``), ``kernel`` (what every technique shares, rounding
included), ``linear`` (Fast-Lin and CROWN, one back-substitution over a ``Relaxation``), ``fused``
(the same for networks with two hidden layers, compiled by numba: one pass per ball), ``ibp``,
``exact``, ``margins`` (bounds of Q-value differences, the specification folded into the last
layer: the joint solution certificate), ``rounding`` (the floating-point facts every margin and
tolerance derives from).
"""

from __future__ import annotations

from carrl.certify.ball import Ball, check_p
from carrl.certify.exact import exact_q_bounds
from carrl.certify.ibp import ibp
from carrl.certify.kernel import QBounds, rounding_margin
from carrl.certify.linear import CROWN, FAST_LIN, Relaxation, crown, fast_lin
from carrl.certify.network import PreparedNet, prepare, q_network
from carrl.certify.techniques import METHODS, TECHNIQUES, check_method, q_bounds

__all__ = [
    "CROWN",
    "FAST_LIN",
    "METHODS",
    "TECHNIQUES",
    "Ball",
    "PreparedNet",
    "QBounds",
    "Relaxation",
    "check_method",
    "check_p",
    "crown",
    "exact_q_bounds",
    "fast_lin",
    "ibp",
    "prepare",
    "q_bounds",
    "q_network",
    "rounding_margin",
]
