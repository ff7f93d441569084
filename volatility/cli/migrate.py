"""``volatility migrate RUN...``: rewrite version-1 run.json files as version 2, in place.

The arrays and records of a version-1 run are already what version 2 describes, so migrating
rewrites ``run.json`` alone (:func:`agents.core.format.upgrade_meta`), atomically (a temporary
file renamed over it), holding the run's writer lock (``RUN/.lock``, :mod:`agents.core.locking`)
so that no writer works on the run meanwhile: a run being written is refused. A run already at
version 2 is left as it is, so migrating twice changes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from agents.core.format import FORMAT_VERSION, check_meta, upgrade_meta
from agents.core.locking import LOCK_NAME, exclusive_lock
from agents.core.rundir import non_finite
from volatility.data.records import RunError, find_runs, printable, read_meta

__all__ = ["add_parser", "run_migrate", "migrate_run"]

TEMPORARY = ".run.json.tmp"
"""The temporary file beside run.json (the name writers use too, so a folder holding it is still
only a run's)."""


def migrate_run(path: str | os.PathLike) -> bool:
    """Rewrite the run at ``path`` as format version 2; ``True`` if it changed, ``False`` if it
    was version 2 already.

    Raises :class:`~volatility.data.records.RunError` (a run.json that cannot be read or breaks
    the format) or :class:`agents.core.locking.LockedError` (a writer holds the run).
    """
    path = Path(path)
    read_meta(path)  # a folder that is not a readable run is refused before locking it
    with exclusive_lock(path / LOCK_NAME, f"migrating {printable(path)}"):
        meta = read_meta(path)  # again, under the lock: what a writer left is final now
        if meta["format_version"] >= FORMAT_VERSION:
            return False
        upgraded = upgrade_meta(meta)
        check_meta(upgraded, printable(path / "run.json"))
        try:  # standard JSON only: a non-finite number is refused, nothing written
            text = json.dumps(upgraded, indent=1, allow_nan=False)
        except ValueError:
            key, value = non_finite(upgraded)
            raise RunError(f"{printable(path / 'run.json')} holds {key or 'a value'} = {value}, "
                           "which is not a finite number, so it cannot be migrated to standard "
                           "JSON: retrain the run with finite settings") from None
        temporary = path / TEMPORARY
        try:
            with temporary.open("w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, path / "run.json")
        except OSError:
            temporary.unlink(missing_ok=True)
            raise
    return True


def run_migrate(args: argparse.Namespace) -> int:
    """The handler of ``volatility migrate``: every run at or below each path given."""
    paths: list[Path] = []
    for given in args.runs:
        paths += find_runs(Path(given))
    changed = 0
    for path in paths:
        if migrate_run(path):
            changed += 1
            print(f"migrated {printable(path)}: format version 1 -> {FORMAT_VERSION}")
        else:
            print(f"{printable(path)} is already format version {FORMAT_VERSION}")
    if not paths:
        raise RunError("no runs found: give run directories or folders holding them")
    print(f"{changed} of {len(paths)} run(s) migrated")
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``migrate`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    parser = subparsers.add_parser(
        "migrate", help="rewrite version-1 runs' run.json as format version 2",
        description="Rewrite the run.json of version-1 runs as format version 2, in place and "
        "atomically, leaving every array and record as it is (version 2 describes them as "
        "they are). Runs being written (their lock held) are refused; runs already at version "
        "2 are left unchanged.")
    parser.add_argument("runs", nargs="+", metavar="RUN",
                        help="run directories, or folders holding runs")
    parser.set_defaults(handler=run_migrate)
    return parser
