"""The collision-avoidance recordings: rerun reads them back with the right content."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
import torch

from carrl.domains.collision_avoidance import SENSED_POSITION, paper_cases
from carrl.domains.collision_avoidance.dynamics import ACTIONS
from carrl.domains.collision_avoidance.recording import (
    ACTION_SERIES,
    record_episode,
    record_rollout,
)
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise

T = 12
N_ACTIONS = 11


def _episode(seed: int = 0) -> dict:
    """A short episode: the agent swerves past the other agent, observed with known noise."""
    rng = np.random.default_rng(seed)
    positions = np.zeros((T + 1, 2, 2))
    positions[:, 0, 0] = np.linspace(-3.0, 0.0, T + 1)
    positions[:, 0, 1] = np.linspace(0.0, 0.6, T + 1)
    positions[:, 1, 0] = np.linspace(3.0, 0.5, T + 1)
    q_values = rng.normal(size=(T, N_ACTIONS))
    return {
        "positions": positions,
        "goals": np.array([[3.0, 0.0], [-3.0, 0.0]]),
        "radii": np.array([0.5, 0.4]),
        "observed_other": positions[:T, 1] + rng.uniform(-0.3, 0.3, size=(T, 2)),
        "actions": rng.integers(0, N_ACTIONS, size=T),
        "q_values": q_values,
        "q_lower": q_values - rng.uniform(0.0, 1.0, size=(T, N_ACTIONS)),
        "certificate": rng.uniform(0.0, 0.5, size=T) * (rng.uniform(size=T) > 0.3),
        "eps": np.array([0, 0, 0, 0, 0.1, 0.2, 0, 0, 0, 0, 0], dtype=float),
    }


def _columns(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> column -> values, merged over chunks, via rerun's own RRD reader."""
    out: dict[str, dict[str, list]] = {}
    for chunk in rrc.RrdReader(path).stream().to_chunks():
        table = chunk.to_record_batch().to_pydict()
        entity = out.setdefault(chunk.entity_path, {})
        for name, values in table.items():
            entity.setdefault(name, []).extend(values)
    for entity in out.values():  # chunks may interleave: order rows by the step timeline
        if "step" in entity:
            order = np.argsort(entity["step"], kind="stable")
            for name in entity:
                entity[name] = [entity[name][i] for i in order]
    return out


def test_recording_holds_the_episode(tmp_path: Path) -> None:
    episode = _episode()
    path = record_episode(tmp_path / "sub" / "ep.rrd", outcome="collision", **episode)
    assert path.is_file() and path.stat().st_size > 0
    assert not [p for p in path.parent.iterdir() if p.suffix == ".tmp"]
    data = _columns(path)
    expected = {
        "/world/goals", "/world/agent", "/world/other", "/world/other_observed",
        "/world/eps_box", "/world/agent_path", "/world/other_path",
        "/decision/action", "/decision/heading_change_deg", "/decision/outcome",
        "/decision/certificate",
    } | {f"/q/{name}" for name in ACTION_SERIES} | {f"/q_lower/{name}" for name in ACTION_SERIES}
    assert expected <= set(data)

    agent = data["/world/agent"]
    assert agent["step"] == list(range(T + 1))
    true = episode["positions"]
    np.testing.assert_allclose(np.concatenate(agent["Points2D:positions"]), true[:, 0])
    np.testing.assert_allclose(np.concatenate(agent["Points2D:radii"]), 0.5)
    other = data["/world/other"]
    np.testing.assert_allclose(np.concatenate(other["Points2D:positions"]), true[:, 1])

    observed = np.concatenate(data["/world/other_observed"]["Points2D:positions"])
    np.testing.assert_allclose(observed, episode["observed_other"], atol=1e-6)

    # The eps box is a closed rectangle centred on the observation with the ego-frame half sizes.
    for t, strip in enumerate(data["/world/eps_box"]["LineStrips2D:strips"]):
        corners = np.asarray(strip[0], dtype=float)
        assert corners.shape == (5, 2)
        np.testing.assert_allclose(corners[0], corners[-1])
        np.testing.assert_allclose(corners[:4].mean(axis=0), observed[t], atol=1e-5)
        side_a = np.linalg.norm(corners[1] - corners[0])
        side_b = np.linalg.norm(corners[2] - corners[1])
        np.testing.assert_allclose(sorted([side_a, side_b]), [0.2, 0.4], atol=1e-5)
        # ... rotated into the ego frame: its p_par side (0.2 m) runs along agent -> goal.
        to_goal = episode["goals"][0] - true[t, 0]
        along = (corners[1] - corners[0]) / side_a
        np.testing.assert_allclose(abs(along @ to_goal) / np.linalg.norm(to_goal), 1.0, atol=1e-5)
        np.testing.assert_allclose(side_a, 0.2, atol=1e-5)

    for k in (0, 5, 10):
        q = data[f"/q/{ACTION_SERIES[k]}"]
        assert q["step"] == list(range(T))
        np.testing.assert_allclose(np.concatenate(q["Scalars:scalars"]), episode["q_values"][:, k])
        q_lower = np.concatenate(data[f"/q_lower/{ACTION_SERIES[k]}"]["Scalars:scalars"])
        np.testing.assert_allclose(q_lower, episode["q_lower"][:, k])
    actions = np.concatenate(data["/decision/action"]["Scalars:scalars"])
    np.testing.assert_array_equal(actions, episode["actions"])
    certificate = np.concatenate(data["/decision/certificate"]["Scalars:scalars"])
    np.testing.assert_array_equal(certificate, episode["certificate"])
    headings = np.concatenate(data["/decision/heading_change_deg"]["Scalars:scalars"])
    np.testing.assert_allclose(headings, np.degrees(ACTIONS[episode["actions"]]))
    assert {round(h) for h in headings} <= {int(name[:-3]) for name in ACTION_SERIES}
    assert data["/decision/outcome"]["TextLog:text"] == [["collision"]]


def test_nominal_episode_has_no_bounds_and_no_box(tmp_path: Path) -> None:
    episode = _episode(1)
    episode.update(q_lower=None, certificate=None, eps=0.0)
    data = _columns(record_episode(tmp_path / "nominal.rrd", **episode))
    assert "/q/-30deg" in data
    assert not any(name.startswith("/q_lower") for name in data)
    assert "/decision/certificate" not in data
    assert "/world/eps_box" not in data


def test_rerun_cli_reads_the_recording(tmp_path: Path) -> None:
    episode = _episode(2)
    path = record_episode(tmp_path / "ep.rrd", **episode)
    cli = Path(sys.executable).with_name("rerun")  # installed with rerun-sdk in the venv
    env = {**os.environ, "CI": "true", "RERUN_ANALYTICS": "0", "HOME": str(tmp_path)}
    verify = subprocess.run([str(cli), "rrd", "verify", str(path)], env=env,
                            capture_output=True, text=True, timeout=60, check=False)
    assert verify.returncode == 0, verify.stderr
    stats = subprocess.run([str(cli), "rrd", "stats", str(path)], env=env,
                           capture_output=True, text=True, timeout=60, check=True)
    assert "/world/other_observed" in stats.stdout
    assert "/q_lower/0deg" in stats.stdout
    assert "step" in stats.stdout


def test_series_are_named_by_heading_change() -> None:
    degrees = [float(name.removesuffix("deg")) for name in ACTION_SERIES]
    np.testing.assert_allclose(degrees, np.degrees(ACTIONS), atol=1e-9)
    assert len(set(ACTION_SERIES)) == len(ACTIONS)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"positions": np.zeros((1, 2, 2))}, "at least"),
        ({"positions": np.zeros((T + 1, 3, 2))}, "positions must have shape"),
        ({"radii": np.array([0.5, -0.1])}, "radii must be positive"),
        ({"observed_other": np.zeros((T - 1, 2))}, "observed_other must have shape"),
        ({"actions": np.full(T, 11)}, "actions must be <"),
        ({"actions": np.full(T, 1.5)}, "non-negative integers"),
        ({"q_lower": np.zeros((T, 3))}, "q_lower must have shape"),
        ({"q_values": np.zeros((T, 3))}, "q_values must have shape"),
        ({"certificate": np.zeros(T - 1)}, "certificate must have shape"),
        ({"certificate": np.full(T, -0.1)}, "certificate must be >= 0"),
        ({"eps": -0.1}, "eps must be >= 0"),
        ({"eps": np.zeros(3)}, "eps must be a scalar"),
        ({"q_values": np.full((T, N_ACTIONS), np.inf)}, "q_values contains NaN or inf"),
        ({"goals": np.array([[np.nan, 0.0], [1.0, 1.0]])}, "goals contains NaN"),
    ],
)
def test_bad_input_raises(tmp_path: Path, change: dict, message: str) -> None:
    episode = _episode()
    episode.update(change)
    with pytest.raises(ValueError, match=message):
        record_episode(tmp_path / "bad.rrd", **episode)
    assert not (tmp_path / "bad.rrd").exists()


def test_records_a_real_rollout(tmp_path: Path) -> None:
    """End to end: a CARRL policy on the batched env under noise, recorded and read back."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(11, 16), torch.nn.ReLU(), torch.nn.Linear(16, N_ACTIONS)
    )
    policy = CARRLPolicy(net, 0.1, sensor=SENSED_POSITION)
    traj = rollout(policy, paper_cases(0, 3), "noncoop", UniformNoise(0.3, SENSED_POSITION))
    path = record_rollout(tmp_path / "real.rrd", traj, 1, policy.radius(traj.observed_obs[0])[0])
    data = _columns(path)
    steps = int(traj.steps[1])
    np.testing.assert_allclose(
        np.concatenate(data["/world/agent"]["Points2D:positions"]),
        traj.positions[: steps + 1, 1, 0],
    )
    np.testing.assert_allclose(
        np.concatenate(data["/world/other_observed"]["Points2D:positions"]),
        traj.observed_other[:steps, 1], atol=1e-5,
    )
    np.testing.assert_allclose(
        np.concatenate(data["/q_lower/0deg"]["Scalars:scalars"]), traj.q_lower[:steps, 1, 5],
        rtol=1e-6,
    )
    assert len(data["/world/eps_box"]["LineStrips2D:strips"]) == steps
    np.testing.assert_array_equal(  # the decisions' own certificates, as the rollout kept them
        np.concatenate(data["/decision/certificate"]["Scalars:scalars"]),
        traj.certificate[:steps, 1])
    assert (traj.certificate[:steps, 1] > 0).any()
    (outcome,) = data["/decision/outcome"]["TextLog:text"]
    assert outcome[0].endswith(f"after {steps} steps against noncoop")
    with pytest.raises(ValueError, match="out of range"):
        record_rollout(tmp_path / "bad.rrd", traj, 3)
