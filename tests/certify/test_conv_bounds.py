"""Bounds through conv nets: sound (sampling and PGD on the torch conv never leave them), equal to
the per-row reference on independently lowered matrices, and around the exact MILP extremes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from bound_checks import pgd_extremes, sample_ball
from conv_checks import conv_cases, probed_layers
from hypothesis import given, settings
from hypothesis import strategies as st
from per_row_reference import ref_ibp, ref_linear
from precision import MILP_FEASIBILITY  # tests/precision.py
from torch import nn

from carrl.certify import METHODS, TECHNIQUES, prepare, q_bounds
from carrl.certify.ball import Ball
from carrl.certify.exact import exact_extremes
from carrl.certify.lowering import ObservationScale
from carrl.policy import forward_margin

INF = math.inf
TOL = 1e-9  # as tests/certify/test_reference.py


def conv_net(kind: str, seed: int, dtype=torch.float64) -> nn.Sequential:
    torch.manual_seed(seed)
    layers = {
        "strided": [nn.Unflatten(1, (2, 7, 7)), nn.Conv2d(2, 4, 3, padding=1), nn.ReLU(),
                    nn.Conv2d(4, 3, 3, stride=2), nn.ReLU(), nn.Flatten(), nn.Linear(27, 10),
                    nn.ReLU(), nn.Linear(10, 4)],
        "minatar": [nn.Unflatten(1, (4, 10, 10)), nn.Conv2d(4, 16, 3), nn.ReLU(), nn.Flatten(),
                    nn.Linear(1024, 24), nn.ReLU(), nn.Linear(24, 6)],
        "dilated": [nn.Unflatten(1, (1, 6, 6)), nn.Conv2d(1, 3, 3, padding="same", dilation=2),
                    nn.ReLU(), nn.Conv2d(3, 2, 2, padding=1, padding_mode="reflect"), nn.ReLU(),
                    nn.Flatten(), nn.Linear(2 * 7 * 7, 5)],
        "small": [nn.Unflatten(1, (2, 5, 5)), nn.Conv2d(2, 3, 3, padding=1, stride=2), nn.ReLU(),
                  nn.Conv2d(3, 2, 2, padding=1, dilation=2), nn.ReLU(), nn.Flatten(),
                  nn.Linear(18, 4)],
        "same-reflect": [nn.Unflatten(1, (1, 6, 6)),
                         nn.Conv2d(1, 3, 3, padding="same", padding_mode="reflect"), nn.ReLU(),
                         nn.Flatten(), nn.Linear(108, 6), nn.ReLU(), nn.Linear(6, 3)],
    }[kind]
    return nn.Sequential(*layers).to(dtype).eval()


class _AnyBatch(nn.Module):
    """``net`` on ``(..., n)`` inputs (PGD attacks many copies at once; Unflatten wants 2-D)."""

    def __init__(self, net: nn.Sequential) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], -1)


def assert_sound(bounds, net, obs, eps, p, seed, samples=400, steps=20):
    """lower <= Q(s) <= upper at sampled points and PGD's extremes on the torch conv net, up to
    the sampled forward pass's own rounding (``forward_margin``), for every ball of the batch."""
    dtype = next(net.parameters()).dtype
    for i in range(len(obs)):
        points = sample_ball(obs[i], eps[i], p, samples, seed + i)
        with torch.no_grad():
            values = net(torch.as_tensor(points, dtype=dtype)).double().numpy()
        lo, hi = pgd_extremes(_AnyBatch(net), obs[i], eps[i], p, seed + i, steps=steps,
                              restarts=2)
        lo, hi = np.minimum(lo, values.min(0)), np.maximum(hi, values.max(0))
        tol = forward_margin(prepare(net), points).max()
        for b in bounds:
            assert np.all(b.lower[i].double().numpy() <= lo + tol)
            assert np.all(hi <= b.upper[i].double().numpy() + tol)


def reference(layers, obs, eps, p, method):
    rows = [ref_ibp(layers, obs[i], eps[i], p) if method == "ibp"
            else ref_linear(layers, obs[i], eps[i], p, method) for i in range(len(obs))]
    return np.array([lo for lo, _ in rows]), np.array([hi for _, hi in rows])


def assert_equal(got, ref, what):
    for name, a, b in (("lower", got.lower.numpy(), ref[0]), ("upper", got.upper.numpy(), ref[1])):
        err = float(np.abs(a - b).max())
        assert err <= TOL * (1 + np.abs(b).max()), f"{what}: {name} differs by {err:.3g}"


@pytest.mark.parametrize("p", [1, 2, INF])
@pytest.mark.parametrize("kind", ["small", "same-reflect"])
def test_conv_bounds_equal_the_per_row_reference(kind, p):
    net = conv_net(kind, 7)
    layers = probed_layers(net)
    rng = np.random.default_rng(7)
    n = layers[0][0].shape[1]
    obs = rng.uniform(0, 1, size=(2, n))
    eps = rng.uniform(0, 0.3, size=(2, n)) * (rng.uniform(size=(2, n)) > 0.3)  # per pixel
    for method in METHODS:
        assert_equal(q_bounds(net, obs, eps, p=p, method=method),
                     reference(layers, obs, eps, p, method), f"{kind} {method} p={p}")


@settings(max_examples=25, deadline=None)
@given(case=conv_cases(), seed=st.integers(0, 2**31 - 1), p=st.sampled_from([1, 2, INF]),
       spread=st.sampled_from([0.05, 0.3, 1.0]))
@pytest.mark.filterwarnings("ignore:Using padding='same'")
def test_random_conv_layers_are_bounded_soundly_and_as_the_reference(case, seed, p, spread):
    conv, shape = case
    torch.manual_seed(seed)
    probe = torch.zeros(1, *shape)
    n_out = int(conv(probe).numel())
    net = nn.Sequential(nn.Unflatten(1, shape), conv, nn.ReLU(), nn.Flatten(),
                        nn.Linear(n_out, 3)).double()
    if conv.bias is None:  # the reference's probing reads the bias
        net[1].bias = nn.Parameter(torch.zeros(conv.out_channels, dtype=torch.float64))
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    obs = rng.normal(size=(1, n))
    eps = spread * rng.uniform(size=(1, n)) * (rng.uniform(size=(1, n)) > 0.2)
    points = sample_ball(obs[0], eps[0], p, 300, seed)
    with torch.no_grad():
        values = net(torch.as_tensor(points)).numpy()
    layers = probed_layers(net) if conv.padding_mode == "zeros" else None
    for method in METHODS:
        got = q_bounds(net, obs, eps, p=p, method=method)
        assert np.all(got.lower.numpy()[0] <= values.min(0) + 1e-9)
        assert np.all(values.max(0) <= got.upper.numpy()[0] + 1e-9)
        if layers is not None:
            assert_equal(got, reference(layers, obs, eps, p, method), method)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", ["strided", "minatar", "dilated"])
def test_sampling_and_pgd_on_the_torch_conv_never_leave_the_bounds(kind, dtype):
    net = conv_net(kind, 3, dtype)
    n = prepare(net).n_inputs
    rng = np.random.default_rng(3)
    obs = rng.uniform(0, 1, size=(2, n))
    for eps_scale, p in ((0.01, INF), (0.1, INF), (0.3, 2), (1.0, 1)):
        eps = eps_scale * rng.uniform(0.2, 1, size=(2, n))
        bounds = [technique(net, Ball(obs, eps, p)) for technique in TECHNIQUES.values()]
        assert_sound(bounds, net, obs, eps, p, seed=11, samples=400, steps=20)


@pytest.mark.parametrize("kind", ["strided", "minatar"])
def test_a_constant_image_with_eps_zero_gives_its_q_values(kind):
    net = conv_net(kind, 5)
    prepared = prepare(net)
    channels = prepared.in_shape[0]
    image = np.repeat(np.linspace(0.1, 0.9, channels), prepared.n_inputs // channels)[None]
    with torch.no_grad():
        q = net(torch.as_tensor(image)).numpy()
    for method in METHODS:
        bounds = q_bounds(net, image, 0.0, method=method)
        for bound in (bounds.lower.numpy(), bounds.upper.numpy()):
            assert np.all(np.abs(bound - q) <= 2 * bounds.margin[:, None])
            assert np.all(np.abs(bound - q) > 0)  # widened by the margin, not equal by accident
        assert np.all(bounds.lower.numpy() <= q) and np.all(q <= bounds.upper.numpy())


def _milp_net(scaled: bool) -> nn.Sequential:
    torch.manual_seed(2)
    layers = [nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 2), nn.ReLU(),
              nn.Conv2d(2, 2, 2, stride=2, padding=1), nn.ReLU(), nn.Flatten(), nn.Linear(8, 5),
              nn.ReLU(), nn.Linear(5, 3)]
    return nn.Sequential(*([ObservationScale(255.0)] if scaled else []), *layers).double()


@pytest.mark.parametrize("scaled", [False, True])
@pytest.mark.parametrize("p", [1, INF])
def test_exact_extremes_of_a_conv_net_lie_inside_every_relaxation(p, scaled):
    net = _milp_net(scaled)
    unit = 255.0 if scaled else 1.0  # the observation's units
    rng = np.random.default_rng(1)
    obs = rng.uniform(0, 1, size=(1, 16)) * unit
    eps = np.full(16, 0.15 if p == INF else 0.6) * unit
    ball = Ball(obs, eps, p)
    ex = exact_extremes(net, ball)
    lower, upper = ex.bounds.lower.numpy(), ex.bounds.upper.numpy()
    assert np.all(lower < upper)
    for technique in TECHNIQUES.values():
        relaxed = technique(net, ball)
        assert np.all(relaxed.lower.numpy() <= lower + 1e-9)
        assert np.all(upper <= relaxed.upper.numpy() + 1e-9)
    crown = TECHNIQUES["crown"](net, ball)
    assert np.any(crown.lower.numpy() < lower - 1e-6)  # undecided ReLUs: the MILP branched
    for points, values in ((ex.argmin[0], lower[0]), (ex.argmax[0], upper[0])):
        for point in points:  # in the ball, in the observation's units
            assert Ball(obs, eps * (1 + 1e-9), p).contains(point[None]).all()
        with torch.no_grad():
            q = net(torch.as_tensor(points)).numpy()
        np.testing.assert_allclose(np.diag(q), values, atol=MILP_FEASIBILITY)
    low, high = pgd_extremes(_AnyBatch(net), obs[0], eps, p, seed=1)
    assert np.all(lower <= low + 1e-7) and np.all(high <= upper + 1e-7)
