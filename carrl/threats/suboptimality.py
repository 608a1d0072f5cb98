"""Attacks on a choice: how much better another action gets somewhere in the ball (ours).

A solution certificate claims ``Q(s, b) - Q(s, c) <= cert`` for every ``s`` in the ball and every
action ``b`` (``carrl.policy``). ``worst_differences`` looks for states that break the claim,
by uniform samples of the box and by projected gradient ascent (signed steps, as PGD on an
``L_inf`` ball) on each difference from random starts; what it finds is a *lower* estimate of the
true sub-optimality ``max_s max_b Q(s, b) - Q(s, c)``, which the exact MILP
(``carrl.certify.exact.exact_differences``) and every sound certificate lie above.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from carrl.certify.ball import Ball
from carrl.certify.network import prepare

__all__ = ["worst_differences"]


def worst_differences(net: Any, ball: Ball, chosen: Any, *, samples: int = 256,
                      steps: int = 30, restarts: int = 2, seed: int = 0) -> np.ndarray:
    """``(B, A)``: the largest ``Q(s, b) - Q(s, c_i)`` found in each ball (float64).

    The center, ``samples`` uniform points of the box and ``restarts`` PGD runs of ``steps``
    signed steps per action ``b`` (step size from half the radius down to 2 %), projected onto
    the box; the entry ``b = c_i`` is 0.

    :param net: anything ``carrl.certify.network.prepare`` accepts.
    :param ball: the input set, ``p = inf`` (a box).
    :param chosen: ``(B,)`` the chosen action of each ball.
    :param samples: uniform samples per ball.
    :param steps: gradient steps per run.
    :param restarts: random starts per action.
    :param seed: the random stream's seed.
    """
    if not isinstance(ball, Ball) or ball.p != math.inf:
        raise ValueError("worst_differences needs a carrl.certify.Ball with p = inf (a box)")
    for name, value in (("samples", samples), ("steps", steps), ("restarts", restarts)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    prepared = prepare(net, torch.float64)
    n_actions = prepared.n_outputs
    chosen = torch.as_tensor(np.asarray(chosen), dtype=torch.long)
    if chosen.shape != (ball.batch,) or (ball.batch and not (
            0 <= int(chosen.min()) and int(chosen.max()) < n_actions)):
        raise ValueError(f"chosen must be ({ball.batch},) actions in [0, {n_actions})")
    center = torch.tensor(ball.center, dtype=torch.float64)  # a copy: the ball is read-only
    radius = torch.as_tensor(np.broadcast_to(ball.eps, ball.center.shape).copy(),
                             dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    batch = ball.batch

    def differences(points: torch.Tensor) -> torch.Tensor:  # (..., B, n) -> (..., B, A)
        q = prepared.torch_forward(points.reshape(-1, ball.n)).reshape(*points.shape[:-1], -1)
        own = torch.gather(q, -1, chosen.expand(*q.shape[:-2], batch)[..., None])
        return q - own

    with torch.no_grad():
        uniform = torch.rand(samples, batch, ball.n, generator=gen, dtype=torch.float64)
        best = differences(torch.cat([center[None], center + (2 * uniform - 1) * radius]))
        best = best.max(dim=0).values
    if steps and restarts:
        # copies: restarts x B x A (copy b ascends Q(b) - Q(c)); y in [-1, 1] scales the radius
        y = (torch.rand(restarts, batch, n_actions, ball.n, generator=gen,
                        dtype=torch.float64) * 2 - 1)
        for step in range(steps + 1):
            y.requires_grad_(True)
            points = center[None, :, None, :] + y * radius[None, :, None, :]
            q = prepared.torch_forward(points.reshape(-1, ball.n)).reshape(
                restarts, batch, n_actions, n_actions)
            own = torch.gather(q, -1, chosen[None, :, None, None].expand(
                restarts, batch, n_actions, 1))[..., 0]
            objective = torch.diagonal(q, dim1=-2, dim2=-1) - own  # (R, B, A)
            best = torch.maximum(best, objective.detach().max(dim=0).values)
            if step == steps:
                break
            (grad,) = torch.autograd.grad(objective.sum(), y)
            with torch.no_grad():
                y = (y + (0.5 * (1 - step / steps) + 0.02) * grad.sign()).clamp(-1, 1)
    best = best.detach().numpy().copy()
    best[np.arange(batch), chosen.numpy()] = 0.0
    return best
