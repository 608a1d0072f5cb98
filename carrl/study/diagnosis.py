"""Why CARRL helps one CartPole network and hurts another: input sensitivity and action gap.

CARRL picks the action with the best worst-case Q over an eps-ball. When one action's Q is
much more input-sensitive than the other's, its lower bound falls faster with eps, and where
the two Q-values are close (small action gap) the max-min rule then acts as a near-constant
push towards the less sensitive action. Two numbers per network measure that:

- ``sensitivity``: per action a, the mean L1 norm of ``dQ_a / ds`` over nominal states, and
  ``asymmetry`` = the larger over the smaller (1 = symmetric);
- ``action_gap``: the median of ``|Q_0(s) - Q_1(s)|`` over the same states.

Two state sets, both on the validation seeds (the sweep's initial states, ``default_rng(seed)``),
never the evaluation seeds: ``nominal_states``, what the greedy network visits in clean episodes,
and ``noisy_states``, what it *observes* in episodes under uniform noise, where CARRL decides.
The noisy observations lie farther out, where a 2 x 4 ReLU network's gradients are larger, so
the two sets give different magnitudes (several times larger on noisy observations).
``carrl_switches`` measures the push itself: how often CARRL's action at ``eps`` differs from the
greedy one on a state set, and how often such a switch goes to the less sensitive action.

The gradients and Q-values are those of the float32 network as SB3 trained and runs it; the
greedy play that visits the states decides in float64, as every evaluation does
(``carrl.policy``). ``diagnosis_tolerances`` says how far another machine's recomputation of
the float32 numbers can be from these (``carrl.certify.rounding``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from carrl.certify.network import prepare, q_network
from carrl.certify.rounding import EXACT, Tolerance, gamma
from carrl.domains.cartpole.env import (
    CARTPOLE_NOISE_SIGMA,
    CARTPOLE_SENSOR,
    CartPoleBatch,
    initial_states,
)
from carrl.experiments.episodes import run_episodes
from carrl.experiments.seeds import VALIDATION_SEEDS, check_seeds
from carrl.io import batch_rows
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise

__all__ = ["carrl_switches", "diagnose", "diagnosis_tolerances", "greedy_states",
           "input_gradients", "noisy_states", "nominal_states"]


def nominal_states(
    net: Any, seeds: Sequence[int] = VALIDATION_SEEDS, episodes_per_seed: int = 20
) -> np.ndarray:
    """Observations visited by the greedy network in clean CartPole episodes, ``(n, 4)``.

    Episode ``j`` of seed ``s`` starts from row ``j`` of ``default_rng(s).uniform(-0.05, 0.05,
    (episodes_per_seed, 4))``, as in ``carrl.experiments.sweep.sweep``; episodes end at 200 steps.
    All episodes step at once (``CartPoleBatch``); the states come episode by episode.
    ``greedy_states`` also counts the near-tie decisions.

    :param net: the CartPole network (anything ``q_network`` accepts).
    :param seeds: the seeds.
    :param episodes_per_seed: episodes per seed, >= 1.
    """
    return greedy_states(net, seeds, episodes_per_seed)[0]


def greedy_states(
    net: Any, seeds: Sequence[int] = VALIDATION_SEEDS, episodes_per_seed: int = 20
) -> tuple[np.ndarray, int]:
    """``nominal_states`` and the number of its greedy decisions that were near ties.

    The greedy network decides in float64, as every evaluation does (``carrl.policy``): a
    balancing CartPole network dithers on its decision boundary, and in float32 about one
    decision in 10,000 (in 13 of the study's 24 networks over their 20,000 nominal decisions)
    goes the other way when the products sum in another order. A near tie (``Decision``) is
    one that float64 rounding could flip: expected never.

    :param net: the CartPole network (anything ``q_network`` accepts).
    :param seeds: the seeds, not empty.
    :param episodes_per_seed: episodes per seed, >= 1.
    """
    if not isinstance(episodes_per_seed, int | np.integer) or episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be a positive int, got {episodes_per_seed!r}")
    if len(seeds) == 0:
        raise ValueError("seeds must not be empty")
    episodes = np.arange(int(episodes_per_seed))
    env = CartPoleBatch(np.concatenate([initial_states(int(s), episodes) for s in seeds]))
    result = run_episodes(env, CARRLPolicy(net, 0.0), record=True)
    record = result.record
    # episode by episode, each in its step order: (T, N, 4) -> (N, T, 4), active steps only
    states = record.true_obs.transpose(1, 0, 2)[record.active.T]
    return np.asarray(states, dtype=np.float32), int(result.near_ties.sum())


def noisy_states(
    net: Any, sigma: float = CARTPOLE_NOISE_SIGMA, seeds: Sequence[int] = VALIDATION_SEEDS,
    episodes_per_seed: int = 20,
) -> np.ndarray:
    """Observations ``(n, 4)`` the greedy network acts on under uniform noise ``sigma``.

    The sweep's episodes of the validation seeds (initial states and noise streams keyed by
    ``(seed, episode)``), played by the nominal DQN; every decision's observed (noisy) input.

    :param net: the CartPole network (anything ``q_network`` accepts).
    :param sigma: the noise's half-width, > 0.
    :param seeds: the seeds, none of the evaluation seeds 0-4.
    :param episodes_per_seed: episodes per seed, >= 1.
    """
    if not isinstance(episodes_per_seed, int | np.integer) or episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be a positive int, got {episodes_per_seed!r}")
    if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not sigma > 0:
        raise ValueError(f"sigma must be a positive number, got {sigma!r}")
    seeds = check_seeds(seeds)
    episodes = np.arange(int(episodes_per_seed))
    keys = np.array([(s, e) for s in seeds for e in episodes])
    env = CartPoleBatch(np.concatenate([initial_states(s, episodes) for s in seeds]))
    result = run_episodes(env, CARRLPolicy(net, 0.0), UniformNoise(sigma, CARTPOLE_SENSOR),
                          keys=keys, record=True)
    record = result.record
    return np.asarray(record.observed_obs[record.active], dtype=np.float32)


def carrl_switches(net: Any, states: np.ndarray, eps: float,
                   sensitivity: Sequence[float]) -> dict[str, float]:
    """How CARRL at ``eps`` (Fast-Lin, scalar, all four observations) changes greedy decisions.

    ``switch_rate``: share of ``states`` where CARRL's action differs from the greedy one;
    ``switch_to_less_sensitive``: among those, the share where CARRL picks the action whose
    Q-value is the less input-sensitive (``sensitivity``, one value per action, as
    ``diagnose`` returns it); NaN without any switch.

    :param net: the CartPole network (anything ``q_network`` accepts).
    :param states: ``(n, 4)`` observations.
    :param eps: CARRL's scalar radius.
    :param sensitivity: one value per action.
    """
    policy = CARRLPolicy(net, eps, sensor=CARTPOLE_SENSOR)
    greedy = policy.q_values(states).argmax(axis=1)
    robust = policy.decide(states).actions
    switched = robust != greedy
    if len(sensitivity) != policy.n_actions:
        raise ValueError(f"sensitivity needs {policy.n_actions} values, got {len(sensitivity)}")
    calm = int(np.argmin(sensitivity))
    return {
        "switch_rate": float(switched.mean()),
        "switch_to_less_sensitive": float(np.mean(robust[switched] == calm))
        if switched.any() else float("nan"),
    }


def input_gradients(net: Any, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q-values ``(n, A)`` and their input gradients ``(n, A, d)`` at ``states`` ``(n, d)``.

    :param net: the network (anything ``q_network`` accepts), run in float32.
    :param states: ``(n, d)`` finite states, n >= 1.
    """
    x = np.asarray(states, dtype=np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"states must be a non-empty (n, d) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("states must be finite")
    q = q_network(net)
    rows = batch_rows() or len(x)  # results depend on the split only through rounding
    out_values, out_grads = [], []
    for start in range(0, len(x), rows):
        inputs = torch.as_tensor(x[start:start + rows]).requires_grad_(True)
        values = q(inputs)
        grads = []
        for a in range(values.shape[1]):
            (grad,) = torch.autograd.grad(values[:, a].sum(), inputs, retain_graph=True)
            grads.append(grad.detach().numpy())  # rows are independent: d(sum)/dx_i = dQ(x_i)/dx_i
        out_values.append(values.detach().numpy())
        out_grads.append(np.stack(grads, axis=1))
    return np.concatenate(out_values), np.concatenate(out_grads)


def diagnose(net: Any, states: np.ndarray) -> dict[str, Any]:
    """Per-action sensitivity, its asymmetry and the median action gap over ``states``.

    Returns ``sensitivity`` (list, one mean L1 gradient norm per action), ``sensitivity_ratio``
    (action 0 over action 1, two-action networks), ``asymmetry`` (max over min),
    ``action_gap`` (median ``|Q_0 - Q_1|``; for more actions, best minus second best),
    ``action_share`` (fraction of states where each action is greedy) and ``n_states``.

    :param net: the network (anything ``q_network`` accepts).
    :param states: ``(n, d)`` states (``nominal_states`` or ``noisy_states``).
    """
    values, grads = input_gradients(net, states)
    sensitivity = np.abs(grads).sum(axis=2).mean(axis=0)
    ordered = np.sort(values, axis=1)
    gap = ordered[:, -1] - ordered[:, -2] if values.shape[1] > 1 else np.zeros(len(values))
    greedy = values.argmax(axis=1)
    low = float(sensitivity.min())
    return {
        "sensitivity": [float(s) for s in sensitivity],
        "sensitivity_ratio": float(sensitivity[0] / sensitivity[1])
        if len(sensitivity) == 2 and sensitivity[1] > 0 else float("nan"),
        "asymmetry": float(sensitivity.max() / low) if low > 0 else float("inf"),
        "action_gap": float(np.median(gap)),
        "action_share": [float(np.mean(greedy == a)) for a in range(values.shape[1])],
        "n_states": int(len(values)),
    }


def diagnosis_tolerances(net: Any, states: np.ndarray,
                         result: dict[str, Any]) -> dict[str, Tolerance]:
    """How far ``diagnose(net, states)``'s floats may be from ``result`` on another machine.

    The Q-values and gradients are float32 (``carrl.certify.rounding``): a forward pass of fan-ins
    ``n_k`` is within ``gamma_N mu`` of the exact Q-values (``N = sum_k (n_k + 1)``, ``mu`` the
    network's magnitude over ``states``), so a median of action gaps (a difference of two
    Q-values) moves by at most ``2 gamma_N mu``; a gradient ``dQ_a/ds = W_1^T D_1 ... w_a`` is a
    backward chain of dot products over the fan-outs (``M = sum_k (n_k' + 1)``), each entry
    within ``gamma_M`` times the absolute-weight chain, so its L1 norm within
    ``gamma_M sum_i |W|-chain[a, i]`` and the mean over states too; a ratio of two sensitivities
    adds their relative errors. Each bound doubles between two machines. Shares and counts are
    discrete (exact).

    :param net: the diagnosed network.
    :param states: the states it was diagnosed on.
    :param result: ``diagnose``'s result (the ratios' tolerances scale with its values).
    """
    prepared = prepare(q_network(net), torch.float32)
    n_forward = sum(fan_in + 1 for fan_in in prepared.fan_ins)
    n_backward = sum(int(w.shape[0]) + 1 for w in prepared.weights)
    mu = float(prepared.magnitude(np.asarray(states, dtype=np.float64)).max())
    gap = 2 * 2 * gamma(n_forward, np.float32) * mu
    sens = 2 * gamma(n_backward, np.float32) * prepared.abs_chain.sum(axis=1)
    values = np.asarray(result["sensitivity"], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = sens / values
    why = "float32 gradients, 2 x gamma_M x the absolute-weight chain"
    tolerances = {
        "action_gap": Tolerance(atol=gap, derivation=(
            f"float32 Q-values: 2 x 2 gamma_{n_forward} x mu = {gap:.2g}")),
        "sensitivity": Tolerance(atol=float(sens.max()), derivation=why),
        "n_states": EXACT,
        "action_share": EXACT,
    }
    if len(values) == 2:
        tolerances["sensitivity_ratio"] = Tolerance(rtol=float(rel.sum()), derivation=(
            "a ratio of two sensitivities: their relative errors added"))
    finite = rel[np.isfinite(rel)]
    tolerances["asymmetry"] = Tolerance(rtol=float(2 * finite.max(initial=0.0)), derivation=(
        "the largest over the smallest sensitivity: two relative errors added"))
    return tolerances
