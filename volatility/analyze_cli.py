"""``volatility analyze RUNS``: Figures 6 and 7 and the volatility table from a folder of runs.

A thin layer over :func:`volatility.analyze` and :mod:`volatility.plots`. Every input is checked
and the whole analysis computed before anything is written; the files are then written into a
temporary folder beside the output folder and moved into place, so a failure never leaves a
half-written analysis.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from volatility.errors import UsageError

__all__ = ["run_analyze", "FILES", "format_summary"]

FILES = ("volatility.nc", "fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png", "fig7a.png",
         "fig7b.png", "churn.png")
"""What ``volatility analyze`` writes into its output folder."""
DPI = 120


def run_analyze(args: argparse.Namespace) -> int:
    """Run ``volatility analyze`` (``args`` from :func:`volatility.cli.build_parser`)."""
    from volatility.analysis import analyze
    from volatility.metrics import parse_window
    from volatility.records import RunError
    from volatility.run import open_runs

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
    _check_windows(runs, window, root)
    _check_output(out)

    try:
        ds = analyze(runs, grid, window, progress=not args.no_progress, threads=args.threads)
    except (RunError, ValueError) as error:
        raise UsageError(str(error)) from None

    small, large, figure_notes = _figure_sizes(ds)
    _write(out, ds, small, large)
    print(f"wrote {out}: {', '.join(FILES)}")
    print(f"grid {ds.attrs['grid']} (fixed {ds.attrs['fixed'] or 'none'}), window "
          f"{ds.attrs['window']}; Figure 6 from N_e = {small}, Figure 7 from N_e = {large}")
    print(format_summary(ds))
    notes = _notes(ds) + figure_notes
    if notes:
        print("notes:")
        for note in notes:
            print(f"  - {note}")
    return 0


# --- checks, all before anything is computed or written ----------------------------------------


def _grid(grid_spec: str | None, fixed_spec: str | None, runs):
    from volatility.grid import StateGrid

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
    from volatility.metrics import (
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


def _check_output(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder: give a folder path")
    existing = out if out.exists() else next(p for p in out.absolute().parents if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"cannot write into {existing}: choose another --out")


# --- figures and files --------------------------------------------------------------------------


def _figure_sizes(ds: xr.Dataset) -> tuple[int, int, list[str]]:
    """Figure 6's ensemble size (1, else the smallest analysed) and Figure 7's (the largest)."""
    from volatility.plots import default_ensemble_size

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

    from volatility import plots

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


def _write(out: Path, ds: xr.Dataset, small: int, large: int) -> None:
    """Write everything into a temporary folder beside ``out``, then move it into place."""
    figures = _figures(ds, small, large)  # drawn before anything touches the disk
    parent = out.absolute().parent
    staging = None
    try:
        parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=parent))
        os.chmod(staging, 0o777 & ~_umask())  # mkdtemp's 0o700 would outlive the rename
        ds.to_netcdf(staging / "volatility.nc")
        for name, figure in figures.items():
            figure.savefig(staging / name, dpi=DPI)
        if out.exists():
            for name in FILES:  # an earlier analysis (or other files) stay; ours are replaced
                os.replace(staging / name, out / name)
            staging.rmdir()
        else:
            os.rename(staging, out)
        staging = None
    except OSError as error:
        raise UsageError(f"cannot write the analysis into {out} ({error.strerror or error}); "
                         "nothing was written: free some space or choose another --out") from None
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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


def format_summary(ds: xr.Dataset) -> str:
    """The table ``volatility analyze`` prints: one row per ensemble size.

    *mean change fraction*: over the cells of the rerun-mean map (Figures 6d/7b over the
    window's update pairs); *max change fraction*: the highest cell of any single run (the
    paper's "just over 47%"); *mean churn*: ``churn_mean``.
    """
    header = ("ensemble size", "runs", "solved", "analysed", "mean change fraction",
              "max change fraction", "mean churn")
    rows = []
    for size in ds["ensemble_size"].values:
        v = _per_size(ds, int(size))

        def number(x: float) -> str:
            return "-" if math.isnan(x) else f"{x:.4f}"

        rows.append((str(v["size"]), str(v["runs"]), str(v["solved"]), str(v["analysed"]),
                     number(v["mean"]), number(v["max"]), number(v["churn"])))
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
