"""Fast-Lin and CROWN on networks with two hidden layers, in one compiled pass per ball (numba).

Every shipped Q-network has two hidden layers: ``Q = W^(3) relu(W^(2) relu(W^(1) s + b^(1)) +
b^(2)) + b^(3)``. For these, ``carrl.certify.linear`` hands its back-substitution to
``two_hidden_bounds``: the same ReLU lines (``linear._relax``), the same closed form over the ball
(eq. 10), in the net's dtype, computed ball by ball in one loop that numba compiles, in an order
that does a fraction of the work:

- ``Y = W^(2) diag(alpha^(1)) [W^(1) | z^(1)]`` is formed once per ball and serves layer 2's
  bounds and the output's (``A^(2) Y``), so the output rows' ``c^(1) = A^(2) W^(2)`` is formed
  only where its sign matters; neurons with ``alpha^(1) = 0`` add nothing and are skipped;
- the upper line differs from the lower one only at neurons where ``D - alpha`` or ``D l`` is not
  0 (undecided ones: about 5 of 64 per ball at layer 1 of the collision-avoidance net, 6 at layer
  2), and only those are visited: ``c^(1)`` at layer 1's, the upper rows' ``A^(2)`` as the lower
  rows' plus ``|W^(3)| (D - alpha)`` at layer 2's.

Numpy cannot fuse these steps (each would be a pass over memory of its own); the numpy transform
is the reference, for any depth, and the tests compare the two.

Rounding. numba may split a loop's sum into SIMD lanes and fuse a multiply with an add
(``fastmath`` with ``reassoc`` and ``contract`` only: divisions stay exact, NaN and inf IEEE). A
sum of ``n`` terms in any order is within ``gamma_n`` of exact and a fused multiply-add rounds
once (``carrl.certify.rounding``), so what counts is the number of roundings along each term.
With ``N = sum_k (n_{k-1} + 3)`` as ``carrl.certify.kernel.rounding_margin`` counts it, every
term of an output bound takes at most ``n_0 + n_1 + n_2 + 7 < N``: ``A^(2)`` two (a slope product,
a fused one), its sum over layer 2 ``n_2``; a slope product and a sum over at most ``n_1``
neurons through layer 1; one add of each sign-dependent part to its shared part (kept in separate
sums for that reason, as are the intercepts); the product with ``eps`` and the norm's sum over at
most ``n_0`` inputs; three adds of eq. 10's constant and its norm term, and ``z^(1)``'s own
``n_0 + 1``. Layer 2's bounds take at most ``n_0 + n_1 + 7`` in the same way.
"""
from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import numba
import numpy as np

from carrl.certify.kernel import LayerInput, layer_overflow
from carrl.certify.network import LARGE_BATCH, PreparedNet
from carrl.io import cache_dir

__all__ = ["RULES", "SMALL_NET", "faster", "fits", "two_hidden_bounds"]

RULES = ("chord", "adaptive")
"""The lower-slope rules the compiled kernel knows: Fast-Lin's ``alpha = D`` and CROWN's
``alpha = 1`` if ``u > -l`` else 0 (``carrl.certify.linear.Relaxation.compiled``)."""

_FASTMATH = {"reassoc", "contract"}  # see the module docstring; no approximations, NaN kept


@contextlib.contextmanager
def _numba_cache_in_carrl_cache() -> Iterator[None]:
    """numba's cache of compiled code in carrl's cache folder, never in the installed package.

    numba picks a function's cache folder when the function is decorated, from
    ``numba.config.CACHE_DIR``; it is set for that moment only, so other numba users keep theirs.
    The cache is keyed by this file's timestamp, numba's version and the CPU.
    """
    previous = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(cache_dir("numba"))
    try:
        yield
    finally:
        numba.config.CACHE_DIR = previous


def _compiled(function: Callable[..., Any]) -> Any:
    """``function`` compiled by numba on its first call, cached across processes."""
    with _numba_cache_in_carrl_cache():
        return numba.njit(cache=True, fastmath=_FASTMATH, boundscheck=False)(function)


def _inlined(function: Callable[..., Any]) -> Any:
    """``function`` compiled into its numba callers (no call, no cache of its own)."""
    return numba.njit(fastmath=_FASTMATH, boundscheck=False, inline="always")(function)


SMALL_NET = 100_000
"""The most weights in the first two layers (``n_0 n_1 + n_1 n_2``) for which the compiled kernel
was measured the faster. Float64, one ball, CROWN against the numpy transform: 25-256-256-5
(highway, 72k weights) 0.60 against 2.88 ms; 400-1024-128-6 (MinAtar's conv net, 540k) 111
against 16 ms, its per-ball loops over 400 moving inputs losing to the transform's products."""


def fits(net: PreparedNet) -> bool:
    """Whether ``net`` has two hidden layers, the shape ``two_hidden_bounds`` takes.

    :param net: the prepared network.
    """
    return net.depth == 3


def faster(net: PreparedNet, batch: int, shares_lines: bool) -> bool:
    """Whether the compiled kernel beats the numpy transform on ``batch`` balls of ``net``.

    Where it has two hidden layers and at most ``SMALL_NET`` weights in them: for CROWN at every
    batch (11-64-64-11, 1,024 balls: 16.0 against 25.1 ms in float32, 22.5 against 54.2 in
    float64; 25-256-256-5, float64, 16 and 256 balls: 9.5 against 15.4 and 219 against 224 ms);
    for Fast-Lin below ``LARGE_BATCH`` balls only. From there on the transform bounds both sides of
    Fast-Lin with one ``A`` in matrix products over many balls (25-256-256-5, 256 balls: 100
    against 167 ms compiled; 11-64-64-11, float32, 1,024: 14.8 against 15.5).

    :param net: the prepared network.
    :param batch: the number of balls.
    :param shares_lines: the relaxation's ``shares_lines``.
    """
    if not fits(net):
        return False
    n0, n1, n2 = net.n_inputs, net.W[1].shape[0], net.W[2].shape[0]
    return n0 * n1 + n1 * n2 <= SMALL_NET and (batch < LARGE_BATCH or not shares_lines)


def two_hidden_bounds(net: PreparedNet, x: LayerInput, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds ``(B, n_3)`` of every Q-value over the balls of ``x``.

    :param net: a prepared network with two hidden layers (``fits``).
    :param x: the balls, their first layer done (``carrl.certify.kernel.layer_input``).
    :param rule: the lower slope's rule, one of ``RULES``.
    """
    if rule not in RULES:
        raise ValueError(f"unknown lower-slope rule {rule!r}; expected one of {RULES}")
    if not fits(net):
        raise ValueError(f"the compiled kernel takes networks with two hidden layers, not "
                         f"{net.depth - 1}; use carrl.certify.linear's transform")
    weights = net.derived(("two hidden layers",), lambda: _weights(net))
    n_out = net.n_outputs
    out = np.empty((x.batch, 2 * n_out), net.W[1].dtype)
    failed = _bounds(_frozen(x.w1.T), _frozen(x.z1), _frozen(x.radius1), _frozen(x.eps),
                     float(x.q), rule == "adaptive", *weights, out)
    if failed:
        raise layer_overflow(failed, out.dtype)
    return out[:, :n_out], out[:, n_out:]


def _frozen(a: np.ndarray) -> np.ndarray:
    """A C-contiguous read-only view (a copy where needed): one compiled signature per dtype."""
    a = np.ascontiguousarray(a)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def _weights(net: PreparedNet) -> tuple[np.ndarray, ...]:
    """The arrays the kernel reads, made once per snapshot: layer 2 transposed (rows over its
    inputs), layer 3 as it is and transposed with its rows padded to a multiple of 8 (``_bounds``),
    split by sign.
    """
    W2_T, W3 = net.W[2].T, net.W[3]
    padded = np.zeros((-(-len(W3) // 8) * 8, W3.shape[1]), W3.dtype)
    padded[: len(W3)] = W3
    W3_T = padded.T
    arrays = (W2_T, np.minimum(W2_T, 0), np.maximum(W2_T, 0), net.b[2], W3, np.minimum(W3, 0),
              np.minimum(W3_T, 0), np.maximum(W3_T, 0), np.abs(W3_T), net.b[3])
    return tuple(_frozen(np.array(a)) for a in arrays)


@_inlined
def _relax(lower: np.ndarray, upper: np.ndarray, adaptive: bool, alpha: np.ndarray,
           gap: np.ndarray, dl: np.ndarray, width: np.ndarray) -> None:
    """``linear._relax`` on one ball's layer, in its dtype: ``alpha``, ``D - alpha``, ``D l``.

    Branch-free, so the loop runs in SIMD lanes; ``width`` is left for the overflow check.
    """
    zero = lower.dtype.type(0.0)
    one = lower.dtype.type(1.0)
    tiny = lower.dtype.type(np.finfo(lower.dtype).tiny)
    for j in range(len(lower)):
        u_pos = max(upper[j], zero)
        l_neg = min(lower[j], zero)
        w = u_pos - l_neg
        D = u_pos / max(w, tiny)
        a = (one if upper[j] > -lower[j] else zero) if adaptive else D
        alpha[j] = a
        gap[j] = D - a
        dl[j] = D * l_neg
        width[j] = w


@_inlined
def _relax_layer(lower: np.ndarray, upper: np.ndarray, adaptive: bool, alpha: np.ndarray,
                 gap: np.ndarray, dl: np.ndarray, width: np.ndarray, differ: np.ndarray) -> int:
    """``_relax``, then its overflow check, then ``differ``: the neurons whose two lines differ
    (``D - alpha`` or ``D l`` not 0). Returns their count, or -1 where a bound is not finite
    (the lines would be unsound, as ``linear._relax`` says).
    """
    _relax(lower, upper, adaptive, alpha, gap, dl, width)
    count = 0
    for j in range(len(lower)):
        if not (width[j] < math.inf and lower[j] == lower[j] and upper[j] == upper[j]):
            return -1
        if gap[j] != 0.0 or dl[j] != 0.0:
            differ[count] = j
            count += 1
    return count


@_inlined
def _norm_step(total: float, value: float, q: float) -> float:
    """One input's share of ``||eps o a||_q`` (``value = eps_i a_i``): summed, squared or max."""
    if q == 1.0:
        return total + abs(value)
    if q == 2.0:
        return total + value * value
    return max(total, abs(value))


@_inlined
def _norm_total(total: float, q: float) -> float:
    """``||eps o a||_q`` from the ``_norm_step`` of every input."""
    return np.sqrt(total) if q == 2.0 else total


@_compiled
def _bounds(w1_T: np.ndarray, z1: np.ndarray, radius1: np.ndarray, eps: np.ndarray, q: float,
            adaptive: bool, W2_T: np.ndarray, W2_neg_T: np.ndarray, W2_pos_T: np.ndarray,
            b2: np.ndarray, W3: np.ndarray, W3_neg: np.ndarray, W3_neg_T: np.ndarray,
            W3_pos_T: np.ndarray, W3_abs_T: np.ndarray, b3: np.ndarray, out: np.ndarray) -> int:
    """Fill ``out`` ``(B, 2 n_3)`` with ``[lower | upper]``; 0, or the layer that overflowed.

    Sums over a layer are inner loops over its neurons (SIMD reductions). Loops over the
    output's rows are inner loops too where a row's terms are few (the open neurons): layer 3's
    weights come for them transposed, their rows padded by zeros to ``P``, a multiple of 8.
    """
    batch, n1 = z1.shape
    n_moving = w1_T.shape[0]
    n2, P = W3_abs_T.shape
    n3 = len(b3)
    dtype = z1.dtype
    zero = dtype.type(0.0)  # a float64 constant would turn float32 arithmetic into float64
    lower1 = np.empty(n1, dtype)
    upper1 = np.empty(n1, dtype)
    width1 = np.empty(n1, dtype)
    alpha1 = np.empty(n1, dtype)
    gap1 = np.empty(n1, dtype)
    dl1 = np.empty(n1, dtype)
    sloped = np.empty(n1, np.int64)  # neurons with alpha^(1) != 0
    signed = np.empty(n1, np.int64)  # neurons whose upper line differs from the lower one
    Y = np.empty((n_moving + 1, n2), dtype)  # W^(2) alpha^(1) [W^(1) | z^(1)], per input
    lo_part = np.empty((n_moving + 2, n2), dtype)  # layer 2's sign-dependent parts (+ intercept)
    hi_part = np.empty((n_moving + 2, n2), dtype)
    lower2 = np.empty(n2, dtype)
    upper2 = np.empty(n2, dtype)
    width2 = np.empty(n2, dtype)
    alpha2 = np.empty(n2, dtype)
    gap2 = np.empty(n2, dtype)
    dl2 = np.empty(n2, dtype)
    lo_norm = np.empty(n2, dtype)
    hi_norm = np.empty(n2, dtype)
    open2 = np.empty(n2, np.int64)  # layer-2 neurons whose upper line differs
    A2 = np.empty((n3, n2), dtype)  # the output's lower rows' A^(2)
    delta_T = np.empty((n2, P), dtype)  # the upper rows' A^(2) minus the lower's, on open2
    A0 = np.empty((n_moving + 1, P), dtype)  # lower rows through alpha^(1): A^(2) Y
    A0_delta = np.empty((n_moving + 1, P), dtype)  # the upper rows': + delta Y
    A0_lo = np.empty((n_moving + 1, P), dtype)  # through the layer-1 neurons in ``signed``
    A0_hi = np.empty((n_moving + 1, P), dtype)
    C = np.zeros((n1, P), dtype)  # c^(1) = A^(2) W^(2) at the signed neurons, lower rows
    C_delta = np.empty((n1, P), dtype)  # the upper rows' minus the lower's
    C_lo = np.empty(P, dtype)
    C_hi = np.empty(P, dtype)
    bias = np.empty(P, dtype)  # A^(2) b^(2), lower rows
    bias_delta = np.empty(P, dtype)
    h2_lo = np.empty(P, dtype)  # the intercepts A^(2) H^(2), lower and upper rows
    h2_hi = np.empty(P, dtype)
    h1_lo = np.empty(P, dtype)  # and A^(1) H^(1)
    h1_hi = np.empty(P, dtype)
    radius_rows, eps_rows = radius1.shape[0], eps.shape[0]
    for b in range(batch):
        rb = b if radius_rows > 1 else 0
        eb = b if eps_rows > 1 else 0
        for j in range(n1):
            lower1[j] = z1[b, j] - radius1[rb, j]
            upper1[j] = z1[b, j] + radius1[rb, j]
        n_signed = _relax_layer(lower1, upper1, adaptive, alpha1, gap1, dl1, width1, signed)
        if n_signed < 0:
            return 1
        n_sloped = 0
        for j in range(n1):
            if alpha1[j] != 0.0:
                sloped[n_sloped] = j
                n_sloped += 1
        Y[:] = 0.0
        for t in range(n_sloped):
            j = sloped[t]
            for m in range(n_moving + 1):
                g = alpha1[j] * (w1_T[m, j] if m < n_moving else z1[b, j])
                for i in range(n2):
                    Y[m, i] += W2_T[j, i] * g
        lo_part[:] = 0.0
        hi_part[:] = 0.0
        for t in range(n_signed):
            j = signed[t]
            for m in range(0 if gap1[j] != 0.0 else n_moving + 1, n_moving + 2):
                if m < n_moving:
                    g = gap1[j] * w1_T[m, j]
                elif m == n_moving:
                    g = gap1[j] * z1[b, j]
                else:
                    g = -dl1[j]  # the upper line's intercept -D l
                for i in range(n2):
                    lo_part[m, i] += W2_neg_T[j, i] * g
                    hi_part[m, i] += W2_pos_T[j, i] * g
        lo_norm[:] = 0.0
        hi_norm[:] = 0.0
        for m in range(n_moving):
            e = eps[eb, m]
            for i in range(n2):
                lo_norm[i] = _norm_step(lo_norm[i], e * (Y[m, i] + lo_part[m, i]), q)
                hi_norm[i] = _norm_step(hi_norm[i], e * (Y[m, i] + hi_part[m, i]), q)
        for i in range(n2):
            shared = b2[i] + Y[n_moving, i]
            lower2[i] = (shared + (lo_part[n_moving, i] + lo_part[n_moving + 1, i])
                         - _norm_total(lo_norm[i], q))
            upper2[i] = (shared + (hi_part[n_moving, i] + hi_part[n_moving + 1, i])
                         + _norm_total(hi_norm[i], q))
        n_open = _relax_layer(lower2, upper2, adaptive, alpha2, gap2, dl2, width2, open2)
        if n_open < 0:
            return 2
        # the output's lower rows A^(2) = W^(3) alpha^(2) + W^(3)- (D - alpha)^(2); the upper
        # rows' differ by |W^(3)| (D - alpha)^(2), on the open neurons only
        for r in range(n3):  # sums over layer 2 as reductions: the long loop innermost
            total = zero
            for i in range(n2):
                v = W3[r, i] * alpha2[i] + W3_neg[r, i] * gap2[i]
                A2[r, i] = v
                total += v * b2[i]
            bias[r] = total
            for m in range(n_moving + 1):
                total = zero
                for i in range(n2):
                    total += A2[r, i] * Y[m, i]
                A0[m, r] = total
        bias_delta[:] = 0.0
        h2_lo[:] = 0.0
        h2_hi[:] = 0.0
        A0_delta[:] = 0.0
        for t in range(n_open):
            i = open2[t]
            for r in range(P):
                d = W3_abs_T[i, r] * gap2[i]
                delta_T[t, r] = d
                bias_delta[r] += d * b2[i]
                h2_lo[r] += W3_neg_T[i, r] * dl2[i]
                h2_hi[r] += W3_pos_T[i, r] * dl2[i]
            for m in range(n_moving + 1):
                for r in range(P):
                    A0_delta[m, r] += delta_T[t, r] * Y[m, i]
        # c^(1) = A^(2) W^(2), needed at the signed layer-1 neurons only
        for t in range(n_signed):
            for r in range(n3):
                total = zero
                for i in range(n2):
                    total += A2[r, i] * W2_T[signed[t], i]
                C[t, r] = total
        C_delta[:n_signed] = 0.0
        for t2 in range(n_open):
            for t in range(n_signed):
                w = W2_T[signed[t], open2[t2]]
                for r in range(P):
                    C_delta[t, r] += delta_T[t2, r] * w
        A0_lo[:] = 0.0
        A0_hi[:] = 0.0
        h1_lo[:] = 0.0
        h1_hi[:] = 0.0
        for t in range(n_signed):
            j = signed[t]
            for r in range(P):  # where the upper line is taken
                C_lo[r] = min(C[t, r], zero)
                C_hi[r] = max(C[t, r] + C_delta[t, r], zero)
                h1_lo[r] += C_lo[r] * dl1[j]
                h1_hi[r] += C_hi[r] * dl1[j]
            if gap1[j] != 0.0:
                for m in range(n_moving + 1):
                    g = gap1[j] * (w1_T[m, j] if m < n_moving else z1[b, j])
                    for r in range(P):
                        A0_lo[m, r] += C_lo[r] * g
                        A0_hi[m, r] += C_hi[r] * g
        for r in range(n3):
            lo_norm_r = zero
            hi_norm_r = zero
            for m in range(n_moving):
                lo_norm_r = _norm_step(lo_norm_r, eps[eb, m] * (A0[m, r] + A0_lo[m, r]), q)
                hi_norm_r = _norm_step(
                    hi_norm_r, eps[eb, m] * ((A0[m, r] + A0_delta[m, r]) + A0_hi[m, r]), q)
            lo_center = (b3[r] + (bias[r] - h2_lo[r]) - h1_lo[r]
                         + (A0[n_moving, r] + A0_lo[n_moving, r]))
            hi_center = (b3[r] + ((bias[r] + bias_delta[r]) - h2_hi[r]) - h1_hi[r]
                         + ((A0[n_moving, r] + A0_delta[n_moving, r]) + A0_hi[n_moving, r]))
            out[b, r] = lo_center - _norm_total(lo_norm_r, q)
            out[b, n3 + r] = hi_center + _norm_total(hi_norm_r, q)
    return 0
