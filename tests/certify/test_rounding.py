"""carrl.certify.rounding: unit roundoff, gamma_n, and the tolerances derived from them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from carrl.certify.rounding import (
    Tolerance,
    chain_tolerance,
    gamma,
    next_float,
    sum_tolerance,
    unit_roundoff,
)


def test_unit_roundoff_of_each_dtype() -> None:
    assert unit_roundoff(np.float32) == unit_roundoff(torch.float32) == 2.0**-24
    assert unit_roundoff(np.float64) == unit_roundoff(torch.float64) == 2.0**-53
    # one rounding of 1 + u/2 in float64 gives 1: u is the unit roundoff
    assert np.float64(1.0) + np.float64(2.0**-54) == 1.0
    with pytest.raises(TypeError, match="float32 or float64"):
        unit_roundoff(np.float16)


def test_gamma_bounds_the_error_of_sums_in_any_order() -> None:
    """A float32 sum of n terms, in several orders, stays within gamma_n of the exact sum."""
    rng = np.random.default_rng(0)
    for n in (10, 100, 1000):
        x = rng.normal(size=n).astype(np.float32)
        exact = float(np.sum(x.astype(np.float64)))
        magnitude = float(np.abs(x.astype(np.float64)).sum())
        for order in (x, x[::-1], np.sort(x), x[rng.permutation(n)]):
            total = np.float32(0)
            for value in order:
                total = np.float32(total + value)
            assert abs(float(total) - exact) <= gamma(n, np.float32) * magnitude
    assert gamma(0, np.float64) == 0.0
    with pytest.raises(ValueError, match="unbounded"):
        gamma(2**24, np.float32)
    with pytest.raises(ValueError, match="non-negative"):
        gamma(-1, np.float32)


def test_tolerances() -> None:
    t = sum_tolerance(100)
    assert t.rtol == pytest.approx(2 * gamma(101, np.float64)) and t.atol == 0
    assert t.allows(1.0, 1.0 + 1e-14) and not t.allows(1.0, 1.0 + 1e-12)
    absolute = sum_tolerance(10, magnitude=5.0, dtype=np.float32)
    assert absolute.atol == pytest.approx(2 * gamma(11, np.float32) * 5.0)
    chain = chain_tolerance(145, 2.0)
    assert chain.atol == pytest.approx(2 * gamma(145, np.float32) * 2.0)
    assert "gamma_145" in chain.derivation
    doubled = Tolerance(atol=1.0, rtol=0.5, derivation="x").scaled(2, "twice")
    assert (doubled.atol, doubled.rtol) == (2.0, 1.0) and "twice" in doubled.derivation
    assert Tolerance().allows(np.inf, np.inf) and not Tolerance().allows(np.inf, -np.inf)


def _specials(dtype: type) -> np.ndarray:
    info = np.finfo(dtype)
    tiny = info.smallest_subnormal
    return np.array([0.0, -0.0, tiny, -tiny, info.tiny, -info.tiny, info.max, -info.max, 1.0,
                     -1.0, 2.0, -2.0, np.nextafter(dtype(1), dtype(0))], dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("size", [5, 4096])  # below and above the integer path's threshold
def test_next_float_is_nextafter_bit_for_bit(dtype: type, size: int) -> None:
    """Zeros, denormals, binade edges, the largest floats: the same bits as np.nextafter."""
    values = (np.random.default_rng(1).standard_normal(size) * 1e3).astype(dtype)
    values[: min(size, 13)] = _specials(dtype)[: min(size, 13)]
    with np.errstate(over="ignore"):
        for down in (True, False):
            expected = np.nextafter(values, -np.inf if down else np.inf)
            got = next_float(values.reshape(-1, 1)[:, 0], down)  # a strided view works too
            assert got.dtype == values.dtype
            assert np.array_equal(got.view(np.uint8), expected.view(np.uint8))


_FLOAT32_ARRAYS = st.one_of(*(
    arrays(np.float32, st.integers(256, 600), elements=st.floats(
        width=32, allow_nan=special, allow_infinity=special)) for special in (False, True)))


@settings(max_examples=80, deadline=None)
@given(_FLOAT32_ARRAYS, st.booleans())
def test_next_float_matches_nextafter_on_any_float32_array(values: np.ndarray, down: bool) -> None:
    """Finite arrays (the integer steps) and arrays with inf and NaN (which go to nextafter):
    bits equal, NaN stays NaN."""
    with np.errstate(over="ignore", invalid="ignore"):  # nextafter warns stepping max to inf
        expected = np.nextafter(values, -np.inf if down else np.inf)
        got = next_float(values, down)
    same = got.view(np.int32) == expected.view(np.int32)
    assert (same | (np.isnan(got) & np.isnan(expected))).all()
