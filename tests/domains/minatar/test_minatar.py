"""The MinAtar domain (optional extra carrl[minatar]): env, batch, the shipped conv DQN's bounds.

Every test but the one that simulates a machine without MinAtar skips, naming the extra, where
MinAtar is not installed.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import carrl
from carrl.certify import prepare, q_bounds
from carrl.certify.ball import Ball
from carrl.certify.network import linear_relu_layers
from carrl.models import load_model
from carrl.policy import CARRLPolicy
from carrl.training.train import build_model, get_config

try:
    from carrl.domains.minatar import (
        PAPER_DQN,
        MinAtarBatch,
        MinAtarCNN,
        MinAtarEnv,
        PaperEpsilon,
        episode_seed,
    )
    from carrl.domains.minatar.recording import MinAtarEpisode, record_minatar
except ImportError:
    HAVE_MINATAR = False
else:
    HAVE_MINATAR = True
needs_minatar = pytest.mark.skipif(
    not HAVE_MINATAR, reason="the MinAtar domain needs the optional extra: pip install "
                             "carrl[minatar]")


@pytest.fixture(scope="module")
def model():
    return load_model("minatar-breakout")


@needs_minatar
@pytest.mark.parametrize("game", sorted(carrl.MINATAR_IDS))
def test_every_game_passes_check_env_and_replays_from_its_seed(game: str) -> None:
    env = gym.make(carrl.MINATAR_IDS[game])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        frames = [obs]
        for t in range(40):
            obs, reward, terminated, truncated, _ = env.step(t % env.action_space.n)
            frames.append(obs)
            if terminated:
                break
        runs.append(np.stack(frames))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0].dtype == np.float32 and set(np.unique(runs[0])) <= {0.0, 1.0}
    assert env.observation_space.shape[1:] == (10, 10) and env.action_space.n == 6
    picture = env.unwrapped.__class__(game, render_mode="rgb_array")
    picture.reset(seed=1)
    assert picture.render().shape == (10, 10, 3)


@needs_minatar
def test_the_batch_plays_each_episode_as_the_env_does_and_freezes_ended_ones() -> None:
    keys = [(0, 0), (0, 1), (3, 2)]
    batch = MinAtarBatch(keys, max_steps=30)
    obs = batch.reset()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, size=(40, 3))
    singles = [MinAtarEnv(max_episode_steps=30) for _ in keys]
    single_obs = [env.reset(seed=episode_seed(*k))[0].reshape(-1) for env, k in
                  zip(singles, keys, strict=True)]
    np.testing.assert_array_equal(obs, np.stack(single_obs))
    totals, done = np.zeros(3), np.zeros(3, dtype=bool)
    for t in range(40):
        obs, reward, terminated, truncated, info = batch.step(actions[t])
        for i, env in enumerate(singles):
            if done[i]:
                assert reward[i] == 0 and not terminated[i]
                continue
            o, r, term, trunc, _ = env.step(actions[t, i])
            np.testing.assert_array_equal(obs[i], o.reshape(-1))
            assert (r, term, trunc) == (reward[i], terminated[i], truncated[i])
            totals[i] += r
            done[i] = term or trunc
    assert done.all() and (batch.collided | batch.timed_out).all()
    assert (info["episode_step"] <= 30).all() and not info["reached_goal"].any()
    with pytest.raises(ValueError, match="actions"):
        batch.step(np.array([0, 1, 6]))
    assert episode_seed(0, 1) != episode_seed(1, 0)


def test_without_minatar_every_part_that_needs_it_says_how_to_install_it() -> None:
    """A machine without the extra: sys.modules["minatar"] = None makes its import fail."""
    code = """
import sys
sys.modules["minatar"] = None
import gymnasium as gym
import carrl
from carrl.domains import get_domain
from carrl.models import load_model
import carrl.training.train, carrl.experiments.results  # the package itself imports
for attempt in (lambda: gym.make("carrl/MinAtar-Breakout-v0"),
                lambda: get_domain("minatar-breakout"),
                lambda: load_model("minatar-breakout")):
    try:
        attempt()
    except ImportError as error:
        assert "pip install carrl[minatar]" in str(error), error
    else:
        raise AssertionError("no ImportError")
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


@needs_minatar
@pytest.mark.parametrize("level", [0.0, 1.0, 0.5])
def test_the_shipped_conv_net_s_bounds_at_eps_zero_on_a_constant_image_are_its_q_values(
        model, level: float) -> None:
    image = np.full((1, 4, 10, 10), level, dtype=np.float32)
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(image)).numpy().astype(np.float64)
    for method in ("ibp", "fast-lin", "crown"):
        bounds = q_bounds(model, image, 0.0, method=method, dtype=torch.float64)
        slack = bounds.margin[:, None] + 1e-5 * np.abs(q).max()  # SB3's float32 forward pass
        for bound in (bounds.lower.numpy(), bounds.upper.numpy()):
            assert np.abs(bound - q).max() <= slack.max()
        assert np.all(bounds.lower.numpy() <= bounds.upper.numpy())


@needs_minatar
def test_the_shipped_cnn_policy_model_is_bounded_and_defended_as_it_is(model) -> None:
    batch = MinAtarBatch([(0, e) for e in range(4)])
    obs = batch.reset().reshape(4, 4, 10, 10)
    layers = linear_relu_layers(model)
    assert [tuple(w.shape) for w, _ in layers] == [(1024, 400), (128, 1024), (6, 128)]
    assert prepare(model).in_shape == (4, 10, 10)
    eps = 0.02
    bounds = q_bounds(model, obs, eps, method="crown", dtype=torch.float64)
    rng = np.random.default_rng(0)
    points = obs[:, None] + rng.uniform(-eps, eps, size=(4, 200, 4, 10, 10))
    corners = obs[:, None] + eps * rng.choice([-1.0, 1.0], size=(4, 200, 4, 10, 10))
    for sample in (points, corners):
        with torch.no_grad():
            q = model.q_net(torch.as_tensor(sample.reshape(-1, 4, 10, 10),
                                            dtype=torch.float32)).numpy().reshape(4, 200, 6)
        assert np.all(bounds.lower.numpy()[:, None] <= q + 1e-5)
        assert np.all(q <= bounds.upper.numpy()[:, None] + 1e-5)
    assert Ball(obs.reshape(4, -1), eps).contains(points[:, 0].reshape(4, -1)).all()
    policy = CARRLPolicy(model, eps, method="crown")
    actions, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, bounds.lower.numpy().argmax(1))
    one, _ = policy.predict(obs[0], deterministic=True)
    assert one.shape == () and one == actions[0]


@needs_minatar
def test_the_training_config_builds_the_shipped_network(model) -> None:
    config = get_config("minatar-breakout")
    assert config.dqn == PAPER_DQN
    small = dataclasses.replace(config, dqn={**config.dqn, "buffer_size": 64})
    fresh = build_model(small, seed=0)
    assert isinstance(fresh.q_net.features_extractor, MinAtarCNN)
    assert isinstance(fresh.exploration_schedule, PaperEpsilon) and fresh.max_grad_norm == np.inf
    assert fresh.exploration_schedule.total_frames == config.total_timesteps
    # a shorter run (carrl train --steps) anneals over its own frames, not the config's
    short = build_model(small, seed=0, total_timesteps=20_000).exploration_schedule
    assert short.total_frames == 20_000 and np.isclose(short(1 - 15_000 / 20_000), 0.91)
    shapes = {k: v.shape for k, v in model.policy.state_dict().items()}
    assert {k: v.shape for k, v in fresh.policy.state_dict().items()} == shapes
    schedule = PaperEpsilon(250_000)
    assert schedule(1.0) == 1.0 and schedule(1 - 5_000 / 250_000) == 1.0
    assert np.isclose(schedule(1 - 55_000 / 250_000), 0.55) and np.isclose(schedule(0.0), 0.1)


@needs_minatar
def test_a_recording_holds_both_episodes_and_bad_input_is_refused(tmp_path) -> None:
    rng = np.random.default_rng(0)
    true = (rng.uniform(size=(3, 4, 10, 10)) < 0.2).astype(np.float32)
    observed = true + rng.uniform(-0.01, 0.01, size=true.shape)
    episodes = [MinAtarEpisode(key=(0, 0), true=true, observed=observed, eps=np.full(
        true.shape, eps), actions=np.array([0, 1, 3]), q_values=rng.normal(size=(3, 6)),
        q_lower=rng.normal(size=(3, 6)) - 1, reward=1.0, outcome="game over")
        for eps in (0.0, 0.01)]
    path = record_minatar(tmp_path / "sub" / "ep.rrd", episodes, ["dqn", "carrl"])
    assert path.is_file() and path.stat().st_size > 1000
    assert list(path.parent.iterdir()) == [path]  # written atomically, nothing left beside
    with pytest.raises(ValueError, match="distinct identifiers"):
        record_minatar(tmp_path / "x.rrd", episodes, ["dqn", "dqn"])
    with pytest.raises(ValueError, match="one label per episode"):
        record_minatar(tmp_path / "x.rrd", episodes, ["dqn"])
    broken = dataclasses.replace(episodes[0], q_lower=np.full((3, 6), np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        record_minatar(tmp_path / "x.rrd", [broken], ["dqn"])
    assert not (tmp_path / "x.rrd").exists()
