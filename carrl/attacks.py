"""Observation perturbations: uniform noise and the paper's targeted gradient attacks.

Every perturbation maps a batch of *true* observations ``(B, n)`` to what the agent *observes*,
changing only the dimensions in its ``mask`` (for collision avoidance ``carrl.envs.OTHER_POSITION``,
the other agent's position; for CartPole all four). The environment keeps the true state; the
wrappers at the bottom hand the agent the perturbed observation and keep both in ``info``.

- ``UniformNoise``: ``s + U[-sigma, sigma]`` on the masked dimensions, from a seeded generator.
- ``FGST``: the paper's targeted fast gradient sign attack on the *nominal* network,
  ``s_adv = s0 - eps_adv * sign(grad_s CE(Q(s0, .), argmin_a Q(s0, a)))``.
- ``PGD``: FGST iterated with projection onto the ``eps_adv`` box (stronger; the peers use it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import nn

from carrl.networks import q_network

__all__ = [
    "Perturbation",
    "NoPerturbation",
    "UniformNoise",
    "FGST",
    "PGD",
    "make_perturbation",
    "PERTURBATIONS",
    "PerturbedObservation",
    "PerturbedBatch",
]

#: Perturbation kinds understood by ``make_perturbation`` (and ``carrl.evaluate.sweep``).
PERTURBATIONS = ("none", "uniform", "fgst", "pgd")

ArrayLike = np.ndarray | torch.Tensor


def _mask_indices(mask: Any, n: int | None = None) -> np.ndarray | None:
    """Normalise a mask (indices, bool array, or None = all dims) to sorted unique indices."""
    if mask is None:
        return None
    arr = np.asarray(mask)
    if arr.dtype == bool:
        if n is not None and arr.shape != (n,):
            raise ValueError(f"boolean mask has shape {arr.shape}, observations have {n} dims")
        arr = np.flatnonzero(arr)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"mask must be a non-empty 1-D list of indices, got {mask!r}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"mask indices must be integers, got dtype {arr.dtype}")
    if np.unique(arr).size != arr.size:
        raise ValueError(f"mask has repeated indices: {mask!r}")
    if (arr < 0).any() or (n is not None and (arr >= n).any()):
        raise ValueError(f"mask indices {arr.tolist()} out of range for {n} observation dims")
    return np.sort(arr.astype(np.int64))


def _check_magnitude(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return value


def _as_batch(obs: ArrayLike) -> tuple[np.ndarray, bool]:
    """(B, n) float array and whether the input was a single 1-D observation."""
    arr = obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)
    if arr.ndim not in (1, 2):
        raise ValueError(f"observations must have shape (n,) or (B, n), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("observations contain NaN or inf")
    return (arr[None] if arr.ndim == 1 else arr), arr.ndim == 1


class Perturbation:
    """Base class: ``perturbation(obs)`` returns the observed batch, same shape and dtype."""

    mask: np.ndarray | None

    def __call__(self, obs: ArrayLike) -> np.ndarray:
        batch, single = _as_batch(obs)
        out = self.perturb(batch)
        return out[0] if single else out

    def perturb(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> None:
        """Restart the random stream (a no-op for deterministic perturbations)."""

    def _dims(self, n: int) -> np.ndarray:
        if self.mask is None:
            return np.arange(n)
        if self.mask.max() >= n:
            raise ValueError(f"mask {self.mask.tolist()} out of range for {n} observation dims")
        return self.mask


class NoPerturbation(Perturbation):
    """The identity: the agent sees the true observation (the nominal, unperturbed setting)."""

    def __init__(self, mask: Any = None) -> None:
        self.mask = _mask_indices(mask)

    def perturb(self, obs: np.ndarray) -> np.ndarray:
        return obs.copy()

    def __repr__(self) -> str:
        return "NoPerturbation()"


class UniformNoise(Perturbation):
    """``s + U[-sigma, sigma]`` on the masked dimensions (REFERENCE.md section 1), seeded.

    The draw is ``sigma * u`` with ``u ~ U[-1, 1]`` from ``numpy.random.default_rng(seed)``, so two
    noises with the same seed but different ``sigma`` are the same noise scaled (common random
    numbers across magnitudes too).
    """

    def __init__(self, sigma: float, mask: Any = None, seed: int | Sequence[int] = 0) -> None:
        self.sigma = _check_magnitude("sigma", sigma)
        self.mask = _mask_indices(mask)
        self.seed = _check_seed(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        self.rng = np.random.default_rng(self.seed if seed is None else _check_seed(seed))

    def draw(self, rows: int, n: int) -> np.ndarray:
        """The next ``(rows, len(mask))`` offsets (also consumed when ``sigma = 0``)."""
        k = len(self._dims(n))
        return self.sigma * self.rng.uniform(-1.0, 1.0, size=(rows, k))

    def apply(self, obs: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Add given offsets (from ``draw``) to the masked dims of ``obs``."""
        out = np.array(obs, copy=True)
        dims = self._dims(obs.shape[-1])
        out[:, dims] = (out[:, dims] + offsets).astype(out.dtype)
        return out

    def perturb(self, obs: np.ndarray) -> np.ndarray:
        return self.apply(obs, self.draw(len(obs), obs.shape[-1]))

    def __repr__(self) -> str:
        return f"UniformNoise(sigma={self.sigma}, mask={_fmt(self.mask)}, seed={self.seed})"


def _check_seed(seed: Any) -> int | tuple[int, ...]:
    """An int or a tuple of ints (a ``SeedSequence`` entropy, e.g. ``(episode_seed, stream)``)."""
    if isinstance(seed, bool) or seed is None:
        raise TypeError(f"seed must be an int or a tuple of ints, got {seed!r}")
    if isinstance(seed, int | np.integer):
        return int(seed)
    seq = tuple(seed)
    if not seq or not all(isinstance(x, int | np.integer) and x >= 0 for x in seq):
        raise ValueError(f"seed must be an int or a tuple of ints >= 0, got {seed!r}")
    return tuple(int(x) for x in seq)


def _fmt(mask: np.ndarray | None) -> str:
    return "all" if mask is None else str(mask.tolist())


class _GradientAttack(Perturbation):
    """Shared set-up of the targeted attacks on the nominal network."""

    def __init__(self, net: Any, eps_adv: float, mask: Any = None) -> None:
        self.net: nn.Sequential = q_network(net)
        self.eps_adv = _check_magnitude("eps_adv", eps_adv)
        self.mask = _mask_indices(mask)
        self._param = next(self.net.parameters())

    def _setup(self, obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """s0 tensor, the target (worst nominal action) and the float mask over dims."""
        s0 = torch.as_tensor(obs, dtype=self._param.dtype, device=self._param.device)
        dims = torch.as_tensor(self._dims(obs.shape[-1]), device=s0.device)
        m = torch.zeros(obs.shape[-1], dtype=s0.dtype, device=s0.device)
        m[dims] = 1.0
        with torch.no_grad():
            target = self.net(s0).argmin(dim=1)
        return s0, target, m

    def _grad(self, s: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gradient of the per-sample cross-entropy towards ``target`` and the losses."""
        s = s.detach().requires_grad_(True)
        with torch.enable_grad():
            losses = nn.functional.cross_entropy(self.net(s), target, reduction="none")
            (grad,) = torch.autograd.grad(losses.sum(), s)
        return grad, losses.detach()

    def _losses(self, s: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return nn.functional.cross_entropy(self.net(s), target, reduction="none")

    def _out(self, s: torch.Tensor, like: np.ndarray) -> np.ndarray:
        return s.detach().cpu().numpy().astype(like.dtype, copy=False)


class FGST(_GradientAttack):
    """The paper's targeted fast gradient sign attack (REFERENCE.md section 1), batched.

    Target: the nominal worst action ``argmin_a Q(s0, a)``; loss: softmax cross-entropy with
    the Q-values as logits; one signed step of size ``eps_adv`` *down* that loss on the masked
    dimensions, which pushes the agent towards its worst action. The result is on the boundary
    of the ``eps_adv`` box in every masked dimension whose gradient is non-zero (a dimension with
    an exactly zero gradient carries no information and is left unperturbed, as ``sign(0) = 0``).
    The adversary attacks the nominal network, whatever defense the agent runs.
    """

    def perturb(self, obs: np.ndarray) -> np.ndarray:
        if self.eps_adv == 0.0:
            return obs.copy()
        s0, target, m = self._setup(obs)
        grad, _ = self._grad(s0, target)
        return self._out(s0 - self.eps_adv * m * grad.sign(), obs)

    def __repr__(self) -> str:
        return f"FGST(eps_adv={self.eps_adv}, mask={_fmt(self.mask)})"


class PGD(_GradientAttack):
    """Projected gradient descent on FGST's targeted loss, inside the ``eps_adv`` box.

    Starts from the FGST point, takes ``steps`` signed steps of ``step_size`` (default
    ``2.5 * eps_adv / steps``, Madry et al.) down the cross-entropy towards the nominal worst
    action, projecting back onto the box after each, and returns per sample the iterate with
    the lowest loss (so it is never weaker than FGST on the attack objective).
    """

    def __init__(
        self,
        net: Any,
        eps_adv: float,
        mask: Any = None,
        steps: int = 10,
        step_size: float | None = None,
    ) -> None:
        super().__init__(net, eps_adv, mask)
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps}")
        self.steps = int(steps)
        if step_size is None:
            step_size = 2.5 * self.eps_adv / self.steps
        self.step_size = _check_magnitude("step_size", step_size)

    def perturb(self, obs: np.ndarray) -> np.ndarray:
        if self.eps_adv == 0.0:
            return obs.copy()
        s0, target, m = self._setup(obs)
        lo, hi = s0 - self.eps_adv * m, s0 + self.eps_adv * m
        grad, _ = self._grad(s0, target)
        s = s0 - self.eps_adv * m * grad.sign()
        best = s.clone()
        best_loss = torch.full((len(s),), float("inf"), dtype=s.dtype, device=s.device)
        for _ in range(self.steps):
            grad, loss = self._grad(s, target)
            better = loss < best_loss
            best[better], best_loss[better] = s[better], loss[better]
            s = torch.minimum(torch.maximum(s - self.step_size * m * grad.sign(), lo), hi)
        loss = self._losses(s, target)
        better = loss < best_loss
        best[better] = s[better]
        return self._out(best, obs)

    def __repr__(self) -> str:
        return (
            f"PGD(eps_adv={self.eps_adv}, mask={_fmt(self.mask)}, steps={self.steps}, "
            f"step_size={self.step_size})"
        )


def make_perturbation(
    kind: str,
    magnitude: float,
    *,
    net: Any = None,
    mask: Any = None,
    seed: int = 0,
    pgd_steps: int = 10,
    pgd_step_size: float | None = None,
) -> Perturbation:
    """Build a perturbation from its sweep name (one of ``PERTURBATIONS``) and magnitude.

    ``magnitude`` is ``sigma`` for ``"uniform"`` and ``eps_adv`` for ``"fgst"``/``"pgd"`` (which
    need ``net``, the nominal network they attack); ``"none"`` takes magnitude 0.
    """
    if kind not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {kind!r}; expected one of {PERTURBATIONS}")
    magnitude = _check_magnitude(f"magnitude of {kind!r}", magnitude)
    if kind == "none":
        if magnitude != 0.0:
            raise ValueError(f"perturbation 'none' takes magnitude 0, got {magnitude}")
        return NoPerturbation(mask)
    if kind == "uniform":
        return UniformNoise(magnitude, mask, seed)
    if net is None:
        raise ValueError(f"perturbation {kind!r} attacks a network: pass net=")
    if kind == "fgst":
        return FGST(net, magnitude, mask)
    return PGD(net, magnitude, mask, steps=pgd_steps, step_size=pgd_step_size)


class PerturbedObservation(gymnasium.Wrapper):
    """Hand the agent a perturbed observation while the environment keeps the true state.

    ``info["true_obs"]`` and ``info["observed_obs"]`` hold both, for plots and recordings.
    ``reset(seed=s)`` also restarts a noise's random stream from ``s`` (reproducible episodes).
    """

    def __init__(self, env: gymnasium.Env, perturbation: Perturbation) -> None:
        super().__init__(env)
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"expected a carrl.attacks.Perturbation, got {type(perturbation)}")
        self.perturbation = perturbation

    def _observe(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, dict]:
        observed = self.perturbation(np.asarray(obs))
        info = dict(info)
        info["true_obs"] = np.asarray(obs).copy()
        info["observed_obs"] = observed
        return observed, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self.perturbation.reset(seed)
        return self._observe(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        observed, info = self._observe(obs, info)
        return observed, reward, terminated, truncated, info


class PerturbedBatch:
    """The batched twin of ``PerturbedObservation`` for ``carrl.envs.BatchedCollisionAvoidance``.

    ``reset() -> observed``; ``step(actions) -> (observed, reward, terminated, truncated, info)``
    with ``info["true_obs"]``/``info["observed_obs"]`` (N, n). Every row is perturbed on every
    step, ended episodes included, so a noise's draws for row ``i`` at step ``t`` do not depend
    on when other rows end. Other attributes (``active``, ``done``, ...) pass through.
    """

    def __init__(self, env: Any, perturbation: Perturbation) -> None:
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"expected a carrl.attacks.Perturbation, got {type(perturbation)}")
        self.env = env
        self.perturbation = perturbation
        self.true_obs: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *args: Any, **kwargs: Any) -> np.ndarray:
        out = self.env.reset(*args, **kwargs)
        obs = out[0] if isinstance(out, tuple) else out
        self.true_obs = np.asarray(obs)
        return self.perturbation(self.true_obs)

    def step(self, actions: Sequence[int] | np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.true_obs = np.asarray(obs)
        observed = self.perturbation(self.true_obs)
        info = dict(info)
        info["true_obs"] = self.true_obs.copy()
        info["observed_obs"] = observed
        return observed, reward, terminated, truncated, info
