"""The paper's evaluation protocol, its grids per notebook mode, and its quoted claims: one place.

The Fig. 3-6 pages (notebooks 03, 04, 05) and their tests import everything they share from here,
so the Fig. 4 page runs exactly the Fig. 3 sweep (a cache hit) and a test knows what a page ran.

Modes: ``"smoke"`` (seconds, for the tests), ``"quick"`` (a few minutes, for development) and
``"full"`` (the paper's protocol: every point averages 5 seeds x 100 episodes of the paper's own
test cases, the other agent's policy cycling with the case index, Fast-Lin bounds on an L_inf
ball, with the paper's named magnitudes FGST 0.17/0.23 m and noise 0.28/0.55 m in the grid).

``PAPER_SETTING`` is the paper's collision-avoidance setting as parameters and
``CARTPOLE_SETTING`` its CartPole one; ``paper_label`` decides whether a page may call the paper's
claim "paper" (its parameters equal the paper's) or must say that the paper's claim is for
another setting.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from carrl.domains.cartpole.env import CARTPOLE_NOISE_SIGMA
from carrl.domains.collision_avoidance.cases import swap_case, swap_family
from carrl.experiments.sweep import SweepConfig

__all__ = [
    "CARTPOLE_CLAIMS",
    "CARTPOLE_NUMBERS",
    "CARTPOLE_SETTING",
    "CARTPOLE_SOLVED",
    "CLAIMS",
    "MODES",
    "PAPER_PRECISION",
    "PAPER_SETTING",
    "RobustnessGrid",
    "SwapProtocol",
    "PARTLY_FACTOR",
    "THRESHOLDS",
    "Threshold",
    "UNPERTURBED_EPS",
    "check_mode",
    "fig3_config",
    "grid",
    "paper_label",
    "setting_differences",
    "swaps",
    "with_unperturbed",
]

MODES = ("smoke", "quick", "full")


def check_mode(mode: Any) -> str:
    """``mode`` if it is one of ``MODES``, else a ``ValueError`` naming the allowed ones.

    :param mode: the value to check.
    """
    if not isinstance(mode, str) or mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


# ----------------------------------------------------------------------------------------------
# Fig. 3 / Fig. 4: robustness eps x perturbation magnitude


@dataclass(frozen=True)
class RobustnessGrid:
    """The Fig. 3/4 grid of one mode.

    ``fgst``/``uniform`` hold the non-zero magnitudes (m); magnitude 0 of both is the unperturbed
    sweep (``"none"``), run once and shown as the first curve of both panels. ``named_*`` are the
    magnitudes the paper names (its claims are checked at them); CROWN (our extension) and PGD
    (ours) are run at those; ``comparison_eps`` is the coarser eps grid of the sensor-model
    comparison (not the default model, a side section).
    """

    eps: tuple[float, ...]
    fgst: tuple[float, ...]
    uniform: tuple[float, ...]
    named_fgst: tuple[float, ...]
    named_uniform: tuple[float, ...]
    seeds: tuple[int, ...]
    episodes: int
    comparison_eps: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("eps", "fgst", "uniform", "comparison_eps"):
            values = getattr(self, name)
            if not values or list(values) != sorted(set(values)):
                raise ValueError(f"{name} must be non-empty, sorted and distinct, got {values}")
        if self.eps[0] != 0 or self.comparison_eps[0] != 0:
            raise ValueError("the eps grids must start at 0 (the nominal DQN)")
        if not set(self.comparison_eps) <= set(self.eps):
            raise ValueError("comparison_eps must be a subset of eps")
        if not set(self.named_fgst) <= set(self.fgst) or \
                not set(self.named_uniform) <= set(self.uniform):
            raise ValueError("the named magnitudes must be in the grid")

    @property
    def strongest(self) -> dict[str, float]:
        """The largest named magnitude per kind (where the paper says the gain is largest)."""
        return {"fgst": max(self.named_fgst), "uniform": max(self.named_uniform)}

    def perturbations(self) -> dict[str, list[float]]:
        """The Fig. 3 sweep's perturbations: none, FGST and uniform noise."""
        return {"none": [0.0], "fgst": list(self.fgst), "uniform": list(self.uniform)}

    def named_perturbations(self) -> dict[str, list[float]]:
        """None and the paper's named magnitudes (the CROWN side-by-side)."""
        return {"none": [0.0], "fgst": list(self.named_fgst),
                "uniform": list(self.named_uniform)}


_GRIDS = {
    "smoke": RobustnessGrid(eps=(0.0, 0.1), fgst=(0.23,), uniform=(0.55,), named_fgst=(0.23,),
                            named_uniform=(0.55,), seeds=(0,), episodes=8,
                            comparison_eps=(0.0, 0.1)),
    "quick": RobustnessGrid(eps=(0.0, 0.05, 0.1, 0.15, 0.2, 0.3),
                            fgst=(0.1, 0.17, 0.23), uniform=(0.28, 0.55),
                            named_fgst=(0.17, 0.23), named_uniform=(0.28, 0.55),
                            seeds=(0, 1), episodes=50, comparison_eps=(0.0, 0.1, 0.2)),
    "full": RobustnessGrid(eps=(0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4),
                           fgst=(0.05, 0.1, 0.17, 0.23, 0.3), uniform=(0.1, 0.28, 0.4, 0.55),
                           named_fgst=(0.17, 0.23), named_uniform=(0.28, 0.55),
                           seeds=(0, 1, 2, 3, 4), episodes=100,
                           comparison_eps=(0.0, 0.1, 0.2)),
}


def grid(mode: str) -> RobustnessGrid:
    """The Fig. 3/4 grid of ``mode``.

    :param mode: one of ``MODES``.
    """
    return _GRIDS[check_mode(mode)]


def fig3_config(mode: str, model: Any = "collision-avoidance", *, method: str = "fast-lin",
                sensor: str | None = None, perturbations: Any = None,
                eps: Iterable[float] | None = None, opponent: str = "mixed",
                orca_time_horizon: float | None = None) -> SweepConfig:
    """The Fig. 3 sweep of ``mode`` (also Fig. 4's: the same configuration hits the cache).

    ``method``, ``sensor``, ``perturbations`` and ``eps`` replace the paper's choices for the
    side sections (CROWN, the other sensor models, PGD); the cases are always the paper's.

    :param mode: one of ``MODES``.
    :param model: the network CARRL defends (a shipped name, a path or a model).
    :param method: the bound technique.
    :param sensor: the sensor model's name (None: the domain's own).
    :param perturbations: kind -> magnitudes (None: ``grid(mode).perturbations()``).
    :param eps: CARRL's eps values (None: ``grid(mode).eps``).
    :param opponent: the other agents' policy (``"mixed"``: the paper's cycle).
    :param orca_time_horizon: the ORCA agent's time horizon (s); None: the domain's default
        (the evaluations' 1 s), and the configuration, so its cache key, stays the Fig. 3 one.
    """
    g = grid(mode)
    env: dict[str, Any] = {"cases": "paper", "opponent": opponent}
    if orca_time_horizon is not None:
        env["orca_time_horizon"] = orca_time_horizon
    return SweepConfig(model, "collision-avoidance",
                       eps=tuple(g.eps if eps is None else eps),
                       perturbations=g.perturbations() if perturbations is None else perturbations,
                       seeds=g.seeds, episodes=g.episodes, sensor=sensor, method=method,
                       p=math.inf, env=env)


def with_unperturbed(frame: pd.DataFrame,
                     kinds: Iterable[str] = ("fgst", "uniform")) -> pd.DataFrame:
    """``frame`` with its ``"none"`` rows copied into every kind of ``kinds`` as magnitude 0.

    Why: FGST with ``eps_adv = 0`` and noise with ``sigma = 0`` are both the unperturbed
    episodes; the sweep runs them once and the figures show them as each panel's first curve.
    Works on sweep rows and on ``summarize`` output alike.

    :param frame: sweep rows or ``summarize`` output with ``perturbation`` and ``magnitude``.
    :param kinds: the kinds that get the copies.
    """
    if "perturbation" not in frame.columns or "magnitude" not in frame.columns:
        raise ValueError("frame needs 'perturbation' and 'magnitude' columns")
    none = frame[frame["perturbation"] == "none"]
    if none.empty:
        raise ValueError("frame has no 'none' rows to copy")
    copies = [none.assign(perturbation=kind, magnitude=0.0) for kind in kinds]
    return pd.concat([frame, *copies], ignore_index=True)


# ----------------------------------------------------------------------------------------------
# Fig. 5 / Fig. 6: head-on swaps against a non-cooperative agent


@dataclass(frozen=True)
class SwapProtocol:
    """The Fig. 5/6 scenarios of one mode (the noise, eps and radii are the page's parameters).

    The canonical swap is the paper's description taken literally (``swap_case``: head-on,
    offset 0, the other agent at the RL agent's 1 m/s, ``half_distance`` from the crossing
    point), not a case picked because it works. The family varies what the description leaves
    open: lateral offsets across the band where the straight paths collide (``|offset|`` below
    the combined radius, 1 m for the paper's radii) and the other agent's speed over the test
    cases' range; Fig. 5 plays every family case with ``noise_seeds`` noise streams.
    """

    offsets: tuple[float, ...]
    speeds: tuple[float, ...]
    noise_seeds: int
    half_distance: float = 2.5  # m

    def canonical(self, radius: float = 0.5) -> np.ndarray:
        """The canonical swap ``(2, 6)`` with both radii ``radius`` (m).

        :param radius: both agents' radius (m).
        """
        return swap_case(self.half_distance, 0.0, 1.0, radius)

    def family(self, radius: float = 0.5) -> np.ndarray:
        """Every offset x speed, ``(len(offsets) * len(speeds), 2, 6)``.

        :param radius: both agents' radius (m).
        """
        return swap_family(self.offsets, self.speeds, self.half_distance, radius)


_SWAPS = {
    "smoke": SwapProtocol(offsets=(-0.5, 0.0, 0.5), speeds=(1.0,), noise_seeds=2),
    "quick": SwapProtocol(offsets=(-0.75, -0.25, 0.0, 0.25, 0.75), speeds=(0.5, 1.0, 1.5),
                          noise_seeds=4),
    "full": SwapProtocol(offsets=(-0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75),
                         speeds=(0.5, 0.75, 1.0, 1.25, 1.5), noise_seeds=10),
}


def swaps(mode: str) -> SwapProtocol:
    """The Fig. 5/6 scenarios of ``mode``.

    :param mode: one of ``MODES``.
    """
    return _SWAPS[check_mode(mode)]


# ----------------------------------------------------------------------------------------------
# The paper's setting and claims


PAPER_SETTING: dict[str, Any] = {
    "model": "collision-avoidance",
    "seeds": 5,
    "episodes": 100,
    "cases": "paper",
    "opponent": "mixed",
    "method": "fast-lin",
    "p": math.inf,
    "sensor": "paper-literal",
    "sigma_fig5": 0.4,
    "eps_fig5": 0.1,
    "eps_fig6": (0.0, 0.1, 0.2, 0.3, 0.4, 1.0),
    "radius": 0.5,
}
"""The paper's setting as the pages' parameters (the model: the network CARRL defends). The
sensor is the paper's words taken literally (``PAPER_LITERAL``: eps on the position, zero on the
gap); our default, ``sensed-position``, also covers the gap the position moves, so a page that
runs it must not call its column "paper"."""


CARTPOLE_SETTING: dict[str, Any] = {
    "seeds": 5,
    "episodes": 100,
    "sigma": CARTPOLE_NOISE_SIGMA,
    "eps": 0.05,
    "method": "fast-lin",
    "p": math.inf,
    "net_arch": (4, 4),
}
"""The paper's CartPole setting (Sec. 5.2) as the CartPole page's parameters."""


def setting_differences(parameters: Mapping[str, Any],
                        setting: Mapping[str, Any] = PAPER_SETTING) -> list[str]:
    """``"name = ours (paper: theirs)"`` for every given parameter that differs from the paper's.

    Only the keys of ``setting`` (default ``PAPER_SETTING``) that ``parameters`` holds are
    compared; an unknown key raises ``ValueError`` (a page must not compare a setting the paper
    does not define).

    :param parameters: a page's parameters by name.
    :param setting: the paper's setting.
    """
    unknown = set(parameters) - set(setting)
    if unknown:
        raise ValueError(f"not part of the paper's setting: {sorted(unknown)}")
    out = []
    for name, value in parameters.items():
        paper = setting[name]
        same = (tuple(value) == tuple(paper)) if isinstance(paper, tuple) else value == paper
        if not same:
            out.append(f"{name} = {value!r} (paper: {paper!r})")
    return out


def paper_label(parameters: Mapping[str, Any],
                setting: Mapping[str, Any] = PAPER_SETTING) -> str:
    """The header of the paper's column: ``"paper"`` when ``parameters`` equal the paper's setting
    (``setting``), otherwise ``"paper (for another setting: ...)"`` listing the differences.

    :param parameters: a page's parameters by name.
    :param setting: the paper's setting.
    """
    differences = setting_differences(parameters, setting)
    if not differences:
        return "paper"
    return "paper (for another setting: " + "; ".join(differences) + ")"


CLAIMS: dict[str, str] = {
    "fig1_inflate": "Note this is different from simply inflating the obstacle radius, since "
                    "the action values contain information about environment dynamics, e.g., "
                    "blue agent's cooperativeness",
    "fig3_nominal": "Increasing the magnitude of adversarial, or noisy perturbation, eps_adv, "
                    "sigma drastically 1) increases the average number of collisions [...] "
                    "(at eps=0)",
    "fig3_collisions": "an increasing robustness parameter, eps, decreases the number of "
                       "collisions in the existence of adversarial attacks, or noise",
    "fig3_reward": "an increasing robustness parameter eps increases the reward for several "
                   "magnitudes of adversarial attacks or noise (e.g., eps_adv=0.17m, "
                   "sigma=0.28m) while eps < ~0.2",
    "fig3_strongest": "the importance of the proposed defense is highest under strong "
                      "perturbations, as seen in the strong slopes of the curves eps_adv=0.23m "
                      "and sigma=0.55m",
    "fig3_unperturbed": "the CARRL policy only marginally reduces the reward under no "
                        "perturbations, sigma=0, eps_adv=0",
    "fig3_runs_away": "the reward drops significantly for eps>~0.1, because the agent "
                      "\"runs away\" from the obstacle and never reaches the goal",
    "fig4_fgst": "the magnitude of the adversarial attack, eps_adv, is linearly correlated with "
                 "the best robustness, eps (i.e., one that maximizes the reward under a given "
                 "attack magnitude)",
    "fig4_noise": "this correlation does not exist when defending against noise",
    "fig5": "The nominal DQN policy [...] fails to avoid the obstacle due to the added noise. "
            "The CARRL policy (eps=0.1) [...] successfully reaches the goal while avoiding a "
            "collision",
    "fig6_caution": "An increasing robustness parameter eps (left to right) increases the "
                    "agent's conservatism, i.e., the agent avoids the obstacle with a greater "
                    "safety distance",
    "fig6_eps1": "the agent \"runs away\" from the obstacle and never reaches the goal, also "
                 "seen in Fig. 6(f) [eps = 1.0]",
}
"""The paper's claims checked by the Fig. 3-6 pages, quoted (Sec. 5.1 and the captions; Fig. 1's
on the Fig. 3 page)."""


CARTPOLE_CLAIMS: dict[str, str] = {
    "nominal": "The reward of a nominal DQN drops from 199 [...] under uniform noise",
    "noise": "The reward of a nominal DQN drops from 199 to 141 under uniform noise with "
             "sigma=.25 added to all observations",
    "carrl": "CARRL, however, considers the worst-case state [...] resulting in a policy that "
             "recovers a reward of 180 with eps=.05, under the same noise conditions",
    "generalize": "Experiments in cartpole show that the increased robustness to noise can "
                  "generalize to another domain",
    "vector_eps": "the observation vector (network input) could have elements with "
                  "substantially different scales [...] motivating our extension with eps as a "
                  "vector",
}
"""The paper's CartPole claims (Sec. 5.2) and its motivation of a vector eps (Sec. 1), quoted."""


@dataclass(frozen=True)
class Threshold:
    """A rule's bounds: ``reproduced`` (and ``partly`` where the rule has a second), and whence."""

    reproduced: float
    partly: float | None
    source: str

    @property
    def pair(self) -> tuple[float, float]:
        """``(reproduced, partly)``, the two bounds ``at_most``/``at_least`` take."""
        if self.partly is None:
            raise ValueError(f"this threshold has one bound only ({self.source})")
        return self.reproduced, self.partly


PARTLY_FACTOR = 2.0
"""Where the paper gives an approximate number ("~2 ms"), "partly" reaches to this multiple of
it: our convention for "~", the one threshold here that is not the paper's."""

THRESHOLDS: dict[str, Threshold] = {
    "runtime_pass": Threshold(2.0, 2.0 * PARTLY_FACTOR, "the certified pass took ~2 ms against "
                              "~1 ms for the nominal pass: 2x (Sec. 5.1)"),
    "runtime_decision": Threshold(20.0, 20.0 * PARTLY_FACTOR, "querying the policy took ~20 ms "
                                  "against ~1 ms: 20x (Sec. 5.1)"),
    "runtime_queries": Threshold(1.0 / 5.0, 1.0, "'could be reduced by parallelizing the action "
                                 "queries': one pass over 11 actions at least 5x faster than 11 "
                                 "queries (half the 11x that no overhead would give) reproduces "
                                 "it, faster at all is partly"),
    "runtime_scaling": Threshold(1.2, 2.0, "'the runtime scales linearly with the network "
                                 "size' (Weng et al. 2018): time ~ weights^k, k = 1 with 20 % "
                                 "for measurement; below quadratic, partly"),
    "tightness": Threshold(0.10, 0.35, "'within 10% error of the true bound' (Sec. 1); partly "
                           "up to 35 %, the largest gap to LP-based bounds Weng et al. 2018 "
                           "report"),
    "fig4_correlated": Threshold(0.7, None, "'linearly correlated': Pearson r >= 0.7, "
                                 "conventionally strong, with its 95 % interval above 0"),
    "fig4_uncorrelated": Threshold(0.5, None, "'does not exist': |r| < 0.5, below a moderate "
                                   "correlation, with its 95 % interval containing 0"),
    "typical": Threshold(0.5, None, "'can generalize' over trained networks: more than half of "
                         "them, the Clopper-Pearson 95 % interval above one half"),
    "rank_strong": Threshold(0.5, None, "our hypothesis: Spearman |rho| >= 0.5 of the stated "
                             "sign, with its interval excluding 0"),
}
"""Every threshold of the pages' rules, with where it comes from (one place; the pages and
``carrl.paper.robustness_claims`` read them here)."""


UNPERTURBED_EPS = 0.1
"""The eps at which "CARRL only marginally reduces the reward under no perturbations" is judged:
the paper's Fig. 5 eps and where its "reward drops significantly for eps > ~0.1" begins. The
rule (``carrl.paper.robustness_claims.fig3_claims``) has no threshold of its own: "marginally"
is read against what the same paragraph calls drastic, the nominal DQN's reward loss under the
strongest perturbations."""


CARTPOLE_NUMBERS: dict[str, float] = {"nominal": 199.0, "noisy": 141.0, "carrl_paper": 180.0}
"""The paper's CartPole rewards (Sec. 5.2): the nominal DQN, the DQN under uniform noise
sigma = 0.25 and CARRL at eps = 0.05 under the same noise (steps balanced, of at most 200)."""

PAPER_PRECISION = 0.5
"""The paper reports these rewards in whole steps: each stands for its value ± 0.5."""

CARTPOLE_SOLVED = 195.0
"""gym's threshold for CartPole-v0 "solved" (a mean reward of 195 over 100 episodes): the
nominal DQN's reward at least this is the paper's 199 reproduced (the paper's 199 is itself
above it); at least 180, the paper's CARRL level, partly."""
