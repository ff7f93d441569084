"""The lockstep group writer of the run store (:class:`RunGroupWriter`): the runs of one
configuration's seeds, buffered and flushed together, crash-safely; opened again to resume.

The protocol is the run store's (:mod:`agents.core.store`, ``docs/run-format.md``): data first,
then each store's consolidated metadata, then every ``run.json``; ``run.json``'s counts are the
truth. Import it from :mod:`agents.core.store`.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from agents.core.format import upgrade_meta
from agents.core.integrity import check_run
from agents.core.layout import (
    CHECKPOINTS,
    DECISIONS,
    REPLAY,
    StoreSpec,
    check_specs,
    consolidate,
    create_store,
    data_names,
    empty_counts,
    fixed_names,
    open_arrays,
    row_dim,
    stores_meta,
)
from agents.core.rundir import (
    RunStoreError,
    clear_run_dir,
    exists_error,
    orphan_error,
    read_run_json,
    run_contents,
    truncate_records,
    write_json_atomic,
)

__all__ = ["RunGroupWriter", "WRITTEN_VERSION", "now"]

WRITTEN_VERSION = 2
"""The format version this writer writes (and a resume writes back, upgrading a version-1 run)."""


class _Run:
    """One run directory: its metadata and open stores."""

    def __init__(self, path: Path, meta: dict[str, Any]):
        self.path = path
        self.meta = meta
        # Array handles are opened once, from each array's own metadata (never the consolidated
        # copy, which lags one flush behind by design); a handle tracks its own resizes.
        self.stores = {name: open_arrays(path / name) for name in meta["stores"]}

    def rows(self, store: str) -> int:
        """The committed rows of ``store``."""
        return self.meta["counts"][self.meta["stores"][store]["rows"]]

    def write_meta(self) -> None:
        write_json_atomic(self.path / "run.json", self.meta)


def _as_numpy(value: Any, dtype: str, copy: bool = True) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.array(value, dtype=dtype, copy=True) if copy else np.asarray(value, dtype=dtype)


def _stacked(rows: list[np.ndarray]) -> np.ndarray:
    """``np.stack(rows)``; without a copy where the rows are consecutive rows of one array (a
    recorder's buffered block, handed over row by row with ``copy=False``)."""
    first = rows[0]
    base = first.base
    step = first.nbytes
    if (base is not None and first.flags.c_contiguous and step
            and all(r.base is base and r.flags.c_contiguous and r.shape == first.shape
                    and r.dtype == first.dtype for r in rows)):
        start = first.__array_interface__["data"][0]
        if all(r.__array_interface__["data"][0] == start + k * step for k, r in enumerate(rows)):
            return np.lib.stride_tricks.as_strided(first, (len(rows), *first.shape),
                                                   (step, *first.strides), writeable=False)
    return np.stack(rows)


def _append(array: zarr.Array, data: np.ndarray) -> None:
    n = array.shape[0]
    array.resize((n + data.shape[0], *array.shape[1:]))
    array[n:] = data


def _v2(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` in the format-2 shape (a version-1 run through ``format.upgrade_meta``)."""
    if meta["format_version"] < 2:
        meta = upgrade_meta(meta)
    meta = {**meta, "format_version": WRITTEN_VERSION}
    meta.setdefault("checkpoint_every", 1)
    for counts in (meta["counts"], (meta.get("previous") or {}).get("counts")):
        if isinstance(counts, dict):
            counts.setdefault("checkpoints", counts.get("updates", 0))
    return meta


class RunGroupWriter:
    """Writes the runs of one configuration's seeds (trained in lockstep) in buffered flushes.

    Each run gets the same stores; every array passed in has a leading run axis ``R``.
    """

    def __init__(self, runs: list[_Run]):
        self.runs = runs
        meta = runs[0].meta
        self.every = int(meta.get("checkpoint_every", 1))
        self.names = {s: data_names(meta["stores"][s], s) for s in meta["stores"]}
        self.dtypes = {s: {a: meta["stores"][s]["arrays"][a]["dtype"] for a in self.names[s]}
                       for s in meta["stores"]}
        # (index, checkpoint arrays or None, step, episode, replay, decisions or None)
        self._updates: list[list[Any]] = []
        self._transitions: list[dict[str, np.ndarray]] = []
        self._training: list[list[dict]] = []
        self._evaluation: list[list[dict]] = []
        self.flushing = False

    # -- creating and opening ------------------------------------------------------------------

    @classmethod
    def create(cls, root: Path, names: Sequence[str], metas: Sequence[dict[str, Any]],
               stores: Mapping[str, StoreSpec], *, force: bool = False,
               checkpoint_every: int = 1) -> RunGroupWriter:
        """Create fresh run directories with the ``stores`` the learner declares (``force``
        replaces existing runs); ``run.json`` (format 2) gets ``stores`` and
        ``checkpoint_every``.

        The caller holds the runs' locks (:func:`lock_runs`). A folder that holds no
        ``run.json`` and no recorded work (a creation killed half-way) is started again
        without ``force``; one with recorded work but no ``run.json`` is refused
        (:func:`agents.core.rundir.orphan_error`).
        """
        if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
        check_specs(stores)
        root = Path(root)
        paths = [root / n for n in names]
        for path in paths:
            names = run_contents(path)
            orphan = None if force or not names else orphan_error(path, names)
            if orphan is not None:
                raise orphan
            if "run.json" in (names or ()) and not force:
                status = "unknown"
                with contextlib.suppress(RunStoreError):
                    status = read_run_json(path).get("status", "unknown")
                raise exists_error(path, status)
        declared = stores_meta(stores)
        runs = []
        for path, meta in zip(paths, metas):
            path.mkdir(parents=True, exist_ok=True)
            clear_run_dir(path)
            for name, spec in stores.items():
                create_store(path, name, spec)
            (path / "training.jsonl").touch()
            (path / "evaluation.jsonl").touch()
            records = meta.get("decision_records")
            if records is None and DECISIONS in stores:
                spec = stores[DECISIONS]
                records = {"store": DECISIONS,
                           "probe": "probe_state" if "probe_state" in spec.fixed else None,
                           "every": 1, "records": list(spec.arrays)}
            meta = {**meta, "format_version": WRITTEN_VERSION, "stores": declared,
                    "checkpoint_every": checkpoint_every, "decision_records": records,
                    "status": "running", "complete_updates": 0,
                    "counts": empty_counts(stores), "previous": None, "resume": None}
            write_json_atomic(path / "run.json", meta)
            runs.append(_Run(path, meta))
        return cls(runs)

    @classmethod
    def open_for_resume(cls, paths: Sequence[Path],
                        config_updates: dict[str, Any] | None = None, *,
                        restore: Callable[[RunGroupWriter], None] | None = None,
                        check: bool = True) -> RunGroupWriter:
        """Open a lockstep group to continue it, rolled back to its last common flush.

        Every run is checked first (:func:`agents.core.integrity.check_run`, every chunk decoded;
        ``check=False``: the caller has just done so under the same locks): a damaged run is
        refused, naming the damaged part, before anything is changed. ``restore(writer)`` is
        called next, with the runs opened but nothing written (it reads what a resume needs:
        :meth:`resume_states`, :meth:`last_checkpoint`, :meth:`transitions`); if it raises,
        nothing has changed. Only then are the arrays and records cut back to the counts and
        each ``run.json`` written: ``config_updates`` go into each run's ``config`` (a longer
        ``total_steps``), the status becomes ``running``. A format-1 run is upgraded
        (``agents.core.format.upgrade_meta``) and written back as format 2. The caller holds
        the runs' locks (:func:`lock_runs`).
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
            damage = check_run(path, meta, decode=True) if check else []
            if damage:
                more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
                raise RunStoreError(f"{damage[0]}{more}: the run cannot be resumed exactly; "
                                    "restore the file from a copy, or retrain with --force")
        metas = [_v2(m) for m in metas]
        runs = []
        for path, meta in zip(paths, metas):
            if config_updates:
                meta["config"] = {**meta["config"], **config_updates}
            runs.append(_Run(path, meta))
        writer = cls(runs)
        if restore is not None:
            restore(writer)  # reads only: a refusal here leaves every byte as it was
        for run in runs:
            path, meta = run.path, run.meta
            for store, arrays in run.stores.items():
                dim, fixed = row_dim(meta["stores"][store]), set(fixed_names(meta["stores"][store]))
                for name, arr in arrays.items():
                    dims = list(arr.metadata.dimension_names or [])
                    if name not in fixed and dims[:1] == [dim]:
                        arr.resize((run.rows(store), *arr.shape[1:]))
            truncate_records(path / "training.jsonl", meta["counts"]["training_bytes"])
            truncate_records(path / "evaluation.jsonl", meta["counts"]["evaluation_bytes"])
            for leftover in path.rglob("*.partial"):
                leftover.unlink()
            for store in run.stores:
                consolidate(path / store)
            meta["status"] = "running"
            meta.pop("error", None)
            meta.pop("diverged", None)
            run.write_meta()
        return writer

    # -- reading back what a resume needs ------------------------------------------------------

    def last_checkpoint(self) -> dict[str, torch.Tensor]:
        """The newest checkpoint row of every run, ``name -> [R, ...]`` (the learner's arrays)."""
        for run in self.runs:
            last = run.rows(CHECKPOINTS) - 1
            held = int(run.stores[CHECKPOINTS]["update"][last]) if last >= 0 else -1
            if held != run.meta["counts"]["updates"] - 1:
                raise RunStoreError(f"{run.path}: its last checkpoint is of update {held}, not "
                                    f"{run.meta['counts']['updates'] - 1}, so it cannot be "
                                    "resumed exactly; retrain with --force")
        return {name: torch.from_numpy(np.stack(
                    [np.asarray(r.stores[CHECKPOINTS][name][r.rows(CHECKPOINTS) - 1])
                     for r in self.runs]))
                for name in self.names[CHECKPOINTS]}

    def transitions(self) -> dict[str, torch.Tensor]:
        """The stored replay memory of every run, stacked ``[R, T, ...]``."""
        return {name: torch.from_numpy(np.stack(
                    [np.asarray(r.stores[REPLAY][name][:r.rows(REPLAY)]) for r in self.runs]))
                for name in self.names[REPLAY]}

    def resume_states(self) -> list[dict[str, Any]]:
        """Each run's saved resume state."""
        return [r.meta["resume"] for r in self.runs]

    # -- buffering -----------------------------------------------------------------------------

    def _rows(self, store: str, values: Mapping[str, Any], copy: bool = True
              ) -> dict[str, np.ndarray]:
        names = self.names[store]
        if set(values) != set(names):
            raise ValueError(f"{store} holds {', '.join(names)}; got {', '.join(values)}")
        out = {}
        for name in names:
            spec = self.runs[0].meta["stores"][store]["arrays"][name]
            out[name] = _as_numpy(values[name], spec["dtype"], copy)
            want = (len(self.runs), *self.runs[0].stores[store][name].shape[1:])
            if out[name].shape != want:
                raise ValueError(f"{store}/{name} takes arrays of shape {list(want)} (runs first), "
                                 f"got {list(out[name].shape)}")
        return out

    def add_update(self, arrays: Mapping[str, Any] | None, *, step: int, episode: int,
                   replay: int,
                   decisions: Mapping[str, Any] | None = None, copy: bool = True) -> None:
        """Buffer one optimiser update of every run (update 0 = the initial arrays).

        ``arrays`` (``name -> [R, ...]``) are kept as a checkpoint row when the update index is
        a multiple of ``checkpoint_every``, and always for the last update before a flush (so a
        resume has the exact arrays); they may be ``None`` for an update that keeps no row.
        ``decisions`` is this update's decision-record row (``greedy [R, M, P]``, ...).
        ``copy=False``: the arrays are the caller's to give away (NumPy arrays of the stored
        dtypes, left unchanged until the flush), buffered without a copy.
        """
        index = self.runs[0].meta["counts"]["updates"] + len(self._updates)
        if self._updates and self._updates[-1][0] % self.every:
            self._updates[-1][1] = None  # no longer the last before a flush: no row kept
        rows = None if arrays is None else self._rows(CHECKPOINTS, arrays, copy)
        if decisions is not None and DECISIONS not in self.names:
            raise ValueError("decision records were passed but the run declares no "
                             "decisions.zarr store")
        record = None if decisions is None else self._rows(DECISIONS, decisions, copy)
        self._updates.append([index, rows, int(step), int(episode), int(replay), record])

    def add_transitions(self, transitions: Mapping[str, Any]) -> None:
        """Buffer transitions ``[R, T, ...]`` of every run."""
        names = self.names[REPLAY]
        if set(transitions) != set(names):
            raise ValueError(f"{REPLAY} holds {', '.join(names)}; got {', '.join(transitions)}")
        self._transitions.append({k: _as_numpy(transitions[k], self.dtypes[REPLAY][k])
                                  for k in names})

    def add_training(self, records: list[dict]) -> None:
        """Buffer one training record per run."""
        self._training.append(records)

    def add_evaluation(self, records: list[dict]) -> None:
        """Buffer one evaluation record per run."""
        self._evaluation.append(records)

    @property
    def pending_updates(self) -> int:
        """Updates buffered and not yet flushed."""
        return len(self._updates)

    # -- flushing ------------------------------------------------------------------------------

    def flush(self, resume_states: Sequence[dict[str, Any]] | None) -> None:
        """Write everything buffered, then commit each run's ``run.json``."""
        if not (self._updates or self._transitions or self._training or self._evaluation):
            return
        kept = [u for u in self._updates if u[0] % self.every == 0 or u is self._updates[-1]]
        if self._updates and kept[-1][1] is None:
            raise RunStoreError(f"update {kept[-1][0]} is the last before a flush but came "
                                "without its arrays; pass the arrays of the last update before "
                                "each flush, so a resume is exact")
        kept = [u for u in kept if u[1] is not None]
        decided = [u for u in self._updates if u[5] is not None]
        self.flushing = True
        staged = []
        for i, run in enumerate(self.runs):
            counts = dict(run.meta["counts"])
            if self._updates:
                ckpt = run.stores[CHECKPOINTS]
                for name in self.names[CHECKPOINTS]:
                    _append(ckpt[name], _stacked([u[1][name][i] for u in kept]))
                for coord, column in (("update", 0), ("step", 2), ("episode", 3), ("replay", 4)):
                    _append(ckpt[coord], np.array([u[column] for u in kept], np.int64))
                counts["checkpoints"] += len(kept)
                counts["updates"] += len(self._updates)
            if decided:
                record = run.stores[DECISIONS]
                for name in self.names[DECISIONS]:
                    _append(record[name], _stacked([u[5][name][i] for u in decided]))
                _append(record["update"], np.array([u[0] for u in decided], np.int64))
                _append(record["step"], np.array([u[2] for u in decided], np.int64))
                counts["decisions"] += len(decided)
            if self._transitions:
                for name in self.names[REPLAY]:
                    _append(run.stores[REPLAY][name],
                            np.concatenate([t[name][i] for t in self._transitions]))
                first = self.names[REPLAY][0]
                counts["transitions"] += sum(t[first].shape[1] for t in self._transitions)
            for records, key, file in ((self._training, "training", "training.jsonl"),
                                       (self._evaluation, "evaluation", "evaluation.jsonl")):
                if not records:
                    continue
                text = "".join(json.dumps(r[i], allow_nan=False) + "\n"
                               for r in records).encode()
                with (run.path / file).open("r+b") as f:
                    f.seek(counts[f"{key}_bytes"])
                    f.write(text)
                    f.truncate()
                counts[f"{key}_bytes"] += len(text)
                counts["episodes" if key == "training" else "evaluations"] += len(records)
            for store in run.stores:
                consolidate(run.path / store)
            staged.append(counts)
        # Commit only after every run's data is on disk, so runs differ by at most one flush.
        for i, (run, counts) in enumerate(zip(self.runs, staged)):
            counts["flushes"] += 1
            old = run.meta
            run.meta = {**old, "counts": counts, "complete_updates": counts["updates"],
                        "previous": {"counts": old["counts"], "resume": old["resume"]},
                        "resume": None if resume_states is None else resume_states[i],
                        "updated": now()}
            run.write_meta()
        self._updates.clear()
        self._transitions.clear()
        self._training.clear()
        self._evaluation.clear()
        self.flushing = False

    def finish(self, status: str, error: str | None = None,
               diverged: dict[str, Any] | None = None) -> None:
        """Set every run's status (``complete``, ``running``, ``failed``, or ``diverged`` with
        run.json ``diverged``: the non-finite update, what was not finite, the seeds)."""
        for run in self.runs:
            run.meta["status"] = status
            run.meta["updated"] = now()
            if error:
                run.meta["error"] = error
            if diverged is not None:
                run.meta["diverged"] = dict(diverged)
            run.write_meta()


def now() -> str:
    """The time now, ISO 8601 in UTC (``run.json``'s ``created`` and ``updated``)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")

