"""The per-row reference of IBP, Fast-Lin and CROWN (see tests/certify/test_reference.py).

Written from the paper's formulas in float64 with plain loops over neurons and rows, sharing
nothing with ``carrl.certify`` but the weights; the MLP and conv tests compare the kernels to it.
"""

from __future__ import annotations

import math

import numpy as np

INF = math.inf


def dual_norm(v: np.ndarray, p: float) -> float:
    """``||v||_q`` with ``1/p + 1/q = 1``."""
    if p == INF:
        return float(sum(abs(x) for x in v))
    if p == 1:
        return float(max(abs(x) for x in v))
    return math.sqrt(sum(x * x for x in v))


def first_layer(layers, s_adv, eps, p):
    w, b = layers[0]
    center = [float(w[r] @ s_adv + b[r]) for r in range(len(b))]
    radius = [dual_norm(eps * w[r], p) for r in range(len(b))]
    pairs = list(zip(center, radius, strict=True))
    return [c - d for c, d in pairs], [c + d for c, d in pairs]


def ref_ibp(layers, s_adv, eps, p):
    """Interval arithmetic: exact first layer, then each weight meets the end of the box that
    minimises (maximises) its product."""
    lo, hi = first_layer(layers, s_adv, eps, p)
    for w, b in layers[1:]:
        a_lo = [max(x, 0.0) for x in lo]
        a_hi = [max(x, 0.0) for x in hi]
        new_lo, new_hi = [], []
        for r in range(len(b)):
            low = high = float(b[r])
            for i in range(len(a_lo)):
                if w[r, i] >= 0:
                    low += w[r, i] * a_lo[i]
                    high += w[r, i] * a_hi[i]
                else:
                    low += w[r, i] * a_hi[i]
                    high += w[r, i] * a_lo[i]
            new_lo.append(low)
            new_hi.append(high)
        lo, hi = new_lo, new_hi
    return np.array(lo), np.array(hi)


def relu_lines(lo: float, up: float, method: str) -> tuple[float, float, float]:
    """``(lower slope, upper slope D, upper intercept t)`` on ``[lo, up]``:
    ``lower z <= relu(z) <= D z + t``."""
    if lo >= 0:  # active
        return 1.0, 1.0, 0.0
    if up <= 0:  # inactive
        return 0.0, 0.0, 0.0
    d = up / (up - lo)  # undecided: upper line D (z - l)
    if method == "fast-lin":
        alpha = d
    else:  # crown
        alpha = 1.0 if up > -lo else 0.0
    return alpha, d, -d * lo


def row_lower_bound(layers, bounds, k, row, const, s_adv, eps, p, method):
    """Lower bound of ``row . a^(k-1) + const`` over the ball (one row, by back-substitution)."""
    coef = list(row)  # coefficients of a^(j), j = k - 1
    for j in range(k - 1, 0, -1):
        lo, up = bounds[j - 1]
        w, b = layers[j - 1]
        a = []  # the row of A^(j): coefficients of z^(j)
        for r in range(len(coef)):
            alpha, d, t = relu_lines(lo[r], up[r], method)
            if coef[r] >= 0:
                a.append(coef[r] * alpha)
            else:  # the upper line: its intercept is the -A H term
                a.append(coef[r] * d)
                const += coef[r] * t
        const += sum(a[r] * b[r] for r in range(len(a)))  # A^(j) b^(j)
        coef = [sum(a[r] * w[r, i] for r in range(len(a))) for i in range(w.shape[1])]
    a0 = np.array(coef)  # A^(0)
    return const + float(a0 @ s_adv) - dual_norm(eps * a0, p)


def ref_linear(layers, s_adv, eps, p, method):
    """Fast-Lin or CROWN, every layer's bounds from the relaxed layers below (eqs. 3 and 10)."""
    bounds = [first_layer(layers, s_adv, eps, p)]
    for k in range(2, len(layers) + 1):
        w, b = layers[k - 1]
        lo = [row_lower_bound(layers, bounds, k, w[r], b[r], s_adv, eps, p, method)
              for r in range(len(b))]
        hi = [-row_lower_bound(layers, bounds, k, -w[r], -b[r], s_adv, eps, p, method)
              for r in range(len(b))]
        bounds.append((lo, hi))
    return np.array(bounds[-1][0]), np.array(bounds[-1][1])
