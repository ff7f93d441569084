"""The per-space parts of the measuring engine (:func:`volatility.stats.measure.measure_piece`):
:class:`Measures`, what a decision is from the values evaluated on a grid, when it changed, what
the crowd's agreement is and what the last update leaves; :class:`DiscreteMeasures` for discrete
actions, :class:`DiscreteRecordMeasures` from their decision records (the box's are
:class:`volatility.stats.continuous.BoxMeasures` and ``BoxRecordMeasures``)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.runs import Run
from volatility.stats.metrics import ensemble_decision, majority_size, recorded_decisions
from volatility.stats.qvalues import chunk_updates, iter_q_values

__all__ = ["Measures", "DiscreteMeasures", "DiscreteRecordMeasures"]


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


class DiscreteMeasures(Measures):
    """Discrete actions: Q per member and action; the decision is the members' vote
    (:func:`~volatility.stats.metrics.ensemble_decision`), a change a different action, the
    agreement the majority size; the last update leaves ``q_final`` (mean over members)."""

    values_name = ("Q is", "majority size", "final Q surface")

    def __init__(self, run: Run | None = None, tolerance: float | None = None):
        if tolerance is not None:
            raise ValueError("a tolerance applies to box (continuous) actions only; these runs "
                             "have discrete actions: leave it out")

    def values_per_update(self, run, grid):
        return run.ensemble_size * max(1, len(run.actions)) * int(np.prod(grid.shape))

    def chunk_updates(self, run, grid, chunk):
        return chunk_updates(4 * self.values_per_update(run, grid), chunk, run)

    def chunks(self, run, grid, index, chunk, threads, device):
        return iter_q_values(run, grid, index, chunk, threads, device)

    def finite(self, values):
        ordered = values.transpose("update", ...).values
        return np.isfinite(ordered.reshape(ordered.shape[0], -1)).all(axis=1)

    def decide(self, values):
        return ensemble_decision(values)

    def compare(self, decisions):
        ordered = decisions.transpose("update", ...)
        values = ordered.values
        return values[1:] != values[:-1], ordered.isel(update=0, drop=True), {}

    def agreement(self, values, decisions, ok):
        size = majority_size(values, decisions)
        size = size.sum("update") if ok.all() else size.isel(update=ok).sum("update")
        return size, int(ok.sum())

    def mean_agreement(self, total, count):
        return total / count if count else total * np.nan

    def final(self, values):
        return {"q_final": values.isel(update=-1).mean("member")}


class DiscreteRecordMeasures(DiscreteMeasures):
    """:class:`DiscreteMeasures` over a run's decision records on their grid ``grid`` (the probe
    states are its cells): the decision is the recorded vote and the agreement the members'
    recorded greedy actions that match it
    (:func:`~volatility.stats.metrics.recorded_decisions`, about 32 MiB at a time); records are
    finite, and they leave no final Q (:meth:`RunVolatility.from_records` evaluates it)."""

    def __init__(self, grid: StateGrid):
        self.grid = grid
        self.coords = {name: (name, values, {"units": grid.units(name), "long_name": name})
                       for name, values in grid.coords.items()}

    def chunks(self, run, grid, index, chunk, threads, device):
        shape, dims = self.grid.shape, self.grid.dims
        for updates, _, greedy, decision in recorded_decisions(run, index):
            c = len(updates)
            yield xr.Dataset({"greedy": (("update", "member", *dims),
                                         greedy.reshape(c, greedy.shape[1], *shape)),
                              "decision": (("update", *dims), decision.reshape(c, *shape))},
                             coords={"update": updates, **self.coords})

    def finite(self, values):
        return np.ones(values.sizes["update"], dtype=bool)

    def decide(self, values):
        return values["decision"]

    def agreement(self, values, decisions, ok):
        greedy, decision = values["greedy"].values, values["decision"].values
        return (greedy == decision[:, None]).sum(axis=(0, 1)), len(ok)

    def mean_agreement(self, total, count):
        return xr.DataArray(total / count, dims=self.grid.dims, coords=self.coords,
                            name="majority_size")

    def final(self, values):
        return {}
