"""The page of an analysis (``index.html``) and the summary table it shows and
``volatility analyze`` prints: one row per ensemble size.

:func:`analysis_report` builds the page (a :class:`volatility.report.page.Report`; nothing is
written here) from the analysis Dataset, the runs and the command line; :func:`format_summary`
is the printed table.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import xarray as xr

__all__ = ["analysis_report", "page_root", "page_start", "page_end", "format_summary",
           "summary_rows", "analysis_notes",
           "SUMMARY_HEADER", "CAPTIONS"]


# --- the summary table --------------------------------------------------------------------------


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


def summary_rows(ds: xr.Dataset) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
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
    from volatility.report.page import format_table

    return format_table(*summary_rows(ds))


def analysis_notes(ds: xr.Dataset) -> list[str]:
    """The notes of an analysis: the runs left out and why, then the Dataset's own notes."""
    notes = []
    for item in json.loads(ds.attrs.get("left_out", "[]")):
        if item["reason"] == "never solved":
            notes.append(f"{item['run']} (N_e = {item['ensemble_size']}, seed {item['seed']}) "
                         "left out: it never solved, so it has no 'solved' window")
        else:
            notes.append(f"{item['run']} left out: {item['message']}")
    notes += json.loads(ds.attrs.get("notes", "[]"))
    return notes


# --- the page ----------------------------------------------------------------------------------

CAPTIONS = {  # the analysis figures' captions on the page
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
                    extra_figures: dict[str, str] | None = None,
                    root: Path | str | None = None, movies: dict[str, str] | None = None):
    """The page ``volatility analyze`` writes as ``out/index.html``
    (a :class:`volatility.report.page.Report`; nothing is written here).

    ``ds`` is the analysis, ``runs`` the :class:`~volatility.data.runs.RunCollection` it was made
    from, ``command`` the command line shown under "Commands"
    (:func:`volatility.report.provenance.analysis_command`), ``root`` the runs folder (default:
    the folder holding every run). ``extra_figures`` (file ->
    caption, files relative to ``out``) go into a "Training" section before Figure 6;
    ``movies`` (file -> caption; MP4 or GIF) into a "Figures 8 and 9" section after Figure 7.
    Add more blocks to the returned report before writing it; every file it shows must be in
    the folder it is written into.
    """
    from volatility.report.figures import figure_sizes

    root, groups = page_root(runs, root)
    small, large, figure_notes = figure_sizes(ds)

    def analysed(size: int) -> int:
        return int(ds["runs_analyzed"].sel(ensemble_size=size))

    fixed = ds.attrs.get("fixed") or "none"
    report = page_start(
        f"Decision-space volatility: {root}",
        f"{len(runs)} runs below {root} ({groups}).\n\nGrid {ds.attrs['grid']} (the "
        f"other state variables fixed: {fixed}); window {ds.attrs['window']}. Figure 6 "
        f"shows N_e = {small}, Figure 7 N_e = {large}; every figure is a mean over the "
        f"analysed reruns of one ensemble size. Written by volatility analyze "
        f"into {out}.", extra_figures)
    report.section(f"Figure 6: N_e = {small}",
                   text=f"Q and the decisions of N_e = {small} ({analysed(small)} runs "
                        "analysed).")
    for name in ("fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png"):
        report.figure(name, caption=CAPTIONS[name], alt=_alt(name, small))
    report.section(f"Figure 7: N_e = {large}",
                   text=f"The majority vote of N_e = {large} ({analysed(large)} runs "
                        "analysed).")
    for name in ("fig7a.png", "fig7b.png"):
        report.figure(name, caption=CAPTIONS[name], alt=_alt(name, large))
    if movies:
        report.section("Figures 8 and 9: the agent's path through its decision space",
                       text="Each frame: the slice of state space through the agent's current "
                       "state, coloured by the fraction of the window's updates at which the "
                       "ensemble's decision there changed; the red dot is the agent.")
        for name, caption in movies.items():
            report.video(name, caption=caption)
    report.section("Churn")
    report.figure("churn.png", caption=CAPTIONS["churn.png"],
                  alt="policy churn per window update, every ensemble size")
    header, rows = summary_rows(ds)
    report.section("Summary", text="One row per ensemble size, as volatility analyze printed "
                   "it. Mean change fraction: the mean over the cells of the rerun-mean map "
                   "(Figures 6d and 7b over the window's update pairs); max change fraction: the "
                   "highest cell of any single run; mean churn: the mean over the window's "
                   "updates and the reruns (the same number as the mean change fraction, counted "
                   "per update pair).")
    report.table(header, rows)
    try:
        where = f"paths as given, from {os.getcwd()}"
    except OSError:  # the working folder was removed
        where = "paths as given"
    return page_end(report, analysis_notes(ds) + figure_notes, f"This analysis ({where}):",
                    command, "The runs, one command per configuration (the seeds of a command "
                    "train side by side, each with its own random streams):", runs)


def page_root(runs, root: Path | str | None) -> tuple[Path | str, str]:
    """The runs folder of a page (default: the folder holding every run) and its groups in
    words (label: runs, seeds)."""
    from volatility.report.provenance import seed_ranges

    if root is None:
        root = os.path.commonpath([str(r.path.parent) for r in runs])
    return root, "; ".join(f"{label}: {len(members)} run{'s' * (len(members) != 1)}, seeds "
                           f"{seed_ranges(r.seed for r in members)}"
                           for label, members in runs.groups.items())


def page_start(title: str, intro: str, extra_figures: dict[str, str] | None):
    """An analysis page's beginning: the title, the intro, the link to ``volatility.nc`` and
    the "Training" section of ``extra_figures`` (file -> caption)."""
    from volatility.report.page import Report

    report = Report(title=title, intro=intro)
    report.link("volatility.nc", description="holds every number here (the analysis Dataset; "
                "xarray.open_dataset reads it).")
    if extra_figures:
        report.section("Training", text="Figures of the training runs.")
        for name, caption in extra_figures.items():
            report.figure(name, caption=caption)
    return report


def page_end(report, notes: list[str], this: str, command: str, trained: str, runs):
    """An analysis page's end: the notes, then the commands (``this``: the words before the
    analysis's ``command``; ``trained``: before the runs' training commands) and what trained
    the runs."""
    from volatility.report.provenance import train_commands, training_provenance

    report.section("Notes")
    if notes:
        report.bullets(notes)
    else:
        report.text("None: every run was complete and analysed.")
    report.section("Commands", text=this)
    report.commands([command])
    report.text(trained)
    report.commands(train_commands(runs))
    report.text("What trained them (run.json versions and group):")
    report.bullets(training_provenance(runs))
    return report
