"""A run directory's files apart from its zarr stores: ``run.json`` (read, checked, written
atomically), the writer lock, what a writer may find in the folder, and the versions recorded.

:mod:`agents.core.store` re-exports everything here; import it from there.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from agents.core.format import MetaError, check_meta
from agents.core.layout import STORE_NAMES
from agents.core.locking import LOCK_NAME, LockedError, exclusive_lock

__all__ = ["RunStoreError", "WRITER_FILES", "run_name", "write_json_atomic", "read_run_json",
           "environment_versions", "truncate_records", "exists_error", "run_contents",
           "lock_runs", "clear_run_dir"]

WRITER_FILES = frozenset({LOCK_NAME, *STORE_NAMES, "training.jsonl", "evaluation.jsonl",
                          "run.json", ".run.json.tmp"})
"""What a writer puts in a run directory (a folder holding only these is a run, or the start
of one)."""


class RunStoreError(Exception):
    """A run directory that cannot be created, read or resumed as asked (a one-line message)."""


def run_name(task: str, algorithm: str, ensemble_size: int, seed: int) -> str:
    """Directory name of a run, e.g. ``swingup-crowdq-e20-s3``."""
    return f"{task}-{algorithm}-e{ensemble_size}-s{seed}"


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to a temporary file beside ``path``, then rename it over ``path``."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True))
    os.replace(tmp, path)


def read_run_json(run_dir: Path) -> dict[str, Any]:
    """Read and check a run's ``run.json``; raise :class:`RunStoreError` naming the problem."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        raise RunStoreError(f"{run_dir} has no run.json: it is not a run directory")
    try:
        text = path.read_bytes()
    except OSError as error:
        raise RunStoreError(f"cannot read {path} ({error.strerror}): fix its permissions or "
                            "the disk, then try again") from None
    try:
        meta = json.loads(text)
    except (UnicodeDecodeError, ValueError) as error:
        raise RunStoreError(f"{path} is damaged (not valid JSON: {error}); restore it from a "
                            "copy, or replace the run with --force") from None
    try:
        return check_meta(meta, str(path))
    except MetaError as error:
        raise RunStoreError(str(error)) from None


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def environment_versions() -> dict[str, Any]:
    """Versions of python, torch, numpy and this package, and the git commit where known."""
    from agents import __version__

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "zarr": zarr.__version__,
        "crowd_volatility": __version__,
        "git_commit": _git_commit(),
        "platform": platform.platform(),
    }



def truncate_records(path: Path, n_bytes: int) -> None:
    """Cut the record file ``path`` back to its first ``n_bytes`` (made if missing and empty)."""
    if n_bytes and not path.is_file():  # the integrity check refuses this before we get here
        raise RunStoreError(f"{path} is missing but run.json counts {n_bytes} bytes of it")
    if not path.exists():
        path.touch()
    with path.open("r+b") as f:
        f.truncate(n_bytes)


def exists_error(path: Path, status: str) -> RunStoreError:
    """The refusal to start a run where one exists (its ``status`` decides the advice)."""
    hint = "--resume to continue it" if status != "complete" else "another --out"
    return RunStoreError(f"{path} already exists (status {status}); use {hint}, or --force to "
                         "replace it")


def run_contents(path: Path) -> set[str] | None:
    """The entries of a run directory, or ``None`` if there is none.

    Raise :class:`RunStoreError` if ``path`` holds anything a writer does not write (it is
    somebody else's folder: never replace it) or cannot be listed.
    """
    try:
        names = {p.name for p in Path(path).iterdir()}
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        raise RunStoreError(f"{path} exists and is not a folder: choose another --out") from None
    except OSError as error:
        raise RunStoreError(f"cannot read the folder {path} ({error.strerror})") from None
    foreign = sorted(names - WRITER_FILES)
    if foreign:
        raise RunStoreError(f"{path} holds files that are not part of a run ({foreign[0]}"
                            f"{' and more' if len(foreign) > 1 else ''}); it is not a run "
                            "directory, so it is left alone: choose another --out")
    return names


@contextlib.contextmanager
def lock_runs(paths: Sequence[Path]):
    """Hold the writer lock (``RUN/.lock``) of every run directory in ``paths``, made if missing.

    Raise :class:`RunStoreError` naming the other process if one holds any of them. Folders made
    here are removed again if the block fails while they hold nothing but the lock file.
    """
    made: list[Path] = []
    try:
        with contextlib.ExitStack() as stack:
            for path in paths:
                path = Path(path)
                if not path.is_dir():
                    try:
                        path.mkdir(parents=True)
                    except FileExistsError:
                        if not path.is_dir():
                            raise RunStoreError(f"{path} exists and is not a folder: choose "
                                                "another --out") from None
                    except NotADirectoryError:
                        raise RunStoreError(f"cannot make {path}: a part of that path is a "
                                            "file, not a folder; choose another --out") from None
                    else:
                        made.append(path)
                try:
                    stack.enter_context(exclusive_lock(path / LOCK_NAME, f"the run {path}",
                                                       remove=True))
                except LockedError as error:
                    raise RunStoreError(str(error)) from None
            yield
    except BaseException:
        for path in made:
            with contextlib.suppress(OSError):
                if {p.name for p in path.iterdir()} <= {LOCK_NAME}:
                    shutil.rmtree(path)
        raise


def clear_run_dir(path: Path) -> None:
    """Empty a run directory, keeping its lock file (held by this process)."""
    for entry in path.iterdir():
        if entry.name == LOCK_NAME:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
