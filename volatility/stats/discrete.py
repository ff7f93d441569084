"""The discrete decision space (:class:`volatility.data.spaces.Discrete`) in the analysis: the
measuring engine's parts (:class:`DiscreteMeasures` from Q over a grid,
:class:`DiscreteRecordMeasures` from the decision records;
:class:`volatility.stats.measure.Measures` says what each part is), where a run's window is
measured from (:func:`plan_window`: its records or its weights), one run's window measured
(:func:`analyze_run`) and the analysis of a folder (:class:`DiscreteAnalysis`). The box's are
in :mod:`volatility.stats.box`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run, open_run
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    Window,
    select_window,
    with_weights,
)
from volatility.stats.cluster_analysis import (
    grid_parts,
    location_of,
    on_worker,
    submit_window,
    window_from_pieces,
    worker_grid,
)
from volatility.stats.measure import Measures, RunVolatility, SpaceAnalysis, check_configs
from volatility.stats.metrics import (
    SOURCES,
    ensemble_decision,
    majority_size,
    recorded_decisions,
)
from volatility.stats.qvalues import chunk_updates, grid_coords, iter_q_values

__all__ = ["DiscreteMeasures", "DiscreteRecordMeasures", "from_records", "final_source",
           "records_grid_problem",
           "WindowPlan", "plan_window", "analyze_run", "measure_plan", "sparse_weights_note",
           "check_comparable", "DiscreteAnalysis"]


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
    finite, and they leave no final Q (:func:`from_records` evaluates it)."""

    def __init__(self, grid: StateGrid):
        self.grid = grid
        self.coords = grid_coords(grid)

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


def from_records(run: Run, index: np.ndarray, grid: StateGrid,
                 chunk: int | None = None, threads: int | None = None,
                 device: str | None = None) -> RunVolatility:
    """The window ``index`` measured from the run's decision records on ``grid`` (its
    records' grid: :func:`records_grid_problem` is ``None``): decision changes, change
    fraction, majority size and churn over every update of the window, the decision
    being the recorded vote (:func:`volatility.stats.metrics.recorded_decisions`);
    ``q_final`` from the last update of the window whose weights are kept (a note says
    which)."""
    self = RunVolatility(run, index, grid, measures=DiscreteRecordMeasures(grid))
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
                  f"{last}'s (step {int(run.steps[last])}), {where}, {final_source(run)}"]
    if not np.isfinite(self.q_final.values).all():
        self.notes.append(f"{printable(run.name)}: Q is not finite (NaN or inf) on the grid "
                          f"at update {last}, the final Q surface")
    return self


def final_source(run: Run) -> str:
    """Where the final Q surface of a run measured from its records comes from: the Q table
    its own module recorded (the ``recorded`` decision model, no weights evaluated), or the
    evaluation of its weights."""
    if run.decision_model.kind == "recorded":
        return ("the Q-values the agent's own module recorded at its grid's states (its "
                "'recorded' decision model's table, kept with its checkpoints)")
    return "evaluated from its weights"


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
    the window, :func:`from_records`), else from the weights; ``weights`` or
    ``records`` choose (``records`` raises ValueError where they cannot serve). On the weights
    path, a run that keeps its weights only every ``checkpoint_every`` > 1 updates is measured
    on the grid at the window's updates that have weights; its decision records, where it keeps
    them, give the change fraction on its probe states over every update of the window (a
    note)."""
    grid = grid or StateGrid(state_variables=run.state_variables)
    return measure_plan(run, grid, plan_window(run, grid, window, min_step, source), chunk,
                        threads, device)


def measure_plan(run: Run, grid: StateGrid, plan: WindowPlan, chunk: int | None = None,
                 threads: int | None = None, device: str | None = None) -> RunVolatility:
    """:func:`analyze_run` of a window planned (:func:`plan_window`)."""
    if plan.records:
        return from_records(run, plan.index, grid, chunk, threads, device)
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


def check_comparable(runs: list[Run]) -> None:
    """One configuration per ensemble size, one action set: else the means would mix things."""
    check_configs(runs, lambda run, config: (run.algorithm, run.task, config),
                  ("seed", "ensemble_size"))
    if len({run.actions for run in runs}) > 1:
        raise ValueError("the runs have different action sets; analyse them separately")


def _records_task(location: str, index: np.ndarray, parts: tuple[dict, dict], chunk, threads,
                  device) -> dict:
    """A cluster task: :func:`from_records`, without its run (the client's is put back)."""
    with on_worker(threads):
        run = open_run(location)
        measured = from_records(run, index, worker_grid(run, parts), chunk, threads, device)
    return {k: v for k, v in vars(measured).items() if k != "run"}


def _note_task(location: str, index: np.ndarray, kept: np.ndarray) -> str:
    """A cluster task: the note of a run that keeps weights every k > 1 updates."""
    with on_worker():
        return sparse_weights_note(open_run(location), index, kept)


class DiscreteAnalysis(SpaceAnalysis):
    """The analysis of discrete-action runs: Figures 6 and 7's numbers (the
    :class:`~volatility.stats.measure.SpaceAnalysis` of :class:`~volatility.data.spaces.Discrete`);
    a run's window from its records or weights (:func:`plan_window`, ``min_step``,
    ``source``)."""

    kind = "discrete"
    title = "decision-space volatility (Elliott & Anderson, Figures 6 and 7)"

    def __init__(self, runs, grid, tolerance, min_step, source):
        if tolerance is not None:
            raise ValueError("a tolerance applies to box (continuous) actions only; these runs "
                             "have discrete actions: leave it out")
        self.grid = grid or StateGrid(state_variables=runs[0].state_variables)
        for run in runs:
            self.grid.check(run.state_variables)
        check_comparable(runs)
        self.min_step, self.source = min_step, source

    def plan(self, run, window):
        return plan_window(run, self.grid, window, self.min_step, self.source)

    def measure(self, run, plan, chunk, threads, device, bar):
        measured = measure_plan(run, self.grid, plan, chunk, threads, device)
        bar.update(1)
        return measured

    def submit(self, client, tasks, i, run, plan, chunk, threads, device, task_updates):
        where = location_of(run)
        priority = run.ensemble_size * len(plan.kept)  # the largest first: a short tail
        if plan.records:
            tasks.append((client.submit(_records_task, where, plan.index, grid_parts(self.grid),
                                        chunk, threads, device, pure=False, priority=priority),
                          i, "records", 0))
            return
        submit_window(client, tasks, i, run, plan.kept, self.grid, chunk, threads, device,
                      task_updates)
        if plan.sparse:
            tasks.append((client.submit(_note_task, where, plan.index, plan.kept, pure=False,
                                        priority=priority), i, "note", 0))

    def from_tasks(self, run, plan, mine):
        if plan.records:  # a worker's attributes and the client's run
            measured = RunVolatility.__new__(RunVolatility)
            vars(measured).update(mine["records"][0])
            measured.run = run
            return measured
        one = window_from_pieces(run, plan.kept, mine)
        if plan.sparse:
            one.notes.append(mine["note"][0])
        return one
