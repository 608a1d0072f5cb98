"""What every bound technique shares: the result type, the input layer, chunking and rounding.

A technique is a kernel ``kernel(net, x) -> (lower, upper)`` over ``LayerInput`` (the ball in the
network's dtype with its first layer done, exactly: eq. 10 for one layer); ``run`` prepares the
network, cuts large batches into chunks (``PreparedNet.chunk``), checks the result finite and
widens it outward by the rounding margin (``rounding_margin``, ``carrl.certify.rounding``), so
``lower <= Q <= upper`` holds for the exact Q-values although the kernel rounds. The margin is
one number per ball (the largest over the actions), so it never reorders the actions' bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from carrl.certify.ball import Ball, dual_norm_term
from carrl.certify.network import LARGE_BATCH, PreparedNet, prepare
from carrl.certify.rounding import gamma, next_float

__all__ = ["Kernel", "LayerInput", "QBounds", "bound_arrays", "check_finite", "layer_input",
           "layer_overflow", "matvec", "rounding_margin", "run", "widen"]

@dataclass(frozen=True)
class QBounds:
    """Certified bounds: ``lower <= Q(s, a) <= upper`` for every ``s`` in the ball.

    Both are ``(B, n_actions)`` tensors, ``B = ball.batch`` (1 for a 1-D observation).
    ``margin`` ``(B,)`` (float64) is the rounding margin they include (``rounding_margin``);
    None where no rounding was accounted for.
    """

    lower: torch.Tensor
    upper: torch.Tensor
    margin: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class LayerInput:
    """The ball in the network's dtype, its first layer done (exact: eq. 10 for one layer)."""

    s_adv: np.ndarray  # (B, n_0): the observation, the ball's center
    eps: np.ndarray  # (1 or B, n_moving): the radii of the inputs that move
    w1: np.ndarray  # (n_1, n_moving): W^(1) restricted to them (exact inputs add nothing)
    z1: np.ndarray  # (B, n_1): W^(1) s_adv + b^(1)
    radius1: np.ndarray  # (1 or B, n_1): ||eps o W^(1)||_q, the first layer's half-width
    q: float  # the dual norm's exponent
    columns: np.ndarray | None = None  # the moving inputs w1 and eps keep; None: all of them

    @property
    def batch(self) -> int:
        return len(self.s_adv)

    def rows(self, start: int, stop: int) -> LayerInput:
        """The balls ``start:stop`` of the batch.

        :param start: the first ball.
        :param stop: one past the last ball.
        """

        def part(a: np.ndarray) -> np.ndarray:
            return a if len(a) == 1 else a[start:stop]

        return LayerInput(part(self.s_adv), part(self.eps), self.w1, part(self.z1),
                          part(self.radius1), self.q, self.columns)


def layer_input(net: PreparedNet, ball: Ball) -> LayerInput:
    """The ball in ``net``'s dtype with the first layer done; checks that the shapes fit.

    :param net: the prepared network.
    :param ball: the input set.
    """
    if not isinstance(ball, Ball):
        raise TypeError(f"expected a carrl.certify.Ball, got {type(ball).__name__}")
    if ball.n != net.n_inputs:
        raise ValueError(f"the ball has {ball.n} dimensions but the network {net.n_inputs} inputs")
    # A center or eps beyond float32's range becomes inf here (numpy warns); the bounds through
    # it are then not finite, which _relax or _finite turns into a ValueError.
    dtype = net.W[1].dtype
    center, eps = ball.center, ball.eps
    if net.input_divisor is not None:  # the ball the layers see (PreparedNet: exact for every p)
        center, eps = center / net.input_divisor, eps / net.input_divisor
    s_adv, eps = center.astype(dtype, copy=False), eps.astype(dtype, copy=False)
    w1, columns = net.W[1], None
    if ball.batch >= LARGE_BATCH:  # for small batches the indexing costs more than it saves
        moving = ball.moving
        if not moving.all():
            if not moving.any():
                moving[0] = True  # keep one (zero-radius) column: the norms need one
            columns = np.flatnonzero(moving)
            w1, eps = w1[:, columns], eps[:, columns]
    z1 = s_adv @ net.W[1].T + net.b[1]
    radius1 = dual_norm_term(w1, eps, ball.q)
    return LayerInput(s_adv, eps, w1, z1, radius1, ball.q, columns)


def rounding_margin(net: PreparedNet, ball: Ball, dtype: Any = None) -> np.ndarray:
    """How far computed bounds of ``ball`` can be from the exact ones: ``(B,)`` float64.

    ``(m + 1) gamma_N max_a mu_a`` with ``N = sum_k (n_{k-1} + 3)`` and ``mu`` the magnitude of the
    network on the ball (``PreparedNet.magnitude``), in ``dtype`` (default the net's). Why: the last
    back-substitution forms ``A^(0)``, the intercepts and the norm term as chains of dot products of
    lengths ``n_{k-1}``, with a slope multiply, an intercept add and a norm term per layer (``N``
    roundings), each term bounded by ``mu`` because every slope lies in [0, 1] (``gamma_N mu``,
    ``carrl.certify.rounding``). Each of the ``m - 1`` layers below is itself bounded with such an
    error ``delta <= gamma_N mu_k``; a lower line ``alpha z`` is valid for any ``alpha`` in [0, 1],
    but an upper line built on bounds off by ``delta`` can miss relu by ``delta`` plus one rounding
    of its slope, which the coefficients above it carry to the output as at most another ``gamma_N
    mu``. The conversion of the center and eps into the dtype moves the ball by ``u |s|`` and ``u
    eps``, within ``gamma_N mu`` once more. IBP's arithmetic is a subset of the same operations. So
    the margin is a worst case; float64 makes it about ``1e-12`` on the shipped networks, float32
    about ``1e-4``.

    :param net: the prepared network.
    :param ball: the input set.
    :param dtype: the kernel's arithmetic (default ``net``'s).
    """
    dtype = net.W[1].dtype if dtype is None else dtype
    factor = net.derived(("rounding margin", dtype), lambda: (net.depth + 1) * gamma(
        sum(fan_in + 3 for fan_in in net.fan_ins), dtype))
    return factor * net.peak_magnitude(ball.center, ball.eps)


def _outward(lower: np.ndarray, upper: np.ndarray,
             margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``lower - margin`` and ``upper + margin`` per row, rounded away from the bounds."""
    return widen(lower, margin, down=True), widen(upper, margin, down=False)


def widen(values: np.ndarray, margin: np.ndarray, down: bool) -> np.ndarray:
    """``values -+ margin`` per row, never inside the exact result.

    The margin is rounded up into the values' dtype, and each shifted value, rounded to nearest,
    moved one float outward (``next_float``).

    :param values: ``(B, n)`` bounds.
    :param margin: ``(B,)`` non-negative margins (float64).
    :param down: subtract (a lower bound) or add (an upper bound).
    """
    shift = margin.astype(values.dtype)
    if values.dtype != margin.dtype:
        shift = next_float(shift, down=False)
    shifted = values - shift[:, None] if down else values + shift[:, None]
    return next_float(shifted, down)


def layer_overflow(k: int, dtype: Any) -> ValueError:
    """The error for a hidden layer whose bounds overflowed (its ReLU lines would be unsound).

    :param k: the layer (1-based, the paper's ``k``).
    :param dtype: the arithmetic's numpy dtype.
    """
    return ValueError(
        f"the bounds of layer {k} overflowed to inf or NaN in {np.dtype(dtype).name}: eps is too "
        "large for this network (the ReLU lines would be unsound)"
    )


def check_finite(lower: np.ndarray, upper: np.ndarray, what: str) -> None:
    """``ValueError`` if any bound overflowed to inf or NaN (never NaN bounds).

    :param lower: the lower bounds.
    :param upper: the upper bounds.
    :param what: the technique's name, for the message.
    """
    # One sum per array is the fast check (inf and NaN propagate); a sum can overflow on its own,
    # so only the elementwise check decides.
    if not math.isfinite(lower.sum() + upper.sum()) and not (
        np.isfinite(lower).all() and np.isfinite(upper).all()
    ):
        raise ValueError(
            f"{what} bounds overflowed to inf or NaN in {lower.dtype.name}: eps is too large "
            "for this network (the bounds would be meaningless)"
        )


Kernel = Callable[["PreparedNet", LayerInput], tuple[np.ndarray, np.ndarray]]


def bound_arrays(net: PreparedNet, ball: Ball, kernel: Kernel,
                 what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lower, upper, margin)`` numpy arrays of ``kernel`` on ``ball``, margin included.

    The balls are bounded in chunks of ``net.chunk``; the result is checked finite and widened
    outward by ``rounding_margin``. The policy's decisions use this; ``run`` wraps it.

    :param net: the prepared network (its dtype is the arithmetic's).
    :param ball: the input set.
    :param kernel: the technique's kernel.
    :param what: the technique's name, for error messages.
    """
    x = layer_input(net, ball)
    if x.batch <= net.chunk:
        lower, upper = kernel(net, x)
    else:
        parts = [kernel(net, x.rows(i, i + net.chunk)) for i in range(0, x.batch, net.chunk)]
        lower = np.concatenate([lo for lo, _ in parts])
        upper = np.concatenate([hi for _, hi in parts])
    margin = rounding_margin(net, ball)
    lower, upper = _outward(lower, upper, margin)
    check_finite(lower, upper, what)  # inf and NaN survive the shift
    return lower, upper, margin


def run(net: Any, ball: Ball, kernel: Kernel, what: str, dtype: Any = None) -> QBounds:
    """Prepare ``net`` in ``dtype`` and return ``bound_arrays`` as ``QBounds`` (torch).

    :param net: anything ``prepare`` accepts.
    :param ball: the input set.
    :param kernel: the technique's kernel.
    :param what: the technique's name, for error messages.
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the net's).
    """
    lower, upper, margin = bound_arrays(prepare(net, dtype), ball, kernel, what)
    return QBounds(torch.from_numpy(lower), torch.from_numpy(upper), margin)


def matvec(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``A v`` row by row: ``A`` ``(n, m)`` or ``(B, n, m)``, ``v`` ``(m,)`` or ``(B, m)``.

    :param A: ``(n, m)`` or ``(B, n, m)``.
    :param v: ``(m,)`` or ``(B, m)``.
    """
    if v.ndim == 1:
        return A @ v
    if A.ndim == 2:
        return v @ A.T
    return np.matvec(A, v)
