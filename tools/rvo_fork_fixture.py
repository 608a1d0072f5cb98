"""Record the mit-acl RVO2 fork's own steps as the test fixture of ``rvo2_numpy``.

Why: the adversarial opponent re-implements the fork's collaboration coefficient
(``carrl/domains/collision_avoidance/opponents/rvo2_numpy.py``), and the only ground truth is the
fork's C++. This script compiles the fork (mit-acl/Python-RVO2 @56b2451, Apache-2.0: its
``src/*.cpp`` unchanged, ``g++ -O2``, no FMA, like the shipped RVO2 builds) with the small driver
``tools/rvo_fork_oracle.cpp``, steps it on seeded random two-agent states for several
collaboration coefficients and time horizons, and writes the inputs and the fork's new positions
and velocities (float32 values, exact) to
``tests/data/rvo_fork_steps.npz``, with provenance in ``meta_json``.

Usage::

    git clone https://github.com/mit-acl/Python-RVO2 /tmp/Python-RVO2
    git -C /tmp/Python-RVO2 checkout 56b245132ea104ee8a621ddf65b8a3dd85028ed2
    .venv/bin/python tools/rvo_fork_fixture.py /tmp/Python-RVO2 [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "data" / "rvo_fork_steps.npz"
DRIVER = Path(__file__).resolve().parent / "rvo_fork_oracle.cpp"
FORK_COMMIT = "56b245132ea104ee8a621ddf65b8a3dd85028ed2"
SOURCES = ("Agent.cpp", "KdTree.cpp", "Obstacle.cpp", "RVOSimulator.cpp")
COEFFICIENTS = (-1.0, -0.5, -0.25, -0.1, 0.0, 0.1, 0.3, 0.5, 0.8)
TIME_HORIZONS = (1.0, 5.0)
DT = 0.2
N_STATES = 256
SEED = 0


def states(n: int, seed: int) -> dict[str, np.ndarray]:
    """Random pairs: an eighth overlapping, an eighth just apart (the adversary's feasible
    case), an eighth with agent 0 at rest; the rest anywhere in an 8 m square.

    :param n: the number of states.
    :param seed: the generator's seed.
    """
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-4, 4, (n, 2, 2))
    radius = 1.05 * rng.uniform(0.2, 0.8, (n, 2))
    k = n // 8
    pos[:k, 1] = pos[:k, 0] + rng.uniform(-0.8, 0.8, (k, 2))
    angle = rng.uniform(-np.pi, np.pi, k)
    gap = radius[k:2 * k].sum(axis=1) + rng.uniform(0.01, 0.6, k)
    pos[k:2 * k, 1] = pos[k:2 * k, 0] + gap[:, None] * np.stack([np.cos(angle),
                                                                  np.sin(angle)], axis=1)
    vel = rng.normal(0, 1.0, (n, 2, 2))
    vel[2 * k:3 * k, 0] = 0.0
    vmax = rng.uniform(0.5, 2.0, n)
    to_goal = rng.uniform(-6, 6, (n, 2)) - pos[:, 1]
    pref = to_goal * (vmax / np.hypot(to_goal[:, 0], to_goal[:, 1]))[:, None]
    return {"pos": pos, "vel": vel, "pref_vel": pref, "radius": radius, "max_speed": vmax}


def build(fork: Path, folder: Path) -> Path:
    """Compile the driver with the fork's sources into ``folder``; the executable's path.

    :param fork: a checkout of mit-acl/Python-RVO2.
    :param folder: where the executable goes.
    """
    src = fork / "src"
    missing = [name for name in (*SOURCES, "RVO.h") if not (src / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{fork} is not a Python-RVO2 checkout (no src/{missing[0]})")
    exe = folder / "rvo_fork_oracle"
    subprocess.run(["g++", "-O2", f"-I{src}", str(DRIVER), *(str(src / f) for f in SOURCES),
                    "-o", str(exe)], check=True)
    return exe


def fork_steps(exe: Path, s: dict[str, np.ndarray], c: float, th: float) -> np.ndarray:
    """The fork's new position and velocity of agent 1, ``(n, 4)``, for every state of ``s``.

    :param exe: the built oracle.
    :param s: the states (``states``).
    :param c: agent 1's collaboration coefficient.
    :param th: the time horizon (s).
    """
    n = len(s["max_speed"])
    rows = np.column_stack([s["pos"][:, 0], s["vel"][:, 0], s["radius"][:, 0], s["pos"][:, 1],
                            s["vel"][:, 1], s["pref_vel"], s["radius"][:, 1], s["max_speed"],
                            np.full(n, c), np.full(n, th), np.full(n, DT)])
    text = "".join(" ".join(repr(float(x)) for x in row) + "\n" for row in rows)
    out = subprocess.run([str(exe)], input=text, capture_output=True, text=True,
                         check=True).stdout
    return np.array([[float.fromhex(t) for t in line.split()] for line in out.splitlines()])


def record(fork: Path) -> dict[str, np.ndarray]:
    """The fixture's arrays: the states, the coefficients and horizons, the fork's results.

    :param fork: a checkout of mit-acl/Python-RVO2 at ``FORK_COMMIT``.
    """
    s = states(N_STATES, SEED)
    with tempfile.TemporaryDirectory() as tmp:
        exe = build(fork, Path(tmp))
        out = np.stack([np.stack([fork_steps(exe, s, c, th) for c in COEFFICIENTS])
                        for th in TIME_HORIZONS])  # (T, C, n, 4)
    if not np.array_equal(out.astype(np.float32).astype(np.float64), out):
        raise RuntimeError("the fork's outputs are not float32 values")
    agent = (fork / "src" / "Agent.cpp").read_bytes()
    compiler = subprocess.run(["g++", "--version"], capture_output=True, text=True).stdout
    meta = {"fork": "mit-acl/Python-RVO2", "fork_commit": FORK_COMMIT,
            "licence": "Apache-2.0", "agent_cpp_sha256": hashlib.sha256(agent).hexdigest(),
            "compiler": compiler.splitlines()[0], "flags": "-O2",
            "driver": "tools/rvo_fork_oracle.cpp", "generator": "tools/rvo_fork_fixture.py",
            "seed": SEED, "n_states": N_STATES, "dt": DT}
    return {**s, "c": np.array(COEFFICIENTS), "time_horizon": np.array(TIME_HORIZONS),
            "new_pos": out[..., :2].astype(np.float32), "new_vel": out[..., 2:].astype(np.float32),
            "meta_json": np.array(json.dumps(meta))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fork", type=Path, help="a checkout of mit-acl/Python-RVO2 @56b2451")
    parser.add_argument("--out", type=Path, default=FIXTURE, help="the .npz to write")
    args = parser.parse_args(argv)
    arrays = record(args.fork)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=args.out.parent)
    os.close(fd)
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size:,} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
