"""``volatility plot RUNS``: the paper's Figures 1 and 2 and a forgetting table from evaluations.

Pixel runs (task ``swingup-pixels``) give Figures 3 and 4b instead of 1a and 1b
(:func:`volatility.report.figures.paper_names`); runs whose evaluation records hold each
episode's rewards (DDPG, SB3 TD3/SAC) give Figures 4a, 4b and 5 against training episodes
(:func:`volatility.report.figures.draw_episode_figures`): the figures are chosen by what the
records hold (:func:`volatility.report.figures.figure_set`). Runs of several tasks in one
folder, or runs whose records choose different figures, are refused.

A thin layer over :func:`volatility.report.figures.draw_training_figures`. Only
``evaluation.jsonl`` and ``run.json`` are read, so runs without checkpoints plot too. Everything
is read and drawn before anything is written; the files are then written into a temporary folder
beside the output folder and moved into place (:func:`volatility.data.outputs.staged_folder`), so
a failure never leaves a half-written file (other files there stay). The command holds the
output folder's writer lock (the one ``analyze`` and ``movie`` hold) from before the runs are
read until the files are in place, so a second writer of that folder is refused in one line.

:func:`volatility.report.figures.write_training_figures` draws the same files into a folder
without that dance.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from volatility.errors import UsageError
from volatility.report.figures import FORMATS, SMOOTH, TrainingFigures

SOLUTIONS_AFTER = 1000
""":data:`volatility.stats.episodes.SOLUTIONS_AFTER` (here too, so ``--help`` imports less)."""

__all__ = ["add_parser", "run_plot"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``plot`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    from volatility.cli.flags import output_path

    plot = subparsers.add_parser(
        "plot",
        help="the training figures of the runs below a folder: Figures 1a, 1b and 2 (pixel "
        "runs: 3 and 4b; runs evaluated per episode with its rewards, as DDPG's: 4a, 4b and "
        "5), forgetting",
        description="From the evaluation records alone (no checkpoints needed), write into "
        "RUNS/analysis/ (or --out): fig1a (mean evaluation return per ensemble size with a 95% "
        "bootstrap band), fig1b (fraction of runs solved against training steps), fig2 (a few "
        "runs drawn at random of N_e = 1, or the smallest size, and of the largest), "
        "forgetting (the fraction of post-solve evaluations below half the threshold) and "
        "forgetting.md (the table printed at the end). Runs of the pixel swing-up "
        "(swingup-pixels) give fig3 and fig4b (the paper's Figures 3 and 4b) in place of "
        "fig1a and fig1b, and runs (the runs drawn) in place of fig2. Runs whose evaluation "
        "records hold each episode's rewards (DDPG on the bipedal walker, SB3 TD3/SAC) give "
        "fig4a (mean evaluation return per ensemble size against training "
        "episodes), fig4b (fraction of runs solved against episodes) and fig5 (per ensemble "
        "size, the histogram of the reward per step of 10 solutions found after "
        "--solutions-after episodes, drawn with default_rng(--choice-seed)) in place of fig1a "
        "and fig1b, and runs in place of fig2.",
    )
    plot.add_argument("runs", help="a folder of runs (or one run directory)")
    plot.add_argument("--out", default=None, type=output_path,
                      help="output folder (default RUNS/analysis); our files in it are replaced, "
                      "others stay")
    plot.add_argument("--format", choices=FORMATS, default="png",
                      help="figure file format (default png)")
    plot.add_argument("--choice-seed", type=int, default=2019, metavar="SEED",
                      help="seed of numpy's default_rng that draws Figure 2's runs (and, with "
                      "the episode figures, Figure 5's solutions; default 2019)")
    plot.add_argument("--runs-per-size", type=int, default=4, metavar="N",
                      help="runs drawn per ensemble size for Figure 2 (default 4)")
    plot.add_argument("--smooth", type=int, default=SMOOTH, metavar="EVALS",
                      help="Figure 1a: rolling mean over this many evaluations per run before "
                      f"averaging (default {SMOOTH}; 1: none)")
    plot.add_argument("--solutions-after", type=int, default=SOLUTIONS_AFTER,
                      metavar="EPISODES",
                      help="the episode figures' Figure 5: the solutions drawn are solved "
                      f"evaluations after this many training episodes (default "
                      f"{SOLUTIONS_AFTER}, as in the paper; lower it for shorter runs)")
    plot.add_argument("--no-progress", action="store_true",
                      help="no progress bar while reading the runs")
    plot.set_defaults(handler=run_plot)
    return plot


def run_plot(args: argparse.Namespace) -> int:
    """Run ``volatility plot`` (``args`` from a parser built with :func:`add_parser`)."""
    from volatility.data.records import RunError
    from volatility.report.figures import figure_set

    root = Path(args.runs)
    out = Path(args.out) if args.out else root / "analysis"
    if args.runs_per_size < 1:
        raise UsageError(f"--runs-per-size must be at least 1, got {args.runs_per_size}")
    if args.smooth < 1:
        raise UsageError(f"--smooth must be at least 1 (1: no smoothing), got {args.smooth}")
    if args.solutions_after < 0:
        raise UsageError(f"--solutions-after must be 0 or more episodes, got "
                         f"{args.solutions_after}")
    if not root.exists():
        raise UsageError(f"{root} does not exist: give the folder your runs were written to")
    if not root.is_dir():
        raise UsageError(f"{root} is not a folder: give the folder your runs were written to "
                         "(or one run directory)")
    _check_output(out)
    from volatility.data.outputs import output_lock

    with output_lock(out):
        try:
            chosen = figure_set(root)  # by what the records hold; refuses a mix in one line
            options = {"solutions_after": args.solutions_after}
            drawn = chosen.draw(root, args.format, args.choice_seed, args.runs_per_size,
                                smooth=args.smooth, progress=not args.no_progress,
                                **{k: v for k, v in options.items() if k in chosen.options})
        except (RunError, ValueError) as error:
            raise UsageError(str(error)) from None
        _write(out, drawn)
    from volatility.data.records import printable

    print(printable(f"wrote {out}:"))
    width = max(len(name) for name in drawn.files)
    for name in drawn.files:
        print(printable(f"  {name.ljust(width)}  {drawn.captions[name]}"))
    runs_figure = ("Figure 2" if drawn.numbered and "fig2" in " ".join(drawn.files)
                   else "runs drawn")
    for size, seeds in drawn.chosen.items():
        print(f"{runs_figure}: N_e = {size} seeds {', '.join(map(str, seeds))} "
              f"(drawn with default_rng({args.choice_seed}))")
    for size, solutions in drawn.solutions.items():
        shown = ", ".join(f"{run} episode {episode}" for run, episode in solutions) or "none"
        print(printable(f"{'Figure 5' if drawn.numbered else 'solution efficiency'}: "
                        f"N_e = {size} solutions {shown} (after episode "
                        f"{args.solutions_after}, drawn with default_rng({args.choice_seed}))"))
    print(printable(drawn.table, lines=True))
    if drawn.notes:
        print("notes:")
        for note in drawn.notes:
            print(printable(f"  - {note}"))
    return 0


def _check_output(out: Path) -> None:
    from volatility.data.outputs import unwritable_folder

    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")


def _write(out: Path, drawn: TrainingFigures) -> None:
    """Write into a temporary folder beside ``out``, then move each file into place."""
    from volatility.data.outputs import staged_folder
    from volatility.report.figures import save_figures

    try:
        with staged_folder(out) as staging:
            save_figures(drawn, staging)
    except OSError as error:
        raise UsageError(f"cannot write the figures into {out} ({error.strerror or error}); "
                         "choose another --out or free some space") from None


