"""One writer at a time: an OS advisory lock on a lock file, which the kernel drops with the
process that held it (a process killed with SIGKILL leaves nothing stuck).

Every writer of the run store (``volatility train``) and of an output folder (``analyze``,
``plot``, ``movie``) holds one. The lock file stays on disk and holds the holder's pid and
command line, so a refusal can name the other process.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LockedError", "exclusive_lock", "holder", "LOCK_NAME"]

LOCK_NAME = ".lock"
"""The lock file of a run directory (``RUN/.lock``); readers ignore it."""


class LockedError(Exception):
    """Another process holds the lock (the one-line message names it and the fix)."""


def holder(path: Path) -> str:
    """Who holds (or last held) the lock file ``path``, as written there."""
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return "another process"
    pid, _, command = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"process {pid}" + (f" ({command})" if command else "")


def _open_locked(path: Path) -> int | None:
    """An open descriptor of ``path`` holding its lock, or ``None`` if another process holds it.

    A holder may remove the file on release (``remove=True``): a descriptor that won the lock
    on a file that has since been removed is dropped and the file opened again, so two
    processes never each hold a lock on a different file of one name.
    """
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        try:
            mine, now = os.fstat(fd), os.stat(path)
            if (mine.st_dev, mine.st_ino) == (now.st_dev, now.st_ino):
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


@contextlib.contextmanager
def exclusive_lock(path: Path, what: str, *, remove: bool = False) -> Iterator[Path]:
    """Hold an exclusive lock on the file ``path`` (made if missing) while the block runs.

    Raise :class:`LockedError` at once, naming ``what`` and the holder, if another process holds
    it. Nested use in one process on the same path is refused too (flock locks are per open
    file), which keeps one writer per target even within a process. ``remove`` deletes the
    file on release (while still holding it), so a finished writer leaves nothing behind.
    """
    path = Path(path)
    fd = _open_locked(path)
    if fd is None:
        raise LockedError(f"{what} is being written by {holder(path)}; wait for it to finish "
                          "or stop it, then try again")
    try:
        command = " ".join(["volatility", *sys.argv[1:]]) if sys.argv else ""
        command = "".join(c if c.isprintable() else "?" for c in command[:300])
        try:  # who holds it, for a refusal; the lock holds without (e.g. on a full disk)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {command}\n".encode(errors="replace"), 0)
        except OSError:
            pass
        yield path
    finally:
        if remove:
            with contextlib.suppress(OSError):
                os.unlink(path)
        os.close(fd)  # closing drops the lock; the kernel does the same for a killed process
