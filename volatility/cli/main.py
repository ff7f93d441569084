"""The ``volatility`` command line: a thin layer over the public functions of the packages."""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from volatility import __version__
from volatility.errors import UsageError  # noqa: E402  (one class, also under python -m)


def _summary(args: argparse.Namespace) -> int:
    from volatility.data.records import RunError, Skipped, printable
    from volatility.stats.summary import NoMatchingSeeds, format_table, summarize

    if args.final_window is not None and args.final_window < 1:
        raise UsageError(f"--final-window must be at least 1 training step, got "
                         f"{args.final_window}")
    if args.until is not None and args.until < 0:
        raise UsageError(f"--until must be a training step >= 0, got {args.until}")
    if args.by is not None and min(args.by) < 0:
        raise UsageError(f"--by takes training steps >= 0, got {min(args.by)}")
    from volatility.cli.flags import parse_seeds

    seeds = parse_seeds(args.seeds) if args.seeds else None
    skipped: list[Skipped] = []
    notes: list[str] = []  # diverged runs
    try:
        groups = summarize(Path(args.runs), args.by and tuple(args.by), args.final_window, seeds,
                           args.until, skipped, notes)
    except NoMatchingSeeds as error:
        raise UsageError(f"--seeds: {error}") from None
    except RunError as error:
        raise UsageError(str(error)) from None
    print(printable(format_table(groups), lines=True))
    if skipped or notes:
        print("notes:")
        for note in notes:
            print(printable(f"  - {note}"))
        for item in skipped:
            print(printable(f"  - not read: {item}"))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from volatility.cli.demo import run_demo
    from volatility.cli.flags import parse_seeds

    if args.steps < 1000:
        raise UsageError(f"--steps must be at least 1000 (one episode), got {args.steps}")
    run_demo(out=Path(args.out), train_steps=args.steps, seeds=parse_seeds(args.seeds),
             fresh=args.fresh, progress=not args.no_progress)
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, with a malformed command line reported in one line (exit 2) instead of the
    usage block and the error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (``volatility --help`` lists them)."""
    parser = _Parser(
        prog="volatility",
        description="Train crowd ensembles of Q-functions and analyse the volatility of their "
        "decision spaces (Elliott & Anderson, 'The Wisdom of the Crowd').",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from volatility.cli.train import add_parser as add_train

    add_train(sub)

    summary = sub.add_parser(
        "summary",
        help="print the Figure 1 numbers of the runs below a folder (solving, forgetting)",
        description="Per ensemble size: the fraction of runs solved by given training steps, "
        "the median first-solve step, the mean evaluation return over the last steps and the "
        "catastrophic-forgetting events (evaluations below half the threshold after solving); "
        "for box-action runs with decision records, the final saturated fraction (probe actions "
        "within 1% of a bound at the last recorded update, the highest component).",
    )
    summary.add_argument("runs", help="a run directory or a folder of runs")
    summary.add_argument("--by", type=int, nargs="+", default=None, metavar="STEP",
                         help="report the fraction solved by these steps (default: the paper's "
                         "170000 300000 for its tasks, else half and all of the shortest run)")
    summary.add_argument("--final-window", type=int, default=None,
                         help="steps at the end over which the mean return is taken (default: "
                         "the paper's 50000 for its tasks, else the shortest run's last fifth)")
    summary.add_argument("--seeds", nargs="+", default=None, metavar="S",
                         help="only these seeds (a range 0-3 or a list 0,1,2)")
    summary.add_argument("--until", type=int, default=None, metavar="STEP",
                         help="ignore evaluations after this training step")
    summary.set_defaults(handler=_summary)

    from volatility.cli.analyze import add_parser as add_analyze

    add_analyze(sub)

    from volatility.cli.check import add_parser as add_check
    from volatility.cli.features import add_parser as add_features
    from volatility.cli.migrate import add_parser as add_migrate
    from volatility.cli.movie import add_parser as add_movie
    from volatility.cli.plot import add_parser as add_plot

    add_plot(sub)
    add_movie(sub)
    add_features(sub)
    add_check(sub)
    add_migrate(sub)

    demo = sub.add_parser(
        "demo",
        help="the whole pipeline on small real settings: train N_e = 1 vs 10 on seeds 0-3 for "
        "2e5 steps, analyse, plot, a movie and a report (about 5 minutes on 2 cores)",
        description="Check the simulator, train a single Q-learner (N_e = 1) and a crowd "
        "(N_e = 10) on four seeds (0-3) for 2e5 steps each (about 5 minutes on two cores), "
        "then analyse them (Figures 1, 2, 6, 7), make a side-by-side movie (Figures 8, 9) and "
        "write OUT/analysis/index.html. Complete runs already in OUT/runs are reused and "
        "unfinished ones resumed. Runs too short for the 'solved' window (fewer than about "
        "1.01e5 steps, or none solved) are analysed over all their updates, and the demo says "
        "so.",
    )
    from volatility.cli.flags import add_shared_options

    add_shared_options(demo, out=("output folder (default runs/demo)", "runs/demo"))
    demo.add_argument("--steps", type=int, default=200_000,
                      help="training steps per run (default 200000; the 'solved' window of "
                      "the analysis starts at step 1e5, so shorter runs are analysed over all "
                      "their updates)")
    demo.add_argument("--seeds", nargs="+", default=["0-3"], metavar="S",
                      help="seeds (default 0-3)")
    demo.add_argument("--fresh", action="store_true",
                      help="retrain the runs instead of reusing those in OUT/runs")
    add_shared_options(demo, no_progress="no progress bars")
    demo.set_defaults(handler=_demo)
    return parser


_ONE_LINE_ERRORS = (("volatility.data.records", "RunError"), ("agents.core.locking", "LockedError"),
                    ("agents.core.store", "RunStoreError"))
"""Errors whose message is already the one line to show (classes looked up only if imported)."""
_FIXES = {errno.ENOSPC: "free some space, then try again",
          errno.EDQUOT: "free some space (the disk quota is used up), then try again",
          errno.EFBIG: "the file is too large for this file system; write elsewhere",
          errno.EACCES: "check the permissions", errno.EPERM: "check the permissions",
          errno.EROFS: "the file system is read-only; write elsewhere",
          errno.ENOTDIR: "a part of the path is a file, not a folder",
          errno.EISDIR: "give a file, not a folder"}


def _error_line(error: BaseException) -> str | None:
    """The one-line message of an error the command line reports without a traceback, else
    ``None`` (a bug: let its traceback through)."""
    from volatility.data.records import printable

    for module, name in _ONE_LINE_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(error, cls):
            return printable(" ".join(str(error).split()))
    if isinstance(error, MemoryError):
        return ("out of memory: ask for less at once (a smaller --grid, fewer updates or runs) "
                "or use a machine with more memory")
    if isinstance(error, OSError):
        what = error.strerror or " ".join(str(error).split()) or type(error).__name__
        names = [n for n in (error.filename, error.filename2) if n is not None]
        where = f" ({', '.join(printable(os.fsdecode(n)) for n in names)})" if names else ""
        fix = _FIXES.get(error.errno)
        return printable(f"{what}{where}" + (f": {fix}" if fix else ""))
    return None


def _safe_streams() -> None:
    """Let ``print`` show any text: a folder name that is not UTF-8 is written escaped instead
    of raising UnicodeEncodeError (stderr does this already)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):  # not a text stream we may reconfigure
            pass


def _plugin_warnings_in_one_line() -> None:
    """Show an installed algorithm plugin's fault (``AlgorithmPluginWarning``) as one line
    ``volatility: warning: ...``; every other warning as Python shows it."""
    import warnings

    from agents.core.registry import AlgorithmPluginWarning
    from agents.core.text import printable

    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, AlgorithmPluginWarning):
            print(f"volatility: warning: {printable(str(message))}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    if getattr(shown, "__name__", "") != "show":
        warnings.showwarning = show


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``volatility`` console script.

    Exit status 0 on success, 2 for bad input and for faults reported in one line (a damaged
    or unreadable run, disk full, permission denied, out of memory, another writer holding a
    lock), 130 when interrupted; ``volatility check`` exits 1 when it finds damage.
    """
    _safe_streams()
    from agents.core.layout import quiet_missing_metadata

    quiet_missing_metadata()
    _plugin_warnings_in_one_line()
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, as given
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 0
    try:
        return args.handler(args)
    except UsageError as error:
        print(f"volatility {args.command}: error: {printable_error(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `volatility summary runs | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as error:  # the safety net: faults as one line, bugs with a traceback
        line = _error_line(error)
        if line is None:
            raise
        print(f"volatility {args.command}: error: {line}", file=sys.stderr)
        return 2


def printable_error(error: BaseException) -> str:
    """An error's message on one line, safe to print."""
    from volatility.data.records import printable

    return printable(" ".join(str(error).split()))


if __name__ == "__main__":
    sys.exit(main())
