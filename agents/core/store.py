"""The run store: one directory per (configuration, seed), appended in crash-safe flushes.

Layout of a run directory (the full specification is ``docs/run-format.md``)::

    run.json          metadata, status, counts of complete records, what a resume needs
    checkpoints.zarr  every network parameter, dims (update, member, ...); update 0 = initial
    replay.zarr       the replay memory: state, action, reward, next_state along `transition`
    training.jsonl    one line per episode
    evaluation.jsonl  one line per evaluation

Writes are buffered in memory and flushed together. A flush first appends to the zarr arrays
(zarr writes each chunk to a temporary file and renames it, so a chunk is never half-written),
then consolidates each store's metadata, then replaces ``run.json`` atomically. ``run.json``'s
counts are the truth: a reader slices every array and file to them, so a flush killed at any
point leaves the run readable up to its previous flush, and a resume truncates the excess.
Consolidated metadata is written after the data, so even a plain ``xarray.open_zarr`` sees only
complete updates. The seeds of one configuration train in lockstep and are flushed together;
``run.json`` also keeps the previous flush's counts so a resume can bring a group killed
between two seeds' ``run.json`` writes back to one common flush.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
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
from zarr.codecs import ZstdCodec

from agents.core.integrity import FORMAT, FORMAT_VERSION, MetaError, check_meta, check_run
from agents.core.locking import LOCK_NAME, LockedError, exclusive_lock

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RunStoreError",
    "RunGroupWriter",
    "lock_runs",
    "exists_error",
    "run_contents",
    "run_name",
    "read_run_json",
    "write_json_atomic",
    "environment_versions",
]

UPDATE_CHUNK = 50
COMPRESSORS = (ZstdCodec(level=0, checksum=True),)
"""Chunks carry a checksum, so a flipped or overwritten byte fails to decode instead of reading
as other numbers."""
WRITE_CONFIG = {"write_empty_chunks": True}
"""zarr skips chunks that hold only the fill value unless told otherwise; the format wants every
chunk on disk, so that a missing one means damage (``docs/run-format.md``, Integrity)."""
WRITER_FILES = frozenset({LOCK_NAME, "checkpoints.zarr", "replay.zarr", "training.jsonl",
                          "evaluation.jsonl", "run.json", ".run.json.tmp"})
"""What a writer puts in a run directory (a folder holding only these is a run, or the start
of one)."""
TRANSITION_CHUNK = 10_000
REPLAY_FIELDS = ("state", "action", "reward", "next_state")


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


def _empty_counts() -> dict[str, int]:
    return {"updates": 0, "transitions": 0, "episodes": 0, "evaluations": 0,
            "training_bytes": 0, "evaluation_bytes": 0, "flushes": 0}


def _dims(n_layers: int, layer: int, kind: str) -> list[str]:
    unit = "output" if layer == n_layers - 1 else f"hidden{layer}"
    fan_in = "input" if layer == 0 else f"hidden{layer - 1}"
    return ["update", "member", fan_in, unit] if kind == "w" else ["update", "member", unit]


class _Run:
    """One run directory: its metadata and open stores."""

    def __init__(self, path: Path, meta: dict[str, Any]):
        self.path = path
        self.meta = meta
        # Array handles are opened once, from each array's own metadata (never the consolidated
        # copy, which lags one flush behind by design); a handle tracks its own resizes.
        self.checkpoints = _open_arrays(path / "checkpoints.zarr")
        self.replay = _open_arrays(path / "replay.zarr")

    def write_meta(self) -> None:
        write_json_atomic(self.path / "run.json", self.meta)


def _open_arrays(store: Path) -> dict[str, zarr.Array]:
    group = zarr.open_group(store, mode="r+", use_consolidated=False)
    return {name: group[name].with_config(WRITE_CONFIG) for name in group.array_keys()}


def _consolidate(store: Path) -> None:
    with warnings.catch_warnings():
        # zarr 3 warns that consolidated metadata is not in its v3 spec; xarray relies on it.
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(store)


def param_name(index: int) -> str:
    """Name of the ``index``-th tensor of ``[W0, b0, W1, b1, ...]`` in checkpoints.zarr."""
    return f"{'wb'[index % 2]}{index // 2}"


def _create_stores(path: Path, param_shapes: Sequence[tuple[int, ...]], state_dim: int) -> None:
    ckpt = zarr.open_group(path / "checkpoints.zarr", mode="w", zarr_format=3)
    n_layers = len(param_shapes) // 2
    for i, shape in enumerate(param_shapes):
        layer, kind = i // 2, param_name(i)[0]
        ckpt.create_array(
            param_name(i), shape=(0, *shape), chunks=(UPDATE_CHUNK, *shape), dtype="float32",
            compressors=COMPRESSORS, config=WRITE_CONFIG,
            dimension_names=_dims(n_layers, layer, kind),
            attributes={"coordinates": "step episode replay",
                        "long_name": f"layer {layer} {'weights' if kind == 'w' else 'biases'}"},
        )
    for name, dtype, doc in (("update", "int64", "checkpoint index (0 = initial weights)"),
                             ("step", "int64", "training steps taken before this update"),
                             ("episode", "int64", "episodes completed at this update"),
                             ("replay", "int64", "replay index within the episode (0 = initial)")):
        ckpt.create_array(name, shape=(0,), chunks=(UPDATE_CHUNK * 20,), dtype=dtype,
                          compressors=COMPRESSORS, config=WRITE_CONFIG,
                          dimension_names=["update"], attributes={"long_name": doc})
    replay = zarr.open_group(path / "replay.zarr", mode="w", zarr_format=3)
    for name in REPLAY_FIELDS:
        vector = name in ("state", "next_state")
        replay.create_array(
            name, shape=(0, state_dim) if vector else (0,),
            chunks=(TRANSITION_CHUNK, state_dim) if vector else (TRANSITION_CHUNK,),
            dtype="float32", compressors=COMPRESSORS, config=WRITE_CONFIG,
            dimension_names=["transition", "variable"] if vector else ["transition"],
        )
    _consolidate(path / "checkpoints.zarr")
    _consolidate(path / "replay.zarr")


def _append(array: zarr.Array, data: np.ndarray) -> None:
    n = array.shape[0]
    array.resize((n + data.shape[0], *array.shape[1:]))
    array[n:] = data


def _truncate_jsonl(path: Path, n_bytes: int) -> None:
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


def _clear(path: Path) -> None:
    """Empty a run directory, keeping its lock file (held by this process)."""
    for entry in path.iterdir():
        if entry.name == LOCK_NAME:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


class RunGroupWriter:
    """Writes the runs of one configuration's seeds (trained in lockstep) in buffered flushes."""

    def __init__(self, runs: list[_Run]):
        self.runs = runs
        self._updates: list[tuple[list[np.ndarray], int, int, int]] = []
        self._transitions: list[dict[str, np.ndarray]] = []
        self._training: list[list[dict]] = []
        self._evaluation: list[list[dict]] = []
        self.flushing = False

    # -- creating and opening ------------------------------------------------------------------

    @classmethod
    def create(cls, root: Path, names: Sequence[str], metas: Sequence[dict[str, Any]],
               param_shapes: Sequence[tuple[int, ...]], state_dim: int,
               force: bool = False) -> RunGroupWriter:
        """Create fresh run directories (``force`` replaces existing runs).

        The caller holds the runs' locks (:func:`lock_runs`). A folder that holds no
        ``run.json`` (a creation killed half-way) is started again without ``force``.
        """
        root = Path(root)
        paths = [root / n for n in names]
        for path in paths:
            if "run.json" in (run_contents(path) or ()) and not force:
                status = "unknown"
                try:
                    status = read_run_json(path).get("status", "unknown")
                except RunStoreError:
                    pass
                raise exists_error(path, status)
        runs = []
        for path, meta in zip(paths, metas):
            path.mkdir(parents=True, exist_ok=True)
            _clear(path)
            _create_stores(path, param_shapes, state_dim)
            (path / "training.jsonl").touch()
            (path / "evaluation.jsonl").touch()
            meta = {**meta, "status": "running", "complete_updates": 0,
                    "counts": _empty_counts(), "previous": None, "resume": None}
            write_json_atomic(path / "run.json", meta)
            runs.append(_Run(path, meta))
        return cls(runs)

    @classmethod
    def open_for_resume(cls, paths: Sequence[Path],
                        config_updates: dict[str, Any] | None = None) -> RunGroupWriter:
        """Open a lockstep group to continue it, rolled back to its last common flush.

        Every run is checked first (:func:`agents.core.integrity.check_run`, every chunk decoded):
        a damaged run is refused, naming the damaged part, before anything is changed.
        ``config_updates`` are written into each run's ``config`` (a longer ``total_steps``).
        The caller holds the runs' locks (:func:`lock_runs`).
        """
        metas = [read_run_json(p) for p in paths]
        flushes = [m["counts"]["flushes"] for m in metas]
        if min(flushes) == 0:
            raise RunStoreError(f"{paths[flushes.index(0)]} has no complete flush to resume "
                                "from; start it again with --force")
        target = min(flushes)
        if max(flushes) - target > 1:
            raise RunStoreError("the runs of this group are more than one flush apart; "
                                "they were not written together")
        for path, meta in zip(paths, metas):
            if meta["counts"]["flushes"] != target:
                if meta.get("previous") is None:
                    raise RunStoreError(f"{path} cannot be rolled back to its group's flush")
                meta["counts"] = meta["previous"]["counts"]
                meta["resume"] = meta["previous"]["resume"]
                meta["complete_updates"] = meta["counts"]["updates"]
                meta["previous"] = None  # the flush before that one is not kept
        for path, meta in zip(paths, metas):
            damage = check_run(path, meta, decode=True)
            if damage:
                more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
                raise RunStoreError(f"{damage[0]}{more}: the run cannot be resumed exactly; "
                                    "restore the file from a copy, or retrain with --force")
        runs = []
        for path, meta in zip(paths, metas):
            if config_updates:
                meta["config"] = {**meta["config"], **config_updates}
            run = _Run(path, meta)
            run_counts = meta["counts"]
            for name in run.checkpoints:
                arr = run.checkpoints[name]
                arr.resize((run_counts["updates"], *arr.shape[1:]))
            for name in REPLAY_FIELDS:
                arr = run.replay[name]
                arr.resize((run_counts["transitions"], *arr.shape[1:]))
            _truncate_jsonl(path / "training.jsonl", run_counts["training_bytes"])
            _truncate_jsonl(path / "evaluation.jsonl", run_counts["evaluation_bytes"])
            for leftover in path.rglob("*.partial"):
                leftover.unlink()
            _consolidate(path / "checkpoints.zarr")
            _consolidate(path / "replay.zarr")
            meta["status"] = "running"
            meta.pop("error", None)
            run.write_meta()
            runs.append(run)
        return cls(runs)

    # -- reading back what a resume needs ------------------------------------------------------

    def last_parameters(self) -> list[torch.Tensor]:
        """The newest checkpoint of every run, stacked ``[R, M, ...]``."""
        n_params = sum(1 for k in self.runs[0].checkpoints if k[0] in "wb")
        out = []
        for name in map(param_name, range(n_params)):
            out.append(torch.from_numpy(np.stack(
                [np.asarray(r.checkpoints[name][r.meta["counts"]["updates"] - 1])
                 for r in self.runs])))
        return out

    def transitions(self) -> dict[str, torch.Tensor]:
        """The stored replay memory of every run, stacked ``[R, T, ...]``."""
        return {name: torch.from_numpy(np.stack([np.asarray(r.replay[name][:]) for r in self.runs]))
                for name in REPLAY_FIELDS}

    def resume_states(self) -> list[dict[str, Any]]:
        """Each run's saved resume state."""
        return [r.meta["resume"] for r in self.runs]

    # -- buffering -----------------------------------------------------------------------------

    def add_update(self, params: Sequence[torch.Tensor], step: int, episode: int,
                   replay: int) -> None:
        """Buffer one checkpoint of every run: ``params`` are ``[R, M, ...]`` tensors."""
        self._updates.append(([p.detach().cpu().numpy().astype(np.float32, copy=True)
                               for p in params], step, episode, replay))

    def add_transitions(self, transitions: dict[str, torch.Tensor]) -> None:
        """Buffer transitions ``[R, T, ...]`` of every run."""
        self._transitions.append({k: v.cpu().numpy().astype(np.float32)
                                  for k, v in transitions.items()})

    def add_training(self, records: list[dict]) -> None:
        """Buffer one training record per run."""
        self._training.append(records)

    def add_evaluation(self, records: list[dict]) -> None:
        """Buffer one evaluation record per run."""
        self._evaluation.append(records)

    @property
    def pending_updates(self) -> int:
        """Checkpoints buffered and not yet flushed."""
        return len(self._updates)

    # -- flushing ------------------------------------------------------------------------------

    def flush(self, resume_states: Sequence[dict[str, Any]] | None) -> None:
        """Write everything buffered, then commit each run's ``run.json``."""
        if not (self._updates or self._transitions or self._training or self._evaluation):
            return
        self.flushing = True
        staged = []
        for i, run in enumerate(self.runs):
            counts = dict(run.meta["counts"])
            if self._updates:
                n_params = len(self._updates[0][0])
                for j, name in enumerate(map(param_name, range(n_params))):
                    _append(run.checkpoints[name], np.stack([u[0][j][i] for u in self._updates]))
                start = counts["updates"]
                coords = {
                    "update": np.arange(start, start + len(self._updates)),
                    "step": np.array([u[1] for u in self._updates]),
                    "episode": np.array([u[2] for u in self._updates]),
                    "replay": np.array([u[3] for u in self._updates]),
                }
                for name, values in coords.items():
                    _append(run.checkpoints[name], values.astype(np.int64))
                counts["updates"] += len(self._updates)
            if self._transitions:
                for name in REPLAY_FIELDS:
                    _append(run.replay[name],
                            np.concatenate([t[name][i] for t in self._transitions]))
                counts["transitions"] += sum(t["state"].shape[1] for t in self._transitions)
            for records, key, file in ((self._training, "training", "training.jsonl"),
                                       (self._evaluation, "evaluation", "evaluation.jsonl")):
                if not records:
                    continue
                text = "".join(json.dumps(r[i]) + "\n" for r in records).encode()
                with (run.path / file).open("r+b") as f:
                    f.seek(counts[f"{key}_bytes"])
                    f.write(text)
                    f.truncate()
                counts[f"{key}_bytes"] += len(text)
                counts["episodes" if key == "training" else "evaluations"] += len(records)
            _consolidate(run.path / "checkpoints.zarr")
            _consolidate(run.path / "replay.zarr")
            staged.append(counts)
        # Commit only after every run's data is on disk, so runs differ by at most one flush.
        for i, (run, counts) in enumerate(zip(self.runs, staged)):
            counts["flushes"] += 1
            old = run.meta
            run.meta = {**old, "counts": counts, "complete_updates": counts["updates"],
                        "previous": {"counts": old["counts"], "resume": old["resume"]},
                        "resume": None if resume_states is None else resume_states[i],
                        "updated": _now()}
            run.write_meta()
        self._updates.clear()
        self._transitions.clear()
        self._training.clear()
        self._evaluation.clear()
        self.flushing = False

    def finish(self, status: str, error: str | None = None) -> None:
        """Set every run's status (``complete``, ``running`` or ``failed``)."""
        for run in self.runs:
            run.meta["status"] = status
            run.meta["updated"] = _now()
            if error:
                run.meta["error"] = error
            run.write_meta()


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
