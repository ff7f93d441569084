"""The Figure 6 / Figure 7 numbers: per ensemble size, means over reruns of Q and volatility.

:func:`analyze` streams every run's window of updates through :func:`iter_q_values` a chunk at a
time, and measures it with the public metric functions (the same ones a notebook calls), so
memory stays at one chunk however long the runs.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from volatility import __version__
from volatility.data.grid import StateGrid
from volatility.data.records import RunError, printable
from volatility.data.runs import Run, RunCollection, open_runs
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    EmptyWindowError,
    NeverSolvedError,
    Window,
    first_solved_update,
    select_window,
    window_spec,
    with_weights,
)
from volatility.progress import progress_bar
from volatility.stats.metrics import (
    SOURCES,
    decision_changes,
    ensemble_decision,
    majority_size,
    policy_churn,
    recorded_decisions,
)
from volatility.stats.qvalues import iter_q_values

__all__ = ["analyze", "RunVolatility", "analyze_run", "records_grid_problem", "WindowPiece",
           "measure_piece", "location_of", "ClusterTaskError", "TASK_EVALUATIONS",
           "on_worker", "on_client"]


class RunVolatility:
    """One run's window, measured: what :func:`analyze` averages over reruns.

    Updates whose Q values on the grid are not all finite (NaN or inf anywhere: diverged or
    damaged weights) have no defined decisions: they are listed in :attr:`non_finite` and
    :attr:`notes`, the update pairs that touch them are left out of the decision changes (the
    change fraction divides by the pairs counted) and have NaN churn, and the updates are left
    out of the majority size. ``q_final`` is the last update's, whatever it holds.

    :meth:`from_records` measures the same from a run's decision records on its probe grid,
    every update of the window (:attr:`source` says which: ``weights`` or ``records``).
    """

    source = "weights"
    """Where the decisions came from: ``weights`` (Q on the grid) or ``records``."""

    def __init__(self, run: Run, index: np.ndarray, grid: StateGrid, chunk: int | None = None,
                 threads: int | None = None, device: str | None = None):
        self._finish(run, index, [measure_piece(run, index, grid, chunk, threads, device)])

    @classmethod
    def from_pieces(cls, run: Run, index: np.ndarray, pieces: list[WindowPiece]
                    ) -> RunVolatility:
        """The window ``index`` measured from its :class:`WindowPiece` s (consecutive pieces of
        ``index``, in order: :func:`measure_piece`, perhaps on other machines). Each pair of
        neighbouring pieces is paired across their boundary, so the result is the one
        ``RunVolatility(run, index, ...)`` computes in one pass, array for array."""
        self = cls.__new__(cls)
        self._finish(run, index, pieces)
        return self

    def _finish(self, run: Run, index: np.ndarray, pieces: list[WindowPiece]) -> None:
        """Merge ``pieces`` (covering ``index`` in order) into this run's measures."""
        self.run = run
        self.updates = index
        self.steps = run.steps[index]
        changes = None
        agree = None
        churn: list[np.ndarray] = []
        pairs = 0
        finite_updates = 0
        bad: list[np.ndarray] = []
        previous: WindowPiece | None = None
        for piece in pieces:
            if previous is not None:  # the pair across the boundary of two pieces
                counted, pair_churn, counted_pairs = _count_pairs(
                    xr.concat([previous.last, piece.first], dim="update"),
                    np.array([previous.last_ok, piece.first_ok]))
                changes = counted if changes is None else changes + counted
                churn.append(pair_churn)
                pairs += counted_pairs
            if piece.changes is not None:
                changes = piece.changes if changes is None else changes + piece.changes
            churn.extend(piece.churn)
            pairs += piece.pairs
            agree = piece.agree if agree is None else agree + piece.agree
            finite_updates += piece.finite_updates
            if piece.non_finite.size:
                bad.append(piece.non_finite)
            previous = piece
        n = len(index)
        self.non_finite = np.concatenate(bad) if bad else np.zeros(0, dtype=np.int64)
        """The window's updates whose Q is not finite somewhere on the grid."""
        self.pairs = pairs
        """The update pairs counted in :attr:`decision_changes` (``n - 1`` when all finite)."""
        self.decision_changes: xr.DataArray = changes
        self.change_fraction: xr.DataArray = changes / pairs if pairs else changes * np.nan
        self.majority_size: xr.DataArray = (agree / finite_updates if finite_updates
                                            else agree * np.nan)
        self.churn = np.concatenate(churn)
        self.q_final: xr.DataArray = pieces[-1].q_last
        self.notes: list[str] = [self._non_finite_note(n)] if self.non_finite.size else []

    @classmethod
    def from_records(cls, run: Run, index: np.ndarray, grid: StateGrid,
                     chunk: int | None = None, threads: int | None = None,
                     device: str | None = None) -> RunVolatility:
        """The window ``index`` measured from the run's decision records on ``grid`` (its
        records' grid: :func:`records_grid_problem` is ``None``): decision changes, change
        fraction, majority size and churn over every update of the window, the decision
        being the recorded vote (:func:`volatility.stats.metrics.recorded_decisions`);
        ``q_final`` from the last update of the window whose weights are kept (a note says
        which)."""
        self = cls.__new__(cls)
        self.source = "records"
        self.run, self.updates, self.steps = run, index, run.steps[index]
        cells = int(np.prod(grid.shape))
        changes = np.zeros(cells, dtype=np.int64)
        agree = np.zeros(cells, dtype=np.int64)
        churn: list[np.ndarray] = []
        previous = None
        for _, _, greedy, decision in recorded_decisions(run, index):
            agree += (greedy == decision[:, None, :]).sum(axis=(0, 1))
            sequence = decision if previous is None else np.concatenate([previous, decision])
            changed = sequence[1:] != sequence[:-1]
            changes += changed.sum(0)
            churn.append(changed.mean(1))
            previous = decision[-1:]
        n = len(index)
        template = xr.DataArray(np.zeros(grid.shape), dims=grid.dims, coords=_grid_coords(grid))
        self.non_finite = np.zeros(0, dtype=np.int64)
        self.pairs = n - 1
        self.decision_changes = template.copy(data=changes.reshape(grid.shape)).rename(
            "decision_changes").assign_attrs(long_name="decision changes along update")
        self.change_fraction = self.decision_changes / self.pairs
        self.majority_size = template.copy(data=(agree / n).reshape(grid.shape)).rename(
            "majority_size")
        self.churn = np.concatenate(churn)
        kept = run.weight_updates
        with_weights = index[np.isin(index, kept)]
        last = int(with_weights[-1]) if with_weights.size else int(kept[kept <= index[-1]][-1])
        q = next(iter_q_values(run, grid, [last], chunk, threads, device))
        self.q_final = q.isel(update=-1).mean("member")
        where = ("the window's last update" if last == index[-1] else
                 "the last update of the window with weights" if with_weights.size else
                 "the last update with weights before the window ends")
        self.notes = [f"{printable(run.name)}: decision changes, majority size and churn over "
                      f"all {n} updates of the window from its decision records on its probe "
                      f"grid (the learner's recorded vote); the final Q surface is update "
                      f"{last}'s (step {int(run.steps[last])}), {where}, evaluated from its "
                      "weights"]
        if not np.isfinite(self.q_final.values).all():
            self.notes.append(f"{printable(run.name)}: Q is not finite (NaN or inf) on the grid "
                              f"at update {last}, the final Q surface")
        return self

    def _non_finite_note(self, n: int) -> str:
        bad = self.non_finite
        shown = ", ".join(str(int(u)) for u in bad[:5]) + (", ..." if bad.size > 5 else "")
        last = (" The final Q surface is the last update's, which is one of them (NaN or inf)."
                if bad[-1] == self.updates[-1] else "")
        return (f"{printable(self.run.name)}: Q is not finite (NaN or inf) on the grid at "
                f"{bad.size} of the window's {n} updates (update {shown}; diverged or damaged "
                f"weights): their decisions are undefined, so they are left out of the "
                f"majority size, and the update pairs touching them are left out of the "
                f"decision changes (the change fraction is over the {self.pairs} pairs left of "
                f"{n - 1}) and have no churn.{last}")


@dataclass
class WindowPiece:
    """What consecutive updates of a run's window give on the grid, before they are paired
    with their neighbours' (:func:`measure_piece`; :meth:`RunVolatility.from_pieces` merges
    them). Everything in it is a count or a per-pair value, so pieces merge exactly."""

    first: xr.DataArray
    """The ensemble decision at the piece's first update (``update`` of length 1)."""
    first_ok: bool
    """Whether Q is finite everywhere at the first update."""
    last: xr.DataArray
    """The ensemble decision at the piece's last update (``update`` of length 1)."""
    last_ok: bool
    """Whether Q is finite everywhere at the last update."""
    changes: xr.DataArray | None
    """Decision changes per cell over the pairs inside the piece (``None``: one update)."""
    pairs: int
    """The pairs inside the piece counted in :attr:`changes`."""
    churn: list[np.ndarray]
    """The churn of every pair inside the piece (NaN: a pair with a non-finite update)."""
    agree: xr.DataArray
    """The majority size per cell summed over the piece's finite updates."""
    finite_updates: int
    """The piece's updates whose Q is finite everywhere."""
    non_finite: np.ndarray
    """The piece's updates whose Q is not finite somewhere."""
    q_last: xr.DataArray
    """Q at the piece's last update, mean over members (``action`` and the grid's dims)."""


def measure_piece(run: Run, index: np.ndarray, grid: StateGrid, chunk: int | None = None,
                  threads: int | None = None, device: str | None = None) -> WindowPiece:
    """Measure the consecutive updates ``index`` (a piece of a window, or all of it) of
    ``run`` on ``grid``, streaming Q a chunk at a time (:func:`iter_q_values`): the
    :class:`WindowPiece` that :meth:`RunVolatility.from_pieces` pairs with its neighbours."""
    changes = None
    agree = None
    churn: list[np.ndarray] = []
    previous = None  # the last decision of the previous chunk, to pair across chunks
    previous_ok = np.ones(0, dtype=bool)
    first = first_ok = last_q = None
    finite_updates = 0
    pairs = 0
    bad: list[np.ndarray] = []
    for q in iter_q_values(run, grid, index, chunk, threads, device):
        ok = _finite_updates(q)
        decisions = ensemble_decision(q)
        if first is None:
            first, first_ok = decisions.isel(update=[0]), bool(ok[0])
        size = majority_size(q, decisions)
        size = size.sum("update") if ok.all() else size.isel(update=ok).sum("update")
        agree = size if agree is None else agree + size
        finite_updates += int(ok.sum())
        if not ok.all():
            bad.append(q["update"].values[~ok])
        if previous is not None:
            decisions = xr.concat([previous, decisions], dim="update")
        ok = np.concatenate([previous_ok, ok])
        if decisions.sizes["update"] >= 2:
            counted, pair_churn, counted_pairs = _count_pairs(decisions, ok)
            churn.append(pair_churn)
            pairs += counted_pairs
            changes = counted if changes is None else changes + counted
        previous = decisions.isel(update=[-1])
        previous_ok = ok[-1:]
        last_q = q.isel(update=-1)
    return WindowPiece(first=first, first_ok=first_ok, last=previous,
                       last_ok=bool(previous_ok[0]), changes=changes, pairs=pairs, churn=churn,
                       agree=agree, finite_updates=finite_updates,
                       non_finite=(np.concatenate(bad) if bad
                                   else np.zeros(0, dtype=np.int64)),
                       q_last=last_q.mean("member"))


def _count_pairs(decisions: xr.DataArray, ok: np.ndarray
                 ) -> tuple[xr.DataArray, np.ndarray, int]:
    """The decision changes per cell, the churn per pair and the pairs counted along
    ``update`` of ``decisions`` (``ok``: which updates have finite Q)."""
    if ok.all():
        return (decision_changes(decisions), policy_churn(decisions).values,
                decisions.sizes["update"] - 1)
    counted, pair_churn, valid = _changes_between_finite(decisions, ok)
    return counted, pair_churn, int(valid.sum())


def _finite_updates(q: xr.DataArray) -> np.ndarray:
    """Per update of ``q``: whether every Q value (all members, actions and cells) is finite."""
    values = q.transpose("update", ...).values
    return np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)


def _changes_between_finite(decisions: xr.DataArray, ok: np.ndarray
                            ) -> tuple[xr.DataArray, np.ndarray, np.ndarray]:
    """Decision changes over the consecutive pairs of finite updates only.

    Returns the changes per cell (as :func:`decision_changes`), the churn per pair (NaN for a
    pair with a non-finite update) and which pairs were counted.
    """
    ordered = decisions.transpose("update", ...)
    values = ordered.values
    valid = ok[1:] & ok[:-1]
    changed = values[1:] != values[:-1]
    counted = changed[valid].sum(axis=0).astype(np.int64)
    template = ordered.isel(update=0, drop=True)
    per_pair = changed.reshape(changed.shape[0], -1).mean(axis=1)
    per_pair[~valid] = np.nan
    changes = template.copy(data=counted).rename("decision_changes")
    changes.attrs = {"long_name": "decision changes along update"}
    return changes, per_pair, valid


def records_grid_problem(run: Run, grid: StateGrid, index: np.ndarray | None = None
                         ) -> str | None:
    """Why ``run``'s decision records cannot give its maps on ``grid`` (at the updates
    ``index``), or ``None`` when they can: the run declares its records' grid
    (``decision_records.grid``), it is ``grid``, the probe states are its states, and every
    update asked for has a record."""
    if run.decision_records is None:
        return f"{run.name} keeps no decision records"
    recorded = StateGrid.of_records(run)
    if recorded is None:
        return f"{run.name}'s decision records declare no grid (decision_records.grid)"
    if not grid.same_as(recorded):
        return (f"the grid {grid.spec} ({grid.fixed_spec}) is not {run.name}'s records' grid "
                f"{recorded.spec} ({recorded.fixed_spec})")
    probe = np.asarray(run.decision_records["probe_state"].values, dtype=np.float32)
    states = grid.states().reshape(-1, len(grid.state_variables)).astype(np.float32)
    if probe.shape != states.shape or not np.array_equal(probe, states):
        return (f"{run.name}'s probe states are not the states of the grid its records "
                "declare")
    if index is not None:
        recorded_updates = np.asarray(run.decision_records["update"].values, dtype=np.int64)
        missing = ~np.isin(index, recorded_updates)
        if missing.any():
            return (f"update {int(index[missing][0])} of {run.name}'s window has no decision "
                    "record")
    return None


@dataclass(frozen=True)
class _Plan:
    """How one run's window is measured: from its decision records (every update of
    ``index``), or from its weights at the updates ``kept`` (``sparse``: fewer than ``index``,
    a run keeping weights every k > 1 updates)."""

    index: np.ndarray
    records: bool
    kept: np.ndarray
    sparse: bool


def _plan(run: Run, grid: StateGrid, window: Window, min_step: int, source: str) -> _Plan:
    """The window of ``run`` and where its decisions come from (raises
    :class:`NeverSolvedError`/:class:`EmptyWindowError`; ValueError for ``source``)."""
    if source not in SOURCES:
        raise ValueError(f"source {source!r}: use one of {', '.join(SOURCES)}")
    index = select_window(run, window, min_step)
    if source != "weights":
        problem = records_grid_problem(run, grid, index)
        if problem is None:
            return _Plan(index, True, index, False)
        if source == "records":
            raise ValueError(f"{problem}: its decision records cannot give the maps (use "
                             "source='weights', or the records' grid)")
    kept = with_weights(run, index, window)
    return _Plan(index, False, kept, kept is not index)


def analyze_run(run: Run, grid: StateGrid | None = None, window: Window = "solved",
                min_step: int = SOLVED_MIN_STEP, chunk: int | None = None,
                threads: int | None = None, device: str | None = None,
                source: str = "auto") -> RunVolatility:
    """Measure one run's window (raises :class:`NeverSolvedError`/:class:`EmptyWindowError`).

    ``source``: ``auto`` reads the decisions from the run's decision records when they were
    made on ``grid`` (``decision_records.grid``, the default grid of such a run: every update of
    the window, :meth:`RunVolatility.from_records`), else from the weights; ``weights`` or
    ``records`` choose (``records`` raises ValueError where they cannot serve). On the weights
    path, a run that keeps its weights only every ``checkpoint_every`` > 1 updates is measured
    on the grid at the window's updates that have weights; its decision records, where it keeps
    them, give the change fraction on its probe states over every update of the window (a
    note)."""
    grid = grid or StateGrid(state_variables=run.state_variables)
    plan = _plan(run, grid, window, min_step, source)
    if plan.records:
        return RunVolatility.from_records(run, plan.index, grid, chunk, threads, device)
    measured = RunVolatility(run, plan.kept, grid, chunk, threads, device)
    if plan.sparse:
        measured.notes.append(_sparse_weights_note(run, plan.index, plan.kept))
    return measured


def _sparse_weights_note(run: Run, index: np.ndarray, kept: np.ndarray) -> str:
    """What the grid maps of a run with sparse weights are, and what its records say."""
    from volatility.stats.metrics import change_fraction, probe_decisions

    note = (f"{printable(run.name)} keeps weights every {run.checkpoint_every} updates: its grid "
            f"maps use the {kept.size} of the window's {index.size} updates that have them "
            f"(decisions {run.checkpoint_every} updates apart)")
    if run.decision_records is None:
        return note + "; it keeps no decision records"
    probe = probe_decisions(run, index, source="records")
    fraction = float(change_fraction(probe["decision"]).mean())
    return (note + f"; on its {probe.sizes['state']} probe states its decision records give a "
            f"mean change fraction of {fraction:.4f} over all {index.size} updates "
            "(vol.probe_decisions)")


def _as_runs(runs: RunCollection | Iterable[Run] | Run | str | Path
             ) -> tuple[list[Run], list[str]]:
    """The runs, and the notes of the folders that were not read (for a folder's runs)."""
    if isinstance(runs, (str, Path)):
        runs = open_runs(runs)
    if isinstance(runs, Run):
        return [runs], []
    skipped = runs.skipped_notes if isinstance(runs, RunCollection) else []
    out = list(runs)
    if not out:
        raise ValueError("no runs to analyse")
    return out, skipped


def _mean_churn(churn: np.ndarray) -> float:
    """The mean over the window's pairs with a churn (NaN pairs: a non-finite update)."""
    finite = churn[~np.isnan(churn)]
    return float(finite.mean()) if finite.size else float("nan")


def _check_comparable(runs: list[Run]) -> None:
    """One configuration per ensemble size, one action set: else the means would mix things."""
    configs: dict[int, set] = {}
    for run in runs:
        config = {k: v for k, v in run.config.items() if k not in ("seed", "ensemble_size")}
        key = (run.algorithm, run.task, json.dumps(config, sort_keys=True, default=str))
        configs.setdefault(run.ensemble_size, set()).add(key)
    mixed = [size for size, keys in configs.items() if len(keys) > 1]
    if mixed:
        raise ValueError(f"the runs with ensemble size {mixed[0]} come from more than one "
                         "configuration; analyse each configuration's folder separately")
    if len({run.actions for run in runs}) > 1:
        raise ValueError("the runs have different action sets; analyse them separately")


def _grid_coords(grid: StateGrid) -> dict:
    return {name: (name, values, {"units": grid.units(name), "long_name": name})
            for name, values in grid.coords.items()}


def analyze(runs: RunCollection | Iterable[Run] | Run | str | Path,
            grid: StateGrid | None = None, window: Window = "solved", progress: bool = True,
            min_step: int = SOLVED_MIN_STEP, chunk: int | None = None,
            threads: int | None = None, device: str | None = None,
            source: str = "auto", *, client=None, workers: int | None = None,
            scheduler: str | None = None, task_updates: int | None = None) -> xr.Dataset:
    """Decision-space volatility per ensemble size, averaged over reruns (Figures 6 and 7).

    Args:
        runs: a :class:`RunCollection`, runs, or a folder of runs (a local path, or a URL
            :func:`~volatility.data.runs.open_runs` reads).
        grid: the states (default :class:`StateGrid()`).
        window: ``"solved"`` (Figure 6d protocol), ``"all"``, ``(step_a, step_b)`` or ``"A:B"``.
            Runs without the window (never solved, or too short) are left out and listed in
            the ``left_out`` attribute.
        progress: show a progress bar over runs (over tasks on a cluster).
        min_step: the ``solved`` window starts at training step >= this too.
        chunk: updates evaluated at once (default: about 128 MiB of Q-values).
        threads: Q-evaluation worker threads (default ``torch.get_num_threads()``; 1 per task
            on a cluster).
        device: the torch device Q is evaluated on (default the CPU; ``"cuda"`` on a GPU).
        source: where decisions come from (:func:`analyze_run`): ``auto`` (a run's decision
            records where they were made on ``grid``, every update of the window; else the
            weights), ``weights`` or ``records``.
        client: a :class:`distributed.Client`: measure the runs as tasks on its cluster (one
            per run, and one per piece of ``task_updates`` updates where a window is longer),
            each task opening its run itself (:func:`~volatility.data.runs.open_run` of the
            run's location: the workers must see it); the pieces are merged here by the same
            code as the serial path, so the Dataset is the serial one at the same ``threads``
            and ``chunk``, array for array (at any ``threads`` on grids where the fast kernel
            takes one network per block, the default 64 x 64 among them; ``docs/analysis.md``,
            "Analysis on a cluster").
        workers: instead of ``client``, a LocalCluster of that many single-threaded worker
            processes for this call (:func:`agents.core.cluster.cluster_client`).
        scheduler: instead of ``client``, the address of an existing dask scheduler.
        task_updates: the most updates one task measures on a cluster (rounded up to a whole
            number of chunks); default about :data:`TASK_EVALUATIONS` Q values per task.

    Returns:
        A Dataset, dims ``ensemble_size``, ``action``, the grid's two axes, ``run`` and
        ``window_update``; its variables are described in ``docs/analysis.md``.
    """
    all_runs, skipped = _as_runs(runs)
    grid = grid or StateGrid(state_variables=all_runs[0].state_variables)
    for run in all_runs:
        grid.check(run.state_variables)
    _check_comparable(all_runs)
    if task_updates is not None and task_updates < 1:
        raise ValueError(f"task_updates must be >= 1, got {task_updates}")

    measured: list[RunVolatility] = []
    left_out: list[dict] = []
    if client is not None or workers is not None or scheduler is not None:
        with contextlib.ExitStack() as stack:
            if client is None:
                from agents.core.cluster import cluster_client

                client = stack.enter_context(cluster_client(workers, scheduler))
            stack.enter_context(on_client())  # after the client, which sets itself as default
            measured, left_out = _measure_on_cluster(client, all_runs, grid, window, min_step,
                                                     chunk, threads, device, source, progress,
                                                     task_updates)
    else:
        for run in progress_bar(all_runs, enabled=progress, desc="analyze", unit="run"):
            try:
                measured.append(analyze_run(run, grid, window, min_step, chunk, threads,
                                            device, source))
            except (NeverSolvedError, EmptyWindowError) as error:
                left_out.append(_left_out(run, error))
    if not measured:
        reasons = " or ".join(sorted({item["reason"] for item in left_out}))
        fix = ("choose another --window, e.g. all"
               if max(run.complete_updates for run in all_runs) >= 2 else
               "they hold fewer than two complete updates, so train them longer")
        raise EmptyWindowError(f"none of the {len(all_runs)} runs has the window "
                               f"{window_spec(window)!r} ({reasons}); {fix}")
    return _assemble(all_runs, measured, left_out, grid, window, min_step, skipped)


def _left_out(run: Run, error: Exception) -> dict:
    """The ``left_out`` entry of a run without the window."""
    return {"run": printable(run.name), "path": printable(run.path),
            "ensemble_size": run.ensemble_size, "seed": run.seed,
            "reason": "never solved" if isinstance(error, NeverSolvedError)
            else "empty window", "message": str(error)}


# --- on a dask cluster -------------------------------------------------------------------------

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


def _grid_parts(grid: StateGrid) -> tuple[dict, dict]:
    """The grid's axes and fixed values: what a worker rebuilds it from over its run's task
    (a grid carries the client's task view, which does not pickle)."""
    return dict(grid.axes), dict(grid.fixed)


def _worker_grid(run: Run, parts: tuple[dict, dict]) -> StateGrid:
    axes, fixed = parts
    return StateGrid(axes, fixed, run.state_variables)


@contextlib.contextmanager
def on_worker(threads: int | None = None):
    """The context of a cluster task's body: dask arrays (a run's lazy zarr stores) are read
    in the task's own thread, not submitted back to the cluster (a single-threaded worker
    waiting on its own cluster would wait forever); torch uses ``threads`` threads."""
    import dask
    import torch

    before = torch.get_num_threads()
    with dask.config.set(scheduler="synchronous"):
        if threads is not None:
            torch.set_num_threads(int(threads))
        try:
            yield
        finally:
            torch.set_num_threads(before)


def on_client():
    """The context of the client's own reads while it holds a cluster: dask arrays are read
    here, with dask's threads, rather than sent to the cluster as tasks."""
    import dask

    return dask.config.set(scheduler="threads")


def _piece_task(location: str, index: np.ndarray, parts: tuple[dict, dict], chunk, threads,
                device) -> WindowPiece:
    """A cluster task: :func:`measure_piece` of the updates ``index`` of the run at
    ``location`` (opened here, on the worker)."""
    from volatility.data.runs import open_run

    with on_worker(threads):
        run = open_run(location)
        return measure_piece(run, index, _worker_grid(run, parts), chunk, threads, device)


def _records_task(location: str, index: np.ndarray, parts: tuple[dict, dict], chunk, threads,
                  device) -> dict:
    """A cluster task: :meth:`RunVolatility.from_records`, without its run (the client's is
    put back)."""
    from volatility.data.runs import open_run

    with on_worker(threads):
        run = open_run(location)
        measured = RunVolatility.from_records(run, index, _worker_grid(run, parts), chunk,
                                              threads, device)
    return {k: v for k, v in vars(measured).items() if k != "run"}


def _note_task(location: str, index: np.ndarray, kept: np.ndarray) -> str:
    """A cluster task: the note of a run that keeps weights every k > 1 updates."""
    from volatility.data.runs import open_run

    with on_worker():
        return _sparse_weights_note(open_run(location), index, kept)


def _task_updates(run: Run, grid: StateGrid, chunk: int | None, task_updates: int | None
                  ) -> int:
    """The updates of one piece of ``run``'s window: ``task_updates`` (default about
    :data:`TASK_EVALUATIONS` Q values) rounded up to whole chunks of :func:`iter_q_values`."""
    from volatility.stats.qvalues import _chunk_updates

    values = run.ensemble_size * max(1, len(run.actions)) * int(np.prod(grid.shape))
    size = _chunk_updates(4 * values, chunk, run)
    wanted = task_updates if task_updates is not None else max(1, TASK_EVALUATIONS // values)
    return size * max(1, -(-int(wanted) // size))


def _measure_on_cluster(client, all_runs: list[Run], grid: StateGrid, window: Window,
                        min_step: int, chunk, threads, device, source: str, progress: bool,
                        task_updates: int | None) -> tuple[list[RunVolatility], list[dict]]:
    """:func:`analyze`'s loop over runs as tasks on ``client``'s cluster: the windows are
    chosen here (:func:`_plan`, as the serial path does), every run or piece of a window is
    measured on a worker and the pieces are merged here (:meth:`RunVolatility.from_pieces`)."""
    threads = 1 if threads is None else threads
    parts = _grid_parts(grid)
    planned: dict[int, _Plan] = {}
    left_out: list[dict] = []
    tasks: list[tuple[Any, int, str, int]] = []  # (future, run, kind, piece)
    for i, run in enumerate(all_runs):
        try:
            plan = planned[i] = _plan(run, grid, window, min_step, source)
        except (NeverSolvedError, EmptyWindowError) as error:
            left_out.append(_left_out(run, error))
            continue
        where = location_of(run)
        priority = run.ensemble_size * len(plan.kept)  # the largest first: a short tail
        if plan.records:
            tasks.append((client.submit(_records_task, where, plan.index, parts, chunk,
                                        threads, device, pure=False, priority=priority),
                          i, "records", 0))
            continue
        size = _task_updates(run, grid, chunk, task_updates)
        for k, start in enumerate(range(0, len(plan.kept), size)):
            tasks.append((client.submit(_piece_task, where, plan.kept[start:start + size],
                                        parts, chunk, threads, device, pure=False,
                                        priority=priority), i, "piece", k))
        if plan.sparse:
            tasks.append((client.submit(_note_task, where, plan.index, plan.kept, pure=False,
                                        priority=priority), i, "note", 0))
    results = _gather(client, tasks, all_runs, progress)
    measured = []
    for i, run in enumerate(all_runs):
        if i not in planned:
            continue
        mine = results[i]
        if planned[i].records:
            measured.append(_attach(run, mine["records"][0]))
            continue
        pieces = [mine["piece"][k] for k in sorted(mine["piece"])]
        one = RunVolatility.from_pieces(run, planned[i].kept, pieces)
        if planned[i].sparse:
            one.notes.append(mine["note"][0])
        measured.append(one)
    return measured, left_out


def _attach(run: Run, state: dict) -> RunVolatility:
    """A :class:`RunVolatility` from a worker's attributes and the client's ``run``."""
    measured = RunVolatility.__new__(RunVolatility)
    vars(measured).update(state)
    measured.run = run
    return measured


def _gather(client, tasks: list, all_runs: list[Run], progress: bool) -> dict:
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


def _assemble(all_runs: list[Run], measured: list[RunVolatility], left_out: list[dict],
              grid: StateGrid, window: Window, min_step: int,
              skipped: list[str] = ()) -> xr.Dataset:
    sizes = sorted({r.ensemble_size for r in all_runs})
    cells = grid.dims
    coords = {"ensemble_size": ("ensemble_size", np.array(sizes, dtype=np.int64)),
              "action": ("action", measured[0].q_final["action"].values),
              **_grid_coords(grid)}
    n_actions = coords["action"][1].size
    shape = grid.shape

    def per_size(stack: list[np.ndarray], fill_shape: tuple[int, ...]) -> np.ndarray:
        return np.mean(stack, axis=0) if stack else np.full(fill_shape, np.nan)

    q_final, q_surface, changes, fraction, agree, churn = [], [], [], [], [], []
    for size in sizes:
        group = [m for m in measured if m.run.ensemble_size == size]
        finals = [m.q_final.transpose("action", *cells).values.astype(np.float64) for m in group]
        q_final.append(per_size(finals, (n_actions, *shape)))
        q_surface.append(per_size([f.max(0) for f in finals], shape))
        changes.append(per_size([m.decision_changes.transpose(*cells).values for m in group],
                                shape))
        fraction.append(per_size([m.change_fraction.transpose(*cells).values for m in group],
                                 shape))
        agree.append(per_size([m.majority_size.transpose(*cells).values for m in group], shape))
        churn.append(float(np.mean([_mean_churn(m.churn) for m in group])) if group
                     else np.nan)

    q_final_arr = np.array(q_final)
    data = {
        "q_final": (("ensemble_size", "action", *cells), q_final_arr,
                    {"long_name": "final Q per action (mean over members, then reruns)"}),
        "q_surface": (("ensemble_size", *cells), np.array(q_surface),
                      {"long_name": "max over actions of the final member-mean Q (mean over "
                                    "reruns)"}),
        "q_difference": (("ensemble_size", *cells), q_final_arr[:, 0] - q_final_arr[:, -1],
                         {"long_name": f"Q(a={coords['action'][1][0]}) - "
                                       f"Q(a={coords['action'][1][-1]}) (final, mean over "
                                       "members, then reruns)"}),
        "decision_changes": (("ensemble_size", *cells), np.array(changes),
                             {"long_name": "decision changes in the window (mean over reruns)"}),
        "change_fraction": (("ensemble_size", *cells), np.array(fraction),
                            {"long_name": "fraction of the window's update pairs changing the "
                                          "decision (mean over reruns)"}),
        "majority_size": (("ensemble_size", *cells), np.array(agree),
                          {"long_name": "members agreeing with the ensemble decision (mean over "
                                        "the window's updates, then reruns)"}),
        "churn_mean": (("ensemble_size",), np.array(churn),
                       {"long_name": "policy churn on the grid (mean over the window's updates, "
                                     "then reruns)"}),
        "runs_total": (("ensemble_size",),
                       np.array([sum(r.ensemble_size == s for r in all_runs) for s in sizes],
                                dtype=np.int64), {"long_name": "runs found"}),
        "runs_analyzed": (("ensemble_size",),
                          np.array([sum(m.run.ensemble_size == s for m in measured)
                                    for s in sizes], dtype=np.int64),
                          {"long_name": "runs with the window, averaged here"}),
        "runs_solved": (("ensemble_size",),
                        np.array([sum(r.ensemble_size == s and first_solved_update(r) is not None
                                      for r in all_runs) for s in sizes], dtype=np.int64),
                        {"long_name": "runs with a solving evaluation"}),
    }
    data.update(_per_run(measured, cells))
    run_coords = {
        "run": ("run", np.arange(len(measured), dtype=np.int64)),
        "run_name": ("run", np.array([printable(m.run.name) for m in measured], dtype=object)),
        "seed": ("run", np.array([m.run.seed for m in measured], dtype=np.int64)),
        "run_ensemble_size": ("run", np.array([m.run.ensemble_size for m in measured],
                                              dtype=np.int64)),
        "window_update": ("window_update",
                          np.arange(1, max(len(m.churn) for m in measured) + 1, dtype=np.int64)),
    }
    notes = ([printable(r.note) for r in all_runs if r.note]
             + [note for m in measured for note in m.notes] + list(skipped))
    attrs = {
        "title": "decision-space volatility (Elliott & Anderson, Figures 6 and 7)",
        "window": window_spec(window),
        "min_step": int(min_step),
        "grid": grid.spec,
        "fixed": grid.fixed_spec,
        "state_variables": ",".join(grid.state_variables),
        "left_out": json.dumps(left_out),
        "notes": json.dumps(notes),
        "crowd_volatility_version": __version__,
    }
    return xr.Dataset(data, coords={**coords, **run_coords}, attrs=attrs)


def _per_run(measured: list[RunVolatility], cells: tuple[str, ...]) -> dict:
    width = max(len(m.churn) for m in measured)
    churn = np.full((len(measured), width), np.nan)
    churn_step = np.full((len(measured), width), -1, dtype=np.int64)
    for i, m in enumerate(measured):
        churn[i, : len(m.churn)] = m.churn
        churn_step[i, : len(m.churn)] = m.steps[1:]

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(m, name).transpose(*cells).values for m in measured])

    return {
        "run_q_final": (("run", "action", *cells),
                        np.stack([m.q_final.transpose("action", *cells).values
                                  for m in measured]),
                        {"long_name": "final Q per action (mean over members)"}),
        "run_decision_changes": (("run", *cells), stack("decision_changes").astype(np.int64),
                                 {"long_name": "decision changes in the window"}),
        "run_change_fraction": (("run", *cells), stack("change_fraction"),
                                {"long_name": "fraction of the window's update pairs changing "
                                              "the decision"}),
        "run_majority_size": (("run", *cells), stack("majority_size"),
                              {"long_name": "members agreeing with the ensemble decision "
                                            "(mean over the window)"}),
        "run_churn": (("run", "window_update"), churn,
                      {"long_name": "policy churn on the grid at each window update after the "
                                    "first (NaN past the run's window, and for "
                                    "pairs with a non-finite update)"}),
        "run_churn_step": (("run", "window_update"), churn_step,
                           {"long_name": "training step of each churn value (-1 past the run's "
                                         "window)"}),
        "run_churn_mean": (("run",), np.array([_mean_churn(m.churn) for m in measured]),
                           {"long_name": "policy churn on the grid (mean over the window)"}),
        "run_window_start_step": (("run",), np.array([m.steps[0] for m in measured],
                                                     dtype=np.int64),
                                  {"long_name": "training step of the window's first update"}),
        "run_window_updates": (("run",), np.array([len(m.updates) for m in measured],
                                                  dtype=np.int64),
                               {"long_name": "updates in the window"}),
        "run_first_solved_update": (("run",),
                                    np.array([first_solved_update(m.run)
                                              if first_solved_update(m.run) is not None else -1
                                              for m in measured], dtype=np.int64),
                                    {"long_name": "checkpoint of the first solving evaluation "
                                                  "(-1: never)"}),
    }
