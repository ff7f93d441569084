"""Reading runs' metadata and training/evaluation records through the documented run format.

Everything here follows ``docs/run-format.md`` only (never the writer's code), so runs written
by other programs read the same. Records are sliced to the counts in ``run.json``: a run still
being written, or killed, reads up to its last complete flush.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shlex
import stat
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from xarray.backends import BackendArray
from xarray.core import indexing

from agents.core.integrity import Damage, MetaError
from agents.core.integrity import check_meta as _check_meta

__all__ = ["RunError", "Skipped", "find_runs", "read_meta", "check_meta", "read_records",
           "evaluation_dataset", "solved_threshold", "printable", "cannot_read",
           "damaged_message", "check_command", "one_line", "GuardedArray", "guarded"]

STORE_FOLDERS = ("checkpoints.zarr", "replay.zarr", "decisions.zarr")
"""A folder holding one of these looks like a run, with or without its run.json."""


class RunError(Exception):
    """A run directory that cannot be read; the message names the problem and the fix."""


def printable(text: Any) -> str:
    """``text`` (a path or string) safe to print and to write as UTF-8.

    Folder names that are not valid UTF-8 come from the operating system as lone surrogates
    (``surrogateescape``), which a UTF-8 stream refuses; they are shown as ``\\xNN`` escapes.
    """
    text = os.fspath(text) if isinstance(text, os.PathLike) else str(text)
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return os.fsencode(text).decode("utf-8", "backslashreplace")


def cannot_read(path: Path, error: OSError) -> str:
    """A one-line "cannot read PATH (why): fix" for an ``OSError`` raised reading ``path``."""
    why = error.strerror or type(error).__name__
    if error.errno in (errno.EACCES, errno.EPERM):
        fix = "fix its permissions"
    elif error.errno == errno.ENOTDIR:
        fix = "a part of the path is a file, not a folder"
    else:
        fix = "check the disk and the file system, then try again"
    return f"cannot read {printable(path)} ({why}): {fix}"


def check_meta(meta: Any, path: Path) -> dict[str, Any]:
    """Check a parsed ``run.json`` (``path``) against the format
    (:func:`agents.core.integrity.check_meta`); raise :class:`RunError`."""
    try:
        return _check_meta(meta, printable(path))
    except MetaError as error:
        raise RunError(str(error)) from None


def _stat(path: Path) -> os.stat_result | None:
    """``os.stat(path)``, or ``None`` if nothing is there; other ``OSError`` as RunError."""
    try:
        return os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as error:
        raise RunError(cannot_read(path, error)) from None


def read_meta(run_dir: Path) -> dict[str, Any]:
    """``run.json`` of a run, checked against the format (:func:`check_meta`).

    Raises :class:`RunError` with a one-line message: the folder is not a run, ``run.json``
    cannot be read (permissions, I/O), is not valid JSON, or breaks the format.
    """
    run_dir = Path(run_dir)
    path = run_dir / "run.json"
    found = _stat(run_dir)
    if found is None or not stat.S_ISDIR(found.st_mode):
        raise RunError(f"{printable(run_dir)} does not exist or is not a folder")
    found = _stat(path)
    if found is None or not stat.S_ISREG(found.st_mode):
        raise RunError(f"{printable(run_dir)} has no run.json, so it is not a run (see "
                       "docs/run-format.md)")
    try:
        text = path.read_bytes()
    except OSError as error:
        raise RunError(cannot_read(path, error)) from None
    try:
        meta = json.loads(text)
    except ValueError as error:  # JSONDecodeError and UnicodeDecodeError
        detail = error.msg if isinstance(error, json.JSONDecodeError) else "not UTF-8"
        where = (f" at line {error.lineno} column {error.colno}"
                 if isinstance(error, json.JSONDecodeError) else "")
        raise RunError(f"{printable(path)} is corrupt (not valid JSON: {detail}{where}): "
                       "restore it from a copy (a backup) of the run") from None
    return check_meta(meta, path)


@dataclass(frozen=True)
class Skipped:
    """A folder :func:`find_runs` did not read, and why."""

    path: Path
    reason: str
    unreadable: bool = True
    """It may hold a run (or is one) but cannot be read; ``False``: deliberately not followed."""

    def __str__(self) -> str:
        return f"{printable(self.path)} {self.reason}"


def _has_run_json(folder: str) -> bool:
    try:
        return stat.S_ISREG(os.stat(os.path.join(folder, "run.json")).st_mode)
    except OSError:
        return False


def find_runs(root: Path, skipped: list[Skipped] | None = None, *,
              empty_ok: bool = False) -> list[Path]:
    """Every run directory at or below ``root`` (a folder holding ``run.json``), sorted.

    The walk stays inside ``root``'s tree: a symbolic link is followed only when it points
    directly to a run folder, so a folder of links to runs gathered from elsewhere (say, the
    N_e = 1 and N_e = 20 runs of a sweep) reads like any other, while a link to ``/`` is not
    walked. Folders that cannot be read (permissions), folders that hold a run's stores but no
    ``run.json``, and links not followed are appended to ``skipped`` when it is given (when it
    is not, unreadable ones are warned about). A RunError is raised when ``root`` cannot be
    read, and when no run can be read below it (unless ``empty_ok``: then the list is empty).
    """
    root = Path(root)
    found = _stat(root)
    if found is None:
        raise RunError(f"{printable(root)} does not exist: give the folder your runs were "
                       "written to")
    if not stat.S_ISDIR(found.st_mode):
        raise RunError(f"{printable(root)} is a file, not a folder: give the folder your runs "
                       "were written to")
    if _has_run_json(str(root)):
        return [root]
    notes: list[Skipped] = []
    runs: dict[str, tuple[bool, Path]] = {}  # real path -> (reached through a link, path)
    root_error: list[OSError] = []

    def on_error(error: OSError) -> None:
        if os.path.abspath(error.filename or "") == os.path.abspath(root):
            root_error.append(error)
            return
        notes.append(Skipped(Path(error.filename or root),
                             f"cannot be read ({error.strerror or type(error).__name__}): runs "
                             "in it, if any, were not read; fix its permissions"))

    def add(path: str, linked: bool) -> None:
        real = os.path.realpath(path)
        if real not in runs or (runs[real][0] and not linked):  # prefer the path without links
            runs[real] = (linked, Path(path))

    for folder, subfolders, files in os.walk(root, onerror=on_error):
        if "run.json" in files:
            add(folder, False)
            subfolders[:] = []  # a run's own folders hold no runs
            continue
        store = next((n for n in STORE_FOLDERS if n in subfolders), None)
        if store:
            notes.append(Skipped(Path(folder), f"holds {store} but no run.json, so it cannot be "
                                 "read as a run (its creation was interrupted, or run.json was "
                                 "lost): restore run.json from a copy, or retrain the run"))
            subfolders[:] = []
            continue
        kept = []
        for name in subfolders:
            path = os.path.join(folder, name)
            if not os.path.islink(path):
                kept.append(name)
            elif _has_run_json(path):
                add(path, True)
            else:
                notes.append(Skipped(Path(path), "is a link to a folder that is not a run: not "
                                     "followed (the walk stays inside the folder given; link "
                                     "the runs themselves, or give that folder)",
                                     unreadable=False))
        subfolders[:] = kept
    if root_error:
        raise RunError(cannot_read(root, root_error[0]))
    unreadable = [s for s in notes if s.unreadable]
    if skipped is not None:
        skipped.extend(notes)
    elif unreadable:
        warnings.warn("; ".join(map(str, unreadable)), stacklevel=2)
    if not runs and not (empty_ok and notes):
        if unreadable:
            more = f" (and {len(unreadable) - 1} more)" if len(unreadable) > 1 else ""
            raise RunError(f"no readable runs below {printable(root)}: {unreadable[0]}{more}")
        links = [s for s in notes if not s.unreadable]
        why = (f"; {links[0]}" if links else "")
        raise RunError(f"no runs below {printable(root)} (no run.json found{why}): train some "
                       "with 'volatility train' or point at the right folder")
    return sorted(path for _, path in runs.values())


def read_records(run_dir: Path, kind: str, meta: dict[str, Any] | None = None) -> list[dict]:
    """The complete lines of ``training.jsonl`` or ``evaluation.jsonl`` as dictionaries."""
    meta = meta or read_meta(run_dir)
    path = Path(run_dir) / f"{kind}.jsonl"
    n_bytes = meta["counts"].get(f"{kind}_bytes")
    where = printable(path)
    try:
        with path.open("rb") as f:
            data = f.read() if n_bytes is None else f.read(n_bytes)
    except FileNotFoundError:
        if n_bytes:
            raise RunError(f"{where} is missing but run.json counts {n_bytes} bytes of it: the "
                           "run is damaged; restore the file from a copy, or retrain the "
                           "run") from None
        return []
    except OSError as error:
        raise RunError(cannot_read(path, error)) from None
    if n_bytes is not None and len(data) < n_bytes:
        raise RunError(f"{where} holds {len(data)} bytes but run.json counts {n_bytes}: the "
                       "file was cut short; restore it from a copy, or retrain the run")
    try:
        records = [json.loads(line) for line in data.decode().splitlines() if line.strip()]
    except ValueError:
        raise RunError(f"{where} has a corrupt line; the run cannot be read (run `volatility "
                       "check` for the full list); restore the file from a copy") from None
    if not all(isinstance(r, dict) for r in records):
        raise RunError(f"{where} has a line that is not a JSON object; the run cannot be read")
    return records


def solved_threshold(meta: dict[str, Any]) -> float:
    """The run's solved threshold (``config.solved_threshold``; infinite if absent)."""
    return float(meta["config"].get("solved_threshold", math.inf))


def evaluation_dataset(run_dir: Path, meta: dict[str, Any] | None = None) -> xr.Dataset:
    """Evaluation records along ``evaluation``: ``return``, ``first_up_step``, ``solved``.

    Coordinates ``step``, ``update`` (the checkpoint evaluated) and ``episode``; -1 where a
    record lacks them. ``solved`` is recomputed from the threshold where a record lacks it.
    """
    meta = meta or read_meta(run_dir)
    records = read_records(run_dir, "evaluation", meta)
    count = meta["counts"].get("evaluations")
    if count is not None:
        records = records[: int(count)]
    threshold = solved_threshold(meta)

    def ints(key: str) -> np.ndarray:
        return np.array([r.get(key, -1) for r in records], dtype=np.int64)

    try:
        returns = np.array([np.nan if r.get("return") is None else float(r["return"])
                            for r in records], dtype=np.float64)
        solved = np.array([bool(r["solved"]) if "solved" in r else ret >= threshold
                           for r, ret in zip(records, returns)], dtype=bool)
        columns = {key: ints(key) for key in ("first_up_step", "step", "update", "episode")}
    except (TypeError, ValueError, OverflowError) as error:
        raise RunError(f"{printable(Path(run_dir) / 'evaluation.jsonl')} has a record with a "
                       f"value of the wrong type ({error}); see docs/run-format.md") from None
    return xr.Dataset(
        {"return": ("evaluation", returns),
         "first_up_step": ("evaluation", columns["first_up_step"]),
         "solved": ("evaluation", solved)},
        coords={"step": ("evaluation", columns["step"]),
                "update": ("evaluation", columns["update"]),
                "episode": ("evaluation", columns["episode"])},
        attrs={"run": Path(run_dir).name, "solved_threshold": threshold,
               "seed": int(meta["seed"]), "ensemble_size": int(meta["ensemble_size"])},
    )


# --- guarded reads of a run's stores ---------------------------------------------------------


def check_command(path: Path) -> str:
    """The ``volatility check`` command line for a run (shell-quoted)."""
    return f"volatility check {shlex.quote(printable(path))}"


def damaged_message(path: Path, damage: Sequence[Damage]) -> str:
    """The one-line refusal of a damaged run: the first damage, how many more, and the fix."""
    more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
    first = damage[0]
    return (f"{printable(path)} is damaged: {printable(first.path)}: {first.problem}{more}; run "
            f"`{check_command(path)}` for the full list, then retrain the run or restore the "
            "damaged files from a copy")


def one_line(text: str, limit: int = 160) -> str:
    """``text`` on one line, cut to ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class GuardedArray(BackendArray):
    """A lazily read variable of a run's store whose reads turn any decoding error (zarr and
    numcodecs raise many kinds for a garbage or truncated chunk) into a one-line RunError."""

    def __init__(self, variable: xr.Variable, store: Path, run: Path):
        self.variable = variable
        self.shape = variable.shape
        self.dtype = variable.dtype
        self.store = store
        self.run = run

    def __getitem__(self, key: indexing.ExplicitIndexer) -> np.ndarray:
        return indexing.explicit_indexing_adapter(key, self.shape, indexing.IndexingSupport.OUTER,
                                                  self._read)

    def _read(self, key: tuple) -> np.ndarray:
        try:
            return np.asarray(self.variable[key].values)
        except (MemoryError, RunError):
            raise
        except OSError as error:
            raise RunError(cannot_read(Path(error.filename or self.store), error)) from None
        except Exception as error:  # a chunk that does not decode: zarr/numcodecs errors
            raise RunError(f"{printable(self.store)}: a chunk cannot be decoded "
                           f"({type(error).__name__}: {one_line(error)}): the store is damaged;"
                           f" run `{check_command(self.run)}` for the full list, then retrain "
                           "the run or restore the store from a copy") from None


def guarded(ds: xr.Dataset, store: Path, run: Path) -> xr.Dataset:
    """``ds`` with every lazily read variable behind :class:`GuardedArray`."""

    def wrap(variable: xr.Variable) -> xr.Variable:
        if isinstance(variable, xr.IndexVariable):  # already in memory (a pandas index)
            return variable
        lazy = indexing.LazilyIndexedArray(GuardedArray(variable, store, run))
        return xr.Variable(variable.dims, lazy, variable.attrs, variable.encoding)

    return xr.Dataset({n: wrap(ds[n].variable) for n in ds.data_vars},
                      coords={n: wrap(ds[n].variable) for n in ds.coords}, attrs=ds.attrs)
