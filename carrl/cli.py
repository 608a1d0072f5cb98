"""The ``carrl`` command (also ``python -m carrl``): what users do, one subcommand each.

    carrl train NAME [--seed S] [--steps N] [--out DIR | --ship]   train a DQN (a run folder)
    carrl card NAME [--folder DIR | --ship] [--benchmark JSON]      evaluate, write the model card
    carrl sweep MODEL --eps 0 0.1 --perturbation fgst:0.23 ...      an evaluation grid to CSV
    carrl record OUT.rrd [--eps 0.1] [--noise 0.2] ...              one episode to a rerun file
    carrl results NAME [--regenerate --jobs 2 | --kinds none ...]   verify shipped sweep rows

Thin on purpose: argument parsing and calls into the package modules, nothing else. Each
subcommand is one ``_add_*`` function registering its parser and the call it makes. Every
argument is checked before any work starts (argparse types for single values, the package's own
checks for the rest, output paths by ``carrl.io.check_output``); a bad one ends the command with
one line naming the fix and exit status 2, Ctrl-C with one line and status 130. Nothing the
package data ships is rewritten unless ``--ship`` says so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import pandas as pd

from carrl.certify import METHODS
from carrl.domains import domain_names, get_domain
from carrl.domains.collision_avoidance import OPPONENTS, SENSED_POSITION, paper_cases, test_cases
from carrl.domains.collision_avoidance.recording import record_rollout
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.experiments.cache import weights_digest
from carrl.experiments.results import (
    RESULTS,
    StaleResultsError,
    load_results,
    ship_results,
    verify_results,
)
from carrl.experiments.stats import summarize, summary_text
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.io import atomic_write, check_output
from carrl.models import SHIPPED, load_model, shipped, shipping_folder
from carrl.policy import CARRLPolicy
from carrl.study.results import study_position
from carrl.threats.perturbations import UniformNoise
from carrl.training.cards import (
    CARDS,
    card_config,
    check_benchmark,
    copy_of_shipped,
    render_card,
    render_markdown,
    write_card,
)
from carrl.training.train import CONFIGS, get_config, train, trained_steps

__all__ = ["main"]

SUMMARY_METRICS = ("reward", "reached_goal", "collided")
INTERRUPTED = 130
"""The exit status after Ctrl-C (128 + SIGINT, the shell's convention)."""


def _non_negative(text: str) -> float:
    """A finite number >= 0 (``--eps``, ``--noise``: 0 means none)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0 (0: none), got {text!r}")
    return value


def _count(minimum: int) -> Callable[[str], int]:
    """An integer >= ``minimum`` (seeds and indices: 0, counts: 1)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value
    return parse


def _jobs(text: str) -> int:
    """joblib's ``n_jobs``: a positive number of processes, or -1 for one per CPU."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"expected a positive number of processes or -1 (one "
                                         f"per CPU), got {text!r}")
    return value


def _add_overwrite(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the output file if it exists (default: refuse)")


def _add_train(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "train",
        help="train a DQN from a named config",
        description="Train a DQN from a named config (the paper's hyperparameters). The "
        "model, its per-episode log and a JSON record go to a new run folder in the user cache "
        "(or --out); --ship writes over the shipped model in the package data instead.",
    )
    parser.add_argument("name", choices=sorted(CONFIGS), help="training config")
    parser.add_argument("--seed", type=int, default=None, help="default: the config's seed")
    parser.add_argument("--steps", type=int, default=None, help="default: the config's steps")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", default=None, help="output folder (default: a new run folder)")
    where.add_argument(
        "--ship", action="store_true", help="write into the package data over the shipped model"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(run=_train)


def _train(args: argparse.Namespace) -> None:
    config = get_config(args.name)
    asked = config.total_timesteps if args.steps is None else args.steps
    result = train(
        args.name,
        seed=args.seed,
        steps=args.steps,
        out=args.out,
        progress_bar=not args.no_progress,
        ship=args.ship,
    )
    rounded = ""
    if result.total_timesteps != asked:
        rounded = (f" ({asked:,} asked for; SB3 trains whole rollouts, "
                   f"{trained_steps(config, 1):,} steps each)")
    print(
        f"{result.config.name}: {result.total_timesteps:,} steps{rounded} in "
        f"{result.wall_time_s:.1f} s ({result.steps_per_s:.0f} steps/s) -> {result.model_path}"
    )
    if args.ship:
        print(
            f"shipped into the package data ({result.model_path.parent}); its card is stale and "
            f"the shipped name will not load until `carrl card {args.name} --ship` rewrites the "
            "card"
        )


def _add_card(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "card",
        help="evaluate a model and write its model card",
        description="Evaluate a trained model on its card's grid (carrl.experiments.sweep) and "
        "write its card (JSON + markdown). The shipped model is evaluated in a copy (a new run "
        "folder in the user cache, with the archive and its files), so the shipped card changes "
        "only with --ship; --folder DIR cards the model in DIR (a run folder of `carrl train`). "
        "A benchmark section is kept from the card being replaced when that card describes the "
        "same archive, unless --benchmark gives a new one.",
    )
    parser.add_argument("name", choices=sorted(SHIPPED), help="model name")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--folder", default=None,
                       help="folder with the model and its files (default: a copy of the "
                            "shipped model in a new run folder)")
    where.add_argument("--ship", action="store_true",
                       help="rewrite the shipped card in the package data")
    parser.add_argument("--seeds", type=_count(0), nargs="+", default=[0, 1, 2, 3, 4],
                        help="evaluation seeds (default: the paper's 0 1 2 3 4)")
    parser.add_argument("--episodes", type=_count(1), default=None,
                        help="episodes per seed and point (default: the card's, 100 or fewer)")
    parser.add_argument(
        "--benchmark",
        default=None,
        help="JSON of benchmarks/bench_train.py --json, shown in the card (default: the "
             "replaced card's section, if it describes the same archive)",
    )
    parser.add_argument(
        "--markdown-only",
        action="store_true",
        help="re-render the markdown from the card's JSON, without evaluating (printed, unless "
             "--folder or --ship says which card to rewrite)",
    )
    parser.set_defaults(run=_card)


def _card(args: argparse.Namespace) -> None:
    if args.markdown_only:
        if args.folder is None and not args.ship:
            card = json.loads(shipped(args.name).files().card.read_text())
            print(render_card(card), end="")
            return
        print(render_markdown(args.name, args.folder))
        return
    benchmark = None
    if args.benchmark is not None:
        benchmark = json.loads(Path(args.benchmark).read_text())
        if not isinstance(benchmark, dict):
            raise ValueError(f"--benchmark {args.benchmark} holds no JSON object; give the file "
                             "of benchmarks/bench_train.py --json")
        benchmark = check_benchmark(benchmark)
    if args.ship:
        shipping_folder()  # writable, or say how to card elsewhere
    model = shipped(args.name).files(args.folder).model
    if not model.is_file():
        raise FileNotFoundError(f"no model {model.name} in {model.parent}; train one there "
                                f"(`carrl train {args.name} --out {model.parent}`)")
    card_config(args.name, model, args.seeds, args.episodes)  # its checks, before any work
    folder = args.folder if args.ship or args.folder else copy_of_shipped(args.name)
    study = study_position(weights_digest(load_model(model)))
    markdown = write_card(args.name, folder, args.seeds, args.episodes, benchmark=benchmark,
                          study=study)
    card = json.loads(markdown.with_suffix(".json").read_text())
    if card["benchmark"] is None:
        kept = "no benchmark section (pass --benchmark JSON of benchmarks/bench_train.py --json)"
    else:
        kept = "benchmark section " + ("from --benchmark" if benchmark is not None else
                                       "kept from the replaced card (same archive)")
    print(f"wrote {markdown.with_suffix('.json')} and {markdown}; {kept}")
    if not args.ship and args.folder is None:
        print(f"the shipped card is unchanged (`carrl card {args.name} --ship` rewrites it)")


def _perturbation(text: str) -> tuple[str, float]:
    """``KIND:MAGNITUDE`` (``uniform:0.3``, ``fgst:0.23``, ``pgd:0.1``) or ``none``."""
    kind, _, magnitude = text.partition(":")
    if kind == "none" and not magnitude:
        return ("none", 0.0)
    try:
        return (kind, float(magnitude))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected KIND:MAGNITUDE (e.g. fgst:0.23) or none, got {text!r}"
        ) from None


def _add_sweep(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "sweep",
        help="evaluate CARRL over a grid (eps x perturbation x seed x episode)",
        description="Run a sweep (carrl.experiments.sweep) on a shipped model or an SB3 .zip, "
        "print means "
        "with 95 % bootstrap intervals per grid point and optionally write every episode's row.",
    )
    parser.add_argument("model", help=f"shipped model {sorted(SHIPPED)} or a path to a .zip")
    parser.add_argument("--domain", choices=domain_names(), default=None,
                        help="default: the shipped model's")
    parser.add_argument("--eps", type=float, nargs="+", default=[0.0],
                        help="CARRL radii in the sensor's units (m for collision avoidance)")
    parser.add_argument(
        "--perturbation",
        type=_perturbation,
        nargs="+",
        default=[("none", 0.0)],
        help="KIND:MAGNITUDE ... with KIND uniform, fgst or pgd; or none (the default)",
    )
    parser.add_argument("--seeds", type=_count(0), nargs="+", default=[0, 1, 2, 3, 4],
                        help="seeds of the episodes (default: the paper's 0 1 2 3 4)")
    parser.add_argument("--episodes", type=_count(1), default=100,
                        help="episodes per seed and point")
    parser.add_argument("--opponent", choices=sorted(OPPONENTS), default=None,
                        help="collision avoidance: the other agent (default: mixed)")
    parser.add_argument("--cases", choices=("paper", "generated"), default=None,
                        help="collision avoidance: the paper's cases (default) or ours")
    parser.add_argument("--adversarial-c", type=float, default=None,
                        help="collision avoidance: the adversarial agent's collaboration "
                             "coefficient in [-1, 1] (default -0.5; with --opponent adversarial)")
    parser.add_argument("--method", choices=METHODS, default="fast-lin",
                        help="bound method (fast-lin: the paper's)")
    parser.add_argument("--jobs", type=_jobs, default=1,
                        help="joblib worker processes (-1: one per CPU)")
    parser.add_argument("--out", default=None, help="write the rows to a .csv or .parquet file")
    _add_overwrite(parser)
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    parser.set_defaults(run=_sweep)


ROW_FORMATS = (".csv", ".parquet")
"""What ``carrl sweep --out`` writes."""


def _write_rows(df: pd.DataFrame, path: Path) -> None:
    writers: dict[str, Callable[[Path], None]] = {
        ".csv": lambda tmp: df.to_csv(tmp, index=False),
        ".parquet": lambda tmp: df.to_parquet(tmp, index=False),
    }
    atomic_write(path, writers[path.suffix])


def _sweep(args: argparse.Namespace) -> None:
    out = None if args.out is None else check_output(args.out, ROW_FORMATS, args.overwrite)
    if args.domain is None and args.model not in SHIPPED:
        raise ValueError(f"--domain is needed for a model file ({args.model}); one of "
                         f"{domain_names()}")
    domain = get_domain(args.domain or SHIPPED[args.model].domain).name
    env = {key: value for key, value in (("opponent", args.opponent), ("cases", args.cases),
                                         ("adversarial_c", args.adversarial_c))
           if value is not None}
    config = SweepConfig(args.model, domain, eps=args.eps, perturbations=args.perturbation,
                         seeds=args.seeds, episodes=args.episodes, method=args.method, env=env)
    df = sweep(config, cache=not args.no_cache, n_jobs=args.jobs)
    if out is not None:
        _write_rows(df, out)
    summary = summarize(df, by=["perturbation", "magnitude", "eps"], metrics=SUMMARY_METRICS)
    digits = next((spec.digits for spec in CARDS.values() if spec.domain == domain), 3)
    print(summary_text(summary, SUMMARY_METRICS, digits).to_string(index=False))
    print("means with 95 % bootstrap intervals; rates in %")
    if out is not None:
        print(f"{len(df)} episodes -> {out}")


def _add_record(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "record",
        help="record one collision-avoidance episode to a rerun .rrd file",
        description="Drive one test case with the DQN (--eps 0) or CARRL (--eps > 0, Fast-Lin), "
        "optionally under uniform noise on the other agent's sensed position, and write the "
        "episode to a rerun recording (view it with `rerun FILE.rrd`).",
    )
    parser.add_argument("out", help="the .rrd file to write")
    parser.add_argument("--model", default="collision-avoidance", help="shipped name or .zip")
    parser.add_argument("--eps", type=_non_negative, default=0.0,
                        help="CARRL radius (m); 0: the DQN")
    parser.add_argument("--noise", type=_non_negative, default=0.0,
                        help="uniform noise sigma (m); 0: no noise")
    parser.add_argument("--opponent", choices=sorted(OPPONENTS), default="noncoop",
                        help="the other agent's policy")
    parser.add_argument("--seed", type=_count(0), default=0, help="seed (file) of the test cases")
    parser.add_argument("--case", type=_count(0), default=0,
                        help="index of the case among the seed's")
    parser.add_argument("--cases", choices=("paper", "generated"), default="paper",
                        help="the paper's test cases (default) or our generator's")
    _add_overwrite(parser)
    parser.set_defaults(run=_record)


def _record(args: argparse.Namespace) -> None:
    out = check_output(args.out, (".rrd",), args.overwrite)
    if args.cases == "paper":
        cases = paper_cases(args.seed, args.case + 1)[args.case:]
    else:
        cases = test_cases(args.case + 1, seed=args.seed, opponent=args.opponent)[args.case:]
    model = load_model(args.model)
    policy = CARRLPolicy(model, args.eps, sensor=SENSED_POSITION)
    noise = UniformNoise(args.noise, SENSED_POSITION) if args.noise > 0 else None
    runs = rollout(policy, cases, args.opponent, noise, keys=[[args.seed, args.case]])
    radius = policy.radius(runs.observed_obs[0])[0]
    path = record_rollout(out, runs, 0, eps=radius, bounds=args.eps > 0)
    (episode,) = runs.episodes([0])
    steps = int(runs.steps[0])
    print(f"{episode.outcome} after {steps} steps against {episode.opponent} -> {path}")


def _add_results(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "results",
        help="verify (or regenerate) a shipped table of sweep rows",
        description="Check a shipped result table (carrl/data/results) against the current code "
        "by recomputing its first episodes at every grid point, or regenerate it in full "
        "(--regenerate: 5 seeds x 100 episodes per point; about an hour on two cores for "
        "highway).",
    )
    parser.add_argument("name", choices=sorted(RESULTS), help="result table")
    parser.add_argument("--regenerate", action="store_true",
                        help="recompute every row and write the table into the package data")
    parser.add_argument("--jobs", type=_jobs, default=1,
                        help="joblib worker processes (-1: one per CPU)")
    parser.add_argument("--episodes", type=_count(1), default=None,
                        help="verify: episodes per seed and grid point to recompute (default 1)")
    parser.add_argument("--seeds", type=_count(0), nargs="+", default=None,
                        help="verify: the seeds whose first episodes are recomputed (default 0; "
                             "each one of the table's)")
    parser.add_argument("--kinds", nargs="+", default=None,
                        help="verify: only these perturbation kinds (default: every point)")
    parser.set_defaults(run=_results)


def _results(args: argparse.Namespace) -> None:
    chosen = [f"--{name}" for name in ("episodes", "seeds", "kinds")
              if getattr(args, name) is not None]
    if args.regenerate and chosen:
        raise ValueError(f"{' and '.join(chosen)} choose what a check recomputes; --regenerate "
                         "recomputes the whole table: drop one or the other")
    if args.regenerate:
        path = ship_results(args.name, n_jobs=args.jobs, progress=True)
        print(f"{len(load_results(args.name)[0])} rows -> {path}")
        return
    checked = verify_results(args.name, episodes=args.episodes or 1, seeds=args.seeds or [0],
                             kinds=args.kinds, n_jobs=args.jobs).comparison
    print(f"{args.name}: {checked.rows} recomputed rows equal the shipped ones ({checked.values} "
          f"values; largest relative difference {checked.max_rel_diff:.1e}; {checked.ties} near "
          f"ties, {checked.tie_divergent} tie-divergent episodes)")


REGISTRARS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_train,
    _add_card,
    _add_sweep,
    _add_record,
    _add_results,
]
"""One function per subcommand, in ``--help`` order; more commands (tune, study) go here."""

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
               NotADirectoryError, PermissionError, StaleResultsError)
"""Errors that report bad input or a missing file: shown as one line, not a traceback."""


def build_parser() -> argparse.ArgumentParser:
    """The ``carrl`` argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="carrl",
        description="CARRL (certified adversarial robustness for deep RL): train DQNs, write "
        "their model cards, run evaluation sweeps and record episodes. "
        "`carrl COMMAND --help` describes each command.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in REGISTRARS:
        register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``carrl`` command; bad input prints one error line and returns 2.

    Unparsable arguments and ``--help`` exit through argparse (``SystemExit``), as usual. Ctrl-C
    prints one line and returns 130 (files are written atomically: none is left half-written).

    :param argv: the arguments after ``carrl`` (default ``sys.argv[1:]``).
    :return: the exit status: 0; 2 after an error line; 130 after Ctrl-C.
    """
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except USER_ERRORS as error:
        print(f"carrl {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"carrl {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    return 0


if __name__ == "__main__":  # python -m carrl.cli, as python -m carrl
    raise SystemExit(main())
