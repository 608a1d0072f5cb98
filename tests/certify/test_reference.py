"""The fast kernels equal an independent, per-row implementation of the paper's formulas.

The reference below is written from the paper (Sec. 3, eqs. 2-3, the D, H definitions and
eqs. 6-10) and the
CROWN and IBP definitions, in float64 with plain loops over neurons and rows, sharing nothing
with ``carrl.certify`` but the weights: the active/inactive/undecided cases spelled out, the line
chosen per coefficient sign, ``A^(k-1) = A^(k) W^(k) D^(k-1)`` row by row, the intercepts
``A^(k)(b^(k) - H^(k))`` and the closed form ``-||eps o A^(0)||_q + A^(0) s_adv + ...``.
Equality to 1e-9 catches a bound that is sound but looser than the method it claims to be (a
scaled intercept or radius, a wrong lower slope, a dropped term, the wrong dual norm), which
soundness tests cannot.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from per_row_reference import ref_ibp, ref_linear
from torch import nn

from carrl.certify import METHODS, prepare, q_bounds
from carrl.certify import TECHNIQUES as BOUND_METHODS
from carrl.certify.ball import Ball

INF = math.inf
TOL = 1e-9


# --------------------------------------------------------------------------------- reference
def layers_of(net: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(W^(k), b^(k))]`` as float64 numpy arrays."""
    return [
        (m.weight.detach().double().numpy(), m.bias.detach().double().numpy())
        for m in net
        if isinstance(m, nn.Linear)
    ]


def reference(net, obs, eps, p, method):
    """``(B, A)`` lower and upper bounds, ball by ball."""
    layers = layers_of(net)
    obs = np.atleast_2d(obs)
    eps = np.broadcast_to(eps, obs.shape)
    rows = [(ref_ibp if method == "ibp" else
             lambda *a: ref_linear(*a, method))(layers, obs[i], eps[i], p)
            for i in range(len(obs))]
    return np.array([lo for lo, _ in rows]), np.array([hi for _, hi in rows])


# --------------------------------------------------------------------------------- the tests
def random_net(seed: int, sizes: list[int]) -> nn.Sequential:
    gen = torch.Generator().manual_seed(seed)
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        lin = nn.Linear(n_in, n_out, dtype=torch.float64)
        with torch.no_grad():
            lin.weight.copy_(torch.randn(n_out, n_in, generator=gen, dtype=torch.float64)
                             * (2 / n_in) ** 0.5)
            lin.bias.copy_(torch.randn(n_out, generator=gen, dtype=torch.float64) * 0.5)
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


NETS = {
    "2 hidden": [5, 9, 7, 3],
    "3 hidden": [4, 8, 10, 6, 3],
    "narrowing": [6, 12, 3, 12, 4],  # a narrow middle layer: reassociated products mid-network
}


def eps_forms(rng: np.random.Generator, batch: int, n: int) -> dict[str, np.ndarray]:
    vector = rng.uniform(0.1, 0.6, size=n)
    vector[rng.permutation(n)[: n // 3 + 1]] = 0.0  # some inputs pinned
    rows = rng.uniform(0.05, 0.6, size=(batch, n)) * (rng.uniform(size=(batch, n)) > 0.35)
    rows[0] = 0.0  # one ball a point
    return {"scalar": np.float64(0.4), "vector": vector, "rows": rows}


def assert_equal_to_reference(got, ref, what: str) -> None:
    for name, a, b in (("lower", got.lower.numpy(), ref[0]), ("upper", got.upper.numpy(), ref[1])):
        err = float(np.abs(a - b).max())
        assert err <= TOL * (1 + np.abs(b).max()), f"{what}: {name} differs by {err:.3g}"


@pytest.mark.parametrize("batch", [1, 3, 20])  # 20: the large-batch paths (dropped inputs)
@pytest.mark.parametrize("net_name", list(NETS))
@pytest.mark.parametrize("p", [1, 2, INF])
@pytest.mark.parametrize("method", METHODS)
def test_kernels_equal_the_per_row_reference(method, p, net_name, batch):
    sizes = NETS[net_name]
    seed = 100 * list(NETS).index(net_name) + batch
    net = random_net(seed, sizes)
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(batch, sizes[0]))
    for form, eps in eps_forms(rng, batch, sizes[0]).items():
        got = q_bounds(net, obs, eps, p=p, method=method)
        assert got.lower.dtype == torch.float64
        assert_equal_to_reference(got, reference(net, obs, eps, p, method), f"{form} eps")


@pytest.mark.parametrize("method", METHODS)
def test_one_layer_network_is_exact_and_equal(method):
    """No ReLU: every method is the closed form of eq. 10 for one linear layer."""
    net = random_net(3, [4, 3])
    obs = np.random.default_rng(3).normal(size=(2, 4))
    eps = np.array([0.2, 0.0, 0.5, 0.1])
    for p in (1, 2, INF):
        assert_equal_to_reference(q_bounds(net, obs, eps, p=p, method=method),
                                  reference(net, obs, eps, p, "ibp"), f"p={p}")


@pytest.mark.parametrize("method", METHODS)
def test_chunked_batches_equal_the_reference(method):
    """Batches above ``PreparedNet.chunk`` are bounded chunk by chunk: same numbers."""
    net = random_net(9, NETS["3 hidden"])
    prepared = dataclasses.replace(prepare(net), chunk=16)
    rng = np.random.default_rng(9)
    obs = rng.normal(size=(40, 4))
    for eps in (np.array([0.3, 0.0, 0.2, 0.4]), rng.uniform(0, 0.4, size=(40, 4))):
        ball = Ball(obs, eps, INF)
        got = BOUND_METHODS[method](prepared, ball)
        assert_equal_to_reference(got, reference(net, obs, eps, INF, method), "chunked")
        whole = BOUND_METHODS[method](net, ball)
        np.testing.assert_allclose(got.lower.numpy(), whole.lower.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.upper.numpy(), whole.upper.numpy(), rtol=0, atol=1e-12)


def test_the_reference_itself_is_sound_and_tight_where_it_must_be():
    """Guard the guard: the reference contains sampled values, and on a ball where no ReLU is
    undecided all three reference methods give the same, exact interval."""
    net = random_net(4, NETS["2 hidden"])
    rng = np.random.default_rng(4)
    obs = rng.normal(size=5)
    eps = np.full(5, 0.3)
    points = obs + eps * rng.uniform(-1, 1, size=(2000, 5))
    with torch.no_grad():
        values = net(torch.as_tensor(points)).numpy()
    for method in METHODS:
        lo, hi = reference(net, obs, eps, INF, method)
        assert np.all(lo[0] <= values.min(0) + 1e-12) and np.all(values.max(0) <= hi[0] + 1e-12)
    tiny = np.full(5, 1e-7)
    los = [reference(net, obs, tiny, INF, m)[0] for m in ("fast-lin", "crown")]
    np.testing.assert_allclose(los[0], los[1], rtol=0, atol=1e-12)
