"""The paper's own collision-avoidance test cases (5 seed files x 500 cases, shipped data).

The paper's protocol (Sec. 5.1): every data point averages 5 x 100 episodes "initialized with the
same 5 random seeds". The reference environment's CARRL evaluation reads seed file ``k`` and
plays its cases in order, case ``i`` meeting the opponent ``opponents[i % len(opponents)]``. So
the paper-protocol evaluation here is: seed ``k`` in 0-4, its first ``n`` cases in order, the
opponent cycling with the case index over ``MIXED_CYCLE``. Provenance, digests and licence:
``data/README.md``; the file's sha256 is checked when it is first read.

A static opponent stays on its start. In about 41 % of the cases that start lies within
``r0 + r1`` of the RL agent's goal (``blocked_goal``): the paper's evaluation kept those cases, and
so do we; every sweep row says whether its episode was such a case (column ``blocked``) so that
each page can report how many episodes of a point that affects and show the numbers without them.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from carrl.io import sha256_file

from .dynamics import validate_cases

__all__ = [
    "N_CASES",
    "N_SEED_FILES",
    "PAPER_CASES_PATH",
    "PAPER_CASES_SHA256",
    "blocked_goal",
    "paper_cases",
]

PAPER_CASES_PATH = Path(__file__).resolve().parent / "data" / "carrl_paper_test_cases.npz"
PAPER_CASES_SHA256 = "e242ef8eff5a4e06024bffe80ace385726754b00c8c75f34ee90fc612d54f8b4"
N_SEED_FILES = 5
N_CASES = 500


@cache
def _all_cases() -> np.ndarray:
    if not PAPER_CASES_PATH.is_file():
        raise FileNotFoundError(f"the paper's test cases are missing: {PAPER_CASES_PATH}")
    digest = sha256_file(PAPER_CASES_PATH)
    if digest != PAPER_CASES_SHA256:
        raise ValueError(
            f"{PAPER_CASES_PATH} has sha256 {digest}, expected {PAPER_CASES_SHA256}: the shipped "
            "test cases were modified"
        )
    with np.load(PAPER_CASES_PATH, allow_pickle=False) as data:
        cases = np.array(data["cases"], dtype=np.float64)
    if cases.shape != (N_SEED_FILES, N_CASES, 2, 6):
        raise ValueError(f"{PAPER_CASES_PATH}: cases have shape {cases.shape}")
    validate_cases(cases.reshape(-1, 2, 6))
    cases.flags.writeable = False
    return cases


def paper_cases(seed: int, n: int = 100) -> np.ndarray:
    """The first ``n`` cases of seed file ``seed`` (0-4), in order: ``(n, 2, 6)`` float64.

    Rows ``[sx, sy, gx, gy, pref_speed, radius]``, row 0 the RL agent, row 1 the other agent.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise TypeError(f"seed must be an integer seed file index, got {seed!r}")
    if not 0 <= seed < N_SEED_FILES:
        raise ValueError(f"the paper's cases have seed files 0-{N_SEED_FILES - 1}, got {seed}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= N_CASES:
        raise ValueError(f"n must be an integer in [1, {N_CASES}], got {n!r}")
    return _all_cases()[int(seed), : int(n)].copy()


def blocked_goal(cases: np.ndarray) -> np.ndarray:
    """Bool ``(N,)``: the other agent's start lies within ``r0 + r1`` of the RL agent's goal.

    Where the other agent is static, it then stands on (or next to) that goal.
    """
    arr = validate_cases(cases)
    gap = np.linalg.norm(arr[:, 1, 0:2] - arr[:, 0, 2:4], axis=1)
    return gap <= arr[:, 0, 5] + arr[:, 1, 5]
