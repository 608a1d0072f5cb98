"""Validation episodes for CartPole: the held-out seeds that tuning and model selection may see.

The paper-protocol evaluation uses seeds 0-4 (``carrl.experiments.seeds``). Everything that
*chooses* something (the hyperparameter search's objective, the rule that picks the
shipped network among many trained ones) is scored here instead, on ``VALIDATION_SEEDS``, so no
choice is fitted to the numbers later reported. The episodes are the sweep's own (initial states
from ``default_rng(seed)``, uniform noise ``sigma * U[-1, 1]`` on all four observations from one
stream per episode, 200-step cap), only on other seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from carrl.experiments.seeds import VALIDATION_SEEDS, check_seeds
from carrl.experiments.sweep import SweepConfig, sweep

__all__ = ["validation_rewards"]


def validation_rewards(
    model: Any,
    sigmas: Sequence[float] = (0.0,),
    seeds: Sequence[int] = VALIDATION_SEEDS,
    episodes_per_seed: int = 100,
) -> dict[float, np.ndarray]:
    """Greedy (nominal DQN, no CARRL) episode rewards per noise ``sigma`` on validation seeds.

    ``sigma = 0`` is the clean environment. Returns ``{sigma: rewards}`` with
    ``len(seeds) * episodes_per_seed`` rewards each, in (seed, episode) order; every sigma sees
    the same initial states. Evaluation seeds 0-4 are refused (``ValueError``).

    :param model: a CartPole DQN (anything ``SweepConfig`` accepts).
    :param sigmas: the noise levels, >= 0.
    :param seeds: the seeds, none of the evaluation seeds 0-4.
    :param episodes_per_seed: episodes per seed, >= 1.
    """
    seeds = check_seeds(seeds)
    if not isinstance(episodes_per_seed, int | np.integer) or episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be a positive int, got {episodes_per_seed!r}")
    values = [float(s) for s in sigmas]
    if not values or any(not np.isfinite(s) or s < 0 for s in values):
        raise ValueError(f"sigmas must be finite and >= 0, got {list(sigmas)!r}")
    perturbations: dict[str, list[float]] = {}
    if any(s == 0 for s in values):
        perturbations["none"] = [0.0]
    noisy = sorted({s for s in values if s > 0})
    if noisy:
        perturbations["uniform"] = noisy
    config = SweepConfig(model, "cartpole", eps=(0.0,), perturbations=perturbations, seeds=seeds,
                         episodes=int(episodes_per_seed))
    df = sweep(config, cache=False, progress=False)
    out: dict[float, np.ndarray] = {}
    for sigma in values:
        kind = "none" if sigma == 0 else "uniform"
        rows = df[(df["perturbation"] == kind) & np.isclose(df["magnitude"], sigma)]
        rows = rows.sort_values(["seed", "episode"])
        out[sigma] = rows["reward"].to_numpy(dtype=np.float64)
    return out
