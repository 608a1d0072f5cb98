"""Recorded MinAtar episodes and their rerun ``.rrd`` recordings (ours).

``minatar_rollout(policy, keys, perturbation)`` drives episodes ``(seed, episode)`` through
``carrl.experiments.episodes.run_episodes`` with recording on and cuts the record into one
``MinAtarEpisode`` each: per decision the true image, the image the perturbed sensor reported,
CARRL's per-pixel radii (the eps box), the action, the nominal Q-values and the certified lower
bounds. Same keys and same perturbation give the same episode and the same noise for the DQN and
for CARRL.

``record_minatar`` writes episodes to one recording. Entities per episode prefix: ``image/true``
(the game as MinAtar draws it, one colour per channel), ``image/observed`` and
``image/perturbation`` (observed minus true) as ``(channel, row, col)`` tensors, exact values,
``image/eps`` (the per-pixel radii, a tensor of the same shape), ``q/<action>`` and
``q_lower/<action>`` series, ``decision/action_name`` and ``decision/outcome`` text. The ``step``
timeline counts decisions (frames).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from carrl.domains.recording import check_labels, send_q_series
from carrl.experiments.episodes import as_policy, run_episodes
from carrl.io import atomic_write
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import Perturbation

from .batched import MinAtarBatch
from .env import picture

__all__ = ["MinAtarEpisode", "minatar_rollout", "record_minatar"]

ACTION_NAMES = ("noop", "left", "up", "right", "down", "fire")
_DIMS = ("channel", "row", "col")


@dataclass(frozen=True)
class MinAtarEpisode:
    """One recorded MinAtar episode of T decisions.

    ``true``, ``observed``, ``eps``: ``(T, C, H, W)`` the image before each decision, as the
    sensor reported it, and CARRL's per-pixel radius (0 for the DQN). ``actions`` (T,),
    ``q_values``/``q_lower`` (T, 6). ``outcome``: "game over" or "cut at the step limit".
    """

    key: tuple[int, int]
    true: np.ndarray
    observed: np.ndarray
    eps: np.ndarray
    actions: np.ndarray
    q_values: np.ndarray
    q_lower: np.ndarray
    reward: float
    outcome: str

    @property
    def steps(self) -> int:
        return len(self.actions)


def minatar_rollout(model: Any, keys: Sequence[tuple[int, int]],
                    perturbation: Perturbation | None = None, *,
                    max_steps: int = 1000) -> list[MinAtarEpisode]:
    """Drive MinAtar Breakout episodes ``keys`` with ``model`` and record them.

    :param model: a ``CARRLPolicy`` (its sensor the domain's ``PIXELS``) or a DQN.
    :param keys: the episode keys ``(seed, episode)``.
    :param perturbation: what the sensor does (None: the true images).
    :param max_steps: the episodes' step limit.
    """
    policy: CARRLPolicy = as_policy(model)
    batch = MinAtarBatch([tuple(k) for k in keys], max_steps=max_steps)
    shape = batch.shape
    result = run_episodes(batch, policy, perturbation, keys=np.asarray(keys, dtype=np.int64),
                          record=True)
    rec = result.record
    assert rec is not None
    flat = np.asarray(rec.true_obs[:1, :1], dtype=np.float64).reshape(1, -1)
    radius = policy.sensor.radius(flat, policy.errors, policy.p).reshape(shape)
    episodes = []
    for i, key in enumerate(keys):
        steps = int(result.steps[i])
        episodes.append(MinAtarEpisode(
            key=(int(key[0]), int(key[1])),
            true=np.asarray(rec.true_obs[:steps, i]).reshape(steps, *shape),
            observed=np.asarray(rec.observed_obs[:steps, i]).reshape(steps, *shape),
            eps=np.broadcast_to(radius, (steps, *shape)).copy(),
            actions=rec.actions[:steps, i].astype(np.int64),
            q_values=rec.q_values[:steps, i],
            q_lower=rec.q_lower[:steps, i],
            reward=float(result.reward[i]),
            outcome="game over" if result.collided[i] else "cut at the step limit",
        ))
    return episodes


def _blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    rows = []
    for p in prefixes:
        images = [rrb.Spatial2DView(origin=f"{p}/image/true", name=f"{p}: true image")]
        images += [rrb.TensorView(origin=f"{p}/image/{what}", name=f"{p}: {label}")
                   for what, label in (("observed", "perturbed image"),
                                       ("perturbation", "perturbed - true"),
                                       ("eps", "eps box (per-pixel radius)"))]
        series = [rrb.TimeSeriesView(origin=f"{p}/{what}", name=f"{p}: {label}")
                  for what, label in (("q", "nominal Q(s_obs, a)"),
                                      ("q_lower", "certified lower bound Q_L(s_obs, a)"))]
        rows.append(rrb.Horizontal(rrb.Grid(*images), rrb.Vertical(
            *series, rrb.TextLogView(origin=f"{p}/decision", name=f"{p}: action, outcome"))))
    return rrb.Blueprint(rrb.Vertical(*rows), collapse_panels=True)


def _log_episode(rec: rr.RecordingStream, prefix: str, episode: MinAtarEpisode,
                 bounds: bool) -> None:
    delta = episode.observed - episode.true
    span = float(max(np.abs(delta).max(), episode.eps.max(), 1e-12))
    for t in range(episode.steps):
        rec.set_time("step", sequence=t)
        rec.log(f"{prefix}/image/true", rr.Image(picture(episode.true[t])))
        rec.log(f"{prefix}/image/observed", rr.Tensor(
            episode.observed[t].astype(np.float32), dim_names=_DIMS, value_range=(-span, 1 + span)))
        rec.log(f"{prefix}/image/perturbation", rr.Tensor(
            delta[t].astype(np.float32), dim_names=_DIMS, value_range=(-span, span)))
        rec.log(f"{prefix}/image/eps", rr.Tensor(
            episode.eps[t].astype(np.float32), dim_names=_DIMS, value_range=(0.0, span)))
        rec.log(f"{prefix}/decision/action_name",
                rr.TextLog(ACTION_NAMES[int(episode.actions[t])]))
    decisions = [rr.TimeColumn("step", sequence=np.arange(episode.steps))]
    send_q_series(rec, f"{prefix}/", decisions, ACTION_NAMES, episode.q_values,
                  episode.q_lower if bounds else None)
    rec.set_time("step", sequence=episode.steps)
    rec.log(f"{prefix}/decision/outcome",
            rr.TextLog(f"{episode.outcome} after {episode.steps} frames, score "
                       f"{episode.reward:g}"))


def record_minatar(path: str | os.PathLike[str], episodes: Sequence[MinAtarEpisode],
                   labels: Sequence[str], *, name: str | None = None) -> Path:
    """Write ``episodes`` (e.g. the DQN and CARRL on one attacked episode) to one ``.rrd`` file.

    Each episode's entities go under its label; lower bounds are logged where its eps is not 0.

    :param path: the ``.rrd`` file to write (atomically).
    :param episodes: the recorded episodes (``minatar_rollout``).
    :param labels: one distinct identifier per episode.
    :param name: the recording id (default the file's stem).
    """
    check_labels(episodes, labels)
    for episode in episodes:
        if not isinstance(episode, MinAtarEpisode):
            raise TypeError(f"expected a MinAtarEpisode, got {type(episode).__name__}")
        if episode.steps == 0 or not all(np.isfinite(getattr(episode, f)).all() for f in (
                "observed", "eps", "q_values", "q_lower")):
            raise ValueError("an episode has no steps or non-finite arrays")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("carrl", recording_id=name or path.stem, send_properties=False)
    for episode, label in zip(episodes, labels, strict=True):
        _log_episode(rec, label, episode, bool(np.any(episode.eps > 0)))

    def write(temporary: Path) -> None:
        rec.save(temporary, default_blueprint=_blueprint(labels))
        rec.flush()
        rec.disconnect()

    return atomic_write(path, write)
