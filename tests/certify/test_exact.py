"""carrl.certify.exact (big-M MILP): exact extremes, and the relaxations bracketing them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from bound_checks import pgd_extremes, random_net, sample_ball, stable_case
from precision import MILP_FEASIBILITY  # tests/precision.py

from carrl.certify import TECHNIQUES as BOUND_METHODS
from carrl.certify.ball import Ball
from carrl.certify.exact import exact_extremes, exact_q_bounds

INF = math.inf


@pytest.mark.parametrize("p", [1, INF])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_extremes_are_attained_and_beyond_every_sample(p, seed):
    """Each extreme is reached by its own point of the ball (so it is not too far out), and no
    sampled or attacked point goes beyond it (so it is not too close in; a presolve bug of
    HiGHS once returned a minimum above a sampled value)."""
    net = random_net(seed, [3, 8, 8, 2])
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=3)
    eps = np.array([0.6, 0.0, 0.9]) if seed else np.array([0.5, 0.5, 0.5])
    ball = Ball(obs, eps, p)
    ex = exact_extremes(net, ball)
    lower, upper = ex.bounds.lower[0].numpy(), ex.bounds.upper[0].numpy()
    assert ex.bounds.lower.dtype == torch.float64
    points = sample_ball(obs, eps, p, 4000, seed)
    with torch.no_grad():
        values = net(torch.as_tensor(points)).numpy()
    low, high = pgd_extremes(net, obs, eps, p, seed)
    assert np.all(lower <= np.minimum(values.min(0), low) + 1e-7)
    assert np.all(upper >= np.maximum(values.max(0), high) - 1e-7)
    for points, values in ((ex.argmin[0], lower), (ex.argmax[0], upper)):
        assert ball.contains(points[None, 0]).all() and ball.contains(points[None, 1]).all()
        with torch.no_grad():
            q = net(torch.as_tensor(points)).numpy()  # row a: the point for action a
        np.testing.assert_allclose(np.diag(q), values, atol=MILP_FEASIBILITY)


@pytest.mark.parametrize("p", [1, INF])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_equals_the_affine_form_where_no_relu_switches(p, seed):
    net, obs, eps, a, center = stable_case(seed)
    radius = np.linalg.norm(a * eps, ord={1: INF, INF: 1}[p], axis=1)
    exact = exact_q_bounds(net, Ball(obs, eps, p))
    np.testing.assert_allclose(exact.lower[0].numpy(), center - radius, atol=1e-7)
    np.testing.assert_allclose(exact.upper[0].numpy(), center + radius, atol=1e-7)


def test_exact_with_zero_eps_and_batches():
    net = random_net(4, [3, 6, 6, 2])
    obs = np.random.default_rng(4).normal(size=(3, 3))
    with torch.no_grad():
        q = net(torch.as_tensor(obs)).numpy()
    point = exact_q_bounds(net, Ball(obs, 0.0))
    np.testing.assert_allclose(point.lower.numpy(), q, atol=1e-7)
    np.testing.assert_allclose(point.upper.numpy(), q, atol=1e-7)
    eps = np.array([[0.1, 0.2, 0.0], [0.0, 0.0, 0.0], [0.3, 0.3, 0.3]])
    exact = exact_q_bounds(net, Ball(obs, eps, 1))
    assert exact.lower.shape == exact.upper.shape == (3, 2)
    np.testing.assert_allclose(exact.lower[1].numpy(), q[1], atol=1e-7)
    assert np.all(exact.lower.numpy() <= q + 1e-9) and np.all(q <= exact.upper.numpy() + 1e-9)


@pytest.mark.slow
def test_relaxations_bracket_the_exact_extremes(record_property):
    """Every method's lower bound is <= the exact minimum and its upper bound >= the exact
    maximum. Which relaxation is tighter is not a theorem (IBP can beat CROWN, see
    test_bounds.py): it is counted and reported, and so is the combination that is sound by
    construction, max(IBP, CROWN) as a lower bound."""
    counts = dict.fromkeys(["ibp>crown", "crown>ibp", "crown>fast-lin", "fast-lin>crown"], 0)
    total = 0
    for sizes in ([4, 12, 12, 3], [5, 16, 16, 4], [4, 10, 10, 10, 3]):
        for p in (1, INF):
            for seed in range(3):
                net = random_net(seed, sizes)
                rng = np.random.default_rng(seed)
                ball = Ball(rng.normal(size=(2, sizes[0])),
                            rng.uniform(0.06, 0.3, size=(2, sizes[0])), p)
                exact = exact_q_bounds(net, ball)
                lo_x, hi_x = exact.lower.numpy(), exact.upper.numpy()
                tol = 1e-7 * (1 + np.abs(lo_x).max() + np.abs(hi_x).max())
                low, high = {}, {}
                for method, technique in BOUND_METHODS.items():
                    b = technique(net, ball)
                    low[method], high[method] = b.lower.numpy(), b.upper.numpy()
                    assert np.all(low[method] <= lo_x + tol), method
                    assert np.all(high[method] >= hi_x - tol), method
                assert np.all(np.maximum(low["ibp"], low["crown"]) <= lo_x + tol)
                for a, b in (("ibp", "crown"), ("crown", "ibp"), ("crown", "fast-lin"),
                             ("fast-lin", "crown")):
                    counts[f"{a}>{b}"] += int((low[a] > low[b] + 1e-12).sum())
                total += lo_x.size
    for key, value in counts.items():
        record_property(key, f"{value}/{total}")
    print(f"lower bounds tighter, out of {total}: {counts}")


@pytest.mark.parametrize("p", [1, INF])
def test_exact_on_the_paper_input_ball_shape(p):
    """Only the other agent's position moves (a pinned majority of inputs), float32 weights."""
    net = random_net(2, [11, 16, 16, 11], dtype=torch.float32)
    obs = np.random.default_rng(2).normal(size=11)
    eps = np.zeros(11)
    eps[[4, 5]] = 0.3
    ball = Ball(obs, eps, p)
    exact = exact_q_bounds(net, ball)
    for technique in BOUND_METHODS.values():
        b = technique(net, ball)
        assert torch.all(b.lower.double() <= exact.lower + 1e-4)
        assert torch.all(b.upper.double() >= exact.upper - 1e-4)


def test_exact_output_is_silenced_and_inputs_validated(capfd):
    net = random_net(0, [3, 4, 2])
    exact_q_bounds(net, Ball(np.zeros(3), 0.2))
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""
    with pytest.raises(ValueError, match="p in {1, inf}"):
        exact_q_bounds(net, Ball(np.zeros(3), 0.1, 2))
    with pytest.raises(TypeError, match="expected a carrl.certify.ball.Ball"):
        exact_q_bounds(net, np.zeros(3))
    with torch.no_grad():
        net[0].weight[0, 0] = math.nan
    with pytest.raises(ValueError, match="layer 0 .* NaN or inf"):
        exact_q_bounds(net, Ball(np.zeros(3), 0.1))
