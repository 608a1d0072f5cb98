"""The sweep cache: rows keyed by everything they depend on, verified on every read.

A sweep's rows are stored as ``<digest>.parquet`` with a JSON sidecar in the per-user cache
folder (``carrl.io.cache_dir``). The key holds the full configuration, the network's weights, the
model file, the package's source code and the data files the domain uses (``cache_key``); a read
checks the sidecar against the key and the parquet against its digest, and any entry that cannot
be read or does not match is a miss, with a warning (``read_cache``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import torch

from carrl.certify.network import lowered
from carrl.domains import get_domain
from carrl.io import (
    atomic_write,
    atomic_write_text,
    cache_dir,
    sha256_bytes,
    sha256_file,
    source_digest,
)
from carrl.models import model_path

if TYPE_CHECKING:
    from carrl.experiments.sweep import SweepConfig

__all__ = ["SWEEP_FORMAT", "cache_key", "cache_path", "read_cache", "weights_digest",
           "write_cache"]

SWEEP_FORMAT = 4  # bump when the meaning of cached rows changes


def weights_digest(net: Any) -> str:
    """sha256 of a network's affine layers (shapes, dtypes and values; a conv's dense matrix).

    SB3's image scaling, where there is one, is part of it (the same weights on ``x / 255`` are
    another network); MLPs hash their layers alone, as before it existed.

    :param net: anything ``carrl.certify.network.lowered`` accepts.
    """
    low = lowered(net)
    parts = []
    for layer in low.layers:
        for t in (layer.weight, layer.bias):
            arr = t.detach().cpu().contiguous().numpy()
            parts.append(str((arr.shape, arr.dtype.str)).encode() + arr.tobytes())
    if low.input_divisor is not None:
        parts.append(f"input divided by {low.input_divisor!r}".encode())
    return sha256_bytes(b"".join(parts))


def cache_key(config: SweepConfig, net: torch.nn.Module) -> dict[str, Any]:
    """Everything a sweep's rows depend on: the configuration, the network, code and data.

    :param config: the sweep.
    :param net: its network, as loaded.
    """
    domain = get_domain(config.domain)
    file = (model_path(config.model) if isinstance(config.model, str | os.PathLike) else None)
    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    fields["model"] = str(config.model) if file is not None else "<object>"
    fields["p"] = "inf" if config.p == math.inf else config.p
    if fields["magnitude_scale"] is None:  # keys of sweeps without it stay what they were
        del fields["magnitude_scale"]
    if fields["defense"] == "carrl":  # likewise
        del fields["defense"]
    if fields["certificate"] == "independent":  # likewise
        del fields["certificate"]
    return {
        "format": SWEEP_FORMAT,
        "config": json.loads(json.dumps(fields, default=list)),
        "model_weights_sha256": weights_digest(net),
        "model_file_sha256": sha256_file(file) if file is not None else None,
        "source_sha256": source_digest(),
        "data_sha256": {f.name: sha256_file(f) for f in domain.data_files},
    }


def cache_path(key: Mapping[str, Any], folder: str | os.PathLike[str] | None = None) -> Path:
    """Where the rows of ``key`` are cached: ``<folder>/<digest>.parquet`` (+ ``.json``).

    :param key: a ``cache_key``.
    :param folder: the cache folder (default ``cache_dir("sweeps")``).
    """
    root = Path(folder) if folder is not None else cache_dir("sweeps")
    digest = sha256_bytes(json.dumps(key, sort_keys=True).encode())
    return root / f"{digest[:32]}.parquet"


def read_cache(path: Path, key: Mapping[str, Any]) -> pd.DataFrame | None:
    """The cached rows if parquet and sidecar exist and agree with each other and ``key``.

    A damaged or disagreeing entry is a miss (None) with a warning saying why.

    :param path: the entry's parquet file (``cache_path``).
    :param key: the ``cache_key`` it must have.
    """
    sidecar = path.with_suffix(".json")
    if not path.is_file() or not sidecar.is_file():
        return None
    try:
        meta = json.loads(sidecar.read_text())
        problem = None
        if not isinstance(meta, dict):
            problem = f"its sidecar holds {type(meta).__name__}, not a JSON object"
        elif meta.get("key") != json.loads(json.dumps(key)):
            problem = "its key differs"
        elif meta.get("parquet_sha256") != sha256_file(path):
            problem = "the parquet file does not match its recorded digest"
        else:
            df = pd.read_parquet(path)
            if len(df) != meta.get("rows") or list(df.columns) != meta.get("columns"):
                problem = "rows or columns differ from the sidecar"
            else:
                return df
    except Exception as error:  # any unreadable entry (pyarrow, JSON, OS) is a miss
        problem = f"it cannot be read ({type(error).__name__}: {error})"
    warnings.warn(f"sweep cache {path} ignored and recomputed: {problem}", stacklevel=3)
    return None


def write_cache(path: Path, key: Mapping[str, Any], df: pd.DataFrame) -> None:
    """The parquet first, then its sidecar (a parquet without sidecar is never read).

    :param path: the entry's parquet file (``cache_path``).
    :param key: its ``cache_key``.
    :param df: the sweep's rows.
    """
    atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))
    meta = {"key": key, "rows": len(df), "columns": list(df.columns),
            "parquet_sha256": sha256_file(path)}
    atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=1, sort_keys=True))
