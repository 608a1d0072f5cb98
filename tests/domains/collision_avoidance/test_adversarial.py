"""The "adversarial" opponent (ours) and its numpy RVO2 step with a collaboration coefficient.

Ground truth: the mit-acl RVO2 fork's own C++ (its steps recorded in
``tests/data/rvo_fork_steps.npz`` by ``tools/rvo_fork_fixture.py``; ``tests/data/README.md``) and
pyrvo, the RVO2 the ``"orca"`` opponent runs. Both compute in float32 with correctly rounded
+, -, *, /, sqrt and no FMA, as the numpy step does in the same order, so every comparison with
them is exact.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from precision import F32  # tests/precision.py
from repo import ROOT  # tests/repo.py
from scipy.stats import binomtest

from carrl.domains.collision_avoidance import (
    BatchedCollisionAvoidance,
    CollisionAvoidanceEnv,
    CollisionAvoidanceVecEnv,
    paper_cases,
)
from carrl.domains.collision_avoidance.dynamics import (
    DT,
    State,
    apply_commands,
    ego_frame,
    initial_state,
    surface_gap,
)
from carrl.domains.collision_avoidance.opponents import make_opponent
from carrl.domains.collision_avoidance.opponents.adversarial import (
    STREAM_TAG,
    AdversarialORCA,
    redraw_due,
)
from carrl.domains.collision_avoidance.opponents.basic import (
    ORCA,
    NonCooperative,
    displacement_command,
)
from carrl.domains.collision_avoidance.opponents.rvo2_numpy import orca_step
from carrl.experiments.sweep import SweepConfig

FIXTURE = ROOT / "tests" / "data" / "rvo_fork_steps.npz"
MAX_TURN = np.pi / 6
F64 = 2.0**-53


def random_state(n: int, seed: int) -> State:
    """Varied 2-agent states: random speeds, radii, velocities, headings; a tenth overlapping."""
    rng = np.random.default_rng(seed)
    cases = np.empty((n, 2, 6))
    cases[:, :, 0:4] = rng.uniform(-5, 5, (n, 2, 4))
    cases[:, :, 4] = rng.uniform(0.5, 2.0, (n, 2))
    cases[:, :, 5] = rng.uniform(0.2, 0.8, (n, 2))
    k = n // 10
    cases[:k, 1, 0:2] = cases[:k, 0, 0:2] + rng.uniform(-0.8, 0.8, (k, 2))
    state = initial_state(cases, 2.0)
    state.vel = rng.normal(0.0, 1.0, (n, 2, 2))
    state.vel[k:2 * k] = 0.0
    state.heading = rng.uniform(-np.pi, np.pi, (n, 2))
    return state


def keys_for(episodes: np.ndarray, seed: int = 7) -> np.ndarray:
    return np.stack([np.full(len(episodes), seed), episodes], axis=1)


# --- the fork and pyrvo ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def fork() -> dict:
    with np.load(FIXTURE, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def test_matches_the_rvo2_fork_exactly(fork: dict) -> None:
    """Every coefficient (adversarial, non-cooperative, less and more than ORCA's half) and both
    time horizons, bit for bit, on states that reach every branch."""
    meta = json.loads(str(fork["meta_json"]))
    assert meta["fork_commit"].startswith("56b2451") and meta["fork"] == "mit-acl/Python-RVO2"
    args = (fork["pos"], fork["vel"], fork["pref_vel"], fork["radius"], fork["max_speed"])
    lp3 = {}
    for t, th in enumerate(fork["time_horizon"]):
        for k, c in enumerate(fork["c"]):
            new_pos, new_vel, infeasible = orca_step(*args, c, th, DT)
            np.testing.assert_array_equal(new_pos, fork["new_pos"][t, k], err_msg=f"c={c}")
            np.testing.assert_array_equal(new_vel, fork["new_vel"][t, k], err_msg=f"c={c}")
            lp3[th, c] = int(infeasible.sum())
    n = len(fork["max_speed"])
    apart = np.hypot(*(fork["pos"][:, 0] - fork["pos"][:, 1]).T) > fork["radius"].sum(axis=1)
    assert 20 < (~apart).sum() < n / 4  # overlapping pairs
    assert all(0 < lp3[th, c] < n for th in fork["time_horizon"] for c in fork["c"] if c != 0)
    assert all(lp3[th, 0.0] == 0 for th in fork["time_horizon"])  # no line, nothing infeasible
    # the adversary's LP is feasible for some pairs, and |c| then matters
    assert not np.array_equal(fork["new_vel"][0, 0], fork["new_vel"][0, 1])


@pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler (g++) to build the fork")
@pytest.mark.skipif("CARRL_RVO_FORK_SRC" not in os.environ,
                    reason="CARRL_RVO_FORK_SRC (a Python-RVO2 checkout @56b2451) is not set; "
                           "the fork's recorded steps are checked from the fixture instead")
def test_fixture_is_what_the_fork_computes(tmp_path: Path, fork: dict) -> None:
    out = tmp_path / "steps.npz"
    subprocess.run([sys.executable, str(ROOT / "tools" / "rvo_fork_fixture.py"),
                    os.environ["CARRL_RVO_FORK_SRC"], "--out", str(out)], check=True)
    with np.load(out) as fresh:
        for key in ("pos", "vel", "c", "new_pos", "new_vel"):
            np.testing.assert_array_equal(fresh[key], fork[key])


@pytest.mark.parametrize("time_horizon", [1.0, 5.0])
def test_half_is_the_orca_opponent(time_horizon: float) -> None:
    """c = 0.5 gives pyrvo's ORCA commands exactly, through every branch of RVO2."""
    state = random_state(2000, 1)
    idx = np.arange(state.n)
    ours = make_opponent("adversarial", c=0.5, time_horizon=time_horizon)
    ours.reset(state, idx)  # c >= 0 draws nothing: no keys needed
    speed, dheading = ours.commands(state, idx)
    ref_speed, ref_dheading = ORCA(time_horizon).commands(state, idx)
    np.testing.assert_array_equal(speed, ref_speed)
    np.testing.assert_array_equal(dheading, ref_dheading)
    _, _, infeasible = orca_step(state.pos, state.vel, np.zeros((state.n, 2)),
                                 1.05 * state.radius, state.pref_speed[:, 1], 0.5,
                                 time_horizon, DT)
    assert infeasible.sum() > 20 and (surface_gap(state) < 0).sum() > 20


@pytest.mark.parametrize(("dtype", "u"), [(np.float32, F32), (np.float64, F64)])
def test_zero_is_the_noncooperative_opponent(dtype: type, u: float) -> None:
    """c = 0 heads at the goal at the preferred speed, as "noncoop", within the rounding of
    RVO2's arithmetic; a turn beyond pi/6 is RVO's stop-and-turn."""
    state = random_state(3000, 4)
    idx = np.arange(state.n)
    ours = AdversarialORCA(c=0.0, dtype=dtype)
    ours.reset(state, idx)
    speed, dheading = ours.commands(state, idx)
    ref_speed, ref_dheading = NonCooperative().commands(state, idx)
    _, _, _, heading_ego = ego_frame(state.pos[:, 1], state.goal[:, 1], state.heading[:, 1])
    # The displacement carries 4 roundings (position in, v dt, the sum, the preferred
    # velocity's) of numbers below the largest coordinate + 1 m, per component.
    disp_error = np.sqrt(2) * 4 * u * (np.abs(state.pos).max() + 1.0)
    speed_tol = disp_error / DT + 8 * F64
    heading_tol = disp_error / (ref_speed * DT) + 8 * F64
    mild = np.abs(heading_ego) < MAX_TURN - heading_tol
    assert mild.sum() > 200
    assert np.all(np.abs(speed - ref_speed)[mild] <= speed_tol)
    assert np.all(np.abs(dheading - ref_dheading)[mild] <= heading_tol[mild])
    sharp = np.abs(heading_ego) > MAX_TURN + heading_tol
    assert sharp.sum() > 200
    np.testing.assert_array_equal(speed[sharp], 0.0)
    np.testing.assert_array_equal(dheading[sharp], -np.sign(heading_ego[sharp]) * MAX_TURN)


# --- the adversary's geometry ---------------------------------------------------------------


def run_pair(c: float, start0: tuple[float, float], v0: float, steps: int = 60) -> np.ndarray:
    """Surface gaps per step: agent 1 from (-6, 0) to (6, 0); agent 0 passive, at rest (v0 = 0)
    or going straight along -x at v0 without reacting."""
    cases = np.array([[[*start0, start0[0] - 100.0, start0[1], 1.0, 0.5],
                       [-6.0, 0.0, 6.0, 0.0, 1.0, 0.5]]])
    state = initial_state(cases, 10.0)
    idx = np.array([0])
    opp = AdversarialORCA(c=c)
    opp.reset(state, idx, keys_for(idx))
    gaps = []
    for _ in range(steps):
        speed, dheading = opp.commands(state, idx)
        apply_commands(state, idx, np.array([[v0, speed[0]]]), np.array([[0.0, dheading[0]]]),
                       np.array([[v0 > 0, True]]))
        gaps.append(surface_gap(state)[0])
        if gaps[-1] <= 0:
            break
    return np.array(gaps)


@pytest.mark.parametrize(("start0", "v0"), [((0.0, 3.0), 0.0), ((4.0, 3.0), 0.5)])
def test_adversary_closes_the_gap_on_a_passive_agent(start0: tuple, v0: float) -> None:
    """A passive agent 3 m off agent 1's straight path, at rest or crossing: the always-
    adversarial agent (c = -1) is closer at every step and hits it; c = 0 passes 2 m clear."""
    adversary, noncoop = run_pair(-1.0, start0, v0), run_pair(0.0, start0, v0)
    assert adversary[-1] <= 0 and len(adversary) < 40
    assert noncoop.min() > 1.9
    assert np.all(adversary < noncoop[:len(adversary)])
    assert np.all(np.diff(adversary) < 0)  # it closes in at every step


def test_a_half_adversary_collides_more_than_orca() -> None:
    """On the paper's cases with a straight-driving RL agent, c = -0.5 collides more often than
    ORCA (c = 0.5) and non-cooperative (c = 0) agents."""
    cases = paper_cases(0, 60)
    collided = {}
    for c in (-0.5, 0.0, 0.5):
        env = BatchedCollisionAvoidance(cases, "adversarial", opponent_options={
            "adversarial": {"c": c}})
        env.reset()
        while env.active.any():
            env.step(np.full(env.n, 5))
        collided[c] = int(env.collided.sum())
    assert collided[-0.5] > collided[0.0] >= collided[0.5]


# --- the regime draws -----------------------------------------------------------------------


def test_redraws_fall_on_the_reference_steps() -> None:
    t, due = 0.0, []
    for _ in range(1000):
        due.append(bool(redraw_due(np.array([t]), 1.0, DT)[0]))
        t += DT  # the reference's agent clock accumulates dt the same way
    np.testing.assert_array_equal(np.flatnonzero(due), np.arange(0, 1000, 5))


def test_adversarial_with_probability_abs_c_redrawn_every_second() -> None:
    n, steps, c = 4000, 30, -0.3
    state = random_state(n, 5)
    idx = np.arange(n)
    opp = AdversarialORCA(c=c)
    opp.reset(state, idx, keys_for(idx))
    flags = []
    for _ in range(steps):
        opp.commands(state, idx)
        flags.append(opp.adversarial.copy())
    flags = np.array(flags)
    for s in range(steps):
        if s % 5:
            np.testing.assert_array_equal(flags[s], flags[s - 1])
        else:
            assert binomtest(int(flags[s].sum()), n, abs(c)).pvalue > 1e-4
    draws = flags[::5]
    both = int((draws[1:] & draws[:-1]).sum())  # successive draws independent: c**2
    assert binomtest(both, draws[1:].size, c**2).pvalue > 1e-4
    # the stream is the episode's own: default_rng([seed, episode, tag])
    first = np.random.default_rng([7, 12, STREAM_TAG]).random()
    assert flags[0, 12] == (not first < (1 - abs(c)))


def test_draws_do_not_depend_on_the_batch() -> None:
    alone_state = random_state(1, 6)
    batch_state = random_state(12, 8)
    batch_state.put(np.array([5]), alone_state)
    solo, batched = AdversarialORCA(c=-0.5), AdversarialORCA(c=-0.5)
    solo.reset(alone_state, np.array([0]), keys_for(np.array([42])))
    episodes = np.array([3, 9, 1, 0, 7, 42, 11, 2, 5, 8, 6, 4])
    batched.reset(batch_state, np.arange(12), keys_for(episodes))
    rng = np.random.default_rng(0)
    for step in range(23):
        a = solo.commands(alone_state, np.array([0]))
        idx = np.union1d(np.flatnonzero(rng.random(12) < 0.6), [5])  # the rest run irregularly
        b = batched.commands(batch_state, idx)
        pos = int(np.flatnonzero(idx == 5)[0])
        assert (a[0][0], a[1][0]) == (b[0][pos], b[1][pos]), step
        assert solo.adversarial[0] == batched.adversarial[5], step
        if step == 10:  # restarting a neighbour slot does not disturb episode 42
            batched.reset(batch_state, np.array([2]), keys_for(np.array([99])))


def test_every_regime_obeys_the_turn_rule() -> None:
    state = random_state(3000, 9)
    idx = np.arange(state.n)
    for c in (-1.0, -0.5, 0.0, 0.3, 0.5):
        opp = AdversarialORCA(c=c)
        opp.reset(state, idx, keys_for(idx))
        speed, dheading = opp.commands(state, idx)
        assert np.all(np.abs(dheading) <= MAX_TURN)
        assert ((speed == 0) & (np.abs(dheading) == MAX_TURN)).sum() > 100  # stop-and-turns
    angles = np.linspace(-np.pi, np.pi, 721)[:-1] + np.pi / 720  # off the pi/6 boundary
    new_pos = 0.2 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    speed, dheading = displacement_command(new_pos, np.zeros((720, 2)), np.zeros(720), MAX_TURN)
    sharp = np.abs(angles) > MAX_TURN
    np.testing.assert_array_equal(speed[sharp], 0.0)
    np.testing.assert_array_equal(np.abs(dheading[sharp]), MAX_TURN)
    np.testing.assert_allclose(speed[~sharp], 1.0, rtol=8 * F64)
    np.testing.assert_allclose(dheading[~sharp], angles[~sharp], atol=8 * F64)


# --- the environments -------------------------------------------------------------------------


def test_envs_key_the_draws_by_episode() -> None:
    """The batched env, the VecEnv and the single env give episode (s, e) the same draws."""
    cases = paper_cases(1, 12)
    opts = {"adversarial": {"c": -1.0}}  # always adversarial once drawn: many collisions
    batch = BatchedCollisionAvoidance(cases, "adversarial", opponent_options=opts,
                                      keys=keys_for(np.arange(12), seed=1))
    batch.reset()
    while batch.active.any():
        batch.step(np.full(batch.n, 5))
    assert batch.collided.sum() >= 6
    single = CollisionAvoidanceEnv("adversarial", opponent_options=opts)
    for e in (3, 10):
        single.reset(options={"agents": cases[e], "episode_key": (1, e)})
        done = False
        while not done:
            _, _, terminated, truncated, info = single.step(5)
            done = terminated or truncated
        assert info["collided"] == batch.collided[e]
        np.testing.assert_array_equal(single.batch.state.pos[0], batch.state.pos[e])
    vec = CollisionAvoidanceVecEnv(3, opponent="adversarial", seed=4, opponent_options=opts)
    vec.reset()
    np.testing.assert_array_equal(vec.batch.keys, [[4, 0], [4, 1], [4, 2]])
    for _ in range(120):
        vec.step(np.full(3, 5))
    assert vec.batch.keys[:, 1].max() >= 3  # restarted slots carry the next episodes' keys
    assert len(set(vec.batch.keys[:, 1].tolist())) == 3


def test_bad_input_is_refused_before_any_step() -> None:
    state = random_state(4, 10)
    opp = AdversarialORCA(c=-0.5)
    with pytest.raises(ValueError, match="episode keys"):
        opp.reset(state, np.arange(4))
    with pytest.raises(ValueError, match=r"shape \(4, 2\)"):
        opp.reset(state, np.arange(4), np.zeros((3, 2), dtype=int))
    with pytest.raises(ValueError, match="non-negative"):
        opp.reset(state, np.arange(4), -np.ones((4, 2), dtype=int))
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        AdversarialORCA(c=-1.5)
    with pytest.raises(TypeError, match="must be a number"):
        AdversarialORCA(c="-0.5")
    with pytest.raises(ValueError, match=r"episode keys must be integers of shape \(2, 2\)"):
        BatchedCollisionAvoidance(paper_cases(0, 2), "adversarial", keys=[[0, 0]])
    with pytest.raises(ValueError, match="adversarial_c must be a number in"):
        SweepConfig("collision-avoidance", env={"opponent": "adversarial", "adversarial_c": 2})
    with pytest.raises(ValueError, match="episode keys"):
        CollisionAvoidanceEnv("adversarial").reset(options={"episode_key": (-1, 0)})
