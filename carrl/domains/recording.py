"""What every domain's rerun recording shares: its episodes' labels and per-action Q series."""

from __future__ import annotations

from collections.abc import Sequence, Sized

import numpy as np
import rerun as rr

__all__ = ["check_labels", "send_q_series"]


def check_labels(episodes: Sized, labels: Sequence[str]) -> None:
    """``ValueError`` unless there is one distinct identifier per episode (the entity prefixes).

    :param episodes: the recorded episodes (only their number is used).
    :param labels: one label per episode.
    """
    if len(episodes) == 0 or len(episodes) != len(labels):
        raise ValueError(f"need one label per episode, got {len(episodes)} episodes and "
                         f"{len(labels)} labels")
    if len(set(labels)) != len(labels) or not all(
            isinstance(x, str) and x.isidentifier() for x in labels):
        raise ValueError(f"labels must be distinct identifiers, got {list(labels)}")


def send_q_series(rec: rr.RecordingStream, prefix: str, decisions: Sequence[rr.TimeColumn],
                  actions: Sequence[str], q_values: np.ndarray,
                  q_lower: np.ndarray | None) -> None:
    """Per action, the nominal Q-values as ``<prefix>q/<action>`` and (where bounded) the
    certified lower bounds as ``<prefix>q_lower/<action>``, one scalar per decision.

    :param rec: the recording.
    :param prefix: the entity path's start (``""`` or an episode's ``"dqn/"``).
    :param decisions: the time column of the decisions.
    :param actions: the actions' names, one per column of ``q_values``.
    :param q_values: ``(T, A)`` Q-values.
    :param q_lower: ``(T, A)`` lower bounds, or None (nothing bounded).
    """
    for k, action in enumerate(actions):
        rec.send_columns(f"{prefix}q/{action}", decisions,
                         rr.Scalars.columns(scalars=q_values[:, k]))
        if q_lower is not None:
            rec.send_columns(f"{prefix}q_lower/{action}", decisions,
                             rr.Scalars.columns(scalars=q_lower[:, k]))
