"""The CARRL policy: act on certified lower bounds of the Q-values (paper section 4).

``CARRLPolicy`` wraps a trained DQN and picks ``argmax_a Q_L(s_obs, a)``, where ``Q_L`` is the
certified lower bound of ``Q(s, a)`` over the ball of radius ``eps`` around the observation
(``carrl.bounds.q_bounds``), i.e. the action that is best in the worst case over the states the
true state could be. With ``eps = 0`` it is the nominal DQN. It has SB3's ``predict`` signature,
so it drops into ``stable_baselines3.common.evaluation.evaluate_policy`` and into our sweeps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from carrl.bounds import METHODS, QBounds, prepare, q_bounds
from carrl.networks import q_network

__all__ = ["CARRLPolicy", "Decision", "eps_vector", "certified_actions"]


def eps_vector(eps: float, n: int, mask: Any = None) -> np.ndarray:
    """A per-dimension radius: ``eps`` on the ``mask`` dims (all if None), 0 elsewhere.

    For collision avoidance ``eps_vector(0.1, 11, carrl.envs.OTHER_POSITION)``: only the other
    agent's observed position is uncertain.
    """
    eps = float(eps)
    if not np.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite number >= 0, got {eps}")
    out = np.zeros(int(n), dtype=np.float32)
    if mask is None:
        out[:] = eps
    else:
        idx = np.asarray(mask)
        if idx.size == 0 or (np.issubdtype(idx.dtype, np.integer) and (idx >= n).any()):
            raise ValueError(f"mask {mask!r} is empty or out of range for {n} dims")
        out[idx] = eps
    return out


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

    ``net_or_model``: an ``nn.Sequential``, SB3 ``DQN`` or ``QNetwork`` (see
    ``carrl.networks``). ``eps``: scalar (all dims), ``(n,)`` per-dimension radius, or ``(B, n)``
    one radius per row of a batch (sweeps run many ``eps`` in one batch). ``p``: the ball's norm.
    ``method``: one of ``carrl.bounds.METHODS`` (default the paper's ``"fast-lin"``). After
    ``predict``, ``self.certified`` (bool per decision) and ``self.last_bounds`` (``QBounds``)
    describe the last call.
    """

    def __init__(
        self, net_or_model: Any, eps: Any = 0.0, p: float = float("inf"), method: str = "fast-lin"
    ) -> None:
        self.net = q_network(net_or_model)
        # Checks the layers; every decision bounds self.net itself (prepare's snapshot is
        # re-made when its weights change), never a copy taken here.
        prepared = prepare(self.net)
        self.n_inputs = int(prepared.n_inputs)
        self.n_actions = int(prepared.n_outputs)
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        if p not in (1, 2, float("inf")):
            raise ValueError(f"p must be 1, 2 or inf, got {p!r}")
        self.p = float(p)
        self.method = method
        self.eps = self._check_eps(eps)
        self._param = next(self.net.parameters())
        self.certified: np.ndarray | None = None
        self.last_bounds: Any = None

    def _check_eps(self, eps: Any) -> np.ndarray:
        arr = np.asarray(eps, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(self.n_inputs, float(arr))
        if arr.shape[-1] != self.n_inputs or arr.ndim > 2:
            raise ValueError(f"eps must be scalar, ({self.n_inputs},) or (B, {self.n_inputs}), got "
                             f"shape {arr.shape}")
        if not np.isfinite(arr).all() or (arr < 0).any():
            raise ValueError("eps entries must be finite and >= 0")
        return arr.astype(np.float32)

    def decide(self, obs: Any, eps: Any = None) -> Decision:
        """Batched CARRL decision for ``obs`` (B, n) with radius ``eps`` (default ``self.eps``).

        Rows whose radius is all zero take the nominal forward pass (exactly the DQN's argmax,
        and cheaper); the others the certified lower bounds, all actions in one call.
        """
        s = torch.as_tensor(np.asarray(obs), dtype=self._param.dtype)
        if s.ndim != 2 or s.shape[1] != self.n_inputs:
            raise ValueError(f"obs must have shape (B, {self.n_inputs}), got {tuple(s.shape)}")
        if not torch.isfinite(s).all():
            raise ValueError("obs contains NaN or inf")  # the nominal path would argmax garbage
        e = self.eps if eps is None else self._check_eps(eps)
        e = np.array(np.broadcast_to(e, s.shape))
        robust = (e > 0).any(axis=1)
        with torch.no_grad():
            if robust.all():
                b = q_bounds(self.net, s, torch.as_tensor(e), p=self.p, method=self.method)
                lower, upper = b.lower, b.upper
            else:
                lower = self.net(s)
                upper = lower.clone()
                if robust.any():
                    idx = torch.as_tensor(np.flatnonzero(robust))
                    b = q_bounds(self.net, s[idx], torch.as_tensor(e[robust]), p=self.p,
                                 method=self.method)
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
        return f"CARRLPolicy(eps={self.eps.tolist()}, p={self.p}, method={self.method!r})"
