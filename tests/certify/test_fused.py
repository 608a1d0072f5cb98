"""The compiled kernel of two-hidden-layer nets against the numpy transform it replaces there.

Both compute the same bounds in different orders of their sums; each is within its rounding
margin of the exact values (``carrl.certify.kernel.rounding_margin``), so the two lie within twice
the margin of each other on any CPU. The comparisons run in float64: a CROWN slope decided at a
near tie (``u + l`` within a rounding of 0) may fall the other way in another order, which is
sound (any slope in [0, 1] is) but moves a bound by more than the margin; in float64 no drawn
problem comes near such a tie. Soundness itself (sampling, attacks, the MILP) is tested on every
technique in ``test_bounds`` and ``test_exact``, whose two-hidden-layer nets take this kernel
where ``fused.faster`` picks it.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from bound_checks import P_VALUES, make_problem, random_net
from hypothesis import given, settings
from hypothesis import strategies as st

from carrl.certify import CROWN, FAST_LIN, Ball, Relaxation, prepare
from carrl.certify.fused import faster, fits, two_hidden_bounds
from carrl.certify.kernel import bound_arrays, layer_input
from carrl.certify.linear import relaxation_kernel
from carrl.certify.network import LARGE_BATCH, q_network
from carrl.domains.collision_avoidance import (
    SENSED_POSITION,
    BatchedCollisionAvoidance,
    paper_cases,
)
from carrl.models import load_model

RELAXATIONS = (FAST_LIN, CROWN)


def both_kernels(net, ball: Ball, relaxation: Relaxation):
    """``(compiled, transform)``: each ``(lower, upper, margin)`` of ``bound_arrays``."""
    prepared = prepare(net)

    def compiled(net, x):  # at every batch (relaxation_kernel picks it for some only)
        return two_hidden_bounds(net, x, relaxation.compiled)

    transform = relaxation_kernel(relaxation, compiled=False)
    return tuple(bound_arrays(prepared, ball, kernel, relaxation.label)
                 for kernel in (compiled, transform))


def assert_within_twice_the_margin(compiled, transform) -> None:
    # the margin is rounding_margin(net, ball) in both, not the kernel's: one computation, bitwise
    np.testing.assert_array_equal(compiled[2], transform[2])
    allowed = 2 * compiled[2][:, None]
    for mine, theirs in zip(compiled[:2], transform[:2], strict=True):
        assert np.all(np.abs(mine - theirs) <= allowed), np.abs(mine - theirs).max()


@st.composite
def two_hidden_problems(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    sizes = [draw(st.integers(1, 6)), draw(st.integers(1, 12)), draw(st.integers(1, 12)),
             draw(st.integers(1, 5))]
    batch = draw(st.sampled_from([1, 3, LARGE_BATCH + 5]))  # large: only the moving inputs
    eps_kind = draw(st.sampled_from(["scalar", "vector", "batched"]))
    spread = draw(st.sampled_from([0.1, 0.5, 1.0, 2.0, 5.0]))
    return make_problem(seed, sizes, batch, eps_kind, spread)


@pytest.mark.parametrize("relaxation", RELAXATIONS, ids=lambda r: r.name)
@pytest.mark.parametrize("p", P_VALUES)
@settings(deadline=None)
@given(problem=two_hidden_problems())
def test_compiled_kernel_equals_the_transform_within_twice_the_margin(problem, p, relaxation):
    net, obs, eps = problem
    eps = np.where(np.random.default_rng(len(obs)).uniform(size=np.shape(eps)) < 0.2, 0.0, eps)
    assert fits(prepare(net))
    assert_within_twice_the_margin(*both_kernels(net, Ball(obs, eps, p), relaxation))


@pytest.mark.parametrize("relaxation", RELAXATIONS, ids=lambda r: r.name)
def test_on_the_shipped_network_where_the_benchmark_times_it(relaxation):
    """The paper's test cases stepped, the sensor's ball: float64, as CARRL decides."""
    net = q_network(load_model("collision-avoidance")).double()
    env = BatchedCollisionAvoidance(paper_cases(0, 40), "noncoop")
    obs = np.concatenate([env.reset()] + [env.step(np.full(40, a))[0] for a in (0, 3, 7)])
    ball = SENSED_POSITION.ball(obs, SENSED_POSITION.errors(0.1), math.inf)
    x = layer_input(prepare(net), ball)
    assert np.any((x.z1 - x.radius1 < 0) & (x.z1 + x.radius1 > 0))  # the sign-dependent part
    assert_within_twice_the_margin(*both_kernels(net, ball, relaxation))


def test_float32_bounds_contain_the_exact_q_values_of_sampled_points():
    """float32 arithmetic, CROWN's near ties included, against float64 Q-values of the same net."""
    net = random_net(11, [11, 64, 64, 11], dtype=torch.float32)
    exact = copy.deepcopy(net).double()
    rng = np.random.default_rng(11)
    obs = rng.normal(size=(LARGE_BATCH + 3, 11))
    eps = np.zeros(11)
    eps[[4, 5, 6]] = 0.3
    for relaxation in RELAXATIONS:
        lower, upper, _ = bound_arrays(prepare(net), Ball(obs, eps, math.inf),
                                       relaxation_kernel(relaxation), relaxation.label)
        assert lower.dtype == np.float32
        for _ in range(30):
            s = obs + rng.uniform(-1, 1, size=obs.shape) * eps
            with torch.no_grad():
                q = exact(torch.as_tensor(s)).numpy()
            assert np.all(lower <= q) and np.all(q <= upper)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's overflow in the first layer
@pytest.mark.parametrize("relaxation", RELAXATIONS, ids=lambda r: r.name)
@pytest.mark.parametrize("layer", [1, 2])
def test_overflow_raises_naming_the_layer(relaxation, layer):
    net = random_net(5, [3, 4, 4, 2], dtype=torch.float32)
    with torch.no_grad():
        net[layer * 2 - 2].weight.mul_(1e30 if layer == 1 else 1e36)  # finite weights
    ball = Ball(np.zeros((2, 3)), 1e10 if layer == 1 else 1e3)  # whose products overflow
    with pytest.raises(ValueError, match=f"bounds of layer {layer} overflowed.*eps is too large"):
        bound_arrays(prepare(net), ball, relaxation_kernel(relaxation), relaxation.label)


def test_only_two_hidden_layer_nets_and_named_rules_take_the_compiled_kernel():
    shallow, deep = random_net(1, [3, 5, 2]), random_net(1, [3, 5, 5, 5, 2])
    assert fits(prepare(random_net(1, [3, 5, 5, 2])))
    assert not fits(prepare(shallow)) and not fits(prepare(deep))
    ball = Ball(np.zeros((1, 3)), 0.5)
    with pytest.raises(ValueError, match="two hidden layers, not 3"):
        two_hidden_bounds(prepare(deep), layer_input(prepare(deep), ball), "adaptive")
    net = random_net(1, [3, 5, 5, 2])
    with pytest.raises(ValueError, match="unknown lower-slope rule 'steep'"):
        two_hidden_bounds(prepare(net), layer_input(prepare(net), ball), "steep")
    with pytest.raises(ValueError, match="names no rule of the compiled kernel"):
        Relaxation("mine", "Mine", CROWN.lower_slope, compiled="steep")
    # a rule the compiled kernel does not know runs the numpy transform: bitwise equal to it (the
    # same code on the same arrays in one process, on any CPU)
    mine = Relaxation("mine", "Mine", CROWN.lower_slope)
    prepared, x = prepare(net), layer_input(prepare(net), ball)
    for got, want in zip(relaxation_kernel(mine)(prepared, x),
                         relaxation_kernel(CROWN, compiled=False)(prepared, x), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("sizes, small, large", [
    ([3, 6, 6, 2], ("fast-lin", "crown"), ("crown",)),  # large batches: CROWN only
    ([100, 600, 100, 2], (), ()),  # n_0 n_1 + n_1 n_2 > SMALL_NET: never
])
def test_the_compiled_kernel_runs_where_it_was_measured_faster(sizes, small, large):
    """``fused.faster``, through ``relaxation_kernel``: bitwise the kernel it names (the same code
    on the same arrays in one process, so equal on any CPU)."""
    net = prepare(random_net(2, sizes))
    rng = np.random.default_rng(2)
    for batch, compiled_for in ((LARGE_BATCH - 1, small), (LARGE_BATCH, large)):
        x = layer_input(net, Ball(rng.normal(size=(batch, sizes[0])), 0.05))
        for relaxation in RELAXATIONS:
            expected = relaxation.name in compiled_for
            assert faster(net, batch, relaxation.shares_lines) == expected
            want = (two_hidden_bounds(net, x, relaxation.compiled) if expected
                    else relaxation_kernel(relaxation, compiled=False)(net, x))
            for got, w in zip(relaxation_kernel(relaxation)(net, x), want, strict=True):
                np.testing.assert_array_equal(got, w)
