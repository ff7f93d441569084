"""``volatility plot RUNS``: the paper's Figures 1 and 2 and a forgetting table from evaluations.

A thin layer over :mod:`volatility.plots.training`. Only ``evaluation.jsonl`` and ``run.json``
are read, so runs without checkpoints plot too. Everything is read and drawn before anything is
written; the files are then written into a temporary folder beside the output folder and moved
into place (:func:`volatility.data.outputs.staged_folder`), so a failure never leaves a half-written
file (other files there stay). The command holds the output folder's writer lock (the one
``analyze`` and ``movie`` hold) from before the runs are read until the files are in place, so
a second writer of that folder is refused in one line.

:func:`write_training_figures` draws the same files into a folder without that dance, for
``volatility analyze`` and the demo to put into their reports.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from volatility.errors import UsageError

if TYPE_CHECKING:
    import xarray as xr

__all__ = ["add_parser", "run_plot", "write_training_figures", "draw_training_figures",
           "TrainingFigures", "FIGURE_NAMES", "FORMATS"]

FORMATS = ("png", "pdf", "svg")
FIGURE_NAMES = ("fig1a", "fig1b", "fig2", "forgetting")
"""The figures written, each as ``<name>.<format>``; ``forgetting.md`` comes with them."""
TABLE = "forgetting.md"
DPI = 120
SMOOTH = 10
"""Figure 1a's default rolling mean, in evaluations: single evaluations are too noisy to read."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``plot`` subcommand to ``subparsers`` (of :func:`volatility.cli.main.build_parser`)."""
    plot = subparsers.add_parser(
        "plot",
        help="the training figures of the runs below a folder: Figures 1a, 1b and 2, forgetting",
        description="From the evaluation records alone (no checkpoints needed), write into "
        "RUNS/analysis/ (or --out): fig1a (mean evaluation return per ensemble size with a 95% "
        "bootstrap band), fig1b (fraction of runs solved against training steps), fig2 (a few "
        "runs drawn at random of N_e = 1, or the smallest size, and of the largest), "
        "forgetting (the fraction of post-solve evaluations below half the threshold) and "
        "forgetting.md (the table printed at the end).",
    )
    plot.add_argument("runs", help="a folder of runs (or one run directory)")
    plot.add_argument("--out", default=None,
                      help="output folder (default RUNS/analysis); our files in it are replaced, "
                      "others stay")
    plot.add_argument("--format", choices=FORMATS, default="png",
                      help="figure file format (default png)")
    plot.add_argument("--choice-seed", type=int, default=2019, metavar="SEED",
                      help="seed of numpy's default_rng that draws Figure 2's runs (default 2019)")
    plot.add_argument("--runs-per-size", type=int, default=4, metavar="N",
                      help="runs drawn per ensemble size for Figure 2 (default 4)")
    plot.add_argument("--smooth", type=int, default=SMOOTH, metavar="EVALS",
                      help="Figure 1a: rolling mean over this many evaluations per run before "
                      f"averaging (default {SMOOTH}; 1: none)")
    plot.add_argument("--no-progress", action="store_true",
                      help="no progress bar while reading the runs")
    plot.set_defaults(handler=run_plot)
    return plot


@dataclass
class TrainingFigures:
    """The drawn figures and the text that goes with them, before anything is written."""

    figures: dict[str, Any]
    """File name -> matplotlib Figure."""
    texts: dict[str, str]
    """File name -> text (``forgetting.md``)."""
    captions: dict[str, str]
    """File name -> one-line caption, for every file."""
    chosen: dict[int, list[int]]
    """Figure 2: ensemble size -> the seeds drawn."""
    table: str
    """The forgetting table (Markdown)."""
    notes: list[str] = field(default_factory=list)

    @property
    def files(self) -> list[str]:
        return list(self.captions)


def draw_training_figures(runs: Any, fmt: str = "png", choice_seed: int = 2019, n: int = 4,
                          *, smooth: int = SMOOTH, progress: bool = False) -> TrainingFigures:
    """Read the runs once and draw every training figure (no pyplot; safe on any backend).

    Raises :class:`volatility.data.records.RunError` or ``ValueError`` on bad input.
    """
    from matplotlib.figure import Figure

    from volatility.plots import training as tp

    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    if n < 1:
        raise ValueError(f"the runs drawn per size for Figure 2 must be at least 1, got {n}")
    curves = tp.evaluation_curves(runs, progress=progress)
    sizes = sorted({int(s) for s in curves["ensemble_size"].values})
    figures, captions = {}, {}

    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    tp.plot_learning_curves(curves, ax=figure.add_subplot(), smooth=smooth)
    figures[f"fig1a.{fmt}"] = figure
    smoothing = f" (rolling mean over {smooth} evaluations)" if smooth > 1 else ""
    captions[f"fig1a.{fmt}"] = ("Figure 1a: mean evaluation return per ensemble size, 95% "
                                f"bootstrap band over runs{smoothing}")

    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    tp.plot_solved_fraction(curves, ax=figure.add_subplot())
    figures[f"fig1b.{fmt}"] = figure
    captions[f"fig1b.{fmt}"] = "Figure 1b: fraction of runs solved against training steps"

    panels = tp.figure2_sizes(curves)
    figure = Figure(figsize=(6.2 * len(panels), 4.6), layout="constrained")
    axes = figure.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    chosen = {}
    for ax, size in zip(axes, panels):
        tp.plot_runs(curves, size, n, choice_seed, ax=ax)
        chosen[size] = ax.chosen_seeds
    for ax in axes[1:]:
        ax.set_ylabel("")
        ax.tick_params(labelleft=True)
    figures[f"fig2.{fmt}"] = figure
    captions[f"fig2.{fmt}"] = ("Figure 2: evaluation returns of runs drawn at random, "
                               + " and ".join(f"N_e = {s}" for s in panels))

    summary = tp.forgetting_summary(curves)
    figure = Figure(figsize=(6.6, 4.4), layout="constrained")
    tp.plot_forgetting(summary, ax=figure.add_subplot())
    figures[f"forgetting.{fmt}"] = figure
    captions[f"forgetting.{fmt}"] = ("forgetting: fraction of post-solve evaluations below "
                                     "half the threshold per ensemble size")

    table = tp.format_forgetting(summary)
    texts = {TABLE: _table_file(table, curves)}
    captions[TABLE] = "forgetting table (Markdown): solving and forgetting per ensemble size"
    return TrainingFigures(figures, texts, captions, chosen, table, _notes(curves, sizes))


def _table_file(table: str, curves: xr.Dataset) -> str:
    threshold = curves.attrs.get("solved_threshold")
    half = f"{threshold / 2:g}" if threshold is not None else "half the threshold"
    solved = f"{threshold:g}" if threshold is not None else "the run's threshold"
    return (f"# Solving and catastrophic forgetting ({curves.sizes['run']} runs)\n\n{table}\n\n"
            f"A run solves at its first evaluation return >= {solved}. Post-solve evaluations "
            f"are those after the first solving one; a forgetting event is a post-solve "
            f"evaluation below {half}, and every one counts. The forgetting fraction is the "
            "forgetting events over the post-solve evaluations of all runs of the size.\n")


def _notes(curves: xr.Dataset, sizes: list[int]) -> list[str]:
    notes = list(json.loads(curves.attrs.get("skipped", "[]")))
    status = curves["status"].values
    unfinished = [str(r) for r, s in zip(curves["run"].values, status) if s != "complete"]
    if unfinished:
        notes.append(f"{len(unfinished)} run(s) not complete ({', '.join(unfinished[:3])}"
                     f"{', ...' if len(unfinished) > 3 else ''}): plotted up to their last flush")
    if 1 not in sizes:
        notes.append(f"there are no N_e = 1 runs: Figure 2's first panel shows N_e = {sizes[0]}")
    if len(sizes) == 1:
        notes.append(f"only N_e = {sizes[0]} was found, so Figure 2 has one panel")
    last = curves["last_step"].values
    if last.min() != last.max():
        notes.append(f"runs end at different steps ({last.min()} to {last.max()}): the mean "
                     "curves are over the runs with an evaluation at each step")
    return notes


def _save(drawn: TrainingFigures, folder: Path) -> None:
    for name, figure in drawn.figures.items():
        figure.savefig(folder / name, dpi=DPI)
    for name, text in drawn.texts.items():
        (folder / name).write_text(text)


def write_training_figures(runs: Any, folder: str | Path, fmt: str = "png",
                           choice_seed: int = 2019, n: int = 4, *,
                           smooth: int = SMOOTH) -> dict[str, str]:
    """Draw the training figures and write them into the existing ``folder``.

    Writes ``fig1a``, ``fig1b``, ``fig2`` and ``forgetting`` as ``.<fmt>`` and
    ``forgetting.md``, directly (the caller makes that atomic if it needs to). Returns file
    name -> one-line caption. ``smooth``: Figure 1a's rolling mean, in evaluations.
    Raises :class:`volatility.data.records.RunError` or ``ValueError``.
    """
    drawn = draw_training_figures(runs, fmt, choice_seed, n, smooth=smooth)
    _save(drawn, Path(folder))
    return dict(drawn.captions)


def run_plot(args: argparse.Namespace) -> int:
    """Run ``volatility plot`` (``args`` from a parser built with :func:`add_parser`)."""
    from volatility.data.records import RunError

    root = Path(args.runs)
    out = Path(args.out) if args.out else root / "analysis"
    if args.runs_per_size < 1:
        raise UsageError(f"--runs-per-size must be at least 1, got {args.runs_per_size}")
    if args.smooth < 1:
        raise UsageError(f"--smooth must be at least 1 (1: no smoothing), got {args.smooth}")
    if not root.exists():
        raise UsageError(f"{root} does not exist: give the folder your runs were written to")
    if not root.is_dir():
        raise UsageError(f"{root} is not a folder: give the folder your runs were written to "
                         "(or one run directory)")
    _check_output(out)
    from volatility.data.outputs import output_lock

    with output_lock(out):
        try:
            drawn = draw_training_figures(root, args.format, args.choice_seed,
                                          args.runs_per_size, smooth=args.smooth,
                                          progress=not args.no_progress)
        except (RunError, ValueError) as error:
            raise UsageError(str(error)) from None
        _write(out, drawn)
    print(f"wrote {out}:")
    width = max(len(name) for name in drawn.files)
    for name in drawn.files:
        print(f"  {name.ljust(width)}  {drawn.captions[name]}")
    for size, seeds in drawn.chosen.items():
        print(f"Figure 2: N_e = {size} seeds {', '.join(map(str, seeds))} "
              f"(drawn with default_rng({args.choice_seed}))")
    print(drawn.table)
    if drawn.notes:
        print("notes:")
        for note in drawn.notes:
            print(f"  - {note}")
    return 0


def _check_output(out: Path) -> None:
    from volatility.data.outputs import unwritable_folder

    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")


def _write(out: Path, drawn: TrainingFigures) -> None:
    """Write into a temporary folder beside ``out``, then move each file into place."""
    from volatility.data.outputs import staged_folder

    try:
        with staged_folder(out) as staging:
            _save(drawn, staging)
    except OSError as error:
        raise UsageError(f"cannot write the figures into {out} ({error.strerror or error}); "
                         "choose another --out or free some space") from None


