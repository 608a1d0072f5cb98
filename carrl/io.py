"""File I/O in one place: atomic writes, digests, the per-user cache folder, quiet solvers.

- Every result file is written to a temporary file in its folder and renamed over the target,
  so a reader never sees half a file and an interrupted run leaves the old file intact.
- Digests (sha256) key caches by the code and data that made a result: ``source_digest`` covers
  every Python file of the package, ``sha256_file`` one data file.
- Caches and run outputs live in a per-user cache folder (``platformdirs``), or
  ``$CARRL_CACHE_DIR``: never inside the installed package.
- ``$CARRL_BATCH_ROWS`` caps the rows of a batched computation (``batch_rows``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path

import platformdirs

__all__ = [
    "PACKAGE_ROOT",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "batch_rows",
    "cache_dir",
    "check_output",
    "ensure_writable",
    "remove_orphans",
    "sha256_bytes",
    "sha256_file",
    "silenced_output",
    "source_digest",
]

PACKAGE_ROOT = Path(__file__).resolve().parent
"""The installed ``carrl`` package folder (source files and package data)."""


def _tmp_prefix(target: Path) -> str:
    """``.<name>.<host>.<pid>.``: whose temporary file it is (``remove_orphans``)."""
    host = socket.gethostname().replace(".", "_") or "host"
    return f".{target.name}.{host}.{os.getpid()}."


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists but is not ours
        return True
    return True


def remove_orphans(target: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files of writes to ``target`` whose process no longer runs.

    A process killed while writing (SIGKILL, a power cut) leaves its ``.<name>.<host>.<pid>.*
    .tmp`` beside the target; temporary files of live processes and of other hosts (a shared
    folder) are left alone. Returns the files removed.

    :param target: the file whose leftover temporary files to remove.
    """
    path = Path(target)
    host = socket.gethostname().replace(".", "_") or "host"
    removed = []
    for tmp in path.parent.glob(f".{path.name}.{host}.*.tmp"):
        pid = tmp.name[len(f".{path.name}.{host}."):].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` to fill a temporary file beside ``path``, then rename it to ``path``.

    The folder is created if needed. On any error the temporary file is removed and ``path`` is
    left as it was; the temporary files of earlier writers that were killed are removed first
    (``remove_orphans``). The file gets mode 0644 (``mkstemp`` creates 0600). Returns ``path``.

    :param path: the file to write; its folder is created if missing.
    :param write: fills the temporary file whose path it is given.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(target)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=_tmp_prefix(target), suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically.

    :param path: the file to write.
    :param data: its whole contents.
    :return: ``path``.
    """
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically.

    :param path: the file to write.
    :param text: its whole contents.
    :return: ``path``.
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``.

    :param data: the bytes to digest.
    """
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's contents (read in 1 MiB chunks).

    :param path: the file to digest.
    """
    h = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@cache
def source_digest() -> str:
    """sha256 over every ``.py`` file of the package (relative path and contents, sorted).

    Part of every cache key: a result computed by other code is never returned as current.
    Computed once per process.
    """
    h = hashlib.sha256()
    for file in sorted(PACKAGE_ROOT.rglob("*.py")):
        if "__pycache__" in file.parts:
            continue
        h.update(file.relative_to(PACKAGE_ROOT).as_posix().encode())
        h.update(b"\0")
        h.update(file.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def cache_dir(*parts: str) -> Path:
    """The per-user cache folder (``$CARRL_CACHE_DIR`` if set), with ``parts`` appended.

    Not created here: writers create what they write (``ensure_writable`` checks up front).

    :param parts: sub-folder names appended to the cache folder (none: the folder itself).
    """
    root = os.environ.get("CARRL_CACHE_DIR")
    base = Path(root).expanduser() if root else Path(platformdirs.user_cache_dir("carrl"))
    return base.joinpath(*parts)


def batch_rows() -> int | None:
    """``$CARRL_BATCH_ROWS``: the most rows one batched computation takes (None: no limit).

    Sweeps step at most that many episodes together and the diagnosis takes that many states
    per gradient pass. Results depend on it only through rounding: a smaller batch sums every
    matrix product in another order, as another CPU does, which is how the test suite emulates
    another machine. Raises ``ValueError`` for a value that is not a positive integer.
    """
    value = os.environ.get("CARRL_BATCH_ROWS", "").strip()
    if not value:
        return None
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"CARRL_BATCH_ROWS must be a positive integer, got {value!r}; unset it "
                         "for no limit")
    return int(value)


def ensure_writable(folder: str | os.PathLike[str]) -> Path:
    """Create ``folder`` if needed and prove it writable, before any long computation.

    Raises ``PermissionError`` (or ``OSError``) naming the folder, so a run fails in its first
    second instead of after an hour of results that cannot be saved.

    :param folder: the folder a run will write to.
    :return: ``folder`` as a ``Path``.
    """
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        raise PermissionError(
            f"cannot write to {path} ({error.strerror or error}); set CARRL_CACHE_DIR to a "
            "writable folder"
        ) from error
    return path


def check_output(path: str | os.PathLike[str], suffixes: tuple[str, ...],
                 overwrite: bool = False) -> Path:
    """Check, before any work, that a result can be written to the file ``path``.

    Refused with a ``ValueError`` naming the fix: a suffix not in ``suffixes``; an existing
    folder at ``path``; an existing file unless ``overwrite``; a file where a parent folder
    should be. Missing parent folders are fine (the writers create them), but the nearest
    existing one must be writable (else ``PermissionError``). Nothing is created here.

    :param path: the output file.
    :param suffixes: the allowed extensions, with the dot (``(".csv", ".parquet")``).
    :param overwrite: whether an existing file may be replaced.
    :return: ``path`` as a ``Path``.
    """
    path = Path(path).expanduser()
    if path.suffix not in suffixes:
        raise ValueError(f"{path} must end in {' or '.join(suffixes)}; rename it")
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name inside it, e.g. "
                         f"{path / ('out' + suffixes[0])}")
    if path.exists() and not overwrite:
        raise ValueError(f"{path} exists; choose another name, or replace it (--overwrite; "
                         "overwrite=True in Python)")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{parent} is a file, so {path} cannot be written below it; choose "
                         "another folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write to {parent} (no permission); choose another folder "
                              f"for {path.name}")
    return path


@contextlib.contextmanager
def silenced_output() -> Iterator[None]:
    """Send file descriptors 1 and 2 to /dev/null inside the block.

    For C libraries that print straight to the descriptors (HiGHS prints its banner there),
    which ``contextlib.redirect_stdout`` cannot catch. Python-level buffers are flushed first.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved = []
    try:
        with open(os.devnull, "w") as null:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(null.fileno(), fd)
                except OSError:  # no such descriptor (embedded interpreters): nothing to hide
                    pass
            yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
