"""The gymnasium wrapper: a single env whose agent sees what the sensor reports.

Batched evaluation goes through ``carrl.experiments.episodes.run_episodes``; this wrapper is for
single episodes and for users' own loops (``gymnasium.make("carrl/...")`` + a perturbation).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from carrl.threats.perturbations import Perturbation

__all__ = ["PerturbedObservation"]


class PerturbedObservation(gymnasium.Wrapper):
    """Hand the agent a perturbed observation while the environment keeps the true state.

    ``info["true_obs"]`` and ``info["observed_obs"]`` hold both. Each reset starts a new episode
    key: ``reset(seed=s)`` makes it ``(s, 0)``, later resets ``(s, 1), (s, 2), ...``; pass
    ``options={"episode_key": (s, e)}`` to replay episode ``e`` of seed ``s`` of a sweep
    (other options go to the wrapped env, and so does the key where the env's ``reset_options``
    name it).

    :param env: the environment to wrap.
    :param perturbation: what the agent's sensor does to each observation.
    """

    def __init__(self, env: gymnasium.Env, perturbation: Perturbation) -> None:
        super().__init__(env)
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"expected a carrl.threats.perturbations.Perturbation, got "
                            f"{type(perturbation)}")
        self.perturbation = perturbation
        self._key = (0, -1)
        self._t = 0

    def _observe(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, dict]:
        true = np.asarray(obs)
        observed = self.perturbation.perturb(true[None], np.array([0]), self._t)[0]
        self._t += 1
        info = dict(info)
        info["true_obs"] = true.copy()
        info["observed_obs"] = observed
        return observed, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env and start the next episode key; the first observation is perturbed.

        :param seed: the wrapped env's seed; also starts key ``(seed, 0)``.
        :param options: ``episode_key``, and options for the wrapped env.
        """
        options = dict(options or {})
        key = options.pop("episode_key", None)
        if key is not None:
            self._key = (int(key[0]), int(key[1]))
            if "episode_key" in getattr(self.env.unwrapped, "reset_options", ()):
                options["episode_key"] = self._key  # the env draws by episode too
        elif seed is not None:
            self._key = (int(seed), 0)
        else:
            self._key = (self._key[0], self._key[1] + 1)
        obs, info = self.env.reset(seed=seed, options=options or None)
        self.perturbation.start(np.array([self._key]))
        self._t = 0
        return self._observe(obs, info)

    def step(self, action: Any):
        """Step the env with ``action``; the agent gets the perturbed observation.

        :param action: the agent's action.
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        observed, info = self._observe(obs, info)
        return observed, reward, terminated, truncated, info
