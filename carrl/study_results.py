"""The shipped CartPole study results: load them, verify them, place a network among them.

The book renders the distribution over networks from the shipped files (``STUDY_DATA``: the
per-network table, every episode's reward, every network's weights, the records) instead of
retraining and re-evaluating 24 networks. So that a shipped number cannot drift from what the
code computes, ``check_table`` recomputes the whole table from the shipped episodes and records,
and ``replay`` reruns any subset of networks, evaluation seeds and episodes live from the shipped
weights (and optionally their validation and diagnosis): any difference raises
``StudyResultsMismatch`` naming the command that regenerates the files (``REGENERATE``).

``study_position`` places one network (by its archive's sha256) in the distribution: what the
model card of the shipped network states.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from torch import nn

from carrl.diagnosis import diagnose, nominal_states
from carrl.distribution import per_network
from carrl.evaluate import weights_digest
from carrl.study_eval import (
    DIAGNOSIS_EPISODES,
    PAPER_EPS,
    STUDY_DATA,
    EvalProtocol,
    network_from_weights,
    noisy_diagnosis,
    observation_scale,
    protocol_from_record,
    results_table,
    run_protocol,
    subset,
)
from carrl.validation import NOISE_SIGMA, VALIDATION_SEEDS, validation_rewards

__all__ = [
    "REGENERATE",
    "StudyResults",
    "StudyResultsMismatch",
    "check_table",
    "load_results",
    "replay",
    "study_position",
]

REGENERATE = (
    "python -m carrl.study validate --run-dir RUN && python -m carrl.study select --run-dir RUN "
    "&& python -m carrl.study evaluate --run-dir RUN && python -m carrl.study export --run-dir "
    "RUN (RUN: the study's run folder, `python -m carrl.study train --run-dir RUN`)"
)
"""How the shipped study files are regenerated."""
RTOL = 1e-9  # floats recomputed by the same code agree to rounding; the files keep full digits


class StudyResultsMismatch(ValueError):
    """A shipped study number differs from its recomputation."""

    def __init__(self, what: str, details: Sequence[str]) -> None:
        shown = "; ".join(details[:5]) + (f"; ... ({len(details)} in all)"
                                          if len(details) > 5 else "")
        super().__init__(f"the shipped study results are stale or edited: {what} differ from "
                         f"their recomputation ({shown}). Regenerate them: {REGENERATE}")


@dataclass(frozen=True)
class StudyResults:
    """The shipped study files, loaded (``load_results``)."""

    folder: Path
    table: pd.DataFrame
    episodes: pd.DataFrame
    record: dict[str, Any]
    validation: pd.DataFrame
    weights: dict[str, np.ndarray]

    @property
    def protocol(self) -> EvalProtocol:
        """The evaluation protocol the files were computed with."""
        return protocol_from_record(self.record["protocol"])

    @property
    def seeds(self) -> list[int]:
        """The networks' training seeds."""
        return sorted(int(s) for s in self.record["networks"])

    @property
    def selected_seed(self) -> int | None:
        """The network the selection rule picked (None without a selection)."""
        selection = self.record.get("selection") or {}
        return selection.get("selected_seed")

    def network_record(self, seed: int) -> dict[str, Any]:
        """Network ``seed``'s evaluation record (digests, eps_scale, diagnosis under noise)."""
        try:
            return self.record["networks"][str(int(seed))]
        except KeyError:
            raise ValueError(f"no network {seed} in the study; have {self.seeds}") from None

    def network(self, seed: int) -> nn.Sequential:
        """Network ``seed`` built from the shipped weights, checked against its record's digest."""
        net = network_from_weights(self.weights, seed)
        expected = self.network_record(seed)["weights_sha256"]
        if weights_digest(net) != expected:
            raise StudyResultsMismatch(f"the weights of network {seed}",
                                       [f"digest {weights_digest(net)[:16]} vs recorded "
                                        f"{expected[:16]}"])
        return net


def load_results(folder: str | os.PathLike[str] = STUDY_DATA) -> StudyResults:
    """Read the study files of ``folder`` (default: the shipped ones)."""
    path = Path(folder)
    names = ("evaluation.csv", "evaluation.json", "evaluation_episodes.parquet", "weights.npz",
             "networks.csv")
    missing = [name for name in names if not (path / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{path} lacks the study files {missing}; {REGENERATE}")
    with np.load(path / "weights.npz") as data:
        weights = {key: data[key] for key in data.files}
    return StudyResults(
        folder=path,
        table=pd.read_csv(path / "evaluation.csv"),
        episodes=pd.read_parquet(path / "evaluation_episodes.parquet"),
        record=json.loads((path / "evaluation.json").read_text()),
        validation=pd.read_csv(path / "networks.csv"),
        weights=weights,
    )


def _differences(shipped: pd.DataFrame, recomputed: pd.DataFrame, keys: Sequence[str],
                 what: str) -> list[str]:
    """Rows (by ``keys``) and columns where two tables differ, as text."""
    if list(shipped.columns) != list(recomputed.columns):
        return [f"{what}: columns {list(shipped.columns)} vs {list(recomputed.columns)}"]
    if len(shipped) != len(recomputed):
        return [f"{what}: {len(shipped)} rows vs {len(recomputed)} recomputed"]
    a = shipped.sort_values(list(keys), ignore_index=True)
    b = recomputed.sort_values(list(keys), ignore_index=True)
    out = []
    for column in a.columns:
        x, y = a[column], b[column]
        if pd.api.types.is_numeric_dtype(x) and pd.api.types.is_numeric_dtype(y) and \
                not pd.api.types.is_bool_dtype(x):
            xv, yv = x.to_numpy(np.float64), y.to_numpy(np.float64)
            bad = ~(np.isclose(xv, yv, rtol=RTOL, atol=RTOL) | (np.isnan(xv) & np.isnan(yv)))
        else:
            bad = (x.astype(str) != y.astype(str)).to_numpy()
        for i in np.flatnonzero(bad):
            key = ", ".join(f"{k}={a.at[i, k]}" for k in keys)
            out.append(f"{what} [{key}] {column}: {x.iloc[i]!r} vs {y.iloc[i]!r}")
    return out


TABLE_KEYS = ("seed", "perturbation", "eps_kind", "eps")


def check_table(results: StudyResults) -> int:
    """Recompute the whole per-network table from the shipped episodes and records.

    Returns the number of rows checked; ``StudyResultsMismatch`` names every differing cell.
    """
    records = {int(seed): rec for seed, rec in results.record["networks"].items()}
    selection = results.record.get("selection") or {}
    recomputed = results_table(results.episodes, records, results.validation,
                               float(selection.get("threshold", 195.0)), results.selected_seed)
    details = _differences(results.table, recomputed, TABLE_KEYS, "table")
    if details:
        raise StudyResultsMismatch("rows of the per-network table", details)
    return len(recomputed)


def _close(name: str, shipped: Any, live: Any) -> list[str]:
    a = np.asarray(shipped, dtype=np.float64)
    b = np.asarray(live, dtype=np.float64)
    same = a.shape == b.shape and bool(np.all(np.isclose(a, b, rtol=RTOL, atol=RTOL)
                                              | (np.isnan(a) & np.isnan(b))))
    return [] if same else [f"{name}: shipped {shipped} vs live {live}"]


def _replay_diagnosis(results: StudyResults, seed: int, net: nn.Sequential) -> list[str]:
    """Validation rewards, eps_scale and both diagnoses of one network, recomputed."""
    record = results.network_record(seed)
    protocol = results.protocol
    row = results.validation.set_index("seed").loc[seed]
    out = []
    std, scale = observation_scale(net, protocol.scale_seeds, protocol.scale_episodes)
    out += _close(f"network {seed} eps_scale", record["eps_scale"], scale)
    out += _close(f"network {seed} obs_std", record["obs_std"], std)
    live = noisy_diagnosis(net, protocol)
    for key, value in record["diagnosis_noisy"].items():
        out += _close(f"network {seed} diagnosis under noise {key}", value, live[key])
    nominal = diagnose(net, nominal_states(net, VALIDATION_SEEDS, DIAGNOSIS_EPISODES))
    for column, value in (("sensitivity_0", nominal["sensitivity"][0]),
                          ("sensitivity_1", nominal["sensitivity"][1]),
                          ("asymmetry", nominal["asymmetry"]),
                          ("action_gap", nominal["action_gap"])):
        out += _close(f"network {seed} {column}", row[column], value)
    episodes = int(row["validation_episodes"])
    rewards = validation_rewards(net, (0.0, NOISE_SIGMA), VALIDATION_SEEDS, episodes)
    out += _close(f"network {seed} validation clean", row["clean"], rewards[0.0].mean())
    out += _close(f"network {seed} validation noisy", row["noisy"], rewards[NOISE_SIGMA].mean())
    return out


def replay(results: StudyResults, seeds: Sequence[int], eval_seeds: Sequence[int] | None = None,
           episodes: int | None = None, n_jobs: int = 1,
           diagnosis: bool = False) -> pd.DataFrame:
    """Rerun networks ``seeds`` live on ``eval_seeds`` x the first ``episodes`` (default: the
    whole protocol) and compare every episode's reward with the shipped one.

    ``diagnosis``: also recompute each network's validation rewards, eps_scale and diagnoses.
    Returns one row per network (episodes compared); ``StudyResultsMismatch`` on any difference.
    """
    protocol = results.protocol
    proto = subset(protocol, protocol.seeds if eval_seeds is None else eval_seeds,
                   protocol.episodes if episodes is None else episodes)
    keys = ["seed", "perturbation", "magnitude", "eps_kind", "eps", "eval_seed", "episode"]
    details: list[str] = []
    summary = []
    for seed in seeds:
        net = results.network(seed)
        live = run_protocol(net, proto, results.network_record(seed)["eps_scale"], int(seed),
                            n_jobs)
        shipped = results.episodes[(results.episodes["seed"] == seed)
                                   & results.episodes["eval_seed"].isin(proto.seeds)
                                   & (results.episodes["episode"] < proto.episodes)]
        joined = live.merge(shipped, on=keys, how="outer", suffixes=("_live", "_shipped"),
                            indicator=True)
        unmatched = joined[joined["_merge"] != "both"]
        if len(unmatched):
            details.append(f"network {seed}: {len(unmatched)} episodes present on one side only")
        both = joined[joined["_merge"] == "both"]
        bad = both[both["reward_live"] != both["reward_shipped"]]
        for row in bad.head(5).itertuples():
            details.append(f"network {seed} {row.perturbation} {row.eps_kind} eps={row.eps} "
                           f"episode ({row.eval_seed}, {row.episode}): shipped reward "
                           f"{row.reward_shipped} vs live {row.reward_live}")
        if len(bad) > 5:
            details.append(f"network {seed}: {len(bad)} episodes differ in all")
        if diagnosis:
            details += _replay_diagnosis(results, int(seed), net)
        summary.append({"seed": int(seed), "episodes": int(len(both)),
                        "eval_seeds": list(proto.seeds), "episodes_per_seed": proto.episodes,
                        "differ": int(len(bad) + len(unmatched)), "diagnosis": diagnosis})
    if details:
        raise StudyResultsMismatch("live episodes", details)
    return pd.DataFrame(summary)


def _rank_text(values: pd.Series, value: float) -> dict[str, Any]:
    """The value, how many networks lie below / above it, and their median (None: undefined)."""
    v = values.to_numpy(np.float64)
    v = v[~np.isnan(v)]
    defined = bool(np.isfinite(value))
    return {"value": float(value) if defined else None,
            "below": int(np.sum(v < value)) if defined else 0,
            "above": int(np.sum(v > value)) if defined else 0, "n": int(len(v)),
            "median": float(np.median(v)) if len(v) else None}


def study_position(model_sha256: str, folder: str | os.PathLike[str] = STUDY_DATA
                   ) -> dict[str, Any] | None:
    """Where the network with archive digest ``model_sha256`` lies among the study's networks.

    None when no study network has that archive (or no study is shipped). Otherwise the
    selection rule and, per quantity (nominal, noisy, CARRL at the paper's eps, the best CARRL
    and the recovery at the paper's eps, scalar eps), the network's value, how many networks lie
    below and above it, and their median.
    """
    try:
        results = load_results(folder)
    except FileNotFoundError:
        return None
    match = [int(s) for s, rec in results.record["networks"].items()
             if rec["model_sha256"] == model_sha256]
    if not match:
        return None
    (seed,) = match
    networks = per_network(results.table, "scalar", PAPER_EPS)
    mine = networks.set_index("seed").loc[seed]
    selection = results.record.get("selection") or {}
    return {
        "seed": seed,
        "n_networks": int(len(networks)),
        "rule": selection.get("rule"),
        "selected_seed": selection.get("selected_seed"),
        "n_eligible": len(selection.get("eligible_seeds", [])),
        "protocol": results.record["protocol"],
        "quantities": {
            name: _rank_text(networks[column], mine[column])
            for name, column in (("nominal", "nominal"), ("noisy", "noisy"),
                                 ("carrl_paper_eps", "carrl_paper"),
                                 ("best_carrl", "best_carrl"),
                                 ("recovery_paper_eps", "recovery_paper"))
        },
        "paper_eps": PAPER_EPS,
    }


def study_subsets(results: StudyResults) -> Mapping[str, pd.DataFrame]:
    """The table over all networks and over the eligible ones (clean validation >= threshold)."""
    table = results.table
    return {"all": table, "eligible": table[table["eligible"].astype(bool)]}
