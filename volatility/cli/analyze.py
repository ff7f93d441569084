"""``volatility analyze RUNS``: Figures 6 and 7 and the volatility table from a folder of runs.

A thin layer over :func:`volatility.report.analysis.analyze_folder`, which checks every input,
computes the analysis and writes the output folder as a whole; this module parses the command
line, calls it and prints what was written (:func:`print_analysis`). The page's command line is
the one given (:func:`command_line`), every word quoted for the shell.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_parser", "run_analyze", "command_line", "print_analysis", "MAX_WORKERS"]

MAX_WORKERS = 256
"""The most worker processes ``--workers`` starts (as ``volatility train``'s)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``analyze`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    from volatility.cli.flags import output_path

    analyze = subparsers.add_parser(
        "analyze",
        help="decision-space volatility of the runs below a folder: Figures 6 and 7, churn, "
        "the training figures and an HTML report",
        description="Evaluate argmax_a Q over a grid of states at every checkpoint of every run "
        "in the window, and write RUNS/analysis/ (or --out): volatility.nc (the analysis "
        "Dataset), the training figures of `volatility plot` (fig1a, fig1b, fig2, forgetting), "
        "fig6a-d.png (Q surface, Q per action, Q difference, decision changes; "
        "N_e = 1), fig7a-b.png (majority size, decision changes; the largest ensemble), "
        "churn.png and index.html (a page showing them all, the table and the commands that "
        "reproduce them; it opens from disk); then print a table per ensemble size. A folder "
        "of DDPG runs (box actions) gets the continuous-action analysis: per update on the "
        "probe states the action change ||a_k - a_(k-1)||, the fraction of states moved by "
        "more than --tolerance and the critics' disagreement, and maps over the grid from "
        "every kept checkpoint (volatility.nc, action_change.png, moved_fraction.png, "
        "critic_spread.png, map_moves.png, map_action_change.png, map_critic_spread.png, "
        "final_action.png, index.html; docs/analysis.md, DDPG runs).",
    )
    analyze.add_argument("runs", help="a folder of runs (or one run directory), or a URL "
                         "such as s3://bucket/runs (then give --out)")
    analyze.add_argument("--out", default=None, type=output_path,
                         help="output folder (default RUNS/analysis); files in it are replaced")
    analyze.add_argument("--grid", default=None, metavar="SPEC",
                         help="the two state variables plotted, NAME=LOW:HIGH:POINTS,... "
                         "(default the task's grid: theta=-pi:pi:64,theta_dot=-10:10:64 for "
                         "the swing-up)")
    analyze.add_argument("--fixed", default=None, metavar="SPEC",
                         help="values of the other state variables, NAME=VALUE,... "
                         "(default the task's: x=0,x_dot=0 for the swing-up, the reference "
                         "state for DDPG runs; those not given keep the task's value)")
    analyze.add_argument("--window", default=None, metavar="solved|all|A:B",
                         help="updates analysed: solved (from the first solve and step 1e5 to "
                         "the end, the paper's protocol; the default for discrete-action runs), "
                         "all (the default for DDPG runs), or training steps A:B such as "
                         "1e5:3e5")
    analyze.add_argument("--tolerance", type=float, default=None, metavar="X",
                         help="DDPG runs: an action change counts as a move when larger than X "
                         "(action units; default 0.05 of the action range, 0.1 for "
                         "BipedalWalker)")
    analyze.add_argument("--threads", type=int, default=None, metavar="N",
                         help="Q-evaluation worker threads (default: torch's thread count; 1 "
                         "per task with --workers/--scheduler)")
    analyze.add_argument("--workers", type=int, default=None, metavar="N",
                         help="compute on a local dask.distributed cluster of N single-threaded "
                         "worker processes: one task per run, and per piece of a long window; "
                         "the same volatility.nc as without them at the same --threads "
                         "(docs/analysis.md, Analysis on a cluster)")
    analyze.add_argument("--scheduler", default=None, metavar="ADDRESS",
                         help="compute on an existing dask cluster (tcp://host:8786); its "
                         "workers must see RUNS")
    analyze.add_argument("--device", default=None,
                         help="torch device Q is evaluated on: cpu (default) or cuda")
    analyze.add_argument("--no-progress", action="store_true", help="no progress bar")
    analyze.set_defaults(handler=run_analyze)
    return analyze


def run_analyze(args: argparse.Namespace) -> int:
    """Run ``volatility analyze`` (``args`` from :func:`volatility.cli.main.build_parser`)."""
    from volatility.errors import UsageError
    from volatility.report.analysis import analyze_folder

    workers = getattr(args, "workers", None)
    if workers is not None and workers > MAX_WORKERS:  # a local cluster of them would hang
        raise UsageError(f"--workers must lie in 1..{MAX_WORKERS}, got {workers}")
    analysis = analyze_folder(args.runs, out=args.out, grid=args.grid, fixed=args.fixed,
                              window=args.window, threads=args.threads,
                              progress=not args.no_progress, command=command_line(args),
                              device=args.device, tolerance=getattr(args, "tolerance", None),
                              workers=getattr(args, "workers", None),
                              scheduler=getattr(args, "scheduler", None))
    print_analysis(analysis)
    return 0


def print_analysis(analysis: Any) -> None:
    """Print what :func:`~volatility.report.analysis.analyze_folder` wrote (an
    :class:`~volatility.report.analysis.Analysis`): the files, the grid and window, the summary
    table, Figure 2's seeds (discrete runs) and the notes."""
    from volatility.data.records import printable
    from volatility.report.analysis_page import PAGES, format_summary, summary_line

    ds = analysis.ds
    print(printable(f"wrote {analysis.out}: {', '.join(analysis.files)}"))
    print(printable(summary_line(ds, analysis.kind, analysis.small, analysis.large,
                                 analysis.numbered)))
    print(printable(format_summary(ds, analysis.kind), lines=True))
    drawn = "Figure 2" if analysis.numbered else "runs drawn"
    for size, seeds in analysis.chosen.items() if PAGES[analysis.kind].seeds else ():
        print(f"{drawn}: N_e = {size} seeds {', '.join(map(str, seeds))} (drawn with "
              "default_rng(2019))")
    _print_notes(analysis.notes)


def _print_notes(notes) -> None:
    from volatility.report.page import shell_comment

    if notes:
        print("notes:")
        for note in notes:  # run.json's strings, with control characters shown escaped
            print(f"  - {shell_comment(note)[2:]}")


def command_line(args: argparse.Namespace) -> str:
    """This analysis as one shell command: ``args.argv`` (stored by
    :func:`volatility.cli.main.main`) when there, else rebuilt from the parsed options (a call
    from Python). Every word is quoted for the shell; if one holds a control character (a
    newline...), a comment line saying the command was withheld comes back instead."""
    from volatility.report.provenance import analysis_command, quoted_command

    argv = getattr(args, "argv", None)
    if argv is None:  # no --window: each kind's default (analysis_command leaves it out)
        command = analysis_command(args.runs, out=args.out, grid=args.grid, fixed=args.fixed,
                                   window=args.window or "solved", threads=args.threads,
                                   progress=not args.no_progress, device=args.device)
        tolerance = getattr(args, "tolerance", None)
        if tolerance is not None and command.startswith("volatility "):
            command += f" --tolerance {tolerance!r}"
        return command
    return quoted_command(argv)
