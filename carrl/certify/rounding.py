"""Floating-point rounding: how far a computed number can be from the exact one, in one place.

Every tolerance of a comparison in carrl, and every rounding margin its certified bounds include,
is derived from one fact of floating-point arithmetic (Higham, *Accuracy and Stability of
Numerical Algorithms*, 2nd ed., Sec. 2.2 and 3.1). Each operation rounds to nearest with a
relative error of at most the unit roundoff ``u`` (``2^-24`` in float32, ``2^-53`` in float64),
so a sum or dot product of ``n`` terms, *in any order*, is off by at most

    |fl(x . y) - x . y| <= gamma_n |x| . |y|,      gamma_n = n u / (1 - n u),

that is, ``n u`` relative to the sum of the terms' magnitudes (not to the result, which can be
much smaller when terms cancel). Two machines differ in the order of their sums (a batched
matrix product and a row-by-row one sum in different orders; another CPU's SIMD width changes
the order again), never in this bound: a number recomputed on another machine is within twice
the bound of the shipped one, and a comparison that allows more than that hides errors while one
that allows less fails on honest hardware.

For a ReLU network of ``m`` layers with fan-ins ``n_k`` the magnitudes of every dot product are
bounded by the network with absolute weights applied to the absolute input,
``mu = |W_m| (... (|W_1| |s| + |b_1|) ...) + |b_m|`` (``carrl.certify.PreparedNet.magnitude``),
and the chain adds ``N = sum_k (n_{k-1} + 1)`` roundings, so a forward pass is within
``gamma_N mu`` of the exact Q-values; ``carrl.certify`` derives the margin of its bounds the same
way. These bounds are worst cases: measured errors are one to three orders of magnitude smaller
(the signs of rounding errors mostly cancel), so they are safe to compare with, and in float64
they are also small enough to decide with.

Through a deep float32 network the worst case becomes useless: carried through ``|W|`` at every
layer it grows with the product of the layers' absolute row sums (on GA3C-CADRL's three
256-unit layers it allows errors of order 1 in the logits). Comparisons of float32 network
*outputs* (another machine's, TensorFlow's) therefore use the customary first-order estimate
(``chain_tolerance``): ``N u |y|``, ``N`` the number of roundings along the longest chain of dot
products and ``|y|`` the scale of the outputs, twice for two evaluations. It is what "the relative
error of a dot product of length n is about n u" gives for a chain, without amplification; the
measured differences lie 10-100 times below it, and wrong code misses it by orders of magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["EXACT", "Tolerance", "chain_tolerance", "gamma", "next_float", "sum_tolerance",
           "unit_roundoff"]

_UNIT_ROUNDOFF = {np.dtype(np.float32): 2.0**-24, np.dtype(np.float64): 2.0**-53}
_TORCH = {torch.float32: np.dtype(np.float32), torch.float64: np.dtype(np.float64)}


def unit_roundoff(dtype: Any) -> float:
    """``u`` of a float32 or float64 dtype (numpy or torch): ``2^-24`` or ``2^-53``.

    :param dtype: ``np.float32``/``np.float64``, their ``np.dtype``, or ``torch.float32/64``.
    """
    key = _TORCH.get(dtype) if isinstance(dtype, torch.dtype) else None
    if key is None:
        try:
            key = np.dtype(dtype)
        except TypeError:
            raise TypeError(f"dtype must be a float32 or float64 dtype, got {dtype!r}") from None
    if key not in _UNIT_ROUNDOFF:
        raise TypeError(f"dtype must be float32 or float64, got {key}")
    return _UNIT_ROUNDOFF[key]


def gamma(n: int, dtype: Any) -> float:
    """``gamma_n = n u / (1 - n u)``: the relative error bound of an ``n``-term sum or dot product.

    :param n: the number of roundings (terms of the sum), ``>= 0``.
    :param dtype: the arithmetic's dtype (see ``unit_roundoff``).
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    nu = int(n) * unit_roundoff(dtype)
    if nu >= 1:
        raise ValueError(f"gamma_{n} is unbounded in {dtype}: n u = {nu} >= 1")
    return nu / (1 - nu)


# Arrays of at least this many numbers take next_float's integer steps (below it numpy's call
# overhead, a microsecond per operation, outweighs libm's per-element cost).
_INTEGER_STEPS_FROM = 256
_BITS = {np.dtype(np.float32): np.int32, np.dtype(np.float64): np.int64}


def _from_zero(dtype: np.dtype, down: bool) -> Any:
    """The bits of the smallest denormal on the step's side of zero: where a zero steps to."""
    tiny = np.finfo(dtype).smallest_subnormal
    return np.array(-tiny if down else tiny, dtype).view(_BITS[dtype])[()]


_FROM_ZERO = {(dtype, down): _from_zero(dtype, down) for dtype in _BITS for down in (True, False)}


def next_float(values: np.ndarray, down: bool) -> np.ndarray:
    """``np.nextafter(values, -inf if down else inf)``, bit for bit: one float outward.

    numpy's ``nextafter`` calls libm once per number: 0.2 ms for a ``(1024, 11)`` array on a 2 GHz
    Xeon, and the outward rounding of a batch's bounds takes two, a sixth of IBP's time. Large
    finite float arrays instead step their bit patterns as integers: the patterns of floats of
    one sign are ordered like the floats' magnitudes, so ``+-1`` on them is one float towards or
    away from zero. A zero (of either sign) steps to the smallest denormal on the step's side;
    arrays with anything not finite go to ``nextafter``.

    :param values: a float array.
    :param down: towards ``-inf`` (else ``+inf``).
    """
    values = np.asarray(values)
    bits_type = _BITS.get(values.dtype)
    if bits_type is None or values.size < _INTEGER_STEPS_FROM or not np.isfinite(values).all():
        return np.nextafter(values, -np.inf if down else np.inf)
    bits = values.view(bits_type)
    away = (bits >> (8 * values.itemsize - 1)) | 1  # +1 where the sign bit is clear, else -1
    out = bits - away if down else bits + away
    np.copyto(out, _FROM_ZERO[values.dtype, down], where=values == 0)
    return out.view(values.dtype)


@dataclass(frozen=True)
class Tolerance:
    """How far a recomputed value may be from the shipped one: ``atol + rtol * |shipped|``.

    ``derivation`` says in one line where the numbers come from (shown in mismatch reports).
    """

    atol: float = 0.0
    rtol: float = 0.0
    derivation: str = ""

    def __post_init__(self) -> None:
        for name in ("atol", "rtol"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    def allows(self, shipped: Any, recomputed: Any) -> np.ndarray:
        """Bool array: whether each recomputed value is within the tolerance (NaN equals NaN).

        :param shipped: the stored values (any array-like of floats).
        :param recomputed: the recomputed values, same shape.
        """
        a = np.asarray(shipped, dtype=np.float64)
        b = np.asarray(recomputed, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            close = np.abs(a - b) <= self.atol + self.rtol * np.abs(a)
        same_special = (np.isnan(a) & np.isnan(b)) | ((a == b) & ~np.isfinite(a))
        return close | same_special

    def scaled(self, factor: float, why: str) -> Tolerance:
        """This tolerance times ``factor`` (e.g. 2 for two independent evaluations).

        :param factor: the multiplier of both ``atol`` and ``rtol``.
        :param why: the reason, prefixed to the derivation text.
        """
        return Tolerance(self.atol * factor, self.rtol * factor,
                         f"{why}: {factor:g} x ({self.derivation})")


EXACT = Tolerance(0.0, 0.0, "exact: discrete, or an exact function of discrete values")
"""Discrete values (and floats computed exactly from them) must be equal."""


def sum_tolerance(n: int, magnitude: float = 0.0, dtype: Any = np.float64,
                  what: str = "a sum") -> Tolerance:
    """The tolerance of ``n``-term sums (means, sums of rewards) in ``dtype``, evaluated twice.

    Each evaluation is within ``gamma_n`` of the exact value relative to the terms' magnitudes;
    two evaluations (the shipped and the recomputed one) within twice that. ``magnitude``: a
    bound on the sum of the terms' magnitudes (an absolute tolerance); without it the bound is
    relative to the value (right when every term has the same sign).

    :param n: number of terms (roundings) per value.
    :param magnitude: bound on ``sum |term|``; 0 for a relative tolerance.
    :param dtype: the arithmetic's dtype.
    :param what: what is summed, for the derivation text.
    """
    g = 2 * gamma(int(n) + 1, dtype)
    name = np.dtype(_TORCH.get(dtype, dtype)).name if not isinstance(dtype, torch.dtype) else \
        _TORCH[dtype].name
    if magnitude:
        return Tolerance(atol=g * float(magnitude), derivation=(
            f"{what}: 2 gamma_{n + 1} ({name}) x {magnitude:g} (bound on the terms' magnitudes)"))
    return Tolerance(rtol=g, derivation=f"{what}: 2 gamma_{n + 1} ({name}) relative")


def chain_tolerance(n: int, scale: float, dtype: Any = np.float32, evaluations: int = 2,
                    what: str = "network outputs") -> Tolerance:
    """The first-order tolerance of outputs of scale ``scale`` after ``n`` chained roundings.

    ``evaluations * gamma_n * scale`` (module docstring): for comparing two evaluations of the
    same float32 network that sum in different orders.

    :param n: roundings along the longest chain of dot products (sum of the fan-ins + biases).
    :param scale: the outputs' magnitude (e.g. the largest ``|output|`` of the batch).
    :param dtype: the arithmetic's dtype.
    :param evaluations: how many evaluations differ from the exact value (2: shipped and
        recomputed).
    :param what: what is compared, for the derivation text.
    """
    atol = evaluations * gamma(int(n), dtype) * float(scale)
    return Tolerance(atol=atol, derivation=(
        f"{what}: {evaluations} x gamma_{n} x scale {float(scale):.3g} = {atol:.2g} (first order)"))
