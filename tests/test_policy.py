"""Tests of carrl.policy.CARRLPolicy against the real carrl.certify.q_bounds."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from nets import random_net  # tests/nets.py
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from torch import nn

from carrl.certify import q_bounds
from carrl.domains.cartpole.env import CartPoleBatch
from carrl.domains.collision_avoidance import SENSED_POSITION, paper_cases
from carrl.experiments.episodes import run_episodes
from carrl.policy import CARRLPolicy, certified_actions

torch.set_num_threads(1)


def go_or_wait_net() -> nn.Sequential:
    """Q_go = x - 1 (good when the observed clearance x is large), Q_wait = 0.5, for x > 0."""
    net = nn.Sequential(nn.Linear(1, 2), nn.ReLU(), nn.Linear(2, 2))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0], [-1.0]]))
        net[0].bias.zero_()
        net[2].weight.copy_(torch.tensor([[1.0, -1.0], [0.0, 0.0]]))
        net[2].bias.copy_(torch.tensor([-1.0, 0.5]))
    return net


def tiny_dqn(seed: int = 0) -> DQN:
    return DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [4, 4]}, seed=seed,
               device="cpu")


def test_eps_zero_is_the_nominal_dqn() -> None:
    model = tiny_dqn()
    obs = np.random.default_rng(0).normal(scale=0.5, size=(512, 4)).astype(np.float32)
    nominal, _ = model.predict(obs, deterministic=True)
    policy = CARRLPolicy(model, eps=0.0)
    actions, state = policy.predict(obs)
    assert state is None
    np.testing.assert_array_equal(actions, nominal)
    assert policy.certified.all()  # with eps = 0 the argmax is certified
    single, _ = policy.predict(obs[3])
    assert single.shape == () and single == nominal[3]
    assert policy.certified.shape == ()


def test_growing_eps_switches_to_the_safe_action() -> None:
    net = go_or_wait_net()
    obs = np.array([[2.0]], dtype=np.float32)  # nominal: go (1.0 > 0.5)
    chosen = {}
    for eps in (0.0, 0.25, 0.45, 0.55, 0.75, 1.0, 3.0):
        policy = CARRLPolicy(net, eps=eps)
        chosen[eps] = int(policy.predict(obs)[0][0])
        lower_go = policy.last_bounds.lower[0, 0].item()
        if eps < 2:  # stable ReLUs: the bound is exact, up to its rounding margin
            margin = policy.last_bounds.margin[0]
            assert margin < 1e-12 and lower_go <= 1.0 - eps
            assert lower_go == pytest.approx(1.0 - eps, abs=2 * margin)
    assert chosen == {0.0: 0, 0.25: 0, 0.45: 0, 0.55: 1, 0.75: 1, 1.0: 1, 3.0: 1}


def test_certified_flag_on_a_constructed_case() -> None:
    net = go_or_wait_net()
    obs = np.array([[2.0]], dtype=np.float32)
    policy = CARRLPolicy(net, eps=0.3)
    policy.predict(obs)
    assert policy.certified.tolist() == [True]  # lower(go) = 0.7 >= upper(wait) = 0.5
    policy = CARRLPolicy(net, eps=0.7)
    policy.predict(obs)
    assert policy.certified.tolist() == [False]  # wait chosen, but upper(go) = 2.7 > 0.5
    actions = np.array([0, 1, 1])
    lower = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.4]])
    upper = np.array([[1.5, 1.0], [1.1, 1.2], [0.6, 0.7]])
    assert certified_actions(actions, lower, upper).tolist() == [True, False, False]


def test_certified_actions_are_unbeatable_inside_the_ball() -> None:
    """For a certified row no sampled state in the ball makes the DQN prefer another action."""
    net = random_net(1)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(64, 6)).astype(np.float32)
    eps = np.array([0.05, 0, 0.05, 0, 0.05, 0], dtype=np.float32)
    policy = CARRLPolicy(net, eps=eps, method="crown")
    actions, _ = policy.predict(obs)
    cert = policy.certified
    assert 0 < cert.sum() < len(cert)  # the test is informative both ways
    samples = obs[:, None, :] + rng.uniform(-1, 1, size=(64, 200, 6)).astype(np.float32) * eps
    with torch.no_grad():
        q = net(torch.as_tensor(samples.reshape(-1, 6))).reshape(64, 200, -1)
    sampled_best = q.argmax(dim=2).numpy()
    assert (sampled_best[cert] == actions[cert, None]).all()
    # And the robust choice maximises the certified lower bound of the real q_bounds.
    ref = q_bounds(net, obs, eps, method="crown").lower.argmax(dim=1).numpy()
    np.testing.assert_array_equal(actions, ref)


def test_per_row_eps_mixes_nominal_and_robust_rows() -> None:
    net = random_net(2)
    obs = np.random.default_rng(2).normal(size=(40, 6)).astype(np.float32)
    eps_rows = np.zeros((40, 6), dtype=np.float32)
    eps_rows[20:, [1, 3]] = 0.5
    policy = CARRLPolicy(net)
    d = policy.decide(obs, eps_rows)
    with torch.no_grad():
        nominal = net(torch.as_tensor(obs)).argmax(dim=1).numpy()
    np.testing.assert_array_equal(d.actions[:20], nominal[:20])
    robust = q_bounds(net, obs[20:], eps_rows[20:], method="fast-lin").lower.argmax(dim=1).numpy()
    np.testing.assert_array_equal(d.actions[20:], robust)
    assert (d.actions[20:] != nominal[20:]).any()  # eps = 0.5 changes some decisions


def test_float32_nominal_rows_are_never_inside_their_margin() -> None:
    """A float32 policy's point balls: lower <= q - m and upper >= q + m, with q the float32
    forward pass and m its rounding margin. q - m is within half a float64 ulp of exact when
    computed in float64, far less than the float32 step the widening takes, so the comparison
    holds on any CPU; a float64 shift rounded to nearest into float32 fails it on about half the
    rows."""
    net = random_net(2)
    obs = np.random.default_rng(5).normal(size=(400, 6)).astype(np.float32)
    eps_rows = np.zeros((400, 6), dtype=np.float32)
    eps_rows[0, 1] = 0.1  # one robust row: the mixed path, where point balls take the forward pass
    policy = CARRLPolicy(net, dtype=torch.float32)
    d = policy.decide(obs, eps_rows)
    q = policy.prepared().forward(obs[1:].astype(np.float64)).astype(np.float64)
    m = d.margin[1:, None]
    assert d.lower.dtype == np.float32 and (m > 0).all()
    assert (d.lower[1:] <= q - m).all() and (d.upper[1:] >= q + m).all()


@pytest.mark.parametrize("method", ["ibp", "fast-lin", "crown"])
def test_sb3_evaluate_policy_agrees_with_the_episode_runner(method: str) -> None:
    """SB3's evaluate_policy with CARRL's predict plays the same episodes as our batched runner."""
    model = tiny_dqn(1)
    policy = CARRLPolicy(model, eps=0.05, method=method)
    env = Monitor(gymnasium.make("CartPole-v1", max_episode_steps=200))
    starts = []
    rewards = []
    for episode in range(3):
        env.reset(seed=100 + episode)
        starts.append(np.array(env.unwrapped.state, dtype=np.float64))
        reward, _ = evaluate_policy(policy, _Replay(env, 100 + episode), n_eval_episodes=1)
        rewards.append(reward)
    batched = run_episodes(CartPoleBatch(np.stack(starts)), policy)
    np.testing.assert_array_equal(batched.reward, rewards)


class _Replay(gymnasium.Wrapper):
    """Resets with a fixed seed, so evaluate_policy plays a known episode."""

    def __init__(self, env: gymnasium.Env, seed: int) -> None:
        super().__init__(env)
        self._seed = seed

    def reset(self, **kwargs):
        return self.env.reset(seed=self._seed)


def test_sensor_radius_is_the_ball_carrl_bounds() -> None:
    """With a sensor, eps is metres of position error; the ball covers the gap too."""
    net = random_net(3, n=11, actions=11)
    cases = paper_cases(0, 8)
    obs = np.zeros((8, 11), dtype=np.float32)
    obs[:, 4:6] = cases[:, 1, 0:2] - cases[:, 0, 0:2]
    obs[:, 9] = cases[:, 0, 5] + cases[:, 1, 5]
    obs[:, 10] = np.hypot(obs[:, 4], obs[:, 5]) - obs[:, 9]
    policy = CARRLPolicy(net, eps=0.2, sensor=SENSED_POSITION, method="crown")
    radius = policy.radius(obs)
    expected = np.zeros((8, 11))
    expected[:, [4, 5]] = 0.2
    expected[:, 10] = np.hypot(0.2, 0.2)
    np.testing.assert_allclose(radius, expected)
    d = policy.decide(obs)
    assert d.lower.dtype == np.float64  # the policy decides in float64
    ref = q_bounds(net, obs, radius, method="crown", dtype=torch.float64)
    np.testing.assert_array_equal(d.margin, ref.margin)  # the same arithmetic: the same bounds
    np.testing.assert_array_equal(d.lower, ref.lower.numpy())
    with pytest.raises(ValueError, match="inputs"):
        CARRLPolicy(random_net(0), 0.1, sensor=SENSED_POSITION)


@pytest.mark.parametrize(
    "kwargs",
    [{"eps": -0.1}, {"eps": [0.1, 0.1]}, {"eps": float("nan")}, {"method": "alpha-crown"},
     {"p": 3}],
)
def test_bad_arguments_raise_value_error(kwargs) -> None:
    with pytest.raises(ValueError):
        CARRLPolicy(random_net(0), **kwargs)


@pytest.mark.parametrize("eps", ["0.1", None, True])
def test_non_numeric_eps_raises_type_error(eps) -> None:
    with pytest.raises(TypeError):
        CARRLPolicy(random_net(0), eps)


def test_bad_observations_raise() -> None:
    policy = CARRLPolicy(random_net(0), eps=0.1)
    with pytest.raises(ValueError):
        policy.predict(np.zeros((3, 5), dtype=np.float32))
    with pytest.raises(ValueError):
        policy.predict(np.full((2, 6), np.nan, dtype=np.float32))
    with pytest.raises(TypeError):
        CARRLPolicy(nn.Sequential(nn.Linear(3, 3), nn.Tanh(), nn.Linear(3, 2)))


@pytest.mark.parametrize("eps", [0.0, 0.1])
def test_nan_observation_raises_on_nominal_and_certified_paths(eps) -> None:
    policy = CARRLPolicy(random_net(0), eps)
    obs = np.zeros((2, 6), dtype=np.float32)
    obs[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        policy.predict(obs)


def test_the_solution_certificate_bounds_the_value_given_up() -> None:
    """max U - max L bounds Q(s, a*) - Q(s, a_c) at every sampled point of the ball; it is 0
    where the choice is certified (eps = 0 with a unique argmax among them)."""
    net = random_net(4, n=11, actions=11)
    cases = paper_cases(1, 16)
    obs = np.zeros((16, 11), dtype=np.float32)
    obs[:, 4:6] = cases[:, 1, 0:2] - cases[:, 0, 0:2]
    obs[:, 9] = cases[:, 0, 5] + cases[:, 1, 5]
    obs[:, 10] = np.hypot(obs[:, 4], obs[:, 5]) - obs[:, 9]
    nominal = CARRLPolicy(net, 0.0, sensor=SENSED_POSITION).decide(obs)
    assert nominal.certified.all() and np.all(nominal.certificate == 0)
    policy = CARRLPolicy(net, 0.3, sensor=SENSED_POSITION)
    d = policy.decide(obs)
    assert np.all(d.certificate >= 0) and (d.certificate > 0).any()
    rng = np.random.default_rng(0)
    radius = policy.radius(obs)
    for _ in range(200):
        point = obs + radius * rng.uniform(-1, 1, size=obs.shape)
        q = policy.q_values(point)
        given_up = q.max(axis=1) - q[np.arange(16), d.actions]
        assert np.all(given_up <= d.certificate)
