"""The bound techniques by name, and ``q_bounds``: a ball from raw arrays, bounded by name."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from carrl.certify.ball import Ball
from carrl.certify.ibp import ibp, ibp_kernel
from carrl.certify.kernel import Kernel, QBounds
from carrl.certify.linear import CROWN, FAST_LIN, RELAXATIONS, crown, fast_lin, relaxation_kernel
from carrl.certify.network import PreparedNet, prepare

__all__ = ["KERNELS", "METHODS", "TECHNIQUES", "check_method", "q_bounds"]

TECHNIQUES: dict[str, Callable[..., QBounds]] = {"ibp": ibp, "fast-lin": fast_lin,
                                                  "crown": crown}
"""The bound techniques by name: ``technique(net, ball, dtype=None) -> QBounds``."""
METHODS = tuple(TECHNIQUES)
KERNELS: dict[str, tuple[Kernel, str]] = {
    "ibp": (ibp_kernel, "IBP"),
    "fast-lin": (relaxation_kernel(FAST_LIN), FAST_LIN.label),
    "crown": (relaxation_kernel(CROWN), CROWN.label),
}
"""Each technique's kernel and label, for callers with a prepared net and a checked ball
(``carrl.certify.kernel.bound_arrays``; the CARRL policy)."""
assert set(RELAXATIONS) <= set(TECHNIQUES) == set(KERNELS)  # one registry


def check_method(method: Any) -> str:
    """``method`` if it names a technique (``METHODS``), else ``ValueError`` listing them.

    :param method: a technique's name.
    """
    if not isinstance(method, str) or method not in TECHNIQUES:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    return method


def q_bounds(
    net: Any, obs: Any, eps: Any, p: float = math.inf, method: str = "fast-lin",
    dtype: Any = None,
) -> QBounds:
    """Certified bounds of every Q-value over ``Ball(obs, eps, p)`` by ``method``.

    Returns ``QBounds`` of ``(B, n_actions)`` tensors in ``dtype``, rounding margin included.

    :param net: an ``nn.Sequential``, SB3 ``DQN`` or ``QNetwork``, or a ``PreparedNet``.
    :param obs: ``(n,)`` or ``(B, n)`` observations (the balls' centers); for a conv net also
        ``(B, C, H, W)`` images (flattened in NCHW order, as the ball is).
    :param eps: scalar, ``(n,)`` or ``(B, n)`` radii, every entry >= 0 (0 pins its input); with
        images also ``(C, H, W)`` or ``(B, C, H, W)``.
    :param p: the ball's norm, 1, 2 or inf.
    :param method: one of ``METHODS`` (default the paper's Fast-Lin).
    :param dtype: ``torch.float32`` or ``torch.float64`` arithmetic (default the network's;
        float64 makes the rounding margin negligible, at about twice the cost on large batches).
    """
    if getattr(obs, "ndim", 0) > 2:  # images: the ball is over the flat NCHW vector
        obs, eps = _flat_images(prepare(net, dtype), obs, eps)
    return TECHNIQUES[check_method(method)](net, Ball(obs, eps, p), dtype)


def _flat_images(net: PreparedNet, obs: Any, eps: Any) -> tuple[Any, Any]:
    """``(B, C, H, W)`` observations (and radii of that shape) as ``(B, C H W)`` rows.

    Unchanged where the network has no image shape.
    """
    shape = net.in_shape
    if shape is None:  # not a conv net: the ball says which shapes it takes
        return obs, eps
    if tuple(obs.shape[1:]) != shape:
        raise ValueError(f"obs of shape {tuple(obs.shape)}: the network takes (B, "
                         f"{net.n_inputs}) flat observations or (B, *{shape}) images")
    flat = obs.reshape(len(obs), -1)
    if getattr(eps, "ndim", 0) > 2 and tuple(eps.shape[1:]) == shape:
        eps = eps.reshape(len(eps), -1)
    elif getattr(eps, "ndim", 0) == 3 and tuple(eps.shape) == shape:
        eps = eps.reshape(-1)
    return flat, eps
