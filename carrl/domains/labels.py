"""The one check of the labels a domain's recording writes its episodes under."""

from __future__ import annotations

from collections.abc import Sequence, Sized

__all__ = ["check_labels"]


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
