"""carrl.bounds.exact_q_lower (big-M MILP) and the tightness of the relaxations against it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_bounds import _stable_case, pgd_extremes, random_net, sample_ball

from carrl.bounds import _linear_bounds, _milp_minimum, exact_q_lower, prepare, q_bounds

INF = math.inf


@pytest.mark.parametrize("p", [1, INF])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_minimum_is_attained_and_below_every_sample(p, seed):
    """The MILP value is reached by its own minimiser (so it is not too low) and no sampled or
    attacked point goes below it (HiGHS with presolve on once returned a value too high on such
    an encoding)."""
    net = random_net(seed, [3, 8, 8, 2])
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=3)
    eps = np.array([0.6, 0.0, 0.9]) if seed else np.array([0.5, 0.5, 0.5])
    exact = exact_q_lower(net, obs, eps, p=p)[0]
    points = sample_ball(obs, eps, p, 4000, seed)
    with torch.no_grad():
        sampled = net(torch.as_tensor(points)).numpy().min(0)
    attacked, _ = pgd_extremes(net, obs, eps, p, seed)
    assert np.all(exact <= np.minimum(sampled, attacked) + 1e-7)
    crown = q_bounds(net, obs, eps, p=p, method="crown").lower[0].numpy()
    assert np.all(crown <= exact + 1e-7)
    # the minimiser: inside the ball, and the network really takes the MILP value there
    params = prepare(net).numpy_params
    q_dual = {1: INF, INF: 1.0}[p]
    layers = _linear_bounds(params, obs[None], eps[None], q_dual, True)[:-1]
    hidden = [(lo[0], hi[0]) for lo, hi in layers]
    for action in range(2):
        value, s = _milp_minimum(params, obs, eps, p == 1, hidden, action)
        moving = eps > 0
        y = (s[moving] - obs[moving]) / eps[moving]
        assert np.linalg.norm(y, ord=p) <= 1 + 1e-6
        np.testing.assert_allclose(s[~moving], obs[~moving], atol=1e-9)
        with torch.no_grad():
            q_at_s = net(torch.as_tensor(s)[None])[0, action].item()
        assert q_at_s == pytest.approx(value, abs=1e-6)
        assert value == pytest.approx(exact[action], abs=1e-9)


@pytest.mark.parametrize("p", [1, INF])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_equals_the_affine_form_where_no_relu_switches(p, seed):
    net, obs, eps, a, center = _stable_case(seed)
    radius = np.linalg.norm(a * eps, ord={1: INF, INF: 1}[p], axis=1)
    np.testing.assert_allclose(exact_q_lower(net, obs, eps, p=p)[0], center - radius, atol=1e-7)


def test_exact_with_zero_eps_and_batches():
    net = random_net(4, [3, 6, 6, 2])
    obs = np.random.default_rng(4).normal(size=(3, 3))
    with torch.no_grad():
        q = net(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(exact_q_lower(net, obs, 0.0), q, atol=1e-7)
    eps = np.array([[0.1, 0.2, 0.0], [0.0, 0.0, 0.0], [0.3, 0.3, 0.3]])
    exact = exact_q_lower(net, obs, eps, p=1)
    assert exact.shape == (3, 2)
    np.testing.assert_allclose(exact[1], q[1], atol=1e-7)


def test_tightness_ordering_against_the_exact_minimum(record_property):
    """ibp <= crown <= exact and fast-lin <= exact on seeded random nets; CROWN vs Fast-Lin counted.

    IBP <= CROWN is not a theorem (see test_crown_is_not_always_tighter_than_ibp) but holds on
    every one of these balls; CROWN beats Fast-Lin on most entries, not all.
    """
    crown_better = fastlin_better = total = 0
    for sizes in ([4, 12, 12, 3], [6, 24, 24, 4]):
        for p in (1, INF):
            for seed in range(4):
                net = random_net(seed, sizes)
                rng = np.random.default_rng(seed)
                obs = rng.normal(size=(2, sizes[0]))
                eps = rng.uniform(0.06, 0.3, size=(2, sizes[0]))
                exact = exact_q_lower(net, obs, eps, p=p)
                low = {m: q_bounds(net, obs, eps, p=p, method=m).lower.numpy() for m in
                       ("ibp", "fast-lin", "crown")}
                tol = 1e-7 * (1 + np.abs(exact).max())
                assert np.all(low["ibp"] <= low["crown"] + 1e-12)
                assert np.all(low["crown"] <= exact + tol)
                assert np.all(low["fast-lin"] <= exact + tol)
                assert np.all(low["ibp"] <= exact + tol)
                crown_better += int((low["crown"] > low["fast-lin"] + 1e-12).sum())
                fastlin_better += int((low["fast-lin"] > low["crown"] + 1e-12).sum())
                total += exact.size
    record_property("crown_beats_fastlin", f"{crown_better}/{total}")
    record_property("fastlin_beats_crown", f"{fastlin_better}/{total}")
    print(f"CROWN tighter than Fast-Lin on {crown_better}/{total}, looser on {fastlin_better}")
    assert crown_better > fastlin_better
