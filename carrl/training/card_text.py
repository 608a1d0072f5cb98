"""A model card's markdown, rendered from its JSON and its ``CardSpec`` (``carrl.training.cards``).

Nothing here computes a number: every figure comes from the card's JSON, which the evaluation
wrote. The quality bars are one function per kind of model (``collision_avoidance_bar``,
``cartpole_bar``, ``highway_bar``); each reads the grid points it judges from the card's own
grid, never from constants typed beside it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carrl.experiments.stats import METRIC_LABELS, interval_text

__all__ = [
    "HIGHWAY_BAR",
    "PAPER_OPPONENTS",
    "UNBLOCKED",
    "CardSpec",
    "cartpole_bar",
    "collision_avoidance_bar",
    "find_point",
    "highway_bar",
    "minatar_bar",
    "render_card",
]

PAPER_OPPONENTS = ("static", "noncoop", "orca")  # the quality bar's opponents
UNBLOCKED = "all, not blocked"
"""The card group without the episodes whose static other agent stands on the RL agent's goal."""
HIGHWAY_BAR = {"crashed": 0.15, "speed": 20.0}
"""Our bar for a competent highway driver: at most 15 % crashes in 30 s, faster than 20 m/s (the
bottom of highway-fast-v0's rewarded speed range, 20-30 m/s)."""
_DEFAULT_LABELS = METRIC_LABELS


@dataclass(frozen=True)
class CardSpec:
    """What one model's card evaluates and how it is written.

    ``domain``, ``eps_values``, ``perturbations`` and ``episodes_per_seed`` are the evaluation
    grid (``carrl.experiments.sweep``, the paper's Fast-Lin bounds); ``labels`` the table headers
    that differ from the default, ``rates`` what the rate columns are, ``text`` what the card
    says about the domain's episodes, ``bar`` the quality bar, ``ship`` the command that
    retrains the shipped model and ``digits`` the decimals of the table's non-rate numbers.
    """

    domain: str
    eps_values: tuple[float, ...]
    perturbations: Mapping[str, Sequence[float]]
    bar: Callable[[Mapping[str, Any]], list[str]]
    episodes_per_seed: int = 100
    labels: Mapping[str, str] = field(default_factory=dict)
    rates: str = "goal and collision rates"
    text: str = ""
    ship: str = "make ship"
    digits: int = 3
    network: str = "`MlpPolicy`, non-dueling"
    """What kind of SB3 network the model is, for the card's first line."""

    def grid(self) -> dict[str, Any]:
        """The grid as the card's JSON records it."""
        return {"domain": self.domain, "eps_values": list(self.eps_values),
                "perturbations": {k: list(v) for k, v in self.perturbations.items()},
                "episodes_per_seed": self.episodes_per_seed}


def find_point(
    card: Mapping[str, Any], perturbation: str, magnitude: float, eps: float,
    opponent: str = "all",
) -> dict[str, Any]:
    """The card entry of one grid point, or ``KeyError`` naming it.

    :param card: the card (its JSON).
    :param perturbation: the point's perturbation kind.
    :param magnitude: its magnitude.
    :param eps: CARRL's eps (0: the nominal DQN).
    :param opponent: the episode group ("all", an opponent, ``UNBLOCKED``, ...).
    """
    for point in card["evaluation"]["points"]:
        if (
            point["perturbation"] == perturbation
            and np.isclose(point["magnitude"], magnitude)
            and np.isclose(point["eps"], eps)
            and point["opponent"] == opponent
        ):
            return point
    raise KeyError(f"no card point {perturbation}/{magnitude}/eps={eps}/{opponent}")


def _fmt(stat: Mapping[str, Any], percent: bool, digits: int) -> str:
    return interval_text(stat["mean"], *stat["ci95"], percent, digits)


def _mark(ok: bool) -> str:
    return "met" if ok else "**not met**"


def _mean(card: Mapping[str, Any], kind: str, mag: float, eps: float, metric: str,
          opponent: str = "all") -> float:
    return find_point(card, kind, mag, eps, opponent)[metric]["mean"]


def cartpole_bar(card: Mapping[str, Any]) -> list[str]:
    """CartPole: the paper's three numbers (199 nominal, 141 under noise, 180 with CARRL).

    :param card: the card (its JSON); its grid's uniform noise is the paper's sigma.
    """
    evaluation = card["evaluation"]
    (sigma,) = evaluation["perturbations"]["uniform"]
    nominal = _mean(card, "none", 0, 0, "reward")
    noisy = _mean(card, "uniform", sigma, 0, "reward")
    lines = [f"- Nominal reward >= 195 (paper 199): {nominal:.1f}, {_mark(nominal >= 195)}.",
             f"- Under uniform noise sigma = {sigma:g} (paper 141): {noisy:.1f}, a drop of "
             f"{nominal - noisy:.1f}."]
    for eps in evaluation["eps_values"][1:]:
        robust = _mean(card, "uniform", sigma, eps, "reward")
        share = (robust - noisy) / (nominal - noisy) if nominal > noisy else float("nan")
        lines.append(f"- CARRL eps = {eps:g} under that noise: {robust:.1f} "
                     f"({100 * share:+.0f} % of the loss recovered"
                     + ("; paper: 180" if eps == 0.05 else "") + ").")
    return lines


def collision_avoidance_bar(card: Mapping[str, Any]) -> list[str]:
    """Collision avoidance: a competent nominal agent, and FGST that CARRL counters.

    :param card: the card (its JSON); its grid's FGST magnitude is the one reported.
    """
    evaluation = card["evaluation"]
    (eps_adv,) = evaluation["perturbations"]["fgst"]
    paper = "+".join(PAPER_OPPONENTS)
    goal = _mean(card, "none", 0, 0, "reached_goal", paper)
    coll = _mean(card, "none", 0, 0, "collided", paper)
    eps_values = evaluation["eps_values"]
    attacked = [_mean(card, "fgst", eps_adv, e, "collided") for e in eps_values]
    return [
        f"- No perturbation, {paper} (not blocked): goal rate {100 * goal:.1f} % (>= 90 %), "
        f"collision rate {100 * coll:.1f} % (<= 5 %): {_mark(goal >= 0.9 and coll <= 0.05)}.",
        f"- FGST eps_adv = {eps_adv:g} m raises the nominal collision rate from "
        f"{100 * _mean(card, 'none', 0, 0, 'collided'):.1f} % to {100 * attacked[0]:.1f} %.",
        "- CARRL collision rate under that attack for eps = "
        + ", ".join(f"{e:g}" for e in eps_values) + ": "
        + ", ".join(f"{100 * a:.1f} %" for a in attacked)
        + ". Whether that reproduces the paper's \"collisions fall with eps\" is judged on the "
        "Fig. 3 page, by its stated rule on the whole grid, and not again here.",
    ]


def highway_bar(card: Mapping[str, Any]) -> list[str]:
    """Highway (ours): a competent nominal driver (``HIGHWAY_BAR``), and noise that hurts it.

    :param card: the card (its JSON).
    """
    nominal = find_point(card, "none", 0, 0)
    crash, speed = nominal["collided"], nominal["speed"]
    ok = crash["mean"] <= HIGHWAY_BAR["crashed"] and speed["mean"] > HIGHWAY_BAR["speed"]
    lines = [
        f"- Nominal crash rate {_fmt(crash, True, 1)} % (<= {100 * HIGHWAY_BAR['crashed']:.0f} %) "
        f"and mean speed {_fmt(speed, False, 1)} m/s (> {HIGHWAY_BAR['speed']:.0f} m/s): "
        f"{_mark(ok)}.",
    ]
    for sigma in card["evaluation"]["perturbations"].get("uniform", []):
        noisy = find_point(card, "uniform", sigma, 0)["collided"]
        verdict = "above" if noisy["ci95"][0] > crash["ci95"][1] else "not clearly above"
        lines.append(
            f"- Uniform noise of {sigma:g} m on the other cars' sensed x and y: crash rate "
            f"{_fmt(noisy, True, 1)} %, {verdict} the nominal interval."
        )
    return lines


RANDOM_BREAKOUT = 0.5
"""MinAtar Breakout's score of uniformly random play, per episode (MinAtar's README; our first
10,000 training frames, all random, scored 0.48)."""


def minatar_bar(card: Mapping[str, Any]) -> list[str]:
    """MinAtar Breakout (ours): the greedy DQN scores clearly above random play, and noise on the
    pixels costs it.

    :param card: the card (its JSON).
    """
    nominal = find_point(card, "none", 0, 0)["reward"]
    ok = nominal["ci95"][0] > 2 * RANDOM_BREAKOUT
    lines = [f"- Nominal greedy score {_fmt(nominal, False, 2)} per episode, its interval above "
             f"twice random play's {RANDOM_BREAKOUT:g}: {_mark(ok)}."]
    for sigma in card["evaluation"]["perturbations"].get("uniform", []):
        noisy = find_point(card, "uniform", sigma, 0)["reward"]
        verdict = "below" if noisy["ci95"][1] < nominal["ci95"][0] else "not clearly below"
        lines.append(f"- Uniform noise of {sigma:g} on every pixel: score {_fmt(noisy, False, 2)}, "
                     f"{verdict} the nominal interval.")
    return lines


def _table(points: list[dict[str, Any]], metrics: Sequence[str], percent: set[str],
           spec: CardSpec, opponents: bool) -> list[str]:
    """Markdown rows of ``points``; an opponent column only where a domain has opponents."""
    labels = {**_DEFAULT_LABELS, **spec.labels}
    head = ["perturbation", "magnitude", "eps", *(["opponent"] if opponents else []), "n"]
    lines = [
        "| " + " | ".join(head) + " | " + " | ".join(labels.get(m, m) for m in metrics) + " |",
        "| " + " | ".join("---" for _ in (*head, *metrics)) + " |",
    ]
    for point in sorted(points, key=lambda p: (p["perturbation"] != "none", p["magnitude"])):
        cells = [point["perturbation"], f"{point['magnitude']:g}", f"{point['eps']:g}",
                 *([point["opponent"]] if opponents else []), str(point["n"])]
        cells += [_fmt(point[m], m in percent, 1 if m in percent else spec.digits)
                  for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


_STUDY_ROWS = (
    ("nominal", "nominal (no noise)"),
    ("noisy", "uniform noise sigma = 0.25, DQN"),
    ("carrl_paper_eps", "CARRL eps = 0.05 under that noise"),
    ("best_carrl", "CARRL at its best eps under that noise"),
    ("recovery_paper_eps", "share of the noise loss recovered at eps = 0.05"),
)


def _study_lines(study: Mapping[str, Any] | None) -> list[str]:
    """The selection rule and the network's place among the study's networks (if one of them)."""
    if not study:
        return []
    protocol = study["protocol"]
    chosen = study["seed"] == study["selected_seed"]
    lines = [
        "",
        "## Selection and place in the study",
        "",
        f"This network is seed {study['seed']} of the {study['n_networks']} networks that the "
        "CartPole study (`carrl.study`) trained with this config"
        + (", and the one its selection rule picked" if chosen else
           f"; the selection rule picked seed {study['selected_seed']}")
        + f" ({study['n_eligible']} eligible). The rule: {study['rule']}",
        "",
        f"Among all {study['n_networks']} networks at the paper's protocol (seeds "
        f"{protocol['seeds']} x {protocol['episodes']} episodes per point, Fast-Lin, the same "
        "eps on all four observations; `carrl/data/cartpole_study/evaluation.csv`):",
        "",
        "| quantity | this network | networks below | networks above | median of the networks |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, text in _STUDY_ROWS:
        q = study["quantities"][key]
        value = "undefined" if q["value"] is None else f"{q['value']:.3g}"
        median = "undefined" if q["median"] is None else f"{q['median']:.3g}"
        lines.append(f"| {text} | {value} | {q['below']} | {q['above']} | {median} (of "
                     f"{q['n']}) |")
    return lines


def render_card(card: Mapping[str, Any], spec: CardSpec) -> str:
    """The markdown model card for ``card`` (the JSON ``write_card`` stores).

    :param card: the card.
    :param spec: its model's ``CardSpec`` (``carrl.training.cards.CARDS``).
    """
    config = card["config"]
    record = card["training"] or {}
    lines = [
        f"# Model card: `{card['model']}`",
        "",
        f"Nominal SB3 DQN ({spec.network}) for the **{config['name']}** domain, the "
        "network CARRL defends. Every number below is generated by "
        f"`carrl card {config['name']}` from the shipped files; the "
        f"machine-readable copy is `{Path(card['model']).stem}.json` (the test suite recomputes "
        "a sample of it).",
        "",
        f"- File: `carrl/data/models/{card['model']}` (package data), sha256 "
        f"`{card['sha256'][:16]}...` (checked by `carrl.models.load_model`)",
        "- Architecture (in -> out per Linear layer, ReLU between): "
        + ", ".join(f"{a}->{b}" for a, b in card["architecture"]),
        f"- Versions: SB3 {card['versions']['stable_baselines3']}, torch "
        f"{card['versions']['torch']}, gymnasium {card['versions']['gymnasium']}",
        "",
        "## Training",
        "",
        f"- Config `{config['name']}` (`carrl.training.train.CONFIGS`), seed "
        f"{record.get('seed', '?')}, "
        f"{record.get('total_timesteps', '?')} steps, {config['n_envs']} env(s) at once.",
        f"- {config['notes']}",
        "- DQN keyword arguments: "
        + ", ".join(f"`{k}={v}`" for k, v in config["dqn"].items())
        + f", `net_arch={list(config['net_arch'])}`.",
    ]
    if record:
        machine = record.get("machine", {})
        lines.append(
            f"- Wall time of the full run on this machine: {record['wall_time_s']:.0f} s "
            f"({record['steps_per_s']:.0f} steps/s; {machine.get('cpu_count')} CPU cores "
            f"shared, {machine.get('torch_threads')} torch thread, {machine.get('processor')})."
        )
        selection = record.get("selection")
        if selection:
            lines.append(
                f"- Checkpoint selection: the greedy policy was scored every "
                f"{selection['every']} steps on {selection['episodes']} held-out episodes "
                f"(seed {selection['seed']}, not an evaluation seed); the shipped weights are "
                f"those of step {selection['best_step']} (score {selection['best_score']:.3g})."
            )
        lines.append(f"- Per-episode training log: `{Path(card['model']).stem}_training_log.csv`.")
    bench_result = card.get("benchmark")
    if bench_result:
        lines += [
            "",
            "## Benchmark: training steps per second",
            "",
            f"Measured side by side by `benchmarks/bench_train.py` over {bench_result['steps']} "
            "steps each, same updates per transition, learning from the first step:",
            "",
            "| env | steps/s |",
            "| --- | --- |",
            f"| single (1 env) | {bench_result['single_steps_per_s']:.0f} |",
            f"| batched ({bench_result['n_envs_batched']} envs) | "
            f"{bench_result['batched_steps_per_s']:.0f} |",
            "",
            f"Speed-up of the batched env: {bench_result['speedup']:.2f} x.",
        ]
        if record and bench_result["n_envs_batched"] > 1:
            estimate = record["total_timesteps"] / bench_result["single_steps_per_s"]
            lines.append(
                f"The full run would take about {estimate:.0f} s with the single env "
                f"(estimated from that rate) against {record['wall_time_s']:.0f} s measured."
            )
    lines += _study_lines(card.get("study"))
    evaluation = card["evaluation"]
    percent = {"reached_goal", "collided"}
    metrics = [m for m in ("reward", "reached_goal", "collided", "speed")
               if m in evaluation["points"][0]]
    lines += [
        "",
        "## Evaluation",
        "",
        f"`carrl.experiments.sweep.sweep` on the `{evaluation['domain']}` domain, seeds "
        f"{evaluation['seeds']} x {evaluation['episodes_per_seed']} episodes per point, CARRL "
        "with Fast-Lin bounds (the paper's), L_inf ball; `eps = 0` is the nominal DQN. Means "
        f"with 95 % bootstrap intervals; {spec.rates} in %." + spec.text,
        "",
    ]
    points = evaluation["points"]
    nominal = [p for p in points if p["perturbation"] == "none" and p["eps"] == 0]
    unblocked = [p for p in nominal if p["opponent"] == UNBLOCKED]
    if unblocked:
        total = next(p["n"] for p in nominal if p["opponent"] == "all")
        lines += [
            f"Of the {total} episodes of each point, {total - unblocked[0]['n']} put a static "
            "other agent on (or within both radii of) the RL agent's goal, which no policy can "
            "reach there; they are kept, as in the paper, and the rows "
            f"\"{UNBLOCKED}\" leave them out.",
            "",
        ]
    multi = len(nominal) > 1
    if multi:
        lines += ["### Nominal DQN, no perturbation, per opponent", ""]
        lines += _table(nominal, metrics, percent, spec, opponents=True)
        lines += ["", "### Perturbations and CARRL", ""]
    shown = {"all", UNBLOCKED, "+".join(PAPER_OPPONENTS)}
    lines += _table([p for p in points if p["opponent"] in shown], metrics, percent, spec,
                    opponents=multi)
    lines += [
        "",
        ("Per-opponent rows of every grid point, per-seed" if multi else "Per-seed")
        + " means and standard deviations are in the JSON file.",
    ]
    lines += ["", "## Quality bar", "", *spec.bar(card)]
    lines += [
        "",
        "## Reproduce",
        "",
        "```bash",
        f"carrl train {config['name']}           # a run into the user cache"
        + ("" if spec.ship != "make ship" else " (make train)"),
        f"carrl train {config['name']} --ship    # retrain over the shipped model ({spec.ship})",
        f"carrl card {config['name']} --ship     # re-evaluates and rewrites this card",
        "```",
        "",
    ]
    return "\n".join(lines)
