"""The full check of every run below a folder (what ``volatility check RUNS`` prints).

For each run: *complete*, *resumable* (running or failed, with its complete updates: ``volatility
train --resume`` continues it), *diverged* (training stopped at a non-finite update, named; its
updates before it are intact, and it is retrained with ``--force``), *damaged* (what and
where: a chunk or array that run.json's counts imply is missing or does not decode, a record
file cut short, an array whose member count is not the ensemble size) or *unreadable* (why:
run.json cannot be read or breaks the format, a folder that cannot be listed, a run's stores
without a run.json). The check is :func:`agents.core.integrity.check_run` in its full form:
every chunk up to the counts is decoded and every counted record parsed, so it reads the whole
run. A root or run may be a URL (``s3://bucket/runs``): its objects are checked in place
(:func:`agents.core.remote.check_remote_run`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["RunCheck", "check_run_folder", "check_runs", "check_paths", "count_line", "STATES"]

STATES = ("complete", "resumable", "diverged", "damaged", "unreadable")


@dataclass
class RunCheck:
    """One folder's result: its state, a one-line detail and, when damaged, every damage."""

    path: Path
    name: str
    """The folder below the root (its name when the root is the run)."""
    state: str
    """One of :data:`STATES`."""
    detail: str
    damage: list[Any] = field(default_factory=list)
    """The :class:`agents.core.integrity.Damage` items of a damaged run."""

    @property
    def ok(self) -> bool:
        """Whether the run can be read whole (``complete``, ``resumable`` or ``diverged``:
        a diverged run's store is intact up to the update before its divergence)."""
        return self.state in ("complete", "resumable", "diverged")

    def __str__(self) -> str:
        return f"{self.name}: {self.state}" + (f": {self.detail}" if self.state in (
            "damaged", "unreadable") else f" ({self.detail})")

    def lines(self) -> list[str]:
        """The result line, then one indented line per further damage."""
        return [str(self)] + [f"    also {_damage_text(self.path, d)}" for d in self.damage[1:]]


def _damage_text(run: Path, damage: Any) -> str:
    from volatility.data.records import printable

    try:
        where = os.path.relpath(damage.path, run)
    except ValueError:
        where = str(damage.path)
    if where.startswith(".."):
        where = str(damage.path)
    return f"{printable(where)}: {damage.problem}"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def check_run_folder(path: Path, name: str | None = None) -> RunCheck:
    """The full check of one run directory, or of a run at a URL (never raises for a damaged
    or unreadable run)."""
    from volatility.data.records import (
        RunError,
        cannot_read,
        check_damage,
        location,
        printable,
        read_meta,
    )
    from volatility.data.runs import check_declarations

    path = location(path)
    name = printable(path.name if name is None else name)
    try:
        meta = read_meta(path)
        check_declarations(path, meta)  # as open_run and the writer check them
    except RunError as error:
        return RunCheck(path, name, "unreadable", str(error))
    try:
        damage = check_damage(path, meta, decode=True)
    except RunError as error:
        return RunCheck(path, name, "unreadable", str(error))
    except OSError as error:
        return RunCheck(path, name, "unreadable",
                        cannot_read(Path(error.filename or path), error))
    except MemoryError:
        raise
    except Exception as error:  # a store so broken the check itself fails: say so, go on
        return RunCheck(path, name, "unreadable", f"the check could not finish "
                        f"({type(error).__name__}: {' '.join(str(error).split())})")
    if damage:
        more = f" (and {len(damage) - 1} more, below)" if len(damage) > 1 else ""
        return RunCheck(path, name, "damaged", _damage_text(path, damage[0]) + more, damage)
    counts = meta["counts"]
    updates = meta["complete_updates"]
    held = ", ".join(_plural(counts[k], k[:-1]) for k in ("transitions", "episodes",
                                                          "evaluations") if k in counts)
    held = _plural(updates, "update") + (f", {held}" if held else "")
    if meta["status"] == "complete":
        return RunCheck(path, name, "complete", held)
    if meta["status"] == "diverged":  # stopped at a non-finite update: not to be resumed
        info = meta.get("diverged") if isinstance(meta.get("diverged"), dict) else {}
        at = f" at update {info['update']}" if "update" in info else ""
        what = f", {printable(str(info['what']))} not finite" if "what" in info else ""
        return RunCheck(path, name, "diverged", f"training diverged{at}{what}; kept before "
                        f"it: {held}; retrain with other settings and --force")
    why = ""
    if meta["status"] == "failed":
        why = f": {' '.join(str(meta.get('error') or 'no reason recorded').split())}"
    return RunCheck(path, name, "resumable", f"{meta['status']}{why}; {held}")


def check_runs(root: str | Path, progress: bool = False,
               on_result: Callable[[RunCheck], None] | None = None) -> list[RunCheck]:
    """The full check of every run below ``root``, and of every folder that looks like a run but
    cannot be read (:class:`RunCheck` each, sorted by path).

    ``on_result`` is called with each result as it comes (the command line prints it). Raises
    :class:`volatility.RunError` when ``root`` does not exist or cannot be read, or holds no run.
    ``root`` may be a URL.
    """
    from volatility.data.records import Skipped, find_runs, location

    root = location(root)
    skipped: list[Skipped] = []
    paths = find_runs(root, skipped, empty_ok=True)
    return check_paths(root, paths, skipped, progress, on_result)


def check_paths(root: Path, paths: list[Path], skipped: list[Any], progress: bool = False,
                on_result: Callable[[RunCheck], None] | None = None) -> list[RunCheck]:
    """The full check of the run directories ``paths`` found below ``root`` and of the
    unreadable folders among ``skipped`` (:class:`volatility.data.records.Skipped`, as
    :func:`volatility.data.records.find_runs` fills it), sorted by path; names are relative to
    ``root``. ``on_result`` gets each result as it comes; ``progress``: a progress bar."""
    from volatility.data.records import printable
    from volatility.progress import progress_bar

    items: list[tuple[Path, Any]] = [(p, None) for p in paths]
    items += [(s.path, s) for s in skipped if s.unreadable]
    items.sort(key=lambda item: item[0])
    results = []
    bar = progress_bar(items, enabled=progress, desc="check", unit="run", leave=False)
    for path, skip in bar:
        name = printable(path.name if path == root else os.path.relpath(path, root))
        if skip is not None:
            result = RunCheck(path, name, "unreadable", skip.reason)
        else:
            result = check_run_folder(path, name)
        results.append(result)
        if on_result is not None:
            on_result(result)
    return results


def count_line(results: list[RunCheck]) -> str:
    """``3 runs: 2 complete, 1 resumable, 0 damaged, 0 unreadable`` (``diverged`` only where
    some run diverged)."""
    counts = {state: sum(r.state == state for r in results) for state in STATES}
    if not counts["diverged"]:
        del counts["diverged"]
    return f"{_plural(len(results), 'run')}: " + ", ".join(f"{n} {s}" for s, n in counts.items())
