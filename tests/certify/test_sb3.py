"""carrl.certify.sb3: the bounds are of the function ``model.q_net`` computes, SB3's
preprocessing included, for every policy shape accepted; the others are refused."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

from carrl.certify import prepare, q_bounds, q_network
from carrl.certify.network import linear_relu_layers
from carrl.certify.rounding import chain_tolerance
from carrl.policy import CARRLPolicy, forward_margin


class _SpaceEnv(gym.Env):
    """A do-nothing env with a given observation space (SB3 reads only the spaces)."""

    def __init__(self, space: spaces.Space, n_actions: int = 3) -> None:
        self.observation_space = space
        self.action_space = spaces.Discrete(n_actions)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class MinAtarStyleCNN(NatureCNN):
    """A NatureCNN subclass keeping its forward: one 3x3 conv of 16 channels, a 32-unit layer."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 32,
                 normalized_image: bool = False) -> None:
        BaseFeaturesExtractor.__init__(self, observation_space, features_dim)
        channels, height, width = observation_space.shape
        self.cnn = nn.Sequential(nn.Conv2d(channels, 16, 3), nn.ReLU(), nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(16 * (height - 2) * (width - 2), features_dim),
                                    nn.ReLU())


class OwnForwardCNN(MinAtarStyleCNN):
    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations * 2))


class OwnForwardFlatten(FlattenExtractor):
    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.flatten(observations) ** 2


IMAGE = spaces.Box(0, 255, (1, 36, 36), np.uint8)
SMALL_IMAGE = spaces.Box(0, 255, (2, 6, 6), np.uint8)
BINARY_GRID = spaces.Box(0.0, 1.0, (4, 10, 10), np.float32)


def _dqn(policy: str, space: spaces.Space, **policy_kwargs) -> DQN:
    return DQN(policy, _SpaceEnv(space), policy_kwargs=policy_kwargs, buffer_size=10, seed=0,
               device="cpu")


SHAPES = {
    "MlpPolicy on a vector": lambda: _dqn("MlpPolicy", spaces.Box(-1, 1, (5,), np.float32),
                                          net_arch=[8, 8]),
    "MlpPolicy on a uint8 image (/ 255)": lambda: _dqn("MlpPolicy", SMALL_IMAGE, net_arch=[8]),
    "CnnPolicy, NatureCNN on a uint8 image (/ 255)": lambda: _dqn(
        "CnnPolicy", IMAGE, features_extractor_kwargs={"features_dim": 16}),
    "CnnPolicy, a NatureCNN subclass on a float grid": lambda: _dqn(
        "CnnPolicy", BINARY_GRID, features_extractor_class=MinAtarStyleCNN, net_arch=[],
        normalize_images=False),
}


@pytest.mark.parametrize("shape", list(SHAPES))
def test_bounds_at_eps_zero_are_the_q_values_sb3_computes(shape):
    model = SHAPES[shape]()
    space = model.observation_space
    space.seed(1)
    obs = np.stack([space.sample() for _ in range(5)])
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(obs)).numpy().astype(np.float64)
    flat = obs.reshape(len(obs), -1)
    prepared = prepare(model)
    # float32, the default: sound. SB3's float32 pass is within a forward pass's worst-case
    # rounding of the exact values the bounds hold.
    slack = forward_margin(prepared, flat)[:, None]
    for net in (model, model.q_net):
        bounds = q_bounds(net, flat, 0.0)
        lower, upper = bounds.lower.double().numpy(), bounds.upper.double().numpy()
        assert np.all(lower <= q + slack) and np.all(q - slack <= upper)
    # float64: the bounds are the exact Q-values, which SB3's float32 pass meets to first order
    exact = q_bounds(model, flat, 0.0, dtype=torch.float64)
    n = sum(prepared.fan_ins) + prepared.depth
    tol = chain_tolerance(n, np.abs(q).max(), evaluations=1).atol + exact.margin.max()
    assert np.abs(exact.lower.numpy() - q).max() <= tol
    assert np.abs(exact.upper.numpy() - q).max() <= tol
    with torch.no_grad():  # the Sequential carrl evaluates is model.q_net on flat observations:
        # the same torch operations on the same numbers and shapes, so the same float32 values
        np.testing.assert_array_equal(
            q_network(model)(torch.as_tensor(flat)).numpy().astype(np.float64), q)
    assert q_network(model) is q_network(model.q_net)  # made once: the snapshot stays cached
    assert prepare(model) is prepared


def test_a_nonzero_ball_encloses_every_frame_sb3_sees_in_it():
    model = SHAPES["CnnPolicy, NatureCNN on a uint8 image (/ 255)"]()
    rng = np.random.default_rng(0)
    center = rng.integers(2, 254, size=(1, 36 * 36)).astype(np.float64)
    frames = (center + rng.integers(-2, 3, size=(300, 36 * 36))).astype(np.uint8)
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(frames.reshape(300, 1, 36, 36))).numpy()
    for method in ("ibp", "fast-lin", "crown"):
        bounds = q_bounds(model, center, 2.0, method=method)  # +-2 grey levels
        assert np.all(bounds.lower.numpy() <= q.min(0) + 1e-6)
        assert np.all(q.max(0) <= bounds.upper.numpy() + 1e-6)


def test_carrl_policy_takes_a_cnn_policy_model_as_it_is():
    model = SHAPES["CnnPolicy, a NatureCNN subclass on a float grid"]()
    rng = np.random.default_rng(2)
    obs = (rng.uniform(size=(6, 4, 10, 10)) < 0.2).astype(np.float32)
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(obs)).numpy().astype(np.float64)
    greedy = q.argmax(1)
    # SB3's float32 pass and carrl's float32 bounds each lie within their rounding of the exact
    # Q-values: the greedy action is the same on any machine where its lead exceeds both
    flat = obs.reshape(6, -1)
    top = np.sort(q, axis=1)
    rounding = forward_margin(prepare(model), flat) + q_bounds(model, flat, 0.0).margin
    clear = top[:, -1] - top[:, -2] > 2 * rounding
    assert clear.sum() >= 5, (top[:, -1] - top[:, -2], rounding)
    nominal = CARRLPolicy(model, 0.0, dtype=torch.float32)
    actions, _ = nominal.predict(flat)
    np.testing.assert_array_equal(actions[clear], greedy[clear])
    robust = CARRLPolicy(model, 0.01, method="crown")
    decision = robust.decide(obs.reshape(6, -1))
    bounds = q_bounds(model, obs.reshape(6, -1), 0.01, method="crown", dtype=torch.float64)
    np.testing.assert_array_equal(decision.actions, bounds.lower.numpy().argmax(1))
    assert len(linear_relu_layers(model)) == 3 and prepare(model).in_shape == (4, 10, 10)
    images, _ = nominal.predict(obs)  # the env's (B, C, H, W) frames as they come
    np.testing.assert_array_equal(images, actions)  # the same numbers, flat or as images
    one, _ = nominal.predict(obs[2])
    assert one.shape == () and one == actions[2]
    as_images = q_bounds(model, obs, np.full((4, 10, 10), 0.01), method="crown",
                         dtype=torch.float64)
    torch.testing.assert_close(as_images.lower, bounds.lower, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"\(B, \*\(4, 10, 10\)\) images"):
        q_bounds(model, obs[:, :3], 0.01)


@pytest.mark.parametrize("make, message", [
    (lambda: _dqn("MlpPolicy", spaces.Discrete(5)), "one-hot"),
    (lambda: _dqn("MlpPolicy", spaces.MultiDiscrete([3, 4])), "one-hot"),
    (lambda: _dqn("MultiInputPolicy", spaces.Dict({"a": spaces.Box(-1, 1, (2,))})),
     "observation space Dict"),
    (lambda: _dqn("CnnPolicy", BINARY_GRID, features_extractor_class=OwnForwardCNN,
                  normalize_images=False), "OwnForwardCNN"),
    (lambda: _dqn("MlpPolicy", spaces.Box(-1, 1, (3,)), features_extractor_class=OwnForwardFlatten),
     "OwnForwardFlatten"),
])
def test_what_sb3_computes_but_carrl_cannot_bound_is_refused(make, message):
    model = make()
    with pytest.raises(TypeError, match=message):
        q_bounds(model, np.zeros((1, 3)), 0.0)
    with pytest.raises(TypeError, match=message):
        CARRLPolicy(model, 0.1)


class _OwnForwardQNetwork(QNetwork):
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return super().forward(obs) * 2


def test_a_qnetwork_with_its_own_forward_or_hooks_is_refused():
    model = SHAPES["MlpPolicy on a vector"]()
    model.q_net.__class__ = _OwnForwardQNetwork
    with pytest.raises(TypeError, match="overrides QNetwork.forward"):
        q_network(model)
    model = SHAPES["MlpPolicy on a vector"]()
    model.q_net.register_forward_hook(lambda m, i, o: o + 1)
    with pytest.raises(TypeError, match="hooks"):
        q_network(model)
