"""The analysis of a folder of runs, of every kind: per ensemble size, means over reruns of the
decision-space volatility (Figures 6 and 7 for discrete actions).

:func:`analyze` is the one entry: it takes the runs' decision space
(:attr:`~volatility.data.runs.Run.decision_space`, one for all the runs) and goes the way
:data:`ANALYSES` names for it. Both stream each run's window of updates a chunk at a time
through the measuring engine (:func:`volatility.stats.measure.measure_piece`), so memory stays at
one chunk however long the runs.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run, RunCollection, open_runs
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    EmptyWindowError,
    NeverSolvedError,
    Window,
    window_spec,
)
from volatility.progress import progress_bar
from volatility.stats.assemble import assemble
from volatility.stats.box import BoxAnalysis
from volatility.stats.cluster_analysis import cluster, gather
from volatility.stats.discrete import (
    DiscreteAnalysis,
    WindowPlan,
    analyze_run,
    plan_window,
    records_grid_problem,
    sparse_weights_note,
)
from volatility.stats.measure import (
    RunVolatility,
    SpaceAnalysis,
    WindowPiece,
    left_out_entry,
    measure_piece,
)

__all__ = ["analyze", "analyze_continuous", "ANALYSES", "RunVolatility", "analyze_run",
           "records_grid_problem", "measure_piece", "WindowPiece", "WindowPlan", "plan_window",
           "left_out_entry", "sparse_weights_note"]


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


def _one_space(runs: list[Run]):
    """The runs' decision space: one kind for all of them (else a one-line ValueError)."""
    kinds: dict[str, Run] = {}
    for run in runs:
        kinds.setdefault(run.decision_space.kind, run)
    if len(kinds) > 1:
        (a, first), (b, other) = list(kinds.items())[:2]
        raise ValueError(f"the runs mix {a} actions ({printable(first.name)}) and {b} actions "
                         f"({printable(other.name)}): move each kind into a folder of its own "
                         "and analyse each folder separately")
    return runs[0].decision_space


def analyze(runs: RunCollection | Iterable[Run] | Run | str | Path,
            grid: StateGrid | None = None, window: Window | None = None, progress: bool = True,
            min_step: int = SOLVED_MIN_STEP, chunk: int | None = None,
            threads: int | None = None, device: str | None = None,
            source: str = "auto", *, tolerance: float | None = None, client=None,
            workers: int | None = None, scheduler: str | None = None,
            task_updates: int | None = None) -> xr.Dataset:
    """Decision-space volatility per ensemble size, averaged over reruns, for runs of any kind.

    The runs' decision space (one for all; a mix is a ValueError) chooses the path
    (:data:`ANALYSES`, one flow for all): discrete actions give Figures 6 and 7's numbers
    (:class:`~volatility.stats.discrete.DiscreteAnalysis`); box actions (DDPG, SB3's SAC/TD3)
    the continuous-action analysis (:class:`~volatility.stats.box.BoxAnalysis`: per-update
    curves on the probe states and maps over ``grid``; ``min_step``, ``source`` and
    ``task_updates`` do not apply).

    Args:
        runs: a :class:`RunCollection`, runs, or a folder of runs (a local path, or a URL
            :func:`~volatility.data.runs.open_runs` reads).
        grid: the states (default :class:`StateGrid()`; for box runs the task's grid).
        window: ``"solved"`` (Figure 6d protocol), ``"all"``, ``(step_a, step_b)`` or ``"A:B"``;
            ``None``: the space's default (:attr:`~volatility.data.spaces.DecisionSpace.window`,
            ``solved`` for discrete actions, ``all`` for box actions). Runs without the window
            (never solved, or too short) are left out and listed in the ``left_out``
            attribute.
        progress: show a progress bar over runs (over tasks on a cluster).
        min_step: the ``solved`` window starts at training step >= this too.
        chunk: updates evaluated at once (default: about 128 MiB of Q-values).
        threads: Q-evaluation worker threads (default ``torch.get_num_threads()``; 1 per task
            on a cluster).
        device: the torch device Q is evaluated on (default the CPU; ``"cuda"`` on a GPU).
        tolerance: box actions: a move's tolerance in action units (``None``: the box's
            :meth:`~volatility.data.spaces.Box.default_tolerance`); refused for discrete ones.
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
            number of chunks); default about
            :data:`volatility.stats.cluster_analysis.TASK_EVALUATIONS` Q values per task.

    Returns:
        A Dataset, dims ``ensemble_size``, ``action``, the grid's two axes, ``run`` and
        ``window_update`` (box runs: ``ensemble_size``, ``run``, ``update``, ``action_dim`` and
        the grid's two); its variables are described in ``docs/analysis.md``.
    """
    all_runs, skipped = _as_runs(runs)
    kind = _one_space(all_runs)
    window = kind.window if window is None else window
    space = ANALYSES[kind.kind](all_runs, grid, tolerance, min_step, source)
    if task_updates is not None and task_updates < 1:
        raise ValueError(f"task_updates must be >= 1, got {task_updates}")
    planned: list[tuple[Run, Any]] = []
    left_out: list[dict] = []
    for run in all_runs:
        try:
            planned.append((run, space.plan(run, window)))
        except (NeverSolvedError, EmptyWindowError) as error:
            left_out.append(left_out_entry(run, error))
    if not planned:
        reasons = " or ".join(sorted({item["reason"] for item in left_out}))
        fix = ("choose another --window, e.g. all"
               if max(run.complete_updates for run in all_runs) >= 2 else
               "they hold fewer than two complete updates, so train them longer")
        raise EmptyWindowError(f"none of the {len(all_runs)} runs has the window "
                               f"{window_spec(window)!r} ({reasons}); {fix}")
    if client is not None or workers is not None or scheduler is not None:
        threads = 1 if threads is None else threads
        tasks: list = []  # (future, run, kind, piece)
        with cluster(client, workers, scheduler) as on:
            for i, (run, plan) in enumerate(planned):
                space.submit(on, tasks, i, run, plan, chunk, threads, device, task_updates)
            results = gather(on, tasks, [run for run, _ in planned], progress)
        measured = [space.from_tasks(run, plan, results[i])
                    for i, (run, plan) in enumerate(planned)]
    else:
        bar = progress_bar(None, enabled=progress, desc="analyze", unit=space.unit,
                           total=sum(space.work(plan) for _, plan in planned))
        try:
            measured = [space.measure(run, plan, chunk, threads, device, bar)
                        for run, plan in planned]
        finally:
            bar.close()
    return assemble(space, all_runs, measured, left_out, window, skipped)


ANALYSES: dict[str, type[SpaceAnalysis]] = {"discrete": DiscreteAnalysis, "box": BoxAnalysis}
"""What :func:`analyze` does for each decision space, by the runs' ``action_space.kind``."""


def analyze_continuous(runs: RunCollection | Iterable[Run] | Run, grid: StateGrid | None = None,
                       window: Window = "all", tolerance: float | None = None,
                       progress: bool = True, chunk: int | None = None,
                       device: str | None = None, **options) -> xr.Dataset:
    """:func:`analyze` of box-action runs, under its former name and argument order (kept for
    notebooks): ``analyze(runs, grid, window, progress, chunk=chunk, device=device,
    tolerance=tolerance, **options)``."""
    return analyze(runs, grid, window, progress, chunk=chunk, device=device,
                   tolerance=tolerance, **options)
