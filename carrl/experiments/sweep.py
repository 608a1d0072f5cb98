"""Evaluation sweeps: robustness ``eps`` x perturbation x seed x episode (paper Fig. 3, 4).

A sweep is described by a ``SweepConfig`` (a frozen dataclass: the model, the domain, the grid,
the bound method, the domain's options) and run by ``sweep(config)``, which returns a tidy
DataFrame, one row per episode. The grid is cut into blocks, one per (perturbation, seed), each
holding every ``eps`` and every episode of that seed; a block is one batch through
``carrl.experiments.episodes.run_episodes``. Blocks are independent and run in-process or on joblib
workers (``n_jobs``; any joblib backend, e.g. Dask on a cluster), with identical results either
way: every random draw is keyed by the episode, not by the worker.

Common random numbers (the paper's "same 5 random seeds"): episode ``e`` of seed ``s`` always
plays the same case (collision avoidance: the paper's seed file ``s``, case ``e``) and, under
uniform noise, the same noise stream for every ``eps`` and every ``sigma``.

Results are cached in the per-user cache folder (``carrl.io.cache_dir``), keyed by a digest of
the full configuration, the network's weights, the model file, the package's source code and the
data files the domain uses (``carrl.experiments.cache``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import joblib
import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from carrl.certify.ball import check_p
from carrl.certify.network import linear_relu_layers, q_network
from carrl.certify.rounding import EXACT, Tolerance, sum_tolerance
from carrl.certify.techniques import check_method
from carrl.domains import Domain, get_domain
from carrl.experiments.cache import cache_key, cache_path, read_cache, write_cache
from carrl.experiments.episodes import run_episodes
from carrl.io import (
    batch_rows,
    ensure_writable,
)
from carrl.models import SHIPPED, load_model
from carrl.policy import CERTIFICATES, CARRLPolicy, TransformedDQN
from carrl.threats.perturbations import PERTURBATIONS, make_perturbation

__all__ = [
    "COLUMNS",
    "SweepConfig",
    "row_tolerances",
    "sweep",
]

COLUMNS = (
    "domain", "opponent", "blocked", "perturbation", "magnitude", "eps", "seed", "episode",
    "reward", "collided", "reached_goal", "timed_out", "steps", "certified_rate", "near_ties",
    "certificate_mean", "certificate_max",
)
"""The columns of every sweep's rows (a domain may add its own metrics after them).

``near_ties`` counts the episode's decisions whose two best lower bounds (or Q-values) lie within
four rounding margins of each other: the decisions another machine could take the other way
(``carrl.policy.Decision``). Comparisons with shipped rows use it (``carrl.experiments.compare``).
``certificate_mean`` and ``certificate_max`` summarise the decisions' solution certificates,
certified bounds on the value each choice gives up (ours), of the config's ``certificate`` kind:
``"independent"`` (``carrl.policy.solution_certificate``, free) or ``"joint"``
(``carrl.policy.joint_certificate``, tighter, at one more back-substitution per decision)."""
SWEEP_FORMAT = 4  # bump when the meaning of cached rows changes


# ----------------------------------------------------------------------------------------------
# The configuration


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {value}")
    return value


def _sequence(name: str, value: Any, example: str) -> tuple:
    """``value`` as a tuple; a lone number or a string is refused (``eps=0.1`` means ``(0.1,)``,
    but saying so is clearer than guessing)."""
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a sequence of {example}; got {value!r}")
    return tuple(value)


def _distinct(name: str, values: Sequence[Any]) -> tuple:
    out = tuple(values)
    if not out:
        raise ValueError(f"{name} is empty: the grid needs at least one value")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has repeated values: {list(out)}")
    return out


def _perturbation_pairs(perturbations: Any) -> tuple[tuple[str, float], ...]:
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
    out = []
    for pair in pairs:
        if len(pair) != 2:
            raise ValueError(f"a perturbation is a (kind, magnitude) pair, got {pair!r}")
        kind, mag = pair
        if kind not in PERTURBATIONS:
            raise ValueError(f"unknown perturbation {kind!r}; expected one of {PERTURBATIONS}")
        mag = _number(f"magnitude of {kind!r}", mag)
        if kind == "none" and mag != 0:
            raise ValueError(f"perturbation 'none' takes magnitude 0, got {mag}")
        out.append((str(kind), mag))
    return _distinct("perturbations", out)


@dataclass(frozen=True)
class SweepConfig:
    """Everything that defines a sweep's numbers (its cache key adds code and data digests).

    - ``model``: a shipped model name (``carrl.models.SHIPPED``), a path to an SB3 ``.zip``, or a
      network object (SB3 ``DQN``, ``QNetwork``, ``nn.Sequential``).
    - ``domain``: ``"collision-avoidance"``, ``"cartpole"`` (or a registered one).
    - ``eps``: CARRL's radii, in the sensor's units (``eps = 0`` is the nominal DQN);
      ``eps_scale``: one multiplier per sensor error component, for a per-dimension (vector)
      ``eps = eps * eps_scale`` (the paper's contribution ii).
    - ``perturbations``: ``{"uniform": [sigma...], "fgst": [eps_adv...], "pgd": [...],
      "none": [0]}`` or ``[(kind, magnitude), ...]``, in the sensor's units;
      ``magnitude_scale``: one multiplier per sensor error component, for errors of different
      size per component (``sigma * magnitude_scale``; e.g. a sensor more precise across the
      road than along it), the counterpart of ``eps_scale``.
    - ``seeds`` x ``episodes``: episode keys ``(s, e)``; the paper's protocol is 5 x 100.
    - ``sensor``: the domain's sensor model by name (default: its perturbation model).
    - ``method``: ``"fast-lin"`` (the paper's), ``"crown"`` or ``"ibp"``; ``p``: the ball's norm.
    - ``defense``: ``"carrl"`` (CARRL at each ``eps``), or one of the domain's ``baselines``
      (``carrl.policy.TransformedDQN`` on its observation transform at each ``eps``; e.g.
      collision avoidance's ``"inflated-radius"``).
    - ``env``: the domain's options (collision avoidance: ``cases`` "paper"/"generated",
      ``opponent``, ``time_ratio``, ``orca_time_horizon``); missing ones take the defaults.
    - ``pgd_steps``, ``pgd_step_size``: PGD's iterations and step (default ``2.5 eps / steps``).
    - ``certificate``: the solution certificate the rows summarise, ``"independent"`` (default)
      or ``"joint"`` (``carrl.policy.CERTIFICATES``); it changes no action.

    Lists are stored as tuples; invalid values raise ``ValueError``/``TypeError`` here.
    """

    model: Any
    domain: str = "collision-avoidance"
    eps: Sequence[float] = (0.0,)
    perturbations: Any = (("none", 0.0),)
    seeds: Sequence[int] = (0, 1, 2, 3, 4)
    episodes: int = 100
    sensor: str | None = None
    method: str = "fast-lin"
    p: float = math.inf
    eps_scale: Sequence[float] | None = None
    env: Mapping[str, Any] | tuple = ()
    pgd_steps: int = 10
    pgd_step_size: float | None = None
    magnitude_scale: Sequence[float] | None = None
    defense: str = "carrl"
    certificate: str = "independent"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        domain = get_domain(self.domain)
        set_(self, "domain", domain.name)
        eps = _sequence("eps", self.eps, "radii, e.g. (0.1,) or [0, 0.1]")
        set_(self, "eps", _distinct("eps", [_number("eps", e) for e in eps]))
        set_(self, "perturbations", _perturbation_pairs(self.perturbations))
        seeds = list(_sequence("seeds", self.seeds, "seeds, e.g. (0,) or range(5)"))
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
                raise ValueError(f"seeds must be non-negative integers, got {s!r}")
        set_(self, "seeds", _distinct("seeds", [int(s) for s in seeds]))
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or \
                self.episodes < 1:
            raise ValueError(f"episodes must be a positive integer, got {self.episodes!r}")
        sensor = domain.sensor(self.sensor)
        set_(self, "sensor", sensor.name)
        check_method(self.method)
        if self.defense != "carrl" and self.defense not in domain.baselines:
            raise ValueError(f"defense must be 'carrl' or one of domain {domain.name!r}'s "
                             f"baselines {sorted(domain.baselines)}, got {self.defense!r}")
        if self.certificate not in CERTIFICATES:
            raise ValueError(f"certificate must be one of {CERTIFICATES}, got "
                             f"{self.certificate!r}")
        set_(self, "p", check_p(self.p))
        for name in ("eps_scale", "magnitude_scale"):
            if getattr(self, name) is not None:
                values = _sequence(name, getattr(self, name), "multipliers, one per component")
                scale = tuple(_number(name, v) for v in values)
                if len(scale) != sensor.k:
                    raise ValueError(f"{name} needs {sensor.k} values (one per error component "
                                     f"of sensor {sensor.name!r}), got {len(scale)}")
                set_(self, name, scale)
        set_(self, "env", tuple(sorted(domain.check_options(dict(self.env)).items())))
        if domain.check_keys is not None:  # every block's episodes, before the first runs
            domain.check_keys(self.seeds, self.episodes, dict(self.env))
        if isinstance(self.pgd_steps, bool) or not isinstance(self.pgd_steps, int) or \
                self.pgd_steps < 1:
            raise ValueError(f"pgd_steps must be a positive integer, got {self.pgd_steps!r}")
        if self.pgd_step_size is not None:
            set_(self, "pgd_step_size", _number("pgd_step_size", self.pgd_step_size))
        if isinstance(self.model, str | os.PathLike) and not (
                isinstance(self.model, str) and self.model in SHIPPED) \
                and not Path(self.model).is_file():
            raise FileNotFoundError(f"model {self.model!r} is neither a shipped model "
                                    f"({sorted(SHIPPED)}) nor a file")

    @property
    def options(self) -> dict[str, Any]:
        """The domain's options, defaults filled in."""
        return dict(self.env)

    def replace(self, **changes: Any) -> SweepConfig:
        """A copy with ``changes`` applied (validated again).

        :param changes: fields and their new values.
        """
        return dataclasses.replace(self, **changes)

    @property
    def n_episodes(self) -> int:
        """Rows of the sweep: perturbations x eps x seeds x episodes."""
        return len(self.perturbations) * len(self.eps) * len(self.seeds) * self.episodes


def _load_net(model: Any) -> torch.nn.Sequential:
    if isinstance(model, str | os.PathLike):
        return q_network(load_model(model))
    return q_network(model)












def row_tolerances(domain: str, max_steps: int) -> dict[str, Tolerance]:
    """How far a recomputed sweep row's floats may be from the shipped ones
    (``carrl.experiments.compare``).

    Outcomes, steps and counts are discrete; ``certified_rate`` is a count over a count, one
    correctly rounded division, hence exact. ``reward`` and the domain's metrics are float64
    sums over at most ``max_steps`` steps of values that each carry ``roundings_per_step``
    roundings (``Domain``): ``sum_tolerance(max_steps * (roundings_per_step + 1))``, relative
    (rewards and metrics of one episode do not change sign).

    :param domain: the rows' domain name.
    :param max_steps: the longest episode of the rows.
    """
    d = get_domain(domain)
    n = max(int(max_steps), 1) * (d.roundings_per_step + 1)
    out = {"certified_rate": EXACT,
           "reward": sum_tolerance(n, what=f"{d.name} reward, {max_steps} steps")}
    # certificates: float64 bounds (margin ~1e-12 of the Q scale) and their mean over the steps
    out["certificate_mean"] = out["certificate_max"] = Tolerance(
        atol=1e-9, rtol=sum_tolerance(max(int(max_steps), 1)).rtol, derivation=(
            "float64 bounds within their rounding margin (< 1e-9 on the shipped networks) and a "
            "mean over the steps"))
    for metric in d.metrics:
        out[metric] = sum_tolerance(n, what=f"{d.name} {metric}, mean of {max_steps} steps")
    return out


# ----------------------------------------------------------------------------------------------
# The sweep


def _run_block(config: SweepConfig, kind: str, magnitude: float, seed: int) -> pd.DataFrame:
    """Every ``eps`` x episode of one (perturbation, seed), as one batch of episodes.

    ``config.model`` is the loaded network here (what a joblib worker receives). With
    ``$CARRL_BATCH_ROWS`` (``carrl.io.batch_rows``) the rows run in batches of at most that
    many episodes; every draw is keyed by the episode, so only rounding can change.
    """
    torch.set_num_threads(1)
    net = q_network(config.model)
    domain: Domain = get_domain(config.domain)
    sensor = domain.sensor(config.sensor)
    n_eps, n_ep = len(config.eps), config.episodes
    episodes = np.tile(np.arange(n_ep), n_eps)
    seeds = np.full(len(episodes), seed)
    eps = np.repeat(np.asarray(config.eps, dtype=np.float64), n_ep)
    scale = np.ones(sensor.k) if config.eps_scale is None else np.asarray(config.eps_scale)
    if config.defense == "carrl":
        policy = CARRLPolicy(net, 0.0, sensor=sensor, p=config.p, method=config.method,
                             certificate=config.certificate)
    else:
        policy = TransformedDQN(net, domain.baselines[config.defense], 0.0, sensor=sensor,
                                p=config.p, method=config.method, name=config.defense)
    size = magnitude if config.magnitude_scale is None else \
        magnitude * np.asarray(config.magnitude_scale)  # per error component
    perturbation = make_perturbation(kind, size, sensor, net=net, seed=0,
                                     pgd_steps=config.pgd_steps,
                                     pgd_step_size=config.pgd_step_size)
    rows = batch_rows() or len(episodes)
    parts = []
    for start in range(0, len(episodes), rows):
        part = slice(start, start + rows)
        env, columns = domain.make_batch(seeds[part], episodes[part], config.options)
        result = run_episodes(env, policy, perturbation,
                              eps=eps[part, None] * scale[None, :],
                              keys=np.stack([seeds[part], episodes[part]], axis=1),
                              default_action=domain.default_action, metrics=domain.metrics)
        frame = pd.DataFrame({
            "domain": domain.name,
            "opponent": columns["opponent"],
            "blocked": np.asarray(columns["blocked"], dtype=bool),
            "perturbation": kind,
            "magnitude": magnitude,
            "eps": eps[part],
            "seed": seeds[part],
            "episode": episodes[part],
            "reward": result.reward,
            "collided": result.collided,
            "reached_goal": result.reached_goal,
            "timed_out": result.timed_out,
            "steps": result.steps,
            "certified_rate": result.certified_rate,
            "near_ties": result.near_ties,
            "certificate_mean": result.certificate_mean,
            "certificate_max": result.certificate_max,
        })
        for name, values in result.metrics.items():
            frame[name] = values
        parts.append(frame)
    return pd.concat(parts, ignore_index=True)


def sweep(
    config: SweepConfig,
    *,
    cache: bool = True,
    refresh: bool = False,
    cache_folder: str | os.PathLike[str] | None = None,
    progress: bool | None = None,
    n_jobs: int = 1,
    backend: str | None = None,
) -> pd.DataFrame:
    """Run (or read from the cache) every episode of ``config``; one row per episode.

    Columns ``COLUMNS`` (+ the domain's metrics), sorted by perturbation (in the config's
    order), eps, seed, episode. ``opponent`` is the other agent's policy that episode met and
    ``blocked`` whether a static other agent stood on the RL agent's goal. ``certified_rate`` is
    the fraction of the episode's decisions whose action was certified.

    Results are identical for any ``n_jobs``.

    :param config: the sweep.
    :param cache: read and write the per-user cache (its folder is checked for writability
        before any work).
    :param refresh: recompute and overwrite a cached result.
    :param cache_folder: the cache folder (default ``cache_dir("sweeps")``).
    :param progress: show a progress bar (None: only on a terminal).
    :param n_jobs: joblib workers for the blocks.
    :param backend: the joblib backend, e.g. ``"loky"`` processes, or ``"dask"`` inside
        ``joblib.parallel_config`` (None: joblib's default).
    """
    if not isinstance(config, SweepConfig):
        raise TypeError(f"sweep takes a SweepConfig, got {type(config).__name__}")
    net = _load_net(config.model)
    domain = get_domain(config.domain)
    n_in = int(linear_relu_layers(net)[0][0].shape[1])
    if n_in != domain.n_obs:
        raise ValueError(f"the network takes {n_in} inputs but {domain.name} observations have "
                         f"{domain.n_obs}")
    key = cache_key(config, net)
    path = cache_path(key, cache_folder)
    if cache and not refresh:
        cached = read_cache(path, key)
        if cached is not None:
            return cached
    if cache:
        ensure_writable(path.parent)
    blocks = [(kind, magnitude, seed) for kind, magnitude in config.perturbations
              for seed in config.seeds]
    show = sys.stderr.isatty() if progress is None else bool(progress)
    grid = dataclasses.replace(config, model=net)  # workers get the network, not a file name
    jobs = (joblib.delayed(_run_block)(grid, *block) for block in blocks)
    parallel = joblib.Parallel(n_jobs=n_jobs, backend=backend, return_as="generator")
    frames = []
    with tqdm(total=len(blocks), disable=not show, unit="block", desc="sweep") as bar:
        for frame in parallel(jobs):
            frames.append(frame)
            bar.update(1)
    order = {pair: i for i, pair in enumerate(config.perturbations)}
    df = pd.concat(frames, ignore_index=True)
    df["_order"] = [order[(k, m)] for k, m in zip(df.perturbation, df.magnitude, strict=True)]
    df = df.sort_values(["_order", "eps", "seed", "episode"], kind="stable")
    df = df.drop(columns="_order").reset_index(drop=True)
    if cache:
        write_cache(path, key, df)
    return df


# ----------------------------------------------------------------------------------------------
# Summaries






