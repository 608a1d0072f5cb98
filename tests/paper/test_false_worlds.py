"""Every rule can say "not reproduced": synthetic worlds where a claim is false (CARRL has no
effect; the best eps is a step; the reward falls with eps; the best eps is constant; the gain
shrinks with the magnitude) and one where it holds. Fig. 3 and Fig. 4 on sweep rows, the other
pages' rules on the estimates their pages hand them.

The worlds are sweep rows built from outcome rates, not random draws: episode ``i`` collides when
its fixed quantile ``u_i`` (a low-discrepancy sequence, so both halves of ``split_episodes`` get
the same share) is below the point's collision rate, so the verdicts are exact. Where a fix changed
a rule, the old rule is applied beside it to show the verdict it gave.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from carrl.experiments.stats import best_eps_bootstrap, summarize
from carrl.paper.claims import (
    NOT,
    PARTLY,
    REPRODUCED,
    Estimate,
    at_least,
    at_most,
    both_hold,
    correlated,
    differs_beyond_chance,
    higher_than,
    holds_typically,
    increasing,
    largest,
    lower_than,
    lower_than_all,
    matches_paper,
    rank_correlated,
)
from carrl.paper.protocol import CLAIMS, RobustnessGrid, with_unperturbed
from carrl.paper.robustness_claims import (
    CYCLE,
    best_row,
    cross_fit,
    fig3_claims,
    fig4_claims,
    line_beats_step,
    paired_reward_loss,
    point,
    split_episodes,
    strongest_gain,
)

EPISODES = 200
FGST = (0.05, 0.1, 0.17, 0.23, 0.3)
UNIFORM = (0.1, 0.28, 0.4, 0.55)
GRID = RobustnessGrid(eps=(0.0, 0.05, 0.1, 0.2, 0.4), fgst=FGST, uniform=UNIFORM,
                      named_fgst=(0.17, 0.23), named_uniform=(0.28, 0.55), seeds=(0,),
                      episodes=EPISODES, comparison_eps=(0.0, 0.1))
U = (np.arange(EPISODES) * 0.6180339887498949) % 1.0  # each episode's fixed quantile
V = (np.arange(EPISODES) * 0.7548776662466927) % 1.0  # a second one, for timeouts
N_BOOT = 200  # bootstrap replicates: enough for these worlds' wide margins


def points(grid: RobustnessGrid = GRID):
    yield "none", 0.0
    for kind, magnitudes in (("fgst", grid.fgst), ("uniform", grid.uniform)):
        for m in magnitudes:
            yield kind, m


def world(collide, timeout=lambda kind, m, eps: 0.0, grid: RobustnessGrid = GRID) -> pd.DataFrame:
    """Sweep rows in which episode i collides where ``U[i] < collide(kind, m, eps)`` and times
    out (if it did not collide) where ``V[i] < timeout(kind, m, eps)``; else it reaches its goal."""
    frames = []
    for kind, m in points(grid):
        for eps in grid.eps:
            collided = U < collide(kind, m, eps)
            timed_out = ~collided & (V < timeout(kind, m, eps))
            reached = ~collided & ~timed_out
            frames.append(pd.DataFrame({
                "perturbation": kind, "magnitude": m, "eps": eps, "seed": 0,
                "episode": np.arange(EPISODES), "collided": collided.astype(float),
                "timed_out": timed_out.astype(float), "reached_goal": reached.astype(float),
                "reward": np.where(collided, -0.25, np.where(reached, 1.0, 0.0)),
                "steps": 10.0, "certified_rate": 1.0}))
    return pd.concat(frames, ignore_index=True)


def verdicts(claims) -> dict[str, list[str]]:
    by_key = {text: key for key, text in CLAIMS.items()}
    out: dict[str, list[str]] = {}
    for claim in claims:
        out.setdefault(by_key[claim.paper], []).append(claim.verdict)
    return out


def works(kind, m, eps):
    """CARRL as the paper says: collisions rise with the magnitude and fall with eps."""
    return 0.05 + min(0.9, 1.5 * m) * max(0.0, 1.0 - eps / (0.4 * m)) if m > 0 else 0.05


def runs_away(kind, m, eps):
    return min(1.0, 3.0 * max(0.0, eps - 0.15))


def no_effect(kind, m, eps):
    return 0.05 + m


# ------------------------------------------------------------------------------------- Fig. 3


def test_the_true_world_is_reproduced() -> None:
    got = verdicts(fig3_claims(world(works, runs_away), GRID, n_boot=N_BOOT))
    assert got == {key: [REPRODUCED] * len(v) for key, v in got.items()}
    assert len(got["fig3_collisions"]) == len(got["fig3_reward"]) == 4
    assert len(got["fig3_strongest"]) == 2 and len(got["fig3_runs_away"]) == 3


def test_a_world_where_carrl_has_no_effect_is_not_reproduced() -> None:
    got = verdicts(fig3_claims(world(no_effect), GRID, n_boot=N_BOOT))
    for key in ("fig3_collisions", "fig3_reward", "fig3_strongest", "fig3_runs_away"):
        assert got[key] == [NOT] * len(got[key]), key
    # What is true there stays true: the perturbation hurts, and CARRL costs nothing.
    assert got["fig3_nominal"] == [REPRODUCED, REPRODUCED]
    assert got["fig3_unperturbed"] == [REPRODUCED]


def test_a_world_where_the_perturbation_does_not_hurt_is_not_reproduced() -> None:
    got = verdicts(fig3_claims(world(lambda kind, m, eps: 0.05), GRID, n_boot=N_BOOT))
    assert got["fig3_nominal"] == [NOT, NOT]


def carrl_costs(unperturbed_collisions: float):
    """``works``, but CARRL at eps >= 0.1 collides at this rate without any perturbation."""
    def collide(kind, m, eps):
        if kind == "none" and eps >= 0.1:
            return unperturbed_collisions
        return works(kind, m, eps)
    return collide


def test_an_unperturbed_loss_as_large_as_the_attacks_is_not_reproduced() -> None:
    # FGST 0.23 m (GRID.strongest) costs the nominal DQN 0.05 -> 0.395 collisions; CARRL more
    got = verdicts(fig3_claims(world(carrl_costs(0.45)), GRID, n_boot=N_BOOT))
    assert got["fig3_unperturbed"] == [NOT]
    # a little less than the attack costs, inside its interval: partly
    got = verdicts(fig3_claims(world(carrl_costs(0.35)), GRID, n_boot=N_BOOT))
    assert got["fig3_unperturbed"] == [PARTLY]


def test_the_unperturbed_rule_has_no_threshold_of_its_own() -> None:
    # Perturbations that cost nothing, CARRL a little (0.03 in reward): the old fixed threshold
    # at_most(drop, 0.05, 0.10) said "reproduced"; against what the attacks cost, it is not.
    frame = world(lambda kind, m, eps: 0.05 + (0.024 if kind == "none" and eps >= 0.1 else 0))
    got = verdicts(fig3_claims(frame, GRID, n_boot=N_BOOT))
    assert got["fig3_unperturbed"] == [NOT]
    drop = paired_reward_loss(frame, ("none", 0.0, 0.0), ("none", 0.0, 0.1), n_boot=N_BOOT)
    assert drop.mean == pytest.approx(0.025 * 1.25, abs=0.01)
    assert at_most(drop, 0.05, 0.10).verdict == REPRODUCED


def test_paired_reward_loss_pairs_episodes_and_refuses_unpaired_points() -> None:
    frame = world(works)
    loss = paired_reward_loss(frame, ("none", 0.0, 0.0), ("fgst", 0.3, 0.0), n_boot=N_BOOT)
    rows = frame[frame["eps"] == 0.0]
    expect = (rows[rows["perturbation"] == "none"]["reward"].to_numpy()
              - rows[(rows["perturbation"] == "fgst") & (rows["magnitude"] == 0.3)]["reward"]
              .to_numpy()).mean()
    assert loss.mean == pytest.approx(expect, rel=1e-12)
    short = frame.drop(frame[(frame["perturbation"] == "fgst") & (frame["episode"] == 3)].index)
    with pytest.raises(ValueError, match="same episodes"):
        paired_reward_loss(short, ("none", 0.0, 0.0), ("fgst", 0.3, 0.0))
    with pytest.raises(ValueError, match="no sweep rows"):
        paired_reward_loss(frame, ("none", 0.0, 0.0), ("pgd", 0.3, 0.0))


def winners_curse(frame: pd.DataFrame, k: int = 8) -> pd.DataFrame:
    """At eps = 0.05, under every perturbation: ``k`` choosing episodes that collide at eps = 0
    reach the goal and ``k`` judging ones that reached it time out. Over all episodes that is
    +1.25 k - k in reward, so the in-sample best is 0.05; on the judging episodes it is worse."""
    frame = frame.copy()
    base = frame[frame["eps"] == 0].set_index(["perturbation", "magnitude", "episode"])
    base = base.sort_index()
    at = frame["eps"] == 0.05
    for (kind, m), rows in frame[at].groupby(["perturbation", "magnitude"]):
        zero = base.loc[(kind, m)]
        choosing = (zero.index // CYCLE) % 2 == 0
        lucky = zero.index[choosing & (zero["collided"] == 1)][:k]
        unlucky = zero.index[~choosing & (zero["reached_goal"] == 1)][:k]
        assert len(lucky) == len(unlucky) == k
        for episodes, reward, outcome in ((lucky, 1.0, "reached_goal"),
                                          (unlucky, 0.0, "timed_out")):
            sel = rows.index[rows["episode"].isin(episodes)]
            frame.loc[sel, ["collided", "reached_goal", "timed_out"]] = 0.0
            frame.loc[sel, outcome] = 1.0
            frame.loc[sel, "reward"] = reward
    return frame


def reward_falls(kind, m, eps):
    """Timeouts from eps = 0.1 on: the reward is flat to 0.05 m, then falls."""
    return min(1.0, 2.0 * max(0.0, eps - 0.05))


def test_the_best_eps_is_judged_on_other_episodes_than_it_is_chosen_on() -> None:
    """The reward falls with eps except for a gain that lives only on the choosing episodes."""
    frame = winners_curse(world(lambda kind, m, eps: 0.2 + 0.5 * m, reward_falls))
    summary = summarize(with_unperturbed(frame), n_boot=N_BOOT)
    for kind, m in (("fgst", 0.23), ("uniform", 0.55)):
        best = best_row(summary, kind, m)
        assert best["eps"] == 0.05  # in-sample, the curse picks the lucky eps ...
        old = higher_than(Estimate.of(best, "reward"),
                          Estimate.of(point(summary, kind, m, 0.0), "reward"))
        assert old.verdict == PARTLY  # ... and the old rule called that a rise
    got = verdicts(fig3_claims(frame, GRID, n_boot=N_BOOT))
    assert got["fig3_reward"] == [NOT] * 4


def test_the_split_keeps_choosing_and_judging_apart() -> None:
    frame = world(works)
    choose, judge = split_episodes(frame)
    assert len(choose) + len(judge) == len(frame)
    assert set(choose["episode"]).isdisjoint(judge["episode"])
    for half in (choose, judge):
        for _, rows in half.groupby(["perturbation", "magnitude", "eps"]):
            assert set(rows["episode"]) == set(half["episode"])  # the same episodes everywhere
        # Both halves meet every opponent of the cycle equally often.
        counts = np.bincount(np.unique(half["episode"]) % CYCLE, minlength=CYCLE)
        assert len(set(counts)) == 1
    assert len(set(choose["episode"])) == EPISODES // 2
    with pytest.raises(ValueError, match="more than 4 episodes"):
        split_episodes(frame[frame["episode"] < CYCLE])


def shrinking_gain(kind, m, eps):
    """Every non-zero magnitude collides as often at eps = 0; CARRL removes less the stronger
    the perturbation (the paper's claim reversed)."""
    if m == 0:
        return 0.05
    return 0.35 - (0.3 * (1.0 - m / 0.6) if eps > 0 else 0.0)


def test_strongest_compares_non_zero_magnitudes_only() -> None:
    rows = with_unperturbed(world(shrinking_gain))
    for kind in ("fgst", "uniform"):
        judgement, gains = strongest_gain({m: cross_fit(rows, kind, m, max(GRID.eps))
                                           for m in (0.0, *getattr(GRID, kind))})
        assert 0.0 not in gains and judgement.verdict == NOT
        # The old rule, with magnitude 0 (gain 0) among the compared: "partly" for free.
        summary = summarize(rows, n_boot=N_BOOT)
        with_zero = {0.0: 0.0, **{m: g for m, g in gains.items()}}
        assert all(abs(g - gains[m]) < 0.05 for m, g in with_zero.items() if m > 0)
        assert largest(with_zero, max(with_zero)).verdict == PARTLY
        assert point(summary, kind, 0.0, 0.0)["collided_mean"] == pytest.approx(0.05, abs=0.01)
    got = verdicts(fig3_claims(world(shrinking_gain), GRID, n_boot=N_BOOT))
    assert got["fig3_strongest"] == [NOT, NOT]


def test_strongest_needs_two_non_zero_magnitudes() -> None:
    small = RobustnessGrid(eps=(0.0, 0.1), fgst=(0.23,), uniform=(0.55,), named_fgst=(0.23,),
                           named_uniform=(0.55,), seeds=(0,), episodes=EPISODES,
                           comparison_eps=(0.0, 0.1))
    got = verdicts(fig3_claims(world(works, grid=small), small, n_boot=N_BOOT))
    assert got["fig3_strongest"] == [NOT, NOT]


# ------------------------------------------------------------------------------------- Fig. 4

EPS4 = (0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2)
GRID4 = RobustnessGrid(eps=EPS4, fgst=FGST, uniform=UNIFORM, named_fgst=(0.17, 0.23),
                       named_uniform=(0.28, 0.55), seeds=(0,), episodes=40,
                       comparison_eps=(0.0, 0.1))


def reward_world(best_fgst: dict, best_noise: dict) -> pd.DataFrame:
    """Mean reward ``0.8 - 10 (eps - b)^2`` with ``b`` the given best eps per magnitude (0 where
    none is given), plus the same per-episode noise at every point, so the argmax is ``b``."""
    noise = 0.1 * np.sin(np.arange(GRID4.episodes))
    frames = []
    for kind, m in points(GRID4):
        b = {"fgst": best_fgst, "uniform": best_noise}.get(kind, {}).get(m, 0.0)
        for eps in EPS4:
            frames.append(pd.DataFrame({
                "perturbation": kind, "magnitude": m, "eps": eps, "seed": 0,
                "episode": np.arange(GRID4.episodes),
                "reward": 0.8 - 10.0 * (eps - b) ** 2 + noise}))
    return pd.concat(frames, ignore_index=True)


LINE = dict(zip(FGST, (0.025, 0.05, 0.075, 0.125, 0.15), strict=True))  # ~ eps_adv / 2
STEP_FIRST = dict.fromkeys(FGST, 0.05)  # the step right after magnitude 0
STEP_EARLY = dict(zip(FGST, (0.0, 0.05, 0.05, 0.05, 0.05), strict=True))
STEP_MIDDLE = dict(zip(FGST, (0.0, 0.0, 0.05, 0.05, 0.05), strict=True))
FLAT_NOISE = dict.fromkeys(UNIFORM, 0.05)  # CARRL helps, the same eps at every sigma
LINEAR_NOISE = dict(zip(UNIFORM, (0.025, 0.075, 0.1, 0.15), strict=True))


def fig4(best_fgst: dict, best_noise: dict) -> tuple[str, str]:
    claims, _ = fig4_claims(reward_world(best_fgst, best_noise), n_boot=200)
    return claims[0].verdict, claims[1].verdict


def old_fig4a(best_fgst: dict) -> str:
    """The old rule: Pearson's r over every magnitude, magnitude 0 included."""
    frame = with_unperturbed(reward_world(best_fgst, FLAT_NOISE))
    r = best_eps_bootstrap(frame, n_boot=200).r.set_index("perturbation").loc["fgst"]
    return correlated(Estimate(r["r"], r["r_lo"], r["r_hi"])).verdict


def test_fig4_true_world_is_reproduced() -> None:
    assert fig4(LINE, FLAT_NOISE) == (REPRODUCED, REPRODUCED)


@pytest.mark.parametrize(("step", "old"), [(STEP_FIRST, PARTLY), (STEP_EARLY, REPRODUCED),
                                           (STEP_MIDDLE, REPRODUCED)])
def test_fig4a_a_step_is_not_a_line(step: dict, old: str) -> None:
    assert old_fig4a(step) == old  # magnitude 0 anchored a "correlation"
    assert fig4(step, FLAT_NOISE)[0] == NOT


def test_fig4a_a_constant_best_eps_is_not_reproduced() -> None:
    assert fig4({}, FLAT_NOISE)[0] == NOT
    assert fig4(dict.fromkeys(FGST, 0.1), FLAT_NOISE)[0] == NOT


def test_fig4b_a_correlation_under_noise_is_not_reproduced() -> None:
    assert fig4(LINE, LINEAR_NOISE)[1] == NOT


def test_fig4b_carrl_never_helping_under_noise_is_its_own_finding() -> None:
    claims, _ = fig4_claims(reward_world(LINE, {}), n_boot=200)
    assert claims[1].verdict == NOT
    assert "does not help under noise at any non-zero magnitude" in claims[1].ours


def test_fig4_says_whether_magnitude_zero_lies_on_the_line() -> None:
    claims, r = fig4_claims(reward_world(LINE, FLAT_NOISE), n_boot=200)
    assert "at magnitude 0, the unperturbed best ε is 0 m" in claims[0].ours
    assert set(r["magnitudes"]) == {len(FGST), len(UNIFORM)}  # non-zero magnitudes only


def test_line_beats_step() -> None:
    x = np.array(FGST)
    assert line_beats_step(x, [LINE[m] for m in FGST])
    assert not line_beats_step(x, [STEP_MIDDLE[m] for m in FGST])
    assert not line_beats_step(x, [0.1] * len(FGST))
    with pytest.raises(ValueError, match="or more magnitudes"):
        line_beats_step(x[:2], [0.0, 0.1])
    with pytest.raises(ValueError, match="increase"):
        line_beats_step(x[::-1], [LINE[m] for m in FGST])


# ----------------------------------------------------------------- the other pages' rules

E = Estimate


def _same(value: float) -> Estimate:
    return E(value, value - 0.05, value + 0.05)


OTHER_PAGES = {  # claim: (its rule on a world where it is false, on one where it holds)
    "Fig. 5 (CARRL avoids what the DQN hits)": (
        lambda: both_hold(False, lower_than(_same(0.3), _same(0.3)).verdict == REPRODUCED,
                          "picture", "family"),
        lambda: both_hold(True, lower_than(_same(0.05), _same(0.4)).verdict == REPRODUCED,
                          "picture", "family")),
    "Fig. 6 (caution grows with eps)": (
        lambda: increasing([_same(0.3)] * 5),
        lambda: increasing([_same(g) for g in (0.1, 0.2, 0.3, 0.45, 0.6)])),
    "Fig. 6 (caution falls with eps)": (
        lambda: increasing([_same(g) for g in (0.6, 0.45, 0.3, 0.2, 0.1)]),
        lambda: increasing([E.exact(g) for g in (0.1, 0.2, 0.3)])),
    "Fig. 6f (eps = 1 runs away)": (
        lambda: both_hold(False, lower_than(_same(0.9), _same(0.9)).verdict == REPRODUCED,
                          "no goal", "goal rate"),
        lambda: both_hold(True, lower_than(_same(0.1), _same(0.9)).verdict == REPRODUCED,
                          "no goal", "goal rate")),
    "CartPole nominal 199": (lambda: at_least(E(150, 140, 160), 195, 180),
                             lambda: at_least(E(199, 198, 200), 195, 180)),
    "CartPole noise lowers the reward": (lambda: lower_than(E(199, 195, 200), E(199, 195, 200)),
                                         lambda: lower_than(E(141, 130, 150), E(199, 195, 200))),
    "CartPole CARRL recovers": (lambda: higher_than(E(141, 130, 150), E(141, 130, 150)),
                                lambda: higher_than(E(180, 170, 190), E(141, 130, 150))),
    "CartPole generalizes over networks": (lambda: holds_typically(E(0.0, 0.0, 0.15), 0),
                                           lambda: holds_typically(E(0.8, 0.6, 0.9), 19)),
    "CartPole asymmetry hypothesis (ours)": (
        lambda: rank_correlated(E(0.0, -0.3, 0.3), negative=True),
        lambda: rank_correlated(E(-0.7, -0.85, -0.5), negative=True)),
    "runtime: certified pass ~2x nominal": (lambda: at_most(E.exact(10.0), 2.0, 4.0, "x"),
                                            lambda: at_most(E.exact(1.8), 2.0, 4.0, "x")),
    "runtime: decision ~20x nominal": (lambda: at_most(E.exact(90.0), 20.0, 40.0, "x"),
                                       lambda: at_most(E.exact(12.0), 20.0, 40.0, "x")),
    "tightness: Fast-Lin within 10 %": (lambda: at_most(E(0.5, 0.45, 0.55), 0.10, 0.35),
                                        lambda: at_most(E(0.05, 0.04, 0.06), 0.10, 0.35)),
}


@pytest.mark.parametrize("claim", list(OTHER_PAGES))
def test_the_other_pages_rules_say_no_to_a_false_world(claim: str) -> None:
    false_world, true_world = OTHER_PAGES[claim]
    assert false_world().verdict == NOT
    assert true_world().verdict == REPRODUCED


# --- the paper's numbers, not only their directions (CartPole 141 and 180) ---------------------
def test_a_paper_number_is_checked_as_a_number() -> None:
    nominal = Estimate(200.0, 200.0, 200.0)
    like_paper = Estimate(142.0, 130.0, 150.0)  # the paper's 141 inside our interval
    assert matches_paper(like_paper, 141, 0.5, lower_than(like_paper, nominal)).verdict \
        == REPRODUCED
    # a world where noise costs little: the drop is real, 141 is not (the old rule said yes)
    mild = Estimate(190.0, 185.0, 195.0)
    assert lower_than(mild, nominal).verdict == REPRODUCED
    assert matches_paper(mild, 141, 0.5, lower_than(mild, nominal)).verdict == PARTLY
    # a world where noise costs nothing: no drop at all
    assert matches_paper(nominal, 141, 0.5, lower_than(nominal, nominal)).verdict == NOT
    # the paper's rounding: 141 stands for [140.5, 141.5]
    edge = Estimate(141.4, 141.4, 150.0)
    assert matches_paper(edge, 141, 0.5, lower_than(edge, nominal)).verdict == REPRODUCED
    assert matches_paper(edge, 141, 0.0, lower_than(edge, nominal)).verdict == PARTLY
    with pytest.raises(ValueError, match="precision"):
        matches_paper(edge, 141, -1, lower_than(edge, nominal))
    with pytest.raises(TypeError, match="Judgement"):
        matches_paper(edge, 141, 0.5, "reproduced")


def test_lower_than_all_takes_the_weakest_verdict() -> None:
    far, near = E(0.5, 0.45, 0.55), E(0.12, 0.08, 0.16)
    assert lower_than_all(E(0.0, -0.02, 0.02), {"a": far, "b": far}).verdict == REPRODUCED
    assert lower_than_all(E(0.1, 0.06, 0.14), {"a": far, "b": near}).verdict == PARTLY
    assert lower_than_all(E(0.2, 0.16, 0.24), {"a": far, "b": near}).verdict == NOT
    assert "below each of a, b" in lower_than_all(E.exact(0.0), {"a": far, "b": far}).rule
    with pytest.raises(ValueError, match="at least one reference"):
        lower_than_all(E.exact(0.0), {})
    with pytest.raises(TypeError, match="must be an Estimate"):
        lower_than_all(E.exact(0.0), {"a": 0.5})


def test_differs_beyond_chance_says_every_verdict() -> None:
    # two identical policies: no point differs
    assert differs_beyond_chance(0, 40).verdict == NOT
    # 2 of 40 at 95 %: what chance alone gives (P(X >= 2) = 0.60)
    assert differs_beyond_chance(2, 40).verdict == PARTLY
    # 8 of 40: P(X >= 8) = 0.0006 without a difference
    assert differs_beyond_chance(8, 40).verdict == REPRODUCED
    assert differs_beyond_chance(1, 1).verdict == PARTLY  # one point cannot beat chance at 5 %
    for bad in ((5, 4), (-1, 4), (1, 0), (1.5, 4)):
        with pytest.raises(ValueError):
            differs_beyond_chance(*bad)


def test_cross_fitting_judges_every_episode_once_at_the_other_halfs_choice() -> None:
    frame = winners_curse(world(lambda kind, m, eps: 0.2 + 0.5 * m, reward_falls))
    rows = with_unperturbed(frame)
    fit = cross_fit(rows, "fgst", 0.23, max(GRID.eps))
    # the lucky eps wins on the half it is lucky on; the other half chooses eps = 0
    assert fit.chosen == (0.05, 0.0)
    assert sorted(fit.rows["episode"]) == list(range(EPISODES))  # each episode judged once
    choose, judge = split_episodes(rows[(rows["perturbation"] == "fgst")
                                        & (rows["magnitude"] == 0.23)])
    judged_second = fit.rows[fit.rows["episode"].isin(judge["episode"])]
    expect = judge[judge["eps"] == 0.05].set_index("episode")["reward"]
    np.testing.assert_array_equal(judged_second.set_index("episode")["reward_best"]
                                  .loc[expect.index], expect)
    change = fit.paired("reward_best", "reward_zero", n_boot=N_BOOT)
    assert change.mean < 0  # judged without the luck, the lucky eps loses
    with pytest.raises(ValueError, match="no sweep rows"):
        cross_fit(rows, "pgd", 0.23, max(GRID.eps))
