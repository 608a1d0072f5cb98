"""Train the nominal DQNs that CARRL defends, from named configs (the paper's hyperparameters).

CARRL is an execution-time add-on: every experiment needs a trained, non-dueling SB3 ``DQN``
(``MlpPolicy``). This module holds the named configs (``CONFIGS``), the training environments,
the callbacks (per-episode log, best-checkpoint selection) and ``train``: one seeded run that
writes the model archive, a per-episode CSV log and a JSON record of the run into a folder.

Training never overwrites the shipped models unless asked to: by default a run goes to a new
folder under the per-user cache (``carrl.io.cache_dir("runs")``); ``ship=True`` writes into the
package data instead (``carrl.models.MODELS_DIR``), after which the model card must be rewritten
(``carrl card NAME --ship``) before the shipped name loads again. ``carrl train`` is the command
line. SB3's logger is replaced by an empty one: no TensorBoard files, no ``/tmp/SB3-*`` folders.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import time
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv
from tqdm.rich import tqdm

from carrl.domains import get_domain
from carrl.experiments.episodes import run_episodes
from carrl.experiments.seeds import SELECTION_SEED
from carrl.io import atomic_write, atomic_write_text, cache_dir, ensure_writable
from carrl.models import SHIPPED, ModelFiles, shipping_folder

__all__ = [
    "CONFIGS",
    "EpisodeLog",
    "KeepBest",
    "TrainConfig",
    "TrainResult",
    "build_model",
    "get_config",
    "make_train_env",
    "new_run_folder",
    "run_folder",
    "selection_score",
    "train",
    "trained_steps",
]



@dataclass(frozen=True)
class TrainConfig:
    """One named, fully specified training setup.

    ``dqn`` holds the keyword arguments for SB3's ``DQN`` except ``policy_kwargs`` (built from
    ``net_arch``), ``seed`` and the environment; ``env_kwargs`` go to the training environment.
    ``notes`` states the choices the paper leaves open, for the model card.
    """

    name: str
    env: str  # "cartpole" or "collision-avoidance"
    stem: str  # file stem of the shipped model, e.g. "cartpole_dqn"
    net_arch: tuple[int, ...]
    total_timesteps: int
    dqn: dict[str, Any]
    n_envs: int = 1
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int = 0  # the seed of the shipped model; `carrl train NAME --ship` reproduces it
    select_every: int = 0  # > 0: score the greedy policy every this many steps, keep the best
    select_episodes: int = 20  # episodes per selection score (held-out seeds, not 0-4)
    notes: str = ""

    def dqn_kwargs(self) -> dict[str, Any]:
        """The full keyword set handed to ``DQN`` (architecture included)."""
        return {**self.dqn, "policy_kwargs": {"net_arch": list(self.net_arch)}}


CONFIGS: dict[str, TrainConfig] = {
    "cartpole": TrainConfig(
        name="cartpole",
        env="cartpole",
        stem=SHIPPED["cartpole"].stem,
        net_arch=(4, 4),
        total_timesteps=60_000,
        select_every=2_500,
        select_episodes=10,
        # The best trial of the Bayesian-optimisation search (carrl.training.tuning; its record is
        # carrl/data/cartpole_study/search.json); the study (carrl.study) trained seeds 0-23 of
        # it and the seed is the one its selection rule picks.
        dqn={
            "learning_rate": 0.009343988114420077,
            "batch_size": 128,
            "buffer_size": 100_000,
            "learning_starts": 5_000,
            "gamma": 0.9,
            "target_update_interval": 100,
            "train_freq": 256,
            "gradient_steps": 128,
            "exploration_fraction": 0.4683199503472967,
            "exploration_final_eps": 0.03806357883103621,
        },
        seed=22,
        notes=(
            "gymnasium CartPole-v1 with the paper's 200-step limit, the paper's 2 x 4 network. "
            "DQN hyperparameters found by Bayesian optimisation (optuna TPE, "
            "`carrl.training.tuning`) on "
            "the nominal greedy validation reward of networks trained for 60k steps on two "
            "training seeds, as the paper tuned on the training reward (not on CARRL's result). "
            "The study (`carrl.study`) trained seeds 0-23 of this config; the shipped seed is "
            "the one its selection rule picks (see the selection section). The best of the "
            "checkpoints scored every 2,500 steps (10 held-out episodes) is kept."
        ),
    ),
    "collision-avoidance": TrainConfig(
        name="collision-avoidance",
        env="collision-avoidance",
        stem=SHIPPED["collision-avoidance"].stem,
        net_arch=(64, 64),
        total_timesteps=400_000,
        dqn={
            # The paper's values (its training hyperparameters).
            "learning_rate": 2.05e-4,
            "exploration_fraction": 0.497,
            "exploration_final_eps": 0.054852,
            "buffer_size": 152_000,
            "target_update_interval": 10_000,
            # Left open by the paper; SB3 defaults except as noted.
            "gamma": 0.99,
            "batch_size": 32,
            "learning_starts": 1_000,
            # 8 envs: every batched step (8 transitions) gets 2 gradient steps, i.e. SB3's
            # default one update per 4 transitions.
            "train_freq": 1,
            "gradient_steps": 2,
        },
        n_envs=8,
        env_kwargs={
            "opponent": "mixed",
            "time_ratio": 5.0,
            "orca_time_horizon": 5.0,  # the reference env's default, as the shipped model had
            "getting_close_penalty": True,
            "time_penalty": 0.005,
        },
        select_every=25_000,
        select_episodes=400,
        notes=(
            "Trained on the batched env (8 episodes at once) against the mixed opponent cycle "
            "(static / noncoop / orca / ga3c by case index), with the reference env's training "
            "time limit (ratio 5; evaluation uses 8). Reward: the sparse +1 goal / -0.25 "
            "collision plus the reference env's getting-close term (-0.1 - gap/2 when the "
            "surface gap is <= 0.2 m) and a time penalty of 0.005 per step. Why: with the purely "
            "sparse reward the same config (seed 0, 400k steps) reached only 81 % goals, 3.8 % "
            "collisions, mostly by dithering until the time limit (34 % timeouts against the "
            "static agent). The best of the checkpoints scored every 25k steps (goal rate minus "
            "collision rate on 400 held-out cases, evaluation time limit) is kept."
        ),
    ),
    "highway": TrainConfig(
        name="highway",
        env="highway",
        stem=SHIPPED["highway"].stem,
        net_arch=(256, 256),
        total_timesteps=40_000,
        # highway-env's documented DQN baseline (scripts/sb3_highway_dqn.py), 40k steps.
        dqn={
            "learning_rate": 5e-4,
            "buffer_size": 15_000,
            "learning_starts": 200,
            "batch_size": 32,
            "gamma": 0.8,
            "train_freq": 1,
            "gradient_steps": 1,
            "target_update_interval": 50,
            "exploration_fraction": 0.7,
        },
        notes=(
            "Ours, beyond the paper: carrl/Highway-v0 (highway-fast-v0 with the fixed Kinematics "
            "observation of carrl.domains.highway.env, 5 cars x presence, x, y, vx, vy, flattened) "
            "and "
            "highway-env's documented DQN baseline hyperparameters, for 40,000 steps instead of "
            "the script's 20,000: at 20k the training collision rate (last 100 episodes) was "
            "still 0.75 and falling, at 40k 0.42 (with 5 % exploration). No checkpoint "
            "selection: an 80,000-step run (exploration over the first 28,000 steps) keeping "
            "the checkpoint with the best mean greedy reward on 40 held-out episodes, scored "
            "every 5,000 steps (the score rose to 25.2 at 80k, its last checkpoint), drove "
            "faster, 27.3 m/s, but crashed in 24 % of 50 card episodes: highway-env's reward "
            "pays for speed more than a crash costs it, so selecting on reward selects speed, "
            "not safety."
        ),
    ),
    "minatar-breakout": TrainConfig(
        name="minatar-breakout",
        env="minatar-breakout",
        stem=SHIPPED["minatar-breakout"].stem,
        net_arch=(),  # the conv extractor and its 128 units: carrl.domains.minatar.agent
        total_timesteps=250_000,
        # The MinAtar paper's script, as carrl.domains.minatar.agent.PAPER_DQN; the network,
        # optimizer, epsilon schedule and no clipping come from the domain's make_dqn.
        dqn={"buffer_size": 100_000, "batch_size": 32, "learning_rate": 2.5e-4,
             "learning_starts": 5_000, "train_freq": 1, "gradient_steps": 1,
             "target_update_interval": 1_000, "gamma": 0.99},
        notes=(
            "Ours, beyond the paper: MinAtar Breakout (minatar 1.0.15, GPL-3.0, extra "
            "carrl[minatar]; 6 actions, sticky 0.1, ramping) and the MinAtar paper's DQN: conv "
            "4->16 3x3, ReLU, 1024->128, ReLU, 128->6 (CnnPolicy, MinAtarCNN, net_arch=[]), "
            "centered RMSProp, no clipping, epsilon 1 for 5k frames then to 0.1 over 100k; 250k "
            "frames (the paper: 5M), ~50 min on one CPU thread. No checkpoint selection."
        ),
    ),
}


def get_config(name: str) -> TrainConfig:
    """Return the named config, or raise ``ValueError`` listing the known names.

    :param name: a key of ``CONFIGS``.
    """
    if not isinstance(name, str) or name not in CONFIGS:
        raise ValueError(f"unknown training config {name!r}; known configs: {sorted(CONFIGS)}")
    return CONFIGS[name]


def make_train_env(config: TrainConfig, seed: int, single_env: bool = False) -> VecEnv:
    """Build the (vectorised) training environment of ``config``, seeded (its domain's).

    :param config: the training config.
    :param seed: the run's seed.
    :param single_env: one gymnasium env instead of a batched one (the training benchmark).
    """
    domain = get_domain(config.env)
    if domain.make_train_env is None:
        raise ValueError(f"domain {domain.name!r} has no training environment")
    return domain.make_train_env(dict(config.env_kwargs), config.n_envs, seed, single_env)


class EpisodeLog(BaseCallback):
    """Collect one row per finished training episode (reward, length, goal / collision flags).

    Rolling means over the last ``window`` episodes are added so the CSV shows learning progress
    directly. Flags come from the env's ``info`` (``reached_goal``, ``collided``) where it has them.

    :param window: the rolling means' window, in episodes.
    :param path: a CSV rewritten every ``flush_every`` episodes during training (None: never).
    :param flush_every: episodes between those rewrites.
    """

    FIELDS = (
        "timesteps",
        "episode",
        "reward",
        "length",
        "reached_goal",
        "collided",
        "mean_reward_100",
        "goal_rate_100",
        "collision_rate_100",
        "exploration_rate",
    )

    def __init__(self, window: int = 100, path: Path | None = None,
                 flush_every: int = 1_000) -> None:
        super().__init__()
        self.path, self.flush_every = path, flush_every  # periodic CSV rewrite, to watch a run
        self.rows: list[dict[str, Any]] = []
        self._returns: np.ndarray | None = None
        self._lengths: np.ndarray | None = None
        self._recent: deque[tuple[float, float, float]] = deque(maxlen=window)

    def _on_step(self) -> bool:
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64)
        dones = np.asarray(self.locals["dones"], dtype=bool)
        infos: Sequence[dict[str, Any]] = self.locals["infos"]
        if self._returns is None:
            self._returns = np.zeros_like(rewards)
            self._lengths = np.zeros(rewards.shape, dtype=np.int64)
        assert self._lengths is not None
        self._returns += rewards
        self._lengths += 1
        for i in np.flatnonzero(dones):
            info = infos[i]
            goal = float(bool(info.get("reached_goal", False)))
            collided = float(bool(info.get("collided", False)))
            self._recent.append((float(self._returns[i]), goal, collided))
            recent = np.array(self._recent)
            self.rows.append(
                {
                    "timesteps": int(self.num_timesteps),
                    "episode": len(self.rows),
                    "reward": float(self._returns[i]),
                    "length": int(self._lengths[i]),
                    "reached_goal": int(goal),
                    "collided": int(collided),
                    "mean_reward_100": float(recent[:, 0].mean()),
                    "goal_rate_100": float(recent[:, 1].mean()),
                    "collision_rate_100": float(recent[:, 2].mean()),
                    "exploration_rate": float(self.model.exploration_rate),
                }
            )
            self._returns[i] = 0.0
            self._lengths[i] = 0
            if self.path is not None and len(self.rows) % self.flush_every == 0:
                self.write(self.path)
        return True

    def write(self, path: Path) -> None:
        """Write the rows so far as CSV (atomically).

        :param path: the CSV file.
        """
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(self.FIELDS), lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(path, buffer.getvalue())


def selection_score(model: DQN, config: TrainConfig, episodes: int) -> float:
    """Greedy score used to pick a checkpoint, on held-out episodes (never the evaluation seeds).

    The domain's ``selection_batch`` of seed ``SELECTION_SEED``, scored by its
    ``selection_score`` (CartPole: the mean reward; collision avoidance: goal rate minus
    collision rate over the mixed opponent cycle; highway: the mean greedy reward).

    :param model: the checkpoint.
    :param config: its training config.
    :param episodes: held-out episodes.
    """
    domain = get_domain(config.env)
    if domain.selection_batch is None or domain.selection_score is None:
        raise ValueError(f"no selection score for env {config.env!r}")
    batch = domain.selection_batch(SELECTION_SEED, episodes, dict(config.env_kwargs))
    try:
        return float(domain.selection_score(
            run_episodes(batch, model, default_action=domain.default_action)))
    finally:
        close = getattr(batch, "close", None)
        if close is not None:
            close()


class KeepBest(BaseCallback):
    """Score the greedy policy every ``every`` steps and remember the best weights.

    A 2 x 4 DQN oscillates a lot between target updates; keeping the best-scoring checkpoint
    (scored on held-out seeds) is the usual remedy. Evaluation draws no training randomness,
    so the training run itself is unchanged by it.

    :param config: the run's training config (its domain's selection batch and score).
    :param every: environment steps between scores.
    :param episodes: held-out episodes per score.
    """

    def __init__(self, config: TrainConfig, every: int, episodes: int) -> None:
        super().__init__()
        self.config, self.every, self.episodes = config, every, episodes
        self._next = every
        self.best_score = -np.inf
        self.best_step = 0
        self.best_state: dict[str, torch.Tensor] | None = None
        self.history: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self._score()
        return True

    def _on_training_end(self) -> None:
        if not self.history or self.history[-1][0] != self.num_timesteps:
            self._score()

    def _score(self) -> None:
        score = selection_score(self.model, self.config, self.episodes)
        self.history.append((int(self.num_timesteps), score))
        if score >= self.best_score:  # ties go to the later, longer-trained checkpoint
            self.best_score, self.best_step = score, int(self.num_timesteps)
            self.best_state = {k: v.clone() for k, v in self.model.policy.state_dict().items()}


@dataclass(frozen=True)
class TrainResult:
    """What one training run produced and how long it took."""

    model_path: Path
    log_path: Path
    record_path: Path
    config: TrainConfig
    seed: int
    total_timesteps: int
    wall_time_s: float
    steps_per_s: float


def build_model(config: TrainConfig, seed: int, env: VecEnv | None = None,
                total_timesteps: int | None = None) -> DQN:
    """Create the untrained SB3 ``DQN`` of ``config`` (CPU, seeded, SB3 logging silenced).

    :param config: the training config.
    :param seed: the model's seed.
    :param env: the training env (default ``make_train_env(config, seed)``).
    :param total_timesteps: the steps ``learn`` will be given (default the config's); a domain's
        own schedule in frames (MinAtar's epsilon) is set from it.
    """
    env = make_train_env(config, seed) if env is None else env
    total = config.total_timesteps if total_timesteps is None else total_timesteps
    make_dqn = get_domain(config.env).make_dqn  # a domain's own network (MinAtar's conv net)
    model = DQN("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **config.dqn_kwargs()) \
        if make_dqn is None else make_dqn(env, config.dqn_kwargs(), seed, total)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no /tmp/SB3-* folder, no files
    return model


def run_folder(config: TrainConfig, seed: int) -> Path:
    """A new, empty folder for one run under the per-user cache: ``runs/<name>-seed<S>-<time>``.

    Named by the start time (UTC) so that runs never overwrite each other; a numeric suffix
    separates runs started in the same second.

    :param config: the training config (its name).
    :param seed: the run's seed.
    """
    return new_run_folder(f"{config.name}-seed{seed}")


def new_run_folder(label: str) -> Path:
    """A new, empty folder ``runs/<label>-<time>`` under the per-user cache (``run_folder``;
    ``carrl card`` evaluates a shipped model's copy in one).

    :param label: the folder name's start, e.g. ``cartpole-seed0``.
    """
    root = cache_dir("runs")
    ensure_writable(root)
    base = f"{label}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
    for attempt in range(1, 1_000):
        folder = root / (base if attempt == 1 else f"{base}-{attempt}")
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        return folder
    raise FileExistsError(f"could not create a fresh run folder {root / base}-N")


def trained_steps(config: TrainConfig, steps: int) -> int:
    """The environment steps SB3 trains when asked for ``steps``.

    An off-policy SB3 algorithm collects whole rollouts of ``train_freq`` steps in each of
    ``n_envs`` envs and compares the total with ``steps`` only between rollouts, so the run goes
    on to the next multiple of ``train_freq * n_envs`` (CartPole, 256 x 1: 5,000 -> 5,120; the
    shipped model: 60,000 -> 60,160). ``train`` still hands SB3 ``steps`` (the exploration
    schedule is a fraction of it, so the rounded number would train another model) and reports
    this number: the progress bar's total and the record's ``total_timesteps``.

    :param config: the training config (its ``train_freq`` and ``n_envs``).
    :param steps: the steps asked for, >= 1.
    """
    freq = config.dqn.get("train_freq", 4)  # SB3 DQN's default
    if isinstance(freq, tuple | list):
        freq, unit = freq
        if unit != "step":
            raise ValueError(f"config {config.name!r} trains every {freq} {unit}s; only a "
                             "train_freq in steps has a predictable total")
    block = int(freq) * config.n_envs
    return -(-int(steps) // block) * block


class _ProgressBar(ProgressBarCallback):
    """SB3's progress bar with the total SB3 actually trains (``trained_steps``), not the one
    asked for (SB3's own bar ends at 5,120/5,000)."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total = total

    def _on_training_start(self) -> None:
        self.pbar = tqdm(total=self.total - self.model.num_timesteps)


def _checked_count(name: str, value: Any, minimum: int) -> int:
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < minimum:
        kind = "non-negative" if minimum == 0 else "positive"
        raise ValueError(f"{name} must be a {kind} int, got {value!r}")
    return int(value)


def _output_folder(
    config: TrainConfig, seed: int, out: str | os.PathLike[str] | None, ship: bool
) -> Path:
    if ship and out is not None:
        raise ValueError("give either out (a folder) or ship=True (the package data), not both")
    if not ship:
        return run_folder(config, seed) if out is None else ensure_writable(out)
    if config.name not in SHIPPED or SHIPPED[config.name].stem != config.stem:
        raise ValueError(f"config {config.name!r} is not a shipped model; only {sorted(SHIPPED)}")
    return shipping_folder()


def train(
    name: str | TrainConfig,
    seed: int | None = None,
    steps: int | None = None,
    out: str | os.PathLike[str] | None = None,
    progress_bar: bool = False,
    *,
    ship: bool = False,
) -> TrainResult:
    """Train one config for ``steps`` (default: the config's) and write the model, log and record.

    Writes ``<stem>.zip`` (SB3 format), ``<stem>_training_log.csv`` (one row per training
    episode) and ``<stem>_training.json`` (config, seed, steps, wall time, steps/s, machine). The
    output folder is checked for writability before training. Runs on one CPU thread so that the
    same seed gives the same final weights.

    :param name: a training config or its name (``CONFIGS``).
    :param seed: the run's seed, >= 0 (default the config's).
    :param steps: environment steps, >= 1 (default the config's).
    :param out: the output folder (default a new run folder under the per-user cache,
        ``run_folder``); not with ``ship``.
    :param progress_bar: show SB3's progress bar (its total: ``trained_steps``, the steps SB3
        really trains, ``steps`` rounded up to whole rollouts).
    :param ship: write into the package data over the shipped model (its card is then stale:
        rewrite it with ``carrl card NAME --ship``).
    """
    config = get_config(name) if isinstance(name, str) else name
    seed = _checked_count("seed", config.seed if seed is None else seed, 0)
    total = _checked_count("steps", config.total_timesteps if steps is None else steps, 1)
    paths = ModelFiles(_output_folder(config, seed, out, ship), config.stem)
    torch.set_num_threads(1)

    env = make_train_env(config, seed)
    try:
        model = build_model(config, seed, env, total)
        log = EpisodeLog(path=paths.log)
        callbacks: list[BaseCallback] = [log]
        if progress_bar:
            callbacks.append(_ProgressBar(trained_steps(config, total)))
        keep = None
        if config.select_every > 0:
            keep = KeepBest(config, config.select_every, config.select_episodes)
            callbacks.append(keep)
        start = time.perf_counter()
        with warnings.catch_warnings():  # SB3's bar is tqdm.rich, which warns it is "experimental"
            warnings.filterwarnings("ignore", message="rich is experimental")
            model.learn(total_timesteps=total, callback=callbacks)
        wall = time.perf_counter() - start
    finally:
        env.close()
    if keep is not None and keep.best_state is not None:
        model.policy.load_state_dict(keep.best_state)

    atomic_write(paths.model, lambda tmp: model.save(tmp))
    log.write(paths.log)
    record = {
        "config": asdict(config),
        "seed": seed,
        "total_timesteps": int(model.num_timesteps),
        "wall_time_s": round(wall, 3),
        "steps_per_s": round(model.num_timesteps / wall, 1),
        "episodes": len(log.rows),
        "final_mean_reward_100": log.rows[-1]["mean_reward_100"] if log.rows else None,
        "selection": None
        if keep is None
        else {
            "every": config.select_every,
            "episodes": config.select_episodes,
            "seed": SELECTION_SEED,
            "best_step": keep.best_step,
            "best_score": keep.best_score,
            "history": keep.history,
        },
        "machine": {
            "processor": platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
    }
    atomic_write_text(paths.record, json.dumps(record, indent=2) + "\n")
    return TrainResult(
        model_path=paths.model,
        log_path=paths.log,
        record_path=paths.record,
        config=config,
        seed=seed,
        total_timesteps=int(model.num_timesteps),
        wall_time_s=wall,
        steps_per_s=model.num_timesteps / wall,
    )
