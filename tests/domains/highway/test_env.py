"""Tests of the highway domain: env and layout, the sensed-position sensor, the episode batch."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import carrl  # noqa: F401  (registers the env ids)
from carrl.certify.ball import Ball
from carrl.domains.highway.batched import HighwayBatch, episode_seed
from carrl.domains.highway.env import (
    ENV_ID,
    FEATURES,
    OBS_NAMES,
    OTHER_POSITIONS,
    PRESENCE,
    SENSED_POSITIONS,
    VEHICLES,
    HighwaySensor,
)
from carrl.training.train import CONFIGS, make_train_env

SHORT = {"duration": 4}  # 4 decisions per episode: fast tests
X_M, Y_M = 200.0, 12.0  # metres per normalised unit (half the feature ranges)


def _rollout_obs(seed: int, steps: int, rng: np.random.Generator) -> np.ndarray:
    """Observations of one episode under random actions (a mix of crowded and sparse scenes)."""
    env = gym.make(ENV_ID, config={"duration": steps})
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        out.append(obs)
        if terminated or truncated:
            break
    return np.array(out)


@pytest.fixture(scope="module")
def observations() -> np.ndarray:
    """Real observations, plus copies with the last two or all other cars absent."""
    rng = np.random.default_rng(0)
    obs = np.concatenate([_rollout_obs(s, 6, rng) for s in range(3)])
    sparse = obs.copy()
    for row in (3, 4):
        sparse[:, row * len(FEATURES):(row + 1) * len(FEATURES)] = 0.0
    empty = obs.copy()
    empty[:, len(FEATURES):] = 0.0
    return np.concatenate([obs, sparse, empty]).astype(np.float32)


# --- layout and env -------------------------------------------------------------------------
def test_layout():
    assert len(OBS_NAMES) == VEHICLES * len(FEATURES) == 25
    assert OBS_NAMES[:5] == ("ego_presence", "ego_x", "ego_y", "ego_vx", "ego_vy")
    assert [OBS_NAMES[i] for i in OTHER_POSITIONS[:2]] == ["veh1_x", "veh1_y"]
    assert all(OBS_NAMES[i].startswith("veh") for i in OTHER_POSITIONS)
    assert {OBS_NAMES[i].split("_")[1] for i in OTHER_POSITIONS} == {"x", "y"}
    assert [OBS_NAMES[i] for i in PRESENCE] == [f"veh{r}_presence" for r in range(1, 5)]
    np.testing.assert_allclose(SENSED_POSITIONS.scale, np.tile([1 / X_M, 1 / Y_M], 4))


def test_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's "wrapped env" note
        check_env(gym.make(ENV_ID, config=SHORT), skip_render_check=True)
        sb3_check_env(gym.make(ENV_ID, config=SHORT), warn=False)


def test_observation_units_and_ranges():
    """Other rows are relative positions in metres / range; true values are never clipped."""
    env = gym.make(ENV_ID, config={"duration": 6})
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=5)
    for _ in range(6):
        assert env.observation_space.contains(obs)
        road, ego = env.unwrapped.road, env.unwrapped.vehicle
        others = np.array([v.position for v in road.vehicles if v is not ego])
        table = obs.reshape(VEHICLES, len(FEATURES))
        assert table[0, 0] == 1.0 and table[0, 2] == pytest.approx(ego.position[1] / Y_M)
        for row in table[1:][table[1:, 0] > 0]:
            rel = np.array([row[1] * X_M, row[2] * Y_M])
            gap = np.abs(others - ego.position - rel).max(axis=1)
            assert gap.min() < 1e-3  # some car sits exactly there, in metres
            assert np.abs(row[1:3]).max() < 1.0  # inside the range: the clip does not bite
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            break


@pytest.mark.parametrize("bad", [5, -1, 2.5, None, True, "1", [1, 2]])
def test_step_refuses_what_is_not_an_action(bad):
    """As the collision-avoidance env: a ValueError listing the actions (highway-env itself
    raised KeyError for 5 and drove on with 2.5 or None)."""
    env = gym.make(ENV_ID, config=SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 5\) \(0 LANE_LEFT"):
        env.step(bad)
    assert env.step(np.int64(1))[0].shape == (25,)  # numpy integers, as SB3 passes them


def test_env_is_seeded():
    env = gym.make(ENV_ID, config=SHORT)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        runs.append([obs] + [env.step(a)[0] for a in (3, 0, 1, 2)])
    np.testing.assert_array_equal(np.array(runs[0]), np.array(runs[1]))
    other = env.reset(seed=12)[0]
    assert not np.array_equal(other, runs[0][0])


def test_train_config_builds_env():
    venv = make_train_env(CONFIGS["highway"], seed=0)
    try:
        assert venv.observation_space.shape == (25,)
        assert venv.action_space.n == 5
        assert venv.reset().shape == (1, 25)
    finally:
        venv.close()


# --- sensor ---------------------------------------------------------------------------------
def test_sensor_moves_only_present_other_positions(observations):
    rng = np.random.default_rng(2)
    delta = rng.uniform(-3, 3, size=(len(observations), SENSED_POSITIONS.k))
    seen = SENSED_POSITIONS.observe_np(observations, delta)
    changed = seen != observations
    present = SENSED_POSITIONS.present(observations)
    moved = np.zeros_like(changed)
    moved[:, list(OTHER_POSITIONS)] = present
    assert not changed[~moved].any()  # ego row, presence, velocities, absent cars
    assert changed[moved].all()
    assert present.any() and (~present).any()
    # in metres: the change is delta, converted by 1/200 (x) and 1/12 (y); nothing clips here
    shift = (seen - observations)[:, list(OTHER_POSITIONS)] * np.tile([X_M, Y_M], 4)
    np.testing.assert_allclose(shift[present], delta[present], atol=2e-4)


def test_sensor_zero_delta_is_identity_and_differentiable(observations):
    obs = torch.as_tensor(observations, dtype=torch.float64)
    assert torch.equal(SENSED_POSITIONS.observe(obs, torch.zeros(len(obs), 8)), obs)
    delta = torch.zeros(len(obs), 8, dtype=torch.float64, requires_grad=True)
    SENSED_POSITIONS.observe(obs, delta)[:, list(OTHER_POSITIONS)].sum().backward()
    present = SENSED_POSITIONS.present(observations)
    expected = np.where(present, SENSED_POSITIONS.scale, 0.0)
    np.testing.assert_allclose(delta.grad.numpy(), expected)


def test_sensor_clips_like_the_env(observations):
    obs = observations[:1].copy()
    obs[0, PRESENCE[0]] = 1.0
    far = np.zeros((1, 8))
    far[0, 0] = 1_000.0  # 1 km ahead: beyond the 200 m range
    assert SENSED_POSITIONS.observe_np(obs, far)[0, OTHER_POSITIONS[0]] == 1.0
    unclipped = HighwaySensor(clip=False).observe_np(obs.astype(np.float64), far)
    assert unclipped[0, OTHER_POSITIONS[0]] == pytest.approx(obs[0, OTHER_POSITIONS[0]] + 5.0)


def test_radius(observations):
    present = SENSED_POSITIONS.present(observations)
    r = SENSED_POSITIONS.radius(observations, (4.0, 0.5), math.inf)
    other = np.ones(25, dtype=bool)
    other[list(OTHER_POSITIONS)] = False
    assert not r[:, other].any()
    expected = np.where(present, np.tile([4.0 / X_M, 0.5 / Y_M], 4), 0.0)
    np.testing.assert_allclose(r[:, list(OTHER_POSITIONS)], expected)
    np.testing.assert_array_equal(SENSED_POSITIONS.radius(observations, 2.0, 2),
                                  SENSED_POSITIONS.radius(observations, [2.0] * 8, 1))


@pytest.mark.parametrize("bad", [-1.0, np.nan, [1.0, 2.0, 3.0], np.ones((2, 8))])
def test_radius_rejects_bad_eps(observations, bad):
    with pytest.raises(ValueError, match="eps"):
        SENSED_POSITIONS.radius(observations, bad, math.inf)


def test_sensor_rejects_bad_shapes(observations):
    with pytest.raises(ValueError, match="obs"):
        SENSED_POSITIONS.radius(observations[:, :24], 1.0, math.inf)
    with pytest.raises(ValueError, match="delta"):
        SENSED_POSITIONS.observe_np(observations, np.zeros((len(observations), 2)))
    with pytest.raises(ValueError, match="p must be"):
        SENSED_POSITIONS.radius(observations, 1.0, 3)


def _sample_errors(rng, n, eps, p):
    """Errors with ``||delta / eps||_p <= 1``: the box's corners and interior, or the sphere."""
    if p == math.inf:
        u = rng.uniform(-1, 1, size=(n, 8))
        u[: n // 4] = np.sign(u[: n // 4])  # corners
    else:
        u = rng.normal(size=(n, 8))
        u /= np.linalg.norm(u, ord=p, axis=1, keepdims=True)
        u *= rng.uniform(0.5, 1.0, size=(n, 1)) ** (1 / 8)
    return u * eps


@pytest.mark.parametrize("p", [math.inf, 2.0, 1.0])
@pytest.mark.parametrize("eps", [1.0, (5.0, 1.0), (300.0, 8.0)])  # the last one clips
def test_ball_covers_the_true_observation(observations, p, eps):
    rng = np.random.default_rng(3)
    obs = np.repeat(observations.astype(np.float64), 8, axis=0)  # float64: see HighwaySensor
    e = SENSED_POSITIONS.errors(eps)[0]
    delta = _sample_errors(rng, len(obs), e, p)
    seen = SENSED_POSITIONS.observe_np(obs, delta)
    ball = Ball(seen, SENSED_POSITIONS.radius(seen, eps, p), p)
    assert ball.contains(obs).all()
    if eps == (300.0, 8.0):
        assert (np.abs(seen[:, list(OTHER_POSITIONS)]) == 1.0).any()  # clipping was exercised


# --- batch ----------------------------------------------------------------------------------
def test_episode_seed():
    seeds = {episode_seed(s, e) for s in range(3) for e in range(200)}
    assert len(seeds) == 600
    assert episode_seed(1, 7) == episode_seed(1, 7)
    with pytest.raises(ValueError, match="seed"):
        episode_seed(-1, 0)
    with pytest.raises(ValueError, match="episode"):
        episode_seed(0, 1.5)


def _play(batch: HighwayBatch, actions: np.ndarray) -> tuple[list, list]:
    obs = [batch.reset()]
    steps = []
    for a in actions:
        steps.append(batch.step(a))
        obs.append(steps[-1][0])
    return obs, steps


def test_batch_split_gives_identical_episodes():
    rng = np.random.default_rng(4)
    actions = rng.integers(0, 5, size=(4, 3))
    whole, _ = _play(HighwayBatch.from_episodes(0, 3, config=SHORT), actions)
    left, _ = _play(HighwayBatch([(0, 0), (0, 1)], config=SHORT), actions[:, :2])
    right, _ = _play(HighwayBatch.from_episodes(0, [2], config=SHORT), actions[:, 2:])
    np.testing.assert_array_equal(np.array(whole), np.concatenate([left, right], axis=1))
    assert not np.array_equal(whole[0][0], whole[0][1])
    assert HighwayBatch([episode_seed(0, 2)], config=SHORT).reset()[0].tolist() == \
        whole[0][2].tolist()


def test_batch_freezes_ended_episodes():
    rng = np.random.default_rng(5)
    batch = HighwayBatch.from_episodes(3, 8, config=SHORT)
    batch.reset()
    assert batch.active.all()
    seen_end = np.zeros(batch.n, dtype=bool)
    for _ in range(6):
        was_active = batch.active
        frozen = batch._obs.copy()
        obs, reward, terminated, truncated, info = batch.step(rng.integers(0, 5, batch.n))
        ended = ~was_active
        np.testing.assert_array_equal(obs[ended], frozen[ended])
        assert (reward[ended] == 0).all()
        assert np.isnan(info["speed"][ended]).all()
        assert (info["speed"][was_active] > 0).all()
        assert (reward[was_active] >= 0).all() and (reward <= 1).all()
        np.testing.assert_array_equal(terminated, info["collided"])
        np.testing.assert_array_equal(truncated, info["reached_goal"])
        assert seen_end[ended].all() or not ended.any()  # flags stay once set
        seen_end |= terminated | truncated
        assert not info["timed_out"].any()
    assert batch.done.all()
    assert batch.collided.any() and batch.reached_goal.any()
    assert not (batch.collided & batch.reached_goal).any()
    np.testing.assert_array_equal(batch.episode_step[batch.reached_goal], 4)
    assert (batch.episode_step[batch.collided] <= 4).all()
    assert np.isfinite(batch.mean_speed).all()


def test_batch_rejects_bad_input():
    with pytest.raises(ValueError, match="episode"):
        HighwayBatch([])
    with pytest.raises(ValueError, match="seed"):
        HighwayBatch([-3])
    batch = HighwayBatch([0, 1], config=SHORT)
    with pytest.raises(RuntimeError, match="reset"):
        batch.step([0, 0])
    batch.reset()
    with pytest.raises(ValueError, match="shape"):
        batch.step([0, 0, 0])
    with pytest.raises(ValueError, match="integers"):
        batch.step([0, 5])
    with pytest.raises(ValueError, match="integers"):
        batch.step([0.5, 1.0])
