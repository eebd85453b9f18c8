"""Atomic file writes: a temporary file in the target's directory, fsynced, then renamed.

An interrupted write (a crash, SIGKILL, a full disk) leaves the previous file intact; at worst a
``.NAME.*.tmp`` file is left beside it. Every output svll writes (data, pairs, configs, reports,
results, images, reference log-probs) goes through here. Pure standard library, so the simulator
uses it too.

A write that fails (a full disk, an unwritable place) raises :class:`~svll.errors.OutputError`
naming the file and saying that the previous file is unchanged; :func:`check_writable` tries a place
before the work that fills it starts, and :func:`write_with_fallback` keeps a result that could not
be written where asked in the temporary folder (or the working directory) and says where.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from svll.errors import OutputError

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "check_writable",
           "probe_folder", "remove_temporary_files", "write_failed", "write_with_fallback"]

DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS})
"""Errors of a write itself (full disk, quota, read-only filesystem): the block of :func:`atomic_open`
raising one of these is reported as the file that could not be written."""


def _reason(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0)
    text = exc.strerror or str(exc)
    return f"{text} ({name})" if name else text


def write_failed(path: str | os.PathLike[str], exc: OSError, *, existed: bool | None = None) -> OutputError:
    """The one-line error of a failed write of ``path``: what, why, and what is left there."""
    if isinstance(exc, OutputError):
        return exc
    target = Path(path)
    left = ("the previous file is unchanged" if (target.exists() if existed is None else existed)
            else "nothing was written there")
    return OutputError(f"could not write {target}: {_reason(exc)}; {left}")


def check_writable(path: str | os.PathLike[str], *, what: str = "output", directory: bool = False) -> Path:
    """Fail now, not after the work, if ``path`` cannot be written: create its folder, try a file in it.

    Args:
        path: a file to be written (or, with ``directory``, a folder to be filled).
        what: how the message names it (``--out``, ``output_dir``).
        directory: ``path`` is a folder.

    Returns:
        ``path``.

    Raises:
        OutputError: naming the path and why (a file where a folder is wanted, or the reverse; no
            permission; a read-only or full filesystem).
    """
    target = Path(path)
    if directory and target.exists() and not target.is_dir():
        raise OutputError(f"{what} {target}: is a file, a directory is expected")
    if not directory and target.is_dir():
        raise OutputError(f"{what} {target}: is a directory, a file path is expected")
    folder = target if directory else (target.parent if str(target.parent) else Path("."))
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what} {target}: cannot create {folder}: {_reason(exc)}") from None
    try:
        probe_folder(folder)
    except OSError as exc:
        raise OutputError(f"{what} {target}: cannot write in {folder}: {_reason(exc)}") from None
    return target


def probe_folder(folder: str | os.PathLike[str]) -> None:
    """Create and remove a temporary file in the existing ``folder``; raises the ``OSError`` if that fails."""
    fd, tmp = tempfile.mkstemp(prefix=".svll-write-test.", suffix=".tmp", dir=folder)
    os.close(fd)
    os.unlink(tmp)


def write_with_fallback(path: str | os.PathLike[str], write: Callable[[Path], Any], *, what: str = "results") -> Path:
    """``write(path)``; where that fails, ``write`` into the temporary folder (else the working directory).

    Returns:
        ``path``, written.

    Raises:
        OutputError: ``path`` could not be written; the message says why and where the output was kept
            (or that it could be kept nowhere).
    """
    target = Path(path)
    try:
        write(target)
        return target
    except OSError as exc:
        failure = write_failed(target, exc)
    name = f"svll-{os.getpid()}-{target.name or 'output'}"
    for folder in (Path(tempfile.gettempdir()), Path.cwd()):
        kept = folder / name
        if kept.absolute().parent == target.absolute().parent:
            continue
        try:
            write(kept)
        except OSError:
            continue
        raise OutputError(f"{failure}; the {what} were kept in {kept}") from None
    raise OutputError(f"{failure}; the {what} could not be kept anywhere else either") from None


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` when the block exits without an exception.

    Args:
        path: the destination (its directory is created if missing).
        mode: ``"w"`` (text, UTF-8) or ``"wb"``.

    Yields:
        The open temporary file.

    Raises:
        OutputError: the folder, the temporary file, the write (a full disk) or the rename failed; the
            message names ``path`` and says the previous file is unchanged.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    existed = target.exists()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise write_failed(target, exc, existed=existed) from None
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as f:
            try:
                yield f
            except OSError as exc:
                if exc.errno in DISK_ERRNOS:
                    raise write_failed(target, exc, existed=existed) from None
                raise
            try:
                f.flush()
                os.fsync(f.fileno())
            except OSError as exc:
                raise write_failed(target, exc, existed=existed) from None
        try:
            os.replace(tmp, target)
        except OSError as exc:
            raise write_failed(target, exc, existed=existed) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _is_temporary(name: str) -> bool:
    """``.NAME.XXXXXXXX.tmp``: what :func:`atomic_open` and :func:`check_writable` name their temporary files."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return False
    stem = name[1:-4]
    return "." in stem and len(stem.rpartition(".")[2]) == 8


def remove_temporary_files(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files that writers killed mid-write left anywhere under ``folder``; returns them.

    Only for a folder no other process is writing (one the caller holds the lock of, :mod:`svll.locks`):
    another writer's temporary file would go from under it.
    """
    removed = []
    for root, _, files in os.walk(folder):
        for name in files:
            if _is_temporary(name):
                path = Path(root) / name
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_open(path) as f:
        f.write(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; returns the path."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, ensure_ascii=False) + "\n")
