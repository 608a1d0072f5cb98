"""What each evaluation domain contributes, so that sweeps and runners name no environment.

A ``Domain`` describes one task: its gymnasium id, observation layout, actions, the sensor models
its perturbations act through (the first is the default), the environment options a sweep may
set (with defaults and checks), the factory that builds a batch of episodes from episode keys
``(seed, episode)``, and the data files its episodes depend on (part of every cache key).
``get_domain(name)`` returns a registered domain; ``register_domain`` adds one.

Built in (``BUILT_IN``): ``"collision-avoidance"`` (the paper's pedestrian domain: the paper's
own test cases by default, the other agent's policy cycling with the case index),
``"cartpole"``, ``"highway"`` and ``"minatar-breakout"`` (ours; the optional extra
``carrl[minatar]``). Each lives in its package ``carrl.domains.<name>``,
which registers its ``Domain`` when imported; ``get_domain`` imports it on first use, so that
importing the sweeps imports no simulator it does not run (highway-env and pygame take most of a
second). Nothing above this package names an environment.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carrl import ENV_IDS
from carrl.threats.sensor import Sensor

__all__ = ["BUILT_IN", "DOMAINS", "Domain", "domain_names", "get_domain", "register_domain",
           "with_defaults"]

BatchFactory = Callable[[np.ndarray, np.ndarray, Mapping[str, Any]], tuple[Any, dict[str, Any]]]


@dataclass(frozen=True, eq=False)
class Domain:
    """One evaluation domain (see the module docstring).

    ``make_batch(seeds, episodes, options)`` returns the batch env for those episode keys (one
    row each, in order) and per-row columns for the results (``opponent``, ``blocked``).
    ``check_options(options)`` returns the full, validated options (defaults filled in).
    """

    name: str
    env_id: str
    obs_names: tuple[str, ...]
    n_actions: int
    sensors: Mapping[str, Sensor]
    make_batch: BatchFactory
    check_options: Callable[[Mapping[str, Any]], dict[str, Any]]
    data_files: tuple[Path, ...] = ()
    metrics: tuple[str, ...] = ()
    default_action: int = 0
    notes: str = field(default="", repr=False)
    check_keys: Callable[[tuple[int, ...], int, Mapping[str, Any]], None] | None = None
    """``check_keys(seeds, episodes_per_seed, options)`` raises ``ValueError`` for episode keys
    the domain cannot play (e.g. a seed without a paper case file), before any episode runs."""
    make_train_env: Callable[[Mapping[str, Any], int, int, bool], Any] | None = None
    """``make_train_env(env_kwargs, n_envs, seed, single_env)``: the SB3 ``VecEnv`` a DQN of this
    domain trains on (``single_env``: one gymnasium env instead of a batched one, for the
    training benchmark)."""
    selection_batch: Callable[[int, int, Mapping[str, Any]], Any] | None = None
    """``selection_batch(seed, episodes, env_kwargs)``: the held-out batch of episodes a training
    checkpoint is scored on (seed ``carrl.experiments.seeds.SELECTION_SEED``, never an
    evaluation seed)."""
    selection_score: Callable[[Any], float] | None = None
    """``selection_score(result)``: a checkpoint's score from its ``Episodes`` on that batch."""
    baselines: Mapping[str, Callable[[np.ndarray, np.ndarray, float], np.ndarray]] = field(
        default_factory=dict)
    """Defences other than CARRL by name: each an observation transform
    (``carrl.policy.ObservationTransform``) that the nominal DQN acts on; a sweep runs one
    with ``SweepConfig(defense=name)``."""
    make_dqn: Callable[[Any, Mapping[str, Any], int, int], Any] | None = None
    """``make_dqn(venv, dqn_kwargs, seed, total_steps)``: the untrained SB3 ``DQN`` of a domain
    whose network is not ``MlpPolicy``'s (MinAtar's conv net, optimizer and epsilon schedule);
    None: ``DQN("MlpPolicy", ...)`` with the config's ``net_arch``."""
    roundings_per_step: int = 1
    """float64 roundings per step behind the reward and metrics of an episode
    (``carrl.certify.rounding``): 1 where a step's reward is an exact number (the sparse
    rewards), more for a simulator that computes its rewards from a continuously evolving state."""

    @property
    def n_obs(self) -> int:
        return len(self.obs_names)

    @property
    def default_sensor(self) -> str:
        return next(iter(self.sensors))

    def sensor(self, name: str | None = None) -> Sensor:
        """The sensor model ``name`` (default: the domain's own perturbation model).

        :param name: a key of ``sensors`` (None: the first, ``default_sensor``).
        """
        name = self.default_sensor if name is None else name
        if name not in self.sensors:
            raise ValueError(f"domain {self.name!r} has no sensor {name!r}; "
                             f"known: {list(self.sensors)}")
        return self.sensors[name]


DOMAINS: dict[str, Domain] = {}
BUILT_IN: dict[str, tuple[str, str]] = {
    "collision-avoidance": (ENV_IDS["collision-avoidance"], "carrl.domains.collision_avoidance"),
    "cartpole": ("CartPole-v1", "carrl.domains.cartpole"),
    "highway": (ENV_IDS["highway"], "carrl.domains.highway"),
    # needs the optional extra carrl[minatar] (MinAtar is GPL-3.0): ImportError saying so
    "minatar-breakout": (ENV_IDS["minatar-breakout"], "carrl.domains.minatar"),
}
"""The built-in domains, registered by their package on first use: name -> (env id, package)."""


def register_domain(domain: Domain) -> None:
    """Make ``domain`` available to sweeps under ``domain.name`` (and its env id).

    :param domain: the domain; one registered under the same name is replaced.
    """
    if not isinstance(domain, Domain):
        raise TypeError(f"expected a Domain, got {type(domain).__name__}")
    DOMAINS[domain.name] = domain


def domain_names() -> list[str]:
    """Every domain ``get_domain`` knows, registered or built in (not yet imported), sorted."""
    return sorted(set(DOMAINS) | set(BUILT_IN))


def get_domain(name: str) -> Domain:
    """The registered domain called ``name`` (or with gymnasium id ``name``).

    A built-in domain's package is imported (and registers it) the first time it is asked for.

    :param name: the domain's name or gymnasium id.
    """
    if isinstance(name, str):
        for key, (env_id, module) in BUILT_IN.items():
            if name in (key, env_id) and key not in DOMAINS:
                importlib.import_module(module)
        if name in DOMAINS:
            return DOMAINS[name]
        for domain in DOMAINS.values():
            if domain.env_id == name:
                return domain
    raise ValueError(f"unknown domain {name!r}; known: {domain_names()}")


def with_defaults(name: str, given: Mapping[str, Any],
                  defaults: Mapping[str, Any]) -> dict[str, Any]:
    """``given`` options over ``defaults``; ``ValueError`` naming options the domain lacks.

    :param name: the domain's name, for the message.
    :param given: the options a sweep sets.
    :param defaults: every option the domain has, with its default.
    """
    unknown = set(given) - set(defaults)
    if unknown:
        raise ValueError(f"domain {name!r} has no options {sorted(unknown)}; "
                         f"known: {sorted(defaults)}")
    return {**defaults, **given}
