"""One writer per output folder: an OS-level lock on ``<folder>/.lock`` while a replay writes into it.

Two replays into one folder would interleave their files (and each delete the other's rows in progress), so
the second refuses with a one-line :class:`FolderLockedError`. The lock is ``fcntl.flock`` on an open file:
the kernel releases it when the process ends however it ends, so a lock left by a SIGKILLed run never blocks
the next one (its ``.lock`` file may stay behind; a file without a holder is no lock). On release the file is
removed, so a finished folder holds only its outputs. Where ``fcntl`` does not exist (Windows) nothing is
locked.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

__all__ = ["LOCK_FILE", "FolderLockedError", "folder_lock", "check_unlocked"]

LOCK_FILE = ".lock"


class FolderLockedError(ValueError):
    """Another process is writing into the folder; the message names it."""


def _message(folder: Path, fd: int) -> str:
    try:
        holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        holder = ""
    who = f" (process {holder})" if holder.isdigit() else ""
    return (f"{folder}: another reco-monitor run is writing into this folder{who}; wait for it to finish or use "
            "another --out")


def _try_lock(folder: Path) -> int:
    """An open descriptor of ``folder/.lock`` holding an exclusive lock; raises :class:`FolderLockedError`."""
    import fcntl

    path = folder / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            message = _message(folder, fd)
            os.close(fd)
            raise FolderLockedError(message) from None
        except BaseException:
            os.close(fd)
            raise
        # The holder we waited on may have removed the file between our open and our lock: then we hold a lock
        # on a file nobody else sees; open the current one again.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


def _release(folder: Path, fd: int) -> None:
    with contextlib.suppress(OSError):
        os.unlink(folder / LOCK_FILE)  # while still locked: a waiter then sees the file is gone and retries
    os.close(fd)


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold the folder's write lock for the block (the folder is created if needed).

    Raises :class:`FolderLockedError` when another process holds it, at once (no waiting).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl  # noqa: F401
    except ImportError:  # no flock on this platform: unguarded
        yield
        return
    fd = _try_lock(folder)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        _release(folder, fd)


def check_unlocked(folder: Path) -> None:
    """Raise :class:`FolderLockedError` when another process holds ``folder``'s write lock now (a check before
    a run starts, so that the refusal comes before any work; :func:`folder_lock` is what guards the writes)."""
    folder = Path(folder)
    try:
        import fcntl
        fd = os.open(folder / LOCK_FILE, os.O_RDONLY)
    except (ImportError, OSError):  # no flock here, or no lock file (or no folder): free
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise FolderLockedError(_message(folder, fd)) from None
    finally:
        os.close(fd)
