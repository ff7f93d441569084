"""``volatility analyze RUNS``: Figures 6 and 7 and the volatility table from a folder of runs.

A thin layer over :func:`volatility.analyze` and :mod:`volatility.plots.maps`. Every input is checked
(the grid against the memory budget too, :func:`volatility.stats.qvalues.check_grid_budget`) before
anything is computed; then, holding the output folder's writer lock
(:func:`volatility.data.outputs.output_lock`), the whole analysis is computed, written into a
temporary folder beside the output folder and swapped into place as a whole
(:func:`volatility.data.outputs.staged_folder`), so a failure or a kill never leaves a half-written or
mixed analysis. The folder's ``index.html`` (:func:`analysis_report`, built with
:mod:`volatility.report.page`) shows every figure and the table, and the commands that reproduce them
(every value quoted for the shell; one holding a control character is withheld).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from volatility.cli.flags import TRAIN_FLAGS
from volatility.errors import UsageError

__all__ = ["run_analyze", "analyze_folder", "Analysis", "FILES", "format_summary",
           "analysis_report", "command_line", "train_commands"]

TRAINING_FILES = ("fig1a.png", "fig1b.png", "fig2.png", "forgetting.png", "forgetting.md")
"""The training figures (``volatility plot``'s files), drawn from the evaluation records."""
FILES = ("volatility.nc", *TRAINING_FILES, "fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png",
         "fig7a.png", "fig7b.png", "churn.png", "index.html")
"""What ``volatility analyze`` writes into its output folder (the page that shows them last)."""
REPORT = "index.html"
DPI = 120


@dataclass
class Analysis:
    """What :func:`analyze_folder` wrote, for callers that add to its page (the demo)."""

    out: Path
    ds: xr.Dataset
    runs: Any
    """The :class:`~volatility.data.runs.RunCollection` analysed."""
    training_figures: dict[str, str]
    command: str
    root: Path

    def report(self, movies: dict[str, str] | None = None):
        """The page again (:func:`analysis_report`), with ``movies`` (file -> caption)."""
        return analysis_report(self.out, self.ds, self.runs, self.command,
                               self.training_figures, root=self.root, movies=movies)


def run_analyze(args: argparse.Namespace) -> int:
    """Run ``volatility analyze`` (``args`` from :func:`volatility.cli.main.build_parser`)."""
    analyze_folder(args)
    return 0


def analyze_folder(args: argparse.Namespace) -> Analysis:
    """``volatility analyze``'s work: check, compute, write ``out`` and print the summary."""
    from volatility.data.records import RunError
    from volatility.data.runs import open_runs
    from volatility.stats.analysis import analyze
    from volatility.stats.metrics import parse_window

    root = Path(args.runs)
    out = Path(args.out) if args.out else root / "analysis"
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    try:
        window = parse_window(args.window)
    except ValueError as error:
        fix = "; give the smaller step first" if "needs" in str(error) else ""
        raise UsageError(f"--window: {error}{fix}") from None
    try:
        runs = open_runs(root)
    except RunError as error:
        raise UsageError(str(error)) from None
    grid = _grid(args.grid, args.fixed, runs)
    estimate = _check_memory(grid, runs)
    _check_windows(runs, window, root)
    _check_output(out, root, runs)

    from volatility.data.outputs import output_lock

    with output_lock(out):  # one writer per output folder, from the computing on
        try:
            ds = analyze(runs, grid, window, progress=not args.no_progress,
                         threads=args.threads)
        except (RunError, ValueError) as error:
            raise UsageError(str(error)) from None
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None

        from volatility.cli.plot import draw_training_figures

        try:
            training = draw_training_figures(runs, "png")
        except (RunError, ValueError) as error:
            raise UsageError(f"the training figures: {error}") from None
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None
        small, large, figure_notes = _figure_sizes(ds)
        images = {k: v for k, v in training.captions.items() if k in training.figures}
        written = Analysis(out, ds, runs, images, command_line(args), root)
        try:
            _write(out, ds, small, large, written.report(), training)
        except MemoryError:
            raise UsageError(_out_of_memory(estimate)) from None
    print(f"wrote {out}: {', '.join(FILES)}")
    print(f"grid {ds.attrs['grid']} (fixed {ds.attrs['fixed'] or 'none'}), window "
          f"{ds.attrs['window']}; Figure 6 from N_e = {small}, Figure 7 from N_e = {large}")
    print(format_summary(ds))
    for size, seeds in training.chosen.items():
        print(f"Figure 2: N_e = {size} seeds {', '.join(map(str, seeds))} (drawn with "
              "default_rng(2019))")
    notes = _notes(ds) + figure_notes + list(training.notes)
    if notes:
        from volatility.report.page import shell_comment

        print("notes:")
        for note in notes:  # run.json's strings, with control characters shown escaped
            print(f"  - {shell_comment(note)[2:]}")
    return written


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
    from volatility.stats.metrics import (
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


def _check_memory(grid, runs) -> int:
    """Refuse a grid whose working set exceeds the memory budget; return the estimate."""
    from volatility.stats.qvalues import check_grid_budget

    members = max(run.ensemble_size for run in runs)
    actions = max(len(run.actions) for run in runs)
    hidden = _hidden(runs)
    try:
        return check_grid_budget(grid, members, actions, runs=len(runs), hidden=hidden,
                                 sizes=len({run.ensemble_size for run in runs}),
                                 updates=max(run.complete_updates for run in runs))
    except ValueError as error:
        raise UsageError(f"--grid: {error}") from None


def _hidden(runs) -> int:
    """The widest hidden layer of the runs that take the general (matmul) Q path, else 0."""
    from volatility.stats.qvalues import _uses_fast_path

    widths = [max(run.network_spec.hidden, default=1) for run in runs
              if not _uses_fast_path(run.network_spec)]
    return max(widths, default=0)


def _out_of_memory(estimate: int) -> str:
    from volatility.stats.qvalues import MEMORY_ENV, format_bytes, memory_budget_bytes

    return (f"ran out of memory (the estimate was {format_bytes(estimate)}, the budget "
            f"{format_bytes(memory_budget_bytes())}): use a smaller --grid, or lower "
            f"{MEMORY_ENV} to what this machine has free")


def _check_output(out: Path, root: Path | None = None, runs=None) -> None:
    """Refuse an output folder that cannot be written, that is or lies inside a run directory,
    that holds the runs, or that cannot be replaced as a whole."""
    from volatility.data.outputs import (
        _real,
        enclosing_runs,
        unpublishable_folder,
        unwritable_folder,
    )

    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")
    real = _real(out)
    default = _real(root) / "analysis" if root is not None else None
    for folder in enclosing_runs(out):
        if folder == real:
            raise UsageError(f"--out {out} is a run directory: write the analysis outside "
                             "the run (choose another --out)")
        if real == default and folder == _real(root):
            break  # one run directory analysed: RUN/analysis is its default output
        raise UsageError(f"--out {out} lies inside the run directory {folder}: write the "
                         "analysis outside the run (choose another --out)")
    for run in runs or ():
        if _real(run.path).is_relative_to(real):
            raise UsageError(f"--out {out} holds the run {run.path}, which the analysis folder "
                             "would replace: choose another --out")
    problem = unpublishable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")


# --- figures and files --------------------------------------------------------------------------


def _figure_sizes(ds: xr.Dataset) -> tuple[int, int, list[str]]:
    """Figure 6's ensemble size (1, else the smallest analysed) and Figure 7's (the largest)."""
    from volatility.plots.maps import default_ensemble_size

    small = default_ensemble_size(ds)
    large = default_ensemble_size(ds, largest=True)
    notes = []
    if small != 1:
        sizes = [int(s) for s in ds["ensemble_size"].values]
        why = ("there are no N_e = 1 runs" if 1 not in sizes
               else "every N_e = 1 run was left out")
        notes.append(f"Figure 6 (fig6a-d) shows N_e = {small}, the smallest ensemble size "
                     f"analysed: {why}")
    if large == small:
        notes.append(f"only N_e = {small} was analysed, so Figures 6 and 7 show the same runs")
    return small, large, notes


def _figures(ds: xr.Dataset, small: int, large: int) -> dict:
    """The figures by file name (matplotlib Figures, no pyplot: safe on any backend)."""
    from matplotlib.figure import Figure

    from volatility.plots import maps as plots

    def new(size: tuple[float, float] = (6.4, 4.8)) -> tuple[Figure, object]:
        figure = Figure(figsize=size, layout="constrained")
        return figure, figure.add_subplot()

    out = {}
    figure, ax = new()
    plots.plot_q_surface(ds, small, ax=ax)
    out["fig6a.png"] = figure
    actions = ds.sizes["action"]
    figure = Figure(figsize=(4.2 * actions + 1.2, 4.4), layout="constrained")
    axes = figure.subplots(1, actions, sharex=True, sharey=True, squeeze=False)[0]
    plots.plot_q_per_action(ds, small, axes=axes)
    out["fig6b.png"] = figure
    figure, ax = new()
    plots.plot_q_difference(ds, small, ax=ax)
    out["fig6c.png"] = figure
    vmax = plots.decision_changes_limit(ds, small, large)
    figure, ax = new()
    plots.plot_decision_changes(ds, small, ax=ax, vmax=vmax, figure="6d")
    out["fig6d.png"] = figure
    figure, ax = new()
    plots.plot_majority_size(ds, large, ax=ax)
    out["fig7a.png"] = figure
    figure, ax = new()
    plots.plot_decision_changes(ds, large, ax=ax, vmax=vmax, figure="7b")
    out["fig7b.png"] = figure
    figure, ax = new((7.0, 4.2))
    updates = ds.sizes["window_update"]
    plots.plot_churn(ds, ax=ax, log="auto", smooth=max(1, updates // 100))
    out["churn.png"] = figure
    return out


def _write(out: Path, ds: xr.Dataset, small: int, large: int, report=None,
           training=None) -> None:
    """Write everything into a temporary folder beside ``out``, then swap it into place.

    ``report`` (a :class:`volatility.report.page.Report`) is written last into the temporary folder,
    which checks that every file it shows is there; the folder replaces ``out`` as a whole
    (:func:`volatility.data.outputs.staged_folder`), so ``out/index.html`` never references a file
    that is not in ``out``, and ``out`` never mixes old and new files.
    """
    from volatility.data.outputs import staged_folder

    figures = _figures(ds, small, large)  # drawn before anything touches the disk
    try:
        with staged_folder(out) as staging:
            _write_netcdf(ds, staging / "volatility.nc", out)
            for name, figure in figures.items():
                figure.savefig(staging / name, dpi=DPI)
            if training is not None:  # volatility.cli.plot.TrainingFigures
                for name, figure in training.figures.items():
                    figure.savefig(staging / name, dpi=DPI)
                for name, text in training.texts.items():
                    (staging / name).write_text(text)
            if report is not None:
                report.write(staging, REPORT)
    except OSError as error:
        raise UsageError(f"cannot write the analysis into {out} ({error.strerror or error}); "
                         "nothing was written: free some space or choose another --out") from None


def _write_netcdf(ds: xr.Dataset, path: Path, out: Path) -> None:
    """``ds.to_netcdf(path)``, its failures as one line: the netCDF library reports a full disk
    as "NetCDF: HDF error" (a RuntimeError) or even as "Permission denied", so the free space
    is looked at and named."""
    try:
        ds.to_netcdf(path)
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


# --- the printed summary ------------------------------------------------------------------------


def _per_size(ds: xr.Dataset, size: int) -> dict:
    row = ds.sel(ensemble_size=size)
    analysed = int(row["runs_analyzed"])
    mine = ds["run_ensemble_size"].values == size
    values = {"size": size, "runs": int(row["runs_total"]), "solved": int(row["runs_solved"]),
              "analysed": analysed, "mean": math.nan, "max": math.nan, "churn": math.nan}
    if analysed:
        values["mean"] = float(np.nanmean(row["change_fraction"].values))
        values["max"] = float(np.nanmax(ds["run_change_fraction"].values[mine]))
        values["churn"] = float(row["churn_mean"])
    return values


SUMMARY_HEADER = ("ensemble size", "runs", "solved", "analysed", "mean change fraction",
                  "max change fraction", "mean churn")


def _summary_rows(ds: xr.Dataset) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """The summary's header and rows as text (the printed table and the page's table)."""

    def number(x: float) -> str:
        return "-" if math.isnan(x) else f"{x:.4f}"

    rows = []
    for size in ds["ensemble_size"].values:
        v = _per_size(ds, int(size))
        rows.append((str(v["size"]), str(v["runs"]), str(v["solved"]), str(v["analysed"]),
                     number(v["mean"]), number(v["max"]), number(v["churn"])))
    return SUMMARY_HEADER, rows


def format_summary(ds: xr.Dataset) -> str:
    """The table ``volatility analyze`` prints: one row per ensemble size.

    *mean change fraction*: over the cells of the rerun-mean map (Figures 6d/7b over the
    window's update pairs); *max change fraction*: the highest cell of any single run (the
    paper's "just over 47%"); *mean churn*: ``churn_mean``.
    """
    header, rows = _summary_rows(ds)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def _notes(ds: xr.Dataset) -> list[str]:
    notes = []
    for item in json.loads(ds.attrs.get("left_out", "[]")):
        if item["reason"] == "never solved":
            notes.append(f"{item['run']} (N_e = {item['ensemble_size']}, seed {item['seed']}) "
                         "left out: it never solved, so it has no 'solved' window")
        else:
            notes.append(f"{item['run']} left out: {item['message']}")
    notes += json.loads(ds.attrs.get("notes", "[]"))
    return notes


# --- the page (index.html) ----------------------------------------------------------------------

def command_line(args: argparse.Namespace) -> str:
    """This analysis as one shell command: ``args.argv`` (stored by :func:`volatility.cli.main.main`)
    when there, else rebuilt from the parsed options (a call from Python). Every word is quoted
    for the shell; if one holds a control character (a newline...), a comment line saying the
    command was withheld comes back instead."""
    from volatility.report.page import shell_comment, shell_join

    argv = getattr(args, "argv", None)
    if argv is None:
        argv = ["analyze", str(args.runs)]
        for flag, value in (("--out", args.out), ("--grid", args.grid),
                            ("--fixed", args.fixed), ("--threads", args.threads)):
            if value is not None:
                argv += [flag, str(value)]
        if args.window != "solved":
            argv += ["--window", str(args.window)]
        if args.no_progress:
            argv.append("--no-progress")
    try:
        return "volatility " + shell_join(str(a) for a in argv)
    except ValueError as error:
        return shell_comment(f"this analysis's command line is withheld: an argument ({error}) "
                             "would not paste as one line")


def _seed_ranges(seeds) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``0-2,5,7-8`` (what ``--seeds`` reads)."""
    values = sorted(set(int(s) for s in seeds))
    parts: list[str] = []
    start = previous = values[0]
    for seed in [*values[1:], None]:
        if seed is not None and seed == previous + 1:
            previous = seed
            continue
        parts.append(str(start) if start == previous else f"{start}-{previous}")
        if seed is not None:
            start = previous = seed
    return ",".join(parts)


def train_commands(runs) -> list[str]:
    """The ``volatility train`` command of each configuration (and folder) of ``runs``, or a
    comment line where ``volatility train`` cannot write such runs.

    A flag is given for every setting that differs from ``CrowdQConfig()`` and that
    ``volatility train`` has a flag for; settings that differ and have none follow the command in
    a comment (train those with :func:`agents.core.driver.train_swingup`).

    The lines are safe to paste into a shell: every value from run.json or a path is quoted
    (:func:`volatility.report.page.shell_join`); a command with a value holding a control character
    is withheld (a comment says so), and comments show such characters escaped.
    """
    from agents.algorithms.crowdq import CrowdQConfig
    from agents.core.driver import flat_settings
    from volatility.report.page import shell_comment, shell_join

    defaults = CrowdQConfig().to_dict()
    lines: list[str] = []
    for label, members in runs.groups.items():
        by_parent: dict[Path, list] = {}
        for run in members:
            by_parent.setdefault(run.path.parent, []).append(run)
        for parent, group in by_parent.items():
            first = group[0]
            seeds = _seed_ranges(r.seed for r in group)
            where = f"{label} (seeds {seeds}, in {parent})"
            if first.algorithm != "crowdq" or first.task != "swingup":
                lines.append(shell_comment(f"{where}: written by another tool (algorithm "
                                           f"{first.algorithm}, task {first.task}), not by "
                                           "volatility train"))
                continue
            config = first.config
            argv = ["volatility", "train", "swingup", "--ensemble-size",
                    str(first.ensemble_size), "--seeds", seeds, "--steps",
                    str(config.get("total_steps", defaults["total_steps"]))]
            settings, default = flat_settings(config), flat_settings(defaults)
            unflagged = []
            for key, value in settings.items():
                if key in ("seed", "ensemble_size", "total_steps") or key in TRAIN_FLAGS:
                    continue
                if key not in default or value != default[key]:
                    unflagged.append(f"{key}={value!r}")
            for key, flag in TRAIN_FLAGS.items():
                if key in settings and settings[key] != default[key]:
                    argv += _option(flag, settings[key])
            argv += _option("--out", parent)
            try:
                lines.append(shell_join(argv))
            except ValueError as error:
                lines.append(shell_comment(f"{where}: the volatility train command is withheld: "
                                           f"a value from run.json or a path ({error}) would "
                                           "not paste as one line"))
                continue
            if unflagged:
                lines.append(shell_comment(f"  {label} also sets {', '.join(unflagged)}: "
                                           "volatility train has no flag for these (use "
                                           "agents.core.driver.train_swingup)"))
    return lines


def _option(flag: str, value: object) -> list[str]:
    """``[flag, value]``, or ``[flag=value]`` for a value that starts with '-' (which argparse
    would otherwise read as an option)."""
    text = str(value)
    return [f"{flag}={text}"] if text.startswith("-") else [flag, text]


_CAPTIONS = {
    "fig6a.png": "Figure 6a. max_a Q at the window's last update: the member mean, then the "
                 "mean over the reruns.",
    "fig6b.png": "Figure 6b. Q per action at the window's last update, one colour scale, with "
                 "contour lines.",
    "fig6c.png": "Figure 6c. Q(a=-1) - Q(a=+1) (first minus last action), colours centred at 0.",
    "fig6d.png": "Figure 6d. Decision changes: how often argmax_a Q changed in each cell over the "
                 "window's update pairs, mean over the reruns; on Figure 7b's colour scale.",
    "fig7a.png": "Figure 7a. Majority size: members voting for the ensemble's action, mean over "
                 "the window's updates and the reruns (colour scale 0..N_e).",
    "fig7b.png": "Figure 7b. Decision changes of the ensemble's vote, on Figure 6d's colour "
                 "scale.",
    "churn.png": "Policy churn per window update (the fraction of grid cells whose decision "
                 "changed), every ensemble size: the mean over runs with a 25-75th percentile "
                 "band.",
}


_ALT = {"fig6a.png": "max over actions of Q", "fig6b.png": "Q per action",
        "fig6c.png": "Q difference", "fig6d.png": "decision changes",
        "fig7a.png": "majority size", "fig7b.png": "decision changes"}


def _alt(name: str, size: int) -> str:
    return f"Figure {name[3:5]}, N_e = {size}: {_ALT[name]}"


def analysis_report(out: Path, ds: xr.Dataset, runs, command: str,
                    extra_figures: dict[str, str] | None = None, *,
                    root: Path | str | None = None, movies: dict[str, str] | None = None):
    """The page ``volatility analyze`` writes as ``out/index.html``
    (a :class:`volatility.report.page.Report`; nothing is written here).

    ``ds`` is the analysis, ``runs`` the :class:`~volatility.data.runs.RunCollection` it was made
    from, ``command`` the command line shown under "Commands" (:func:`command_line`), ``root``
    the runs folder (default: the folder holding every run). ``extra_figures`` (file ->
    caption, files relative to ``out``) go into a "Training" section before Figure 6;
    ``movies`` (file -> caption; MP4 or GIF) into a "Figures 8 and 9" section after Figure 7.
    Add more blocks to the returned report before writing it; every file it shows must be in
    the folder it is written into.
    """
    from volatility.report.page import Report

    if root is None:
        root = os.path.commonpath([str(r.path.parent) for r in runs])
    small, large, figure_notes = _figure_sizes(ds)

    def analysed(size: int) -> int:
        return int(ds["runs_analyzed"].sel(ensemble_size=size))

    groups = "; ".join(f"{label}: {len(members)} run{'s' * (len(members) != 1)}, seeds "
                       f"{_seed_ranges(r.seed for r in members)}"
                       for label, members in runs.groups.items())
    fixed = ds.attrs.get("fixed") or "none"
    report = Report(
        title=f"Decision-space volatility: {root}",
        intro=f"{len(runs)} runs below {root} ({groups}).\n\nGrid {ds.attrs['grid']} (the "
              f"other state variables fixed: {fixed}); window {ds.attrs['window']}. Figure 6 "
              f"shows N_e = {small}, Figure 7 N_e = {large}; every figure is a mean over the "
              f"analysed reruns of one ensemble size. Written by volatility analyze "
              f"into {out}.")
    report.link("volatility.nc", description="holds every number here (the analysis Dataset; "
                "xarray.open_dataset reads it).")
    if extra_figures:
        report.section("Training", text="Figures of the training runs.")
        for name, caption in extra_figures.items():
            report.figure(name, caption=caption)
    report.section(f"Figure 6: N_e = {small}",
                   text=f"Q and the decisions of N_e = {small} ({analysed(small)} runs "
                        "analysed).")
    for name in ("fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png"):
        report.figure(name, caption=_CAPTIONS[name], alt=_alt(name, small))
    report.section(f"Figure 7: N_e = {large}",
                   text=f"The majority vote of N_e = {large} ({analysed(large)} runs "
                        "analysed).")
    for name in ("fig7a.png", "fig7b.png"):
        report.figure(name, caption=_CAPTIONS[name], alt=_alt(name, large))
    if movies:
        report.section("Figures 8 and 9: the agent's path through its decision space",
                       text="Each frame: the slice of state space through the agent's current "
                       "state, coloured by the fraction of the window's updates at which the "
                       "ensemble's decision there changed; the red dot is the agent.")
        for name, caption in movies.items():
            report.video(name, caption=caption)
    report.section("Churn")
    report.figure("churn.png", caption=_CAPTIONS["churn.png"],
                  alt="policy churn per window update, every ensemble size")
    header, rows = _summary_rows(ds)
    report.section("Summary", text="One row per ensemble size, as volatility analyze printed "
                   "it. Mean change fraction: the mean over the cells of the rerun-mean map "
                   "(Figures 6d and 7b over the window's update pairs); max change fraction: the "
                   "highest cell of any single run; mean churn: the mean over the window's "
                   "updates and the reruns (the same number as the mean change fraction, counted "
                   "per update pair).")
    report.table(header, rows)
    report.section("Notes")
    notes = _notes(ds) + figure_notes
    if notes:
        report.bullets(notes)
    else:
        report.text("None: every run was complete and analysed.")
    try:
        where = f"paths as given, from {os.getcwd()}"
    except OSError:  # the working folder was removed
        where = "paths as given"
    report.section("Commands", text=f"This analysis ({where}):")
    report.commands([command])
    report.text("The runs, one command per configuration (the seeds of a command train side by "
                "side, each with its own random streams):")
    report.commands(train_commands(runs))
    report.text("What trained them (run.json versions and group):")
    report.bullets(_provenance(runs))
    return report


def _provenance(runs) -> list[str]:
    """Per configuration: the package version, git commit and torch threads of its runs."""
    lines = []
    for label, members in runs.groups.items():
        seen: dict[str, int] = {}
        for run in members:
            versions = run.meta.get("versions") or {}
            threads = (run.meta.get("group") or {}).get("threads")
            text = (f"crowd-volatility {versions.get('crowd_volatility', '?')}, commit "
                    f"{str(versions.get('git_commit') or '?')[:12]}, "
                    f"{threads if threads is not None else '?'} torch thread(s)")
            seen[text] = seen.get(text, 0) + 1
        parts = [text if len(seen) == 1 else f"{text} ({n} runs)" for text, n in seen.items()]
        lines.append(f"{label}: {'; '.join(parts)}")
    return lines
