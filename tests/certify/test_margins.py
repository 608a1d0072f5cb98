"""The difference bounds (carrl.certify.margins) and the solution certificates built on them.

Sound: below every sampled and PGD-found difference ``Q(c) - Q(b)`` in the ball, and below the
exact MILP minimum; the joint certificate is at least the exact sub-optimality over the ball and
at most the independent one; Fast-Lin's and IBP's difference bound is never looser than the
bounds taken apart (the proof in the module docstring).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from bound_checks import P_VALUES, bound_problems, make_problem, sample_ball
from hypothesis import given, settings
from hypothesis import strategies as st
from nets import random_net as small_net  # tests/nets.py
from precision import MILP_FEASIBILITY  # tests/precision.py

from carrl.certify import Ball, prepare, q_bounds
from carrl.certify.exact import exact_differences
from carrl.certify.margins import MARGIN_METHODS, margin_lower_bounds
from carrl.domains.collision_avoidance import SENSED_POSITION
from carrl.policy import CARRLPolicy, certified_actions, joint_certificate, solution_certificate
from carrl.threats.suboptimality import worst_differences


def _bounds(net, obs, eps, method, p=math.inf):
    qb = q_bounds(net, obs, eps, p=p, method=method)
    lower, upper = qb.lower.double().numpy(), qb.upper.double().numpy()
    return lower, upper, lower.argmax(axis=1)


@pytest.mark.parametrize("method", MARGIN_METHODS)
@pytest.mark.parametrize("sizes", [[5, 12, 4], [4, 10, 10, 5], [3, 6]])
def test_difference_bounds_are_sound_and_fast_lin_ibp_never_looser(method, sizes) -> None:
    net, obs, eps = make_problem(7 + len(sizes), sizes, 6, "batched", 1.0)
    lower, upper, chosen = _bounds(net, obs, eps, method)
    margins, margin = margin_lower_bounds(net, Ball(obs, eps), chosen, method)
    rows = np.arange(len(chosen))
    assert np.all(np.abs(margins[rows, chosen]) <= 2 * margin)  # Q(c) - Q(c) = 0 (+ margin)
    worst = worst_differences(net, Ball(obs, eps), chosen, samples=0)
    for i in range(len(obs)):
        points = sample_ball(obs[i], eps[i], math.inf, 300, i)
        with torch.no_grad():
            q = net(torch.as_tensor(points)).numpy()
        worst[i] = np.maximum(worst[i], (q - q[:, [chosen[i]]]).max(axis=0))
    assert np.all(margins <= -worst + 1e-9)  # M_L(c, b) <= Q(c) - Q(b) everywhere found
    apart = lower[rows, chosen][:, None] - upper
    if method != "crown":  # parallel lines (Fast-Lin) and boxes (IBP): the proof holds
        assert np.all(margins >= apart - 2 * margin[:, None])
    if len(sizes) > 2:
        assert (margins > apart + 1e-6).any()  # and it is tighter somewhere
    certified = certified_actions(chosen, lower, upper)
    joint = joint_certificate(lower, upper, chosen, margins, certified)
    independent = solution_certificate(lower, upper, certified)
    assert np.all(joint <= independent) and np.all(joint >= worst.max(axis=1) - 1e-9)


@settings(deadline=None)  # examples per run: the profile's (conftest.py)
@given(problem=bound_problems(), p=st.sampled_from(P_VALUES))
def test_difference_bounds_on_random_problems(problem, p) -> None:
    """Any net, batch, eps and norm: below the sampled differences; Fast-Lin's and IBP's never
    looser than the bounds apart (the proof); CROWN's is kept from being so by the min."""
    net, obs, eps, seed = problem
    eps = np.broadcast_to(eps, obs.shape)
    for method in MARGIN_METHODS:
        lower, upper, chosen = _bounds(net, obs, eps, method, p)
        margins, margin = margin_lower_bounds(net, Ball(obs, eps, p), chosen, method)
        rows = np.arange(len(chosen))
        if method != "crown":
            apart = lower[rows, chosen][:, None] - upper
            assert np.all(margins >= apart - 2 * margin[:, None])
        for i in range(len(obs)):
            points = sample_ball(obs[i], eps[i], p, 100, seed + i)
            with torch.no_grad():
                q = net(torch.as_tensor(points)).numpy()
            assert np.all(margins[i] <= (q[:, [chosen[i]]] - q).min(axis=0) + 1e-9)


@pytest.mark.parametrize("method", MARGIN_METHODS)
def test_large_batches_take_the_moving_columns_path_and_agree(method) -> None:
    """From 16 balls on, pinned inputs are dropped and the last step reassociated (the kernel's
    narrow path): the same bounds as ball by ball, within twice the rounding margin."""
    net, obs, eps = make_problem(11, [6, 12, 12, 5], 20, "vector", 1.0)
    eps = np.broadcast_to(eps, obs.shape)
    assert (eps == 0).any(axis=1).all()  # some inputs pinned: the column path is taken
    chosen = np.arange(20) % 5
    batch, margin = margin_lower_bounds(net, Ball(obs, eps), chosen, method)
    for i in range(0, 20, 4):
        alone, _ = margin_lower_bounds(net, Ball(obs[i:i + 1], eps[i:i + 1]), chosen[i:i + 1],
                                       method)
        assert np.all(np.abs(alone[0] - batch[i]) <= 2 * margin[i])
        points = sample_ball(obs[i], eps[i], math.inf, 200, i)
        with torch.no_grad():
            q = net(torch.as_tensor(points)).numpy()
        assert np.all(batch[i] <= (q[:, [chosen[i]]] - q).min(axis=0) + 1e-9)


def test_joint_certificate_bounds_the_exact_suboptimality() -> None:
    """independent >= joint >= exact (MILP) >= sampled, on a small net and five balls."""
    net, obs, eps = make_problem(3, [4, 8, 8, 4], 5, "batched", 0.8)
    ball = Ball(obs, eps)
    exact, where = exact_differences(net, ball, np.zeros(5, dtype=int))
    assert np.all(exact[:, 0] == 0)
    assert np.all(np.abs(where - obs[:, None]) <= eps[:, None] + MILP_FEASIBILITY)
    with torch.no_grad():  # the maximisers are in the ball and attain the maxima
        q = net(torch.as_tensor(where)).numpy()
    attained = q - q[..., :1]
    assert np.allclose(np.diagonal(attained, axis1=1, axis2=2)[:, 1:], exact[:, 1:],
                       atol=MILP_FEASIBILITY)
    for method in ("fast-lin", "crown"):
        lower, upper, chosen = _bounds(net, obs, eps, method)
        exact, _ = exact_differences(net, ball, chosen)
        margins, _ = margin_lower_bounds(net, ball, chosen, method)
        certified = certified_actions(chosen, lower, upper)
        joint = joint_certificate(lower, upper, chosen, margins, certified)
        sampled = worst_differences(net, ball, chosen).max(axis=1)
        suboptimality = exact.max(axis=1)
        assert np.all(margins <= -exact + MILP_FEASIBILITY)  # per action b
        assert np.all(solution_certificate(lower, upper, certified) >= joint)
        assert np.all(joint >= suboptimality - MILP_FEASIBILITY)
        assert np.all(suboptimality >= sampled - MILP_FEASIBILITY)


def test_the_attack_finds_what_the_milp_finds() -> None:
    """PGD on each difference reaches the exact maximum on a small net (the attack is not a
    stub), and never exceeds it; bad input is refused."""
    net, obs, eps = make_problem(5, [3, 6, 3], 4, "batched", 0.5)
    ball = Ball(obs, eps)
    chosen = np.array([0, 1, 2, 0])
    exact, _ = exact_differences(net, ball, chosen)
    found = worst_differences(net, ball, chosen, steps=40, restarts=4)
    assert np.all(found <= exact + MILP_FEASIBILITY)
    assert np.median(exact - found) < 1e-3
    with pytest.raises(ValueError, match="p = inf"):
        worst_differences(net, Ball(obs, eps, 2), chosen)
    with pytest.raises(ValueError, match="chosen"):
        worst_differences(net, ball, np.array([0, 1, 3, 0]))


def test_exact_differences_refuse_bad_input() -> None:
    net = small_net(0, n=3, hidden=4, actions=2)
    ball = Ball(np.zeros((2, 3)), 0.1)
    with pytest.raises(ValueError, match="chosen"):
        exact_differences(net, ball, np.array([0, 2]))
    with pytest.raises(ValueError, match="L_2"):
        exact_differences(net, Ball(np.zeros((2, 3)), 0.1, 2), np.array([0, 1]))
    with pytest.raises(ValueError, match="chosen"):
        margin_lower_bounds(net, ball, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="unknown method"):
        margin_lower_bounds(net, ball, np.array([0, 1]), "lp")


@pytest.mark.parametrize("method", ["fast-lin", "crown", "ibp"])
def test_the_policy_attaches_the_joint_certificate(method) -> None:
    """Sampled sub-optimality <= joint <= independent; 0 at eps = 0 (unique argmax)."""
    net = small_net(4, n=11, hidden=16, actions=11)
    obs = np.random.default_rng(1).normal(size=(12, 11))
    nominal = CARRLPolicy(net, 0.0, sensor=SENSED_POSITION, certificate="joint").decide(obs)
    assert nominal.certificate_kind == "joint" and np.all(nominal.certificate == 0)
    joint = CARRLPolicy(net, 0.4, sensor=SENSED_POSITION, method=method,
                        certificate="joint")
    independent = CARRLPolicy(net, 0.4, sensor=SENSED_POSITION, method=method)
    d, i = joint.decide(obs), independent.decide(obs)
    assert i.certificate_kind == "independent"
    joint.predict(obs[0])  # SB3's predict keeps the certificate beside the bounds
    # batch 1 and batch 12 sum in other orders: equal within the bounds' rounding (two bounds and
    # a difference bound of twice their margin, each evaluated twice)
    assert joint.last_certificate.shape == (1,)
    assert abs(joint.last_certificate[0] - d.certificate[0]) <= 8 * d.margin[0]
    np.testing.assert_array_equal(d.actions, i.actions)
    assert np.all(d.certificate <= i.certificate) and (d.certificate < i.certificate).any()
    radius = joint.radius(obs)
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = joint.q_values(obs + radius * rng.uniform(-1, 1, size=obs.shape))
        assert np.all(q.max(axis=1) - q[np.arange(12), d.actions] <= d.certificate)
    with pytest.raises(ValueError, match="certificate must be one of"):
        CARRLPolicy(net, 0.1, certificate="exact")


def test_float32_margins_carry_their_rounding() -> None:
    net = small_net(2, n=6, hidden=16, actions=5)
    obs = np.random.default_rng(2).normal(size=(4, 6))
    ball = Ball(obs, 0.2)
    lo32, m32 = margin_lower_bounds(prepare(net, torch.float32), ball, np.zeros(4, int))
    lo64, m64 = margin_lower_bounds(prepare(net, torch.float64), ball, np.zeros(4, int))
    assert np.all(m32 > 1e6 * m64) and np.all(m64 > 0)
    # each is within twice its margin below the exact-arithmetic relaxation
    assert np.all(lo32 - lo64 <= 2 * m64[:, None]) and np.all(lo64 - lo32 <= 2 * m32[:, None])
