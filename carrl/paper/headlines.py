"""The intro page's headline results, computed from the pages' records, never typed in.

Every result page writes its claims into ``records/<page>.json`` (``write_record``) and lists
its main claim first. The headlines are that first claim of every page with claims (the paper's
words, our number, the verdict), one line each, then the page's verdict counts; the book's
intro includes them, so a changed result changes the intro too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from carrl.io import atomic_write_text
from carrl.paper.claims import VERDICTS, verdict_counts

__all__ = ["HEADLINES_FILE", "headlines_markdown", "write_headlines"]

HEADLINES_FILE = "headlines.md"
"""The file ``write_headlines`` writes into a run's output folder."""


def _shorten(text: str, words: int = 30) -> str:
    """``text`` on one line, cut after ``words`` words (marked ``[...]``, as the pages quote)."""
    parts = text.split()
    return " ".join(parts) if len(parts) <= words else " ".join(parts[:words]) + " [...]"


def headlines_markdown(records: str | os.PathLike[str]) -> str:
    """One Markdown line per page with claims: its first claim, our number and the verdict.

    A build without any page that has claims (e.g. ``--only`` of one page) gets a line saying
    so instead.

    :param records: the folder of the pages' record JSON files (``<out_dir>/records``).
    """
    folder = Path(records)
    files = sorted(folder.glob("*.json"))
    lines = []
    for path in files:
        record = json.loads(path.read_text(encoding="utf-8"))
        claims = record.get("claims")
        if not isinstance(claims, list):
            raise ValueError(f"{path} is not a page record: it has no list of claims")
        if not claims:
            continue
        verdicts = [c["verdict"] for c in claims]
        if set(verdicts) - set(VERDICTS):
            raise ValueError(f"{path} has unknown verdicts {sorted(set(verdicts) - set(VERDICTS))}")
        first = claims[0]
        mode = (record.get("numbers") or {}).get("mode", "full")
        caveat = "" if mode == "full" else (
            f" ({mode} mode: too few episodes to judge; `make book` runs the paper's protocol)")
        counts = ("" if len(claims) == 1 else
                  f" All {len(claims)} claims of the page: {verdict_counts(verdicts)}.")
        lines.append(
            f"- {{doc}}`{first['figure']} <_generated/{path.stem}>`: the paper: "
            f"\u201c{_shorten(first['paper'])}\u201d; ours: {_shorten(first['ours'])}; "
            f"**{first['verdict']}**{caveat}.{counts}")
    if not lines:  # e.g. a partial build (--only) of pages without claims
        return (f"*No page of this build has computed claims yet ({len(files)} records in "
                f"`{folder.name}/`): `make book` executes every page.*\n")
    return "\n".join(lines) + "\n"


def write_headlines(out_dir: str | os.PathLike[str]) -> Path:
    """Write ``out_dir/headlines.md`` from ``out_dir/records`` (atomically); returns the path.

    :param out_dir: the run's output folder (the book's ``_generated``).
    """
    out = Path(out_dir)
    return atomic_write_text(out / HEADLINES_FILE, headlines_markdown(out / "records"))
