"""``volatility check RUNS``: the state of every run below a folder, checked in full.

A thin layer over :mod:`volatility.data.check`: one line per run as it is checked (complete,
resumable, damaged with what and where, or unreadable with why), then the counts.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from volatility.errors import UsageError

__all__ = ["add_parser", "run_check", "PROGRESS_FROM"]

PROGRESS_FROM = 5
"""Runs from which ``volatility check`` shows a progress bar (a full check reads every chunk)."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``check`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    check = subparsers.add_parser(
        "check",
        help="check every run below a folder in full: complete, resumable, damaged (what and "
        "where) or unreadable (why)",
        description="Check every run below RUNS against its run.json, reading everything its "
        "counts promise: every chunk of every array is decoded and every counted training and "
        "evaluation record parsed. One line per run: complete; resumable (running or failed, "
        "with its complete updates: `volatility train --resume` continues it); diverged "
        "(training stopped at the non-finite update named; what came before it is intact); "
        "damaged (the "
        "missing or undecodable chunk or array, the record file cut short, the member count "
        "that is not the ensemble size; further damage on indented lines); or unreadable "
        "(run.json cannot be read or breaks the format, a folder cannot be listed, a run's "
        "stores lie in a folder without run.json). The readers (analyze, plot, movie) make the "
        "quick form of this check when they open a run and refuse a damaged one.",
        epilog="Exit status: 0 when every run is complete, resumable or diverged, 1 when any is "
        "damaged or unreadable, 2 when RUNS does not exist, cannot be read or holds no run.",
    )
    check.add_argument("runs", help="a run directory or a folder of runs")
    from volatility.cli.flags import add_shared_options

    add_shared_options(check, no_progress=f"no progress bar (shown from {PROGRESS_FROM} runs on)")
    check.set_defaults(handler=run_check)
    return check


def run_check(args: argparse.Namespace) -> int:
    """Run ``volatility check`` (``args`` from :func:`volatility.cli.main.build_parser`)."""
    from tqdm import tqdm

    from volatility.data.check import RunCheck, check_paths, count_line
    from volatility.data.records import RunError, Skipped, find_runs, location, printable

    root = location(args.runs)
    skipped: list[Skipped] = []
    try:
        paths = find_runs(root, skipped, empty_ok=True)
    except RunError as error:
        raise UsageError(str(error)) from None
    many = len(paths) + len(skipped) >= PROGRESS_FROM

    def show(result: RunCheck) -> None:
        for line in result.lines():
            tqdm.write(printable(line), file=sys.stdout)

    results = check_paths(root, paths, skipped, many and not args.no_progress, show)
    for item in skipped:
        if not item.unreadable:
            print(printable(f"note: not followed: {item}"))
    print(printable(count_line(results)))
    return 0 if all(r.ok for r in results) else 1
