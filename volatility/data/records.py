"""Reading runs' metadata and training/evaluation records through the documented run format.

Everything here follows ``docs/run-format.md`` only (never the writer's code), so runs written
by other programs read the same. Records are sliced to the counts in ``run.json``: a run still
being written, or killed, reads up to its last complete flush.

A run or folder may be a local path or a URL (``s3://bucket/runs``, anything fsspec reaches):
:func:`location` makes a URL a :class:`agents.core.remote.UrlPath`, and every reader here takes
either, reading objects through fsspec (``docs/object-storage.md``).
"""

from __future__ import annotations

import errno
import json
import math
import os
import shlex
import stat
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
import zarr
from xarray.backends import BackendArray
from xarray.core import indexing

from agents.core.declaration import DeclarationError, Dtypes, Shapes
from agents.core.declaration import check_declaration as _check_declaration
from agents.core.integrity import Damage, MetaError
from agents.core.integrity import check_meta as _check_meta
from agents.core.remote import UrlPath, is_url, url_path
from agents.core.rundir import RunStoreError
from agents.core.text import printable  # the one function every printed name passes

__all__ = ["RunError", "Skipped", "find_runs", "read_meta", "check_meta", "read_records",
           "evaluation_dataset", "solved_threshold", "printable", "cannot_read",
           "damaged_message", "check_command", "one_line", "GuardedArray", "guarded",
           "location", "store_exists", "zarr_source", "check_damage", "first_record",
           "record_columns", "COUNTED", "check_declared"]

STORE_FOLDERS = ("checkpoints.zarr", "replay.zarr", "decisions.zarr")
"""A folder holding one of these looks like a run, with or without its run.json."""


class RunError(Exception):
    """A run directory that cannot be read; the message names the problem and the fix."""


def location(where: str | os.PathLike) -> Path | UrlPath:
    """A run or a folder of runs to read: a :class:`~agents.core.remote.UrlPath` for a URL
    (``s3://bucket/runs``; ``file://`` URLs are local paths), else a :class:`~pathlib.Path`."""
    if isinstance(where, UrlPath):
        return where
    if isinstance(where, str) and is_url(where):
        return url_path(where)
    if isinstance(where, str) and where.startswith("file://"):
        return Path(where[len("file://"):])
    return Path(where)


@contextmanager
def _remote_errors() -> Iterator[None]:
    """Turn the one-line errors of :mod:`agents.core.remote` into :class:`RunError`."""
    try:
        yield
    except RunStoreError as error:
        raise RunError(str(error)) from None


def _remote(function: str, *args: Any, **options: Any) -> Any:
    """``agents.core.remote.<function>(*args, **options)``, its faults as :class:`RunError`."""
    from agents.core import remote

    with _remote_errors():
        return getattr(remote, function)(*args, **options)


def store_exists(store: Path | UrlPath) -> bool:
    """Whether the zarr store ``store`` (a run's ``checkpoints.zarr``, ...) is there."""
    if isinstance(store, UrlPath):
        return _remote("object_exists", store / "zarr.json") or \
            _remote("object_exists", store / ".zgroup")
    return store.is_dir()


def zarr_source(store: Path | UrlPath) -> Any:
    """What ``xarray.open_zarr`` opens for the store ``store``: the path itself, or a zarr
    ``FsspecStore`` for a URL (nothing is downloaded whole)."""
    if isinstance(store, UrlPath):
        return _remote("zarr_store", store)
    return store


def check_damage(run_dir: Path | UrlPath, meta: dict[str, Any], *,
                 decode: bool) -> list[Damage]:
    """:func:`agents.core.integrity.check_run` of a local run, or
    :func:`agents.core.remote.check_remote_run` of one at a URL; the full form (``decode``)
    also refuses a recorded action index outside the action set (one :class:`RunError` line,
    as ``volatility analyze`` says it)."""
    from agents.core.integrity import check_recorded_indices, check_run

    if isinstance(run_dir, UrlPath):
        damage = _remote("check_remote_run", run_dir, meta, decode=decode)
    else:  # its declarations: check_declarations, before
        damage = check_run(run_dir, meta, decode=decode, declarations=False)
    if decode and not damage:  # the full form reads every record: their action indices too

        def open_array(store: str, name: str) -> Any:
            return zarr.open_array(zarr_source(run_dir / store / name), mode="r")
        try:
            check_recorded_indices(meta, open_array)
        except DeclarationError as error:
            raise RunError(printable(f"{printable(run_dir)}: {error}")) from None
    return damage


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
        meta = _check_meta(meta, printable(path))
    except MetaError as error:
        raise RunError(str(error)) from None
    _check_simulated_task(meta, path)
    return meta


def check_declared(meta: dict[str, Any], where: Path | str, shapes: Shapes | None = None,
                   dtypes: Dtypes | None = None) -> None:
    """The writer's check of a (version-2) run.json's declarations, and with ``shapes`` of
    the arrays on disk (:func:`agents.core.declaration.check_declaration`): a mistake is one
    :class:`RunError` line, in the words the writer refuses it with."""
    try:
        _check_declaration(meta, shapes, dtypes)
    except DeclarationError as error:
        raise RunError(printable(f"{printable(where)}: {error}")) from None


def _check_simulated_task(meta: dict[str, Any], path: Path) -> None:
    """Refuse ``task.settings`` the run's own task cannot read, as a format fault: ``check``
    then calls the run unreadable, as every reader that builds the task would refuse it. Only
    tasks that read their settings offline (``TaskSpec.settings_offline`` in the task registry:
    the swing-up's physics constants, its pixel screen) are checked here; a gymnasium task's
    settings are checked when its environment is made."""
    from agents.tasks import get as get_task
    from agents.tasks import known_tasks, task_class

    task = meta.get("task")
    task_id = task.get("id") if isinstance(task, dict) else None
    if task_id not in known_tasks() or not task_class(task_id).settings_offline:
        return

    try:
        get_task(task["id"], task.get("settings") or {})
    except (ValueError, TypeError, KeyError, AttributeError) as error:
        raise RunError(f"{printable(path)}: task.settings cannot be read by the task "
                       f"{task['id']!r} ({printable(' '.join(str(error).split()))}); restore "
                       "run.json from a copy (a backup) of the run") from None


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
    cannot be read (permissions, I/O), is not valid JSON, or breaks the format. ``run_dir``
    may be a URL (:func:`location`).
    """
    run_dir = location(run_dir)
    path = run_dir / "run.json"
    if isinstance(run_dir, UrlPath):
        try:
            return _parse_meta(_remote("read_bytes", path), path)
        except FileNotFoundError:
            if _remote("list_folder", run_dir) is None:
                raise RunError(f"{run_dir} does not exist (nothing is stored below it): give "
                               "the URL of a run (a folder holding run.json)") from None
            raise RunError(f"{run_dir} has no run.json, so it is not a run (see "
                           "docs/run-format.md)") from None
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
    return _parse_meta(text, path)


def _parse_meta(text: bytes, path: Path | UrlPath) -> dict[str, Any]:
    """``run.json``'s bytes parsed and checked (:func:`check_meta`)."""
    try:
        meta = json.loads(text)
    except ValueError as error:  # JSONDecodeError and UnicodeDecodeError
        detail = error.msg if isinstance(error, json.JSONDecodeError) else "not UTF-8"
        where = (f": line {error.lineno} column {error.colno}"  # as json says it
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
    ``root`` may be a URL (:func:`location`): the runs are then :class:`UrlPath` s.
    """
    root = location(root)
    if isinstance(root, UrlPath):
        return _find_remote_runs(root, skipped, empty_ok=empty_ok)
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
    return _found(root, sorted(path for _, path in runs.values()), notes, skipped, empty_ok)


def _found(root: Path | UrlPath, runs: list, notes: list[Skipped],
           skipped: list[Skipped] | None, empty_ok: bool) -> list:
    """The end of :func:`find_runs`' walks: ``notes`` added to ``skipped`` (or the unreadable
    ones warned about), and a RunError when no run was found (unless ``empty_ok`` and there are
    notes)."""
    unreadable = [s for s in notes if s.unreadable]
    if skipped is not None:
        skipped.extend(notes)
    elif unreadable:
        warnings.warn(printable("; ".join(map(str, unreadable))), stacklevel=4)
    if not runs and not (empty_ok and notes):
        if unreadable:
            more = f" (and {len(unreadable) - 1} more)" if len(unreadable) > 1 else ""
            raise RunError(f"no readable runs below {printable(root)}: {unreadable[0]}{more}")
        links = [s for s in notes if not s.unreadable]
        why = (f"; {links[0]}" if links else "")
        raise RunError(f"no runs below {printable(root)} (no run.json found{why}): train some "
                       "with 'volatility train' or point at the right folder")
    return runs


def _find_remote_runs(root: UrlPath, skipped: list[Skipped] | None,
                      *, empty_ok: bool) -> list[UrlPath]:
    """:func:`find_runs` below a URL: one listing per folder (the folders of one level listed
    concurrently); a run's own folders are not listed."""
    from concurrent.futures import ThreadPoolExecutor

    def listing(folder: UrlPath) -> tuple[set[str], set[str]] | None | RunError:
        try:
            return _remote("list_folder", folder)
        except RunError as error:
            return error

    top = listing(root)
    if isinstance(top, RunError):
        raise top
    if top is None:
        raise RunError(f"{root} does not exist (nothing is stored below it): give the folder "
                       "your runs were written to")
    runs: list[UrlPath] = []
    notes: list[Skipped] = []
    level = [(root, top)]
    with ThreadPoolExecutor(max_workers=8) as pool:
        while level:
            below: list[UrlPath] = []
            for folder, found in level:
                if isinstance(found, RunError):
                    notes.append(Skipped(folder, f"cannot be read ({found}): runs in it, if "
                                                 "any, were not read"))
                    continue
                if found is None:
                    continue
                files, folders = found
                if "run.json" in files:
                    runs.append(folder)
                    continue
                store = next((n for n in STORE_FOLDERS if n in folders), None)
                if store:
                    notes.append(Skipped(folder, f"holds {store} but no run.json, so it cannot "
                                         "be read as a run (its creation was interrupted, or "
                                         "run.json was lost): restore run.json from a copy, or "
                                         "retrain the run"))
                    continue
                below += [folder / name for name in sorted(folders)]
            level = list(zip(below, pool.map(listing, below)))
    return _found(root, sorted(runs), notes, skipped, empty_ok)


def _read_prefix(path: Path | UrlPath, n_bytes: int | None) -> bytes:
    """The first ``n_bytes`` of a file or object (all of it for ``None``)."""
    if isinstance(path, UrlPath):
        return _remote("read_bytes", path, n_bytes)
    with path.open("rb") as f:
        return f.read() if n_bytes is None else f.read(n_bytes)


def read_records(run_dir: Path, kind: str, meta: dict[str, Any] | None = None) -> list[dict]:
    """The complete lines of ``training.jsonl`` or ``evaluation.jsonl`` as dictionaries
    (``run_dir`` may be a URL)."""
    meta = meta or read_meta(run_dir)
    path = location(run_dir) / f"{kind}.jsonl"
    n_bytes = meta["counts"].get(f"{kind}_bytes")
    where = printable(path)
    try:
        data = _read_prefix(path, n_bytes)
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


FIRST_READ = 1 << 16
"""Bytes :func:`first_record` reads at first (doubled until the first record's line ends)."""


def first_record(run_dir: Path, kind: str, meta: dict[str, Any] | None = None
                 ) -> dict[str, Any] | None:
    """The first record of ``training.jsonl`` or ``evaluation.jsonl`` (``None``: none yet),
    read without the rest of the file: what a run's records hold, cheaply. Within the counts of
    ``run.json``, as :func:`read_records`, whose errors it raises."""
    meta = meta or read_meta(run_dir)
    n_bytes = meta["counts"].get(f"{kind}_bytes")
    if n_bytes == 0 or (kind == "evaluation" and meta["counts"].get("evaluations") == 0):
        return None
    path = location(run_dir) / f"{kind}.jsonl"
    size = FIRST_READ
    while True:
        want = size if n_bytes is None else min(size, int(n_bytes))
        try:
            data = _read_prefix(path, want)
        except OSError:  # missing or unreadable: read_records says what is wrong
            records = read_records(run_dir, kind, meta)
            return records[0] if records else None
        ended = len(data) < want or want == n_bytes
        lines = data.splitlines(keepends=True)
        if lines and not ended and not lines[-1].endswith(b"\n"):
            lines = lines[:-1]  # cut off by the read: not complete yet
        done = [line for line in lines if line.strip()]
        if done:
            try:
                record = json.loads(done[0])
            except ValueError:
                record = None
            if not isinstance(record, dict):  # read_records names the fault
                records = read_records(run_dir, kind, meta)
                return records[0] if records else None
            return record
        if ended:
            return None
        size *= 2


def solved_threshold(meta: dict[str, Any]) -> float:
    """The run's solved threshold (``config.solved_threshold``; infinite if absent)."""
    return float(meta["config"].get("solved_threshold", math.inf))


COUNTED = {"training": "episodes", "evaluation": "evaluations"}
"""The ``run.json`` count of each kind of records."""


def record_columns(run_dir: Path, kind: str, meta: dict[str, Any], floats: Sequence[str] = (),
                   ints: Sequence[str] = ()) -> tuple[list[dict], dict[str, np.ndarray]]:
    """The records of ``kind`` (:func:`read_records`, up to the count :data:`COUNTED`) and
    their columns: ``floats`` as float64 (NaN where missing or null), ``ints`` as int64 (-1
    where missing); a value of the wrong type is a RunError."""
    records = read_records(run_dir, kind, meta)
    count = meta["counts"].get(COUNTED[kind])
    if count is not None:
        records = records[: int(count)]
    try:
        columns = {k: np.array([np.nan if r.get(k) is None else float(r[k]) for r in records],
                               dtype=np.float64) for k in floats}
        columns.update({k: np.array([r.get(k, -1) for r in records], dtype=np.int64)
                        for k in ints})
    except (TypeError, ValueError, OverflowError) as error:
        raise RunError(f"{printable(location(run_dir) / f'{kind}.jsonl')} has a record with a "
                       f"value of the wrong type ({error}); see docs/run-format.md") from None
    return records, columns


def evaluation_dataset(run_dir: Path, meta: dict[str, Any] | None = None) -> xr.Dataset:
    """Evaluation records along ``evaluation``: ``return``, ``first_up_step``, ``solved``.

    Coordinates ``step``, ``update`` (the checkpoint evaluated) and ``episode``; -1 where a
    record lacks them. ``solved`` is recomputed from the threshold where a record lacks it.
    """
    run_dir = location(run_dir)
    meta = meta or read_meta(run_dir)
    threshold = solved_threshold(meta)
    records, columns = record_columns(run_dir, "evaluation", meta, ("return",),
                                      ("first_up_step", "step", "update", "episode"))
    returns = columns["return"]
    solved = np.array([bool(r["solved"]) if "solved" in r else ret >= threshold
                       for r, ret in zip(records, returns)], dtype=bool)
    return xr.Dataset(
        {"return": ("evaluation", returns),
         "first_up_step": ("evaluation", columns["first_up_step"]),
         "solved": ("evaluation", solved)},
        coords={"step": ("evaluation", columns["step"]),
                "update": ("evaluation", columns["update"]),
                "episode": ("evaluation", columns["episode"])},
        attrs={"run": run_dir.name, "solved_threshold": threshold,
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
            where = Path(error.filename) if error.filename else self.store
            raise RunError(cannot_read(where, error)) from None
        except Exception as error:  # a chunk that does not decode: zarr/numcodecs errors
            if isinstance(self.store, UrlPath) and type(error).__module__.split(".")[0] in (
                    "botocore", "aiobotocore", "aiohttp", "s3fs", "fsspec", "gcsfs", "adlfs"):
                from agents.core.remote import remote_error

                raise RunError(str(remote_error("read", self.store, error))) from None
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
