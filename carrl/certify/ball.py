"""The input set of a certified bound: an L_p ball with a per-dimension radius (paper eq. 6-10).

``Ball(center, eps, p)`` is ``{s : ||(s - center) / eps||_p <= 1}`` where only the dimensions with
``eps > 0`` move (a zero radius pins its dimension). The paper's contribution (ii) is exactly this
per-dimension ``eps``: inputs of different scales (metres, radians, m/s) get radii of their own.
Like auto_LiRPA's ``PerturbationLpNorm``, the ball is a small value validated once, when it is
built, and handed down the call: bound techniques (``carrl.certify``), the exact MILP
(``carrl.certify.exact``) and the CARRL policy take a ``Ball`` and never re-check it. The ball
also owns its concretisation: the worst case of a linear function ``c . s`` over it is
``c . center - ||eps o c||_q`` (paper eq. 10, ``dual_norm_term``), with ``1/p + 1/q = 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Any

import numpy as np
import torch

__all__ = ["Ball", "DUAL_NORM", "check_p", "dual_norm_term"]

DUAL_NORM = {1.0: math.inf, 2.0: 2.0, math.inf: 1.0}
"""``p -> q`` with ``1/p + 1/q = 1``: the norm of the closed form ``-||eps o A||_q`` (eq. 10)."""


def check_p(p: Any) -> float:
    """``p`` as a float in {1, 2, inf}; ``ValueError`` otherwise (``TypeError`` for non-numbers).

    :param p: the norm's exponent.
    """
    if isinstance(p, bool) or not isinstance(p, Real):
        raise TypeError(f"p must be 1, 2 or inf, got {p!r} ({type(p).__name__})")
    if float(p) not in DUAL_NORM:
        raise ValueError(f"p must be 1, 2 or inf, got {p!r}")
    return float(p)


def _as_array(name: str, value: Any) -> np.ndarray:
    """A float64 array from a number, sequence, numpy array or tensor; TypeError for the rest."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, bool | str | bytes) or value is None:
        raise TypeError(f"{name} must be a number or an array of numbers, got {value!r}")
    arr = np.asarray(value)
    if arr.dtype == bool or arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must contain real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def dual_norm_term(c: np.ndarray, eps: np.ndarray, q: float) -> np.ndarray:
    """``||eps o c||_q`` per row: how far ``c . s`` can fall below ``c . center`` over the ball.

    ``c`` ``(R, w)`` (rows shared by the batch) or ``(B, R, w)``, ``eps`` ``(1 or B, w)``;
    returns ``(B, R)``. For the paper's L_inf ball (``q = 1``) it is one matrix product.

    :param c: the linear functions' coefficients on the moving inputs.
    :param eps: the radii of those inputs.
    :param q: the dual norm's exponent (``DUAL_NORM[p]``).
    """
    if q == 1.0:  # sum_i eps_i |c_i|
        size = np.abs(c)
        if c.ndim == 2:
            return eps @ size.T
        if len(eps) == 1:
            return size @ eps[0]
        return np.matvec(size, eps)
    scaled = c * eps[:, None, :]
    if q == 2.0:
        return np.sqrt(np.square(scaled).sum(-1))
    return np.abs(scaled).max(-1)


@dataclass(frozen=True, eq=False)
class Ball:
    """``{s : ||(s - center) / eps||_p <= 1}``, for one observation or a batch.

    ``center``: ``(n,)`` or ``(B, n)``. ``eps``: a scalar (every dimension), ``(n,)`` (one radius
    per dimension, shared by the batch) or ``(B, n)`` (one per row: sweeps bound many ``eps`` in
    one batch). ``p``: 1, 2 or ``math.inf``. After construction ``center`` is ``(B, n)`` and
    ``eps`` ``(1, n)`` or ``(B, n)``, both float64 and read-only; ``single`` remembers a 1-D
    center. Raises ``TypeError`` for non-numeric input, ``ValueError`` for a wrong shape, NaN or
    infinite entries, or a negative radius: nothing is clipped or repaired.

    :param center: the observation(s), ``(n,)`` or ``(B, n)``, finite.
    :param eps: the radius, >= 0: a scalar, ``(n,)`` or ``(B, n)``.
    :param p: the norm, 1, 2 or ``math.inf``.
    """

    center: np.ndarray
    eps: np.ndarray
    p: float = math.inf
    single: bool = False

    def __init__(self, center: Any, eps: Any, p: float = math.inf) -> None:
        x = _as_array("center", center)
        single = x.ndim == 1
        if single:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] == 0 or x.shape[0] == 0:
            raise ValueError(f"center must have shape (n,) or (B, n), got {np.shape(center)}")
        if not np.isfinite(x).all():
            raise ValueError("center (the observation) contains NaN or inf")
        batch, n = x.shape
        e = _as_array("eps", eps)
        if e.ndim == 0:
            e = np.full((1, n), float(e))
        elif e.ndim == 1 and e.shape[0] == n:
            e = e[None, :]
        elif not (e.ndim == 2 and e.shape[1] == n and e.shape[0] in (1, batch)):
            raise ValueError(
                f"eps must be a scalar or have shape (n,) = ({n},) or (B, n) = ({batch}, {n}), "
                f"got {e.shape}"
            )
        if not np.isfinite(e).all():
            raise ValueError("eps contains NaN or inf")
        if (e < 0).any():
            raise ValueError(f"eps must be >= 0 everywhere, got a minimum of {e.min():g}")
        x = np.array(x, dtype=np.float64)  # own copies: the caller may reuse its buffers
        e = np.array(e, dtype=np.float64)
        x.flags.writeable = False
        e.flags.writeable = False
        object.__setattr__(self, "center", x)
        object.__setattr__(self, "eps", e)
        object.__setattr__(self, "p", check_p(p))
        object.__setattr__(self, "single", single)

    @classmethod
    def of_checked(cls, center: np.ndarray, eps: np.ndarray, p: float) -> Ball:
        """A ball from arrays already checked where they entered (no second validation).

        For the policy's decisions: the observations were checked finite by the policy and the
        radii derived by a sensor from an ``eps`` checked when the policy or the sweep was made.
        ``center`` ``(B, n)`` float64, ``eps`` ``(1 or B, n)`` float64 ``>= 0``, ``p`` checked.

        :param center: the observations.
        :param eps: the per-dimension radii.
        :param p: the norm (1, 2 or inf, as ``check_p`` returned it).
        """
        ball = object.__new__(cls)
        object.__setattr__(ball, "center", center)
        object.__setattr__(ball, "eps", eps)
        object.__setattr__(ball, "p", p)
        object.__setattr__(ball, "single", False)
        return ball

    @property
    def q(self) -> float:
        """The dual norm's exponent, ``1/p + 1/q = 1``."""
        return DUAL_NORM[self.p]

    def worst_case(self, c: Any, offset: Any = 0.0) -> np.ndarray:
        """``min_{s in ball} c . s + offset`` for every row of ``c`` ``(R, n)``: ``(B, R)``.

        :param c: linear functions of the input, one per row.
        :param offset: their constants (broadcast to ``(B, R)``).
        """
        coefficients = _as_array("c", c)
        return self.center @ coefficients.T + offset - dual_norm_term(coefficients, self.eps,
                                                                      self.q)

    @property
    def batch(self) -> int:
        """Number of balls (rows of ``center``)."""
        return int(self.center.shape[0])

    @property
    def n(self) -> int:
        """Input dimension."""
        return int(self.center.shape[1])

    @property
    def moving(self) -> np.ndarray:
        """Bool ``(n,)``: the dimensions some row lets move (``eps > 0``)."""
        return (self.eps > 0).any(axis=0)

    def contains(self, points: Any, rtol: float = 1e-6, atol: float = 1e-6) -> np.ndarray:
        """Bool ``(B,)``: whether each row of ``points`` lies in its ball, up to float slack.

        Each coordinate may differ by ``atol`` more than the ball allows (float32 observations
        round to about 1e-6 at a few metres) and the norm may exceed 1 by ``rtol``; a pinned
        dimension (``eps = 0``) must match the center within ``atol``.

        :param points: one point per ball, ``(B, n)`` (or ``(n,)`` for one ball).
        :param rtol: the slack on the norm.
        :param atol: the slack per coordinate, in the input's units.
        """
        s = _as_array("points", points).reshape(self.center.shape)
        d = np.maximum(np.abs(s - self.center) - atol, 0.0)
        eps = np.broadcast_to(self.eps, d.shape)
        pinned = eps == 0
        ok = ~(pinned & (d > 0)).any(axis=1)
        scaled = np.where(pinned, 0.0, d / np.where(pinned, 1.0, eps))
        if self.p == math.inf:
            norm = scaled.max(axis=1)
        elif self.p == 1.0:
            norm = scaled.sum(axis=1)
        else:
            norm = np.sqrt((scaled * scaled).sum(axis=1))
        return ok & (norm <= 1.0 + rtol)

    def __repr__(self) -> str:
        eps = self.eps[0] if self.eps.shape[0] == 1 else self.eps
        shown = np.round(eps, 6).tolist()
        return f"Ball(batch={self.batch}, n={self.n}, p={self.p:g}, eps={shown})"
