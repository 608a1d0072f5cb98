"""Fast-Lin and CROWN: one back-substitution (paper eq. 3-10) over a ``Relaxation`` value.

In the paper's symbols (Sec. 3, after Weng et al. 2018): an ``m``-layer network computes
``z^(k) = W^(k) a^(k-1) + b^(k)`` with ``a^(0) = s`` and ``a^(k) = relu(z^(k))``; ``Q = z^(m)``.
Layer by layer, the pre-activation bounds ``l^(k) <= z^(k) <= u^(k)`` give each ReLU two lines
(eq. 2): ``alpha z <= relu(z) <= D (z - l)`` with ``D = u / (u - l)`` on an undecided neuron
(``l < 0 < u``), 1 on an active one and 0 on an inactive one. A ``Relaxation`` is the rule for
``alpha``: Fast-Lin takes ``alpha = D`` (the paper's), CROWN (Zhang et al. 2018, our extension)
``alpha = 1`` if ``u > -l`` else 0; one transform serves both, as jax_verify's backward CROWN
makes Fast-Lin and CROWN two relaxers. Back-substitution from a layer down to the input gives
``A^(k-1) = A^(k) W^(k) D^(k-1)``, the intercepts ``A^(k) (b^(k) - H^(k))`` (``H`` = ``l`` where
the upper line was used) and the closed form of eq. 10 over the ball,
``Q_L = -||eps o A^(0)||_q + A^(0) s_adv + b^(m) + sum_k A^(k)(b^(k) - H^(k))``
(``carrl.certify.ball.dual_norm_term``). Upper bounds are the lower bounds of the negated rows.

All actions and all balls of a batch are bounded in one pass; the only Python loops run over
layers.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from carrl.certify.ball import Ball, dual_norm_term
from carrl.certify.fused import RULES, faster, two_hidden_bounds
from carrl.certify.kernel import (
    Kernel,
    LayerInput,
    QBounds,
    check_finite,
    layer_input,
    layer_overflow,
    matvec,
    run,
)
from carrl.certify.network import LARGE_BATCH, PreparedNet, prepare

__all__ = ["CROWN", "FAST_LIN", "RELAXATIONS", "Relaxation", "crown", "fast_lin",
           "layer_bounds", "relaxation_bounds", "relaxation_kernel"]


@dataclass(frozen=True)
class Relaxation:
    """A ReLU relaxation: its name and the rule for the lower line's slope ``alpha``.

    ``lower_slope(l, u, D)`` returns ``alpha`` (any value in [0, 1] is sound); ``shares_lines``
    says ``alpha = D`` everywhere, so the lower and upper bounds of a row share one ``A`` (the
    kernel then bounds the rows of ``W^(k)`` both ways at once). ``compiled`` names the same rule
    in ``carrl.certify.fused.RULES``, whose compiled kernel then bounds networks with two hidden
    layers where it is the faster (``fused.faster``); None for a rule only ``lower_slope`` states
    (the numpy transform runs it).
    """

    name: str
    label: str
    lower_slope: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    shares_lines: bool = False
    compiled: str | None = None

    def __post_init__(self) -> None:
        if self.compiled is not None and self.compiled not in RULES:
            raise ValueError(f"compiled={self.compiled!r} names no rule of the compiled kernel; "
                             f"expected one of {RULES} or None")


FAST_LIN = Relaxation("fast-lin", "Fast-Lin", lambda lower, upper, D: D, shares_lines=True,
                      compiled="chord")
"""The paper's relaxation: both lines have the chord's slope ``u / (u - l)``."""
CROWN = Relaxation("crown", "CROWN",
                   lambda lower, upper, D: (upper > -lower).astype(D.dtype), compiled="adaptive")
"""Ours: the lower slope 1 if ``u > -l`` else 0 (also 1 on active and 0 on inactive neurons).

``u > -l`` is ``u + l > 0`` exactly (a rounded sum has the exact sum's sign), in one call fewer.
"""
RELAXATIONS = {r.name: r for r in (FAST_LIN, CROWN)}
"""The relaxations by name."""


# --------------------------------------------------------------------------------- linear bounds
_TINY = {t: np.finfo(t).tiny for t in (np.float32, np.float64)}  # finfo costs microseconds


@functools.lru_cache(maxsize=16)
def _filled(shape: tuple[int, ...], dtype: np.dtype, value: float) -> np.ndarray:
    """A read-only array of ``value``.

    numpy's ``maximum`` and ``minimum`` against an array of the same shape run two to four
    times faster than against a scalar (numpy 2.4, both at batch 1 and on large arrays). Zeros
    come from ``calloc``: the pages are never written, so the large ones cost no memory.
    """
    return _read_only(np.zeros(shape, dtype) if value == 0 else np.full(shape, value, dtype))


def _positive_part(a: np.ndarray) -> np.ndarray:
    return np.maximum(a, _filled(a.shape, a.dtype, 0.0))


def _negative_part(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    return np.minimum(a, _filled(a.shape, a.dtype, 0.0), out=out)


@dataclass(frozen=True, eq=False)
class _Relu:
    """One layer's ReLU lines on ``[l, u]`` (eq. 2): ``alpha z <= relu(z) <= D (z - l)``.

    Arrays are ``(B, n_k)``. On active neurons ``D = alpha = 1`` and on inactive ones 0, so one
    formula covers all three cases; ``l_neg = min(l, 0)`` is the ``l`` of ``H`` (it is 0 where a
    neuron is active; where inactive ``D = 0`` removes it).
    """

    D: np.ndarray  # upper slope u / (u - l) (paper: D^(k))
    alpha: np.ndarray  # lower slope: D (Fast-Lin) or 0/1 (CROWN)
    gap: np.ndarray | None  # D - alpha; None when alpha is D
    l_neg: np.ndarray


def _relax(lower: np.ndarray, upper: np.ndarray, relaxation: Relaxation, k: int) -> _Relu:
    u_pos = _positive_part(upper)
    l_neg = _negative_part(lower)
    width = u_pos - l_neg
    # also False for NaN; the ufunc's reduce costs a microsecond less than the method at batch 1
    if not np.maximum.reduce(width, axis=None) < math.inf:
        raise layer_overflow(k, width.dtype)
    # u / (u - l): 1 where l >= 0 (l_neg = 0), 0 where u <= 0; 0/0 only if l = u = 0 (relu = 0).
    D = u_pos / np.maximum(width, _filled(width.shape, width.dtype, _TINY[width.dtype.type]))
    if relaxation.shares_lines:
        return _Relu(D, D, None, l_neg)
    alpha = relaxation.lower_slope(lower, upper, D)
    return _Relu(D, alpha, D - alpha, l_neg)


@dataclass(eq=False)
class _Rows:
    """Linear bounds ``c a^(j) + lower_const`` (and, Fast-Lin only, ``+ upper_const``) in progress.

    ``c``: the coefficients of the current layer's input, ``(n_rows, n_j)`` before the first step
    (the rows of ``W^(k)``, read-only, the same for every ball), ``(B, n_rows, n_j)`` after it
    (made by the previous step: a step may overwrite it, which saves batch-sized allocations).
    """

    c: np.ndarray
    lower_const: np.ndarray
    upper_const: np.ndarray | None
    neg: np.ndarray | None = None  # c- while c is the fixed rows (made once per snapshot)

    def add(self, lower: np.ndarray, upper: np.ndarray | None = None) -> None:
        """Add to the constants (``upper`` defaults to ``lower``)."""
        self.lower_const = self.lower_const + lower
        if self.upper_const is not None:
            self.upper_const = self.upper_const + (lower if upper is None else upper)


# Products of a layer's rows with the next weights (``_fixed_rows``) larger than this many
# numbers are not kept; those layers take the batch-sized path of ``_substitute``.
_FIXED_ENTRIES = 1 << 22


@dataclass(frozen=True, eq=False)
class _FixedRows:
    """The rows ``c`` of ``W^(k)`` (or ``[W^(k); -W^(k)]``) and their products with ``W^(k-1)``.

    ``rows_T``: Fast-Lin's ``c``, ``c+``, ``c-`` transposed (``(n_j, R)`` each), or CROWN's
    ``[c+, c-]`` transposed (``(2 n_j, R)``); ``K``: ``c o W^(j)`` (Fast-Lin, ``(n_j,
    R, n_{j-1})``) or, for CROWN's ``c = [W^(k); -W^(k)]``, ``[W^(k) o W^(j); |W^(k)| o W^(j)] /
    2`` (``(2 n_j, R / 2, n_{j-1})``), with ``(c o W)[i, r, :] = c[r, i] W[i, :]``.
    """

    rows_T: tuple[np.ndarray, ...]
    K: np.ndarray

    @property
    def R(self) -> int:
        """The number of rows ``c``."""
        return self.rows_T[0].shape[1]

    def flat(self, net: PreparedNet, key: tuple, columns: np.ndarray | None) -> np.ndarray:
        """``K`` as ``(len(K), R n)`` over the moving ``columns`` (made once per columns)."""
        if columns is None:
            return self.K.reshape(len(self.K), -1)
        return net.derived((*key, columns.tobytes()), lambda: _read_only(
            self.K[:, :, columns].reshape(len(self.K), -1)))


def _read_only(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


def _fixed_rows(net: PreparedNet, k: int, shared: bool) -> _FixedRows | None:
    """``_FixedRows`` of layer ``k`` (made once per snapshot), or None where they are too large."""
    c = net.W[k] if shared else net.W_both[k]
    nxt = net.W[k - 1]
    if c.size * nxt.shape[1] > _FIXED_ENTRIES:  # the entries of K
        return None

    def make() -> _FixedRows:
        def outer(part: np.ndarray) -> np.ndarray:
            return part.T[:, :, None] * nxt[:, None, :]

        pos, neg = np.maximum(c, 0), np.minimum(c, 0)
        if shared:
            parts, K = (c, pos, neg), outer(c)
        else:
            half = net.W[k] / 2  # exact: a power of two
            parts = (np.concatenate([pos, neg], axis=1),)
            K = np.concatenate([outer(half), outer(np.abs(half))])
        return _FixedRows(tuple(_read_only(a.T) for a in parts), _read_only(K))

    return net.derived(("fixed rows", k, shared), make)


def _substitute_fixed(rows: _Rows, r: _Relu, fixed: _FixedRows, flat_K: np.ndarray,
                      nxt_const: np.ndarray) -> None:
    """``_substitute`` for the first step, where ``c`` is ``W^(k)``'s rows: matrix products.

    ``A^(j) W^(j) = (c+ diag(alpha) + c- diag(D)) W^(j)`` with the products of the rows and
    ``W^(j)`` made once per snapshot (``flat_K``, over the moving columns where the next weights
    are ``W^(1)``'s), so no batch-sized ``A^(j)`` is formed. Fast-Lin: ``D (c o W^(j))``.
    CROWN's rows are ``c = [W; -W]`` (``W = W^(k)``), and ``c+ alpha + c- D = c (alpha + D) / 2 +
    |c| (alpha - D) / 2``, so with ``P = (alpha + D) (W o W^(j)) / 2`` and ``Q = (alpha - D)
    (|W| o W^(j)) / 2`` the rows of ``W`` get ``Q + P`` and those of ``-W`` get ``Q - P``: two
    products of half the size of ``[alpha | D] [c+ o W^(j); c- o W^(j)]``. Each term still
    lies within ``|c| |W^(j)|`` (``(|alpha + D| + |alpha - D|) / 2 = max(alpha, D) <= 1``) and
    takes three roundings besides its dot product (the slopes' sum, ``c o W^(j)``, ``Q + P``),
    as ``carrl.certify.kernel.rounding_margin`` counts. The constants are products of the
    batch's slopes with the fixed rows: CROWN's ``c+ alpha b + c- D (b - l)`` in one product
    ``([alpha | D] o [b | b - l]) [c+; c-]``.
    """
    (batch, n), R = r.D.shape, fixed.R
    if rows.upper_const is not None:  # Fast-Lin: lower and upper share A^(j) = c diag(D)
        c_T, pos_T, neg_T = fixed.rows_T
        d_l = r.D * r.l_neg  # D l: the upper line's intercept is -D l (>= 0)
        a_b = (r.D * nxt_const) @ c_T
        rows.lower_const = rows.lower_const + (a_b - d_l @ neg_T)  # - c- (D l)
        rows.upper_const = rows.upper_const + (a_b - d_l @ pos_T)  # - c+ (D l)
        rows.c = (r.D @ flat_K).reshape(batch, R, -1)
        return
    (signs_T,) = fixed.rows_T
    lines = np.empty((batch, 2 * n), r.D.dtype)  # [alpha b | D (b - l)], made in place
    np.multiply(r.alpha, nxt_const, out=lines[:, :n])
    np.subtract(nxt_const, r.l_neg, out=lines[:, n:])
    np.multiply(r.D, lines[:, n:], out=lines[:, n:])
    rows.lower_const = rows.lower_const + lines @ signs_T
    P = (r.alpha + r.D) @ flat_K[:n]
    Q = (r.alpha - r.D) @ flat_K[n:]
    halves = np.empty((batch, 2, P.shape[1]), P.dtype)  # the rows of W, then those of -W
    np.add(Q, P, out=halves[:, 0])
    np.subtract(Q, P, out=halves[:, 1])
    rows.c = halves.reshape(batch, R, -1)


def _substitute(rows: _Rows, r: _Relu, nxt: np.ndarray, nxt_const: np.ndarray) -> None:
    """Replace ``a^(j) = relu(z^(j))`` by its lines, then ``z^(j)`` by ``nxt a^(j-1) + nxt_const``.

    For a lower bound each entry takes the lower line where its coefficient is >= 0 and the upper
    one where it is < 0: ``A^(j) = c+ alpha + c- D = c alpha + c- (D - alpha)``, and the upper
    line's intercept gives ``-A^(j) H^(j) = -c- (D l)``. Then ``c <- A^(j) W^(j)`` (the paper's
    ``A^(j-1) = A^(j) W^(j) D^(j-1)`` one step on) and ``const += A^(j) b^(j)``. With
    ``upper_const`` (Fast-Lin, where ``alpha = D``), the upper bound of the same rows shares
    ``A^(j)`` and takes the intercept where the coefficient is > 0: ``-c+ (D l)``.
    """
    if len(r.D) == 1:
        _substitute_one(rows, r, nxt, nxt_const)
        return
    d_l = r.D * r.l_neg  # D l: the upper line's intercept is -D l (>= 0)
    if nxt.shape[-1] < rows.c.shape[-2] and len(d_l) >= LARGE_BATCH:
        _substitute_into_narrow(rows, r, nxt, nxt_const, d_l)
        return
    c = rows.c
    owned = c.ndim == 3
    neg = _negative_part(c) if rows.neg is None or owned else rows.neg  # c-
    h = matvec(neg, d_l)  # c- (D l) = A^(j) H^(j) of the lower bound
    if rows.upper_const is not None:
        rows.upper_const = rows.upper_const - (matvec(c, d_l) - h)  # c+ (D l) = c (D l) - c- (D l)
    rows.lower_const = rows.lower_const - h
    if not owned:  # A^(j) b^(j) through the fixed rows: no pass over a batch-sized A
        a_b = (r.alpha * nxt_const) @ c.T
        if r.gap is not None:
            a_b += (r.gap * nxt_const) @ neg.T
    A = np.multiply(c, r.alpha[:, None, :], out=c if owned else None)  # A^(j) = c alpha ...
    spare = neg if owned else None  # a batch-sized array of ours, free once A is made
    if r.gap is not None:  # ... + c- (D - alpha)
        spare = np.multiply(neg, r.gap[:, None, :], out=spare)
        A += spare
    if owned:
        a_b = matvec(A, nxt_const)
    rows.add(a_b)  # A^(j) (b^(j) - H^(j)): the H part is done above
    if spare is not None and spare.shape[-1] == nxt.shape[-1]:
        rows.c = np.matmul(A, nxt, out=spare)  # fewer fresh batch-sized arrays: page faults
    else:
        rows.c = A @ nxt


def _substitute_one(rows: _Rows, r: _Relu, nxt: np.ndarray, nxt_const: np.ndarray) -> None:
    """``_substitute`` for one ball in 2-D arrays: fewer and cheaper numpy calls.

    At batch 1 each numpy call costs microseconds and broadcasting over a ``(1, R, n)`` array
    costs two to four times a 2-D one; the CARRL policy bounds one observation per step. The
    arithmetic is that of ``_substitute`` on rows of its own (``A^(j)`` formed, then ``A^(j)
    b^(j)`` and ``A^(j) W^(j)``), also where ``c`` is the fixed rows: the same roundings per term
    (``carrl.certify.kernel.rounding_margin``).
    """
    owned = rows.c.ndim == 3
    c = rows.c.reshape(rows.c.shape[-2:])  # (R, n): the fixed rows or this ball's
    alpha, D, const = r.alpha[0], r.D[0], nxt_const.reshape(-1)
    d_l = D * r.l_neg[0]  # D l: the upper line's intercept is -D l (>= 0)
    neg = _negative_part(c) if rows.neg is None or owned else rows.neg  # c-
    h = neg @ d_l  # c- (D l) = A^(j) H^(j) of the lower bound
    if rows.upper_const is not None:  # c+ (D l) = c (D l) - c- (D l)
        rows.upper_const = rows.upper_const - (c @ d_l - h)
    rows.lower_const = rows.lower_const - h
    A = c * alpha  # A^(j) = c alpha + c- (D - alpha)
    if r.gap is not None:
        A += neg * r.gap[0]
    rows.add(A @ const)  # A^(j) (b^(j) - H^(j)): the H part is done above
    rows.c = (A @ nxt)[None]


def _substitute_into_narrow(
    rows: _Rows, r: _Relu, nxt: np.ndarray, nxt_const: np.ndarray, d_l: np.ndarray
) -> None:
    """``_substitute`` onto an ``nxt`` with fewer columns than there are rows: same numbers.

    This is the last step onto the moving inputs (``W^(1)``'s columns with ``eps > 0``). Forming
    ``A^(j)`` would write a ``(B, n_rows, n_j)`` array only to multiply it by ``(n_j, n_moving)``;
    scaling ``nxt``'s rows instead, ``(c diag(alpha)) nxt = c (alpha nxt)``, writes ``(B, n_j,
    n_moving)``. The constants ride along as extra columns of the same products.
    """
    c = rows.c
    batch, (n_j, width) = len(d_l), nxt.shape
    nxt_T = np.ascontiguousarray(nxt.T)  # a contiguous operand: the products below run faster
    # the right sides, as rows: alpha [nxt | nxt_const] (Fast-Lin: and D l, for c+ (D l) = c (D l)
    # - c- (D l)), then (D - alpha) [nxt | nxt_const] (CROWN) and D l, made in place in one array
    n_lines = width + 1 + (rows.upper_const is not None)
    right = np.empty((batch, n_lines + (0 if r.gap is None else width + 1) + 1, n_j), d_l.dtype)
    for start, slope in ((0, r.alpha), (n_lines, r.gap)):
        if slope is not None:
            np.multiply(nxt_T, slope[:, None, :], out=right[:, start:start + width])
            np.multiply(nxt_const, slope, out=right[:, start + width])
    right[:, -1] = d_l
    if rows.upper_const is not None:
        right[:, width + 1] = d_l
    lines, neg_right = right[:, :n_lines], right[:, n_lines:]
    # the products come as (B, columns, rows): the sums below then run over contiguous rows
    out = _times_rows(lines, c)  # alpha [nxt | nxt_const | D l] c^T
    if c.ndim == 2 and rows.neg is not None:
        neg = rows.neg
    else:  # c-, in place where c is ours
        neg = _negative_part(c, out=c if c.ndim == 3 else None)
    neg_out = _times_rows(neg_right, neg)  # [(D - alpha) nxt | (D - alpha) nxt_const | D l] c-^T
    h = neg_out[:, -1]  # c- (D l) = A^(j) H^(j) of the lower bound
    if r.gap is not None:
        both = out[:, : width + 1] + neg_out[:, : width + 1]
        new_c, a_b = both[:, :width], both[:, width]
    else:
        new_c, a_b = out[:, :width], out[:, width]
    rows.add(a_b - h, None if rows.upper_const is None else a_b - (out[:, width + 1] - h))
    rows.c = new_c.mT  # (B, rows, columns), a view


def _times_rows(right: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``right @ c^T`` per ball: ``right`` ``(B, w, n)``, ``c`` ``(R, n)`` or ``(B, R, n)``.

    Returns ``(B, w, R)``; fixed rows ``c`` meet the whole batch in one matrix product.
    """
    if c.ndim == 3:
        return right @ c.mT
    batch, w, n = right.shape
    return (right.reshape(batch * w, n) @ c.T).reshape(batch, w, -1)


def _back_substitute(
    net: PreparedNet, x: LayerInput, relus: list[_Relu | None], k: int, relaxation: Relaxation
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``z^(k)`` (``(B, n_k)`` each), ``k >= 2``: paper eq. 3 and 10.

    Starts from ``z^(k) = W^(k) a^(k-1) + b^(k)`` (``A^(k) = 1``) and substitutes the layers
    ``k-1, ..., 1`` (``_substitute``). The last step substitutes ``z^(1) = W^(1) s + b^(1)``
    with the constant ``W^(1) s_adv + b^(1)``, so the constant ends as ``A^(0) s_adv + b^(k) +
    sum_j A^(j) (b^(j) - H^(j))`` and the coefficients as ``A^(0)`` (its moving columns); the
    closed form over the ball then subtracts ``||eps o A^(0)||_q``. Fast-Lin bounds the rows of
    ``W^(k)`` both ways with one ``A``; CROWN's lower and upper lines differ per sign, so it
    lower-bounds the rows ``[W^(k); -W^(k)]`` and negates the second half.
    """
    shared = relaxation.shares_lines
    # A^(k) = 1: the rows of W^(k) are the coefficients of a^(k-1), b^(k) the constant
    if shared:
        rows = _Rows(net.W[k], net.b[k], net.b[k])
    else:
        rows = _Rows(net.W_both[k], net.b_both[k], None)
    rows.neg = net.derived(("negative rows", k, shared), lambda: _read_only(np.minimum(rows.c, 0)))
    for j in range(k - 1, 0, -1):  # A^(j) from A^(j+1) W^(j+1), constant += A^(j)(b^(j) - H^(j))
        relu = relus[j]
        assert relu is not None
        # z^(1) = W^(1) s + b^(1): A^(1) b^(1) + A^(0) s_adv = A^(1) z^(1)(s_adv)
        nxt, nxt_const = (x.w1, x.z1) if j == 1 else (net.W[j], net.b[j])
        # at small batches reading the products costs more than forming A^(j)
        fixed = _fixed_rows(net, k, shared) if j == k - 1 and x.batch >= LARGE_BATCH else None
        if fixed is not None:
            flat_K = fixed.flat(net, ("flat fixed rows", k, shared), x.columns if j == 1 else None)
            _substitute_fixed(rows, relu, fixed, flat_K, nxt_const)
        else:
            _substitute(rows, relu, nxt, nxt_const)
    # eq. 10: Q_L = -||eps o A^(0)||_q + [A^(0) s_adv + b^(m) + sum_j A^(j)(b^(j) - H^(j))]
    norm = dual_norm_term(rows.c, x.eps, x.q)  # rows.c = A^(0) (its moving columns)
    lower = rows.lower_const - norm
    if shared:
        assert rows.upper_const is not None
        return lower, rows.upper_const + norm
    n = net.W[k].shape[0]
    return lower[:, :n], -lower[:, n:]


def _linear_bounds(
    net: PreparedNet, x: LayerInput, relaxation: Relaxation
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(l^(k), u^(k)) for k = 1..m]``: every layer's bounds from the relaxed layers below."""
    bounds = [(x.z1 - x.radius1, x.z1 + x.radius1)]
    relus: list[_Relu | None] = [None]
    for k in range(2, net.depth + 1):
        relus.append(_relax(*bounds[-1], relaxation, k - 1))
        bounds.append(_back_substitute(net, x, relus, k, relaxation))
    return bounds


def relaxation_kernel(relaxation: Relaxation, compiled: bool = True) -> Kernel:
    """The kernel of ``relaxation``: the last layer's bounds of ``_linear_bounds``.

    Networks with two hidden layers (every shipped one) take the compiled kernel
    (``carrl.certify.fused``), which computes the same bounds in another order, where the
    relaxation names its rule there (``Relaxation.compiled``) and the kernel was measured the
    faster (``carrl.certify.fused.faster``: CROWN at every batch, Fast-Lin at small batches, on
    all but large nets such as MinAtar's; ``benchmarks/bench_bounds.py`` times both).

    :param relaxation: the ReLU relaxation (``FAST_LIN``, ``CROWN``, ...).
    :param compiled: False runs the numpy transform on every network (the reference the
        compiled kernel is tested against, and the benchmark's baseline).
    """
    rule = relaxation.compiled if compiled else None

    def kernel(prepared: PreparedNet, x: LayerInput) -> tuple[np.ndarray, np.ndarray]:
        if rule is not None and faster(prepared, x.batch, relaxation.shares_lines):
            return two_hidden_bounds(prepared, x, rule)
        return _linear_bounds(prepared, x, relaxation)[-1]

    return kernel


def relaxation_bounds(relaxation: Relaxation, net: Any, ball: Ball,
                      dtype: Any = None) -> QBounds:
    """Bounds of every Q-value over ``ball`` by ``relaxation``'s back-substitution.

    :param relaxation: ``FAST_LIN`` or ``CROWN`` (or any ``Relaxation``).
    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set.
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the net's).
    """
    return run(net, ball, relaxation_kernel(relaxation), relaxation.label, dtype)


def fast_lin(net: Any, ball: Ball, dtype: Any = None) -> QBounds:
    """Fast-Lin (the paper's relaxation): one slope ``u / (u - l)`` for both ReLU lines.

    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set.
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the net's).
    """
    return relaxation_bounds(FAST_LIN, net, ball, dtype)


def crown(net: Any, ball: Ball, dtype: Any = None) -> QBounds:
    """CROWN (an extension of ours): Fast-Lin's upper line, lower slope 1 if ``u > -l`` else 0.

    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set.
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the net's).
    """
    return relaxation_bounds(CROWN, net, ball, dtype)


def layer_bounds(
    net: Any, ball: Ball, method: str = "crown"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(l^(k), u^(k))]`` for ``k = 1..m`` (numpy, the net's dtype) of Fast-Lin or CROWN.

    The pre-activation bounds the relaxations are built on; the exact MILP uses them as big-M.

    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set.
    :param method: a relaxation's name (``RELAXATIONS``).
    """
    if method not in RELAXATIONS:
        raise ValueError(f"unknown method {method!r} for layer bounds; expected one of "
                         f"{tuple(RELAXATIONS)}")
    net = prepare(net)
    bounds = _linear_bounds(net, layer_input(net, ball), RELAXATIONS[method])
    for k, (lo, hi) in enumerate(bounds, start=1):
        check_finite(lo, hi, f"layer {k}")
    return bounds
