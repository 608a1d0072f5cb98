"""Tolerances of the test suite, each derived from the arithmetic it allows for.

carrl.certify.rounding says why: a float rounding moves a number by at most u |x| (u = 2^-24 in
float32, 2^-53 in float64), a sum or dot product of n terms by gamma_n times the terms' magnitudes.
Three kinds of comparison appear in the tests:

- conversions and single operations of the same code (observations rounded to float32, a
  sensor error added to an observation): deterministic on every IEEE machine, off from the
  exact value by a rounding or two of the numbers involved (``float32_roundings``);
- two evaluations of a network that sum in different orders (batched against row by row, ours
  against the original implementation's): ``carrl.certify.rounding.chain_tolerance``, or for bounds
  their own rounding margins (``QBounds.margin``);
- float64 arithmetic against a float64 reference: ``gamma_n`` in float64 (~1e-14 and below).
"""

from __future__ import annotations

import numpy as np

from carrl.certify.rounding import unit_roundoff

F32 = unit_roundoff(np.float32)
"""2^-24: the relative rounding of one float32 operation."""


def float32_roundings(magnitude: float, roundings: int = 2) -> float:
    """The absolute error of ``roundings`` float32 roundings of numbers below ``magnitude``."""
    return roundings * F32 * magnitude


OBS_ROUNDING = float32_roundings(8.0)
"""Two float32 roundings of an observation below 8 (metres, m/s, radians): about 9.5e-7."""


MILP_FEASIBILITY = 1e-6
"""How far the network's value at an MILP optimum may be from the optimum: HiGHS's default
feasibility tolerances (rows 1e-7, integrality 1e-6) on the test networks' order-1 weights; the
solver's, not the CPU's, so the same on every machine."""
