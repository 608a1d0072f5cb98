"""Bounds on differences of Q-values, ``Q(s, c) - Q(s, b)``, by one relaxation of the difference.

A verifier that bounds ``Q(c)`` and ``Q(b)`` separately over a ball and subtracts,
``min Q(c) - Q(b) >= L(c) - U(b)``, lets the two bounds pick their worst states independently.
Folding the *specification* ``C`` (one row ``e_c - e_b`` per action ``b``) into the last layer,
``W' = C W^(m)``, ``b' = C b^(m)``, as CROWN and auto_LiRPA's ``C`` matrix do, and bounding the
rows of ``W'`` by the same back-substitution bounds the difference itself (ours):

    M_L(c, b) <= min_{s in ball} Q(s, c) - Q(s, b).

**Never looser, for Fast-Lin and IBP** (the same pre-activation bounds ``l, u`` below the last
layer). Fast-Lin's two ReLU lines share the slope ``D``, so every coefficient matrix is linear in
the starting rows: the difference's ``A^(j)`` is ``A^(j)_c - A^(j)_b``. What differs is what a
bound pays for the sign of a coefficient: the lower bound of a row ``r`` subtracts ``|r-| |D l|``
at every layer and ``||eps o A^(0)_r||_q`` at the input. With ``r = c - b`` (the rows of ``c`` and
``b`` at that layer), ``(c - b)- = -(b - c)+`` and ``(b - c)+ <= b+ + (-c)+`` (the positive part is
subadditive), and the norm obeys the triangle inequality, so each term is at most the sum of
``L(c)``'s and ``U(b)``'s: ``M_L(c, b) >= L(c) - U(b)``. IBP's last layer is the same argument
with ``|W_c - W_b| <= |W_c| + |W_b|``. CROWN's lower line (slope 0 or 1) differs from its upper
one, so the difference may use another line than either side did, and the inequality can fail
(rarely; the certificate takes the smaller of the two, ``carrl.policy``).

The rows are per ball (``c`` is the ball's chosen action), so the back-substitution starts from a
batch of rows and runs the kernel's own step, ``carrl.certify.linear._substitute``, unchanged;
the layers below the last are bounded by the kernel's ``_back_substitute`` as for ``q_bounds``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from carrl.certify.ball import Ball, dual_norm_term
from carrl.certify.kernel import LayerInput, check_finite, layer_input, widen
from carrl.certify.linear import (
    RELAXATIONS,
    Relaxation,
    _back_substitute,
    _relax,
    _Rows,
    _substitute,
)
from carrl.certify.network import PreparedNet, prepare
from carrl.certify.rounding import gamma

__all__ = ["MARGIN_METHODS", "margin_lower_bounds", "margin_rounding"]

MARGIN_METHODS = ("ibp", "fast-lin", "crown")
"""The techniques whose difference bounds ``margin_lower_bounds`` computes."""


def _spec_rows(net: PreparedNet, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``C W^(m)`` ``(B, A, n_{m-1})`` and ``C b^(m)`` ``(B, A)`` with rows ``e_c - e_b``.

    The row of ``b = c`` is zero (its bound is 0, exactly).
    """
    W, b = net.W[-1], net.b[-1]
    return W[chosen][:, None, :] - W[None, :, :], b[chosen][:, None] - b[None, :]


def _linear_margins(net: PreparedNet, x: LayerInput, relaxation: Relaxation,
                    chosen: np.ndarray) -> np.ndarray:
    """Lower bounds ``(B, A)`` of the spec rows by ``relaxation``'s back-substitution."""
    c, const = _spec_rows(net, chosen)
    if net.depth == 1:  # Q = W s + b: the difference's bound is exact (eq. 10 for one layer)
        moving = c if x.columns is None else c[..., x.columns]
        return np.matvec(c, x.s_adv) + const - dual_norm_term(moving, x.eps, x.q)
    bounds = [(x.z1 - x.radius1, x.z1 + x.radius1)]
    relus: list[Any] = [None]
    for k in range(2, net.depth + 1):  # the layers below the last, as _linear_bounds does
        relus.append(_relax(*bounds[-1], relaxation, k - 1))
        if k < net.depth:
            bounds.append(_back_substitute(net, x, relus, k, relaxation))
    rows = _Rows(c, const, None)  # lower bounds only; c is ours (the step may overwrite it)
    for j in range(net.depth - 1, 0, -1):
        nxt, nxt_const = (x.w1, x.z1) if j == 1 else (net.W[j], net.b[j])
        _substitute(rows, relus[j], nxt, nxt_const)
    return rows.lower_const - dual_norm_term(rows.c, x.eps, x.q)


def _ibp_margins(net: PreparedNet, x: LayerInput, chosen: np.ndarray) -> np.ndarray:
    """IBP's boxes up to the last hidden layer, then the spec rows over the last box."""
    if net.depth == 1:
        return _linear_margins(net, x, RELAXATIONS["fast-lin"], chosen)
    center, radius = x.z1, x.radius1
    for k in range(2, net.depth):
        lo, hi = np.maximum(center - radius, 0), np.maximum(center + radius, 0)
        center = ((hi + lo) * 0.5) @ net.W[k].T + net.b[k]
        radius = ((hi - lo) * 0.5) @ net.abs_W[k].T
    c, const = _spec_rows(net, chosen)
    lo, hi = np.maximum(center - radius, 0), np.maximum(center + radius, 0)
    mid, half = (hi + lo) * 0.5, (hi - lo) * 0.5
    return np.matvec(c, mid) + const - np.matvec(np.abs(c), half)


def margin_rounding(net: PreparedNet, ball: Ball) -> np.ndarray:
    """The rounding margin ``(B,)`` of ``margin_lower_bounds``: ``(m + 1) gamma_{N+1} 2 max mu``.

    ``carrl.certify.kernel.rounding_margin``'s derivation on the network whose last layer is
    ``C W^(m)``: its magnitudes are at most ``mu_c + mu_b <= 2 max_a mu_a``, and forming
    ``W_c - W_b`` (and the bias) rounds once more per term of the last dot products.

    :param net: the prepared network (its dtype is the arithmetic's).
    :param ball: the input set.
    """
    dtype = net.W[1].dtype
    factor = (net.depth + 1) * gamma(sum(fan_in + 3 for fan_in in net.fan_ins) + 1, dtype)
    return 2 * factor * net.peak_magnitude(ball.center, ball.eps)


def margin_lower_bounds(net: Any, ball: Ball, chosen: Any, method: str = "crown",
                        dtype: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """``M_L`` ``(B, A)``: ``M_L[i, b] <= min_{s in ball_i} Q(s, c_i) - Q(s, b)``, and its margin.

    One relaxation of the differences (module docstring), rounding margin included (``(B,)``,
    ``margin_rounding``, subtracted and rounded outward); ``M_L[i, c_i] = 0`` up to that margin.

    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set (``B`` balls).
    :param chosen: ``(B,)`` the action ``c_i`` each ball's differences are taken from.
    :param method: ``"ibp"``, ``"fast-lin"`` or ``"crown"`` (``MARGIN_METHODS``).
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the net's).
    """
    if method not in MARGIN_METHODS:
        raise ValueError(f"unknown method {method!r} for margin bounds; expected one of "
                         f"{MARGIN_METHODS}")
    net = prepare(net, dtype)
    x = layer_input(net, ball)
    chosen = np.asarray(chosen)
    if chosen.shape != (x.batch,) or chosen.dtype.kind not in "iu":
        raise ValueError(f"chosen must be ({x.batch},) integer actions, got shape "
                         f"{chosen.shape} and dtype {chosen.dtype}")
    if x.batch and (chosen.min() < 0 or chosen.max() >= net.n_outputs):
        raise ValueError(f"chosen actions must lie in [0, {net.n_outputs}), got "
                         f"{chosen.min()}..{chosen.max()}")
    parts = []
    for start in range(0, x.batch, net.chunk):
        rows = x.rows(start, start + net.chunk) if x.batch > net.chunk else x
        part = chosen[start:start + net.chunk]
        parts.append(_ibp_margins(net, rows, part) if method == "ibp"
                     else _linear_margins(net, rows, RELAXATIONS[method], part))
    lower = np.concatenate(parts) if parts else np.empty((0, net.n_outputs), net.W[1].dtype)
    margin = margin_rounding(net, ball)
    lower = widen(lower, margin, down=True)
    check_finite(lower, lower, "margin")
    return lower, margin
