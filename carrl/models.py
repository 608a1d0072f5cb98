"""The shipped DQN models: where their files are, and ``load_model`` with its checks.

The trained models CARRL defends (the paper's two, and our highway driver) ship as package data
(``carrl/data/models/``, located with ``importlib.resources``), each beside its model card. A
shipped model is only loaded when its file is the one the card describes: the card's sha256 is
checked on every load, so a model retrained over the shipped one (``carrl train NAME --ship``)
cannot be used with a stale card.

The file names of one model (archive, training log and record, card) are defined here once
(``ModelFiles``); training and the cards write them, this module reads them.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from stable_baselines3 import DQN

from carrl.io import ensure_writable, sha256_file

__all__ = [
    "MODELS_DIR",
    "SHIPPED",
    "ModelFiles",
    "ShippedModel",
    "load_model",
    "model_path",
    "shipped",
    "shipping_folder",
    "verify_shipped",
]


def _package_folder(*parts: str) -> Path:
    """A folder of the installed package's data, as a file system path (SB3 loads from paths)."""
    resource = files("carrl").joinpath(*parts)
    if not isinstance(resource, Path):  # e.g. a zipped install: SB3 and the cards need files
        raise RuntimeError(f"carrl's package data is not on the file system ({resource!r})")
    return resource


MODELS_DIR = _package_folder("data", "models")
"""The shipped models and their cards (package data, ``carrl/data/models``)."""


@dataclass(frozen=True)
class ModelFiles:
    """The files of one trained model in ``folder``: what ``train`` and the cards write."""

    folder: Path
    stem: str

    @property
    def model(self) -> Path:
        """The SB3 ``DQN`` archive."""
        return self.folder / f"{self.stem}.zip"

    @property
    def log(self) -> Path:
        """Per-episode training log (CSV)."""
        return self.folder / f"{self.stem}_training_log.csv"

    @property
    def record(self) -> Path:
        """The JSON record of the training run (config, seed, wall time, selection)."""
        return self.folder / f"{self.stem}_training.json"

    @property
    def card(self) -> Path:
        """The model card's numbers (JSON); its ``sha256`` names the archive it describes."""
        return self.folder / f"{self.stem}.json"

    @property
    def card_markdown(self) -> Path:
        """The model card rendered as markdown."""
        return self.folder / f"{self.stem}.md"


@dataclass(frozen=True)
class ShippedModel:
    """One shipped model: its name (also its training config's), file stem and domain."""

    name: str
    stem: str
    domain: str

    def files(self, folder: str | os.PathLike[str] | None = None) -> ModelFiles:
        """Its files in ``folder`` (default: the package data, ``MODELS_DIR``).

        :param folder: the folder holding the files (default ``MODELS_DIR``).
        """
        return ModelFiles(MODELS_DIR if folder is None else Path(folder), self.stem)


SHIPPED: dict[str, ShippedModel] = {
    "cartpole": ShippedModel("cartpole", "cartpole_dqn", "cartpole"),
    "collision-avoidance": ShippedModel(
        "collision-avoidance", "collision_avoidance_dqn", "collision-avoidance"
    ),
    "highway": ShippedModel("highway", "highway_dqn", "highway"),  # ours
    # ours; loading it needs the optional extra carrl[minatar] (its network's module)
    "minatar-breakout": ShippedModel("minatar-breakout", "minatar_breakout_dqn",
                                     "minatar-breakout"),
}
"""The shipped models by name."""


def shipped(name: str) -> ShippedModel:
    """The shipped model ``name``, or ``ValueError`` listing the known names.

    :param name: a key of ``SHIPPED`` (``"cartpole"``, ``"collision-avoidance"``, ``"highway"``).
    """
    if not isinstance(name, str) or name not in SHIPPED:
        raise ValueError(f"unknown shipped model {name!r}; known models: {sorted(SHIPPED)}")
    return SHIPPED[name]


def shipping_folder() -> Path:
    """``MODELS_DIR``, checked writable: where shipping a model or its card writes.

    An install into a read-only site-packages cannot ship; the error says what can.
    """
    try:
        return ensure_writable(MODELS_DIR)
    except PermissionError as error:
        raise PermissionError(
            f"cannot write the shipped models' folder {MODELS_DIR} ({error.__cause__ or error}); "
            "ship from a checkout installed with `pip install -e .`, or train and card into a "
            "folder of your own (`carrl train NAME --out DIR`, `carrl card NAME --folder DIR`)"
        ) from error


def _remedy(name: str) -> str:
    return (
        f"retrain and ship it with `carrl train {name} --ship` (or `make ship`), then re-card it "
        f"with `carrl card {name} --ship`; a card alone is rewritten by `carrl card {name} "
        "--ship`"
    )


def verify_shipped(name: str) -> Path:
    """Check that shipped model ``name``'s archive is the file its card describes; return its path.

    Raises ``FileNotFoundError`` when the archive or card is missing and ``ValueError`` naming
    both digests when the archive's sha256 differs from the card's.

    :param name: a key of ``SHIPPED``.
    """
    paths = shipped(name).files()
    if not paths.model.is_file():
        raise FileNotFoundError(
            f"shipped model {name!r} not found at {paths.model}; {_remedy(name)}"
        )
    if not paths.card.is_file():
        raise FileNotFoundError(
            f"the card of shipped model {name!r} is missing ({paths.card}); "
            f"write it with `carrl card {name} --ship`"
        )
    try:
        expected = json.loads(paths.card.read_text())["sha256"]
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{paths.card} is not a model card with a sha256: {error}") from error
    actual = sha256_file(paths.model)
    if actual != expected:
        raise ValueError(
            f"shipped model {name!r} does not match its card: {paths.model.name} has sha256 "
            f"{actual}, the card {paths.card.name} describes {expected}; {_remedy(name)}"
        )
    return paths.model


def model_path(name_or_path: str | os.PathLike[str]) -> Path:
    """The archive of a shipped model name (not verified) or the given path, as a ``Path``.

    :param name_or_path: a key of ``SHIPPED`` or a path to a model archive.
    """
    if isinstance(name_or_path, str) and name_or_path in SHIPPED:
        return SHIPPED[name_or_path].files().model
    if isinstance(name_or_path, str | os.PathLike):
        return Path(name_or_path)
    raise TypeError(f"expected a model name or a path, got {type(name_or_path).__name__}")


def load_model(name_or_path: str | os.PathLike[str]) -> DQN:
    """Load a shipped model by name (``"cartpole"``), checked against its card, or any SB3 zip.

    Raises ``FileNotFoundError`` for a missing file (for a shipped model, saying how to make it),
    ``ValueError`` for a shipped archive that is not the one its card describes and for a file
    that is not a readable SB3 DQN archive, ``TypeError`` for neither a name nor a path.

    :param name_or_path: a key of ``SHIPPED`` or a path to an SB3 DQN zip.
    """
    if isinstance(name_or_path, str) and name_or_path in SHIPPED:
        path = verify_shipped(name_or_path)
    else:
        path = model_path(name_or_path)
        if not path.is_file():
            hint = f" (shipped model names: {sorted(SHIPPED)})" if not path.suffix else ""
            raise FileNotFoundError(f"model file not found: {path}{hint}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not an SB3 model archive (not a valid zip file)")
    try:
        return DQN.load(path, device="cpu")
    except ImportError:  # a model whose classes live in an optional extra (MinAtar's network)
        raise
    except Exception as error:  # SB3 raises assorted errors for damaged archives
        raise ValueError(f"{path} is not a loadable SB3 DQN model: {error}") from error
