"""The shipped CartPole study results: load them, verify them, place a network among them.

The book renders the distribution over networks from the shipped files (``STUDY_DATA``: the
per-network table, every episode's reward, every network's weights, the records) instead of
retraining and re-evaluating 24 networks. So that a shipped number cannot drift from what the code
computes, ``check_table`` recomputes the whole table from the shipped episodes and records, and
``replay`` reruns any subset of networks, evaluation seeds and episodes live from the shipped
weights (and optionally their validation and diagnosis). Both compare by
``carrl.experiments.compare``'s rule (rewards exact, floats within the tolerance their arithmetic
allows, tie-divergent episodes counted); any real difference raises ``StudyResultsMismatch`` naming
the command that regenerates the files (``REGENERATE``).

``study_position`` places one network (by its weights' digest: archives of the same weights differ
in their zip timestamps) in the distribution: what the model card of the shipped network states.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from torch import nn

from carrl.certify.rounding import EXACT, Tolerance, gamma, sum_tolerance
from carrl.domains.cartpole.env import CARTPOLE_NOISE_SIGMA
from carrl.experiments.cache import weights_digest
from carrl.experiments.compare import Comparison, StaleDataError, compare_rows, compare_values
from carrl.experiments.seeds import VALIDATION_SEEDS
from carrl.study.diagnosis import diagnose, diagnosis_tolerances, greedy_states
from carrl.study.distribution import per_network
from carrl.study.evaluate import (
    DIAGNOSIS_EPISODES,
    PAPER_EPS,
    STUDY_DATA,
    EvalProtocol,
    network_from_weights,
    noisy_diagnosis,
    noisy_states,
    observation_scale,
    protocol_from_record,
    results_table,
    run_protocol,
    subset,
)
from carrl.training.validation import validation_rewards

__all__ = [
    "REGENERATE",
    "StudyResults",
    "StudyResultsMismatch",
    "check_table",
    "load_study",
    "replay",
    "study_position",
]

REGENERATE = (
    "python -m carrl.study validate --run-dir RUN && python -m carrl.study select --run-dir RUN "
    "&& python -m carrl.study evaluate --run-dir RUN && python -m carrl.study export --run-dir "
    "RUN (RUN: the study's run folder, `python -m carrl.study train --run-dir RUN`)"
)
"""How the shipped study files are regenerated."""
MAX_REWARD = 200.0  # the paper's CartPole cap: no reward or mean of rewards exceeds it
_TABLE_ROUNDINGS = 2000  # float64 operations behind one table cell: a mean of <= 500 rewards,
# bootstrap means of as many, a percentile, and ratios and differences of such numbers
TABLE_TOLERANCE = Tolerance(
    atol=2 * gamma(_TABLE_ROUNDINGS, np.float64) * MAX_REWARD,
    rtol=2 * gamma(_TABLE_ROUNDINGS, np.float64),
    derivation=f"float64 aggregates of whole-number rewards <= {MAX_REWARD:g}: 2 gamma_"
               f"{_TABLE_ROUNDINGS}, absolute (x {MAX_REWARD:g}) and relative")
"""How far a table cell recomputed from the shipped episodes may be from the shipped one."""


class StudyResultsMismatch(StaleDataError):
    """A shipped study number differs from its recomputation.

    :param what: the numbers that differ.
    :param details: one line per difference (the first five are shown).
    """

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
        """Network ``seed``'s evaluation record (digests, eps_scale, diagnosis under noise).

        :param seed: the network's training seed.
        """
        try:
            return self.record["networks"][str(int(seed))]
        except KeyError:
            raise ValueError(f"no network {seed} in the study; have {self.seeds}") from None

    def network(self, seed: int) -> nn.Sequential:
        """Network ``seed`` built from the shipped weights, checked against its record's digest.

        :param seed: the network's training seed.
        """
        net = network_from_weights(self.weights, seed)
        expected = self.network_record(seed)["weights_sha256"]
        if weights_digest(net) != expected:
            raise StudyResultsMismatch(f"the weights of network {seed}",
                                       [f"digest {weights_digest(net)[:16]} vs recorded "
                                        f"{expected[:16]}"])
        return net


def load_study(folder: str | os.PathLike[str] = STUDY_DATA) -> StudyResults:
    """Read the study files of ``folder`` (default: the shipped ones).

    :param folder: the folder of the study files.
    """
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


TABLE_KEYS = ("seed", "perturbation", "eps_kind", "eps")


def check_table(results: StudyResults, seeds: Sequence[int] | None = None) -> Comparison:
    """Recompute the per-network table (or the rows of networks ``seeds``) from the shipped
    episodes and records.

    Returns the ``Comparison`` (``TABLE_TOLERANCE`` for the floats); ``StudyResultsMismatch``
    names the differing cells.

    :param results: the loaded study files.
    :param seeds: the networks whose rows are recomputed (default all; each row depends only
        on its own network's episodes and record).
    """
    records = {int(seed): rec for seed, rec in results.record["networks"].items()}
    episodes, table = results.episodes, results.table
    if seeds is not None:
        unknown = sorted(set(int(s) for s in seeds) - set(records))
        if not len(seeds) or unknown:
            raise ValueError(f"seeds must be some of the study's networks {sorted(records)}, "
                             f"got {list(seeds)}")
        episodes = episodes[episodes["seed"].isin(seeds)]
        table = table[table["seed"].isin(seeds)].reset_index(drop=True)
    selection = results.record.get("selection") or {}
    recomputed = results_table(episodes, records, results.validation,
                               float(selection.get("threshold", 195.0)), results.selected_seed)
    comparison = Comparison("table")
    if list(table.columns) != list(recomputed.columns) or len(table) != len(recomputed):
        comparison.mismatches.append(
            f"table: columns {list(table.columns)} x {len(table)} rows vs recomputed "
            f"{list(recomputed.columns)} x {len(recomputed)} rows")
    else:
        floats = {c: TABLE_TOLERANCE for c in table.columns
                  if pd.api.types.is_float_dtype(table[c])
                  or pd.api.types.is_float_dtype(recomputed[c])}
        comparison = compare_rows("table", table, recomputed, TABLE_KEYS, floats)
    if not comparison.ok:
        raise StudyResultsMismatch("rows of the per-network table", comparison.mismatches)
    return comparison


def _std_tolerance(states: np.ndarray) -> Tolerance:
    """float64 standard deviations of ``states``: two passes of ``n``-term sums and a sqrt."""
    n = len(states) + 3
    g = 2 * gamma(2 * n, np.float64)
    return Tolerance(atol=g * float(np.abs(states).max(initial=0.0)), rtol=g, derivation=(
        f"float64 standard deviation of {len(states)} values: 2 gamma_{2 * n}, absolute in "
        "their magnitude and relative"))


def _after_ties(comparison: Comparison, ties: int) -> Comparison:
    """Numbers computed from states that ``ties`` near-tie decisions chose: tie-divergent.

    Another machine's rounding may have taken such a decision the other way and visited other
    states, so differences there are reported (``notes``), not failed
    (``carrl.experiments.compare``).
    """
    comparison.ties += ties
    if ties and comparison.mismatches:
        comparison.notes += [f"{m} (after {ties} near-tie decisions)"
                             for m in comparison.mismatches]
        comparison.mismatches = []
        comparison.tie_divergent += 1
    return comparison


def _replay_diagnosis(results: StudyResults, seed: int, net: nn.Sequential) -> Comparison:
    """Validation rewards, eps_scale and both diagnoses of one network, recomputed."""
    record = results.network_record(seed)
    protocol = results.protocol
    row = results.validation.set_index("seed").loc[seed]
    name = f"network {seed}"
    scale_states, ties = greedy_states(net, protocol.scale_seeds, protocol.scale_episodes)
    std, scale = observation_scale(net, protocol.scale_seeds, protocol.scale_episodes)
    std_tol = _std_tolerance(scale_states.astype(np.float64))
    scaled = compare_values(f"{name} obs_std", record["obs_std"], std, std_tol)
    scaled = _after_ties(scaled.merge(compare_values(
        f"{name} eps_scale", record["eps_scale"], scale,
        std_tol.scaled(2, "a std over the mean of the stds"))), ties)
    states = noisy_states(net, protocol.sigma, protocol.scale_seeds, protocol.scale_episodes)
    live = noisy_diagnosis(net, protocol)
    tolerances = diagnosis_tolerances(net, states, record["diagnosis_noisy"])
    out = scaled
    for key, value in record["diagnosis_noisy"].items():
        out = out.merge(compare_values(f"{name} diagnosis under noise {key}", value, live[key],
                                       tolerances.get(key, EXACT)))
    nominal_set, ties = greedy_states(net, VALIDATION_SEEDS, DIAGNOSIS_EPISODES)
    nominal = diagnose(net, nominal_set)
    shipped = {"sensitivity": [row["sensitivity_0"], row["sensitivity_1"]],
               "asymmetry": row["asymmetry"], "action_gap": row["action_gap"]}
    tolerances = diagnosis_tolerances(net, nominal_set, {**nominal, **shipped})
    diagnosed = Comparison(f"{name} diagnosis")
    for key, value in shipped.items():
        diagnosed = diagnosed.merge(compare_values(f"{name} {key}", value, nominal[key],
                                                   tolerances[key]))
    out = out.merge(_after_ties(diagnosed, ties))
    episodes = int(row["validation_episodes"])
    rewards = validation_rewards(net, (0.0, CARTPOLE_NOISE_SIGMA), VALIDATION_SEEDS, episodes)
    mean = sum_tolerance(len(rewards[0.0]), what="a mean of whole-number rewards")
    out = out.merge(compare_values(f"{name} validation clean", row["clean"],
                                   rewards[0.0].mean(), mean),
                    compare_values(f"{name} validation noisy", row["noisy"],
                                   rewards[CARTPOLE_NOISE_SIGMA].mean(), mean))
    return out


def replay(results: StudyResults, seeds: Sequence[int], eval_seeds: Sequence[int] | None = None,
           episodes: int | None = None, n_jobs: int = 1,
           diagnosis: bool = False) -> pd.DataFrame:
    """Rerun networks ``seeds`` live on ``eval_seeds`` x the first ``episodes`` (default: the
    whole protocol) and compare every episode's reward with the shipped one.

    Returns one row per network: episodes compared, values compared, the largest relative
    difference, near-tie decisions and tie-divergent episodes (``carrl.experiments.compare``);
    ``StudyResultsMismatch`` on any real difference.

    :param results: the loaded study files.
    :param seeds: the networks' training seeds.
    :param eval_seeds: the evaluation seeds, within the protocol's (default all).
    :param episodes: episodes per evaluation seed (default the protocol's).
    :param n_jobs: joblib workers for the sweeps.
    :param diagnosis: also recompute each network's validation rewards, eps_scale and diagnoses.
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
                            n_jobs, ties=True)
        shipped = results.episodes[(results.episodes["seed"] == seed)
                                   & results.episodes["eval_seed"].isin(proto.seeds)
                                   & (results.episodes["episode"] < proto.episodes)]
        comparison = compare_rows(f"network {seed} episodes", shipped, live, keys)
        if len(shipped) != comparison.rows:
            comparison.mismatches.append(f"network {seed}: {len(shipped)} shipped episodes, "
                                         f"{comparison.rows} recomputed")
        if diagnosis:
            comparison = comparison.merge(_replay_diagnosis(results, int(seed), net))
        details += comparison.mismatches
        summary.append({"seed": int(seed), "episodes": comparison.rows,
                        "eval_seeds": list(proto.seeds), "episodes_per_seed": proto.episodes,
                        "values": comparison.values, "max_rel_diff": comparison.max_rel_diff,
                        "near_ties": comparison.ties, "tie_divergent": comparison.tie_divergent,
                        "differ": len(comparison.mismatches), "diagnosis": diagnosis})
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


def study_position(weights_sha256: str, folder: str | os.PathLike[str] = STUDY_DATA
                   ) -> dict[str, Any] | None:
    """Where the network with weights digest ``weights_sha256`` lies among the study's networks.

    The weights, not the archive, whose bytes also hold zip timestamps. None when no study
    network has those weights (or no study is shipped). Otherwise the selection rule and, per
    quantity (nominal, noisy, CARRL at the paper's eps, the best CARRL and the recovery at the
    paper's eps, scalar eps), the network's value, how many networks lie below and above it, and
    their median.

    :param weights_sha256: the network's ``carrl.experiments.cache.weights_digest``.
    :param folder: the folder of the study files.
    """
    try:
        results = load_study(folder)
    except FileNotFoundError:
        return None
    match = [int(s) for s, rec in results.record["networks"].items()
             if rec["weights_sha256"] == weights_sha256]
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
