"""The highway domain in the sweeps: registration, the perturbation through the sweep's path,
CARRL's box, sound bounds on the shipped model, parallel sweeps, shipped rows and their check,
recordings and figures. Episodes are short (a few decisions) wherever the test allows."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun.chunk as rrc
import torch

from carrl.certify import prepare, q_bounds
from carrl.certify.ball import Ball
from carrl.certify.network import q_network
from carrl.domains import BUILT_IN as OPTIONAL_DOMAINS
from carrl.domains import domain_names, get_domain
from carrl.domains.highway.env import ACTIONS, IDLE, OTHER_POSITIONS, PRESENCE, SENSED_POSITIONS
from carrl.domains.highway.figures import highway_curves, highway_trajectories
from carrl.domains.highway.recording import record_highway
from carrl.domains.highway.rollouts import highway_rollout, sensed_world
from carrl.experiments import results as R
from carrl.experiments.episodes import run_episodes
from carrl.experiments.stats import summarize
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.models import load_model
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise, make_perturbation

SHORT = {"duration": 4}
SCALE = SENSED_POSITIONS.scale  # observation units per metre, (8,)


@pytest.fixture(scope="module")
def model():
    return load_model("highway")


@pytest.fixture(scope="module")
def net(model):
    return q_network(model)


def _recorded(net, kind: str, magnitude: float, eps, n: int = 3, duration: int = 4):
    """Episodes (0, 0..n-1) through the sweep's own pieces (domain batch, perturbation, CARRL)."""
    domain = get_domain("highway")
    seeds, episodes = np.zeros(n, dtype=int), np.arange(n)
    env, _ = domain.make_batch(seeds, episodes, domain.check_options({"duration": duration}))
    perturbation = make_perturbation(kind, magnitude, SENSED_POSITIONS, net=net, seed=0)
    policy = CARRLPolicy(net, eps, sensor=SENSED_POSITIONS)
    result = run_episodes(env, policy, perturbation, keys=np.stack([seeds, episodes], axis=1),
                          default_action=domain.default_action, metrics=domain.metrics,
                          record=True)
    return result, policy


# --- registration ---------------------------------------------------------------------------
@pytest.mark.slow
def test_importing_the_sweeps_does_not_import_highway_env() -> None:
    code = ("import sys, carrl.experiments.sweep, carrl.cli, carrl.training.cards, "
            "carrl.experiments.results; "
            "print(any(m.split('.')[0] in ('highway_env', 'pygame') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_highway_domain() -> None:
    assert "highway" in domain_names() and "highway" in OPTIONAL_DOMAINS
    domain = get_domain("highway")
    assert get_domain("carrl/Highway-v0") is domain
    assert domain.n_obs == 25 and domain.n_actions == 5 and domain.default_action == IDLE
    assert domain.metrics == ("speed",)
    assert domain.sensor() is SENSED_POSITIONS
    assert domain.check_options({}) == {"duration": 30}
    with pytest.raises(ValueError, match="no options"):
        domain.check_options({"lanes": 4})
    for bad in (0, -1, 2.5, True, "30"):
        with pytest.raises(ValueError, match="duration"):
            domain.check_options({"duration": bad})
    config = SweepConfig("highway", "highway", eps=(1.0,), eps_scale=(1.0, 0.25) * 4)
    assert config.eps_scale == (1.0, 0.25) * 4
    with pytest.raises(ValueError, match="eps_scale needs 8 values"):
        SweepConfig("highway", "highway", eps=(1.0,), eps_scale=(1.0, 0.25))


# --- the perturbation, through the sweep's path -----------------------------------------------
@pytest.mark.parametrize("kind, magnitude", [("uniform", 2.0), ("fgst", 1.5), ("pgd", 1.0)])
def test_perturbation_moves_only_present_other_positions(net, kind: str, magnitude: float):
    result, _ = _recorded(net, kind, magnitude, eps=0.0)
    rec = result.record
    live = rec.active  # (T, N): real decisions
    true, seen = rec.true_obs[live].astype(np.float64), rec.observed_obs[live].astype(np.float64)
    diff = seen - true
    others = np.setdiff1d(np.arange(25), OTHER_POSITIONS)
    assert np.all(diff[:, others] == 0)  # ego row, presence flags, velocities: untouched
    present = np.repeat(true[:, list(PRESENCE)] > 0.5, 2, axis=1)
    moved = diff[:, list(OTHER_POSITIONS)]
    assert np.all(moved[~present] == 0)  # an absent car has no position to mis-sense
    metres = moved / SCALE
    assert np.abs(metres).max() <= magnitude * (1 + 1e-5) + 1e-4  # float32 observations
    assert np.abs(metres[present]).max() > 0.5 * magnitude
    if kind != "uniform":  # FGST/PGD errors: FGST puts every informative component on the box
        assert np.abs(metres[present]).max() == pytest.approx(magnitude, rel=1e-4, abs=1e-4)


def test_noise_is_the_episode_stream_in_metres(net) -> None:
    """The sweep's noise is ``sigma * U[-1, 1]`` metres from the episode's own stream."""
    result, _ = _recorded(net, "uniform", 2.0, eps=0.0, n=2, duration=3)
    rec = result.record
    noise = UniformNoise(2.0, SENSED_POSITIONS)
    noise.start(np.array([[0, 0], [0, 1]]))
    for t in range(rec.true_obs.shape[0]):
        idx = np.flatnonzero(rec.active[t])
        true = rec.true_obs[t, idx].astype(np.float64)
        expected = noise.errors(true, idx, t) * np.repeat(true[:, list(PRESENCE)] > 0.5, 2, 1)
        moved = list(OTHER_POSITIONS)
        got = rec.observed_obs[t][idx][:, moved] - true[:, moved]
        np.testing.assert_allclose(got / SCALE, expected, atol=2e-4)


@pytest.mark.parametrize("kind, magnitude", [("uniform", 2.0), ("fgst", 1.0), ("pgd", 1.0)])
@pytest.mark.parametrize("eps", [(1.0, 1.0), (2.0, 2.0), (4.0, 1.0)])
def test_carrl_box_covers_every_perturbed_observation(net, kind, magnitude, eps) -> None:
    """Where CARRL's eps covers the error (per component), the true observation is in its ball;
    where the lateral eps is smaller than the error, some true observation is outside it."""
    result, policy = _recorded(net, kind, magnitude, eps=eps)
    rec = result.record
    live = rec.active
    seen, true = rec.observed_obs[live], rec.true_obs[live]
    inside = Ball(seen, policy.radius(seen), policy.p).contains(true)
    if min(eps) >= magnitude:
        assert inside.all()
    else:
        assert not inside.all()


# --- sound bounds on the shipped model --------------------------------------------------------
@pytest.fixture(scope="module")
def real_observations() -> np.ndarray:
    batch, _ = get_domain("highway").make_batch(np.zeros(6, int), np.arange(6), {"duration": 5})
    obs = [batch.reset()]
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs.append(batch.step(rng.integers(0, 5, batch.n))[0])
    return np.concatenate(obs).astype(np.float64)


@pytest.mark.parametrize("eps", [0.5, (1.0, 0.25), 2.0])
def test_shipped_model_bounds_are_sound(net, real_observations, eps) -> None:
    """No point of the ball (sampled, and PGD towards each bound) leaves ``[lower, upper]``."""
    obs = real_observations
    radius = SENSED_POSITIONS.radius(obs, eps, math.inf)
    bounds = q_bounds(prepare(net), obs, radius, method="fast-lin")
    lower, upper = bounds.lower.double(), bounds.upper.double()
    center = torch.as_tensor(obs, dtype=torch.float32)
    r = torch.as_tensor(radius, dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(20):
            u = torch.rand(center.shape, generator=gen, dtype=torch.float32) * 2 - 1
            q = net(center + u * r).double()
            assert (q >= lower - 1e-4).all() and (q <= upper + 1e-4).all()
    for sign in (1.0, -1.0):  # PGD: minimise (sign 1) / maximise (-1) every Q-value
        x = center.clone()
        for _ in range(20):
            x.requires_grad_(True)
            (grad,) = torch.autograd.grad((sign * net(x)).sum(), x)
            with torch.no_grad():
                x = torch.clamp(x - 0.25 * r * grad.sign(), center - r, center + r)
        with torch.no_grad():
            q = net(x).double()
        assert (q >= lower - 1e-4).all() and (q <= upper + 1e-4).all()
    assert (upper - lower).max() > 0


# --- parallel sweeps --------------------------------------------------------------------------
def _small_config() -> SweepConfig:
    return SweepConfig("highway", "highway", eps=(0.0, 1.0),
                       perturbations={"uniform": [2.0], "pgd": [1.0]}, seeds=(0, 1),
                       episodes=2, env={"duration": 3}, pgd_steps=2)


@pytest.mark.slow
def test_one_and_two_processes_give_identical_highway_rows() -> None:
    """(The Dask backend is tested on collision avoidance, tests/experiments/test_sweep.py.)"""
    cfg = _small_config()
    one = sweep(cfg, cache=False, progress=False)
    assert len(one) == 2 * 2 * 2 * 2 and set(one.opponent) == {"idm"}
    assert one["speed"].between(15, 45).all() and (one["steps"] <= 3).all()
    two = sweep(cfg, cache=False, progress=False, n_jobs=2)
    pd.testing.assert_frame_equal(one, two)


# --- the shipped rows and their verification ---------------------------------------------------
@pytest.fixture(scope="module")
def shipped_rows() -> tuple[pd.DataFrame, dict]:
    return R.load_results("highway")


def test_shipped_rows_describe_the_grid(shipped_rows) -> None:
    rows, sidecar = shipped_rows
    spec = R.RESULTS["highway"]
    expected = sum(c.n_episodes for c in spec.configs().values())
    assert len(rows) == expected == sidecar["rows"]
    assert sidecar["seeds"] == [0, 1, 2, 3, 4] and sidecar["episodes"] == 100
    assert set(rows["sweep"]) == set(spec.sweeps)
    assert rows.groupby(["sweep", "perturbation", "magnitude", "eps"]).size().eq(500).all()
    assert sidecar["command"] == R.regenerate_command("highway")


@pytest.mark.slow
def test_verification_passes_and_catches_a_tampered_row(shipped_rows) -> None:
    """The first episode of seed 0 at every point without perturbation, by
    carrl.experiments.compare's rule (the PGD rows are verified by the highway page's smoke run
    and the emulated other machine); a reward edited by 1e-9 relative (far above float64
    rounding, far below any real change) fails, as does a missing row."""
    rows, _ = shipped_rows
    verified = R.verify_results("highway", episodes=1, seeds=(0,), kinds=("none",),
                                shipped_rows=rows)
    fresh, comparison = verified.rows, verified.comparison
    kinds = {"none"}
    expected = sum(len(s["eps"]) * sum(1 for k in s["perturbations"] if k in kinds)
                   for s in R.RESULTS["highway"].sweeps.values())
    assert len(fresh) == comparison.rows == expected and set(fresh["perturbation"]) == kinds
    assert comparison.ok and comparison.values >= expected * 6
    assert comparison.tie_divergent == 0 and comparison.ties == 0
    tampered = rows.copy()
    iso = tampered["sweep"] == "iso"
    hit = iso & (tampered["perturbation"] == "none") & (tampered["seed"] == 0) \
        & (tampered["episode"] == 0) & (tampered["eps"] == tampered.loc[iso, "eps"].max())
    assert hit.sum() == 1
    tampered.loc[hit, "reward"] *= 1 + 1e-9
    with pytest.raises(R.StaleResultsError, match="carrl results highway --regenerate"):
        R.compare_shipped("highway", tampered, fresh)  # verify_results' comparison
    with pytest.raises(ValueError, match="seeds .* not \\[9\\]"):
        R.verify_results("highway", seeds=(9,), shipped_rows=rows)
    missing = rows.drop(index=rows.index[hit.to_numpy()])
    with pytest.raises(R.StaleResultsError, match="not in the shipped table"):
        R.compare_shipped("highway", missing, fresh)
    with pytest.raises(ValueError, match="kinds"):
        R.verify_results("highway", kinds=("gauss",), shipped_rows=rows)


def test_load_refuses_edited_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = tmp_path / "results"
    shutil.copytree(R.RESULTS_DIR, folder)
    R.load_results("highway", folder)
    sidecar_path = folder / "highway.json"
    sidecar = json.loads(sidecar_path.read_text())
    bad = dict(sidecar, model_sha256="0" * 64)
    sidecar_path.write_text(json.dumps(bad))
    with pytest.raises(R.StaleResultsError, match="model sha256"):
        R.load_results("highway", folder)
    bad = json.loads(json.dumps(sidecar))
    bad["grids"]["iso"]["eps"] = [0.0]
    sidecar_path.write_text(json.dumps(bad))
    with pytest.raises(R.StaleResultsError, match="grid"):
        R.load_results("highway", folder)
    sidecar_path.write_text(json.dumps(sidecar))
    df = pd.read_parquet(folder / "highway.parquet")
    df.loc[0, "reward"] += 1.0
    df.to_parquet(folder / "highway.parquet", index=False)
    with pytest.raises(R.StaleResultsError, match="not the file its sidecar describes"):
        R.load_results("highway", folder)
    (folder / "highway.json").unlink()
    with pytest.raises(R.StaleResultsError, match="missing"):
        R.load_results("highway", folder)
    with pytest.raises(ValueError, match="unknown shipped results"):
        R.load_results("pong")


def test_ship_results_writes_a_verifiable_table(tmp_path: Path, monkeypatch) -> None:
    """The regeneration path on a tiny grid: the written table loads and verifies."""
    tiny = R.ShippedResults(name="tiny", model="highway", seeds=(0,), episodes=2, sweeps={
        "scalar": {"domain": "highway", "eps": (0.0, 1.0), "perturbations": {"uniform": [2.0]},
                   "env": {"duration": 3}}})
    monkeypatch.setitem(R.RESULTS, "tiny", tiny)
    monkeypatch.setattr(R, "RESULTS_DIR", tmp_path)
    monkeypatch.setenv("CARRL_CACHE_DIR", str(tmp_path / "cache"))  # the sweeps' cache
    path = R.ship_results("tiny")
    rows, sidecar = R.load_results("tiny")
    assert path == tmp_path / "tiny.parquet" and len(rows) == 4
    assert sidecar["carrl_version"] and sidecar["cache_keys"]["scalar"]["source_sha256"]
    assert list(rows.columns[:2]) == ["sweep", "domain"]
    assert list((tmp_path / "cache" / "sweeps").glob("*.parquet"))  # a rerun would resume
    R.verify_results("tiny", episodes=2)


# --- pictures and recordings -------------------------------------------------------------------
def test_rollout_recording_and_figures(model, tmp_path: Path) -> None:
    noise = UniformNoise(2.0, SENSED_POSITIONS)
    dqn = highway_rollout(model, [(0, 3)], noise, config=SHORT)[0]
    carrl = highway_rollout(CARRLPolicy(model, (1.0, 0.25), sensor=SENSED_POSITIONS), [(0, 3)],
                            noise, config=SHORT)[0]
    for episode in (dqn, carrl):
        assert episode.vehicles.shape == (episode.steps + 1, 21, 3)
        assert episode.sensed.shape == (episode.steps, 4, 2)
        # The true observed positions are those of real cars (to float32 rounding).
        t0 = episode.true[0][episode.present[0]]
        gaps = np.abs(t0[:, None, :] - episode.vehicles[0, None, 1:, :2]).sum(-1).min(1)
        assert gaps.max() < 1e-3
        assert np.all(np.abs(episode.sensed - episode.true)[episode.present] <= 2.0 + 1e-3)
    np.testing.assert_array_equal(dqn.vehicles[0], carrl.vehicles[0])  # same episode
    assert np.all(dqn.eps == 0) and np.all(carrl.eps[carrl.present] == [1.0, 0.25])
    path = record_highway(tmp_path / "rec.rrd", [dqn, carrl], ["dqn", "carrl"])
    assert path.is_file() and path.stat().st_size > 1000
    named = sorted((step, text[0]) for chunk in rrc.RrdReader(path).stream().to_chunks()
                   if chunk.entity_path == "/carrl/decision/action_name"
                   for step, text in zip(*(chunk.to_record_batch().to_pydict()[column]
                                           for column in ("step", "TextLog:text")), strict=True))
    # one name per decision: the action taken, by highway-env's name
    assert named == [(t, ACTIONS[a]) for t, a in enumerate(carrl.actions[: carrl.steps])]
    with pytest.raises(ValueError, match="one label per episode"):
        record_highway(tmp_path / "bad.rrd", [dqn], ["a", "b"])
    with pytest.raises(ValueError, match="identifiers"):
        record_highway(tmp_path / "bad.rrd", [dqn, carrl], ["a", "a"])
    fig = highway_trajectories([dqn, carrl], ["DQN", "CARRL"], times=[0, 1, 2])
    # 3 snapshots in 2 columns: 2 rows per episode, the last panel of each block left empty
    visible = [ax.get_visible() for ax in fig.axes]
    assert len(visible) == 8 and visible == [True, True, True, False] * 2
    assert fig.get_size_inches()[0] <= 9.5  # fits a page's column at a readable size
    with pytest.raises(ValueError, match="columns"):
        highway_trajectories([dqn], ["DQN"], columns=0)
    with pytest.raises(ValueError, match="SENSED_POSITIONS"):
        highway_rollout(CARRLPolicy(model, 0.1), [(0, 0)], config=SHORT)


def test_sensed_world_and_curves(shipped_rows) -> None:
    obs = np.zeros((1, 25))
    obs[0, PRESENCE[0]] = 1.0
    obs[0, OTHER_POSITIONS[0]], obs[0, OTHER_POSITIONS[1]] = 10 * SCALE[0], 4 * SCALE[1]
    world, present = sensed_world(obs, np.array([[100.0, 8.0]]))
    np.testing.assert_allclose(world[0, 0], [110.0, 12.0])
    assert present.tolist() == [[True, False, False, False]] and np.isnan(world[0, 1]).all()
    rows, _ = shipped_rows
    summary = summarize(rows, by=("sweep", "perturbation", "magnitude", "eps"),
                        metrics=("collided", "speed", "reward"), n_boot=20)
    assert highway_curves(summary).axes
    with pytest.raises(ValueError, match="no rows for perturbation"):
        highway_curves(summary, kinds=("gauss",))
