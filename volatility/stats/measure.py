"""One run's window measured: :class:`RunVolatility` (decision changes, change fraction,
majority size, churn, the final Q surface) from its weights or decision records, piece by piece
(:func:`measure_piece`, :meth:`RunVolatility.from_pieces`), and which updates a window holds
(:func:`plan_window`). :mod:`volatility.stats.analysis` averages these over reruns; the cluster
path (:mod:`volatility.stats.cluster_analysis`) measures the pieces on workers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    NeverSolvedError,
    Window,
    select_window,
    with_weights,
)
from volatility.stats.continuous import BoxMeasures
from volatility.stats.decide import DiscreteMeasures, DiscreteRecordMeasures, Measures
from volatility.stats.metrics import SOURCES
from volatility.stats.qvalues import iter_q_values

__all__ = ["Measures", "RunVolatility", "Totals", "MEASURES", "measures_of", "analyze_run",
           "records_grid_problem", "WindowPiece", "measure_piece", "WindowPlan", "plan_window",
           "left_out_entry", "sparse_weights_note"]


class RunVolatility:
    """One run's window, measured: what :func:`analyze` averages over reruns.

    The same for every decision space (the per-space parts are a :class:`Measures`:
    :class:`DiscreteMeasures`, :class:`volatility.stats.continuous.BoxMeasures`):
    :attr:`decision_changes` (per cell, the update pairs whose decision changed),
    :attr:`change_fraction` (over the pairs counted), :attr:`agreement` (the crowd's agreement
    per cell, a mean over the updates: the majority size, or the critics' std), :attr:`churn`
    (per pair, the fraction of cells changed), :attr:`pair_means` (per-pair values a space
    accumulates, e.g. the mean action change) and :attr:`final` (what the last update leaves:
    ``q_final``, or the final action and value).

    Updates whose evaluated values on the grid are not all finite (NaN or inf anywhere:
    diverged or damaged weights) have no defined decisions: they are listed in
    :attr:`non_finite` and :attr:`notes`, the update pairs that touch them are left out of the
    decision changes and of their denominator (the change fraction divides by the pairs
    counted) and have NaN churn, and the updates are left out of the agreement. The final
    values are the last update's, whatever they hold.

    :meth:`from_records` measures the same from a run's decision records on its probe grid,
    every update of the window (:attr:`source` says which: ``weights`` or ``records``).
    """

    source = "weights"
    """Where the decisions came from: ``weights`` (evaluated on the grid) or ``records``."""

    def __init__(self, run: Run, index: np.ndarray, grid: StateGrid, chunk: int | None = None,
                 threads: int | None = None, device: str | None = None, *,
                 tolerance: float | None = None, progress=None,
                 measures: Measures | None = None):
        measures = measures or measures_of(run, tolerance)
        self._finish(run, index, [measure_piece(run, index, grid, chunk, threads, device,
                                                measures=measures, progress=progress)],
                     measures)

    @classmethod
    def from_pieces(cls, run: Run, index: np.ndarray, pieces: list[WindowPiece],
                    tolerance: float | None = None) -> RunVolatility:
        """The window ``index`` measured from its :class:`WindowPiece` s (consecutive pieces of
        ``index``, in order: :func:`measure_piece`, perhaps on other machines). Each pair of
        neighbouring pieces is paired across their boundary, so the result is the one
        ``RunVolatility(run, index, ...)`` computes in one pass, array for array."""
        self = cls.__new__(cls)
        self._finish(run, index, pieces, measures_of(run, tolerance))
        return self

    @property
    def steps(self) -> np.ndarray:
        """The training step of each update of the window."""
        return self.run.steps[self.updates]

    @property
    def majority_size(self) -> xr.DataArray:
        """The agreement of a discrete crowd: members voting with the decision, per cell."""
        return self.agreement

    @property
    def q_final(self) -> xr.DataArray:
        """Q at the window's last update, mean over members (discrete runs)."""
        return self.final["q_final"]

    def _finish(self, run: Run, index: np.ndarray, pieces: list[WindowPiece],
                measures: Measures) -> None:
        """Merge ``pieces`` (covering ``index`` in order) into this run's measures."""
        self.run = run
        self.updates = index
        changes = None
        totals = Totals()
        churn: list[np.ndarray] = []
        curves: dict[str, list[np.ndarray]] = {}
        bad: list[np.ndarray] = []
        previous: WindowPiece | None = None
        for piece in pieces:
            if previous is not None:  # the pair across the boundary of two pieces
                across = Totals()
                pair, pair_curves = across.count_pairs(
                    measures, xr.concat([previous.last, piece.first], dim="update"),
                    np.array([previous.last_ok, piece.first_ok]))
                churn.append(pair)
                extend(curves, {name: [v] for name, v in pair_curves.items()})
                totals.add(across)
            churn.extend(piece.churn)
            extend(curves, piece.curves)
            totals.add(piece.totals)
            if piece.non_finite.size:
                bad.append(piece.non_finite)
            previous = piece
        n = len(index)
        changes = totals.changes
        pairs = totals.pairs
        self.non_finite = np.concatenate(bad) if bad else np.zeros(0, dtype=np.int64)
        """The window's updates whose evaluated values are not finite somewhere on the grid."""
        self.pairs = pairs
        """The update pairs counted in :attr:`decision_changes` (``n - 1`` when all finite)."""
        self.decision_changes: xr.DataArray = changes
        self.change_fraction: xr.DataArray = changes / pairs if pairs else changes * np.nan
        self.agreement = measures.mean_agreement(totals.agree, totals.agree_count)
        self.pair_means = {name: total / pairs if pairs else total * np.nan
                           for name, total in totals.pair_sums.items()}
        self.churn = np.concatenate(churn) if churn else np.zeros(0)
        self.curves = {name: np.concatenate(parts) for name, parts in curves.items()}
        """The space's curves (:meth:`Measures.update_curves`, :meth:`Measures.pair_curves`)."""
        self.final: dict = pieces[-1].final
        self.notes: list[str] = ([self._non_finite_note(n, measures.values_name)]
                                 if self.non_finite.size else [])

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
        self = cls(run, index, grid, measures=DiscreteRecordMeasures(grid))
        self.source = "records"
        n = len(index)
        kept = run.weight_updates
        with_weights = index[np.isin(index, kept)]
        last = int(with_weights[-1]) if with_weights.size else int(kept[kept <= index[-1]][-1])
        self.final = DiscreteMeasures().final(
            next(iter_q_values(run, grid, [last], chunk, threads, device)))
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

    def _non_finite_note(self, n: int, what: tuple[str, str, str]) -> str:
        values, agreement, final = what
        bad = self.non_finite
        shown = ", ".join(str(int(u)) for u in bad[:5]) + (", ..." if bad.size > 5 else "")
        last = (f" The {final} is the last update's, which is one of them (NaN or inf)."
                if bad[-1] == self.updates[-1] else "")
        return (f"{printable(self.run.name)}: {values} not finite (NaN or inf) on the grid at "
                f"{bad.size} of the window's {n} updates (update {shown}; diverged or damaged "
                f"weights): their decisions are undefined, so they are left out of the "
                f"{agreement}, and the update pairs touching them are left out of the "
                f"decision changes (the change fraction is over the {self.pairs} pairs left of "
                f"{n - 1}) and have no churn.{last}")


MEASURES: dict[str, type[Measures]] = {"discrete": DiscreteMeasures, "box": BoxMeasures}
"""The measuring engine's per-space parts, by ``action_space.kind``."""


def measures_of(run: Run, tolerance: float | None = None) -> Measures:
    """The :class:`Measures` of ``run``'s decision space (``tolerance``: a box's move)."""
    return MEASURES[run.decision_space.kind](run, tolerance)


class Totals:
    """Counts that merge exactly: the decision changes per cell and the pairs they are over,
    per-pair sums, and the agreement's total and count."""

    def __init__(self):
        self.changes: xr.DataArray | None = None
        self.pairs = 0
        self.pair_sums: dict[str, np.ndarray] = {}
        self.agree: Any = None
        self.agree_count: Any = 0

    def add(self, other: Totals) -> None:
        """Add ``other``'s counts to these."""
        if other.changes is not None:
            self.changes = (other.changes if self.changes is None
                            else self.changes + other.changes)
        self.pairs += other.pairs
        for name, total in other.pair_sums.items():
            self.pair_sums[name] = (total if name not in self.pair_sums
                                    else self.pair_sums[name] + total)
        if other.agree is not None:
            self.agree = other.agree if self.agree is None else self.agree + other.agree
            self.agree_count = self.agree_count + other.agree_count

    def count_pairs(self, measures: Measures, decisions: xr.DataArray, ok: np.ndarray
                    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Count the consecutive pairs along ``update`` of ``decisions`` (``ok``: which
        updates are finite) whose updates are both finite; returns the churn per pair (NaN for
        a pair with a non-finite update) and the space's pair curves."""
        changed, template, per_pair = measures.compare(decisions)
        valid = ok[1:] & ok[:-1]
        every = bool(valid.all())
        counted = (changed if every else changed[valid]).sum(axis=0).astype(np.int64)
        changes = template.copy(data=counted).rename("decision_changes")
        changes.attrs = {"long_name": "decision changes along update"}
        self.add_changes(changes, int(valid.sum()))
        for name, values in per_pair.items():
            kept = values if every else values[valid]
            total = np.where(np.isfinite(kept), kept, 0).sum(0)
            self.pair_sums[name] = (total if name not in self.pair_sums
                                    else self.pair_sums[name] + total)
        churn = changed.reshape(changed.shape[0], -1).mean(axis=1)
        churn[~valid] = np.nan
        return churn, measures.pair_curves(per_pair, valid)

    def add_changes(self, changes: xr.DataArray, pairs: int) -> None:
        """Add decision changes over ``pairs`` pairs."""
        self.changes = changes if self.changes is None else self.changes + changes
        self.pairs += pairs


@dataclass
class WindowPiece:
    """What consecutive updates of a run's window give on the grid, before they are paired
    with their neighbours' (:func:`measure_piece`; :meth:`RunVolatility.from_pieces` merges
    them). Everything in it is a count or a per-pair value, so pieces merge exactly."""

    first: xr.DataArray
    """The decision at the piece's first update (``update`` of length 1)."""
    first_ok: bool
    """Whether the first update is finite everywhere."""
    last: xr.DataArray
    """The decision at the piece's last update (``update`` of length 1)."""
    last_ok: bool
    """Whether the last update is finite everywhere."""
    totals: Totals
    """The changes over the pairs inside the piece and the agreement over its updates."""
    churn: list[np.ndarray]
    """The churn of every pair inside the piece (NaN: a pair with a non-finite update)."""
    non_finite: np.ndarray
    """The piece's updates that are not finite somewhere."""
    curves: dict[str, list[np.ndarray]]
    """The space's curves over the piece (:attr:`RunVolatility.curves`), in parts."""
    final: dict
    """What the piece's last update leaves (:meth:`Measures.final`)."""


def measure_piece(run: Run, index: np.ndarray, grid: StateGrid, chunk: int | None = None,
                  threads: int | None = None, device: str | None = None, *,
                  measures: Measures | None = None, tolerance: float | None = None,
                  progress=None) -> WindowPiece:
    """Measure the consecutive updates ``index`` (a piece of a window, or all of it) of
    ``run`` on ``grid``, streaming the evaluated values a chunk at a time (``measures``,
    default the run's space's: :func:`measures_of`): the :class:`WindowPiece` that
    :meth:`RunVolatility.from_pieces` pairs with its neighbours. ``progress``: a bar advanced
    by each chunk's updates."""
    measures = measures or measures_of(run, tolerance)
    totals = Totals()
    churn: list[np.ndarray] = []
    previous = None  # the last decision of the previous chunk, to pair across chunks
    previous_ok = np.ones(0, dtype=bool)
    first = first_ok = last = None
    bad: list[np.ndarray] = []
    curves: dict[str, list[np.ndarray]] = {}
    for values in measures.chunks(run, grid, index, chunk, threads, device):
        ok = measures.finite(values)
        extend(curves, {name: [v] for name, v in measures.update_curves(values, ok).items()})
        decisions = measures.decide(values)
        if first is None:
            first, first_ok = decisions.isel(update=[0]), bool(ok[0])
        agree, count = measures.agreement(values, decisions, ok)
        totals.agree = agree if totals.agree is None else totals.agree + agree
        totals.agree_count = totals.agree_count + count
        if not ok.all():
            bad.append(values["update"].values[~ok])
        if previous is not None:
            decisions = xr.concat([previous, decisions], dim="update")
        ok = np.concatenate([previous_ok, ok])
        if decisions.sizes["update"] >= 2:
            pair, pair_curves = totals.count_pairs(measures, decisions, ok)
            churn.append(pair)
            extend(curves, {name: [v] for name, v in pair_curves.items()})
        previous = decisions.isel(update=[-1])
        previous_ok = ok[-1:]
        last = values
        if progress is not None:
            progress.update(values.sizes["update"])
    return WindowPiece(first=first, first_ok=first_ok, last=previous,
                       last_ok=bool(previous_ok[0]), totals=totals, churn=churn,
                       non_finite=(np.concatenate(bad) if bad
                                   else np.zeros(0, dtype=np.int64)),
                       curves=curves, final=measures.final(last))


def extend(curves: dict[str, list[np.ndarray]], more: dict[str, list[np.ndarray]]) -> None:
    """Append the parts ``more`` to the curves' parts, name by name."""
    for name, parts in more.items():
        curves.setdefault(name, []).extend(parts)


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
class WindowPlan:
    """How one run's window is measured: from its decision records (every update of
    ``index``), or from its weights at the updates ``kept`` (``sparse``: fewer than ``index``,
    a run keeping weights every k > 1 updates)."""

    index: np.ndarray
    records: bool
    kept: np.ndarray
    sparse: bool


def plan_window(run: Run, grid: StateGrid, window: Window, min_step: int,
                source: str) -> WindowPlan:
    """The window of ``run`` and where its decisions come from (raises
    :class:`NeverSolvedError`/:class:`EmptyWindowError`; ValueError for ``source``)."""
    if source not in SOURCES:
        raise ValueError(f"source {source!r}: use one of {', '.join(SOURCES)}")
    index = select_window(run, window, min_step)
    if source != "weights":
        problem = records_grid_problem(run, grid, index)
        if problem is None:
            return WindowPlan(index, True, index, False)
        if source == "records":
            raise ValueError(f"{problem}: its decision records cannot give the maps (use "
                             "source='weights', or the records' grid)")
    kept = with_weights(run, index, window)
    return WindowPlan(index, False, kept, kept is not index)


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
    plan = plan_window(run, grid, window, min_step, source)
    if plan.records:
        return RunVolatility.from_records(run, plan.index, grid, chunk, threads, device)
    measured = RunVolatility(run, plan.kept, grid, chunk, threads, device)
    if plan.sparse:
        measured.notes.append(sparse_weights_note(run, plan.index, plan.kept))
    return measured


def sparse_weights_note(run: Run, index: np.ndarray, kept: np.ndarray) -> str:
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


def left_out_entry(run: Run, error: Exception) -> dict:
    """The ``left_out`` entry of a run without the window."""
    return {"run": printable(run.name), "path": printable(run.path),
            "ensemble_size": run.ensemble_size, "seed": run.seed,
            "reason": "never solved" if isinstance(error, NeverSolvedError)
            else "empty window", "message": str(error)}
