"""carrl.experiments.sweep: sweeps (replayed episode by episode), caching, parallel blocks."""

from __future__ import annotations

import gymnasium
import joblib
import numpy as np
import pandas as pd
import pytest
import torch
from dask.distributed import Client, LocalCluster
from stable_baselines3 import DQN
from sweep_checks import CA, ca_net, config  # tests/sweep_checks.py

import carrl.experiments.sweep as ev
from carrl.certify.network import q_network
from carrl.domains.cartpole.env import initial_states
from carrl.domains.collision_avoidance import (
    MIXED_CYCLE,
    SENSED_POSITION,
    blocked_goal,
    inflate_radius,
    paper_cases,
)
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.models import load_model
from carrl.policy import CARRLPolicy, TransformedDQN, solution_certificate
from carrl.threats.perturbations import make_perturbation
from carrl.threats.wrappers import PerturbedObservation

torch.set_num_threads(1)




@pytest.fixture(scope="module")
def tiny_cartpole() -> DQN:
    return DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [4, 4]}, seed=0,
               device="cpu")




def test_sweep_columns_reproducible_and_common_random_numbers(tmp_path) -> None:
    net = ca_net()
    df = sweep(config(net), cache=False, progress=False)
    assert list(df.columns) == list(ev.COLUMNS) and len(df) == 2 * 2 * 6
    pd.testing.assert_frame_equal(df, sweep(config(net), cache=False, progress=False))
    # eps = 0 rows do not depend on which other eps values share the batch (CRN).
    alone = sweep(config(net, eps=(0.0,)), cache=False, progress=False)
    pd.testing.assert_frame_equal(df[df.eps == 0].reset_index(drop=True), alone)
    assert (df.groupby("eps").size() == 12).all()
    assert set(df.opponent) == {"noncoop"} and not df.blocked.any()
    assert df.reward.isin([-0.25, 0.0, 1.0]).all()
    outcome = df.collided.astype(int) + df.reached_goal.astype(int) + df.timed_out.astype(int)
    assert (outcome == 1).all()  # every episode ends in exactly one way
    assert (df[df.eps == 0].certified_rate == 1).all()
    assert (df[df.eps == 1.0].certified_rate < 1).any()


def test_joint_certificates_change_no_action_and_only_tighten(tmp_path) -> None:
    """The joint certificate's sweep: the same episodes, certificates at most the independent
    ones (strictly below somewhere), and its own cache entry (the default's key unchanged)."""
    net = ca_net()
    independent = sweep(config(net), cache=False, progress=False)
    joint = sweep(config(net, certificate="joint"), cache=False, progress=False)
    outcomes = ["reward", "steps", "collided", "reached_goal", "certified_rate", "near_ties"]
    pd.testing.assert_frame_equal(joint[outcomes], independent[outcomes])
    for column in ("certificate_mean", "certificate_max"):
        assert (joint[column] <= independent[column]).all()
        assert (joint[column] < independent[column] - 1e-6).any()
    key = ev.cache_key(config(net), net)
    assert "certificate" not in key["config"]
    assert ev.cache_key(config(net, certificate="joint"), net)["config"]["certificate"] == "joint"


def _replay(net, cfg: SweepConfig, row: pd.Series,
            make_policy=None) -> tuple[float, int, bool, bool]:
    """One sweep row, replayed with the single gymnasium env, the wrapper and the policy
    (``make_policy(eps)``; default ``CARRLPolicy``).

    The certificates' mean and max are compared here (the policy's bounds of each step, through
    ``solution_certificate`` or the joint one), within ``row_tolerances``.
    """
    opts = cfg.options
    case = paper_cases(int(row.seed), int(row.episode) + 1)[int(row.episode)]
    kind, magnitude = row.perturbation, float(row.magnitude)
    pert = make_perturbation(kind, magnitude, SENSED_POSITION, net=net, seed=0,
                             pgd_steps=cfg.pgd_steps)
    env = PerturbedObservation(
        gymnasium.make(CA, opponent=row.opponent, time_ratio=opts["time_ratio"],
                       orca_time_horizon=opts["orca_time_horizon"],
                       opponent_options={"adversarial": {"c": opts["adversarial_c"]}}), pert)
    policy = CARRLPolicy(net, float(row.eps), sensor=SENSED_POSITION, method=cfg.method,
                         certificate=cfg.certificate) \
        if make_policy is None else make_policy(float(row.eps))
    obs, _ = env.reset(options={"agents": case, "episode_key": (int(row.seed),
                                                                int(row.episode))})
    total, steps, done, info = 0.0, 0, False, {}
    certificates = []
    while not done:
        action, _ = policy.predict(obs)
        bounds = policy.last_bounds
        if cfg.certificate == "independent":
            certificates.append(float(solution_certificate(
                bounds.lower.numpy(), bounds.upper.numpy(), policy.certified[None])[0]))
        else:  # the joint one needs the difference bounds: decide the step once more
            certificates.append(float(policy.decide(obs[None]).certificate[0]))
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        steps += 1
        done = terminated or truncated
    tolerance = ev.row_tolerances("collision-avoidance", steps)
    for column, value in (("certificate_mean", np.mean(certificates)),
                          ("certificate_max", np.max(certificates))):
        assert tolerance[column].allows(getattr(row, column), value), (column, row)
    return total, steps, info["collided"], info["reached_goal"]


@pytest.mark.slow
def test_adversarial_sweep_rows_replay_with_the_single_env() -> None:
    """The adversarial-agent sweeps of page 10 (ours), each c, with and without FGST: every
    row equals the gymnasium env replaying the episode by its key (the agent's draws are the
    episode's)."""
    net = load_model("collision-avoidance")
    collided = []
    for c in (-0.25, -0.5, -1.0):
        cfg = SweepConfig(net, eps=(0.1,), perturbations={"none": [0.0], "fgst": [0.23]},
                          seeds=(0,), episodes=3,  # short episodes: ~500 steps in all
                          env={"opponent": "adversarial", "adversarial_c": c})
        df = sweep(cfg, cache=False, progress=False)
        assert set(df.opponent) == {"adversarial"}
        for row in df.itertuples():
            reward, steps, collided_, reached = _replay(net, cfg, row)
            assert (row.reward, row.steps, row.collided, row.reached_goal) == (
                reward, steps, collided_, reached), (c, row)
        collided.append(df.collided.sum())
    assert sum(collided) > 0


@pytest.mark.slow
@pytest.mark.parametrize("kind, magnitude, certificate", [
    ("uniform", 0.4, "joint"), ("fgst", 0.3, "independent"), ("pgd", 0.3, "independent")])
def test_sweep_rows_replay_with_the_single_env(kind: str, magnitude: float,
                                               certificate: str) -> None:
    """Every row (eps > 0 included) equals the gymnasium env + PerturbedObservation +
    CARRLPolicy with the same perturbation, on the paper's cases and the opponent cycle; the
    certificate columns (either kind) are recomputed from the replay's own decisions."""
    net = load_model("collision-avoidance")
    cfg = SweepConfig(net, eps=(0.0, 0.15), perturbations={kind: [magnitude]}, seeds=(2,),
                      episodes=8, pgd_steps=3, certificate=certificate)
    df = sweep(cfg, cache=False, progress=False)
    assert df.opponent.tolist() == [MIXED_CYCLE[e % 4] for e in df.episode]
    for row in df.itertuples():
        reward, steps, collided, reached = _replay(net, cfg, row)
        assert (row.reward, row.steps, row.collided, row.reached_goal) == (
            reward, steps, collided, reached), row
    # The perturbation matters for this network: without it some episodes go otherwise.
    clean = sweep(cfg.replace(perturbations={"none": [0.0]}), cache=False, progress=False)
    assert (clean.steps.to_numpy() != df.steps.to_numpy()).any()


def test_the_inflated_radius_baseline_replays_and_differs_from_carrl() -> None:
    """Fig. 1's "simply inflating the obstacle radius" as a sweep: every row equals the single
    env with ``TransformedDQN``; at eps = 0 the nominal DQN, row for row; beyond, not CARRL."""
    net = load_model("collision-avoidance")
    cfg = SweepConfig(net, eps=(0.0, 0.2), perturbations={"uniform": [0.4]}, seeds=(2,),
                      episodes=8, defense="inflated-radius")
    df = sweep(cfg, cache=False, progress=False)
    for row in df.itertuples():
        replay = _replay(net, cfg, row, lambda eps: TransformedDQN(
            net, inflate_radius, eps, sensor=SENSED_POSITION, name="inflated-radius"))
        assert (row.reward, row.steps, row.collided, row.reached_goal) == replay, row
    carrl = sweep(cfg.replace(defense="carrl"), cache=False, progress=False)
    nominal = df.eps == 0
    pd.testing.assert_frame_equal(df[nominal], carrl[nominal])
    assert (df.loc[~nominal, "steps"].to_numpy() != carrl.loc[~nominal, "steps"].to_numpy()).any()
    with pytest.raises(ValueError, match="baselines"):
        cfg.replace(defense="bigger-radius")


def test_paper_cases_order_opponents_and_blocked_flag() -> None:
    cfg = SweepConfig(ca_net(), eps=(0.0,), seeds=(1,), episodes=40)
    df = sweep(cfg, cache=False, progress=False)
    cases = paper_cases(1, 40)
    assert df.episode.tolist() == list(range(40))
    assert df.opponent.tolist() == [MIXED_CYCLE[i % len(MIXED_CYCLE)] for i in range(40)]
    expected = blocked_goal(cases) & (df.opponent == "static").to_numpy()
    np.testing.assert_array_equal(df.blocked, expected)
    assert df.blocked.any()
    # A blocked static case cannot be won: the goal is inside the obstacle's reach.
    assert not df[df.blocked].reached_goal.any()












def test_seeds_beyond_the_paper_s_cases_are_refused_before_any_episode(monkeypatch) -> None:
    monkeypatch.setattr(ev, "_run_block", lambda *a, **k: pytest.fail("computed first"))
    with pytest.raises(ValueError, match="seeds 0-4 x 500"):
        SweepConfig("collision-avoidance", seeds=(0, 7))
    with pytest.raises(ValueError, match="seeds 0-4 x 500"):
        SweepConfig("collision-avoidance", episodes=501)
    SweepConfig("collision-avoidance", seeds=(0, 7), env={"cases": "generated"})






@pytest.mark.slow
def test_parallel_blocks_give_identical_rows() -> None:
    cfg = config(ca_net(3), perturbations={"uniform": [0.3], "fgst": [0.2]}, seeds=(0, 1, 2))
    one = sweep(cfg, cache=False, progress=False)
    two = sweep(cfg, cache=False, progress=False, n_jobs=2)
    pd.testing.assert_frame_equal(one, two)


def test_cartpole_sweep_matches_gymnasium(tiny_cartpole) -> None:
    cfg = SweepConfig(tiny_cartpole, "cartpole", eps=(0.0, 0.05),
                      perturbations={"none": [0], "uniform": [0.25], "fgst": [0.1]},
                      seeds=(0,), episodes=4)
    df = sweep(cfg, cache=False, progress=False)
    assert len(df) == 3 * 2 * 4 and set(df.opponent) == {"none"}
    np.testing.assert_array_equal(df.reward, df.steps)
    np.testing.assert_array_equal(df.reached_goal, df.steps == 200)
    np.testing.assert_array_equal(df.collided, df.steps < 200)
    init = initial_states(0, range(4))
    nominal = df[(df.perturbation == "none") & (df.eps == 0)]
    for j in range(4):  # replayed on gymnasium's own CartPole-v1 with the 200-step limit
        env = gymnasium.make("CartPole-v1", max_episode_steps=200)
        env.reset(seed=0)
        env.unwrapped.state = init[j].copy()
        obs, total, done = init[j].astype(np.float32), 0.0, False
        while not done:
            action, _ = tiny_cartpole.predict(obs, deterministic=True)
            obs, reward, term, trunc, _ = env.step(int(action))
            total += reward
            done = term or trunc
        assert nominal.reward.iloc[j] == total


@pytest.mark.parametrize(
    "kwargs",
    [
        {"perturbations": {"gaussian": [0.1]}},
        {"perturbations": {"uniform": [-0.1]}},
        {"perturbations": {"none": [0.1]}},
        {"perturbations": {}},
        {"perturbations": {"uniform": []}},
        {"perturbations": [("uniform", 0.1), ("uniform", 0.1)]},
        {"eps": ()},
        {"eps": (-0.1,)},
        {"eps": (0.1, 0.1)},
        {"seeds": ()},
        {"seeds": (-1,)},
        {"episodes": 0},
        {"env": {"opponent": "kind"}},
        {"env": {"cases": "mine"}},
        {"env": {"opponents": "orca"}},
        {"method": "alpha-crown"},
        {"sensor": "magic"},
        {"domain": "pendulum"},
        {"eps_scale": (1.0,)},
        {"magnitude_scale": (1.0, 1.0, 1.0)},
        {"magnitude_scale": (1.0, -1.0)},
        {"p": 3},
        {"certificate": "exact"},
    ],
)
def test_bad_config_raises_value_error(kwargs) -> None:
    with pytest.raises(ValueError):
        config(ca_net(), **kwargs)


@pytest.mark.parametrize("kwargs", [{"eps": ("0.1",)}, {"eps": (True,)}, {"p": "inf"}])
def test_non_numeric_config_raises_type_error(kwargs) -> None:
    with pytest.raises(TypeError):
        config(ca_net(), **kwargs)


@pytest.mark.parametrize("kwargs, words", [
    ({"eps": 0.1}, r"eps must be a sequence of radii, e\.g\. \(0\.1,\)"),
    ({"eps": "0.1"}, "eps must be a sequence of radii"),
    ({"seeds": 3}, "seeds must be a sequence of seeds"),
    ({"eps_scale": 2.0}, "eps_scale must be a sequence of multipliers"),
])
def test_a_lone_value_where_a_sequence_belongs_says_so(kwargs, words) -> None:
    """``eps=0.1`` used to fail with "'float' object is not iterable"."""
    with pytest.raises(TypeError, match=words):
        config(ca_net(), **kwargs)


def test_mismatched_network_and_missing_model(tiny_cartpole, tmp_path) -> None:
    with pytest.raises(ValueError, match="inputs"):
        sweep(SweepConfig(tiny_cartpole, eps=(0.0,)), cache=False)
    with pytest.raises(FileNotFoundError):
        SweepConfig(tmp_path / "missing.zip")
    with pytest.raises(TypeError, match="SweepConfig"):
        sweep(ca_net())


def test_paper_cases_bound_the_grid() -> None:
    with pytest.raises(ValueError, match="paper"):
        sweep(config(ca_net(), seeds=(5,), env={}), cache=False)


def test_progress_bar_only_when_asked(capsys) -> None:
    sweep(config(ca_net(), episodes=2), cache=False, progress=False)
    assert capsys.readouterr().err == ""
    sweep(config(ca_net(), episodes=2), cache=False, progress=True)
    assert "sweep" in capsys.readouterr().err


def test_vector_eps_scales_each_error_component() -> None:
    net = ca_net(4)
    scaled = sweep(config(net, eps=(0.5,), eps_scale=(1.0, 0.0)), cache=False)
    assert (scaled.certified_rate < 1).any()  # the ball still moves along p_par
    zero = sweep(config(net, eps=(0.5,), eps_scale=(0.0, 0.0)), cache=False)
    nominal = sweep(config(net, eps=(0.0,)), cache=False)
    pd.testing.assert_frame_equal(zero.drop(columns="eps"), nominal.drop(columns="eps"))


def test_magnitude_scale_sizes_each_error_component() -> None:
    """Noise of sigma * (1, 0) moves p_par only: its rows differ from the isotropic sigma's and
    from no noise; without a perturbation the scale changes nothing; old cache keys are kept."""
    net = q_network(load_model("collision-avoidance"))
    iso = config(net, eps=(0.0,), perturbations={"uniform": [0.5]}, episodes=10)
    along = iso.replace(magnitude_scale=(1.0, 0.0))
    rows_along = sweep(along, cache=False)
    assert not rows_along.equals(sweep(iso, cache=False))
    assert rows_along["magnitude"].eq(0.5).all()  # the row names the sweep's magnitude
    assert "magnitude_scale" not in ev.cache_key(iso, net)["config"]
    assert ev.cache_key(along, net)["config"]["magnitude_scale"] == [1.0, 0.0]
    none = sweep(iso.replace(perturbations={"none": [0.0]}, magnitude_scale=(1.0, 0.0)),
                 cache=False)
    pd.testing.assert_frame_equal(none, sweep(iso.replace(perturbations={"none": [0.0]}),
                                              cache=False))
    assert not rows_along.drop(columns=["perturbation", "magnitude"]).equals(
        none.drop(columns=["perturbation", "magnitude"]))










@pytest.mark.slow
def test_dask_cluster_backend_gives_identical_rows() -> None:
    """A user with a cluster passes a Dask backend; the rows do not change."""
    cfg = config(ca_net(5), perturbations={"uniform": [0.3], "pgd": [0.2]}, seeds=(0, 1),
                 pgd_steps=2)
    local = sweep(cfg, cache=False, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster):
        with joblib.parallel_config(backend="dask"):
            distributed = sweep(cfg, cache=False, progress=False, n_jobs=2)
    pd.testing.assert_frame_equal(local, distributed)
