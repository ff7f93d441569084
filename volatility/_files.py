"""Atomic publication of output files: nothing half-written is ever visible.

Files are written beside their destination (a temporary file, or a temporary folder for a set
of files) and renamed into place, with the permissions a plain ``open`` would have given them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["umask", "staged_file", "staged_folder", "unwritable_folder", "output_lock"]


def umask() -> int:
    """The process's umask (read without changing it for longer than the call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def staged_file(path: Path, suffix: str = ".partial") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else vanishes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix,
                                         dir=path.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        os.chmod(temporary, 0o666 & ~umask())  # mkstemp's 0o600 would outlive the rename
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


@contextmanager
def staged_folder(out: Path, last: str | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside ``out`` to write a set of files into.

    On success, a new ``out`` is the renamed folder; into an existing ``out`` every file is
    moved (``last`` after the others), replacing files of the same name and leaving the rest.
    On failure the folder is removed and ``out`` is untouched.
    """
    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=parent))
    try:
        os.chmod(staging, 0o777 & ~umask())  # mkdtemp's 0o700 would outlive the rename
        yield staging
        if out.exists():
            for path in sorted(staging.iterdir(), key=lambda p: p.name == last):
                os.replace(path, out / path.name)
            staging.rmdir()
        else:
            os.rename(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


def unwritable_folder(out: Path) -> str | None:
    """Why files cannot be written into the folder ``out`` (made if missing), or ``None``."""
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a folder (give a folder path)"
    existing = out if out.exists() else next(p for p in out.absolute().parents if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        return f"cannot write into {existing}"
    return None



@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the writer lock of the output folder ``out`` while the block runs: the file
    ``.<name>.lock`` beside it (so it outlives the folder being replaced). Raise
    :class:`~volatility.errors.UsageError` naming the holder if another process has it."""
    from agents.locking import LockedError, exclusive_lock
    from volatility.errors import UsageError

    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    try:
        with exclusive_lock(parent / f".{out.name}.lock", str(out)):
            yield
    except LockedError as error:
        raise UsageError(str(error)) from None
