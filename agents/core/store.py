"""The run store: one directory per (configuration, seed), appended in crash-safe flushes.

Layout of a run directory (the full specification is ``docs/run-format.md``)::

    run.json          metadata, status, counts of complete records, what a resume needs
    checkpoints.zarr  the learner's parameters every ``checkpoint_every`` updates (update 0 =
                      initial), with the coordinates update, step, episode, replay
    replay.zarr       the replay memory: state, action, reward, next_state along `transition`
    decisions.zarr    (optional) each member's greedy action at fixed probe states, per update
    training.jsonl    one line per episode
    evaluation.jsonl  one line per evaluation

The learner declares what the stores hold (:class:`StoreSpec`, :class:`ArraySpec`); the writer
knows no layers. Writes are buffered in memory and flushed together. A flush first appends to
the zarr arrays (zarr writes each chunk to a temporary file and renames it, so a chunk is never
half-written), then consolidates each store's metadata, then replaces ``run.json`` atomically.
``run.json``'s counts are the truth: a reader slices every array and file to them, so a flush
killed at any point leaves the run readable up to its previous flush, and a resume truncates the
excess. Consolidated metadata is written after the data, so even a plain ``xarray.open_zarr``
sees only complete rows. The seeds of one configuration train in lockstep and are flushed
together; ``run.json`` also keeps the previous flush's counts so a resume can bring a group
killed between two seeds' ``run.json`` writes back to one common flush.
"""

from __future__ import annotations

from agents.core.format import FORMAT, FORMAT_VERSION
from agents.core.groupwriter import WRITTEN_VERSION, RunGroupWriter, now
from agents.core.layout import ArraySpec, StoreSpec
from agents.core.rundir import (
    WRITER_FILES,
    RunStoreError,
    environment_versions,
    exists_error,
    lock_runs,
    read_run_json,
    run_contents,
    run_name,
    write_json_atomic,
)
from agents.core.runwriter import RunWriter

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "WRITTEN_VERSION",
    "ArraySpec",
    "StoreSpec",
    "RunStoreError",
    "RunGroupWriter",
    "RunWriter",
    "WRITER_FILES",
    "lock_runs",
    "exists_error",
    "run_contents",
    "run_name",
    "read_run_json",
    "write_json_atomic",
    "environment_versions",
    "now",
]
