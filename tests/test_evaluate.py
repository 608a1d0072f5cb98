"""Tests of carrl.evaluate: sweeps (reproducible, cached, cross-checked), summaries, rollouts."""

from __future__ import annotations

import gymnasium
import numpy as np
import pandas as pd
import pytest
import torch
from stable_baselines3 import DQN
from torch import nn

import carrl
import carrl.evaluate as ev
from carrl.attacks import UniformNoise
from carrl.defense import CARRLPolicy, eps_vector
from carrl.envs import OTHER_POSITION, SENSED_POSITION, test_cases

torch.set_num_threads(1)
CA = "carrl/CollisionAvoidance-v0"


def ca_net(seed: int = 0) -> nn.Sequential:
    """A small untrained Q-network (seeded)."""
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(11, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(),
                         nn.Linear(16, 11))


@pytest.fixture(scope="module")
def tiny_cartpole() -> DQN:
    return DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [4, 4]}, seed=0,
               device="cpu")


def run(net, tmp_path, **kw) -> pd.DataFrame:
    args = dict(eps_values=[0.0, 1.0], perturbations={"uniform": [0.3]}, seeds=(0, 1),
                episodes_per_seed=6, opponent="noncoop", cache_dir=tmp_path, progress=False)
    args.update(kw)
    return ev.sweep(net, CA, **args)


def test_sweep_columns_reproducible_and_common_random_numbers(tmp_path) -> None:
    net = ca_net()
    df = run(net, tmp_path, cache=False)
    assert list(df.columns) == list(ev.COLUMNS) and len(df) == 2 * 2 * 6
    again = run(net, tmp_path, cache=False)
    pd.testing.assert_frame_equal(df, again)
    # eps = 0 rows do not depend on which other eps values share the batch (CRN).
    alone = run(net, tmp_path, cache=False, eps_values=[0.0])
    pd.testing.assert_frame_equal(df[df.eps == 0].reset_index(drop=True), alone)
    assert (df.groupby("eps").size() == 12).all()
    assert set(df.opponent) == {"noncoop"}
    assert df.reward.isin([-0.25, 0.0, 1.0]).all()
    outcome = df.collided.astype(int) + df.reached_goal.astype(int) + df.timed_out.astype(int)
    assert (outcome == 1).all()  # every episode ends in exactly one way
    assert df.certified_rate.between(0, 1).all()
    assert (df[df.eps == 0].certified_rate == 1).all()
    assert (df[df.eps == 1.0].certified_rate < 1).any()


def test_sweep_matches_single_env_replay(tmp_path) -> None:
    """eps = 0 rows = the gymnasium env + wrapper + DQN argmax, one observation at a time."""
    net = ca_net(1)
    df = run(net, tmp_path, cache=False, eps_values=[0.0], seeds=(3,))
    cases = test_cases(6, 3)
    noise = UniformNoise(0.3, SENSED_POSITION, seed=(3, 1))  # the sweep's default target
    results = {}
    # Step all six episodes in lockstep so the noise stream is consumed as in the sweep.
    envs = [gymnasium.make(CA, opponent="noncoop") for _ in range(6)]
    obs = [e.reset(options={"agents": cases[j]})[0] for j, e in enumerate(envs)]
    totals, steps, done = np.zeros(6), np.zeros(6, int), np.zeros(6, bool)
    while not done.all():
        offsets = noise.draw(6, 11)
        for j, e in enumerate(envs):
            if done[j]:
                continue
            seen = noise.apply(obs[j][None], offsets[j:j + 1])
            with torch.no_grad():
                action = int(net(torch.as_tensor(seen)).argmax())
            obs[j], r, term, trunc, info = e.step(action)
            totals[j] += r
            steps[j] += 1
            if term or trunc:
                done[j] = True
                results[j] = (info["collided"], info["reached_goal"], info["timed_out"])
    np.testing.assert_allclose(df.reward, totals)
    np.testing.assert_array_equal(df.steps, steps)
    np.testing.assert_array_equal(df.collided, [results[j][0] for j in range(6)])
    np.testing.assert_array_equal(df.reached_goal, [results[j][1] for j in range(6)])


def test_cache_hits_misses_and_refresh(tmp_path, monkeypatch) -> None:
    net = ca_net()
    first = run(net, tmp_path)
    config, _ = ev.sweep_config(net, CA, [0.0, 1.0], {"uniform": [0.3]}, (0, 1), 6,
                                opponent="noncoop")
    path = ev.cache_path(config, tmp_path)
    assert path.is_file() and path.with_suffix(".json").is_file()
    assert not list(tmp_path.glob("*.tmp"))

    def no_compute(*args, **kwargs):
        raise AssertionError("recomputed although the cache should hit")

    monkeypatch.setattr(ev, "_run_block", no_compute)
    pd.testing.assert_frame_equal(run(net, tmp_path), first)  # hit
    for changed in ({"eps_values": [0.0, 0.3]}, {"episodes_per_seed": 5},
                    {"perturbations": {"uniform": [0.31]}}, {"method": "ibp"},
                    {"perturbed": OTHER_POSITION}, {"refresh": True}):
        with pytest.raises(AssertionError, match="recomputed"):
            run(net, tmp_path, **changed)
    other = ca_net()
    with torch.no_grad():
        other[0].bias[0] += 1e-3  # a changed weight is a changed model
    with pytest.raises(AssertionError, match="recomputed"):
        run(other, tmp_path)


def test_cache_key_includes_model_file_hash(tmp_path, tiny_cartpole) -> None:
    path = tmp_path / "m.zip"
    tiny_cartpole.save(path)
    config, _ = ev.sweep_config(path, ev.CARTPOLE_ENV, [0.0], {"none": [0]}, (0,), 1)
    assert config["model_file_sha256"] is not None and config["model_weights_sha256"]
    config2, _ = ev.sweep_config(tiny_cartpole, ev.CARTPOLE_ENV, [0.0], {"none": [0]}, (0,), 1)
    assert config2["model_file_sha256"] is None
    assert config2["model_weights_sha256"] == config["model_weights_sha256"]
    assert ev.cache_path(config, tmp_path) != ev.cache_path(config2, tmp_path)


def test_cartpole_sweep_matches_gymnasium(tmp_path, tiny_cartpole) -> None:
    df = ev.sweep(tiny_cartpole, ev.CARTPOLE_ENV, [0.0, 0.05], {"none": [0], "uniform": [0.25],
                  "fgst": [0.1]}, seeds=(0,), episodes_per_seed=4, cache=False, progress=False)
    assert len(df) == 3 * 2 * 4 and set(df.opponent) == {"none"}
    np.testing.assert_array_equal(df.reward, df.steps)
    assert df.steps.between(1, 200).all()
    np.testing.assert_array_equal(df.reached_goal, df.steps == 200)
    np.testing.assert_array_equal(df.collided, df.steps < 200)
    # Nominal, unperturbed rows replayed on gymnasium's own CartPole-v1 (200-step limit).
    init = np.random.default_rng(0).uniform(-0.05, 0.05, size=(4, 4))
    nominal = df[(df.perturbation == "none") & (df.eps == 0)]
    for j in range(4):
        env = gymnasium.make("CartPole-v1", max_episode_steps=200)
        env.reset(seed=0)
        env.unwrapped.state = init[j].copy()
        obs, total, done = init[j].astype(np.float32), 0.0, False
        while not done:
            action, _ = tiny_cartpole.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(int(action))
            total += r
            done = term or trunc
        assert nominal.reward.iloc[j] == total


def test_pgd_and_mixed_opponents(tmp_path) -> None:
    df = ev.sweep(ca_net(), CA, [0.0, 0.1], {"pgd": [0.2], "fgst": [0.2]}, seeds=(0,),
                  episodes_per_seed=len(carrl.envs.MIXED_CYCLE), cache=False, progress=False,
                  pgd_steps=3)
    per_episode = df[(df.eps == 0) & (df.perturbation == "pgd")].opponent.tolist()
    assert per_episode == list(carrl.envs.MIXED_CYCLE)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"perturbations": {"gaussian": [0.1]}},
        {"perturbations": {"uniform": [-0.1]}},
        {"perturbations": {"none": [0.1]}},
        {"perturbations": {}},
        {"perturbations": {"uniform": []}},
        {"eps_values": []},
        {"eps_values": [-0.1]},
        {"eps_values": [0.1, 0.1]},
        {"seeds": ()},
        {"episodes_per_seed": 0},
        {"opponent": "kind"},
        {"method": "alpha-crown"},
        {"perturbed": [11]},
        {"perturbed": []},
        {"perturbed": ["x"]},
    ],
)
def test_bad_input_raises_value_error(tmp_path, kwargs) -> None:
    with pytest.raises(ValueError):
        run(ca_net(), tmp_path, **kwargs)


def test_bad_env_and_mismatched_network(tmp_path, tiny_cartpole) -> None:
    with pytest.raises(ValueError, match="env_id"):
        ev.sweep(ca_net(), "Pendulum-v1", [0.0], {"none": [0]}, cache=False)
    with pytest.raises(ValueError, match="inputs"):
        ev.sweep(tiny_cartpole, CA, [0.0], {"none": [0]}, cache=False)


def test_progress_bar_only_when_asked(tmp_path, capsys) -> None:
    run(ca_net(), tmp_path, cache=False, progress=False, episodes_per_seed=2)
    assert capsys.readouterr().err == ""
    run(ca_net(), tmp_path, cache=False, progress=True, episodes_per_seed=2)
    assert "sweep" in capsys.readouterr().err


def synthetic() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for mag in (0.1, 0.3):
        for eps in (0.0, 0.1, 0.2, 0.3):
            best = 1.0 - abs(eps - mag)  # reward peaks at eps = magnitude
            for k in range(400):
                rows.append({"env": CA, "opponent": "noncoop", "perturbation": "fgst",
                             "magnitude": mag, "eps": eps, "seed": k // 100, "episode": k % 100,
                             "reward": float(rng.random() < best), "collided": False,
                             "reached_goal": True, "timed_out": False, "steps": 10,
                             "certified_rate": 0.5})
    return pd.DataFrame(rows)


def test_summarize_bootstrap_interval() -> None:
    df = synthetic()
    s = ev.summarize(df)
    assert len(s) == 8 and (s.n == 400).all()
    assert (s.reward_lo <= s.reward_mean).all() and (s.reward_mean <= s.reward_hi).all()
    half_width = (s.reward_hi - s.reward_lo) / 2
    expected = 1.96 * np.sqrt(s.reward_mean * (1 - s.reward_mean) / 400)
    np.testing.assert_allclose(half_width, expected, rtol=0.25, atol=0.005)
    assert (s.steps_lo == 10).all() and (s.steps_hi == 10).all()  # constant metric
    pd.testing.assert_frame_equal(s, ev.summarize(df))  # seeded
    with pytest.raises(ValueError):
        ev.summarize(df.drop(columns="reward"))
    with pytest.raises(ValueError):
        ev.summarize(df.iloc[:0])


def test_best_eps_tracks_the_magnitude() -> None:
    b = ev.best_eps(synthetic())
    assert b.best_eps.tolist() == [0.1, 0.3]
    assert (b.best_eps_lo <= b.best_eps).all() and (b.best_eps <= b.best_eps_hi).all()


def test_rollout_records_every_step() -> None:
    cases = test_cases(3, 5)
    net = ca_net()
    policy = CARRLPolicy(net, eps_vector(0.1, 11, OTHER_POSITION))
    tr = ev.rollout(policy, cases, "noncoop", UniformNoise(0.2, OTHER_POSITION), seed=1)
    T = tr.actions.shape[0]
    assert tr.positions.shape == (T + 1, 3, 2, 2) and tr.q_lower.shape == (T, 3, 11)
    assert T == tr.steps.max() and (tr.active.sum(axis=0) == tr.steps).all()
    np.testing.assert_allclose(tr.positions[0], cases[:, :, :2])
    assert (tr.q_lower <= tr.q_upper + 1e-6).all()
    noise = np.abs(tr.observed_obs - tr.true_obs)
    assert noise[..., list(OTHER_POSITION)].max() <= 0.2 + 1e-6
    assert (np.delete(noise, list(OTHER_POSITION), axis=-1) == 0).all()
    again = ev.rollout(policy, cases, "noncoop", UniformNoise(0.2, OTHER_POSITION), seed=1)
    np.testing.assert_array_equal(tr.actions, again.actions)
    clean = ev.rollout(net_policy := CARRLPolicy(net), cases, "noncoop")
    # Without perturbation the observed position in the world frame is the true one.
    for t in range(clean.actions.shape[0]):
        live = clean.active[t]
        np.testing.assert_allclose(clean.observed_other[t, live], clean.positions[t, live, 1],
                                   atol=1e-5)
    np.testing.assert_allclose(clean.q_lower, clean.q_values, atol=1e-6)
    assert net_policy.eps.max() == 0
    episodes = tr.episodes()
    assert len(episodes) == 3 and episodes[0].positions.shape == (tr.steps[0] + 1, 2, 2)
    from carrl.plots import trajectories

    assert trajectories(episodes) is not None
