"""One run's window measured: :class:`RunVolatility` (decision changes, change fraction,
majority size, churn, the final Q surface) from its weights or decision records, piece by piece
(:func:`measure_piece`, :meth:`RunVolatility.from_pieces`) through a space's :class:`Measures`,
and what a space's analysis of a folder is made of (:class:`SpaceAnalysis`).
:mod:`volatility.stats.analysis` runs it for every space; the cluster path
(:mod:`volatility.stats.cluster_analysis`) measures the pieces on workers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import import_module
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run
from volatility.data.windows import NeverSolvedError

__all__ = ["Measures", "RunVolatility", "Totals", "MEASURES", "measures_of", "WindowPiece",
           "measure_piece", "left_out_entry", "SpaceAnalysis", "check_configs"]


class Measures:
    """The per-space parts of the measuring engine (:func:`measure_piece`): what a decision
    is from the evaluated values, when it changed, what the crowd's agreement is, and what the
    last update leaves. One subclass per decision space, in :data:`MEASURES`."""

    values_name: tuple[str, str, str] = ("Q is", "agreement", "final values")
    """The note's words: the values evaluated, the agreement, the final values."""
    exact_pieces: bool = True
    """Whether pieces of a window measured apart merge into the one-pass result bit for bit
    (integer counts do; float sums only in one pass): else a cluster measures a run's window
    as one task."""

    def values_per_update(self, run: Run, grid: StateGrid) -> int:
        """How many values one update evaluates on ``grid``."""
        raise NotImplementedError

    def chunk_updates(self, run: Run, grid: StateGrid, chunk: int | None) -> int:
        """The updates of one chunk of :meth:`chunks` (``chunk`` if given)."""
        raise NotImplementedError

    def chunks(self, run: Run, grid: StateGrid, index: np.ndarray, chunk: int | None,
               threads: int | None, device: str | None) -> Iterator[Any]:
        """The evaluated values of ``index`` on ``grid``, a chunk of updates at a time."""
        raise NotImplementedError

    def finite(self, values: Any) -> np.ndarray:
        """Per update of a chunk: whether everything that decides is finite on every cell."""
        raise NotImplementedError

    def decide(self, values: Any) -> xr.DataArray:
        """The decisions of a chunk (along ``update``)."""
        raise NotImplementedError

    def compare(self, decisions: xr.DataArray
                ) -> tuple[np.ndarray, xr.DataArray, dict[str, np.ndarray]]:
        """Along ``update``: per pair and cell whether the decision changed (bool, ``update``
        first), a per-cell template (no ``update``), and per-pair values summed over the
        counted pairs (:attr:`RunVolatility.pair_means`)."""
        raise NotImplementedError

    def agreement(self, values: Any, decisions: xr.DataArray, ok: np.ndarray
                  ) -> tuple[Any, Any]:
        """The crowd's agreement summed over the chunk's finite updates ``ok``, and what it
        is divided by."""
        raise NotImplementedError

    def mean_agreement(self, total: Any, count: Any) -> Any:
        """The agreement's mean over the window's finite updates."""
        raise NotImplementedError

    def final(self, values: Any) -> dict:
        """What the last update of a chunk leaves (the window's final surfaces)."""
        raise NotImplementedError

    def update_curves(self, values: Any, ok: np.ndarray) -> dict[str, np.ndarray]:
        """Per update of a chunk, the curves this space keeps (:attr:`RunVolatility.curves`;
        none by default)."""
        return {}

    def pair_curves(self, per_pair: dict[str, np.ndarray], valid: np.ndarray
                    ) -> dict[str, np.ndarray]:
        """Per pair, the curves this space keeps from :meth:`compare`'s per-pair values
        (``valid``: the pairs counted; none by default)."""
        return {}


class RunVolatility:
    """One run's window, measured: what :func:`analyze` averages over reruns.

    The same for every decision space (the per-space parts are a :class:`Measures`:
    :class:`volatility.stats.discrete.DiscreteMeasures`, :class:`volatility.stats.box.BoxMeasures`):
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

    :func:`volatility.stats.discrete.from_records` measures the same from a run's decision
    records on its probe grid, every update of the window (:attr:`source` says which:
    ``weights`` or ``records``).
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


MEASURES: dict[str, str] = {"discrete": "volatility.stats.discrete:DiscreteMeasures",
                            "box": "volatility.stats.box:BoxMeasures"}
"""The measuring engine's per-space parts, by ``action_space.kind``: ``module:class`` of a
:class:`Measures` (each space's module builds on this engine, so it is named, not imported)."""


def measures_of(run: Run, tolerance: float | None = None) -> Measures:
    """The :class:`Measures` of ``run``'s decision space (``tolerance``: a box's move)."""
    module, name = MEASURES[run.decision_space.kind].split(":")
    return getattr(import_module(module), name)(run, tolerance)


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


class SpaceAnalysis:
    """What :func:`volatility.stats.analysis.analyze` does for one decision space; the flow is
    one for all: the runs checked and the grid chosen (the constructor), each run's window
    planned (:meth:`plan`; NeverSolvedError/EmptyWindowError leave the run out), measured here
    (:meth:`measure`) or as cluster tasks (:meth:`submit`, then :meth:`from_tasks`), and the
    measured runs assembled into ``volatility.nc`` by
    :func:`volatility.stats.assemble.assemble` from this space's variables and notes
    (:data:`volatility.stats.assemble.VARIABLES`) and :attr:`title`. One subclass per space,
    in :data:`volatility.stats.analysis.ANALYSES`."""

    kind = ""
    """The ``action_space.kind`` analysed."""
    title = ""
    """The Dataset's ``title``."""
    unit = "run"
    """What the serial progress bar counts (:meth:`work` of each plan)."""
    grid: StateGrid

    def __init__(self, runs: list[Run], grid: StateGrid | None, tolerance: float | None,
                 min_step: int, source: str):
        raise NotImplementedError

    def plan(self, run: Run, window) -> Any:
        """Which updates of ``run`` the window holds, and where they are read from."""
        raise NotImplementedError

    def work(self, plan: Any) -> int:
        """The progress bar's steps of measuring ``plan``."""
        return 1

    def measure(self, run: Run, plan: Any, chunk, threads, device, bar) -> Any:
        """One run's window measured here (``bar`` advanced by :meth:`work`)."""
        raise NotImplementedError

    def submit(self, client, tasks: list, i: int, run: Run, plan: Any, chunk, threads, device,
               task_updates: int | None) -> None:
        """The tasks measuring ``run``'s window on ``client``'s cluster, appended to ``tasks``
        as ``(future, i, kind, piece)`` (:func:`volatility.stats.cluster_analysis.gather`)."""
        raise NotImplementedError

    def from_tasks(self, run: Run, plan: Any, mine: dict) -> Any:
        """One run's window from its gathered task results ``mine``."""
        raise NotImplementedError


def check_configs(runs: list[Run], key, ignore: tuple[str, ...]) -> None:
    """One configuration per ensemble size (``key(run, config)`` of the run's config without
    ``ignore``), else the means over reruns would mix them: a one-line ValueError."""
    configs: dict[int, set] = {}
    for run in runs:
        config = {k: v for k, v in run.config.items() if k not in ignore}
        configs.setdefault(run.ensemble_size, set()).add(key(run, json.dumps(
            config, sort_keys=True, default=str)))
    mixed = [size for size, keys in configs.items() if len(keys) > 1]
    if mixed:
        raise ValueError(f"the runs with ensemble size {mixed[0]} come from more than one "
                         "configuration; analyse each configuration's folder separately")


def left_out_entry(run: Run, error: Exception) -> dict:
    """The ``left_out`` entry of a run without the window."""
    return {"run": printable(run.name), "path": printable(run.path),
            "ensemble_size": run.ensemble_size, "seed": run.seed,
            "reason": "never solved" if isinstance(error, NeverSolvedError)
            else "empty window", "message": str(error)}
