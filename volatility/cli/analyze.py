"""``volatility analyze RUNS``: Figures 6 and 7 and the volatility table from a folder of runs.

A thin layer over :func:`volatility.report.analysis.analyze_folder`, which checks every input,
computes the analysis and writes the output folder as a whole; this module parses the command
line, calls it and prints what was written (:func:`print_analysis`). The page's command line is
the one given (:func:`command_line`), every word quoted for the shell.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_parser", "run_analyze", "command_line", "print_analysis"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``analyze`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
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
        "reproduce them; it opens from disk); then print a table per ensemble size.",
    )
    analyze.add_argument("runs", help="a folder of runs (or one run directory)")
    analyze.add_argument("--out", default=None,
                         help="output folder (default RUNS/analysis); files in it are replaced")
    analyze.add_argument("--grid", default=None, metavar="SPEC",
                         help="the two state variables plotted, NAME=LOW:HIGH:POINTS,... "
                         "(default theta=-pi:pi:64,theta_dot=-10:10:64)")
    analyze.add_argument("--fixed", default=None, metavar="SPEC",
                         help="values of the other state variables, NAME=VALUE,... "
                         "(default x=0,x_dot=0; any not given are 0)")
    analyze.add_argument("--window", default="solved", metavar="solved|all|A:B",
                         help="updates analysed: solved (from the first solve and step 1e5 to "
                         "the end, the paper's protocol; the default), all, or training steps "
                         "A:B such as 1e5:3e5")
    analyze.add_argument("--threads", type=int, default=None, metavar="N",
                         help="Q-evaluation worker threads (default: torch's thread count)")
    analyze.add_argument("--device", default=None,
                         help="torch device Q is evaluated on: cpu (default) or cuda")
    analyze.add_argument("--no-progress", action="store_true", help="no progress bar")
    analyze.set_defaults(handler=run_analyze)
    return analyze


def run_analyze(args: argparse.Namespace) -> int:
    """Run ``volatility analyze`` (``args`` from :func:`volatility.cli.main.build_parser`)."""
    from volatility.report.analysis import analyze_folder

    analysis = analyze_folder(args.runs, out=args.out, grid=args.grid, fixed=args.fixed,
                              window=args.window, threads=args.threads,
                              progress=not args.no_progress, command=command_line(args),
                              device=args.device)
    print_analysis(analysis)
    return 0


def print_analysis(analysis: Any) -> None:
    """Print what :func:`~volatility.report.analysis.analyze_folder` wrote (an
    :class:`~volatility.report.analysis.Analysis`): the files, the grid and window, the summary
    table, Figure 2's seeds and the notes."""
    from volatility.report.analysis_page import format_summary
    from volatility.report.page import shell_comment

    ds = analysis.ds
    print(f"wrote {analysis.out}: {', '.join(analysis.files)}")
    print(f"grid {ds.attrs['grid']} (fixed {ds.attrs['fixed'] or 'none'}), window "
          f"{ds.attrs['window']}; Figure 6 from N_e = {analysis.small}, Figure 7 from N_e = "
          f"{analysis.large}")
    print(format_summary(ds))
    for size, seeds in analysis.chosen.items():
        print(f"Figure 2: N_e = {size} seeds {', '.join(map(str, seeds))} (drawn with "
              "default_rng(2019))")
    if analysis.notes:
        print("notes:")
        for note in analysis.notes:  # run.json's strings, with control characters shown escaped
            print(f"  - {shell_comment(note)[2:]}")


def command_line(args: argparse.Namespace) -> str:
    """This analysis as one shell command: ``args.argv`` (stored by
    :func:`volatility.cli.main.main`) when there, else rebuilt from the parsed options (a call
    from Python). Every word is quoted for the shell; if one holds a control character (a
    newline...), a comment line saying the command was withheld comes back instead."""
    from volatility.report.provenance import analysis_command, quoted_command

    argv = getattr(args, "argv", None)
    if argv is None:
        return analysis_command(args.runs, out=args.out, grid=args.grid, fixed=args.fixed,
                                window=args.window, threads=args.threads,
                                progress=not args.no_progress, device=args.device)
    return quoted_command(argv)
