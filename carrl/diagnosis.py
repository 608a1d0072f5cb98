"""Why CARRL helps one CartPole network and hurts another: input sensitivity and action gap.

CARRL picks the action with the best worst-case Q over an eps-ball. When one action's Q is
much more input-sensitive than the other's, its lower bound falls faster with eps, and where
the two Q-values are close (small action gap) the max-min rule then acts as a near-constant
push towards the less sensitive action. Two numbers per network measure that:

- ``sensitivity``: per action a, the mean L1 norm of ``dQ_a / ds`` over nominal states, and
  ``asymmetry`` = the larger over the smaller (1 = symmetric);
- ``action_gap``: the median of ``|Q_0(s) - Q_1(s)|`` over the same states.

Nominal states are those the greedy network visits in clean episodes of the validation seeds
(the sweep's initial states, ``default_rng(seed)``), never the evaluation seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from carrl.networks import q_network
from carrl.validation import VALIDATION_SEEDS

__all__ = ["diagnose", "input_gradients", "nominal_states"]

MAX_STEPS = 200  # the paper's CartPole episode cap


def nominal_states(
    net: Any, seeds: Sequence[int] = VALIDATION_SEEDS, episodes_per_seed: int = 20
) -> np.ndarray:
    """Observations visited by the greedy network in clean CartPole episodes, ``(n, 4)``.

    Episode ``j`` of seed ``s`` starts from row ``j`` of ``default_rng(s).uniform(-0.05, 0.05,
    (episodes_per_seed, 4))``, as in ``carrl.evaluate.sweep``; episodes end at 200 steps.
    """
    if not isinstance(episodes_per_seed, int | np.integer) or episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be a positive int, got {episodes_per_seed!r}")
    if len(seeds) == 0:
        raise ValueError("seeds must not be empty")
    q = q_network(net)
    env = gym.make("CartPole-v1", max_episode_steps=MAX_STEPS)
    states = []
    try:
        for seed in seeds:
            inits = np.random.default_rng(int(seed)).uniform(-0.05, 0.05, (episodes_per_seed, 4))
            for init in inits:
                env.reset(seed=0)
                env.unwrapped.state = init.copy()
                obs = init.astype(np.float32)
                done = False
                while not done:
                    states.append(obs)
                    with torch.no_grad():
                        action = int(q(torch.as_tensor(obs)[None]).argmax(dim=1)[0])
                    obs, _, terminated, truncated, _ = env.step(action)
                    done = terminated or truncated
    finally:
        env.close()
    return np.asarray(states, dtype=np.float32)


def input_gradients(net: Any, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q-values ``(n, A)`` and their input gradients ``(n, A, d)`` at ``states`` ``(n, d)``."""
    x = np.asarray(states, dtype=np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"states must be a non-empty (n, d) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("states must be finite")
    q = q_network(net)
    inputs = torch.as_tensor(x).requires_grad_(True)
    values = q(inputs)
    grads = []
    for a in range(values.shape[1]):
        (grad,) = torch.autograd.grad(values[:, a].sum(), inputs, retain_graph=True)
        grads.append(grad.detach().numpy())  # rows are independent: d(sum)/dx_i = dQ(x_i)/dx_i
    return values.detach().numpy(), np.stack(grads, axis=1)


def diagnose(net: Any, states: np.ndarray) -> dict[str, Any]:
    """Per-action sensitivity, its asymmetry and the median action gap over ``states``.

    Returns ``sensitivity`` (list, one mean L1 gradient norm per action), ``sensitivity_ratio``
    (action 0 over action 1, two-action networks), ``asymmetry`` (max over min),
    ``action_gap`` (median ``|Q_0 - Q_1|``; for more actions, best minus second best),
    ``action_share`` (fraction of states where each action is greedy) and ``n_states``.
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
