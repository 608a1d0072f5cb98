"""Log highway episodes to rerun ``.rrd`` recordings (ours), beside
``carrl.domains.collision_avoidance.recording``'s.

A recording shows, decision by decision, every car where it really was, where the sensor put the
4 cars the ego car observes, the eps boxes CARRL guarded against around those sensed positions,
each action's nominal Q-value and certified lower bound, and the action taken. World units are
metres (``x`` along the road, ``y`` across it; rerun's 2-D view draws ``y`` pointing down, as
highway-env's own renderer does); the ``step`` timeline counts decisions (1 per second).

Entities: ``world/lanes`` (static lane markings), ``world/ego`` and ``world/others`` (true cars
as 5 x 2 m boxes), ``world/sensed`` (the observed cars' sensed centres), ``world/eps_boxes`` (the
boxes CARRL assumed the true centres to lie in), ``q/<ACTION>``, ``q_lower/<ACTION>`` (series
named by highway-env's meta-actions: ``LANE_LEFT``, ``IDLE``, ...), ``decision/action`` (the
action's index), ``decision/action_name`` (its name, as text) and ``decision/outcome``.
Several episodes (e.g. the DQN and CARRL on the same episode and noise) go into one file as
separate recordings' worth of entities under a prefix each.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from carrl.domains.collision_avoidance.recording import (
    _AGENT_COLOR,
    _BOX_COLOR,
    _OBSERVED_COLOR,
    _OTHER_COLOR,
)
from carrl.domains.highway.env import ACTIONS
from carrl.domains.highway.rollouts import HighwayEpisode
from carrl.domains.recording import check_labels, send_q_series
from carrl.io import atomic_write

__all__ = ["CAR_HALF_SIZE", "LANE_WIDTH", "record_highway"]

CAR_HALF_SIZE = (2.5, 1.0)
"""Half length and half width of highway-env's cars (5 x 2 m)."""
LANE_WIDTH = 4.0
LANES = 3


def _check(episode: HighwayEpisode) -> None:
    if not isinstance(episode, HighwayEpisode):
        raise TypeError(f"expected a HighwayEpisode, got {type(episode).__name__}")
    for name in ("vehicles", "q_values", "q_lower", "eps"):
        if not np.isfinite(getattr(episode, name)).all():
            raise ValueError(f"the episode's {name} contain NaN or inf")
    if episode.vehicles.shape[0] != episode.steps + 1 or episode.q_values.shape != (
            episode.steps, len(ACTIONS)):
        raise ValueError("the episode's arrays disagree on its number of steps")


def _blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    scenes = [rrb.Spatial2DView(origin=f"{p}/world", name=f"{p}: road (m)") for p in prefixes]
    series = [rrb.TimeSeriesView(origin=f"{p}/{what}", name=f"{p}: {label}")
              for p in prefixes
              for what, label in (("q", "nominal Q(s_obs, a)"),
                                  ("q_lower", "certified lower bound Q_L(s_obs, a)"))]
    series += [rrb.TextLogView(origin=f"{p}/decision", name=f"{p}: action taken, outcome")
               for p in prefixes]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*scenes), rrb.Vertical(*series), column_shares=[3, 2]),
        collapse_panels=True,
    )


def _log_episode(rec: rr.RecordingStream, prefix: str, episode: HighwayEpisode,
                 bounds: bool) -> None:
    steps, n_cars = episode.steps, episode.vehicles.shape[1]
    x_min, x_max = episode.vehicles[..., 0].min() - 50, episode.vehicles[..., 0].max() + 50
    edges = np.arange(LANES + 1) * LANE_WIDTH - LANE_WIDTH / 2
    rec.log(f"{prefix}/world/lanes",
            rr.LineStrips2D([[[x_min, y], [x_max, y]] for y in edges], colors=[(150, 150, 150)]),
            static=True)
    every_step = [rr.TimeColumn("step", sequence=np.arange(steps + 1))]
    decisions = [rr.TimeColumn("step", sequence=np.arange(steps))]
    half = np.broadcast_to(CAR_HALF_SIZE, (n_cars - 1, 2))
    rec.send_columns(f"{prefix}/world/ego", every_step, rr.Boxes2D.columns(
        centers=episode.vehicles[:, 0, :2], half_sizes=np.tile(CAR_HALF_SIZE, (steps + 1, 1)),
        colors=np.tile(_AGENT_COLOR, (steps + 1, 1))))
    rec.send_columns(f"{prefix}/world/others", every_step, rr.Boxes2D.columns(
        centers=episode.vehicles[:, 1:, :2].reshape(-1, 2),
        half_sizes=np.tile(half, (steps + 1, 1)),
        colors=np.tile(_OTHER_COLOR, ((steps + 1) * (n_cars - 1), 1)),
    ).partition([n_cars - 1] * (steps + 1)))
    present = episode.present
    counts = present.sum(axis=1).tolist()
    sensed = episode.sensed[present]
    rec.send_columns(f"{prefix}/world/sensed", decisions, rr.Points2D.columns(
        positions=sensed, radii=np.full(len(sensed), 0.6),
        colors=np.tile(_OBSERVED_COLOR, (len(sensed), 1))).partition(counts))
    if np.any(episode.eps > 0):
        rec.send_columns(f"{prefix}/world/eps_boxes", decisions, rr.Boxes2D.columns(
            centers=sensed, half_sizes=episode.eps[present],
            colors=np.tile(_BOX_COLOR, (len(sensed), 1))).partition(counts))
    send_q_series(rec, f"{prefix}/", decisions, ACTIONS, episode.q_values,
                  episode.q_lower if bounds else None)
    rec.send_columns(f"{prefix}/decision/action", decisions,
                     rr.Scalars.columns(scalars=episode.actions.astype(np.float64)))
    for t, action in enumerate(episode.actions[:steps]):  # the index above, by its name
        rec.set_time("step", sequence=t)
        rec.log(f"{prefix}/decision/action_name", rr.TextLog(ACTIONS[int(action)]))
    rec.set_time("step", sequence=steps)
    rec.log(f"{prefix}/decision/outcome",
            rr.TextLog(f"{episode.outcome} after {steps} decisions, mean speed "
                       f"{episode.speed:.1f} m/s"))


def record_highway(
    path: str | os.PathLike[str],
    episodes: Sequence[HighwayEpisode],
    labels: Sequence[str],
    *,
    bounds: Sequence[bool] | None = None,
    name: str | None = None,
) -> Path:
    """Write ``episodes`` (e.g. the DQN and CARRL on one episode) to one ``.rrd`` file, atomically.

    Each episode's entities go under its label (``"dqn/world/ego"``, ``"carrl/q_lower/IDLE"``).
    ``bounds[i]``: log episode ``i``'s lower bounds (default: where its eps is not 0; a nominal
    DQN's "bounds" are its Q-values).

    :param path: the ``.rrd`` file to write.
    :param episodes: the recorded episodes (``highway_rollout``).
    :param labels: one distinct identifier per episode, its entities' prefix.
    :param bounds: per episode, whether to log its lower bounds (see above).
    :param name: the recording id (default the file's stem).
    """
    check_labels(episodes, labels)
    for episode in episodes:
        _check(episode)
    bounds = [bool(np.any(e.eps > 0)) for e in episodes] if bounds is None else list(bounds)
    if len(bounds) != len(episodes):
        raise ValueError("bounds needs one flag per episode")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("carrl", recording_id=name or path.stem, send_properties=False)
    for episode, label, bound in zip(episodes, labels, bounds, strict=True):
        _log_episode(rec, label, episode, bound)

    def write(temporary: Path) -> None:
        rec.save(temporary, default_blueprint=_blueprint(labels))
        rec.flush()
        rec.disconnect()

    return atomic_write(path, write)
