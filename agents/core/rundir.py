"""A run directory's files apart from its zarr stores: ``run.json`` (read, checked, written
atomically), the writer lock, what a writer may find in the folder, and the versions recorded.

:mod:`agents.core.store` re-exports everything here; import it from there.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shutil
import subprocess
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from agents.core.format import MetaError, check_meta
from agents.core.layout import FIXED_DIMS, STORE_NAMES
from agents.core.locking import LOCK_NAME, LockedError, exclusive_lock

__all__ = ["RunStoreError", "WRITER_FILES", "run_name", "write_json_atomic", "non_finite",
           "read_run_json", "environment_versions", "truncate_records", "exists_error",
           "run_contents", "lock_runs", "clear_run_dir", "kept_parts", "orphan_error",
           "no_run_json_error"]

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
    """Write standard JSON (no ``NaN`` or ``Infinity``) to a temporary file beside ``path``,
    then rename it over ``path``; a non-finite number is a :class:`RunStoreError` naming its
    key, before anything is written."""
    try:
        text = json.dumps(obj, indent=1, allow_nan=False)
    except ValueError:
        where, value = non_finite(obj)
        raise RunStoreError(f"cannot write {path}: {where or 'a value'} is {value}, not a "
                            "finite number (standard JSON has none)") from None
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def non_finite(obj: Any, where: str = "") -> tuple[str, Any]:
    """The dotted key and value of the first non-finite float in ``obj`` (``("", None)`` if
    none): what standard JSON cannot hold."""
    if isinstance(obj, float):
        return (where, obj) if not math.isfinite(obj) else ("", None)
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) \
        if isinstance(obj, (list, tuple)) else ()
    for key, value in items:
        found = non_finite(value, f"{where}.{key}" if where else str(key))
        if found[0] or found[1] is not None:
            return found
    return "", None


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
        detail = (f"{error.msg}: line {error.lineno} column {error.colno}"
                  if isinstance(error, json.JSONDecodeError) else "not UTF-8")
        raise RunStoreError(f"{path} is damaged (not valid JSON: {detail}); restore it from a "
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
    if status == "diverged":  # a resume would diverge again (agents.core.divergence)
        return RunStoreError(f"{path} already exists (status diverged); use --force to replace "
                             "it (with other settings), or another --out")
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


def _holds_rows(store: Path) -> bool:
    """Whether the zarr store ``store`` holds anything a run wrote: an array with rows (fixed
    arrays such as ``probe_state``, written whole at creation, do not count), or files that do
    not open as a store (what they are cannot be told, so they count)."""
    if not any(p.is_file() for p in store.rglob("*")):
        return False  # an empty folder (a creation killed before the store's metadata)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            group = zarr.open_group(store, mode="r", use_consolidated=False)
            for name, array in group.arrays():
                dims = list(array.metadata.dimension_names or [])
                fixed = FIXED_DIMS.get(name, (f"{name}_0",))[0]
                if array.ndim and array.shape[0] > 0 and dims[:1] != [fixed]:
                    return True
    except Exception:  # zarr raises many kinds for unreadable metadata
        return True
    return False


def kept_parts(path: Path, names: set[str] | None = None) -> list[str]:
    """The entries of the run directory ``path`` (``names``: its entries, as
    :func:`run_contents` gives them) that hold recorded work: a zarr store with rows, a record
    file that is not empty, ``run.json``. Empty stores and record files (a creation killed
    before its ``run.json``), the lock file and ``run.json``'s temporary file hold none."""
    path = Path(path)
    names = run_contents(path) if names is None else names
    kept = []
    for name in sorted(names or ()):
        entry = path / name
        if name in (LOCK_NAME, ".run.json.tmp"):
            continue
        if name in STORE_NAMES and entry.is_dir() and not entry.is_symlink():
            if _holds_rows(entry):
                kept.append(name)
        elif not entry.is_file() or entry.is_symlink() or entry.stat().st_size > 0:
            kept.append(name)
    return kept


def orphan_error(path: Path, names: set[str] | None = None) -> RunStoreError | None:
    """The refusal to write a run where a folder holds recorded work (:func:`kept_parts`) but
    no ``run.json``; ``None`` when it holds none (an empty folder, or a creation killed before
    its ``run.json``: nothing there is anybody's work)."""
    kept = [n for n in kept_parts(path, names) if n != "run.json"]
    if not kept or "run.json" in (names if names is not None else run_contents(path) or ()):
        return None
    return no_run_json_error(path, kept)


def no_run_json_error(where: Any, kept: Sequence[str]) -> RunStoreError:
    """The one-line refusal of a run at ``where`` (a folder or a URL) whose parts ``kept``
    hold recorded work but which has no ``run.json`` (the same words locally and remotely)."""
    listed = kept[0] if len(kept) == 1 else f"{', '.join(kept[:-1])} and {kept[-1]}"
    return RunStoreError(f"{where} holds {listed} but no run.json, so it cannot be resumed or "
                         "safely replaced: restore its run.json from a copy of the run, or use "
                         "--force to replace it")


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
