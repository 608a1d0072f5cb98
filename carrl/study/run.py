"""The CartPole study: many networks of one config, validated, diagnosed, one selected by rule.

One 2 x 4 DQN cannot say whether CARRL's CartPole effect is real, typical or luck, so the study
trains N networks (training seeds) of the chosen config into a run folder (never into
``models/``), validates each on held-out seeds and measures its diagnosis, and picks the network
to ship by a rule fixed before any CARRL result is seen (``SELECTION_RULE``). Shipping is its
own explicit command.

Run folder layout::

    <run>/study.json                      the config and what it came from
    <run>/seed_NN/cartpole_dqn.zip        the network (+ _training_log.csv, _training.json)
    <run>/seed_NN/validation.json         clean / noisy validation rewards, diagnosis
    <run>/networks.csv                    one row per network (validation + diagnosis)
    <run>/selection.json                  the rule, the eligible networks, the selected one
    <run>/evaluation.csv, ...             every network at the paper's protocol (``evaluate``,
                                          ``carrl.study.evaluate``)

CLI::

    python -m carrl.study train --run-dir DIR [--search search.json] [--seeds 0-23] [--workers 2]
    python -m carrl.study validate --run-dir DIR
    python -m carrl.study select --run-dir DIR
    python -m carrl.study evaluate --run-dir DIR [--jobs 2] [--seeds 0-23]
    python -m carrl.study summarize TABLE.csv|parquet [--out summary.json]
    python -m carrl.study ship --run-dir DIR --to FOLDER [--force]
    python -m carrl.study export --run-dir DIR [--to carrl/data/cartpole_study]

Every step resumes: networks (and validations, evaluations) already in the folder are skipped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from stable_baselines3 import DQN
from tqdm.auto import tqdm

from carrl.domains.cartpole.env import CARTPOLE_NOISE_SIGMA
from carrl.experiments.seeds import VALIDATION_SEEDS
from carrl.io import atomic_write, atomic_write_text, ensure_writable, sha256_file
from carrl.study.diagnosis import diagnose, nominal_states
from carrl.study.distribution import distribution_summary, per_network
from carrl.study.evaluate import EVAL_RECORDS, STUDY_DATA, EvalProtocol, evaluate_networks
from carrl.training.train import TrainConfig, get_config, train
from carrl.training.tuning import config_from_params
from carrl.training.validation import validation_rewards

__all__ = [
    "CLEAN_THRESHOLD",
    "DATA_DIR",
    "distribution_table",
    "export_records",
    "SELECTION_RULE",
    "load_study_config",
    "main",
    "network_table",
    "parse_seeds",
    "select_network",
    "selection_rule",
    "ship",
    "study_config",
    "train_networks",
    "validate_network",
    "validate_networks",
]

CLEAN_THRESHOLD = 195.0
DATA_DIR = STUDY_DATA
"""The shipped study record (search, per-network validation, selection, evaluation)."""
RECORDS = ("study.json", "networks.csv", "selection.json")


def selection_rule(threshold: float = CLEAN_THRESHOLD) -> str:
    """The selection rule in words (what ``select_network`` does), for records and cards.

    :param threshold: the clean validation reward a network needs to be eligible.
    """
    return (
        "Among the networks whose clean greedy mean reward on the validation seeds "
        f"{list(VALIDATION_SEEDS)} is >= {threshold:g}, the one with the median mean reward "
        f"under uniform noise sigma = {CARTPOLE_NOISE_SIGMA:g} on all four observations (same "
        "seeds and episodes); with an even number of eligible networks, the lower of the two "
        "middle ones; ties broken by the smaller training seed. Fixed before any CARRL result and "
        "without the evaluation seeds 0-4."
    )


SELECTION_RULE = selection_rule()


def parse_seeds(text: str) -> list[int]:
    """``"0-23"``, ``"0,3,5"`` or ``"0-3,8"`` to a sorted list of distinct non-negative seeds.

    :param text: the seeds as text.
    """
    seeds: set[int] = set()
    try:
        for part in str(text).split(","):
            lo, _, hi = part.strip().partition("-")
            first, last = int(lo), int(hi) if hi else int(lo)
            if first < 0 or last < first:
                raise ValueError
            seeds.update(range(first, last + 1))
    except ValueError as error:
        raise ValueError(f"seeds must look like '0-23' or '0,3,5', got {text!r}") from error
    return sorted(seeds)


def study_config(search: str | os.PathLike[str] | None = None,
                 name: str = "cartpole") -> tuple[TrainConfig, dict[str, Any]]:
    """The config to train and where it came from.

    :param search: a search record (``python -m carrl.training.tuning export``): its best trial's
        hyperparameters on the base config, trained for the search's steps per run.
    :param name: without ``search``, the named config of ``carrl.training.train.CONFIGS``.
    """
    if search is None:
        return get_config(name), {"config": name}
    path = Path(search)
    record = json.loads(path.read_text())
    best = record.get("best")
    if not best:
        raise ValueError(f"{path} has no completed best trial")
    settings = record["settings"]
    config = replace(
        config_from_params(best["params"], settings["base"], settings["steps"]),
        select_every=settings["select_every"], select_episodes=settings["select_episodes"],
        notes=(
            "gymnasium CartPole-v1 with the paper's 200-step limit, the paper's 2 x 4 network; "
            "DQN hyperparameters from the Bayesian-optimisation search (optuna TPE, "
            f"carrl.training.tuning): trial {best['number']} of {len(record.get('trials', []))}, "
            f"objective {best['value']:.1f} (mean greedy validation reward over its training "
            f"seeds). The best of the checkpoints scored every {settings['select_every']} steps "
            f"({settings['select_episodes']} held-out episodes) is kept."
        ),
    )
    # The file's name and digest identify the search record (its folder is this machine's).
    return config, {"search": path.name, "sha256": sha256_file(path), "trial": best["number"],
                    "value": best["value"]}


def _seed_dir(run_dir: Path, seed: int) -> Path:
    return run_dir / f"seed_{seed:02d}"


def _trained(folder: Path, config: TrainConfig) -> bool:
    return (folder / f"{config.stem}.zip").is_file() and (
        folder / f"{config.stem}_training.json").is_file()


def load_study_config(run_dir: str | os.PathLike[str]) -> TrainConfig:
    """The ``TrainConfig`` recorded in ``<run_dir>/study.json``.

    :param run_dir: the study run's folder.
    """
    path = Path(run_dir) / "study.json"
    if not path.is_file():
        raise ValueError(f"no study at {run_dir} (missing study.json; run `train` first)")
    record = json.loads(path.read_text())["config"]
    record["net_arch"] = tuple(record["net_arch"])
    return TrainConfig(**record)


def _train_seed(config: TrainConfig, seed: int, folder: str) -> dict[str, Any]:
    result = train(config, seed=seed, out=folder)
    return {"seed": seed, "wall_time_s": result.wall_time_s, "steps_per_s": result.steps_per_s}


def train_networks(
    config: TrainConfig, seeds: Sequence[int], run_dir: str | os.PathLike[str],
    workers: int = 1, source: Mapping[str, Any] | None = None, progress: bool = True,
) -> list[dict[str, Any]]:
    """Train ``config`` once per seed into ``<run_dir>/seed_NN/``, ``workers`` processes at once.

    Seeds already trained there are skipped; a run folder holds one config only (``ValueError``
    if ``study.json`` records another). Returns the new runs' seed, wall time and steps/s.

    :param config: the training config.
    :param seeds: distinct non-negative training seeds.
    :param run_dir: the study run's folder.
    :param workers: training processes, >= 1.
    :param source: where the config came from (``study_config``), recorded in ``study.json``.
    :param progress: show a progress bar.
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    seeds = [int(s) for s in seeds]
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct non-negative ints, got {seeds}")
    run = ensure_writable(run_dir)
    record_path = run / "study.json"
    config_record = json.loads(json.dumps(asdict(config)))
    if record_path.is_file():
        stored = json.loads(record_path.read_text())
        if stored["config"] != config_record:
            raise ValueError(f"{run} holds networks of another config; use a new --run-dir")
        seeds_done = sorted(set(stored["seeds"]) | set(seeds))
    else:
        seeds_done = sorted(seeds)
    atomic_write_text(record_path, json.dumps(
        {"config": config_record, "source": dict(source or {}), "seeds": seeds_done,
         "selection_rule": SELECTION_RULE}, indent=1) + "\n")
    todo = [s for s in seeds if not _trained(_seed_dir(run, s), config)]
    results: list[dict[str, Any]] = []
    context = multiprocessing.get_context("spawn")
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc="train", unit="net",
               disable=not progress)
    with bar, ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {pool.submit(_train_seed, config, s, str(_seed_dir(run, s))): s for s in todo}
        for future in as_completed(futures):
            results.append(future.result())
            bar.update(1)
            bar.set_postfix(seed=futures[future], refresh=False)
    return sorted(results, key=lambda r: r["seed"])


def _stats(rewards: np.ndarray, seed: int = 0, n_boot: int = 1000) -> dict[str, Any]:
    """Mean, 95 % percentile-bootstrap interval, share balanced to the cap."""
    rng = np.random.default_rng(seed)
    boot = rewards[rng.integers(0, len(rewards), size=(n_boot, len(rewards)))].mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"mean": float(rewards.mean()), "ci95": [float(lo), float(hi)], "n": len(rewards),
            "balanced": float(np.mean(rewards >= 200))}


def validate_network(model_path: str | os.PathLike[str], episodes_per_seed: int = 100,
                     diagnosis_episodes: int = 20) -> dict[str, Any]:
    """Clean and noisy validation rewards of one network and its diagnosis (no CARRL).

    :param model_path: the network's SB3 archive.
    :param episodes_per_seed: validation episodes per seed for the rewards.
    :param diagnosis_episodes: validation episodes per seed for the diagnosis's nominal states.
    """
    model = DQN.load(model_path, device="cpu")
    rewards = validation_rewards(model, (0.0, CARTPOLE_NOISE_SIGMA), VALIDATION_SEEDS,
                                 episodes_per_seed)
    states = nominal_states(model, VALIDATION_SEEDS, diagnosis_episodes)
    return {
        "model": str(model_path),
        "sha256": sha256_file(model_path),
        "seeds": list(VALIDATION_SEEDS),
        "episodes_per_seed": int(episodes_per_seed),
        "clean": _stats(rewards[0.0]),
        "noisy": {"sigma": CARTPOLE_NOISE_SIGMA, **_stats(rewards[CARTPOLE_NOISE_SIGMA])},
        "diagnosis": {**diagnose(model, states), "episodes_per_seed": diagnosis_episodes},
    }


def validate_networks(run_dir: str | os.PathLike[str], episodes_per_seed: int = 100,
                      progress: bool = True) -> pd.DataFrame:
    """Validate every trained network of the run (skipping those done); write ``networks.csv``.

    :param run_dir: the study run's folder.
    :param episodes_per_seed: validation episodes per seed.
    :param progress: show a progress bar.
    """
    run = Path(run_dir)
    config = load_study_config(run)
    seeds = json.loads((run / "study.json").read_text())["seeds"]
    for seed in tqdm(seeds, desc="validate", unit="net", disable=not progress):
        folder = _seed_dir(run, seed)
        target = folder / "validation.json"
        model = folder / f"{config.stem}.zip"
        if not _trained(folder, config):
            continue
        if target.is_file():
            done = json.loads(target.read_text())
            if done["sha256"] == sha256_file(model) and done["episodes_per_seed"] == \
                    episodes_per_seed:
                continue
        result = validate_network(model, episodes_per_seed)
        atomic_write_text(target, json.dumps(result, indent=1) + "\n")
    table = network_table(run)
    atomic_write_text(run / "networks.csv", table.to_csv(index=False))
    return table


def network_table(run_dir: str | os.PathLike[str]) -> pd.DataFrame:
    """One row per validated network: training record, clean / noisy rewards, diagnosis.

    :param run_dir: the study run's folder.
    """
    run = Path(run_dir)
    config = load_study_config(run)
    rows = []
    for path in sorted(run.glob("seed_*/validation.json")):
        result = json.loads(path.read_text())
        record = json.loads((path.parent / f"{config.stem}_training.json").read_text())
        diag = result["diagnosis"]
        rows.append({
            "seed": record["seed"],
            "validation_episodes": result["episodes_per_seed"],
            "clean": result["clean"]["mean"],
            "clean_lo": result["clean"]["ci95"][0],
            "clean_hi": result["clean"]["ci95"][1],
            "noisy": result["noisy"]["mean"],
            "noisy_lo": result["noisy"]["ci95"][0],
            "noisy_hi": result["noisy"]["ci95"][1],
            "sensitivity_0": diag["sensitivity"][0],
            "sensitivity_1": diag["sensitivity"][1],
            "sensitivity_ratio": diag["sensitivity_ratio"],
            "asymmetry": diag["asymmetry"],
            "action_gap": diag["action_gap"],
            "share_action_0": diag["action_share"][0],
            "best_step": (record.get("selection") or {}).get("best_step"),
            "train_reward_100": record.get("final_mean_reward_100"),
            "wall_time_s": record["wall_time_s"],
        })
    if not rows:
        raise ValueError(f"no validated networks in {run}; run `validate` first")
    return pd.DataFrame(rows).sort_values("seed", ignore_index=True)


def select_network(networks: pd.DataFrame, threshold: float = CLEAN_THRESHOLD,
                   clean: str = "clean", noisy: str = "noisy") -> dict[str, Any]:
    """Apply ``SELECTION_RULE`` to a per-network table (columns ``seed``, ``clean``, ``noisy``).

    Returns the selected seed, the eligible seeds ordered by noisy reward, and the selected
    network's rank among all networks by noisy reward. ``ValueError`` if none is eligible.

    :param networks: the per-network table (``network_table``).
    :param threshold: the clean reward a network needs to be eligible.
    :param clean: the clean reward's column.
    :param noisy: the noisy reward's column.
    """
    for column in ("seed", clean, noisy):
        if column not in networks.columns:
            raise ValueError(f"networks table lacks column {column!r}")
    table = networks[["seed", clean, noisy]].astype({clean: float, noisy: float})
    if table[[clean, noisy]].isna().any().any():
        raise ValueError("networks table has missing clean / noisy rewards")
    eligible = table[table[clean] >= threshold].sort_values([noisy, "seed"], ignore_index=True)
    if eligible.empty:
        raise ValueError(
            f"no network reaches clean reward >= {threshold:g} (best "
            f"{table[clean].max():.1f}); the rule selects none"
        )
    chosen = eligible.iloc[(len(eligible) - 1) // 2]
    by_noisy = table.sort_values([noisy, "seed"], ignore_index=True)
    rank = int(np.flatnonzero(by_noisy["seed"].to_numpy() == chosen["seed"])[0])
    return {
        "rule": selection_rule(threshold),
        "threshold": float(threshold),
        "selected_seed": int(chosen["seed"]),
        "selected": {"clean": float(chosen[clean]), "noisy": float(chosen[noisy])},
        "eligible_seeds": [int(s) for s in eligible["seed"]],
        "n_networks": int(len(table)),
        "noisy_rank": rank,  # 0 = the lowest noisy reward of all networks
    }


def ship(run_dir: str | os.PathLike[str], to: str | os.PathLike[str], seed: int | None = None,
         force: bool = False) -> list[Path]:
    """Copy the selected (or ``seed``'s) network files into ``to``; refuse to overwrite unless
    ``force``. Returns the written paths.

    :param run_dir: the study run's folder.
    :param to: the destination folder.
    :param seed: the network's training seed (default the selected one, ``selection.json``).
    :param force: replace existing files.
    """
    run = Path(run_dir)
    config = load_study_config(run)
    if seed is None:
        selection = run / "selection.json"
        if not selection.is_file():
            raise ValueError(f"no selection in {run}; run `select` first or pass --seed")
        seed = int(json.loads(selection.read_text())["selected_seed"])
    folder = _seed_dir(run, seed)
    if not _trained(folder, config):
        raise ValueError(f"network of seed {seed} is not trained in {run}")
    names = [f"{config.stem}{suffix}"
             for suffix in (".zip", "_training.json", "_training_log.csv")]
    target = ensure_writable(to)
    clash = [n for n in names if (target / n).exists()]
    if clash and not force:
        raise FileExistsError(f"{target} already has {clash}; pass --force to replace them")
    return [atomic_write(target / name, lambda tmp, n=name: shutil.copyfile(folder / n, tmp))
            for name in names]


def export_records(run_dir: str | os.PathLike[str],
                   to: str | os.PathLike[str] = DATA_DIR) -> list[Path]:
    """Copy the run's records (``RECORDS``, and ``EVAL_RECORDS`` once evaluated) into ``to``
    (default: the shipped ``DATA_DIR``).

    ``ValueError`` naming what is missing: run ``train``, ``validate`` and ``select`` first; the
    evaluation's files go all together or not at all.

    :param run_dir: the study run's folder.
    :param to: the destination folder.
    """
    run = Path(run_dir)
    missing = [name for name in RECORDS if not (run / name).is_file()]
    if missing:
        raise ValueError(f"{run} lacks {missing}; run train, validate and select first")
    evaluated = [name for name in EVAL_RECORDS if (run / name).is_file()]
    if evaluated and len(evaluated) < len(EVAL_RECORDS):
        raise ValueError(f"{run} has only {evaluated} of the evaluation's {list(EVAL_RECORDS)}; "
                         "rerun `evaluate`")
    target = ensure_writable(to)
    return [atomic_write(target / name, lambda tmp, n=name: shutil.copyfile(run / n, tmp))
            for name in (*RECORDS, *evaluated)]


def distribution_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per network (scalar eps): nominal, noisy, best CARRL and CARRL at 0.05, for printing.

    :param table: the per-network results table (``evaluate_networks``).
    """
    columns = ["seed", "nominal", "noisy", "best_eps", "best_carrl", "carrl_paper",
               "recovery_paper"]
    return per_network(table, "scalar")[columns].round(3)


def _read_table(path: str | os.PathLike[str]) -> pd.DataFrame:
    path = Path(path)
    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    if path.suffix == ".csv":
        return pd.read_csv(path)
    raise ValueError(f"table must be a .csv or .parquet file, got {path}")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m carrl.study train|validate|select|summarize|ship``.

    :param argv: the arguments (default ``sys.argv[1:]``).
    :return: the exit status, 0.
    """
    parser = argparse.ArgumentParser(prog="python -m carrl.study",
                                     description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    commands = {
        "train": "train one network per seed into the run folder",
        "validate": "clean / noisy validation rewards and diagnosis of every network",
        "select": "apply the selection rule, write selection.json",
        "summarize": "distribution summary of a per-network CARRL results table",
        "ship": "copy the selected network into a models folder",
        "evaluate": "every network at the paper's protocol (nominal, noise, CARRL scalar and "
                    "per-dimension eps), the per-network results table",
        "export": "copy the run's records (study, networks, selection, evaluation) into the "
                  "package",
    }
    for name, text in commands.items():
        p = sub.add_parser(name, help=text, description=text)
        if name != "summarize":
            p.add_argument("--run-dir", required=True, help="the study's run folder")
    t = sub.choices["train"]
    t.add_argument("--search", default=None, help="search record JSON (tuning export)")
    t.add_argument("--config", default="cartpole", help="named config if no --search")
    t.add_argument("--seeds", default="0-23", help="training seeds, e.g. 0-23")
    t.add_argument("--workers", type=int, default=1, help="training processes")
    t.add_argument("--steps", type=int, default=None, help="override the config's steps")
    t.add_argument("--no-progress", action="store_true")
    sub.choices["validate"].add_argument("--episodes", type=int, default=100,
                                         help="episodes per validation seed")
    sub.choices["select"].add_argument("--threshold", type=float, default=CLEAN_THRESHOLD)
    e = sub.choices["evaluate"]
    e.add_argument("--jobs", type=int, default=1, help="joblib workers per sweep")
    e.add_argument("--seeds", default=None, help="networks to evaluate (default: all validated)")
    e.add_argument("--episodes", type=int, default=100, help="episodes per evaluation seed")
    e.add_argument("--eval-seeds", default="0-4", help="evaluation seeds (the paper: 0-4)")
    e.add_argument("--no-progress", action="store_true")
    s = sub.choices["summarize"]
    s.add_argument("table", help="per-network results table (.csv or .parquet)")
    s.add_argument("--out", default=None, help="JSON path (default: print)")
    s.add_argument("--paper-eps", type=float, default=0.05)
    sh = sub.choices["ship"]
    sh.add_argument("--to", required=True, help="destination folder (e.g. models)")
    sh.add_argument("--seed", type=int, default=None, help="default: the selected network")
    sh.add_argument("--force", action="store_true", help="replace existing files")
    sub.choices["export"].add_argument("--to", default=str(DATA_DIR),
                                       help="destination folder (default: the shipped records)")
    args = parser.parse_args(argv)
    if args.command == "train":
        config, source = study_config(args.search, args.config)
        if args.steps is not None:
            config = replace(config, total_timesteps=args.steps)
        start = time.perf_counter()
        runs = train_networks(config, parse_seeds(args.seeds), args.run_dir, args.workers,
                              source, progress=not args.no_progress)
        print(json.dumps({"trained": runs, "wall_time_s": time.perf_counter() - start},
                         indent=1))
    elif args.command == "validate":
        table = validate_networks(args.run_dir, args.episodes)
        print(table.to_string(index=False))
    elif args.command == "select":
        result = select_network(network_table(args.run_dir), args.threshold)
        atomic_write_text(Path(args.run_dir) / "selection.json",
                          json.dumps(result, indent=1) + "\n")
        print(json.dumps(result, indent=1))
    elif args.command == "evaluate":
        protocol = EvalProtocol(seeds=tuple(parse_seeds(args.eval_seeds)),
                                episodes=args.episodes)
        seeds = None if args.seeds is None else parse_seeds(args.seeds)
        table = evaluate_networks(args.run_dir, protocol, n_jobs=args.jobs,
                                  progress=not args.no_progress, seeds=seeds)
        print(distribution_table(table).to_string(index=False))
    elif args.command == "summarize":
        summary = distribution_summary(_read_table(args.table), paper_eps=args.paper_eps)
        text = json.dumps(summary, indent=1) + "\n"
        if args.out is None:
            print(text, end="")
        else:
            print(atomic_write_text(args.out, text))
    elif args.command == "export":
        for path in export_records(args.run_dir, args.to):
            print(path)
    else:
        for path in ship(args.run_dir, args.to, args.seed, args.force):
            print(path)
    return 0

