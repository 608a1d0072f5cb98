"""Log collision-avoidance episodes to rerun ``.rrd`` recordings, offline.

Why: a static trajectory plot hides *why* the agent turned. A recording lets a reader scrub through
an episode in the rerun viewer (``rerun file.rrd``) and see, step by step, where the other agent
really was, where the (perturbed) observation put it, the eps-box CARRL guarded against, each
action's nominal Q-value and certified lower bound, and the action taken.

``record_episode`` takes plain arrays; ``record_rollout`` takes one episode of a
``carrl.domains.collision_avoidance.rollouts.rollout`` result. Entities written (world units are
metres, the ``step`` timeline counts decisions; rerun's 2-D view draws the y axis pointing down):

- ``world/goals`` (static): both goals, labelled.
- ``world/agent``, ``world/other``: true positions as discs of the agents' radii.
- ``world/other_observed``: the observed position of the other agent, as a disc of its radius.
- ``world/eps_box``: the eps-box around the observed position (a rotated rectangle, since eps is
  given in the agent's ego frame).
- ``world/agent_path``, ``world/other_path``: the true paths so far.
- ``q/<a>`` and ``q_lower/<a>``: per-action nominal Q-value and certified lower bound, each
  series named by the heading change the action stands for, in whole degrees (``ACTION_SERIES``:
  ``-30deg`` ... ``0deg`` (straight ahead) ... ``30deg``; positive turns counter-clockwise).
- ``decision/heading_change_deg``: the chosen action as the heading change it stands for, in
  degrees (the view "chosen action" shows it); ``decision/action``: its index (0-10, as in the
  model); ``decision/certificate``: the solution certificate, a certified bound on the value
  (in Q units) the chosen action can give up against the best one anywhere in the eps-box (0:
  the choice is certified; ``carrl.policy``), where one is given; ``decision/outcome`` (text
  log, last step).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from carrl.domains.collision_avoidance.dynamics import ACTIONS, OTHER_POSITION, ego_frame
from carrl.domains.recording import send_q_series
from carrl.figures import AGENT_COLORS
from carrl.io import atomic_write

__all__ = ["ACTION_SERIES", "record_episode", "record_rollout"]

# One series name per action: its heading change in degrees ("+" would need escaping in an
# entity path, so positive changes carry no sign).
ACTION_SERIES: tuple[str, ...] = tuple(f"{round(float(np.degrees(a)))}deg" for a in ACTIONS)

# The figures' colours (RL agent blue, other agent red), as 0-255 RGB for rerun.
_AGENT_COLOR, _OTHER_COLOR = (
    tuple(int(hex_color[i : i + 2], 16) for i in (1, 3, 5)) for hex_color in AGENT_COLORS
)
_OBSERVED_COLOR = (*_OTHER_COLOR, 80)  # the other agent where the RL agent saw it: faint red
_BOX_COLOR = (20, 20, 20)


def _check_finite(name: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")


def _as_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        wanted = tuple("T" if want is None else want for want in shape)
        raise ValueError(f"{name} must have shape {wanted}, got {array.shape}")
    _check_finite(name, array)
    return array


def _blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="world", name="scene (m)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="q", name="nominal Q(s_obs, a)"),
                rrb.TimeSeriesView(origin="q_lower", name="certified lower bound Q_L(s_obs, a)"),
                rrb.TimeSeriesView(origin="decision", contents="decision/heading_change_deg",
                                   name="chosen action: heading change (deg)"),
                rrb.TimeSeriesView(origin="decision", contents="decision/certificate",
                                   name="solution certificate (Q units)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def record_episode(
    path: str | os.PathLike[str],
    *,
    positions: np.ndarray,
    goals: np.ndarray,
    radii: np.ndarray,
    observed_other: np.ndarray,
    actions: np.ndarray,
    q_values: np.ndarray,
    q_lower: np.ndarray | None = None,
    certificate: np.ndarray | None = None,
    eps: float | np.ndarray = 0.0,
    outcome: str | None = None,
    name: str | None = None,
) -> Path:
    """Write one episode to a rerun ``.rrd`` file at ``path`` (atomically) and return the path.

    Shapes: T decisions, A = 11 actions (named by ``ACTION_SERIES``). The eps box is drawn in
    the agent's ego frame.

    :param path: the ``.rrd`` file to write.
    :param positions: ``(T+1, 2, 2)`` true positions of [agent, other] at reset and after every
        step.
    :param goals: ``(2, 2)`` their goals.
    :param radii: ``(2,)`` their radii (m), > 0.
    :param observed_other: ``(T, 2)`` where the agent saw the other agent (world frame) before
        each decision.
    :param actions: ``(T,)`` action indices.
    :param q_values: ``(T, A)`` nominal Q-values of the observation.
    :param q_lower: ``(T, A)`` the certified lower bounds (None for a nominal policy).
    :param certificate: ``(T,)`` each decision's solution certificate, ``>= 0`` (None: none).
    :param eps: the robustness radius CARRL used: a scalar, the two position half-widths
        ``(p_par, p_orth)``, or the whole per-dimension vector (its ``OTHER_POSITION`` entries).
    :param outcome: a text logged at the end (None: none).
    :param name: the recording id (default the file's stem).
    """
    positions = _as_array("positions", positions, (None, 2, 2))
    steps = positions.shape[0] - 1
    if steps < 1:
        raise ValueError("positions must hold at least the reset and one step (T+1 >= 2 rows)")
    goals = _as_array("goals", goals, (2, 2))
    radii = _as_array("radii", radii, (2,))
    if np.any(radii <= 0):
        raise ValueError(f"radii must be positive, got {radii}")
    observed = _as_array("observed_other", observed_other, (steps, 2))
    actions_f = _as_array("actions", actions, (steps,))
    if np.any(actions_f != np.round(actions_f)) or np.any(actions_f < 0):
        raise ValueError("actions must be non-negative integers")
    q_values = _as_array("q_values", q_values, (steps, len(ACTION_SERIES)))
    n_actions = q_values.shape[1]
    if np.any(actions_f >= n_actions):
        raise ValueError(f"actions must be < {n_actions} (the number of Q-value columns)")
    if q_lower is not None:
        q_lower = _as_array("q_lower", q_lower, (steps, n_actions))
    if certificate is not None:
        certificate = _as_array("certificate", certificate, (steps,))
        if np.any(certificate < 0):
            raise ValueError("certificate must be >= 0 (a bound on the value given up)")
    half = np.asarray(eps, dtype=float)
    if half.ndim == 0:
        half = np.full(2, float(half))
    elif half.ndim == 1 and half.size > max(OTHER_POSITION):
        half = half[list(OTHER_POSITION)]
    if half.shape != (2,):
        raise ValueError(
            f"eps must be a scalar, (2,) or a per-dimension vector of length > "
            f"{max(OTHER_POSITION)}, got shape {np.shape(eps)}"
        )
    _check_finite("eps", half)
    if np.any(half < 0):
        raise ValueError("eps must be >= 0")

    agent_path = positions[:, 0]
    # The ego frame of each decision: e_par from the agent towards its goal, e_orth to its left.
    _, e_par, e_orth, _ = ego_frame(agent_path[:steps], goals[0][None], np.zeros(steps))
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=float) * half

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("carrl", recording_id=name or path.stem, send_properties=False)
    rec.log(
        "world/goals",
        rr.Points2D(goals, radii=0.2, colors=[_AGENT_COLOR, _OTHER_COLOR], labels=["goal", "goal"]),
        static=True,
    )
    # Columnar logging (one call per entity, not per step): recording a 240-step episode
    # step by step took ~1.5 s, mostly per-call overhead.
    every_step = [rr.TimeColumn("step", sequence=np.arange(steps + 1))]
    decisions = [rr.TimeColumn("step", sequence=np.arange(steps))]
    for entity, who, color in (("agent", 0, _AGENT_COLOR), ("other", 1, _OTHER_COLOR)):
        rec.send_columns(
            f"world/{entity}",
            every_step,
            rr.Points2D.columns(positions=positions[:, who], radii=np.full(steps + 1, radii[who]),
                                colors=np.tile(color, (steps + 1, 1))),
        )
        rec.send_columns(
            f"world/{entity}_path",
            every_step,
            rr.LineStrips2D.columns(strips=[positions[: t + 1, who] for t in range(steps + 1)],
                                    colors=np.tile(color, (steps + 1, 1))),
        )
    rec.send_columns(
        "world/other_observed",
        decisions,
        rr.Points2D.columns(positions=observed, radii=np.full(steps, radii[1]),
                            colors=np.tile(_OBSERVED_COLOR, (steps, 1)),
                            labels=["observed"] * steps),
    )
    if np.any(half > 0):
        boxes = (observed[:, None, :] + corners[None, :, :1] * e_par[:, None, :]
                 + corners[None, :, 1:] * e_orth[:, None, :])  # (T, 5, 2)
        rec.send_columns(
            "world/eps_box",
            decisions,
            rr.LineStrips2D.columns(strips=list(boxes), colors=np.tile(_BOX_COLOR, (steps, 1))),
        )
    send_q_series(rec, "", decisions, ACTION_SERIES, q_values, q_lower)
    rec.send_columns("decision/action", decisions, rr.Scalars.columns(scalars=actions_f))
    if certificate is not None:
        rec.send_columns("decision/certificate", decisions,
                         rr.Scalars.columns(scalars=certificate))
    rec.send_columns("decision/heading_change_deg", decisions,
                     rr.Scalars.columns(scalars=np.degrees(ACTIONS[actions_f.astype(int)])))
    rec.set_time("step", sequence=steps)
    if outcome is not None:
        rec.log("decision/outcome", rr.TextLog(outcome))

    def write(temporary: Path) -> None:
        rec.save(temporary, default_blueprint=_blueprint())
        rec.flush()
        rec.disconnect()

    return atomic_write(path, write)


def record_rollout(
    path: str | os.PathLike[str],
    trajectories: Any,
    index: int,
    eps: float | np.ndarray = 0.0,
    *,
    bounds: bool = True,
    name: str | None = None,
) -> Path:
    """Record episode ``index`` of a ``carrl.domains.collision_avoidance.rollouts.rollout`` result
    (a ``Trajectories``).

    ``eps`` is the robustness radius the rolled-out policy used (for the box); ``bounds=False``
    omits the lower bounds and the solution certificates (for a nominal DQN, whose "bounds"
    are its Q-values).

    :param path: the ``.rrd`` file to write.
    :param trajectories: the ``Trajectories`` of ``rollout``.
    :param index: the episode's index in it.
    :param eps: the policy's robustness radius (as ``record_episode``'s ``eps``).
    :param bounds: record the lower bounds.
    :param name: the recording id (default the file's stem).
    """
    (episode,) = trajectories.episodes([index])
    i, steps = int(index), len(episode.positions) - 1
    return record_episode(
        path,
        positions=episode.positions,
        goals=episode.goals,
        radii=episode.radii,
        observed_other=episode.observed[:steps],
        actions=trajectories.actions[:steps, i],
        q_values=trajectories.q_values[:steps, i],
        q_lower=trajectories.q_lower[:steps, i] if bounds else None,
        certificate=trajectories.certificate[:steps, i] if bounds else None,
        eps=eps,
        outcome=f"{episode.outcome} after {steps} steps against {episode.opponent}",
        name=name,
    )
