"""What the recorders of a training loop share (:func:`agents.record`'s recorder and SB3's
``RecordRun``): the flush of a buffered batch through the run's group writer, in a thread of
its own while training goes on, and the declared arrays of an MLP's layers."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Self

import numpy as np

__all__ = ["Closing", "Flusher", "write_batch", "layer_specs"]

REPLAY_COLUMNS = ("state", "action", "reward", "next_state", "terminated")
"""The columns of a recorder's buffered transitions (tuples in this order)."""


def write_batch(group: Any, rows: Iterable[Sequence[Any]], transitions: Sequence[tuple],
                training: Sequence[dict], evaluations: Sequence[dict]) -> None:
    """Hand one buffered batch to ``group`` (a :class:`~agents.core.store.RunGroupWriter` of
    one run) and flush it (crash-safe: the data, then run.json). ``rows``: ``(arrays, step,
    episode, replay, decisions)`` per update, the arrays with their leading run axis;
    ``transitions``: tuples of :data:`REPLAY_COLUMNS`."""
    for arrays, step, episode, replay, decisions in rows:  # the recorder's own arrays: no copy
        group.add_update(arrays, step=step, episode=episode, replay=replay, decisions=decisions,
                         copy=False)
    if transitions:
        columns = list(zip(*transitions))
        group.add_transitions({n: np.stack(c)[None] for n, c in zip(REPLAY_COLUMNS, columns)})
    for record in training:
        group.add_training([record])
    for record in evaluations:
        group.add_evaluation([record])
    group.flush(None)


class Flusher:
    """One flush at a time: ``run(write, batch)`` calls ``write(batch)`` in a thread of its own
    (``background``) or here; :meth:`join` waits for it and hands back its error, if any (a
    flush thread's error is raised in the training's thread, by the recorder)."""

    def __init__(self, name: str):
        self.name = name
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def run(self, write: Callable[[Any], None], batch: Any, background: bool) -> None:
        def work() -> None:
            try:
                write(batch)
            except BaseException as error:  # handed to the training's thread by join()
                self._error = error

        if background:
            self._thread = threading.Thread(target=work, name=self.name, daemon=True)
            self._thread.start()
        else:
            work()

    def join(self) -> BaseException | None:
        """Wait for the flush in progress; its error (once), or ``None``."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        error, self._error = self._error, None
        return error


def layer_specs(prefix: str, layers: Sequence[Sequence[int]], dims: Sequence[str],
                members: int | None, weight_name: Callable[[int], str],
                bias_name: Callable[[int], str]) -> dict[str, Any]:
    """The declared arrays of an MLP's layers ``[[fan_in, fan_out], ...]``: ``<prefix>w<i>
    [(member,) fan_in, fan_out]`` and ``<prefix>b<i> [(member,) fan_out]`` along ``update``,
    ``dims`` naming the layers' sides (``len(layers) + 1``), ``members`` the ensemble axis
    (``None``: no member axis), the long names from ``weight_name(i)`` and ``bias_name(i)``."""
    from agents.core.layout import ArraySpec

    member = () if members is None else ("member",)
    count = () if members is None else (members,)
    out = {}
    for i, (fan_in, fan_out) in enumerate(layers):
        out[f"{prefix}w{i}"] = ArraySpec(("update", *member, dims[i], dims[i + 1]),
                                         (*count, fan_in, fan_out), "float32", weight_name(i))
        out[f"{prefix}b{i}"] = ArraySpec(("update", *member, dims[i + 1]), (*count, fan_out),
                                         "float32", bias_name(i))
    return out


class Closing:
    """A writer as a context manager: leaving the block calls ``close("complete")``, or, on an
    exception, ``close("failed", error=...)`` (the exception goes on)."""

    def close(self, status: str = "complete", error: str | None = None) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        if error is None:
            self.close("complete")
        else:
            self.close("failed", error=f"{kind.__name__}: {error}")
        return False
