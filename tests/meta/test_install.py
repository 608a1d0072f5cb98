"""The package outside the checkout: a real (non-editable) install works from another folder,
reads its models as package data and writes nothing into itself; its dependencies are declared."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from repo import ROOT  # tests/repo.py

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
IMPORT_TO_DIST = {"rerun": "rerun-sdk", "stable_baselines3": "stable-baselines3"}

SCRIPT = """
import json, sys
import gymnasium as gym
import carrl
from carrl.certify import q_bounds
from carrl.cli import main
from carrl.domains.collision_avoidance import SENSED_POSITION
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.models import MODELS_DIR, load_model
from carrl.experiments.results import load_results

model = load_model("collision-avoidance")
env = gym.make("carrl/CollisionAvoidance-v0", opponent="orca")
obs, _ = env.reset(seed=0)
b = q_bounds(model, obs, SENSED_POSITION.radius(obs[None], 0.1, float("inf")))
df = sweep(SweepConfig("collision-avoidance", eps=(0.0, 0.1), seeds=(0,), episodes=2,
                       env={"opponent": "noncoop"}), progress=False)
rc = main(["record", sys.argv[1], "--eps", "0.1", "--noise", "0.1", "--opponent", "noncoop"])
shipped_rows = len(load_results("highway")[0])
print(json.dumps({"file": carrl.__file__, "models": str(MODELS_DIR), "rows": len(df), "rc": rc,
                  "shipped_rows": shipped_rows,
                  "sound": bool((b.lower <= b.upper).all()), "shape": list(b.lower.shape)}))
"""


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``pip install --no-deps --no-build-isolation --target <tmp>/site`` of a copy of the
    sources (the in-tree build would leave ``build/`` and ``*.egg-info`` in the checkout)."""
    tmp = tmp_path_factory.mktemp("install")
    source = tmp / "src"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    shutil.copytree(ROOT / "carrl", source / "carrl", ignore=shutil.ignore_patterns("__pycache__"))
    site = tmp / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--no-index", "--no-cache-dir", "--disable-pip-version-check", "--target", str(site),
         str(source)],
        check=True, capture_output=True, text=True, cwd=tmp,
    )
    return site


@pytest.mark.install
def test_installed_package_runs_from_elsewhere_and_writes_nothing_into_itself(
    installed: Path, tmp_path: Path
) -> None:
    package = installed / "carrl"
    for name in ("cartpole_dqn", "collision_avoidance_dqn", "highway_dqn"):
        for suffix in (".zip", ".json", ".md", "_training.json", "_training_log.csv"):
            assert (package / "data" / "models" / f"{name}{suffix}").is_file()
    for suffix in (".parquet", ".json"):  # the shipped highway sweep rows and their sidecar
        assert (package / "data" / "results" / f"highway{suffix}").is_file()
    study = ("evaluation.csv", "evaluation.json", "evaluation_episodes.parquet", "weights.npz",
             "networks.csv", "selection.json", "study.json", "search.json")
    for name in study:  # what the CartPole page and the card's study section read
        assert (package / "data" / "cartpole_study" / name).is_file(), name
    before = _snapshot(package)
    elsewhere, cache = tmp_path / "elsewhere", tmp_path / "cache"
    elsewhere.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": str(installed),
        "CARRL_CACHE_DIR": str(cache),
        "PYTHONDONTWRITEBYTECODE": "1",
        "MPLBACKEND": "Agg",
        "MPLCONFIGDIR": str(tmp_path / "mpl"),
    }
    recording = tmp_path / "out" / "episode.rrd"
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(recording)],
        cwd=elsewhere, env=env, capture_output=True, text=True,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert Path(result["file"]).resolve().is_relative_to(installed.resolve())
    assert Path(result["models"]).resolve() == (package / "data" / "models").resolve()
    assert result["sound"] and result["shape"] == [1, 11]
    assert result["rows"] == 4 and result["rc"] == 0 and result["shipped_rows"] > 0
    assert recording.is_file() and recording.stat().st_size > 0
    assert list(cache.rglob("*.parquet")), "the sweep cache went elsewhere than CARRL_CACHE_DIR"
    assert _snapshot(package) == before
    assert not (installed / ".cache").exists()
    assert list(elsewhere.iterdir()) == []


@pytest.mark.install
def test_installed_console_script(installed: Path) -> None:
    script = installed / "bin" / "carrl"
    assert script.is_file()
    env = {**os.environ, "PYTHONPATH": str(installed), "PYTHONDONTWRITEBYTECODE": "1"}
    done = subprocess.run(
        [sys.executable, str(script), "--help"], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert all(command in done.stdout for command in ("train", "card", "sweep", "record"))


# ---------------------------------------------------------------------------- dependencies


OPTIONAL_IMPORTS = {"minatar": ("minatar", "carrl/domains/minatar/env.py")}
"""Imports of an optional extra (GPL-3.0 MinAtar): the extra, and the one module importing it."""


def _third_party_imports(where: str | None = None) -> set[str]:
    names = set()
    for file in (ROOT / "carrl").rglob("*.py"):
        if where is not None and file.relative_to(ROOT).as_posix() != where:
            continue
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return {n for n in names - {"carrl", "__future__"} if n not in sys.stdlib_module_names}


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "environment.lock").read_text().splitlines():
        if "==" in line and not line.lstrip().startswith("#"):
            name, version = line.split(";")[0].strip().split("==")
            pins[canonicalize_name(name)] = version
    return pins


def test_every_import_of_the_package_is_a_declared_dependency() -> None:
    core = PYPROJECT["project"]["dependencies"]
    declared = {canonicalize_name(Requirement(r).name) for r in core}
    every = _third_party_imports()
    imported = {canonicalize_name(IMPORT_TO_DIST.get(n, n)) for n in every - set(OPTIONAL_IMPORTS)}
    assert imported, "no third-party import found: the scan is broken"
    assert imported <= declared, f"imported but not declared: {sorted(imported - declared)}"
    extras = PYPROJECT["project"]["optional-dependencies"]
    for name, (extra, module) in OPTIONAL_IMPORTS.items():
        assert name in every and name in _third_party_imports(module)
        assert any(Requirement(r).name.lower() == name for r in extras[extra])
        others = {f.relative_to(ROOT).as_posix() for f in (ROOT / "carrl").rglob("*.py")
                  if name in _third_party_imports(f.relative_to(ROOT).as_posix())}
        assert others == {module}, f"{name} (an optional extra) imported outside {module}"


def test_the_lock_satisfies_the_declared_ranges() -> None:
    pins = _lock()
    core = [Requirement(r) for r in PYPROJECT["project"]["dependencies"]]
    for req in core:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is a core dependency but not in environment.lock"
        assert req.specifier.contains(pins[name], prereleases=True), (req, pins[name])
    assert str(next(r for r in core if r.name == "torch").specifier) == "==2.13.0"
    for extra, requirements in PYPROJECT["project"]["optional-dependencies"].items():
        for req in map(Requirement, requirements):
            name = canonicalize_name(req.name)
            try:
                version = pins.get(name) or metadata.version(req.name)
            except metadata.PackageNotFoundError:
                continue  # an extra neither locked nor installed here: nothing to compare
            assert req.specifier.contains(version, prereleases=True), (extra, req, version)
