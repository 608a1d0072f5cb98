"""Exact extremes of every Q-value over an L_1 or L_inf ball, by mixed-integer programming.

The ground truth the relaxations are measured against (tests, the tightness notebook, the
benchmark): ``exact_q_bounds(net, ball)`` returns ``QBounds`` whose ``lower`` is the true
``min_{s in ball} Q(s, a)`` and ``upper`` the true maximum, for every ball of the batch and every
action. Each ReLU is encoded with one binary variable and big-M constraints whose M are the
pre-activation bounds of Fast-Lin and CROWN (the tighter of the two, float64, widened by a hair
against rounding). The programs are solved by HiGHS through ``scipy.optimize.milp`` with presolve
off (with presolve on it returned a wrong "optimal" minimum, 0.0024 above a sampled value, on
such an encoding of an 11-64-64-11 network) and a relative gap of 1e-9; HiGHS's output, printed
straight to the file descriptors, is silenced there. The cost grows exponentially with the number
of undecided ReLUs: for small networks and balls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_array, csr_array

from carrl.certify.ball import Ball
from carrl.certify.kernel import QBounds
from carrl.certify.linear import layer_bounds
from carrl.certify.network import PreparedNet, prepare
from carrl.io import silenced_output

__all__ = ["Extremes", "exact_differences", "exact_extremes", "exact_q_bounds"]


@dataclass(frozen=True)
class Extremes:
    """Exact extremes and where they are attained (float64).

    ``bounds.lower``/``bounds.upper``: ``(B, A)`` minima and maxima of every Q-value over each
    ball; ``argmin``/``argmax``: ``(B, A, n)`` points of the ball attaining them.
    """

    bounds: QBounds
    argmin: np.ndarray
    argmax: np.ndarray


def exact_q_bounds(net: Any, ball: Ball) -> QBounds:
    """The exact ``min`` and ``max`` of every Q-value over ``ball`` (``p`` in {1, inf}).

    :param net: anything ``carrl.certify.prepare`` accepts (computed in float64).
    :param ball: the input set, ``p`` 1 or inf.
    """
    return exact_extremes(net, ball).bounds


def exact_extremes(net: Any, ball: Ball) -> Extremes:
    """``exact_q_bounds`` with the points attaining each extreme (``2 B A`` MILPs).

    Raises ``ValueError`` for an L_2 ball (not a linear constraint) and ``RuntimeError`` if
    HiGHS does not report an optimum.

    :param net: anything ``carrl.certify.prepare`` accepts (computed in float64).
    :param ball: the input set, ``p`` 1 or inf.
    """
    if not isinstance(ball, Ball):
        raise TypeError(f"expected a carrl.certify.ball.Ball, got {type(ball).__name__}")
    if ball.p == 2.0:
        raise ValueError("exact bounds need p in {1, inf}: an L_2 ball is not a linear constraint")
    prepared = prepare(net, dtype=torch.float64)
    hidden = _hidden_bounds(prepared, ball)
    center, eps = ball.center, np.broadcast_to(ball.eps, ball.center.shape)
    divisor = prepared.input_divisor  # the program is over the ball the layers see
    if divisor is not None:
        center, eps = center / divisor, eps / divisor
    n_actions, n = prepared.n_outputs, ball.n
    lower, upper = np.empty((ball.batch, n_actions)), np.empty((ball.batch, n_actions))
    argmin, argmax = np.empty((ball.batch, n_actions, n)), np.empty((ball.batch, n_actions, n))
    with silenced_output():
        for i in range(ball.batch):
            program = _Program(prepared, center[i], eps[i], ball.p == 1.0,
                               [(lo[i], hi[i]) for lo, hi in hidden])
            for action in range(n_actions):
                lower[i, action], argmin[i, action] = program.solve(action, sense=1.0)
                upper[i, action], argmax[i, action] = program.solve(action, sense=-1.0)
    if divisor is not None:  # back in the observation's units
        argmin, argmax = argmin * divisor, argmax * divisor
    return Extremes(QBounds(torch.from_numpy(lower), torch.from_numpy(upper)), argmin, argmax)


def exact_differences(net: Any, ball: Ball, chosen: Any) -> tuple[np.ndarray, np.ndarray]:
    """The exact ``max_{s in ball} Q(s, b) - Q(s, c)`` for every action ``b``, and its ``s``.

    One MILP per ball and action ``b != c`` (the difference is one linear objective on the last
    hidden layer, ``(W_b - W_c) a + b_b - b_c``); the entry ``b = c`` is 0. The row maximum is the
    exact sub-optimality of choosing ``c`` over the ball, ``max_s [max_b Q(s, b) - Q(s, c)]``,
    which every solution certificate must bound (``carrl.policy``). Returns ``(B, A)`` maxima
    and ``(B, A, n)`` maximisers (the center where ``b = c``).

    :param net: anything ``carrl.certify.prepare`` accepts (computed in float64).
    :param ball: the input set, ``p`` 1 or inf.
    :param chosen: ``(B,)`` the chosen action of each ball.
    """
    if not isinstance(ball, Ball):
        raise TypeError(f"expected a carrl.certify.ball.Ball, got {type(ball).__name__}")
    if ball.p == 2.0:
        raise ValueError("exact bounds need p in {1, inf}: an L_2 ball is not a linear constraint")
    prepared = prepare(net, dtype=torch.float64)
    chosen = np.asarray(chosen)
    if chosen.shape != (ball.batch,) or chosen.dtype.kind not in "iu" or (
            ball.batch and not 0 <= chosen.min() <= chosen.max() < prepared.n_outputs):
        raise ValueError(f"chosen must be ({ball.batch},) actions in [0, {prepared.n_outputs}), "
                         f"got {chosen!r}")
    hidden = _hidden_bounds(prepared, ball)
    center, eps = ball.center, np.broadcast_to(ball.eps, ball.center.shape)
    divisor = prepared.input_divisor
    if divisor is not None:
        center, eps = center / divisor, eps / divisor
    n_actions = prepared.n_outputs
    best = np.zeros((ball.batch, n_actions))
    where = np.repeat(center[:, None, :], n_actions, axis=1).copy()
    W, b = prepared.W[-1], prepared.b[-1]
    with silenced_output():
        for i in range(ball.batch):
            program = _Program(prepared, center[i], eps[i], ball.p == 1.0,
                               [(lo[i], hi[i]) for lo, hi in hidden])
            c = int(chosen[i])
            for action in range(n_actions):
                if action != c:
                    best[i, action], where[i, action] = program.solve_linear(
                        W[action] - W[c], float(b[action] - b[c]), sense=-1.0)
    if divisor is not None:
        where = where * divisor
    return best, where


def _hidden_bounds(net: PreparedNet, ball: Ball) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pre-activation bounds of the hidden layers: the tighter of Fast-Lin's and CROWN's."""
    crown = layer_bounds(net, ball, "crown")[:-1]
    fast_lin = layer_bounds(net, ball, "fast-lin")[:-1]
    return [(np.maximum(lc, lf), np.minimum(hc, hf))
            for (lc, hc), (lf, hf) in zip(crown, fast_lin, strict=True)]


class _Program:
    """The big-M MILP of one ball; its objective (an action, minimised or maximised) varies.

    Variables: the input ``s``, (for L_1) ``t`` with ``|s_i - center_i| <= eps_i t_i`` and
    ``sum t <= 1``, then per hidden layer the post-activations ``a`` and binaries ``d`` (1 =
    active) with ``a >= z``, ``a <= u d``, ``a <= z - l (1 - d)``, ``0 <= a``.
    """

    def __init__(
        self,
        net: PreparedNet,
        center: np.ndarray,
        eps: np.ndarray,
        l1_ball: bool,
        hidden: list[tuple[np.ndarray, np.ndarray]],
    ) -> None:
        n0 = len(center)
        lb, ub = [center - eps], [center + eps]
        integrality = [np.zeros(n0)]
        self._rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._row_lo: list[np.ndarray] = []
        self._row_hi: list[np.ndarray] = []
        self._n_rows = 0
        n_vars = n0
        idx = np.arange(n0)
        if l1_ball:  # s_i - eps_i t_i <= center_i, -s_i - eps_i t_i <= -center_i, sum t <= 1
            t = n_vars + idx
            lb.append(np.zeros(n0))
            ub.append(np.ones(n0))
            integrality.append(np.zeros(n0))
            n_vars += n0
            self._add(np.concatenate([idx, idx, n0 + idx, n0 + idx]),
                      np.concatenate([idx, t, idx, t]),
                      np.concatenate([np.ones(n0), -eps, -np.ones(n0), -eps]),
                      np.full(2 * n0, -np.inf), np.concatenate([center, -center]))
            self._add(np.zeros(n0, dtype=int), t, np.ones(n0), np.array([-np.inf]),
                      np.array([1.0]))
        prev = idx  # variable indices of the previous layer's output (the input first)
        for k, (lo_z, hi_z) in enumerate(hidden, start=1):
            w, b = net.W[k], net.b[k]
            n_out, n_in = w.shape
            margin = 1e-9 * (1.0 + np.maximum(np.abs(lo_z), np.abs(hi_z)))  # rounding slack
            lo_z, hi_z = lo_z - margin, hi_z + margin
            a = n_vars + np.arange(n_out)
            d = a + n_out
            n_vars += 2 * n_out
            lb += [np.zeros(n_out), (lo_z >= 0).astype(float)]
            ub += [np.maximum(hi_z, 0.0), (hi_z > 0).astype(float)]
            integrality += [np.zeros(n_out), np.ones(n_out)]
            out_idx = np.repeat(np.arange(n_out), n_in)
            in_idx = np.tile(prev, n_out)
            flat_w = w.reshape(-1)
            ones = np.ones(n_out)
            rows = np.arange(n_out)
            # a - W a_prev >= b
            self._add(np.concatenate([rows, out_idx]), np.concatenate([a, in_idx]),
                      np.concatenate([ones, -flat_w]), b, np.full(n_out, np.inf))
            # a - u d <= 0
            self._add(np.concatenate([rows, rows]), np.concatenate([a, d]),
                      np.concatenate([ones, -hi_z]), np.full(n_out, -np.inf), np.zeros(n_out))
            # a - W a_prev - l d <= b - l
            self._add(np.concatenate([rows, out_idx, rows]), np.concatenate([a, in_idx, d]),
                      np.concatenate([ones, -flat_w, -lo_z]), np.full(n_out, -np.inf), b - lo_z)
            prev = a
        r, c, v = (np.concatenate(parts) for parts in zip(*self._rows, strict=True))
        matrix = csr_array(coo_array((v, (r, c)), shape=(self._n_rows, n_vars)))
        self._constraints = LinearConstraint(
            matrix, np.concatenate(self._row_lo), np.concatenate(self._row_hi)
        )
        self._bounds = Bounds(np.concatenate(lb), np.concatenate(ub))
        self._integrality = np.concatenate(integrality)
        self._last = prev
        self._n_vars = n_vars
        self._n0 = n0
        self._w_out, self._b_out = net.W[-1], net.b[-1]

    def _add(self, r: np.ndarray, c: np.ndarray, v: np.ndarray, lo: np.ndarray,
             hi: np.ndarray) -> None:
        self._rows.append((r + self._n_rows, c, v))
        self._row_lo.append(lo)
        self._row_hi.append(hi)
        self._n_rows += len(lo)

    def solve(self, action: int, sense: float) -> tuple[float, np.ndarray]:
        """``min`` (``sense = 1``) or ``max`` (``-1``) of ``Q(s, action)``, and its ``s``."""
        value, s = self.solve_linear(self._w_out[action], float(self._b_out[action]), sense)
        return value, s

    def solve_linear(self, weights: np.ndarray, bias: float,
                     sense: float) -> tuple[float, np.ndarray]:
        """``min`` (``sense = 1``) or ``max`` (``-1``) of ``weights . a^(m-1) + bias``, and its
        ``s`` (``a^(m-1)``: the last hidden layer; a Q-value, or a difference of two)."""
        cost = np.zeros(self._n_vars)
        cost[self._last] = sense * weights
        result = milp(
            cost,
            integrality=self._integrality,
            bounds=self._bounds,
            constraints=self._constraints,
            options={"presolve": False, "mip_rel_gap": 1e-9},
        )
        if result.status != 0 or result.x is None:
            raise RuntimeError(f"MILP failed: {result.message}")
        value = sense * float(result.fun) + bias
        if not math.isfinite(value):
            raise RuntimeError(f"MILP returned {value}")
        return value, np.array(result.x[: self._n0])
