"""``volatility analyze`` on a dask.distributed cluster: the client (:func:`cluster`), the
tasks of a window's pieces (:func:`submit_window`; each space submits its own others, through
:meth:`~volatility.stats.measure.SpaceAnalysis.submit`), what a worker runs (it opens its run
itself, from its location), and how the client gathers the results (:func:`gather`) and merges
the pieces back into :class:`~volatility.stats.measure.RunVolatility` objects
(:func:`window_from_pieces`), which :func:`volatility.stats.analysis.analyze` then reduces with
the serial path's code.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np

from volatility.data.grid import StateGrid
from volatility.data.records import RunError, printable
from volatility.data.runs import Run
from volatility.progress import progress_bar
from volatility.stats.measure import (
    Measures,
    RunVolatility,
    WindowPiece,
    measure_piece,
    measures_of,
)
from volatility.stats.qvalues import torch_threads

__all__ = ["TASK_EVALUATIONS", "ClusterTaskError", "location_of", "on_worker", "on_client",
           "cluster", "submit_window", "window_from_pieces", "gather", "grid_parts", "worker_grid"]


TASK_EVALUATIONS = 1 << 27
"""Q values (member x action x cell x update) one cluster task evaluates by default: a few
seconds of one core; a longer window is cut into pieces of whole chunks."""


class ClusterTaskError(RunError):
    """A cluster task that failed (it raised, or its workers kept dying): one line naming the
    run."""


def location_of(run: Run) -> str:
    """Where a worker opens ``run`` (:func:`~volatility.data.runs.open_run`): its
    ``location`` (a URL, or a local path made absolute: a worker may start elsewhere), else
    its path."""
    where = str(getattr(run, "location", None) or run.path)
    return where if "://" in where else str(Path(where).absolute())


def grid_parts(grid: StateGrid) -> tuple[dict, dict]:
    """The grid's axes and fixed values: what a worker rebuilds it from over its run's task
    (a grid carries the client's task view, which does not pickle)."""
    return dict(grid.axes), dict(grid.fixed)


def worker_grid(run: Run, parts: tuple[dict, dict]) -> StateGrid:
    """The grid of :func:`grid_parts` again, on a worker, over ``run``'s task."""
    axes, fixed = parts
    return StateGrid(axes, fixed, run.state_variables)


@contextlib.contextmanager
def on_worker(threads: int | None = None):
    """The context of a cluster task's body: dask arrays (a run's lazy zarr stores) are read
    in the task's own thread, not submitted back to the cluster (a single-threaded worker
    waiting on its own cluster would wait forever); torch uses ``threads`` threads."""
    import dask

    with dask.config.set(scheduler="synchronous"), torch_threads(threads):
        yield


def on_client():
    """The context of the client's own reads while it holds a cluster: dask arrays are read
    here, with dask's threads, rather than sent to the cluster as tasks."""
    import dask

    return dask.config.set(scheduler="threads")


def _piece_task(location: str, index: np.ndarray, parts: tuple[dict, dict], chunk, threads,
                device, tolerance=None) -> WindowPiece:
    """A cluster task: :func:`measure_piece` of the updates ``index`` of the run at
    ``location`` (opened here, on the worker)."""
    from volatility.data.runs import open_run

    with on_worker(threads):
        run = open_run(location)
        return measure_piece(run, index, worker_grid(run, parts), chunk, threads, device,
                             tolerance=tolerance)


def _task_updates(measures: Measures, run: Run, grid: StateGrid, chunk: int | None,
                  task_updates: int | None, updates: int) -> int:
    """The updates of one piece of ``run``'s window of ``updates``: ``task_updates`` (default
    about :data:`TASK_EVALUATIONS` values) rounded up to whole chunks; the whole window where
    the space's pieces do not merge exactly (:attr:`Measures.exact_pieces`)."""
    if not measures.exact_pieces:
        return max(1, updates)
    values = measures.values_per_update(run, grid)
    size = measures.chunk_updates(run, grid, chunk)
    wanted = task_updates if task_updates is not None else max(1, TASK_EVALUATIONS // values)
    return size * max(1, -(-int(wanted) // size))


def submit_window(client, tasks: list, i: int, run: Run, kept: np.ndarray, grid: StateGrid,
                  chunk, threads, device, task_updates: int | None = None,
                  tolerance: float | None = None) -> None:
    """Submit the measuring of ``run``'s updates ``kept`` as tasks on ``client``'s cluster,
    one per piece (:func:`measure_piece` on a worker), appending ``(future, i, "piece", k)``
    to ``tasks`` (:func:`gather`; :func:`window_from_pieces` merges them)."""
    where = location_of(run)
    priority = run.ensemble_size * len(kept)  # the largest first: a short tail
    size = _task_updates(measures_of(run, tolerance), run, grid, chunk, task_updates, len(kept))
    for k, start in enumerate(range(0, len(kept), size)):
        tasks.append((client.submit(_piece_task, where, kept[start:start + size],
                                    grid_parts(grid), chunk, threads, device, tolerance,
                                    pure=False, priority=priority), i, "piece", k))


def window_from_pieces(run: Run, kept: np.ndarray, mine: dict,
                       tolerance: float | None = None) -> RunVolatility:
    """The :class:`RunVolatility` of ``run``'s updates ``kept`` from its gathered pieces
    (``mine``: :func:`gather`'s results of the run)."""
    pieces = [mine["piece"][k] for k in sorted(mine["piece"])]
    return RunVolatility.from_pieces(run, kept, pieces, tolerance)


@contextlib.contextmanager
def cluster(client=None, workers: int | None = None, scheduler: str | None = None):
    """``client``, else one of :func:`agents.core.cluster.cluster_client` (``workers`` local
    processes, or the ``scheduler``'s cluster) for the block; the client's own reads of dask
    arrays stay here meanwhile (:func:`on_client`)."""
    with contextlib.ExitStack() as stack:
        if client is None:
            from agents.core.cluster import cluster_client

            client = stack.enter_context(cluster_client(workers, scheduler))
        stack.enter_context(on_client())  # after the client, which sets itself as default
        yield client


def gather(client, tasks: list, all_runs: list[Run], progress: bool) -> dict:
    """Every task's result, as ``{run: {kind: {piece: result}}}``, with a progress bar over
    the tasks (``tasks``: ``(future, run, kind, piece)``, emptied here so that each result is
    let go on the cluster once it is here); a task that failed cancels the others and raises
    :class:`ClusterTaskError` naming its run."""
    from distributed import as_completed

    owner = {future.key: (i, kind, k) for future, i, kind, k in tasks}
    pending = {future.key: future for future, *_ in tasks}
    tasks.clear()
    results: dict[int, dict[str, dict[int, Any]]] = {}
    bar = progress_bar(None, enabled=progress, total=len(pending), desc="analyze", unit="task")
    try:
        for future in as_completed(list(pending.values())):
            i, kind, k = owner[future.key]
            try:
                value = future.result()
            except Exception as error:  # noqa: BLE001 -- any failure: one line naming the run
                client.cancel(list(pending.values()))
                raise ClusterTaskError(_task_failure(all_runs[i], error)) from None
            results.setdefault(i, {}).setdefault(kind, {})[k] = value
            del pending[future.key]
            bar.update(1)
    finally:
        bar.close()
    return results


def _task_failure(run: Run, error: BaseException) -> str:
    """The one line of a failed cluster task of ``run``."""
    from volatility.data.records import one_line

    name = printable(run.name)
    if type(error).__name__ == "KilledWorker":
        return (f"analysing {name}: its task's worker died again and again (dask's "
                "distributed.scheduler.allowed-failures): look at the workers' memory and logs, "
                "or run it without --workers/--scheduler")
    if isinstance(error, MemoryError):
        return (f"analysing {name}: a worker ran out of memory: use a smaller --grid or fewer "
                "--workers per machine")
    if isinstance(error, (RunError, ValueError)):  # their messages name the fix: in full
        message = " ".join(str(error).split()) or type(error).__name__
        return message if name in message else f"{name}: {message}"
    message = one_line(error) or type(error).__name__
    return f"analysing {name} on a worker failed ({type(error).__name__}: {message})"
