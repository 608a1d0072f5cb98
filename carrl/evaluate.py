"""Batched evaluation sweeps: robustness ``eps`` x perturbation x seed x episode (paper Fig. 3, 4).

``sweep`` runs a whole grid with batched environments: every episode of every ``eps`` value of
one perturbation (kind, magnitude) steps together, the attack and the CARRL decision are one
batched call per step over the still-running episodes. It returns a tidy DataFrame, one row per
episode, cached on disk by a hash of the full configuration. ``summarize`` gives means with 95 %
bootstrap intervals per grid point, ``best_eps`` the reward-maximising ``eps`` per magnitude, and
``rollout`` the full per-step record of a few episodes for trajectory plots and recordings.

Common random numbers (the paper's "same 5 random seeds"): for seed ``s`` the cases are
``carrl.envs.test_cases(episodes_per_seed, s)`` (CartPole: ``default_rng(s)`` initial states),
the noise offsets of episode ``j`` at step ``t`` come from one stream per seed
(``UniformNoise(sigma, mask, seed=(s, 1))``, ``sigma * U[-1, 1]``), drawn for every episode on
every step; so every ``eps`` (and every ``sigma``) sees the same cases and the same noise.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

import carrl
from carrl.attacks import PERTURBATIONS, Perturbation, UniformNoise, make_perturbation
from carrl.bounds import METHODS
from carrl.defense import CARRLPolicy
from carrl.networks import linear_relu_layers, q_network

__all__ = [
    "COLUMNS",
    "ENV_IDS",
    "FIG3_GRID",
    "Trajectories",
    "best_eps",
    "cache_path",
    "rollout",
    "summarize",
    "sweep",
    "sweep_config",
]

CA_ENV = "carrl/CollisionAvoidance-v0"
CARTPOLE_ENV = "CartPole-v1"
ENV_IDS = (CA_ENV, CARTPOLE_ENV)
CARTPOLE_MAX_STEPS = 200  # the paper's CartPole episodes are capped at 200 steps
COLUMNS = (
    "env", "opponent", "perturbation", "magnitude", "eps", "seed", "episode", "reward",
    "collided", "reached_goal", "timed_out", "steps", "certified_rate",
)
METRICS = ("reward", "collided", "reached_goal", "timed_out", "steps", "certified_rate")
FIG3_GRID: dict[str, dict[str, Any]] = {
    "smoke": {"eps": [0.0, 0.1], "fgst": [0.23], "uniform": [0.55], "seeds": (0,),
              "episodes": 4},
    "quick": {"eps": [0.0, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3],
              "fgst": [0.0, 0.1, 0.17, 0.23, 0.3], "uniform": [0.1, 0.28, 0.4, 0.55],
              "seeds": (0, 1), "episodes": 50},
    "full": {"eps": [0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4],
             "fgst": [0.0, 0.05, 0.1, 0.17, 0.23, 0.3], "uniform": [0.1, 0.28, 0.4, 0.55],
             "seeds": (0, 1, 2, 3, 4), "episodes": 100},
}
"""The paper's Fig. 3/4 grid per notebook mode: eps values, FGST and noise magnitudes (m), seeds
and episodes per seed. ``full`` is the paper's protocol: 11 eps x 10 magnitudes x 5 x 100
= 55,000 episodes."""
SWEEP_FORMAT = 2  # bump when the meaning of cached rows changes
DEFAULT_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "carrl" / "sweeps"


# ----------------------------------------------------------------------------------------------
# Configuration, validation and the cache key


def _floats(name: str, values: Iterable[float]) -> list[float]:
    out = [float(v) for v in values]
    if not out:
        raise ValueError(f"{name} is empty: the grid needs at least one value")
    for v in out:
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has repeated values: {out}")
    return out


def _perturbation_grid(perturbations: Any) -> list[tuple[str, float]]:
    """``{"fgst": [0.1, 0.2], "uniform": [0.3]}`` or ``[("fgst", 0.1), ...]`` -> pairs."""
    if isinstance(perturbations, Mapping):
        pairs = []
        for kind, mags in perturbations.items():
            mags = [mags] if isinstance(mags, int | float) else list(mags)
            if not mags:
                raise ValueError(f"perturbation {kind!r} has no magnitudes")
            pairs += [(kind, m) for m in mags]
    else:
        pairs = [tuple(p) for p in perturbations]
    if not pairs:
        raise ValueError("perturbations is empty: the grid needs at least one perturbation")
    out = []
    for pair in pairs:
        if len(pair) != 2:
            raise ValueError(f"a perturbation is a (kind, magnitude) pair, got {pair!r}")
        kind, mag = pair
        if kind not in PERTURBATIONS:
            raise ValueError(f"unknown perturbation {kind!r}; expected one of {PERTURBATIONS}")
        mag = float(mag)
        if not math.isfinite(mag) or mag < 0:
            raise ValueError(f"magnitude of {kind!r} must be finite and >= 0, got {mag}")
        if kind == "none" and mag != 0:
            raise ValueError(f"perturbation 'none' takes magnitude 0, got {mag}")
        out.append((str(kind), mag))
    if len(set(out)) != len(out):
        raise ValueError(f"perturbations has repeated entries: {out}")
    return out


def _weights_hash(net: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for w, b in linear_relu_layers(net):
        for t in (w, b):
            arr = t.detach().cpu().contiguous().numpy()
            h.update(str((arr.shape, arr.dtype.str)).encode())
            h.update(arr.tobytes())
    return h.hexdigest()


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _load(model: Any) -> tuple[torch.nn.Sequential, str | None]:
    """The Q-network of ``model`` (object, path or shipped name) and its file hash if any."""
    if isinstance(model, str | os.PathLike):
        from carrl.train import CONFIGS, MODELS_DIR, load_model

        path = Path(model)
        if isinstance(model, str) and model in CONFIGS:
            path = MODELS_DIR / f"{CONFIGS[model].stem}.zip"
        loaded = load_model(model)
        return q_network(loaded), _file_hash(path) if path.is_file() else None
    return q_network(model), None


def sweep_config(
    model: Any,
    env_id: str,
    eps_values: Sequence[float],
    perturbations: Any,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    episodes_per_seed: int = 100,
    *,
    opponent: str | None = None,
    p: float = float("inf"),
    method: str = "crown",
    time_ratio: float = 8.0,
    pgd_steps: int = 10,
    pgd_step_size: float | None = None,
    perturbed: Sequence[int] | None = None,
) -> tuple[dict[str, Any], torch.nn.Sequential]:
    """Validate a sweep's arguments; return its full configuration (the cache key) and net."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env_id {env_id!r}; expected one of {ENV_IDS}")
    net, file_hash = _load(model)
    n_in = int(linear_relu_layers(net)[0][0].shape[1])
    if env_id == CA_ENV:
        from carrl.envs import OPPONENTS

        opponent = "mixed" if opponent is None else opponent
        if opponent not in OPPONENTS:
            raise ValueError(f"unknown opponent {opponent!r}; expected one of {tuple(OPPONENTS)}")
        n_obs = 11
    else:
        if opponent not in (None, "none"):
            raise ValueError(f"{env_id} has no opponent, got opponent={opponent!r}")
        opponent, n_obs = "none", 4
    if n_in != n_obs:
        raise ValueError(f"the network takes {n_in} inputs but {env_id} observations have {n_obs}")
    perturbed = _perturbed_indices(env_id, perturbed, n_obs)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    if int(episodes_per_seed) != episodes_per_seed or episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be a positive integer, got {episodes_per_seed}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    if p not in (1, 2, float("inf")):
        raise ValueError(f"p must be 1, 2 or inf, got {p!r}")
    if not (math.isfinite(time_ratio) and time_ratio > 0):
        raise ValueError(f"time_ratio must be a positive number, got {time_ratio}")
    config = {
        "format": SWEEP_FORMAT,
        "carrl_version": carrl.__version__,
        "env_id": env_id,
        "opponent": opponent,
        "eps_values": _floats("eps_values", eps_values),
        "perturbations": [list(pm) for pm in _perturbation_grid(perturbations)],
        "seeds": seeds,
        "episodes_per_seed": int(episodes_per_seed),
        "p": "inf" if p == float("inf") else float(p),
        "method": method,
        "time_ratio": float(time_ratio) if env_id == CA_ENV else None,
        "max_steps": CARTPOLE_MAX_STEPS if env_id == CARTPOLE_ENV else None,
        "pgd_steps": int(pgd_steps),
        "pgd_step_size": None if pgd_step_size is None else float(pgd_step_size),
        "perturbed": perturbed,
        "model_weights_sha256": _weights_hash(net),
        "model_file_sha256": file_hash,
    }
    return config, net


def _config_hash(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def cache_path(config: Mapping[str, Any], cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Where the rows of ``config`` are cached: ``<cache_dir>/<sha256 of the config>.parquet``."""
    root = Path(cache_dir) if cache_dir is not None else Path(
        os.environ.get("CARRL_SWEEP_CACHE", DEFAULT_CACHE))
    return root / f"{_config_hash(config)[:24]}.parquet"


def _atomic_write(df: pd.DataFrame, path: Path, config: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    for suffix, write in ((".json", None), (".parquet", df)):
        target = path.with_suffix(suffix)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=target.name, suffix=".tmp")
        os.close(fd)
        try:
            if write is None:
                Path(tmp).write_text(json.dumps(config, indent=1, sort_keys=True))
            else:
                write.to_parquet(tmp, index=False)
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


# ----------------------------------------------------------------------------------------------
# Batched environments with frozen ended episodes


class _CartPoleBatch:
    """N fixed CartPole episodes on gymnasium's vectorised CartPole, capped at 200 steps.

    Ended episodes stay frozen (their auto-reset is ignored). In ``info``: ``reached_goal`` =
    balanced for all 200 steps, ``collided`` = the pole fell or the cart left the track before,
    ``timed_out`` = False (the cap is the goal).
    """

    def __init__(self, init_states: np.ndarray) -> None:
        from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

        self.init = np.asarray(init_states, dtype=np.float64)
        self.n = len(self.init)
        self.env = CartPoleVectorEnv(num_envs=self.n, max_episode_steps=CARTPOLE_MAX_STEPS)
        self.active = np.ones(self.n, dtype=bool)
        self.fell = np.zeros(self.n, dtype=bool)
        self.balanced = np.zeros(self.n, dtype=bool)

    def reset(self) -> np.ndarray:
        self.env.reset(seed=0)
        self.env.state = self.init.T.copy()
        self.active[:] = True
        self.fell[:] = False
        self.balanced[:] = False
        return self.init.astype(np.float32)

    def step(self, actions: np.ndarray):
        was = self.active.copy()
        obs, reward, terminated, truncated, _ = self.env.step(np.asarray(actions, dtype=np.int64))
        reward = np.where(was, reward, 0.0)
        self.fell |= was & terminated
        self.balanced |= was & truncated & ~terminated
        self.active = was & ~(terminated | truncated)
        info = {"reached_goal": self.balanced.copy(), "collided": self.fell.copy(),
                "timed_out": np.zeros(self.n, dtype=bool)}
        return obs, reward, was & terminated, was & truncated, info


def _cartpole_init(seed: int, n: int) -> np.ndarray:
    """CartPole's reset distribution, ``U[-0.05, 0.05]^4``, drawn from ``default_rng(seed)``."""
    return np.random.default_rng(seed).uniform(-0.05, 0.05, size=(n, 4))


def _make_batch(env_id: str, seeds: Sequence[int], episodes: int, opponent: str,
                time_ratio: float | None, repeats: int) -> tuple[Any, list[str]]:
    """The batched env for ``repeats`` copies of (seed x episode) and each row's opponent."""
    if env_id == CARTPOLE_ENV:
        init = np.concatenate([_cartpole_init(s, episodes) for s in seeds])
        return _CartPoleBatch(np.tile(init, (repeats, 1))), ["none"] * (len(init) * repeats)
    from carrl.envs import BatchedCollisionAvoidance, test_cases
    from carrl.envs.opponents import opponents_for_cases

    cases = np.concatenate([test_cases(episodes, s, opponent) for s in seeds])
    opponents = opponents_for_cases(opponent, range(episodes)) * len(seeds) * repeats
    env = BatchedCollisionAvoidance(np.tile(cases, (repeats, 1, 1)), opponents,
                                    time_ratio=time_ratio)
    return env, opponents


# ----------------------------------------------------------------------------------------------
# The sweep


def _perturbed_indices(env_id: str, perturbed: Sequence[int] | None, n_obs: int) -> list[int]:
    """The observation indices that noise/attacks perturb and CARRL's ``eps`` covers."""
    if perturbed is None:
        if env_id == CARTPOLE_ENV:
            return list(range(n_obs))
        from carrl.envs import SENSED_POSITION

        return list(SENSED_POSITION)
    try:
        out = sorted({int(i) for i in perturbed})
    except (TypeError, ValueError) as err:
        raise ValueError(f"perturbed must be observation indices, got {perturbed!r}") from err
    if not out or out[0] < 0 or out[-1] >= n_obs:
        raise ValueError(f"perturbed must be a non-empty subset of 0..{n_obs - 1}, "
                         f"got {perturbed!r}")
    return out


def _run_block(net: torch.nn.Sequential, policy: CARRLPolicy, config: Mapping[str, Any],
               kind: str, magnitude: float, eps_block: Sequence[float], bar: Any) -> pd.DataFrame:
    """Run every episode of ``eps_block`` x seeds for one perturbation, in one batch."""
    env_id, seeds, E = config["env_id"], config["seeds"], config["episodes_per_seed"]
    mask = np.asarray(config["perturbed"])
    env, opponents = _make_batch(env_id, seeds, E, config["opponent"], config["time_ratio"],
                                 len(eps_block))
    n_rows = len(opponents)
    per_eps = len(seeds) * E
    n_obs = 11 if env_id == CA_ENV else 4
    eps_rows = np.zeros((n_rows, n_obs), dtype=np.float32)
    eps_rows[:, mask] = np.repeat(np.asarray(eps_block, dtype=np.float32), per_eps)[:, None]
    seed_pos = np.tile(np.repeat(np.arange(len(seeds)), E), len(eps_block))
    episode = np.tile(np.arange(E), len(seeds) * len(eps_block))
    if kind == "uniform":
        noises = [UniformNoise(magnitude, mask, seed=(s, 1)) for s in seeds]
        attack = None
    else:
        noises = None
        attack = make_perturbation(kind, magnitude, net=net, mask=mask,
                                   pgd_steps=config["pgd_steps"],
                                   pgd_step_size=config["pgd_step_size"])
    default_action = 5 if env_id == CA_ENV else 0
    reward = np.zeros(n_rows)
    steps = np.zeros(n_rows, dtype=np.int64)
    n_cert = np.zeros(n_rows, dtype=np.int64)
    obs = env.reset()
    active = np.ones(n_rows, dtype=bool)
    info: dict[str, np.ndarray] = {}
    while active.any():
        idx = np.flatnonzero(active)
        true = np.asarray(obs)[idx]
        if noises is not None:
            offsets = np.stack([nz.draw(E, n_obs) for nz in noises])  # every episode, every step
            observed = noises[0].apply(true, offsets[seed_pos[idx], episode[idx]])
        else:
            observed = attack.perturb(true)
        decision = policy.decide(observed, eps_rows[idx])
        actions = np.full(n_rows, default_action, dtype=np.int64)
        actions[idx] = decision.actions
        n_cert[idx] += decision.certified
        obs, r, _, _, info = env.step(actions)
        reward[idx] += np.asarray(r)[idx]
        steps[idx] += 1
        active = np.asarray(env.active, dtype=bool).copy()
        bar.update(int(len(idx) - active.sum()))
    return pd.DataFrame({
        "env": env_id,
        "opponent": opponents,
        "perturbation": kind,
        "magnitude": magnitude,
        "eps": np.repeat(np.asarray(eps_block, dtype=np.float64), per_eps),
        "seed": np.asarray(seeds)[seed_pos],
        "episode": episode,
        "reward": reward,
        "collided": np.asarray(info["collided"], dtype=bool),
        "reached_goal": np.asarray(info["reached_goal"], dtype=bool),
        "timed_out": np.asarray(info["timed_out"], dtype=bool),
        "steps": steps,
        "certified_rate": n_cert / np.maximum(steps, 1),
    })


def sweep(
    model: Any,
    env_id: str,
    eps_values: Sequence[float],
    perturbations: Any,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    episodes_per_seed: int = 100,
    *,
    opponent: str | None = None,
    p: float = float("inf"),
    method: str = "crown",
    time_ratio: float = 8.0,
    pgd_steps: int = 10,
    pgd_step_size: float | None = None,
    perturbed: Sequence[int] | None = None,
    cache: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    refresh: bool = False,
    progress: bool | None = None,
    max_batch: int = 20_000,
) -> pd.DataFrame:
    """Evaluate CARRL over a grid; one row per episode (columns ``COLUMNS``).

    ``model``: SB3 DQN / ``QNetwork`` / ``nn.Sequential``, a path to an SB3 ``.zip`` or a shipped
    model name (``carrl.train.load_model``). ``env_id``: ``"carrl/CollisionAvoidance-v0"``
    (perturbation and ``eps`` on ``perturbed``, default ``carrl.envs.SENSED_POSITION``: the other
    agent's position and the gap computed from it; ``opponent`` one of ``carrl.envs.OPPONENTS``,
    default ``"mixed"``: case ``i`` meets ``MIXED_CYCLE[i % len(MIXED_CYCLE)]``, and the row's
    ``opponent`` names the one it met) or ``"CartPole-v1"`` (200-step cap, all 4 dims; ``reward``
    is steps balanced, ``reached_goal`` = balanced to the cap, ``collided`` = fell).
    ``perturbations``: ``{"fgst": [0.1, 0.2], "uniform": [0.3]}`` or ``[(kind, magnitude), ...]``
    with kinds ``"none"`` (magnitude 0), ``"uniform"`` (sigma), ``"fgst"``, ``"pgd"`` (eps_adv;
    attacks on the nominal network). ``eps = 0`` rows are the nominal DQN. ``certified_rate`` is
    the fraction of the episode's decisions whose action was certified.

    Cached under ``cache_dir`` (default ``.cache/carrl/sweeps`` in the repository, or
    ``$CARRL_SWEEP_CACHE``) by a hash of ``sweep_config(...)`` (weights and model file hash
    included); ``refresh=True`` recomputes. ``progress=None`` shows a bar only on a terminal.
    """
    config, net = sweep_config(
        model, env_id, eps_values, perturbations, seeds, episodes_per_seed, opponent=opponent,
        p=p, method=method, time_ratio=time_ratio, pgd_steps=pgd_steps,
        pgd_step_size=pgd_step_size, perturbed=perturbed)
    path = cache_path(config, cache_dir)
    if cache and not refresh and path.is_file():
        return pd.read_parquet(path)
    policy = CARRLPolicy(net, 0.0, p=p, method=method)
    grid = [tuple(pm) for pm in config["perturbations"]]
    eps_all = config["eps_values"]
    per_eps = len(config["seeds"]) * config["episodes_per_seed"]
    chunk = max(1, int(max_batch) // per_eps)
    total = len(grid) * len(eps_all) * per_eps
    show = sys.stderr.isatty() if progress is None else bool(progress)
    frames = []
    with tqdm(total=total, disable=not show, unit="ep", desc="sweep") as bar:
        for kind, magnitude in grid:
            for start in range(0, len(eps_all), chunk):
                block = eps_all[start:start + chunk]
                frames.append(_run_block(net, policy, config, kind, magnitude, block, bar))
    df = pd.concat(frames, ignore_index=True)[list(COLUMNS)]
    if cache:
        _atomic_write(df, path, config)
    return df


# ----------------------------------------------------------------------------------------------
# Summaries


def _check_df(df: pd.DataFrame, needed: Iterable[str]) -> None:
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise ValueError(f"DataFrame lacks columns {missing}; expected a sweep's rows")
    if df.empty:
        raise ValueError("DataFrame is empty")


def summarize(
    df: pd.DataFrame,
    by: Sequence[str] = ("env", "perturbation", "magnitude", "eps"),
    metrics: Sequence[str] = METRICS,
    *,
    ci: float = 0.95,
    n_boot: int = 1000,
    seed: int = 0,
) -> pd.DataFrame:
    """Mean and percentile-bootstrap ``ci`` interval of each metric per grid point.

    One row per group of ``by`` (add ``"opponent"`` to split the mixed opponents), with ``n``
    and ``<metric>_mean``, ``<metric>_lo``, ``<metric>_hi``. Episodes are resampled with
    replacement within the group (``n_boot`` times, from ``default_rng(seed)``).
    """
    _check_df(df, [*by, *metrics])
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    rng = np.random.default_rng(seed)
    q = [(1 - ci) / 2 * 100, (1 + ci) / 2 * 100]
    rows = []
    for key, group in df.groupby(list(by), sort=True):
        vals = group[list(metrics)].to_numpy(dtype=np.float64)
        boot = vals[rng.integers(0, len(vals), size=(int(n_boot), len(vals)))].mean(axis=1)
        lo, hi = np.percentile(boot, q, axis=0)
        row = dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True))
        row["n"] = len(vals)
        for j, m in enumerate(metrics):
            row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = vals[:, j].mean(), lo[j], hi[j]
        rows.append(row)
    return pd.DataFrame(rows)


def best_eps(
    df: pd.DataFrame,
    metric: str = "reward",
    by: Sequence[str] = ("env", "perturbation", "magnitude"),
    *,
    ci: float = 0.95,
    n_boot: int = 200,
    seed: int = 0,
) -> pd.DataFrame:
    """The ``eps`` that maximises the mean ``metric`` per perturbation magnitude (paper Fig. 4).

    Columns: ``by``, ``best_eps``, ``best_<metric>`` and ``best_eps_lo``/``best_eps_hi``, a
    percentile-bootstrap interval of the argmax (episodes resampled within every grid point).
    Ties go to the smallest ``eps`` (the least conservative policy).
    """
    _check_df(df, [*by, "eps", metric])
    rng = np.random.default_rng(seed)
    q = [(1 - ci) / 2 * 100, (1 + ci) / 2 * 100]
    rows = []
    for key, group in df.groupby(list(by), sort=True):
        eps_sorted = np.sort(group["eps"].unique())
        samples = [group.loc[group["eps"] == e, metric].to_numpy(np.float64) for e in eps_sorted]
        means = np.array([s.mean() for s in samples])
        boot = np.stack([s[rng.integers(0, len(s), size=(n_boot, len(s)))].mean(axis=1)
                         for s in samples], axis=1)  # (n_boot, n_eps)
        lo, hi = np.percentile(eps_sorted[boot.argmax(axis=1)], q)
        row = dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True))
        row.update({"best_eps": eps_sorted[means.argmax()], f"best_{metric}": means.max(),
                    "best_eps_lo": lo, "best_eps_hi": hi})
        rows.append(row)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------------------
# Per-step trajectories for plots and recordings


@dataclass(frozen=True)
class Trajectories:
    """Per-step record of N collision-avoidance episodes run in lockstep (``rollout``).

    T is the number of steps until the last episode ended; step ``t`` of episode ``i`` is a real
    decision only where ``active[t, i]`` (ended episodes are frozen; their later entries repeat
    the final state with reward 0).

    - ``positions`` (T + 1, N, 2, 2): true positions of [RL agent, other agent], ``[0]`` = start.
    - ``true_obs``, ``observed_obs`` (T, N, 11): what the env computed / what the agent saw.
    - ``observed_other`` (T, N, 2): the other agent's *observed* position in the world frame.
    - ``q_values`` (T, N, A): nominal Q-values of the observed obs; ``q_lower``, ``q_upper``
      (T, N, A): the policy's certified bounds (equal to ``q_values`` for a plain DQN).
    - ``actions`` (T, N) int, ``certified`` (T, N) bool, ``rewards`` (T, N), ``active`` (T, N).
    - ``cases`` (N, 2, 6), ``opponents`` (N names); final ``reached_goal``, ``collided``,
      ``timed_out`` (N,) bool and ``steps`` (N,) int.
    """

    positions: np.ndarray
    true_obs: np.ndarray
    observed_obs: np.ndarray
    observed_other: np.ndarray
    q_values: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    actions: np.ndarray
    certified: np.ndarray
    rewards: np.ndarray
    active: np.ndarray
    cases: np.ndarray
    opponents: list[str]
    reached_goal: np.ndarray
    collided: np.ndarray
    timed_out: np.ndarray
    steps: np.ndarray

    def episodes(self, indices: Sequence[int] | None = None) -> list[Any]:
        """One ``carrl.envs.Trajectory`` per episode (all, or ``indices``), for the plots."""
        from carrl.envs import Trajectory

        n = len(self.cases)
        picked = range(n) if indices is None else [int(i) for i in indices]
        out = []
        for i in picked:
            if not 0 <= i < n:
                raise ValueError(f"episode index {i} out of range [0, {n})")
            t = int(self.steps[i])
            observed = np.full((t + 1, 2), np.nan)
            observed[:t] = self.observed_other[:t, i]
            outcome = ("goal" if self.reached_goal[i] else "collision" if self.collided[i]
                       else "timeout" if self.timed_out[i] else "running")
            out.append(Trajectory(positions=self.positions[: t + 1, i].copy(),
                                  radii=self.cases[i, :, 5].copy(),
                                  goals=self.cases[i, :, 2:4].copy(),
                                  opponent=self.opponents[i], outcome=outcome,
                                  observed=observed))
        return out


def rollout(
    policy: Any,
    cases: np.ndarray,
    opponents: str | Sequence[str],
    perturbation: Perturbation | None = None,
    seed: int = 0,
    *,
    time_ratio: float = 8.0,
) -> Trajectories:
    """Run N collision-avoidance episodes with full per-step records (see ``Trajectories``).

    ``policy``: a ``CARRLPolicy`` (its bounds and certified flags are recorded) or a plain SB3
    ``DQN`` (its ``predict`` acts; bounds = Q-values, certified = False: nothing is claimed).
    ``perturbation`` acts on the true observations each step (``None``: none); a noise is
    restarted from ``seed`` first, so the same call gives the same episodes.
    """
    from carrl.envs import BatchedCollisionAvoidance, observed_position

    cases = np.asarray(cases, dtype=np.float64)
    env = BatchedCollisionAvoidance(cases, opponents, time_ratio=time_ratio)
    n = len(cases)
    if perturbation is not None:
        perturbation.reset(seed)
    net = q_network(policy.net if isinstance(policy, CARRLPolicy) else policy)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in (
        "positions", "true_obs", "observed_obs", "observed_other", "q_values", "q_lower",
        "q_upper", "actions", "certified", "rewards", "active")}
    obs = np.asarray(env.reset())
    pos = cases[:, :, 0:2].copy()
    rec["positions"].append(pos)
    steps = np.zeros(n, dtype=np.int64)
    info: dict[str, np.ndarray] = {}
    active = np.ones(n, dtype=bool)
    while active.any():
        observed = obs.copy() if perturbation is None else perturbation(obs)
        with torch.no_grad():
            q = net(torch.as_tensor(observed, dtype=torch.float32)).numpy()
        if isinstance(policy, CARRLPolicy):
            d = policy.decide(observed)
            actions, certified = d.actions, d.certified
            lower, upper = d.lower.numpy(), d.upper.numpy()
        else:
            actions, _ = policy.predict(observed, deterministic=True)
            certified, lower, upper = np.zeros(n, dtype=bool), q, q
        actions = np.asarray(actions, dtype=np.int64).reshape(n)
        for key, val in (("true_obs", obs), ("observed_obs", observed), ("q_values", q),
                         ("q_lower", lower), ("q_upper", upper), ("actions", actions),
                         ("certified", certified), ("active", active.copy()),
                         ("observed_other", observed_position(env.state, observed))):
            rec[key].append(np.asarray(val))
        obs, reward, _, _, info = env.step(actions)
        obs = np.asarray(obs)
        pos = np.asarray(info["positions"], dtype=np.float64).copy()
        rec["positions"].append(pos)
        rec["rewards"].append(np.where(active, reward, 0.0))
        steps += active
        active = np.asarray(env.active, dtype=bool).copy()
    arrays = {k: np.stack(v) for k, v in rec.items()}
    return Trajectories(
        **arrays, cases=cases,
        opponents=[str(name) for name in env.opponent_names],
        reached_goal=np.asarray(info["reached_goal"], dtype=bool),
        collided=np.asarray(info["collided"], dtype=bool),
        timed_out=np.asarray(info["timed_out"], dtype=bool), steps=steps)
