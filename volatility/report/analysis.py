"""A folder's whole analysis, checked, computed and written: what ``volatility analyze`` does.

:func:`analyze_folder` checks every input (the grid against the memory budget too,
:func:`volatility.stats.qvalues.check_grid_budget`) before anything is computed; then, holding
the output folder's writer lock (:func:`volatility.data.outputs.output_lock`), it computes the
analysis (:func:`volatility.stats.analysis.analyze`), draws every figure
(:mod:`volatility.report.figures`), writes them into a temporary folder beside the output folder
and swaps that into place as a whole (:func:`volatility.data.outputs.staged_folder`), so a
failure or a kill never leaves a half-written or mixed analysis. The folder's ``index.html``
(:func:`volatility.report.analysis_page.analysis_report`) shows every figure and the table, and
the commands that reproduce them. Bad input and faults raise
:class:`volatility.errors.UsageError` with the one line the command line prints.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import xarray as xr

from volatility.errors import UsageError
from volatility.report.figures import DPI

__all__ = ["analyze_folder", "Analysis", "Kind", "KINDS", "FILES", "TRAINING_FILES", "REPORT",
           "CONTINUOUS_FILES", "paper_runs"]

TRAINING_FILES = ("fig1a.png", "fig1b.png", "fig2.png", "forgetting.png", "forgetting.md")
"""The training figures (``volatility plot``'s files), drawn from the evaluation records."""
FILES = ("volatility.nc", *TRAINING_FILES, "fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png",
         "fig7a.png", "fig7b.png", "churn.png", "index.html")
"""What ``volatility analyze`` writes into its output folder (the page that shows them last)."""
REPORT = "index.html"
"""The page's file name."""
CONTINUOUS_FILES = ("volatility.nc", "action_change.png", "moved_fraction.png",
                    "critic_spread.png", "map_moves.png", "map_action_change.png",
                    "map_critic_spread.png", "final_action.png", "index.html")
"""What ``volatility analyze`` writes for a folder of DDPG runs (and the training figures of
``volatility plot`` where the runs have evaluations)."""


@dataclass
class Analysis:
    """What :func:`analyze_folder` wrote, for callers that print it or add to its page."""

    out: Path
    """The output folder."""
    ds: xr.Dataset
    """The analysis Dataset (what ``out/volatility.nc`` holds)."""
    runs: Any
    """The :class:`~volatility.data.runs.RunCollection` analysed."""
    training_figures: dict[str, str]
    """The training figures on the page: file -> caption."""
    command: str
    """The command line shown on the page."""
    root: Path
    """The runs folder."""
    small: int = 1
    """Figure 6's ensemble size."""
    large: int = 1
    """Figure 7's ensemble size."""
    chosen: dict[int, list[int]] = field(default_factory=dict)
    """Figure 2: ensemble size -> the seeds drawn (with ``default_rng(2019)``)."""
    notes: list[str] = field(default_factory=list)
    """Runs left out, the figures' and the training figures' notes (run.json's strings)."""
    files: list[str] = field(default_factory=lambda: list(FILES))
    """The files written into ``out`` (the training figures only where runs have evaluations)."""
    kind: str = "discrete"
    """The runs' ``action_space.kind``: ``discrete`` (Figures 6 and 7) or ``box`` (DDPG runs,
    :data:`CONTINUOUS_FILES`); :data:`KINDS` says what differs."""
    numbered: bool = True
    """Whether the figures and the page name the paper's figures: the runs are the paper's
    tasks' (:func:`paper_runs`); a user's or an SB3 run's are named by what they show."""

    def report(self, movies: dict[str, str] | None = None):
        """The page again (:func:`~volatility.report.analysis_page.analysis_report`), with
        ``movies`` (file -> caption; discrete runs)."""
        from volatility.report.analysis_page import analysis_report

        return analysis_report(self.out, self.ds, self.runs, self.command,
                               self.training_figures, self.root, movies, self.kind,
                               self.numbered)


def paper_runs(runs) -> bool:
    """Whether every run is one of the paper's tasks (:func:`volatility.plots.training.
    paper_task` of its task id and environment), so that its figures carry the paper's
    numbers."""
    from volatility.plots.training import paper_task

    return all(paper_task(run.task, run.task_spec.env_id) for run in runs)


def analyze_folder(root: str | Path, *, out: str | Path | None = None, grid: str | None = None,
                   fixed: str | None = None, window: Any = None, threads: int | None = None,
                   progress: bool = True, command: str | None = None,
                   device: str | None = None, tolerance: float | None = None,
                   workers: int | None = None, scheduler: str | None = None) -> Analysis:
    """Analyse the runs below ``root`` and write the folder ``out`` (default ROOT/analysis).

    ``grid`` and ``fixed``: the grid's specs (``NAME=LOW:HIGH:POINTS,...`` and
    ``NAME=VALUE,...``; default the task's grid: theta x theta_dot, 64 x 64, the others 0 for
    the swing-up); ``window``: ``solved`` (the default for discrete runs), ``all`` (the default
    for DDPG runs) or training steps ``A:B`` (or a window of
    :func:`volatility.data.windows.parse_window`); ``threads``: Q-evaluation worker threads;
    ``device``: the torch device Q is evaluated on (default cpu; ``cuda`` on a GPU);
    ``progress``: a progress bar; ``command``: the command line the page shows (default:
    :func:`volatility.report.provenance.analysis_command` of these options). Writes
    :data:`FILES` into ``out``, replacing the folder as a whole; prints nothing. Raises
    :class:`~volatility.errors.UsageError` (one line naming the problem and the fix) on bad
    input and when the analysis cannot be computed or written; nothing is written then.

    A folder of DDPG (box-action) runs gets the continuous-action analysis instead
    (:func:`~volatility.stats.analysis.analyze` takes the box path; ``tolerance``: a move's
    tolerance in action units, default 0.05 of the action range): :data:`CONTINUOUS_FILES`.
    A folder that mixes DDPG and discrete-action runs is refused.

    ``workers``: compute on a LocalCluster of that many single-threaded worker processes;
    ``scheduler``: on an existing dask cluster (its workers must see the runs). The runs (and
    pieces of long windows) are tasks; the result is the serial one at the same ``threads``,
    array for array (:func:`volatility.stats.analysis.analyze`, ``client``). ``root`` may be a URL
    (``s3://bucket/runs``, read through :func:`~volatility.data.runs.open_runs`); ``out`` must
    then be given, a local folder.
    """
    from agents.core.cluster import ClusterError
    from volatility.data.records import RunError
    from volatility.data.runs import open_runs
    from volatility.data.windows import parse_window, window_spec
    from volatility.report.analysis_page import PAGES, analysis_notes
    from volatility.report.figures import draw_training_figures
    from volatility.stats.analysis import analyze

    given_root, given = root, out
    if _is_url(out):
        raise UsageError(f"--out {out} is a URL: the analysis is written to a local folder; "
                         "give one (and copy it up afterwards if you like)")
    if _is_url(root):
        if out is None:
            raise UsageError(f"give --out, a local folder, for runs read from {root}")
        root = str(root)
    else:
        root = Path(root)
    out = Path(out) if out else root / "analysis"
    if threads is not None and threads < 1:
        raise UsageError(f"--threads must be at least 1, got {threads}")
    _check_cluster(workers, scheduler)
    from volatility.stats.qvalues import analysis_device

    try:
        analysis_device(device)
    except ValueError as error:
        raise UsageError(f"--device: {error}") from None
    try:
        parsed = None if window is None else parse_window(
            window if isinstance(window, str) else window_spec(window))
    except ValueError as error:
        raise UsageError(f"--window: {error}") from None
    try:
        runs = open_runs(root)
    except RunError as error:
        raise UsageError(str(error)) from None
    space = _one_space(runs, root)
    kind = KINDS[space.kind]
    tolerance = _tolerance(tolerance, space, root)
    if window is None:
        window = parsed = space.window
    if command is None:
        shown = parsed if kind.parsed_window or not isinstance(window, str) else window
        command = _command(given_root, given, grid, fixed, threads, device, tolerance,
                           shown if isinstance(shown, str) else window_spec(shown),
                           space.window, progress)
    state_grid = _grid(grid, fixed, runs)
    estimate = _check_memory(state_grid, runs, kind)
    if kind.check_windows:
        _check_windows(runs, parsed, root)
    _check_output(out, root, runs)

    from volatility.data.outputs import output_lock

    with output_lock(out):  # one writer per output folder, from the computing on
        try:
            ds = analyze(runs, state_grid, parsed, progress=progress, threads=threads,
                         device=device, tolerance=tolerance, workers=workers,
                         scheduler=scheduler)
        except (RunError, ValueError, ClusterError) as error:
            raise UsageError(str(error)) from None
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None

        try:
            training = (draw_training_figures(runs, "png") if _any_evaluations(runs)
                        else _no_training_figures(len(runs), kind.training))
        except (RunError, ValueError) as error:
            raise UsageError(f"the training figures: {error}") from None
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None
        page = PAGES[space.kind]
        numbered = paper_runs(runs)
        small, large, figure_notes = page.figure_sizes(ds, numbered)
        images = {k: v for k, v in training.captions.items() if k in training.figures}
        notes = analysis_notes(ds) + figure_notes + list(training.notes)
        # The training figures under the names the runs' task gives them (fig3 and fig4b for
        # pixel runs), where the low-dimensional ones stand in the kind's files.
        files = [f for f in kind.files if f not in TRAINING_FILES]
        files[1:1] = training.files
        written = Analysis(out, ds, runs, images, command, root, small, large,
                           dict(training.chosen), notes, files, space.kind, numbered)
        try:
            _write(out, ds, written.report(), training, page.draw(ds, small, large, numbered))
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None
    return written


def _one_space(runs, root):
    """The runs' decision space; a folder mixing kinds is a one-line UsageError."""
    kinds: dict[str, list] = {}
    for run in runs:
        kinds.setdefault(run.decision_space.kind, []).append(run)
    if len(kinds) > 1:
        (a, these), (b, those) = sorted(kinds.items(), key=lambda item: KINDS[item[0]].label)[:2]
        raise UsageError(f"{root} mixes {len(these)} {KINDS[a].label} run(s), such as "
                         f"{these[0].name}, with {len(those)} {KINDS[b].label} run(s), such as "
                         f"{those[0].name}: move the {KINDS[a].label.split(' (')[0]} runs into a "
                         "folder of their own and analyse each folder separately")
    return runs.runs[0].decision_space


def _tolerance(tolerance, space, root):
    """``--tolerance``: a finite number >= 0 for box actions; refused for the others."""
    import math

    if tolerance is None:
        return None
    if not KINDS[space.kind].tolerance:
        raise UsageError("--tolerance applies to DDPG (box-action) runs only; the runs below "
                         f"{root} have discrete actions: leave it out")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise UsageError(f"--tolerance must be a finite number >= 0 (action units), got "
                         f"{tolerance}")
    return tolerance


def _command(root, out, grid, fixed, threads, device, tolerance, window: str, default: str,
             progress: bool) -> str:
    """The ``volatility analyze`` command of these options, each only where it is not the
    default (``default``: the space's window)."""
    from volatility.report.provenance import quoted_command

    argv = ["analyze", str(root)]
    for flag, value in (("--out", out), ("--grid", grid), ("--fixed", fixed),
                        ("--threads", threads), ("--device", device),
                        ("--tolerance", tolerance)):
        if value is not None:
            argv += [flag, str(value)]
    if window != default:
        argv += ["--window", window]
    return quoted_command(argv + ([] if progress else ["--no-progress"]))


def _is_url(location) -> bool:
    """Whether ``location`` is a URL (``s3://...``) rather than a local path."""
    return location is not None and "://" in str(location)


def _check_cluster(workers: int | None, scheduler: str | None) -> None:
    """Refuse contradictory or impossible ``--workers``/``--scheduler``."""
    if workers is not None and scheduler is not None:
        raise UsageError("--workers and --scheduler contradict each other: a local cluster of "
                         "N workers, or an existing one at ADDRESS")
    if workers is not None and workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    if scheduler is not None and not str(scheduler).strip():
        raise UsageError("--scheduler needs an address, such as tcp://host:8786")


def _any_evaluations(runs) -> bool:
    return any(int(run.meta["counts"].get("evaluations", 0)) > 0 for run in runs)


def _no_training_figures(n_runs: int, which: str = "Figures 1 and 2, forgetting"):
    """Runs without evaluation records (an agent that records none, such as a user's own):
    the training figures are left out, and the page says so."""
    from volatility.report.figures import TrainingFigures

    note = (f"none of the {n_runs} runs has evaluation records, so the training figures "
            f"({which}) are left out")
    return TrainingFigures({}, {}, {}, {}, "", [note])


# --- checks, all before anything is computed or written ----------------------------------------


def _grid(grid_spec: str | None, fixed_spec: str | None, runs):
    from volatility.data.grid import StateGrid

    state_variables = runs.runs[0].state_variables
    try:
        StateGrid.parse(grid_spec, None, state_variables)
    except ValueError as error:
        raise UsageError(f"--grid: {error}") from None
    try:
        grid = StateGrid.parse(grid_spec, fixed_spec, state_variables)
    except ValueError as error:
        raise UsageError(f"--fixed: {error}") from None
    for run in runs:
        if tuple(run.state_variables) != grid.state_variables:
            raise UsageError(f"{run.name} has the state variables "
                             f"{', '.join(run.state_variables)}, {runs.runs[0].name} has "
                             f"{', '.join(grid.state_variables)}: analyse them separately")
    return grid


def _check_windows(runs, window, root: Path) -> None:
    """Refuse a window that leaves no run (``analyze`` would find that only after computing)."""
    from volatility.data.windows import (
        SOLVED_MIN_STEP,
        EmptyWindowError,
        NeverSolvedError,
        select_window,
        window_spec,
    )

    never, empty = 0, 0
    for run in runs:
        try:
            select_window(run, window)
            return
        except NeverSolvedError:
            never += 1
        except EmptyWindowError:
            empty += 1
    spec = window_spec(window)
    n = len(runs)
    most = max(run.complete_updates for run in runs)
    if most < 2:
        raise UsageError(f"the {n} run(s) below {root} hold at most {most} complete update(s), "
                         "and a decision change needs two: no --window can show one; train "
                         "them longer (or wait for their next flush)")
    if never == n:
        raise UsageError(f"none of the {n} runs below {root} ever solved, so the 'solved' "
                         "window is empty: use --window all or --window A:B (training steps)")
    last = max(int(run.steps[-1]) for run in runs)
    if window == "solved":
        why = (f"from the first solving update and training step >= {SOLVED_MIN_STEP:g} on, but "
               f"the runs end by step {last}")
    else:
        why = f"the runs' updates lie between steps 0 and {last}"
    left = f" ({never} never solved)" if never else ""
    raise UsageError(f"the window {spec!r} holds fewer than two updates in every one of the {n} "
                     f"runs{left}: {why}; choose another --window, e.g. all")


def _check_memory(grid, runs, kind: Kind) -> int:
    """Refuse a grid whose working set (:attr:`Kind.estimate`) exceeds the memory budget;
    return the estimate."""
    from volatility.stats.qvalues import format_bytes, memory_budget_bytes

    try:
        estimate, budget = kind.estimate(grid, runs), memory_budget_bytes()
    except ValueError as error:
        raise UsageError(f"--grid: {error}") from None
    if estimate > budget:
        raise UsageError(f"--grid: the {grid.shape[1]} x {grid.shape[0]} grid needs about "
                         f"{format_bytes(estimate)} for {len(runs)} runs, over the budget of "
                         f"{format_bytes(budget)}: use a smaller --grid, or raise "
                         "VOLATILITY_MEMORY_GIB")
    return estimate


def _out_of_memory(estimate: int) -> str:
    from volatility.stats.qvalues import MEMORY_ENV, format_bytes, memory_budget_bytes

    return (f"ran out of memory (the estimate was {format_bytes(estimate)}, the budget "
            f"{format_bytes(memory_budget_bytes())}): use a smaller --grid, or lower "
            f"{MEMORY_ENV} to what this machine has free")


def _check_output(out: Path, root: Path | None = None, runs=None) -> None:
    """Refuse an output folder that cannot be written, that is or lies inside a run directory,
    that holds the runs, or that cannot be replaced as a whole."""
    from volatility.data.outputs import (
        enclosing_runs,
        real_path,
        unpublishable_folder,
        unwritable_folder,
    )

    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")
    real = real_path(out)
    default = (real_path(root) / "analysis" if root is not None and not _is_url(root)
               else None)
    for folder in enclosing_runs(out):
        if folder == real:
            raise UsageError(f"--out {out} is a run directory: write the analysis outside "
                             "the run (choose another --out)")
        if real == default and folder == real_path(root):
            break  # one run directory analysed: RUN/analysis is its default output
        raise UsageError(f"--out {out} lies inside the run directory {folder}: write the "
                         "analysis outside the run (choose another --out)")
    for run in runs or ():
        if _is_url(getattr(run, "location", None)):
            continue  # a run read from a URL is not below a local folder
        if real_path(run.path).is_relative_to(real):
            raise UsageError(f"--out {out} holds the run {run.path}, which the analysis folder "
                             "would replace: choose another --out")
    problem = unpublishable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")


# --- the files ---------------------------------------------------------------------------------


def _write(out: Path, ds: xr.Dataset, report, training, figures: dict) -> None:
    """Write everything into a temporary folder beside ``out``, then swap it into place.

    ``report`` (a :class:`volatility.report.page.Report`) is written last into the temporary folder,
    which checks that every file it shows is there; the folder replaces ``out`` as a whole
    (:func:`volatility.data.outputs.staged_folder`), so ``out/index.html`` never references a file
    that is not in ``out``, and ``out`` never mixes old and new files. ``figures`` (file ->
    Figure) and ``training`` (:class:`volatility.report.figures.TrainingFigures`) are drawn
    before anything touches the disk.
    """
    from volatility.data.outputs import staged_folder
    from volatility.report.figures import save_figures

    try:
        with staged_folder(out) as staging:
            _write_netcdf(ds, staging / "volatility.nc", out)
            for name, figure in figures.items():
                figure.savefig(staging / name, dpi=DPI)
            save_figures(training, staging)
            report.write(staging, REPORT)
    except OSError as error:
        raise UsageError(f"cannot write the analysis into {out} ({error.strerror or error}); "
                         "nothing was written: free some space or choose another --out") from None


def _write_netcdf(ds: xr.Dataset, path: Path, out: Path) -> None:
    """``ds.to_netcdf(path)``, its failures as one line: the netCDF library reports a full disk
    as "NetCDF: HDF error" (a RuntimeError) or even as "Permission denied", so the free space
    is looked at and named."""
    from volatility.data.outputs import encodable_path

    try:
        with encodable_path(path) as name:  # netCDF4 takes only UTF-8 names
            ds.to_netcdf(name)
    except (RuntimeError, OSError) as error:
        reason = (error.strerror if isinstance(error, OSError) and error.strerror
                  else " ".join(str(error).split()) or type(error).__name__)
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        need = int(ds.nbytes) + (1 << 20)
        if free is not None and free < need:
            reason = (f"the disk is full: {free / 2**20:.1f} MiB free, about "
                      f"{need / 2**20:.1f} MiB needed; netCDF said: {reason}")
        elif isinstance(error, OSError):
            raise
        raise UsageError(f"cannot write the analysis into {out} (volatility.nc: {reason}); "
                         "nothing was written: free some space or choose another --out") from None


# --- what differs per decision space: data, by action_space.kind --------------------------------


def _box_estimate(grid, runs) -> int:
    """The box maps' working set: one update's actions and critic values over the grid, and a
    dozen maps per run."""
    cells = int(grid.shape[0]) * int(grid.shape[1])
    width = max(run.ensemble_size + run.decision_model.action_dim for run in runs)
    return cells * (3 * 4 * width + 8 * 12 * (len(runs) + 1)) + (64 << 20)


def _q_estimate(grid, runs) -> int:
    """Q over the grid (:func:`volatility.stats.qvalues.check_grid_budget`, which refuses a grid
    over the budget naming the largest that fits)."""
    from volatility.stats.qvalues import check_grid_budget

    return check_grid_budget(grid, max(run.ensemble_size for run in runs),
                             max(len(run.actions) for run in runs), runs=len(runs),
                             hidden=max((r.decision_model.hidden_width() for r in runs),
                                        default=0),
                             sizes=len({run.ensemble_size for run in runs}),
                             updates=max(run.complete_updates for run in runs))


@dataclass(frozen=True)
class Kind:
    """What :func:`analyze_folder` does for runs of one decision space (the page's part:
    :data:`volatility.report.analysis_page.PAGES`)."""

    label: str
    """The runs, in a message."""
    files: tuple[str, ...]
    """The files written (the training figures where the runs' task names them)."""
    training: str
    """The training figures that runs without evaluation records lack (the note's words)."""
    check_windows: bool
    """Whether a window that leaves no run is refused before computing."""
    tolerance: bool
    """Whether a decision's change has a tolerance (``--tolerance``)."""
    estimate: Callable[[Any, Any], int]
    """The memory a grid needs for the runs, in bytes (:func:`_check_memory`)."""
    parsed_window: bool
    """Whether the page's command shows the parsed window (else the one given)."""


KINDS: dict[str, Kind] = {
    "discrete": Kind("discrete-action", FILES, "Figures 1 and 2, forgetting", True, False,
                     _q_estimate, False),
    "box": Kind("DDPG (box-action)", CONTINUOUS_FILES, "Figures 4 and 5", False, True,
                _box_estimate, True),
}
"""What :func:`analyze_folder` does per decision space, by ``action_space.kind``."""
