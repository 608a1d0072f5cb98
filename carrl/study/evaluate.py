"""The study's evaluation: every network at the paper's CartPole protocol, as one table.

Per network of a study run (``<run>/seed_NN/cartpole_dqn.zip``), ``evaluate_network`` runs the
paper's protocol with ``carrl.experiments.sweep.sweep`` (Fast-Lin bounds, L_inf ball, seeds 0-4 x
100 episodes per point, the same episodes and noise draws for every eps and both eps kinds: common
random numbers):

- ``scalar``: no perturbation and uniform noise ``sigma = 0.25`` on all four observations, each at
  eps 0 (the nominal DQN) and CARRL's eps in ``EVAL_EPS``, the same eps on every observation;
- ``scaled`` (the paper's contribution ii, a per-dimension eps): ``eps * eps_scale`` under the
  same noise, ``eps_scale`` proportional to each observation's standard deviation over the
  network's own nominal validation episodes, normalised to mean 1 (so the four radii average to
  the scalar eps; ``observation_scale``).

It also measures the network's diagnosis where CARRL acts: on the observations of noisy
validation episodes, the action sensitivities, their asymmetry and the action gap
(``carrl.study.diagnosis``), and how often CARRL at the paper's eps switches the greedy action, and
towards which action. Nothing here chooses anything: the selection rule ran before
(``python -m carrl.study select``), on validation seeds.

Run folder outputs (``evaluate_networks``; resumable: a network is skipped when its archive, the
protocol and the package code are those of its stored evaluation)::

    seed_NN/evaluation.parquet     every episode's reward (per network) seed_NN/evaluation.json
    protocol, digests, eps_scale, diagnosis under noise evaluation_episodes.parquet    every
    network's episodes (``seed`` = the training seed) evaluation.csv                 the per-network
    results table (``carrl.study.distribution``'s input) evaluation.json                protocol,
    per-network records, the code that ran weights.npz                    every network's layers (2
    x 4), to verify without the archives

``python -m carrl.study export`` ships the last four next to the study records (``STUDY_DATA``);
``carrl.study.results`` recomputes any part of the shipped numbers from the shipped weights.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn
from tqdm.auto import tqdm

from carrl.certify.network import linear_relu_layers, q_network
from carrl.domains.cartpole.env import CARTPOLE_MAX_STEPS, CARTPOLE_NOISE_SIGMA, OBS_NAMES
from carrl.experiments.cache import weights_digest
from carrl.experiments.compare import TIES_COLUMN
from carrl.experiments.seeds import EVALUATION_SEEDS, VALIDATION_SEEDS, check_seeds
from carrl.experiments.stats import summarize
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.io import (
    PACKAGE_ROOT,
    atomic_write,
    atomic_write_text,
    sha256_file,
    source_digest,
)
from carrl.models import load_model
from carrl.study.diagnosis import carrl_switches, diagnose, noisy_states, nominal_states
from carrl.study.distribution import POINT_COLUMNS, RESULT_COLUMNS

__all__ = [
    "EPISODE_COLUMNS",
    "EVAL_EPS",
    "EVAL_RECORDS",
    "PAPER_EPS",
    "STUDY_DATA",
    "EvalProtocol",
    "evaluate_network",
    "evaluate_networks",
    "network_columns",
    "network_from_weights",
    "observation_scale",
    "point_table",
    "results_table",
    "weights_arrays",
]

EVAL_EPS = (0.005, 0.01, 0.02, 0.05, 0.1)
"""CARRL's eps values of the study (eps 0, the nominal DQN, is always added)."""
PAPER_EPS = 0.05
"""The paper's CartPole eps (its 180 under noise)."""
STUDY_DATA = PACKAGE_ROOT / "data" / "cartpole_study"
"""The shipped study records (package data)."""
EVAL_RECORDS = ("evaluation.csv", "evaluation.json", "evaluation_episodes.parquet",
                "weights.npz")
"""The evaluation's files that ship with the study records."""
EPISODE_COLUMNS = ("seed", "perturbation", "magnitude", "eps_kind", "eps", "eval_seed",
                   "episode", "reward")
DIAGNOSIS_EPISODES = 20  # validation episodes per seed for the noisy-state diagnosis and scale
N_BOOT = 1000  # bootstrap replicates of every point's interval (seeded, per network)


@dataclass(frozen=True)
class EvalProtocol:
    """The evaluation grid of every network (defaults: the paper's protocol)."""

    eps: tuple[float, ...] = EVAL_EPS
    sigma: float = CARTPOLE_NOISE_SIGMA
    seeds: tuple[int, ...] = EVALUATION_SEEDS
    episodes: int = 100
    method: str = "fast-lin"
    scale_seeds: tuple[int, ...] = VALIDATION_SEEDS
    scale_episodes: int = DIAGNOSIS_EPISODES

    def __post_init__(self) -> None:
        eps = tuple(float(e) for e in self.eps)
        if not eps or list(eps) != sorted(set(eps)) or eps[0] <= 0:
            raise ValueError(f"eps must be positive, sorted and distinct, got {self.eps}")
        object.__setattr__(self, "eps", eps)
        if isinstance(self.sigma, bool) or not isinstance(self.sigma, int | float) or \
                not self.sigma > 0:
            raise ValueError(f"sigma must be a positive number, got {self.sigma!r}")
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "scale_seeds", check_seeds(self.scale_seeds))
        for name in ("episodes", "scale_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")

    @property
    def grid(self) -> tuple[float, ...]:
        """eps 0 (the nominal DQN) and CARRL's eps values."""
        return (0.0, *self.eps)

    def sweep_configs(self, model: Any, eps_scale: Sequence[float]) -> dict[str, SweepConfig]:
        """The two sweeps of one network: ``scalar`` (nominal and noise) and ``scaled``.

        :param model: the network (anything ``SweepConfig`` accepts).
        :param eps_scale: its per-dimension eps shape (``observation_scale``).
        """
        common = {"seeds": self.seeds, "episodes": self.episodes, "method": self.method}
        return {
            "scalar": SweepConfig(model, "cartpole", eps=self.grid,
                                  perturbations={"none": [0.0], "uniform": [self.sigma]},
                                  **common),
            "scaled": SweepConfig(model, "cartpole", eps=self.grid,
                                  perturbations={"uniform": [self.sigma]},
                                  eps_scale=tuple(float(v) for v in eps_scale), **common),
        }

    def record(self) -> dict[str, Any]:
        """The protocol as JSON data."""
        return json.loads(json.dumps(asdict(self)))


def observation_scale(net: Any, seeds: Sequence[int] = VALIDATION_SEEDS,
                      episodes_per_seed: int = DIAGNOSIS_EPISODES) -> tuple[list[float],
                                                                           list[float]]:
    """Per-observation standard deviation over the network's nominal validation episodes and
    ``eps_scale`` = that over its mean (mean 1): the per-dimension eps's shape.

    ``ValueError`` when every observation is constant (no scale to follow).

    :param net: the CartPole network (anything ``q_network`` accepts).
    :param seeds: the validation seeds.
    :param episodes_per_seed: episodes per seed.
    :return: ``(std, eps_scale)``, one value per observation each.
    """
    states = nominal_states(net, seeds, episodes_per_seed).astype(np.float64)
    std = states.std(axis=0)
    if not np.all(np.isfinite(std)) or std.mean() <= 0:
        raise ValueError(f"observations have no spread to scale eps by: std {std.tolist()}")
    return [float(v) for v in std], [float(v) for v in std / std.mean()]


def _episode_rows(df: pd.DataFrame, eps_kind: str, seed: int, ties: bool) -> pd.DataFrame:
    out = pd.DataFrame({
        "seed": seed,
        "perturbation": df["perturbation"].astype(str),
        "magnitude": df["magnitude"].astype(np.float64),
        "eps_kind": eps_kind,
        "eps": df["eps"].astype(np.float64),
        "eval_seed": df["seed"].astype(np.int64),
        "episode": df["episode"].astype(np.int64),
        "reward": df["reward"].round().astype(np.int64),
    })
    if not np.array_equal(out["reward"].to_numpy(), df["reward"].to_numpy()):
        raise ValueError("CartPole rewards must be whole numbers of steps")
    if ties:
        out[TIES_COLUMN] = df[TIES_COLUMN].to_numpy(np.int64)
    return out


def run_protocol(net: Any, protocol: EvalProtocol, eps_scale: Sequence[float], seed: int,
                 n_jobs: int = 1, ties: bool = False) -> pd.DataFrame:
    """Every episode of ``protocol`` for one network (``EPISODE_COLUMNS``), both eps kinds.

    :param net: the network.
    :param protocol: the evaluation grid.
    :param eps_scale: the network's per-dimension eps shape (``observation_scale``).
    :param seed: the network's training seed (the rows' ``seed``).
    :param n_jobs: joblib workers for the sweeps.
    :param ties: also the sweeps' near-tie counts (``carrl.experiments.compare.TIES_COLUMN``), for
                 checks.
    """
    frames = [
        _episode_rows(sweep(config, cache=False, progress=False, n_jobs=n_jobs), kind, seed,
                      ties)
        for kind, config in protocol.sweep_configs(net, eps_scale).items()
    ]
    return pd.concat(frames, ignore_index=True)


def noisy_diagnosis(net: Any, protocol: EvalProtocol) -> dict[str, Any]:
    """Diagnosis on the observations of noisy validation episodes, and CARRL's switches there.

    :param net: the network.
    :param protocol: the grid (its ``sigma``, ``scale_seeds``, ``scale_episodes``).
    """
    states = noisy_states(net, protocol.sigma, protocol.scale_seeds, protocol.scale_episodes)
    result = diagnose(net, states)
    return {**result, **carrl_switches(net, states, PAPER_EPS, result["sensitivity"])}


def evaluate_network(model_path: str | os.PathLike[str], seed: int,
                     protocol: EvalProtocol = EvalProtocol(),
                     n_jobs: int = 1) -> tuple[pd.DataFrame, dict[str, Any]]:
    """One network at ``protocol``: its episode rows and its record (digests, scale, diagnosis).

    :param model_path: the network's SB3 archive.
    :param seed: the network's training seed (the rows' ``seed``).
    :param protocol: the evaluation grid.
    :param n_jobs: joblib workers for the sweeps.
    """
    torch.set_num_threads(1)
    model = load_model(model_path)
    net = q_network(model)
    std, scale = observation_scale(net, protocol.scale_seeds, protocol.scale_episodes)
    rows = run_protocol(net, protocol, scale, seed, n_jobs)
    record = {
        "seed": int(seed),
        "protocol": protocol.record(),
        "model_sha256": sha256_file(model_path),
        "weights_sha256": weights_digest(net),
        "source_sha256": source_digest(),
        "obs_std": std,
        "eps_scale": scale,
        "diagnosis_noisy": noisy_diagnosis(net, protocol),
    }
    return rows, record


def point_table(rows: pd.DataFrame, n_boot: int = N_BOOT) -> pd.DataFrame:
    """One network's points: mean reward with a 95 % bootstrap interval, share balanced.

    Bootstrapped per network (``default_rng(0)``), so a network's numbers do not depend on which
    other networks the table holds.

    :param rows: one network's episode rows (``EPISODE_COLUMNS``).
    :param n_boot: bootstrap replicates.
    """
    seeds = rows["seed"].unique()
    if len(seeds) != 1:
        raise ValueError(f"point_table takes one network's rows, got seeds {sorted(seeds)}")
    frame = rows.assign(balanced=(rows["reward"] >= CARTPOLE_MAX_STEPS).astype(np.float64))
    by = ["perturbation", "magnitude", "eps_kind", "eps"]
    summary = summarize(frame, by=by, metrics=("reward", "balanced"), n_boot=n_boot, seed=0)
    summary.insert(0, "seed", int(seeds[0]))
    summary = summary.rename(columns={"balanced_mean": "balanced"})
    return summary[["seed", "perturbation", "magnitude", "eps_kind", "eps", "n", "reward_mean",
                    "reward_lo", "reward_hi", "balanced"]]


def network_columns(record: Mapping[str, Any], validation: Mapping[str, Any],
                    threshold: float, selected_seed: int | None) -> dict[str, Any]:
    """The per-network constants of the results table: validation, both diagnoses, eps_scale.

    :param record: the network's evaluation record.
    :param validation: its row of ``networks.csv``.
    :param threshold: the clean validation reward that makes a network eligible.
    :param selected_seed: the selected network's seed (None: none selected).
    """
    noisy = record["diagnosis_noisy"]
    out = {
        "validation_clean": float(validation["clean"]),
        "validation_noisy": float(validation["noisy"]),
        "eligible": bool(float(validation["clean"]) >= threshold),
        "selected": bool(selected_seed is not None and int(record["seed"]) == selected_seed),
        "sensitivity_0": float(validation["sensitivity_0"]),
        "sensitivity_1": float(validation["sensitivity_1"]),
        "asymmetry": float(validation["asymmetry"]),
        "action_gap": float(validation["action_gap"]),
        "sensitivity_noisy_0": float(noisy["sensitivity"][0]),
        "sensitivity_noisy_1": float(noisy["sensitivity"][1]),
        "asymmetry_noisy": float(noisy["asymmetry"]),
        "action_gap_noisy": float(noisy["action_gap"]),
        "switch_rate": float(noisy["switch_rate"]),
        "switch_to_less_sensitive": float(noisy["switch_to_less_sensitive"]),
    }
    for name, value in zip(OBS_NAMES, record["eps_scale"], strict=True):
        out[f"eps_scale_{name}"] = float(value)
    return out


def results_table(episodes: pd.DataFrame, records: Mapping[int, Mapping[str, Any]],
                  validation: pd.DataFrame, threshold: float,
                  selected_seed: int | None) -> pd.DataFrame:
    """The per-network results table: ``RESULT_COLUMNS``, ``POINT_COLUMNS`` and network columns.

    :param episodes: every network's episode rows.
    :param records: each network's evaluation record by seed.
    :param validation: the study's ``networks.csv`` (one row per seed).
    :param threshold: the clean validation reward that makes a network eligible.
    :param selected_seed: the selected network's seed (None: none selected).
    """
    by_seed = validation.set_index("seed")
    frames = []
    for seed, rows in episodes.groupby("seed", sort=True):
        if int(seed) not in records or int(seed) not in by_seed.index:
            raise ValueError(f"network {seed} lacks its evaluation record or validation row")
        points = point_table(rows)
        columns = network_columns(records[int(seed)], by_seed.loc[int(seed)].to_dict(),
                                  threshold, selected_seed)
        frames.append(points.assign(**columns))
    table = pd.concat(frames, ignore_index=True)
    missing = [c for c in (*RESULT_COLUMNS, *POINT_COLUMNS) if c not in table.columns]
    if missing:  # pragma: no cover - a guard on this module's own columns
        raise AssertionError(f"results table lacks {missing}")
    return table


def weights_arrays(nets: Mapping[int, Any]) -> dict[str, np.ndarray]:
    """``{"seed_NN/w0": W, "seed_NN/b0": b, ...}``: every network's layers, for ``weights.npz``.

    :param nets: the networks by training seed.
    """
    out = {}
    for seed, net in sorted(nets.items()):
        for i, (w, b) in enumerate(linear_relu_layers(net)):
            out[f"seed_{int(seed):02d}/w{i}"] = w.detach().cpu().numpy().copy()
            out[f"seed_{int(seed):02d}/b{i}"] = b.detach().cpu().numpy().copy()
    return out


def network_from_weights(arrays: Mapping[str, np.ndarray], seed: int) -> nn.Sequential:
    """The ``nn.Sequential`` (Linear / ReLU) of network ``seed`` from ``weights_arrays`` output.

    :param arrays: ``weights_arrays`` output (e.g. the loaded ``weights.npz``).
    :param seed: the network's training seed.
    """
    prefix = f"seed_{int(seed):02d}/"
    n_layers = sum(1 for key in arrays if key.startswith(prefix + "w"))
    if n_layers == 0:
        raise ValueError(f"no weights of network {seed}; have "
                         f"{sorted({key.split('/')[0] for key in arrays})}")
    modules: list[nn.Module] = []
    for i in range(n_layers):
        w = torch.as_tensor(np.asarray(arrays[f"{prefix}w{i}"]))
        b = torch.as_tensor(np.asarray(arrays[f"{prefix}b{i}"]))
        layer = nn.Linear(w.shape[1], w.shape[0]).to(w.dtype)
        with torch.no_grad():
            layer.weight.copy_(w)
            layer.bias.copy_(b)
        modules += [layer, nn.ReLU()]
    return nn.Sequential(*modules[:-1])


def code_version() -> dict[str, Any]:
    """The package's source digest and, in a git checkout, its commit and whether ``carrl/``
    differs from it (an evaluation from uncommitted code says so)."""
    out: dict[str, Any] = {"source_sha256": source_digest(), "git_commit": None,
                           "git_dirty": None}
    try:
        root = PACKAGE_ROOT.parent
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], check=True,
                                capture_output=True, text=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                 "carrl"], check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return out
    return {**out, "git_commit": commit, "git_dirty": bool(status.strip())}


def _stored(folder: Path, model: Path, protocol: EvalProtocol) -> tuple[pd.DataFrame, dict] | None:
    """The network's stored evaluation if it is of this archive, protocol and code."""
    record_path, rows_path = folder / "evaluation.json", folder / "evaluation.parquet"
    if not record_path.is_file() or not rows_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return None  # unreadable: evaluated again
    if not isinstance(record, dict) or (record.get("protocol") != protocol.record()
            or record.get("model_sha256") != sha256_file(model)
            or record.get("source_sha256") != source_digest()):
        return None
    return pd.read_parquet(rows_path), record


def evaluate_networks(run_dir: str | os.PathLike[str], protocol: EvalProtocol = EvalProtocol(),
                      n_jobs: int = 1, progress: bool = True,
                      seeds: Sequence[int] | None = None) -> pd.DataFrame:
    """Evaluate every validated network of a study run (or ``seeds``); write the run's outputs.

    Needs ``networks.csv`` (``python -m carrl.study validate``); uses ``selection.json`` when
    present to mark the selected network. Networks already evaluated with this archive, protocol
    and code are read back, not rerun. Returns the results table.

    :param run_dir: the study run's folder.
    :param protocol: the evaluation grid.
    :param n_jobs: joblib workers for the sweeps.
    :param progress: show a progress bar.
    :param seeds: the networks to evaluate (default every validated one).
    """
    run = Path(run_dir)
    study = json.loads((run / "study.json").read_text()) if (run / "study.json").is_file() \
        else None
    validation_path = run / "networks.csv"
    if study is None or not validation_path.is_file():
        raise ValueError(f"{run} has no validated study (study.json, networks.csv); run "
                         "`python -m carrl.study train` and `validate` first")
    stem = study["config"]["stem"]
    validation = pd.read_csv(validation_path)
    selection_path = run / "selection.json"
    selection = json.loads(selection_path.read_text()) if selection_path.is_file() else {}
    from_study = [int(s) for s in validation["seed"]]
    todo = from_study if seeds is None else [int(s) for s in seeds]
    unknown = sorted(set(todo) - set(from_study))
    if unknown:
        raise ValueError(f"networks {unknown} are not validated in {run}")
    frames, records, nets = [], {}, {}
    for seed in tqdm(todo, desc="evaluate", unit="net", disable=not progress):
        folder = run / f"seed_{seed:02d}"
        model = folder / f"{stem}.zip"
        stored = _stored(folder, model, protocol)
        if stored is None:
            rows, record = evaluate_network(model, seed, protocol, n_jobs)
            atomic_write(folder / "evaluation.parquet",
                         lambda tmp, r=rows: r.to_parquet(tmp, index=False))
            atomic_write_text(folder / "evaluation.json", json.dumps(record, indent=1) + "\n")
        else:
            rows, record = stored
        frames.append(rows)
        records[seed] = record
        nets[seed] = q_network(load_model(model))
    episodes = pd.concat(frames, ignore_index=True)
    table = results_table(episodes, records, validation,
                          float(selection.get("threshold", 195.0)), selection.get("selected_seed"))
    summary = {
        "protocol": protocol.record(),
        "config": study["config"],
        "selection": selection or None,
        "code": code_version(),
        "networks": {str(seed): records[seed] for seed in todo},
        "files": {"episodes": "evaluation_episodes.parquet", "table": "evaluation.csv",
                  "weights": "weights.npz"},
    }
    atomic_write(run / "evaluation_episodes.parquet",
                 lambda tmp: episodes.to_parquet(tmp, index=False, compression="zstd"))
    atomic_write_text(run / "evaluation.csv", table.to_csv(index=False))
    atomic_write(run / "weights.npz", lambda tmp: _save_npz(tmp, weights_arrays(nets)))
    atomic_write_text(run / "evaluation.json", json.dumps(summary, indent=1) + "\n")
    return table


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    with open(path, "wb") as handle:  # a file object: np.savez would append ".npz" to a name
        np.savez_compressed(handle, **arrays)


def protocol_from_record(record: Mapping[str, Any]) -> EvalProtocol:
    """The ``EvalProtocol`` stored in an evaluation record.

    :param record: the record's ``protocol`` entry (``EvalProtocol.record``).
    """
    fields = dict(record)
    for key in ("eps", "seeds", "scale_seeds"):
        fields[key] = tuple(fields[key])
    return EvalProtocol(**fields)


def subset(protocol: EvalProtocol, seeds: Sequence[int], episodes: int) -> EvalProtocol:
    """The same protocol on fewer evaluation seeds / episodes (a verification subset).

    :param protocol: the full protocol.
    :param seeds: evaluation seeds, a subset of its own.
    :param episodes: episodes per seed, ``1 .. protocol.episodes``.
    """
    if not set(seeds) <= set(protocol.seeds) or not 1 <= episodes <= protocol.episodes:
        raise ValueError(f"a subset needs seeds within {protocol.seeds} and 1..."
                         f"{protocol.episodes} episodes, got {list(seeds)}, {episodes}")
    return replace(protocol, seeds=tuple(int(s) for s in seeds), episodes=int(episodes))
