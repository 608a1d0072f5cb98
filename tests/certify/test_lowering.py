"""carrl.certify.lowering: a Conv2d's dense matrix is the conv; unboundable layers are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conv_checks import conv_cases
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from carrl.certify import prepare, q_bounds
from carrl.certify.lowering import ObservationScale, conv_to_dense, lower
from carrl.certify.network import linear_relu_layers
from carrl.certify.rounding import gamma
from carrl.policy import forward_margin


@pytest.mark.filterwarnings("ignore:Using padding='same'")
@settings(max_examples=120, deadline=None)
@given(case=conv_cases(), seed=st.integers(0, 2**31 - 1))
def test_conv_to_dense_is_the_conv(case, seed):
    """``W x + b`` equals ``conv(x)`` within two evaluations' rounding: ``2 gamma_n`` of the terms'
    magnitudes, ``n`` = taps per output + 1 (the bias), in float32 and float64."""
    conv, shape = case
    torch.manual_seed(seed)
    for param in (conv.weight, conv.bias):
        if param is not None:
            nn.init.normal_(param)
    for dtype, np_dtype in ((torch.float32, np.float32), (torch.float64, np.float64)):
        layer = conv.to(dtype)
        x = torch.randn(4, *shape, dtype=dtype)
        dense, bias, out_shape = conv_to_dense(layer, shape)
        assert dense.dtype == bias.dtype == np_dtype
        with torch.no_grad():
            want = layer(x)
        assert tuple(want.shape[1:]) == out_shape
        flat = x.reshape(4, -1).numpy()
        got = flat @ dense.T + bias
        magnitude = np.abs(flat).astype(np.float64) @ np.abs(dense.T).astype(np.float64) \
            + np.abs(bias)
        taps = conv.in_channels // conv.groups * conv.kernel_size[0] * conv.kernel_size[1]
        tol = 2 * gamma(taps + 1, np_dtype) * magnitude
        assert np.all(np.abs(got - want.reshape(4, -1).numpy()) <= tol)


def test_dense_entries_are_copies_of_the_kernel():
    conv = nn.Conv2d(3, 5, 3, stride=1)
    dense, bias, (co, ho, wo) = conv_to_dense(conv, (3, 10, 10))
    assert dense.shape == (5 * 8 * 8, 300)
    assert np.count_nonzero(dense) == co * ho * wo * 3 * 9
    row = dense[(2 * ho + 4) * wo + 5].reshape(3, 10, 10)  # output channel 2, pixel (4, 5)
    assert np.array_equal(row[:, 4:7, 5:8], conv.weight[2].detach().numpy())
    assert np.array_equal(bias, np.repeat(conv.bias.detach().numpy(), 64))


def test_a_minatar_sized_conv_is_a_1024_by_400_matrix():
    dense, _, out = conv_to_dense(nn.Conv2d(4, 16, 3), (4, 10, 10))
    assert dense.shape == (1024, 400) and out == (16, 8, 8)
    with pytest.raises(ValueError, match="too large for dense lowering"):
        conv_to_dense(nn.Conv2d(4, 16, 3), (4, 84, 84))


def _conv_net(seed: int = 0, dtype=torch.float64) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Unflatten(1, (2, 7, 7)), nn.Conv2d(2, 4, 3, padding=1), nn.ReLU(),
        nn.Conv2d(4, 3, 3, stride=2, dilation=1), nn.ReLU(), nn.Flatten(), nn.Linear(27, 10),
        nn.ReLU(), nn.Dropout(0.5), nn.Linear(10, 4)).to(dtype).eval()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_prepared_conv_net_computes_the_torch_net(dtype):
    net = _conv_net(1, dtype)
    x = torch.randn(6, 98, dtype=dtype)
    prepared = prepare(net)
    assert prepared.in_shape == (2, 7, 7) and prepared.n_inputs == 98 and prepared.depth == 4
    assert prepared.dtype == dtype and prepared.input_divisor is None
    with torch.no_grad():
        want = net(x).numpy()
    margin = forward_margin(prepared, x.numpy())[:, None]
    assert np.all(np.abs(prepared.forward(x.numpy()) - want) <= 2 * margin)
    assert np.all(np.abs(prepared.torch_forward(x).detach().numpy() - want) <= 2 * margin)
    assert [tuple(w.shape) for w, _ in linear_relu_layers(net)] == [(196, 98), (27, 196),
                                                                    (10, 27), (4, 10)]
    assert prepare(net) is prepared  # cached
    with torch.no_grad():
        net[1].weight.mul_(2.0)  # a conv trained further is snapshotted again
    assert prepare(net) is not prepared


def test_dropout_in_train_mode_is_refused_even_after_an_eval_snapshot():
    net = _conv_net()
    prepare(net)
    net.train()
    with pytest.raises(TypeError, match="Dropout in training mode"):
        prepare(net)


def test_the_observation_scale_maps_the_ball_not_the_weights():
    torch.manual_seed(3)
    body = [nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 2), nn.ReLU(), nn.Flatten(),
            nn.Linear(18, 3)]
    scaled = nn.Sequential(ObservationScale(255.0), *body).double()
    plain = nn.Sequential(*body).double()
    assert np.array_equal(prepare(scaled).W[1], prepare(plain).W[1])  # the net's own weights
    obs = np.random.default_rng(0).integers(0, 256, size=(3, 16)).astype(np.float64)
    for method in ("ibp", "fast-lin", "crown"):
        got = q_bounds(scaled, obs, 2.0, method=method)  # eps in grey levels
        want = q_bounds(plain, obs / 255.0, 2.0 / 255.0, method=method)
        # the same float64 operations on the same numbers (c / 255, eps / 255): equal
        assert torch.equal(got.lower, want.lower) and torch.equal(got.upper, want.upper)


class _Hooked(nn.Linear):
    pass


def _hooked() -> nn.Sequential:
    layer = nn.Linear(3, 2)
    layer.register_forward_hook(lambda m, i, o: o * 2)
    return nn.Sequential(layer)


@pytest.mark.parametrize("layers, error, message", [
    ([nn.Conv2d(1, 2, 3), nn.ReLU(), nn.Flatten(), nn.Linear(8, 2)], TypeError,
     r"nn.Unflatten\(1, \(C, H, W\)\)"),
    ([nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 3), nn.ReLU(), nn.Linear(2, 2)], TypeError,
     "put an nn.Flatten"),
    ([nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 3), nn.MaxPool2d(2), nn.Flatten(),
      nn.Linear(2, 2)], TypeError, "MaxPool2d"),
    ([nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 3), nn.AvgPool2d(2), nn.Flatten(),
      nn.Linear(2, 2)], TypeError, "AvgPool2d"),
    ([nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 3), nn.BatchNorm2d(2), nn.ReLU(), nn.Flatten(),
      nn.Linear(8, 2)], TypeError, "BatchNorm2d .*fold it"),
    ([nn.Linear(3, 4), nn.ReLU(), nn.Dropout(0.1), nn.Linear(4, 2)], TypeError,
     "Dropout in training mode"),
    ([nn.MultiheadAttention(4, 2), nn.Linear(4, 2)], TypeError, "MultiheadAttention"),
    ([nn.Sequential(nn.Linear(3, 4)), nn.ReLU(), nn.Linear(4, 2)], TypeError, "nested"),
    ([nn.Linear(3, 4), nn.ReLU(), ObservationScale(255.0), nn.Linear(4, 2)], TypeError,
     "only come first"),
    ([nn.Unflatten(1, (1, 4, 4)), nn.Conv2d(1, 2, 3), nn.Conv2d(2, 2, 1), nn.Flatten(),
      nn.Linear(8, 2)], TypeError, "two Linear/Conv2d"),
    ([nn.Unflatten(1, (3, 4, 4)), nn.Conv2d(1, 2, 3), nn.ReLU(), nn.Flatten(), nn.Linear(8, 2)],
     ValueError, "expects 1 input channels"),
    ([nn.Linear(3, 4), nn.ReLU(), nn.Flatten(start_dim=0), nn.Linear(4, 2)], TypeError,
     "only Flatten"),
])
def test_unboundable_layers_are_refused_saying_why(layers, error, message):
    with pytest.raises(error, match=message):
        lower(nn.Sequential(*layers))


def test_hooks_and_unknown_layers_are_refused():
    with pytest.raises(TypeError, match="forward hooks"):
        prepare(_hooked())
    with pytest.raises(TypeError, match="GELU"):
        prepare(nn.Sequential(nn.Linear(3, 4), nn.GELU(), nn.Linear(4, 2)))
    with pytest.raises(TypeError, match="Conv1d"):
        prepare(nn.Sequential(nn.Unflatten(1, (1, 5)), nn.Conv1d(1, 1, 2), nn.Flatten(),
                              nn.ReLU(), nn.Linear(4, 2)))
