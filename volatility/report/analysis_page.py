"""The page of an analysis (``index.html``) and the summary table it shows and
``volatility analyze`` prints: one row per ensemble size, for every decision space.

What differs between the spaces is data, :data:`PAGES` (by ``action_space.kind``): the title and
intro, the sections and the figures they show (drawn by :mod:`volatility.report.figures`), the
table's columns. The paper's figure numbers name the figures of its tasks' runs only
(``numbered``; :func:`volatility.plots.training.paper_task`): a user's or an SB3 run's page
names them by what they show (:func:`figure_caption`). :func:`analysis_report` builds the page
(a :class:`volatility.report.page.Report`; nothing is written here) from the analysis Dataset,
the runs and the command line; :func:`format_summary` is the printed table.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = ["analysis_report", "format_summary", "summary_rows", "summary_line", "analysis_notes",
           "Page", "PAGES", "SUMMARY_HEADER", "CAPTIONS", "figure_caption", "UNNUMBERED"]


# --- the summary table --------------------------------------------------------------------------


def _count(name: str) -> Callable:
    return lambda ds, row, mine: int(row[name])


def _if_analysed(value: Callable) -> Callable:
    """``value``, or NaN (``-``) where no run of the size was analysed."""
    return lambda ds, row, mine: value(ds, row, mine) if int(row["runs_analyzed"]) else math.nan


def _updates(ds, row, mine) -> float:
    counted = (ds["run_step"].values[mine] >= 0).sum(axis=1)
    return float(counted.mean()) if counted.size else math.nan


def _box_mean(name: str) -> Callable:
    return lambda ds, row, mine: float(row[f"mean_{name}"])


def _final_saturated(ds, row, mine) -> float:
    """The highest over the action components of the rerun-mean saturated fraction at the runs'
    last update (NaN: undefined, or an analysis from before the measure)."""
    if "final_saturated_fraction" not in row:
        return math.nan
    values = row["final_saturated_fraction"].values
    return float(np.nanmax(values)) if np.isfinite(values).any() else math.nan


_SIZE = ("ensemble size", lambda ds, row, mine: int(row["ensemble_size"]))
DISCRETE_COLUMNS = (
    _SIZE, ("runs", _count("runs_total")), ("solved", _count("runs_solved")),
    ("analysed", _count("runs_analyzed")),
    ("mean change fraction", _if_analysed(
        lambda ds, row, mine: float(np.nanmean(row["change_fraction"].values)))),
    ("max change fraction", _if_analysed(
        lambda ds, row, mine: float(np.nanmax(ds["run_change_fraction"].values[mine])))),
    ("mean churn", _if_analysed(lambda ds, row, mine: float(row["churn_mean"]))))
"""The discrete table's columns: header, value of one ensemble size (``ds``, its row, the mask
of its runs)."""
BOX_COLUMNS = (
    _SIZE, ("runs", _count("runs_total")), ("analysed", _count("runs_analyzed")),
    ("updates", _updates),
    *((f"mean {name.replace('_', ' ')}", _box_mean(name))
      for name in ("moved_fraction", "action_change", "critic_std", "critic_range")),
    ("mean moves per cell", lambda ds, row, mine: float(np.nanmean(row["map_moves"].values))),
    ("final saturated fraction", _final_saturated))
"""The box table's columns."""
SUMMARY_HEADER = tuple(header for header, _ in DISCRETE_COLUMNS)


def summary_rows(ds: xr.Dataset, space: str = "discrete"
                 ) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """The summary's header and rows as text (the printed table and the page's table) of an
    analysis of runs of the decision space ``space`` (:data:`PAGES`): counts, and numbers with
    ``-`` where undefined (no run analysed, the critic spread of a single critic)."""
    page = PAGES[space]

    def text(x: int | float) -> str:
        return str(x) if isinstance(x, int) else "-" if math.isnan(x) else f"{x:{page.digits}}"

    rows = []
    sizes = ds["run_ensemble_size"].values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # means of all-NaN maps
        for size in ds["ensemble_size"].values:
            row, mine = ds.sel(ensemble_size=size), sizes == size
            rows.append(tuple(text(value(ds, row, mine)) for _, value in page.columns))
    return tuple(header for header, _ in page.columns), rows


def format_summary(ds: xr.Dataset, space: str = "discrete") -> str:
    """The table ``volatility analyze`` prints: one row per ensemble size.

    Discrete runs: *mean change fraction*: over the cells of the rerun-mean map (Figures 6d/7b
    over the window's update pairs); *max change fraction*: the highest cell of any single run
    (the paper's "just over 47%"); *mean churn*: ``churn_mean``. Box runs: the means over
    updates (then reruns) of the moved fraction, action change and critic std and range, and
    the maps' mean moves per cell, and the final saturated fraction (the highest over the
    action components of the fraction of probe actions within 1% of a bound at each run's last
    update, mean over reruns).
    """
    from volatility.report.page import format_table

    return format_table(*summary_rows(ds, space))


def summary_line(ds: xr.Dataset, space: str, small: int = 1, large: int = 1,
                 numbered: bool = True) -> str:
    """The line ``volatility analyze`` prints above the table: the grid, window and sizes."""
    return PAGES[space].printed.format(**_fields(ds, small, large, numbered))


def analysis_notes(ds: xr.Dataset) -> list[str]:
    """The notes of an analysis: the runs left out and why, then the Dataset's own notes."""
    notes = []
    for item in json.loads(ds.attrs.get("left_out", "[]")):
        if item.get("reason") == "never solved":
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
    "saturation.png": "Saturated fraction per update, one panel per action component: the "
                      "fraction of probe actions within 1% of the component's width of a "
                      "bound (non-finite actions not counted), mean over the reruns. At 1 the "
                      "actor acts at the bounds everywhere (a tanh actor's gradient vanishes "
                      "there).",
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
"""Every analysis figure's caption, by file (the paper's tasks' runs: :func:`figure_caption`)."""
UNNUMBERED = (("Q(a=-1) - Q(a=+1)", "{q_difference}"),
              ("; on Figure 7b's colour scale", "; on the colour scale of the majority vote's "
                                                "decision changes"),
              (", on Figure 6d's colour scale", ", on the colour scale of the first decision-"
                                                "change map"),
              ("the analogue of Figures 6d/7b", "the analogue of a discrete run's decision "
                                                "changes"),
              ("the analogue of Figure 7a", "the analogue of a discrete crowd's majority size"))
"""What the captions of a run that is not one of the paper's tasks say instead of the paper's
figures (and the swing-up's actions): (paper's words, the run's)."""
ALT = {"fig6a.png": "Figure 6a, N_e = {small}: max over actions of Q",
       "fig6b.png": "Figure 6b, N_e = {small}: Q per action",
       "fig6c.png": "Figure 6c, N_e = {small}: Q difference",
       "fig6d.png": "Figure 6d, N_e = {small}: decision changes",
       "fig7a.png": "Figure 7a, N_e = {large}: majority size",
       "fig7b.png": "Figure 7b, N_e = {large}: decision changes",
       "churn.png": "policy churn per window update, every ensemble size"}
"""The figures' alternative texts (the others' is their caption)."""
MOVIES = None
"""A section's files that are the page's movies (shown where any are given)."""


def figure_caption(name: str, ds: xr.Dataset, numbered: bool = True) -> str:
    """The caption of the analysis figure ``name``: :data:`CAPTIONS`' (Figure 6c's actions
    named by the analysis's own), or without the paper's numbers (:data:`UNNUMBERED`)."""
    text = CAPTIONS[name]
    actions = "Q(a=-1) - Q(a=+1)"
    if "action" in ds.coords and actions in text:
        from volatility.plots.maps import q_difference_name

        text = text.replace(actions, "{q_difference}")
        actions = q_difference_name(ds)
    if numbered:
        return text.replace("{q_difference}", actions)
    head, dot, rest = text.partition(". ")
    if dot and head.startswith("Figure "):
        text = rest
    for paper, mine in UNNUMBERED:
        text = text.replace(paper, mine)
    return text.replace("{q_difference}", actions)


def _alt(name: str, fields: dict, numbered: bool) -> str | None:
    alt = ALT.get(name)
    if alt is not None and not numbered and alt.startswith("Figure "):
        alt = alt.split(", ", 1)[1]
    return None if alt is None else alt.format(**fields)


@dataclass(frozen=True)
class Page:
    """What the page and the printed table of one decision space show. Texts are templates of
    :func:`_fields` (``{root}``, ``{grid}``, ``{small}``, ``{tolerance}``...)."""

    title: str
    intro: str
    sections: tuple[tuple[str, str, Any], ...]
    """(title, text, figure files or :data:`MOVIES`), between "Training" and "Summary"."""
    columns: tuple[tuple[str, Callable], ...]
    """The summary table's columns (:func:`summary_rows`)."""
    digits: str
    """The table's number format."""
    table_text: str
    """The words above the page's table."""
    this: str
    """The words before the analysis's command."""
    trained: str
    """The words before the runs' training commands."""
    printed: str
    """The line ``volatility analyze`` prints above the table (:func:`summary_line`)."""
    seeds: bool
    """Whether ``volatility analyze`` prints Figure 2's seeds."""
    figures: str
    """``module:function`` drawing the figures: ``(ds, small, large)`` -> file -> Figure."""
    sizes: str | None = None
    """``module:function`` choosing the ensemble sizes of the figures and their notes
    (``(ds)`` -> small, large, notes); ``None``: every size in each figure."""

    def draw(self, ds: xr.Dataset, small: int = 1, large: int = 1,
             numbered: bool = True) -> dict:
        """The analysis figures: file name -> matplotlib Figure (``numbered``: the paper's
        figure numbers in their titles)."""
        return _function(self.figures)(ds, small, large, numbered)

    def figure_sizes(self, ds: xr.Dataset, numbered: bool = True
                     ) -> tuple[int, int, list[str]]:
        """The ensemble sizes of the figures (Figures 6 and 7) and the notes that say why."""
        return (1, 1, []) if self.sizes is None else _function(self.sizes)(ds, numbered)


def _function(name: str) -> Callable:
    """The function ``module:function``, imported on the first call (``--help`` stays light)."""
    module, function = name.split(":")
    return getattr(import_module(module), function)


PAGES = {
    "discrete": Page(
        "Decision-space volatility: {root}",
        "{n} runs below {root} ({groups}).\n\nGrid {grid} (the other state variables fixed: "
        "{fixed}); window {window}. {sizes}; every figure is a mean over the analysed reruns of "
        "one ensemble size. Written by volatility analyze into {out}.",
        (("{fig6}", "Q and the decisions of N_e = {small} ({small_analysed} "
          "runs analysed).", ("fig6a.png", "fig6b.png", "fig6c.png", "fig6d.png")),
         ("{fig7}", "The majority vote of N_e = {large} ({large_analysed} "
          "runs analysed).", ("fig7a.png", "fig7b.png")),
         ("{fig89}", "Each frame: the "
          "slice of state space through the agent's current state, coloured by the fraction "
          "of the window's updates at which the ensemble's decision there changed; the red "
          "dot is the agent.", MOVIES),
         ("Churn", "", ("churn.png",))),
        DISCRETE_COLUMNS, ".4f",
        "One row per ensemble size, as volatility analyze printed it. Mean change fraction: "
        "the mean over the cells of the rerun-mean map ({maps} over the window's "
        "update pairs); max change fraction: the highest cell of any single run; mean churn: "
        "the mean over the window's updates and the reruns (the same number as the mean "
        "change fraction, counted per update pair).",
        "This analysis ({where}):",
        "The runs, one command per configuration (the seeds of a command train side by side, "
        "each with its own random streams):",
        "grid {grid} (fixed {fixed}), window {window}; {printed_sizes}", True,
        "volatility.report.figures:analysis_figures", "volatility.report.figures:figure_sizes"),
    "box": Page(
        "Continuous-action volatility: {root}",
        "{n} {box_runs} below {root} ({groups}).\n\nPer-update curves on each run's probe "
        "states (its decision records), window {window}; maps over the grid {grid} (the other "
        "state variables fixed: {fixed}) from every kept checkpoint. A move is an action "
        "change larger than {tolerance:g} (action units). Every figure is a mean over the "
        "analysed reruns of one ensemble size. Written by volatility analyze into {out}.",
        (("How the actions move", "Per optimiser update, on the probe states.",
          ("action_change.png", "moved_fraction.png", "critic_spread.png",
           "saturation.png")),
         ("Maps", "Over the grid, from the checkpoints.",
          ("map_moves.png", "map_action_change.png", "map_critic_spread.png",
           "final_action.png"))),
        BOX_COLUMNS, ".4g",
        "One row per ensemble size, as volatility analyze printed it: means over each run's "
        "updates, then over the reruns; '-' where undefined (the critic spread of a single "
        "critic). Final saturated fraction: at each run's last update, the fraction of probe "
        "actions within 1% of a bound, mean over the reruns, the highest component.",
        "This analysis:", "The runs, one command per configuration:",
        "{box_runs}: curves on the probe states, window {window}; maps over the grid {grid} "
        "(fixed {fixed}) from every kept checkpoint; a move is a change larger than "
        "{tolerance:g}", False, "volatility.report.figures:box_figures"),
}
"""What the page and the table show, by the runs' ``action_space.kind``."""


PAPER_WORDS = {
    "sizes": "Figure 6 shows N_e = {small}, Figure 7 N_e = {large}",
    "fig6": "Figure 6: N_e = {small}", "fig7": "Figure 7: N_e = {large}",
    "fig89": "Figures 8 and 9: the agent's path through its decision space",
    "maps": "Figures 6d and 7b",
    "printed_sizes": "Figure 6 from N_e = {small}, Figure 7 from N_e = {large}",
    "box_runs": "DDPG runs"}
"""How a page of the paper's tasks' runs names its parts (the templates' fields)."""
RUN_WORDS = {
    "sizes": "The Q and decision maps show N_e = {small}, the majority vote N_e = {large}",
    "fig6": "Q and decisions: N_e = {small}", "fig7": "Majority vote: N_e = {large}",
    "fig89": "The agent's path through its decision space",
    "maps": "the decision-change maps",
    "printed_sizes": "the Q and decision maps from N_e = {small}, the majority vote from "
                     "N_e = {large}",
    "box_runs": "actor-critic runs"}
"""How a page of other runs (a user's, SB3's) names them, without the paper's figures."""


def _fields(ds: xr.Dataset, small: int, large: int, numbered: bool = True, **more) -> dict:
    """The values :class:`Page`'s templates name (``numbered``: the paper's figure names)."""
    def analysed(size: int) -> int:
        return int(ds["runs_analyzed"].sel(ensemble_size=size))

    words = PAPER_WORDS if numbered else RUN_WORDS
    return {**{k: v.format(small=small, large=large) for k, v in words.items()},
            "grid": ds.attrs["grid"], "fixed": ds.attrs.get("fixed") or "none",
            "window": ds.attrs["window"], "small": small, "large": large,
            "tolerance": float(ds.attrs.get("tolerance", math.nan)),
            "small_analysed": analysed(small) if small in ds["ensemble_size"] else 0,
            "large_analysed": analysed(large) if large in ds["ensemble_size"] else 0, **more}


def analysis_report(out: Path, ds: xr.Dataset, runs, command: str,
                    extra_figures: dict[str, str] | None = None,
                    root: Path | str | None = None, movies: dict[str, str] | None = None,
                    space: str | None = None, numbered: bool = True):
    """The page ``volatility analyze`` writes as ``out/index.html``
    (a :class:`volatility.report.page.Report`; nothing is written here).

    ``ds`` is the analysis, ``runs`` the :class:`~volatility.data.runs.RunCollection` it was made
    from, ``command`` the command line shown under "Commands"
    (:func:`volatility.report.provenance.analysis_command`), ``root`` the runs folder (default:
    the folder holding every run), ``space`` the runs' decision space (default the first
    run's: :data:`PAGES`), ``numbered`` whether the paper's figure numbers name the figures
    (its tasks' runs; else :data:`RUN_WORDS` and :func:`figure_caption`'s). ``extra_figures``
    (file -> caption, files relative to ``out``) go into a "Training" section before the
    analysis figures; ``movies`` (file -> caption; MP4 or GIF) into a "Figures 8 and 9" section
    after Figure 7 (discrete runs). Add more blocks to
    the returned report before writing it; every file it shows must be in the folder it is
    written into.
    """
    from volatility.report.page import Report
    from volatility.report.provenance import seed_ranges, train_commands, training_provenance

    page = PAGES[space or runs.runs[0].decision_space.kind]
    if root is None:
        root = os.path.commonpath([str(r.path.parent) for r in runs])
    groups = "; ".join(f"{label}: {len(members)} run{'s' * (len(members) != 1)}, seeds "
                       f"{seed_ranges(r.seed for r in members)}"
                       for label, members in runs.groups.items())
    small, large, figure_notes = page.figure_sizes(ds, numbered)
    try:
        where = f"paths as given, from {os.getcwd()}"
    except OSError:  # the working folder was removed
        where = "paths as given"
    fields = _fields(ds, small, large, numbered, root=root, n=len(runs), groups=groups, out=out,
                     where=where)
    report = Report(title=page.title.format(**fields), intro=page.intro.format(**fields))
    report.link("volatility.nc", description="holds every number here (the analysis Dataset; "
                "xarray.open_dataset reads it).")
    if extra_figures:
        report.section("Training", text="Figures of the training runs.")
        for name, caption in extra_figures.items():
            report.figure(name, caption=caption)
    for title, text, files in page.sections:
        if files is MOVIES:
            if movies:
                report.section(title.format(**fields), text=text.format(**fields))
                for name, caption in movies.items():
                    report.video(name, caption=caption)
            continue
        report.section(title.format(**fields), text=text.format(**fields))
        for name in files:
            report.figure(name, caption=figure_caption(name, ds, numbered),
                          alt=_alt(name, fields, numbered))
    report.section("Summary", text=page.table_text.format(**fields))
    report.table(*summary_rows(ds, space or runs.runs[0].decision_space.kind))
    notes = analysis_notes(ds) + figure_notes
    report.section("Notes")
    if notes:
        report.bullets(notes)
    else:
        report.text("None: every run was complete and analysed.")
    report.section("Commands", text=page.this.format(**fields))
    report.commands([command])
    report.text(page.trained)
    report.commands(train_commands(runs))
    report.text("What trained them (run.json versions and group):")
    report.bullets(training_provenance(runs))
    return report
