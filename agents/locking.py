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

__all__ = ["LockedError", "exclusive_lock", "LOCK_NAME"]

LOCK_NAME = ".lock"
"""The lock file of a run directory (``RUN/.lock``); readers ignore it."""


class LockedError(Exception):
    """Another process holds the lock (the one-line message names it and the fix)."""


def _holder(path: Path) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return "another process"
    pid, _, command = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"process {pid}" + (f" ({command})" if command else "")


@contextlib.contextmanager
def exclusive_lock(path: Path, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on the file ``path`` (made if missing) while the block runs.

    Raise :class:`LockedError` at once, naming ``what`` and the holder, if another process holds
    it. Nested use in one process on the same path is refused too (flock locks are per open
    file), which keeps one writer per target even within a process.
    """
    path = Path(path)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LockedError(f"{what} is being written by {_holder(path)}; wait for it to "
                              "finish or stop it, then try again") from None
        command = " ".join(["volatility", *sys.argv[1:]]) if sys.argv else ""
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {command[:300]}\n".encode(errors="replace"), 0)
        yield path
    finally:
        os.close(fd)  # closing drops the lock; the kernel does the same for a killed process
