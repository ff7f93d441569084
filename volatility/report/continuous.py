"""The figures, table and page of a continuous-action (DDPG) analysis: what ``volatility
analyze`` writes for a folder of DDPG runs (the Dataset of
:func:`volatility.stats.continuous_analysis.analyze_continuous`).

:func:`continuous_figures` draws the curves per ensemble size against updates and the maps
(matplotlib Figures, no pyplot); :func:`continuous_summary_rows` / :func:`format_continuous_summary`
are the table per ensemble size; :func:`continuous_report` builds ``index.html``.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import xarray as xr

__all__ = ["CONTINUOUS_FIGURES", "CONTINUOUS_CAPTIONS", "CONTINUOUS_HEADER",
           "continuous_figures", "continuous_summary_rows", "format_continuous_summary",
           "continuous_notes", "continuous_report", "PLOT_POINTS"]

CONTINUOUS_FIGURES = ("action_change.png", "moved_fraction.png", "critic_spread.png",
                      "map_moves.png", "map_action_change.png", "map_critic_spread.png",
                      "final_action.png")
"""The figures of a DDPG analysis, in page order."""
PLOT_POINTS = 400
"""The curves are drawn as means over at most this many equal bins of updates (a 1e6-update
run drawn point by point is a solid band)."""
CONTINUOUS_CAPTIONS = {
    "action_change.png": "Action change per update: the mean over the probe states of "
                         "||a_k - a_(k-1)|| (Euclidean over the action components), mean over "
                         "the reruns of each ensemble size (binned over updates; log scale).",
    "moved_fraction.png": "Moved fraction per update: the fraction of probe states whose "
                          "action moved by more than the tolerance since the previous update "
                          "(the continuous analogue of policy churn), mean over the reruns.",
    "critic_spread.png": "Critic disagreement per update: the mean over the probe states of "
                         "the standard deviation (left) and the max - min (right) over the "
                         "critics of Q_i(s, pi(s)), mean over the reruns (undefined for "
                         "N_e = 1).",
    "map_moves.png": "Moves per grid cell: how many checkpoint-to-checkpoint moves of the "
                     "action were larger than the tolerance, mean over the reruns (the "
                     "analogue of Figures 6d/7b), one colour scale.",
    "map_action_change.png": "Mean action change between consecutive checkpoints per grid "
                             "cell, mean over the reruns, one colour scale.",
    "map_critic_spread.png": "Critic disagreement per grid cell: the std over critics of "
                             "Q_i(s, pi(s)), mean over the checkpoints and the reruns (the "
                             "analogue of Figure 7a).",
    "final_action.png": "The actor's action at the last checkpoint, per component (columns) "
                        "and ensemble size (rows), mean over the reruns, on the action bounds.",
}
CONTINUOUS_HEADER = ("ensemble size", "runs", "analysed", "updates", "mean moved fraction",
                     "mean action change", "mean critic std", "mean critic range",
                     "mean moves per cell")


# --- the table ------------------------------------------------------------------------------------


def _number(x: float) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.4g}"


def continuous_summary_rows(ds: xr.Dataset) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """The table's header and rows (text), one row per ensemble size: runs found and analysed,
    the mean updates analysed per run, and the means over updates (then reruns) of the moved
    fraction, action change and critic std and range, and the maps' mean moves per cell."""
    rows = []
    sizes = ds["run_ensemble_size"].values
    for size in ds["ensemble_size"].values:
        row = ds.sel(ensemble_size=size)
        mine = sizes == size
        counted = (ds["run_step"].values[mine] >= 0).sum(axis=1)
        updates = float(counted.mean()) if counted.size else math.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            moves = float(np.nanmean(row["map_moves"].values))
        rows.append((str(int(size)), str(int(row["runs_total"])), str(int(row["runs_analyzed"])),
                     _number(updates), *(_number(float(row[f"mean_{n}"])) for n in
                                         ("moved_fraction", "action_change", "critic_std",
                                          "critic_range")),
                     _number(moves)))
    return CONTINUOUS_HEADER, rows


def format_continuous_summary(ds: xr.Dataset) -> str:
    """The table ``volatility analyze`` prints for DDPG runs (``-``: undefined, such as the
    critic spread of N_e = 1)."""
    from volatility.report.page import format_table

    return format_table(*continuous_summary_rows(ds))


def continuous_notes(ds: xr.Dataset) -> list[str]:
    """The runs left out and why, then the Dataset's notes."""
    notes = [f"{item['run']} left out: {item['message']}"
             for item in json.loads(ds.attrs.get("left_out", "[]"))]
    return notes + json.loads(ds.attrs.get("notes", "[]"))


# --- the figures ----------------------------------------------------------------------------------


def _binned(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``y [runs, n]`` (over runs, NaN-aware) in at most :data:`PLOT_POINTS` bins of
    ``x``: the bin centres and means."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(y, axis=0)
        if x.size <= PLOT_POINTS:
            return x.astype(np.float64), mean
        edges = np.linspace(0, x.size, PLOT_POINTS + 1).astype(int)
        centres = np.array([x[a:b].mean() for a, b in zip(edges[:-1], edges[1:])])
        means = np.array([np.nanmean(mean[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    return centres, means


def _curve(ds: xr.Dataset, name: str, ax, ylabel: str, log: bool, sizes=None) -> None:
    x = ds["update"].values
    run_sizes = ds["run_ensemble_size"].values
    drawn = False
    for size in sizes if sizes is not None else ds["ensemble_size"].values:
        values = ds[f"run_{name}"].values[run_sizes == size].astype(np.float64)
        if values.size == 0 or not np.isfinite(values).any():
            continue
        cx, cy = _binned(x, values)
        runs = values.shape[0]
        ax.plot(cx, cy, lw=1.2, label=f"N_e = {int(size)} ({runs} run{'s' * (runs != 1)})")
        drawn = True
    if log and drawn:
        ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel("optimiser update")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "undefined: every ensemble size here has one critic"
                if name.startswith("critic") else "no values", ha="center", va="center",
                transform=ax.transAxes)


def _maps(ds: xr.Dataset, name: str, label: str, cmap: str, figure, sizes) -> None:
    from matplotlib.colors import Normalize

    vertical, horizontal = ds[name].dims[-2:]
    values = np.stack([ds[name].sel(ensemble_size=s).values for s in sizes])
    finite = values[np.isfinite(values)]
    norm = Normalize(float(finite.min()) if finite.size else 0.0,
                     float(finite.max()) if finite.size and finite.max() > finite.min()
                     else (float(finite.min()) + 1 if finite.size else 1.0))
    axes = figure.subplots(1, len(sizes), squeeze=False)[0]
    mesh = None
    for ax, size, panel in zip(axes, sizes, values):
        mesh = ax.pcolormesh(ds[horizontal].values, ds[vertical].values, panel,
                             shading="nearest", cmap=cmap, norm=norm)
        ax.set_title(f"N_e = {int(size)}", fontsize="medium")
        ax.set_xlabel(_axis_label(ds, horizontal))
        if not np.isfinite(panel).any():
            ax.text(0.5, 0.5, "undefined\n(one critic)", ha="center", va="center",
                    transform=ax.transAxes)
    axes[0].set_ylabel(_axis_label(ds, vertical))
    figure.colorbar(mesh, ax=list(axes), label=label)


def _axis_label(ds: xr.Dataset, name: str) -> str:
    units = ds[name].attrs.get("units", "")
    return f"{name} ({units})" if units else name


def continuous_figures(ds: xr.Dataset) -> dict:
    """Every figure of :data:`CONTINUOUS_FIGURES` (file name -> matplotlib Figure) from the
    analysis Dataset."""
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    sizes = [int(s) for s in ds["ensemble_size"].values
             if int(ds["runs_analyzed"].sel(ensemble_size=s)) > 0]
    tolerance = float(ds.attrs["tolerance"])
    out = {}
    figure = Figure(figsize=(7.5, 4.4), layout="constrained")
    ax = figure.add_subplot()
    _curve(ds, "action_change", ax, "mean ||a_k - a_(k-1)|| over probe states", True, sizes)
    ax.set_title("Action change per update (mean over reruns)", fontsize="medium")
    out["action_change.png"] = figure
    figure = Figure(figsize=(7.5, 4.4), layout="constrained")
    ax = figure.add_subplot()
    _curve(ds, "moved_fraction", ax, f"fraction of probe states moved > {tolerance:g}", False,
           sizes)
    ax.set_title(f"Moved fraction per update (tolerance {tolerance:g}; mean over reruns)",
                 fontsize="medium")
    out["moved_fraction.png"] = figure
    figure = Figure(figsize=(11, 4.4), layout="constrained")
    left, right = figure.subplots(1, 2)
    crowds = [s for s in sizes if s > 1]
    _curve(ds, "critic_std", left, "std over critics of Q_i(s, pi(s))", True, crowds)
    _curve(ds, "critic_range", right, "max - min over critics of Q_i(s, pi(s))", True, crowds)
    figure.suptitle("Critic disagreement per update (mean over probe states, then reruns)",
                    fontsize="medium")
    out["critic_spread.png"] = figure
    for file, name, label, cmap in (
            ("map_moves.png", "map_moves", f"checkpoint moves > {tolerance:g}", "viridis"),
            ("map_action_change.png", "map_mean_action_change",
             "mean ||a_k - a_(k-1)|| between checkpoints", "magma"),
            ("map_critic_spread.png", "map_mean_critic_std",
             "std over critics of Q_i(s, pi(s))", "cividis")):
        figure = Figure(figsize=(3.2 * len(sizes) + 1.4, 3.6), layout="constrained")
        _maps(ds, name, label, cmap, figure, sizes)
        out[file] = figure
    n_action = ds.sizes["action_dim"]
    figure = Figure(figsize=(2.9 * n_action + 1.2, 2.6 * len(sizes) + 0.4),
                    layout="constrained")
    axes = figure.subplots(len(sizes), n_action, squeeze=False)
    low, high = ds.attrs["action_low"], ds.attrs["action_high"]
    low = np.atleast_1d(low).astype(float)
    high = np.atleast_1d(high).astype(float)
    vertical, horizontal = ds["final_action"].dims[-2:]
    for row, size in zip(axes, sizes):
        for k, ax in enumerate(row):
            mesh = ax.pcolormesh(ds[horizontal].values, ds[vertical].values,
                                 ds["final_action"].sel(ensemble_size=size).isel(
                                     action_dim=k).values, shading="nearest", cmap="coolwarm",
                                 norm=Normalize(low[k], high[k]))
            ax.set_title(f"N_e = {size}: {ds['action_dim'].values[k]}", fontsize="medium")
            ax.set_xlabel(_axis_label(ds, horizontal))
            ax.set_ylabel(_axis_label(ds, vertical))
            figure.colorbar(mesh, ax=ax)
    out["final_action.png"] = figure
    return out


# --- the page -------------------------------------------------------------------------------------


def continuous_report(out: Path, ds: xr.Dataset, runs, command: str,
                      extra_figures: dict[str, str] | None = None,
                      root: Path | str | None = None, movies: dict[str, str] | None = None):
    """The ``index.html`` of a DDPG analysis (a :class:`volatility.report.page.Report`; nothing
    is written here): the curves, the maps, the table, the notes and the commands.
    ``extra_figures`` (file -> caption) go into a "Training" section first; ``movies``: none
    are shown on this page yet (the arguments of
    :func:`~volatility.report.analysis_page.analysis_report`)."""
    from volatility.report.analysis_page import page_end, page_root, page_start

    root, groups = page_root(runs, root)
    report = page_start(
        f"Continuous-action volatility: {root}",
        f"{len(runs)} DDPG runs below {root} ({groups}).\n\nPer-update curves on each "
        f"run's probe states (its decision records), window {ds.attrs['window']}; maps "
        f"over the grid {ds.attrs['grid']} (the other state variables fixed: "
        f"{ds.attrs.get('fixed') or 'none'}) from every kept checkpoint. A move is an "
        f"action change larger than {float(ds.attrs['tolerance']):g} (action units). "
        f"Every figure is a mean over the analysed reruns of one ensemble size. Written "
        f"by volatility analyze into {out}.", extra_figures)
    report.section("How the actions move", text="Per optimiser update, on the probe states.")
    for name in CONTINUOUS_FIGURES[:3]:
        report.figure(name, caption=CONTINUOUS_CAPTIONS[name])
    report.section("Maps", text="Over the grid, from the checkpoints.")
    for name in CONTINUOUS_FIGURES[3:]:
        report.figure(name, caption=CONTINUOUS_CAPTIONS[name])
    header, rows = continuous_summary_rows(ds)
    report.section("Summary", text="One row per ensemble size, as volatility analyze printed "
                   "it: means over each run's updates, then over the reruns; '-' where "
                   "undefined (the critic spread of a single critic).")
    report.table(header, rows)
    return page_end(report, continuous_notes(ds), "This analysis:", command,
                    "The runs, one command per configuration:", runs)
