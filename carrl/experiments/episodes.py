"""The one episode runner: a batch of episodes, a policy, a perturbation, optionally recorded.

Sweeps, rollouts for plots and recordings, checkpoint selection, greedy evaluation and the
benchmarks all run episodes through ``run_episodes``. One step of the loop is the paper's data
path (its Fig. 2): the environment's true observations go through the perturbation (what the
sensor reports), the policy decides on what it observes (CARRL: the lower bounds over the ball
around it), the environment moves on.

A batch env (``carrl.domains.collision_avoidance``: ``BatchedCollisionAvoidance``,
``CartPoleBatch``, ...) has ``n``, ``reset() -> obs (n, n_obs)``, ``step(actions) -> (obs, reward,
terminated, truncated, info)`` with ``info["collided" | "reached_goal" | "timed_out"]`` (cumulative
flags), an ``active`` mask, and keeps ended episodes frozen (reward 0). Rows are stepped together;
the policy sees only the rows still running.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from threadpoolctl import threadpool_limits

from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import Perturbation

__all__ = ["BatchEnv", "EpisodeRecord", "Episodes", "EpsController", "as_policy", "run_episodes"]


class BatchEnv(Protocol):
    """N episodes stepped together; ended episodes stay frozen (see the module docstring)."""

    n: int

    @property
    def active(self) -> np.ndarray: ...

    def reset(self) -> np.ndarray: ...

    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step the running episodes: ``(obs, reward, terminated, truncated, info)``, length N.

        :param actions: ``(N,)`` actions (those of ended episodes are ignored).
        """


@runtime_checkable
class EpsController(Protocol):
    """A robustness radius that changes during the episodes (``carrl.experiments.adaptive``).

    ``start(n)`` opens ``n`` episodes; ``errors(observed, rows, step)`` returns the sensor errors
    ``(len(rows), k)`` CARRL assumes for the running ``rows`` at ``step``, from what they observe
    now (and, for an estimator, before).
    """

    def start(self, n: int) -> None:
        """Open ``n`` episodes.

        :param n: the number of episodes (rows).
        """

    def errors(self, observed: np.ndarray, rows: np.ndarray, step: int) -> np.ndarray:
        """The sensor errors ``(len(rows), k)`` of the running rows at ``step``.

        :param observed: ``(len(rows), n_obs)`` what they observe now.
        :param rows: their episode indices.
        :param step: the step.
        """


@dataclass(frozen=True)
class EpisodeRecord:
    """Per-step arrays of a recorded run: ``(T, N, ...)``, T = steps until the last episode ended.

    Step ``t`` of episode ``i`` is a real decision only where ``active[t, i]``; later entries of
    an ended episode repeat its frozen state. ``certificate`` ``(T, N)``: each decision's
    solution certificate (``carrl.policy.Decision``, of the policy's kind). ``info`` holds the
    recorded env info arrays (e.g. ``positions`` (T + 1, N, 2, 2) for collision avoidance, the
    start included).
    """

    true_obs: np.ndarray
    observed_obs: np.ndarray
    q_values: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    actions: np.ndarray
    certified: np.ndarray
    rewards: np.ndarray
    active: np.ndarray
    certificate: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Episodes:
    """Per-episode results of ``run_episodes`` (arrays of length N)."""

    reward: np.ndarray
    steps: np.ndarray
    collided: np.ndarray
    reached_goal: np.ndarray
    timed_out: np.ndarray
    certified: np.ndarray  # number of certified decisions
    metrics: dict[str, np.ndarray]  # per-episode means of per-step info metrics
    record: EpisodeRecord | None = None
    near_ties: np.ndarray | None = None  # decisions another CPU's rounding could flip
    certificate_mean: np.ndarray | None = None  # mean of the decisions' solution certificates
    certificate_max: np.ndarray | None = None  # their maximum (carrl.policy)

    @property
    def certified_rate(self) -> np.ndarray:
        """Fraction of each episode's decisions whose action was certified."""
        return self.certified / np.maximum(self.steps, 1)


def as_policy(model: Any) -> CARRLPolicy:
    """A ``CARRLPolicy`` as is; anything else (SB3 DQN, QNetwork, Sequential) as the nominal DQN.

    The nominal DQN is CARRL with ``eps = 0``: the argmax of the Q-values, exactly.

    :param model: a ``CARRLPolicy``, or anything ``CARRLPolicy`` accepts as its network.
    """
    return model if isinstance(model, CARRLPolicy) else CARRLPolicy(model, 0.0)


def run_episodes(
    env: BatchEnv,
    policy: Any,
    perturbation: Perturbation | None = None,
    *,
    eps: Any = None,
    keys: np.ndarray | None = None,
    default_action: int = 0,
    metrics: Sequence[str] = (),
    record: bool = False,
    record_info: Sequence[str] = (),
) -> Episodes:
    """Run every episode of ``env`` to its end.

    :param env: the batch of episodes.
    :param policy: a ``CARRLPolicy`` (or a DQN, played nominally).
    :param perturbation: what the sensor gets wrong (None: nothing).
    :param eps: the policy's sensor error, shared or one row per episode ``(N, k)``
        (``Sensor.errors``; default its own), checked once for the run; or an ``EpsController``
        that sets it step by step (checked every step).
    :param keys: ``(N, 2)`` episode keys ``(seed, episode)`` for the noise streams (default
        ``(0, i)``).
    :param default_action: sent for ended rows (ignored by the env).
    :param metrics: per-step ``info`` arrays averaged over each episode's steps (e.g. highway's
        ``speed``).
    :param record: keep every step (``Episodes.record``).
    :param record_info: the ``info`` arrays recorded after each step (with ``record``).
    """
    with threadpool_limits(limits=1):
        return _run(env, as_policy(policy), perturbation, eps, keys, default_action, metrics,
                    record, record_info)


def _run(env: BatchEnv, policy: CARRLPolicy, perturbation: Perturbation | None, eps: Any,
         keys: np.ndarray | None, default_action: int, metrics: Sequence[str], record: bool,
         record_info: Sequence[str]) -> Episodes:
    """``run_episodes``'s loop, with BLAS held to one thread.

    The matrices here are small (a batch of observations times 64-unit layers): a second BLAS
    thread only adds synchronisation, and on a busy machine OpenBLAS's spinning threads made
    GA3C-CADRL's forward pass 300x slower (measured).
    """
    n = int(env.n)
    keys = np.stack([np.zeros(n, int), np.arange(n)], axis=1) if keys is None else keys
    controller = eps if isinstance(eps, EpsController) else None
    if controller is not None:
        controller.start(n)
        errors = policy.errors
    else:
        errors = policy.errors if eps is None else policy.sensor.errors(eps, n)  # checked once
    reward = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    n_cert = np.zeros(n, dtype=np.int64)
    ties = np.zeros(n, dtype=np.int64)
    cert_sum, cert_max = np.zeros(n), np.zeros(n)
    sums = {m: np.zeros(n) for m in metrics}
    rec: dict[str, list[np.ndarray]] = {}
    obs = np.asarray(env.reset())
    if perturbation is not None:
        perturbation.start(keys, int(getattr(env, "max_steps", 0)))
    info_rec: dict[str, list[np.ndarray]] = {k: [] for k in record_info}
    active = np.asarray(env.active, dtype=bool).copy()
    info: dict[str, Any] = {}
    t = 0
    while active.any():
        idx = np.flatnonzero(active)
        true = obs[idx]
        observed = true if perturbation is None else perturbation.perturb(true, idx, t)
        if controller is not None:
            step_errors = policy.sensor.errors(controller.errors(observed, idx, t), len(idx))
        else:
            step_errors = errors if len(errors) == 1 else errors[idx]
        decision = policy.decide_checked(observed, step_errors)
        actions = np.full(n, default_action, dtype=np.int64)
        actions[idx] = decision.actions
        n_cert[idx] += decision.certified
        ties[idx] += decision.near_tie
        cert_sum[idx] += decision.certificate
        cert_max[idx] = np.maximum(cert_max[idx], decision.certificate)
        if record:
            _record_step(rec, policy, n, idx, obs, observed, decision, active)
        obs, r, _, _, info = env.step(actions)
        obs = np.asarray(obs)
        r = np.asarray(r, dtype=np.float64)
        reward[idx] += r[idx]
        steps[idx] += 1
        for m in metrics:
            sums[m][idx] += np.asarray(info[m], dtype=np.float64)[idx]
        if record:
            rec.setdefault("rewards", []).append(np.where(active, r, 0.0))
            for k in record_info:
                info_rec[k].append(np.asarray(info[k]).copy())
        active = np.asarray(env.active, dtype=bool).copy()
        t += 1
    out_record = None
    if record:
        arrays = {k: np.stack(v) for k, v in rec.items()}
        out_record = EpisodeRecord(**arrays, info={k: np.stack(v) for k, v in info_rec.items()})
    if t == 0:
        raise ValueError("no episode was running after reset(): nothing to run")
    return Episodes(
        reward=reward,
        steps=steps,
        collided=np.asarray(info["collided"], dtype=bool).copy(),
        reached_goal=np.asarray(info["reached_goal"], dtype=bool).copy(),
        timed_out=np.asarray(info["timed_out"], dtype=bool).copy(),
        certified=n_cert,
        metrics={m: sums[m] / np.maximum(steps, 1) for m in metrics},
        record=out_record,
        near_ties=ties,
        certificate_mean=cert_sum / np.maximum(steps, 1),
        certificate_max=cert_max,
    )


def _record_step(rec: dict[str, list[np.ndarray]], policy: CARRLPolicy, n: int,
                 idx: np.ndarray, obs: np.ndarray, observed: np.ndarray, decision: Any,
                 active: np.ndarray) -> None:
    """Append one step's full record; ended rows repeat their last entry (or zeros)."""
    q = policy.q_values(observed)
    full_observed = obs.copy()
    full_observed[idx] = observed
    step = {
        "true_obs": obs.copy(),
        "observed_obs": full_observed,
        "q_values": q,
        "q_lower": decision.lower,
        "q_upper": decision.upper,
        "actions": decision.actions,
        "certified": decision.certified,
        "certificate": decision.certificate,
    }
    for key, value in step.items():
        value = np.asarray(value)
        if key in ("true_obs", "observed_obs"):
            rec.setdefault(key, []).append(value)
            continue
        previous = rec.get(key)
        full = (np.zeros((n, *value.shape[1:]), dtype=value.dtype) if not previous
                else previous[-1].copy())
        full[idx] = value
        rec.setdefault(key, []).append(full)
    rec.setdefault("active", []).append(active.copy())
