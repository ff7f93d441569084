"""Non-finite training is a failure, not a result: finite settings, and a learner that stops.

A learner checks every optimiser update (:func:`finite_rows`, :func:`check_update`: one cheap
reduction over its new weights and its loss) and raises :class:`Diverged` at the first update
whose weights or loss are not finite (NaN or inf). The driver then flushes what came before
that update's episode (whole episodes only, so the run resumes exactly from there), marks every
run of the group ``diverged`` (run.json ``diverged``: the update, what was not finite and the
seeds; ``error``: one line) and raises :class:`Diverged` naming the runs (:func:`stop_diverged`). A
resume of a diverged run is refused (:func:`diverged_refusal`): the same settings diverge
again, and other settings make another run (``--force``).

Settings must be finite (:func:`check_finite_fields`, called by every learner's config), so
that run.json is standard JSON (written with ``allow_nan=False``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from agents.core.rundir import RunStoreError

__all__ = ["Diverged", "check_finite_fields", "finite_rows", "check_update", "check_records",
           "stop_diverged", "diverged_refusal", "writer_seeds", "STATUS"]

STATUS = "diverged"
"""run.json ``status`` of a run stopped by a non-finite update."""


class Diverged(RunStoreError):
    """Update ``update`` of a learner left ``what`` non-finite for ``seeds`` (a one-line
    message; the driver's names the runs)."""

    def __init__(self, update: int, what: str, seeds: Sequence[int], message: str | None = None):
        self.update, self.what, self.seeds = int(update), str(what), [int(s) for s in seeds]
        super().__init__(message or f"training diverged at update {self.update}: {self.what} "
                         f"is not finite (NaN or inf) for seed "
                         f"{', '.join(map(str, self.seeds))}")

    def record(self) -> dict[str, Any]:
        """run.json ``diverged``."""
        return {"update": self.update, "what": self.what, "seeds": list(self.seeds)}


def _floats(value: Any, name: str):
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
    elif isinstance(value, (tuple, list)):
        for item in value:
            _floats(item, name)


def check_finite_fields(config: Any) -> None:
    """Raise a one-line ``ValueError`` naming the first field of the dataclass ``config`` that
    holds a non-finite float (``inf``, ``nan``; in tuples too)."""
    for field in dataclasses.fields(config):
        _floats(getattr(config, field.name), field.name)


def finite_rows(values: Sequence[Any], rows: int = 1) -> Tensor:
    """Whether each of ``rows`` leading rows of ``values`` (a tensor or tensors ``[rows, ...]``,
    or numbers when ``rows`` is 1) is finite everywhere: a bool tensor ``[rows]``.

    One sum per tensor and row in its own dtype, the fast path: a NaN or inf entry makes the
    sum non-finite, so a finite sum proves the row finite; a non-finite sum may be an overflow
    of finite entries, so only then is the row checked entry by entry."""
    if isinstance(values, Tensor):  # one tensor, not a sequence of its rows
        values = [values]
    tensors = [v.detach() if isinstance(v, Tensor)
               else torch.tensor(v, dtype=torch.float64) for v in values]
    sums = torch.stack([t.reshape(rows, -1).sum(1).double() for t in tensors])
    ok = torch.isfinite(sums).all(0)
    if bool(ok.all()):
        return ok
    return torch.stack([torch.isfinite(t.reshape(rows, -1)).all(1) for t in tensors]).all(0)


def check_update(update: int, seeds: Sequence[int], **checks: Any) -> None:
    """Raise :class:`Diverged` for the first of ``checks`` (in order; ``critic_loss=`` is named
    "critic loss") that is not finite for some seed, naming update ``update`` and those seeds.

    Each check is what :func:`finite_rows` takes (rows: one per seed), or its result (a bool
    tensor ``[seeds]``)."""
    rows = len(seeds)
    flags = [(name.replace("_", " "), value if isinstance(value, Tensor)
              and value.dtype == torch.bool else finite_rows(value, rows))
             for name, value in checks.items()]
    for what, ok in flags:
        ok = ok.cpu()
        if not bool(ok.all()):
            raise Diverged(update, what, [s for s, good in zip(seeds, ok.tolist()) if not good])


def check_records(writer: Any, result: Any) -> None:
    """Raise :class:`Diverged` if a training or evaluation record of the episode ``result``
    holds a non-finite number (the records are standard JSON), naming the episode's first
    update (``writer``: where it goes)."""
    for kind, records in (("training", result.training), ("evaluation", result.evaluation)):
        for seed, record in zip(writer_seeds(writer), records or ()):
            try:
                json.dumps(record, allow_nan=False)
            except ValueError:
                key = next((k for k, v in record.items() if not _finite_value(v)), "a value")
                update = writer.runs[0].meta["counts"]["updates"] + writer.pending_updates
                raise Diverged(update, f"the {kind} record's {key}", [seed]) from None


def writer_seeds(writer: Any) -> list[int]:
    """The seeds of ``writer``'s runs, in order."""
    return [int(run.meta["seed"]) for run in writer.runs]


def _finite_value(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)
    except ValueError:
        return False
    return True


def _runs(paths: Sequence[Path]) -> str:
    return str(paths[0]) + (f" (and {len(paths) - 1} more of its lockstep group)"
                            if len(paths) > 1 else "")


def stop_diverged(writer: Any, paths: Sequence[Path], diverged: Diverged,
         snapshot: list[dict[str, Any]] | None, on_flush: Any = None) -> Diverged:
    """After ``diverged`` (raised at a whole-episode boundary): flush what ``writer`` holds up to
    it (its resume states ``snapshot``), mark every run ``diverged``, call ``on_flush(paths)``
    (a mirror uploads) and return the error to raise, naming the runs, the update and the last
    update kept."""
    with contextlib.suppress(OSError):
        if snapshot is not None and not writer.flushing:
            writer.flush(snapshot)
    kept = writer.runs[0].meta["counts"]["updates"] - 1
    line = (f"{_runs(paths)} diverged at update {diverged.update}: {diverged.what} is not "
            f"finite (NaN or inf) for seed {', '.join(map(str, diverged.seeds))}")
    with contextlib.suppress(OSError):
        writer.finish(STATUS, error=line, diverged=diverged.record())
    if on_flush is not None:
        with contextlib.suppress(Exception):  # the mirror too, where it can
            on_flush(paths)
    return Diverged(diverged.update, diverged.what, diverged.seeds,
                    f"{line}; training stopped, the run keeps its updates up to {kept}: "
                    "train it again with other (smaller) settings and --force")


def diverged_refusal(path: Path, meta: dict[str, Any]) -> RunStoreError | None:
    """The refusal to resume a ``diverged`` run (``None`` for any other status)."""
    if meta.get("status") != STATUS:
        return None
    info = meta.get("diverged") if isinstance(meta.get("diverged"), dict) else {}
    at = f" at update {info['update']}" if "update" in info else ""
    return RunStoreError(f"{path} diverged{at} ({info.get('what', 'a non-finite update')}); "
                         "resuming with the same settings would diverge again: train it again "
                         "with other settings and --force")
