"""The CARRL policy: act on certified lower bounds of the Q-values (paper Sec. 4, eq. 5).

``CARRLPolicy`` wraps a trained DQN and picks ``argmax_a Q_L(s_obs, a)``, where ``Q_L`` is the
certified lower bound of ``Q(s, a)`` over the ball around the observation that must contain the
true state (``carrl.certify``), i.e. the action that is best in the worst case. Fast-Lin, the
paper's relaxation, is the default; CROWN and IBP are our extensions. With ``eps = 0`` it is the
nominal DQN. It has SB3's ``predict`` signature, so it drops into
``stable_baselines3.common.evaluation.evaluate_policy`` and into the sweeps.

The radius: with a ``sensor`` (``carrl.threats.sensor``), ``eps`` is the assumed sensor error (e.g.
metres of the other agent's position) and the ball is ``sensor.ball(obs, errors, p)``, which
also covers what the observation derives from the sensed quantity. Without one, ``eps`` is the
ball's radius on every input dimension directly (a scalar or one value per dimension: the
sensor that moves every input). ``eps`` is checked once, when the policy is made (or when a
sweep hands per-row errors to ``decide``), and the ball built from it is not checked again.

Decisions are computed in float64 by default (``dtype``): the network's float32 weights are exact
in float64, so it is the same function, rounded 2^29 times more finely. In float32 two actions
whose values lie within about 1e-6 of each other (about one decision in 4,000 on the shipped
collision-avoidance network) can swap on another CPU, whose matrix products sum in another
order; in float64 only values within the rounding margin (about 1e-12) can, and a decision that
close is reported as a *near tie* (``Decision.near_tie``). The bounds include their rounding
margin (``carrl.certify.rounding_margin``), and so does the nominal path: certified means
certified for the exact Q-values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from carrl.certify.ball import Ball, check_p
from carrl.certify.kernel import QBounds, bound_arrays, widen
from carrl.certify.margins import margin_lower_bounds
from carrl.certify.network import PreparedNet, prepare, q_network
from carrl.certify.rounding import gamma
from carrl.certify.techniques import KERNELS, check_method
from carrl.threats.sensor import DirectSensor, Sensor

__all__ = ["CERTIFICATES", "DTYPES", "CARRLPolicy", "Decision", "ObservationTransform",
           "TransformedDQN", "certified_actions", "forward_margin", "joint_certificate",
           "solution_certificate"]


DTYPES = (torch.float32, torch.float64)
"""The arithmetic a policy decides in (``torch.float64`` by default)."""
CERTIFICATES = ("independent", "joint")
"""The solution certificates a policy can attach to its decisions (``solution_certificate``,
``joint_certificate``)."""


def certified_actions(actions: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Whether each chosen action is certified: its lower bound >= every other upper bound.

    Then no state in the ball makes another action look better to the nominal DQN (SA-DQN's
    certified action rate). With bounds that include their rounding margin (``QBounds``), the
    certificate holds for the exact Q-values.

    :param actions: ``(B,)`` chosen actions.
    :param lower: ``(B, A)`` lower bounds (array or tensor).
    :param upper: ``(B, A)`` upper bounds.
    """
    rows = np.arange(len(actions))
    others = upper.copy()
    others[rows, actions] = -np.inf
    return lower[rows, actions] >= others.max(axis=1)


def forward_margin(net: PreparedNet, obs: np.ndarray) -> np.ndarray:
    """How far a forward pass's Q-values of ``obs`` can be from the exact ones: ``(B,)``.

    ``gamma_N max_a mu_a`` with ``N = sum_k (n_{k-1} + 1)`` (a dot product and a bias add per layer)
    and ``mu`` the network's magnitude at ``obs`` (``carrl.certify.rounding``), plus one rounding of
    the observation into the net's dtype.

    :param net: the prepared network (its dtype is the arithmetic's).
    :param obs: ``(B, n)`` observations.
    """
    n = sum(fan_in + 1 for fan_in in net.fan_ins) + 1
    return gamma(n, net.W[1].dtype) * net.peak_magnitude(obs)


@dataclass(frozen=True)
class Decision:
    """One batched CARRL decision.

    ``actions`` and ``certified`` ``(B,)``; ``lower``/``upper`` ``(B, A)`` bounds (rounding
    margin included); ``margin`` ``(B,)`` that margin; ``near_tie`` ``(B,)`` whether the best
    and second-best lower bounds lie within four margins of each other, so that another
    machine's rounding could pick the other action (float64: expected never);
    ``certificate`` ``(B,)`` the certified bound on the value the choice can give up, of the
    kind ``certificate_kind`` (``"independent"``: ``solution_certificate``, ``"joint"``:
    ``joint_certificate``).
    """

    actions: np.ndarray
    certified: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    margin: np.ndarray
    near_tie: np.ndarray
    certificate: np.ndarray
    certificate_kind: str = "independent"


def solution_certificate(lower: np.ndarray, upper: np.ndarray,
                         certified: np.ndarray) -> np.ndarray:
    """A certified bound on how much value CARRL's choice gives up, per decision (ours).

    The true state ``s`` lies in the ball, so the chosen ``a_c = argmax_a L(a)`` has
    ``Q(s, a_c) >= L(a_c) = max_a L(a)``, and the unknown best action ``a*`` has
    ``Q(s, a*) <= U(a*) <= max_a U(a)``: hence ``Q(s, a*) - Q(s, a_c) <= max_a U(a) - max_a
    L(a)``, for every ``s`` in the ball. Where the choice is certified (``L(a_c) >= U(b)`` for
    every other ``b``) it is optimal everywhere in the ball and gives up nothing: 0. With the
    rounding margin in the bounds the certificate holds for the exact Q-values.

    :param lower: ``(B, A)`` certified lower bounds.
    :param upper: ``(B, A)`` certified upper bounds.
    :param certified: ``(B,)`` whether the chosen action is certified.
    """
    gap = upper.max(axis=1) - lower.max(axis=1)
    return np.where(certified, 0.0, np.maximum(gap, 0.0))


def joint_certificate(lower: np.ndarray, upper: np.ndarray, actions: np.ndarray,
                      margins: np.ndarray, certified: np.ndarray) -> np.ndarray:
    """The solution certificate from one relaxation of each difference (ours; tighter).

    ``Q(s, a*) - Q(s, a_c) = max_b [Q(s, b) - Q(s, a_c)]``, and each difference has two
    certified upper bounds: ``U(b) - L(a_c)`` (the bounds taken apart) and ``-M_L(a_c, b)``
    (``carrl.certify.margins``: the difference relaxed as one function, so that ``Q(b)`` and
    ``Q(a_c)`` cannot take their worst cases at different states). The certificate is
    ``max(0, max_{b != a_c} min(U(b) - L(a_c), -M_L(a_c, b)))``: each term is at most
    ``U(b) - L(a_c) <= max U - max L``, so it is never above ``solution_certificate``; 0 where
    the choice is certified.

    :param lower: ``(B, A)`` certified lower bounds.
    :param upper: ``(B, A)`` certified upper bounds.
    :param actions: ``(B,)`` the chosen actions ``a_c = argmax lower``.
    :param margins: ``(B, A)`` ``M_L``: lower bounds of ``Q(a_c) - Q(b)`` over the ball.
    :param certified: ``(B,)`` whether the chosen action is certified.
    """
    rows = np.arange(len(actions))
    gap = np.minimum(upper - lower[rows, actions][:, None], -margins)
    gap[rows, actions] = 0.0  # b = a_c gives up nothing
    return np.where(certified, 0.0, np.maximum(gap.max(axis=1), 0.0))


class CARRLPolicy:
    """Certified-robust action selection on top of a trained DQN.

    After ``predict``, ``self.certified``, ``self.last_bounds`` and ``self.last_certificate`` (the
    solution certificate of each decision, ``Decision.certificate``) describe the last call.

    :param model: an ``nn.Sequential``, SB3 ``DQN`` or ``QNetwork`` (``carrl.certify.network``).
    :param eps: with a ``sensor``, the sensor error radius (scalar or one value per error
        component); without, the ball's radius on every input (scalar or ``(n,)``).
    :param sensor: the domain's sensor model (``carrl.threats.sensor``), or None.
    :param p: the ball's norm, 1, 2 or inf.
    :param method: one of ``carrl.certify.METHODS`` (default ``"fast-lin"``, the paper's).
    :param dtype: the decisions' arithmetic, ``torch.float64`` (default) or ``torch.float32``.
    :param certificate: the solution certificate of each decision, ``"independent"`` (default;
        free: ``max U - max L``) or ``"joint"`` (tighter: one more back-substitution per
        decision, about the cost of the bounds; ``joint_certificate``).
    """

    def __init__(
        self,
        model: Any,
        eps: Any = 0.0,
        *,
        sensor: Sensor | None = None,
        p: float = math.inf,
        method: str = "fast-lin",
        dtype: torch.dtype = torch.float64,
        certificate: str = "independent",
    ) -> None:
        self.net = q_network(model)
        if certificate not in CERTIFICATES:
            raise ValueError(f"certificate must be one of {CERTIFICATES}, got {certificate!r}")
        self.certificate = certificate
        if dtype not in DTYPES:
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        self.dtype = dtype
        layers = prepare(self.net, dtype)
        self.n_inputs = int(layers.n_inputs)
        self.n_actions = int(layers.n_outputs)
        self.in_shape = layers.in_shape  # a conv net's (C, H, W): predict takes images too
        self._kernel = KERNELS[check_method(method)]
        self.method = method
        if sensor is None:
            sensor = DirectSensor("every input", self.n_inputs, range(self.n_inputs))
        if not isinstance(sensor, Sensor):
            raise TypeError(f"sensor must be a carrl.threats.sensor.Sensor, got {type(sensor)}")
        if sensor.n_obs != self.n_inputs:
            raise ValueError(f"sensor {sensor.name!r} describes {sensor.n_obs} inputs, the "
                             f"network takes {self.n_inputs}")
        self.sensor = sensor
        self.p = check_p(p)
        if eps is None:
            raise TypeError("eps must be a number or an array of numbers, got None")
        self.errors = sensor.errors(eps)  # validated once, here: (1, k)
        self.eps = np.asarray(eps, dtype=np.float64)
        self.certified: np.ndarray | None = None
        self.last_bounds: QBounds | None = None
        self.last_certificate: np.ndarray | None = None

    def radius(self, obs: np.ndarray, eps: Any = None) -> np.ndarray:
        """The ball's per-dimension radius ``(B, n)`` around each observation ``obs`` (B, n).

        :param obs: ``(B, n)`` observations.
        :param eps: the sensor error (default the policy's; ``Sensor.errors`` says which shapes).
        """
        return self.sensor.radius(obs, self.eps if eps is None else eps, self.p)

    def prepared(self) -> PreparedNet:
        """The network's weights in the policy's dtype (re-made when they change)."""
        return prepare(self.net, self.dtype)

    def q_values(self, obs: Any) -> np.ndarray:
        """The nominal network's Q-values ``(B, A)`` of observations ``(B, n)`` (policy dtype).

        :param obs: ``(B, n)`` observations.
        """
        return self.prepared().forward(np.asarray(obs, dtype=np.float64))

    def decide(self, obs: Any, eps: Any = None) -> Decision:
        """Batched CARRL decision for ``obs`` (B, n) with ``eps`` (default ``self.eps``).

        ``eps`` may differ per row (``(B, k)`` sensor errors; ``Sensor.errors``): sweeps decide
        many ``eps`` values in one batch. Rows whose ball is a point take the nominal forward
        pass (the DQN's argmax, and cheaper); the others the certified lower bounds, all actions
        in one call. Both include their rounding margin.

        :param obs: ``(B, n)`` observations.
        :param eps: the sensor error, checked here (default: the policy's, checked when made).
        """
        errors = self.errors if eps is None else self.sensor.errors(eps, len(np.asarray(obs)))
        return self.decide_checked(obs, errors)

    def decide_checked(self, obs: Any, errors: np.ndarray) -> Decision:
        """``decide`` with errors ``(1 or B, k)`` that ``sensor.errors`` already checked.

        The episode runner checks a run's errors once and decides every step here.

        :param obs: ``(B, n)`` observations (checked finite here).
        :param errors: the checked sensor errors.
        """
        s = np.asarray(obs)
        if s.ndim != 2 or s.shape[1] != self.n_inputs:
            raise ValueError(f"obs must have shape (B, {self.n_inputs}), got {s.shape}")
        if s.dtype.kind not in "fiu":
            raise TypeError(f"obs must hold real numbers, got dtype {s.dtype}")
        s = s.astype(np.float64, copy=False)
        if not np.isfinite(s).all():
            raise ValueError("obs contains NaN or inf")  # the nominal path would argmax garbage
        net = self.prepared()
        radius = self.sensor.checked_radius(s, errors, self.p)
        robust = (radius > 0).any(axis=1)
        n = len(s)
        if robust.all():
            lower, upper, margin = bound_arrays(net, Ball.of_checked(s, radius, self.p),
                                                *self._kernel)
        else:
            lower = np.empty((n, self.n_actions), dtype=net.W[1].dtype)
            upper = np.empty_like(lower)
            margin = np.empty(n)
            nominal = ~robust
            q = net.forward(s[nominal])
            m = forward_margin(net, s[nominal])
            # widened in the net's dtype: a float64 shift stored into float32 would round to
            # nearest, possibly back inside q -+ m
            lower[nominal], upper[nominal], margin[nominal] = widen(q, m, True), \
                widen(q, m, False), m
            if robust.any():
                idx = np.flatnonzero(robust)
                ball = Ball.of_checked(s[idx], radius[idx], self.p)
                lower[idx], upper[idx], margin[idx] = bound_arrays(net, ball, *self._kernel)
        actions = lower.argmax(axis=1)
        certified = certified_actions(actions, lower, upper)
        if lower.shape[1] > 1:
            top2 = np.partition(lower, -2, axis=1)[:, -2:]
            near_tie = top2[:, 1] - top2[:, 0] <= 4 * margin
        else:
            near_tie = np.zeros(n, dtype=bool)
        self.last_bounds = QBounds(torch.from_numpy(lower), torch.from_numpy(upper), margin)
        self.certified = certified
        if self.certificate == "independent":
            certificate = solution_certificate(lower, upper, certified)
        else:
            margins = np.zeros_like(lower)  # certified rows (the nominal ones among them): none
            todo = np.flatnonzero(~certified)
            if len(todo):
                ball = Ball.of_checked(s[todo], radius[todo], self.p)
                margins[todo] = margin_lower_bounds(net, ball, actions[todo], self.method)[0]
            certificate = joint_certificate(lower, upper, actions, margins, certified)
        self.last_certificate = certificate
        return Decision(actions, certified, lower, upper, margin, near_tie, certificate,
                        self.certificate)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3-style ``predict``: ``(actions, None)``; a 1-D observation gives a 0-d action.

        CARRL is deterministic; ``deterministic=False`` is accepted and ignored (no exploration).

        :param observation: ``(n,)`` or ``(B, n)`` observations; for a conv net also ``(C, H, W)``
            or ``(B, C, H, W)`` images.
        :param state: unused (SB3's recurrent state).
        :param episode_start: unused.
        :param deterministic: ignored.
        """
        obs = np.asarray(observation)
        shape = self.in_shape
        if shape is not None and obs.ndim >= 3 and obs.shape[obs.ndim - 3:] == shape:
            obs = obs.reshape(-1) if obs.ndim == 3 else obs.reshape(len(obs), -1)  # NCHW rows
        single = obs.ndim == 1
        decision = self.decide(obs[None] if single else obs)
        if single:
            self.certified = np.asarray(decision.certified[0])
            return decision.actions[0], None
        return decision.actions, None

    def __repr__(self) -> str:
        sensor = "" if self.sensor is None else f", sensor={self.sensor.name!r}"
        dtype = "" if self.dtype == torch.float64 else f", dtype={self.dtype}"
        kind = "" if self.certificate == "independent" else f", certificate={self.certificate!r}"
        return (f"CARRLPolicy(eps={self.eps.tolist()}{sensor}, p={self.p:g}, "
                f"method={self.method!r}{dtype}{kind})")


ObservationTransform = Callable[[np.ndarray, np.ndarray, float], np.ndarray]
"""``transform(obs, errors, p) -> obs'``: what a baseline shows the DQN instead of ``obs``
``(B, n)``, given the checked sensor errors ``(1 or B, k)`` and their norm ``p``."""


class TransformedDQN(CARRLPolicy):
    """A baseline defence: the nominal DQN acting on a transformed observation, no bounds.

    Why a ``CARRLPolicy``: the sweeps, the episode runner and ``predict`` then treat it as they
    treat CARRL (the same ``eps``, sensor and checks), so the two are compared on the same
    episodes. ``transform`` is the domain's (e.g. collision avoidance's inflated radius, Fig.
    1's "simply inflating the obstacle radius"); each decision is the argmax of the Q-values
    of ``transform(obs, errors, p)``, with the nominal path's rounding margin and certificates.

    :param model: as ``CARRLPolicy``'s.
    :param transform: the observation the DQN is shown (``ObservationTransform``).
    :param eps: the sensor error the transform is given (as ``CARRLPolicy``'s).
    :param name: the baseline's name, for ``repr``.
    :param kwargs: ``sensor``, ``p``, ``method`` (unused: no bounds), ``dtype``.
    """

    def __init__(self, model: Any, transform: ObservationTransform, eps: Any = 0.0, *,
                 name: str = "transformed", **kwargs: Any) -> None:
        super().__init__(model, eps, **kwargs)
        if not callable(transform):
            raise TypeError(f"transform must be callable, got {type(transform).__name__}")
        self.transform = transform
        self.name = name

    def decide_checked(self, obs: Any, errors: np.ndarray) -> Decision:
        """The nominal decision on ``transform(obs, errors, p)`` (see the class docstring).

        :param obs: ``(B, n)`` observations.
        :param errors: the checked sensor errors ``(1 or B, k)``.
        """
        s = np.asarray(obs, dtype=np.float64)
        shown = np.asarray(self.transform(s, errors, self.p), dtype=np.float64)
        if shown.shape != s.shape:
            raise ValueError(f"the {self.name} transform returned shape {shown.shape} for "
                             f"observations of shape {s.shape}")
        return super().decide_checked(shown, np.zeros((1, errors.shape[1])))

    def __repr__(self) -> str:
        return f"TransformedDQN({self.name!r}, eps={self.eps.tolist()}, p={self.p:g})"
