"""Conversion of user networks (Sequential, SB3 DQN, QNetwork) to the shapes the math uses."""

import numpy as np
import pytest
import torch
from stable_baselines3 import DQN
from torch import nn

from carrl.certify.network import _from_arrays, linear_relu_layers, q_network
from carrl.certify.rounding import sum_tolerance


def test_sequential_layers_round_trip():
    net = nn.Sequential(nn.Flatten(), nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))
    layers = linear_relu_layers(net)
    assert [tuple(w.shape) for w, _ in layers] == [(5, 3), (2, 5)]
    x = torch.randn(4, 3)
    (w1, b1), (w2, b2) = layers
    assert torch.allclose(torch.relu(x @ w1.T + b1) @ w2.T + b2, net(x))


def test_sb3_dqn_and_qnetwork(tmp_path):
    import gymnasium as gym

    model = DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs={"net_arch": [4, 4]})
    seq = q_network(model)
    assert seq is model.q_net.q_net
    assert q_network(model.q_net) is seq
    obs = torch.randn(7, 4)
    assert torch.allclose(seq(obs), model.q_net(obs))
    assert len(linear_relu_layers(model)) == 3


@pytest.mark.parametrize(
    "net, message",
    [
        (nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)), "Tanh"),
        (nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2)), "two Linear"),
        (nn.Sequential(nn.Linear(3, 4), nn.ReLU()), "ends with a ReLU"),
        (nn.Sequential(nn.ReLU(), nn.Linear(3, 4)), "ReLU must follow"),
    ],
)
def test_unsupported_networks_raise_type_error(net, message):
    with pytest.raises(TypeError, match=message):
        linear_relu_layers(net)


def test_unknown_object_raises_type_error():
    with pytest.raises(TypeError, match="Sequential"):
        q_network(object())


@pytest.mark.parametrize("divisor", [None, 255.0])
def test_peak_magnitude_is_the_largest_output_magnitude(divisor):
    """The same float64 products in the other orientation: within two roundings of the chain's
    dot products (n_0 terms and the offset, all non-negative) relative to the value."""
    rng = np.random.default_rng(3)
    weights = [rng.normal(size=(7, 5)), rng.normal(size=(4, 7))]
    biases = [rng.normal(size=7), rng.normal(size=4)]
    net = _from_arrays(weights, biases, input_divisor=divisor)
    center, eps = rng.normal(size=(300, 5)) * 10, rng.uniform(0, 1, size=(300, 5))
    expected = net.magnitude(center, eps).max(axis=1)
    got = net.peak_magnitude(center, eps)
    assert got.shape == (300,)
    assert sum_tolerance(5 + 1).allows(expected, got).all()
    # the maximum, not another output: the second largest is further away than the tolerance
    second = np.sort(net.magnitude(center, eps), axis=1)[:, -2]
    assert not sum_tolerance(5 + 1).allows(second, got).any()
