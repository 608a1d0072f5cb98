"""The CARRL policy: act on certified lower bounds of the Q-values (paper Sec. 4, eq. 5).

``CARRLPolicy`` wraps a trained DQN and picks ``argmax_a Q_L(s_obs, a)``, where ``Q_L`` is the
certified lower bound of ``Q(s, a)`` over the ball around the observation that must contain the
true state (``carrl.bounds``), i.e. the action that is best in the worst case. Fast-Lin, the
paper's relaxation, is the default; CROWN and IBP are our extensions. With ``eps = 0`` it is the
nominal DQN. It has SB3's ``predict`` signature, so it drops into
``stable_baselines3.common.evaluation.evaluate_policy`` and into the sweeps.

The radius: with a ``sensor`` (``carrl.sensing``), ``eps`` is the assumed sensor error (e.g.
metres of the other agent's position) and the ball's per-dimension radius is
``sensor.radius(obs, eps, p)``, which also covers what the observation derives from the sensed
quantity. Without one, ``eps`` is the ball's radius on every input dimension directly (a scalar
or one value per dimension).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from carrl.ball import Ball, check_p
from carrl.bounds import BOUND_METHODS, METHODS, QBounds, prepare
from carrl.networks import q_network
from carrl.sensing import Sensor

__all__ = ["CARRLPolicy", "Decision", "certified_actions"]


def certified_actions(
    actions: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor
) -> np.ndarray:
    """Whether each chosen action is certified: its lower bound >= every other upper bound.

    Then no state in the ball makes another action look better to the nominal DQN (SA-DQN's
    certified action rate). ``actions`` (B,), ``lower``/``upper`` (B, A).
    """
    rows = torch.arange(len(actions))
    others = upper.clone()
    others[rows, actions] = -torch.inf
    return (lower[rows, actions] >= others.max(dim=1).values).cpu().numpy()


@dataclass(frozen=True)
class Decision:
    """One batched CARRL decision: actions (B,), certified flags (B,), bounds (B, A)."""

    actions: np.ndarray
    certified: np.ndarray
    lower: torch.Tensor
    upper: torch.Tensor


class CARRLPolicy:
    """Certified-robust action selection on top of a trained DQN.

    ``model``: an ``nn.Sequential``, SB3 ``DQN`` or ``QNetwork`` (``carrl.networks``). ``eps``:
    with a ``sensor``, the sensor error radius (scalar or one value per error component);
    without, the ball's radius on every input (scalar or ``(n,)``). ``p``: the ball's norm.
    ``method``: one of ``carrl.bounds.METHODS`` (default ``"fast-lin"``, the paper's). After
    ``predict``, ``self.certified`` and ``self.last_bounds`` describe the last call.
    """

    def __init__(
        self,
        model: Any,
        eps: Any = 0.0,
        *,
        sensor: Sensor | None = None,
        p: float = math.inf,
        method: str = "fast-lin",
    ) -> None:
        self.net = q_network(model)
        self._param = next(self.net.parameters())
        layers = prepare(self.net)
        self.n_inputs = int(layers.n_inputs)
        self.n_actions = int(layers.n_outputs)
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        if sensor is not None:
            if not isinstance(sensor, Sensor):
                raise TypeError(f"sensor must be a carrl.sensing.Sensor, got {type(sensor)}")
            if sensor.n_obs != self.n_inputs:
                raise ValueError(f"sensor {sensor.name!r} describes {sensor.n_obs} inputs, the "
                                 f"network takes {self.n_inputs}")
        self.sensor = sensor
        self.p = check_p(p)
        self.method = method
        if eps is None:
            raise TypeError("eps must be a number or an array of numbers, got None")
        self.radius(np.zeros((1, self.n_inputs)), eps)  # validates eps once, here
        self.eps = np.asarray(eps, dtype=np.float64)
        self.certified: np.ndarray | None = None
        self.last_bounds: QBounds | None = None

    def radius(self, obs: np.ndarray, eps: Any = None) -> np.ndarray:
        """The ball's per-dimension radius ``(B, n)`` around each observation ``obs`` (B, n).

        ``eps`` defaults to ``self.eps``; raises ``ValueError``/``TypeError`` for a bad one.
        """
        e = self.eps if eps is None else eps
        if self.sensor is not None:
            return self.sensor.radius(obs, e, self.p)
        if np.ndim(e) == 2 and np.shape(e)[1] == 1:  # one radius per row, on every input
            e = np.broadcast_to(e, np.shape(obs))
        return np.broadcast_to(Ball(obs, e, self.p).eps, np.shape(obs)).copy()

    def q_values(self, obs: Any) -> np.ndarray:
        """The nominal network's Q-values ``(B, A)`` of observations ``(B, n)``."""
        with torch.no_grad():
            return self.net(torch.as_tensor(np.asarray(obs), dtype=self._param.dtype)).numpy()

    def decide(self, obs: Any, eps: Any = None) -> Decision:
        """Batched CARRL decision for ``obs`` (B, n) with ``eps`` (default ``self.eps``).

        ``eps`` may differ per row (``(B,)`` or ``(B, k)`` sensor errors, ``(B, n)`` radii):
        sweeps decide many ``eps`` values in one batch. Rows whose ball is a point take the
        nominal forward pass (exactly the DQN's argmax, and cheaper); the others the certified
        lower bounds, all actions in one call.
        """
        s = torch.as_tensor(np.asarray(obs), dtype=self._param.dtype)
        if s.ndim != 2 or s.shape[1] != self.n_inputs:
            raise ValueError(f"obs must have shape (B, {self.n_inputs}), got {tuple(s.shape)}")
        if not torch.isfinite(s).all():
            raise ValueError("obs contains NaN or inf")  # the nominal path would argmax garbage
        radius = self.radius(s.numpy(), eps)
        robust = (radius > 0).any(axis=1)
        with torch.no_grad():
            lower = self.net(s)
            upper = lower.clone()
            if robust.any():
                idx = torch.as_tensor(np.flatnonzero(robust))
                ball = Ball(s[idx].numpy(), radius[robust], self.p)  # validated once, here
                b = BOUND_METHODS[self.method](self.net, ball)
                lower[idx], upper[idx] = b.lower.to(lower.dtype), b.upper.to(lower.dtype)
        actions = lower.argmax(dim=1)
        certified = certified_actions(actions, lower, upper)
        self.last_bounds = QBounds(lower=lower, upper=upper)
        self.certified = certified
        return Decision(actions.cpu().numpy(), certified, lower, upper)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3-style ``predict``: ``(actions, None)``; a 1-D observation gives a 0-d action.

        CARRL is deterministic; ``deterministic=False`` is accepted and ignored (no exploration).
        """
        obs = np.asarray(observation)
        single = obs.ndim == 1
        decision = self.decide(obs[None] if single else obs)
        if single:
            self.certified = np.asarray(decision.certified[0])
            return decision.actions[0], None
        return decision.actions, None

    def __repr__(self) -> str:
        sensor = "" if self.sensor is None else f", sensor={self.sensor.name!r}"
        return f"CARRLPolicy(eps={self.eps.tolist()}{sensor}, p={self.p:g}, method={self.method!r})"
