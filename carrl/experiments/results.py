"""Shipped sweep results: rows too slow to recompute in a notebook, shipped and verified.

The highway sweeps take about an hour on two cores (highway-env steps ~50 times per second), and
the MinAtar ones about half an hour on one (a certified decision on its conv net costs ~8 ms), so
their rows ship as package data, ``carrl/data/results/<name>.parquet``, with a JSON sidecar that
records what made them: every sweep's cache key (its config, the network's and the model file's
sha256, the code's digest), the package version and the git commit. A shipped table must never
outlive the code that made it, so it is checked twice:

- ``load_results`` (cheap, every read): the parquet is the file the sidecar describes, the shipped
  model is the one the rows were computed with, and the grid is the one ``RESULTS`` defines now;
- ``verify_results`` (live): a subset of the rows (the first episodes of the seeds, every grid
  point or the chosen perturbation kinds) is recomputed with the current code and compared with
  the shipped rows.

Either raises ``StaleResultsError`` naming the command that regenerates the table
(``carrl results NAME --regenerate``; ``ship_results`` in Python).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

import carrl
from carrl.certify.network import q_network
from carrl.experiments.cache import cache_key
from carrl.experiments.compare import Comparison, StaleDataError, compare_rows
from carrl.experiments.sweep import SweepConfig, row_tolerances, sweep
from carrl.io import PACKAGE_ROOT, atomic_write, atomic_write_text, ensure_writable, sha256_file
from carrl.models import MODELS_DIR, load_model, shipped

__all__ = [
    "RESULTS",
    "RESULTS_DIR",
    "ShippedResults",
    "StaleResultsError",
    "Verification",
    "compare_shipped",
    "load_results",
    "regenerate_command",
    "ship_results",
    "verify_results",
]

RESULTS_DIR = MODELS_DIR.parent / "results"
"""The shipped result tables and their sidecars (package data, ``carrl/data/results``)."""
KEY_COLUMNS = ("sweep", "perturbation", "magnitude", "eps", "seed", "episode")
"""What identifies a row: the sweep's label, its grid point and the episode key."""


class StaleResultsError(StaleDataError):
    """A shipped result table does not match the code, model or grid that should have made it."""


@dataclass(frozen=True)
class ShippedResults:
    """One shipped table: its shipped model and labelled sweeps over seeds x episodes.

    ``sweeps`` maps a label to the ``SweepConfig`` keywords other than ``model``, ``seeds`` and
    ``episodes`` (e.g. ``domain``, ``eps``, ``perturbations``, ``eps_scale``).
    """

    name: str
    model: str
    sweeps: Mapping[str, Mapping[str, Any]]
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    episodes: int = 100
    notes: str = field(default="", repr=False)

    def configs(self, seeds: Sequence[int] | None = None,
                episodes: int | None = None) -> dict[str, SweepConfig]:
        """The validated sweeps by label (the full table's, or a subset of seeds x episodes).

        :param seeds: the seeds (default the table's).
        :param episodes: episodes per seed (default the table's).
        """
        return {
            label: SweepConfig(self.model, seeds=tuple(self.seeds if seeds is None else seeds),
                               episodes=self.episodes if episodes is None else episodes,
                               **kwargs)
            for label, kwargs in self.sweeps.items()
        }

    @property
    def domain(self) -> str:
        """The domain its sweeps play (one per table)."""
        (domain,) = {kwargs["domain"] for kwargs in self.sweeps.values()}
        return domain

    @property
    def parquet(self) -> Path:
        return RESULTS_DIR / f"{self.name}.parquet"

    @property
    def sidecar(self) -> Path:
        return RESULTS_DIR / f"{self.name}.json"


# Sensor errors in metres on the (x, y) of each of the 4 other cars (8 components). "iso": the
# same error bound along and across the road, CARRL with a scalar eps. "aniso": errors across the
# road a quarter of those along it (a camera: range is the hard part), CARRL with a scalar eps (it
# must be the larger bound on both axes to cover the error) or the per-component eps that covers
# the error exactly.
_QUARTER_ACROSS = (1.0, 0.25) * 4
_ANISO = {"domain": "highway", "magnitude_scale": _QUARTER_ACROSS}
RESULTS: dict[str, ShippedResults] = {
    "highway": ShippedResults(
        name="highway",
        model="highway",
        sweeps={
            "iso": {"domain": "highway", "eps": (0.0, 1.0, 2.0),
                    "perturbations": {"none": [0.0], "uniform": [2.0, 4.0], "fgst": [1.0],
                                      "pgd": [1.0]}},
            "aniso/dqn": {**_ANISO, "eps": (0.0,),
                          "perturbations": {"uniform": [4.0], "pgd": [4.0]}},
            "aniso/scalar": {**_ANISO, "eps": (4.0,),
                             "perturbations": {"none": [0.0], "uniform": [4.0], "pgd": [4.0]}},
            "aniso/per-component": {**_ANISO, "eps": (4.0,), "eps_scale": _QUARTER_ACROSS,
                                    "perturbations": {"none": [0.0], "uniform": [4.0],
                                                      "pgd": [4.0]}},
        },
        notes="CARRL on the shipped highway DQN. iso: sensor errors bounded by the same metres "
              "along and across the road (no perturbation, uniform noise of 2 and 4 m, FGST and "
              "PGD of 1 m), CARRL with eps 0 (the DQN), 1 and 2 m. aniso: errors across the "
              "road a quarter of those along it (uniform noise and PGD of 4 m along, 1 m "
              "across), CARRL with the scalar eps of 4 m or the per-component eps (4 m, 1 m).",
    ),
    "minatar": ShippedResults(
        name="minatar",
        model="minatar-breakout",
        sweeps={
            "pixels": {"domain": "minatar-breakout", "eps": (0.0, 0.005, 0.01, 0.02),
                       "perturbations": {"none": [0.0], "uniform": [0.2, 0.4],
                                         "fgst": [0.01, 0.02], "pgd": [0.01, 0.02]}},
        },
        notes="CARRL on the shipped MinAtar Breakout DQN (needs carrl[minatar]). Errors on "
              "every pixel of the 4x10x10 image, in its units (a pixel is 0 or 1): no "
              "perturbation, uniform noise of 0.2 and 0.4, FGST and PGD (10 steps) of 0.01 and "
              "0.02 (L_inf); CARRL with eps 0 (the DQN), 0.005, 0.01 and 0.02 over the same "
              "L_inf ball, Fast-Lin bounds.",
    ),
}
"""The shipped tables by name (the highway page renders ``"highway"``, the MinAtar page
``"minatar"``)."""


def _spec(name: str) -> ShippedResults:
    if not isinstance(name, str) or name not in RESULTS:
        raise ValueError(f"unknown shipped results {name!r}; known: {sorted(RESULTS)}")
    return RESULTS[name]


def regenerate_command(name: str) -> str:
    """The shell command that recomputes and ships table ``name``.

    :param name: a key of ``RESULTS``.
    """
    return f"carrl results {name} --regenerate --jobs 2"


def _stale(name: str, problem: str) -> StaleResultsError:
    return StaleResultsError(f"the shipped {name!r} results are stale: {problem}; regenerate "
                             f"them with `{regenerate_command(name)}` (about an hour on two "
                             "cores), then commit carrl/data/results/")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(PACKAGE_ROOT), *args], capture_output=True,
                             text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def _provenance() -> dict[str, Any]:
    """Package version and, in a git checkout, the commit and whether the tree had edits."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"carrl_version": carrl.__version__, "git_commit": commit,
            "git_dirty": None if status is None else bool(status)}


def _grid(config: SweepConfig, net: Any) -> dict[str, Any]:
    """A sweep's configuration as JSON (what the rows' grid is), without seeds and episodes."""
    key = cache_key(config, net)["config"]
    return {k: v for k, v in key.items() if k not in ("seeds", "episodes")}


def _rows(configs: Mapping[str, SweepConfig], **sweep_kwargs: Any) -> pd.DataFrame:
    frames = []
    for label, config in configs.items():
        df = sweep(config, **{"progress": False, **sweep_kwargs})
        df.insert(0, "sweep", label)
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def ship_results(name: str, *, n_jobs: int = 1, backend: str | None = None,
                 folder: str | Path | None = None, progress: bool = False) -> Path:
    """Run table ``name``'s sweeps in full and write its parquet and sidecar; return the parquet.

    Each sweep goes through the per-user sweep cache (keyed by config, model and code), so an
    interrupted regeneration resumes at the last finished sweep.

    :param name: a key of ``RESULTS``.
    :param n_jobs: ``sweep``'s ``n_jobs``.
    :param backend: ``sweep``'s ``backend``.
    :param folder: where to write (default: the package data, ``RESULTS_DIR``, which must be
        writable: a checkout).
    :param progress: a progress bar per sweep.
    """
    spec = _spec(name)
    out = ensure_writable(RESULTS_DIR if folder is None else folder)
    configs = spec.configs()
    model_file = shipped(spec.model).files().model
    df = _rows(configs, n_jobs=n_jobs, backend=backend,  # cached per sweep: a rerun resumes
               progress=progress)
    parquet = out / spec.parquet.name
    atomic_write(parquet, lambda tmp: df.to_parquet(tmp, index=False))
    net = q_network(load_model(spec.model))
    sidecar = {
        "name": name,
        "notes": spec.notes,
        "model": spec.model,
        "model_sha256": sha256_file(model_file),
        "seeds": list(spec.seeds),
        "episodes": spec.episodes,
        "grids": {label: _grid(c, net) for label, c in configs.items()},
        "cache_keys": {label: cache_key(c, net) for label, c in configs.items()},
        "rows": len(df),
        "columns": list(df.columns),
        "parquet_sha256": sha256_file(parquet),
        "command": regenerate_command(name),
        **_provenance(),
    }
    atomic_write_text(out / spec.sidecar.name, json.dumps(sidecar, indent=1) + "\n")
    return parquet


def load_results(name: str, folder: str | Path | None = None) -> tuple[pd.DataFrame, dict]:
    """The shipped rows of table ``name`` and their sidecar, checked (module docstring).

    Raises ``StaleResultsError`` when a file is missing, the parquet is not the sidecar's, the
    shipped model changed or the grid in ``RESULTS`` differs from the one the rows were made on.

    :param name: a key of ``RESULTS``.
    :param folder: where the files are (default ``RESULTS_DIR``).
    """
    spec = _spec(name)
    root = RESULTS_DIR if folder is None else Path(folder)
    parquet, sidecar_path = root / spec.parquet.name, root / spec.sidecar.name
    if not parquet.is_file() or not sidecar_path.is_file():
        raise _stale(name, f"{parquet.name} or {sidecar_path.name} is missing from {root}")
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except (OSError, ValueError) as error:
        raise _stale(name, f"{sidecar_path.name} cannot be read ({error})") from error
    if not isinstance(sidecar, dict):
        raise _stale(name, f"{sidecar_path.name} holds {type(sidecar).__name__}, not a JSON "
                           "object")
    if sha256_file(parquet) != sidecar.get("parquet_sha256"):
        raise _stale(name, f"{parquet.name} is not the file its sidecar describes")
    model_sha = sha256_file(shipped(spec.model).files().model)
    if model_sha != sidecar.get("model_sha256"):
        raise _stale(name, f"they were computed with model sha256 {sidecar.get('model_sha256')}, "
                           f"the shipped {spec.model!r} model is {model_sha}")
    net = q_network(load_model(spec.model))
    grids = {label: _grid(c, net) for label, c in spec.configs().items()}
    if grids != sidecar.get("grids") or [sidecar.get("seeds"), sidecar.get("episodes")] != \
            [list(spec.seeds), spec.episodes]:
        raise _stale(name, "the grid defined in carrl.experiments.results.RESULTS differs from "
                           "theirs")
    df = pd.read_parquet(parquet)
    if len(df) != sidecar.get("rows") or list(df.columns) != sidecar.get("columns"):
        raise _stale(name, "rows or columns differ from the sidecar")
    return df, sidecar


@dataclass(frozen=True)
class Verification:
    """What ``verify_results`` recomputed and how it compared (``carrl.experiments.compare``)."""

    rows: pd.DataFrame
    comparison: Comparison


def verify_results(name: str, *, episodes: int = 1, seeds: Sequence[int] | None = None,
                   kinds: Sequence[str] | None = None, n_jobs: int = 1,
                   shipped_rows: pd.DataFrame | None = None) -> Verification:
    """Recompute a subset of table ``name`` live and compare it with the shipped rows.

    The comparison is ``carrl.experiments.compare``'s rule: outcomes exact, floats within the
    tolerances their arithmetic allows (``carrl.experiments.sweep.row_tolerances``), tie-divergent
    episodes counted. Raises ``StaleResultsError`` listing the first real differences.

    :param name: the table (``RESULTS``).
    :param episodes: episodes ``0 .. episodes - 1`` of each seed are recomputed.
    :param seeds: the seeds recomputed (default: every seed of the table); each must be one of
        the table's (a seed the table does not have is refused before anything runs).
    :param kinds: only the grid points of these perturbation kinds (e.g. ``("none", "pgd")``).
    :param n_jobs: joblib workers for the sweeps.
    :param shipped_rows: the rows to check (default: ``load_results(name)``, itself checked).
    """
    spec = _spec(name)
    if seeds is not None:
        unknown = sorted(set(int(s) for s in seeds) - set(spec.seeds))
        if unknown:
            raise ValueError(f"the shipped {name!r} table has seeds {list(spec.seeds)}, not "
                             f"{unknown}: pick some of those")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or \
            not 1 <= episodes <= spec.episodes:
        raise ValueError(f"episodes must be an integer in [1, {spec.episodes}] (the table's "
                         f"episodes per seed), got {episodes!r}")
    rows = load_results(name)[0] if shipped_rows is None else shipped_rows
    configs = spec.configs(seeds=seeds, episodes=episodes)
    if kinds is not None:
        known = {k for c in configs.values() for k, _ in c.perturbations}
        if not kinds or set(kinds) - known:
            raise ValueError(f"kinds must be a non-empty subset of {sorted(known)}, got {kinds}")
        configs = {label: c.replace(perturbations=[p for p in c.perturbations if p[0] in kinds])
                   for label, c in configs.items()
                   if any(p[0] in kinds for p in c.perturbations)}
    fresh = _rows(configs, n_jobs=n_jobs, cache=False)
    return Verification(fresh, compare_shipped(name, rows, fresh))


def compare_shipped(name: str, shipped_rows: pd.DataFrame, fresh: pd.DataFrame) -> Comparison:
    """``verify_results``' comparison of recomputed rows ``fresh`` with ``shipped_rows``.

    Every fresh row must be in the shipped table; ``StaleResultsError`` on any real difference.

    :param name: the table (``RESULTS``).
    :param shipped_rows: the shipped rows (or edited ones, to see the check fail).
    :param fresh: rows recomputed live (``Verification.rows``).
    """
    comparison = compare_rows(f"the shipped {name!r} rows", shipped_rows, fresh, KEY_COLUMNS,
                              row_tolerances(_spec(name).domain, int(fresh["steps"].max())))
    if not comparison.ok:
        raise _stale(name, f"{len(comparison.mismatches)} values of the {len(fresh)} recomputed "
                           f"rows differ from the shipped ones beyond rounding "
                           f"({comparison.message()})")
    return comparison
