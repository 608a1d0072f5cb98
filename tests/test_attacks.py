"""Tests of carrl.attacks: uniform noise, FGST, PGD and the observation wrappers."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from nets import random_net  # tests/nets.py
from torch import nn

from carrl.attacks import (
    FGST,
    PGD,
    NoPerturbation,
    PerturbedBatch,
    PerturbedObservation,
    UniformNoise,
    make_perturbation,
)

torch.set_num_threads(1)


def known_net() -> nn.Sequential:
    """Q = (s0, 0.5 + 0.1 s1, -s0) for |s| < 10: the hidden ReLUs are always active."""
    net = nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 3))
    with torch.no_grad():
        net[0].weight.copy_(torch.eye(2))
        net[0].bias.fill_(10.0)
        net[2].weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 0.1], [-1.0, 0.0]]))
        net[2].bias.copy_(torch.tensor([-10.0, 0.5 - 1.0, 10.0]))
    return net


def ce_to_worst(net: nn.Sequential, s: np.ndarray, s0: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        target = net(torch.as_tensor(s0)).argmin(dim=1)
        logits = net(torch.as_tensor(s))
        return nn.functional.cross_entropy(logits, target, reduction="none").numpy()


def test_fgst_known_net_moves_towards_worst_action() -> None:
    net = known_net()
    s0 = np.array([[0.2, 0.0]], dtype=np.float32)
    with torch.no_grad():
        assert net(torch.as_tensor(s0)).argmax().item() == 1  # nominal: action 1 (0.5)
    # The worst nominal action is 2 (-s0); to make it look best the attack must lower s0.
    adv = FGST(net, 0.3, mask=[0])(s0)
    np.testing.assert_allclose(adv, [[0.2 - 0.3, 0.0]], atol=1e-6)
    adv = FGST(net, 1.0, mask=[0])(s0)
    with torch.no_grad():
        assert net(torch.as_tensor(adv)).argmax().item() == 2  # now the agent picks the worst
    # Dimension 1 has a non-zero gradient but is not in the mask: untouched.
    assert adv[0, 1] == 0.0


def test_fgst_analytic_gradient_sign() -> None:
    """On the known (affine) net the step is -eps * sign(W^T (softmax(Q) - onehot(worst)))."""
    net = known_net()
    rng = np.random.default_rng(0)
    s0 = rng.uniform(-2, 2, size=(64, 2)).astype(np.float32)
    q = s0 @ np.array([[1.0, 0.0, -1.0], [0.0, 0.1, 0.0]]) + np.array([0.0, 0.5, 0.0])
    p = np.exp(q - q.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    onehot = np.eye(3)[q.argmin(1)]
    grad = (p - onehot) @ np.array([[1.0, 0.0], [0.0, 0.1], [-1.0, 0.0]])
    expected = s0 - 0.25 * np.sign(grad)
    np.testing.assert_allclose(FGST(net, 0.25, mask=None)(s0), expected, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    eps_adv=st.floats(0.01, 2.0),
    mask=st.lists(st.integers(0, 5), min_size=1, max_size=6, unique=True),
)
def test_fgst_lies_on_the_box_boundary(seed: int, eps_adv: float, mask: list[int]) -> None:
    net = random_net(seed)
    s0 = np.random.default_rng(seed).normal(size=(32, 6)).astype(np.float32)
    delta = FGST(net, eps_adv, mask=mask)(s0) - s0
    others = np.setdiff1d(np.arange(6), mask)
    np.testing.assert_allclose(np.abs(delta[:, mask]), eps_adv, rtol=1e-5, atol=1e-6)
    assert (delta[:, others] == 0).all()


def test_fgst_lowers_the_targeted_loss_and_pgd_is_at_least_as_strong() -> None:
    net = random_net(3)
    s0 = np.random.default_rng(3).normal(size=(256, 6)).astype(np.float32)
    eps_adv, mask = 0.2, [1, 2]
    fgst = FGST(net, eps_adv, mask)(s0)
    pgd = PGD(net, eps_adv, mask, steps=20)(s0)
    base, l_fgst, l_pgd = (ce_to_worst(net, s, s0) for s in (s0, fgst, pgd))
    assert (l_fgst < base).mean() > 0.9  # a first-order step: lowers the loss almost always
    assert (l_pgd <= l_fgst + 1e-6).all()  # never weaker than FGST on its objective
    assert l_pgd.mean() < l_fgst.mean()  # and strictly stronger on average
    delta = pgd - s0
    assert (np.abs(delta[:, mask]) <= eps_adv + 1e-6).all()
    assert (delta[:, [0, 3, 4, 5]] == 0).all()
    with torch.no_grad():
        target = net(torch.as_tensor(s0)).argmin(1).numpy()
        hit_f = (net(torch.as_tensor(fgst)).argmax(1).numpy() == target).mean()
        hit_p = (net(torch.as_tensor(pgd)).argmax(1).numpy() == target).mean()
    assert hit_p >= hit_f


def test_attack_accepts_sb3_model_and_single_observation() -> None:
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [4, 4]}, seed=0,
                learning_starts=0, device="cpu")
    obs = np.array([0.01, -0.02, 0.03, 0.04], dtype=np.float32)
    adv = FGST(model, 0.05)(obs)
    assert adv.shape == (4,) and adv.dtype == np.float32
    np.testing.assert_allclose(np.abs(adv - obs), 0.05, atol=1e-6)


def test_uniform_noise_range_seed_and_common_random_numbers() -> None:
    obs = np.zeros((2000, 11), dtype=np.float32)
    a = UniformNoise(0.4, mask=[4, 5], seed=7)(obs)
    assert (a[:, [4, 5]] != 0).all() and (np.delete(a, [4, 5], axis=1) == 0).all()
    assert np.abs(a).max() <= 0.4 and np.abs(a).max() > 0.39
    assert abs(a[:, 4].mean()) < 0.03  # centred
    np.testing.assert_array_equal(a, UniformNoise(0.4, mask=[4, 5], seed=7)(obs))
    assert not np.array_equal(a, UniformNoise(0.4, mask=[4, 5], seed=8)(obs))
    half = UniformNoise(0.2, mask=[4, 5], seed=7)(obs)  # same seed: the same noise, scaled
    np.testing.assert_allclose(half, a / 2, atol=1e-6)
    noise = UniformNoise(0.4, mask=[4, 5], seed=7)
    first = noise(obs[:5])
    noise.reset()
    np.testing.assert_array_equal(noise(obs[:5]), first)
    boolean = UniformNoise(0.4, mask=np.arange(11) >= 9, seed=0)(obs[:3])
    assert (boolean[:, :9] == 0).all() and (boolean[:, 9:] != 0).all()


def test_zero_magnitudes_and_identity() -> None:
    net = random_net(0)
    s0 = np.random.default_rng(0).normal(size=(8, 6)).astype(np.float32)
    for pert in (FGST(net, 0.0), PGD(net, 0.0), UniformNoise(0.0), NoPerturbation()):
        np.testing.assert_array_equal(pert(s0), s0)


@pytest.mark.parametrize(
    "make",
    [
        lambda net: UniformNoise(-0.1),
        lambda net: UniformNoise(float("nan")),
        lambda net: FGST(net, -1.0),
        lambda net: PGD(net, 0.1, steps=0),
        lambda net: FGST(net, 0.1, mask=[]),
        lambda net: FGST(net, 0.1, mask=[1, 1]),
        lambda net: make_perturbation("gaussian", 0.1, net=net),
        lambda net: make_perturbation("fgst", 0.1),
        lambda net: make_perturbation("none", 0.1),
        lambda net: make_perturbation("uniform", -0.1),
    ],
)
def test_bad_parameters_raise_value_error(make) -> None:
    with pytest.raises(ValueError):
        make(random_net(0))


def test_bad_observations_raise_value_error() -> None:
    net = random_net(0)
    with pytest.raises(ValueError, match="NaN"):
        FGST(net, 0.1)(np.full((2, 6), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="out of range"):
        UniformNoise(0.1, mask=[7])(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="shape"):
        UniformNoise(0.1)(np.zeros((2, 3, 6)))
    with pytest.raises(TypeError):
        FGST(nn.Linear(3, 3), 0.1)


def test_wrapper_keeps_true_state_and_reports_both() -> None:
    env = PerturbedObservation(gymnasium.make("CartPole-v1"), UniformNoise(0.1, seed=0))
    observed, info = env.reset(seed=3)
    np.testing.assert_allclose(info["true_obs"], env.unwrapped.state, atol=1e-6)
    assert np.abs(observed - info["true_obs"]).max() <= 0.1
    assert not np.allclose(observed, info["true_obs"])
    observed, _, _, _, info = env.step(0)
    np.testing.assert_allclose(info["true_obs"], env.unwrapped.state, atol=1e-6)
    np.testing.assert_array_equal(info["observed_obs"], observed)
    again, _ = env.reset(seed=3)  # reset(seed) restarts the noise too
    first, _ = PerturbedObservation(gymnasium.make("CartPole-v1"),
                                    UniformNoise(0.1, seed=0)).reset(seed=3)
    np.testing.assert_array_equal(again, first)


def test_batched_wrapper_on_vector_cartpole() -> None:
    net = random_net(0, n=4, hidden=8, actions=2)
    env = PerturbedBatch(CartPoleVectorEnv(num_envs=16), FGST(net, 0.05))
    observed = env.reset(seed=0)
    np.testing.assert_allclose(np.abs(observed - env.true_obs), 0.05, atol=1e-6)
    observed, reward, terminated, truncated, info = env.step(np.zeros(16, dtype=np.int64))
    np.testing.assert_allclose(info["true_obs"], env.env.state.T, atol=1e-6)
    np.testing.assert_array_equal(info["observed_obs"], observed)
    assert env.num_envs == 16  # attributes pass through


def test_batched_wrapper_on_collision_avoidance() -> None:
    from carrl.envs import OTHER_POSITION, BatchedCollisionAvoidance, test_cases

    env = PerturbedBatch(BatchedCollisionAvoidance(test_cases(8, 0), "noncoop"),
                         UniformNoise(0.3, OTHER_POSITION, seed=1))
    observed = env.reset()
    delta = observed - env.true_obs
    assert (np.abs(delta[:, list(OTHER_POSITION)]) > 0).all()
    assert (np.delete(delta, list(OTHER_POSITION), axis=1) == 0).all()
    for _ in range(3):
        observed, reward, terminated, truncated, info = env.step(np.full(8, 5))
        np.testing.assert_array_equal(info["observed_obs"], observed)
        assert np.abs(info["observed_obs"] - info["true_obs"]).max() <= 0.3 + 1e-6
    assert env.active.shape == (8,)  # the batched env's attributes pass through
