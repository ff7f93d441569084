"""What a run.json must hold, by format version, checked in one place.

:func:`check_meta` checks a run.json field by field; both the reader (``volatility``) and a
resuming writer use it. The format is specified in ``docs/run-format.md``.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["FORMAT", "FORMAT_VERSION", "MetaError", "check_meta"]

FORMAT = "crowd-volatility-run"
"""``run.json``'s ``format``."""
FORMAT_VERSION = 1
"""The newest format version this package reads and writes."""
REQUIRED = ("format", "format_version", "algorithm", "task", "seed", "ensemble_size", "status",
            "complete_updates", "counts", "config", "network")
STATUSES = ("running", "complete", "failed")
COUNT_KEYS = ("updates", "transitions", "episodes", "evaluations", "training_bytes",
              "evaluation_bytes", "flushes")


class MetaError(ValueError):
    """A ``run.json`` that breaks the format (a one-line message naming the file and the key)."""


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_meta(meta: Any, where: str) -> dict[str, Any]:
    """Check a parsed ``run.json`` (shown as ``where``) against the format; raise
    :class:`MetaError`.

    Every required key is present with the documented type (integers are integers, not strings
    or floats; counts are not negative; ``counts.updates`` equals ``complete_updates``), so
    readers and a resuming writer can use the values without further checks.
    """
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise MetaError(f"{where} is not a {FORMAT} file: it lacks \"format\": \"{FORMAT}\"")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise MetaError(f"{where} lacks {', '.join(missing)} (see docs/run-format.md)")

    def bad(problem: str) -> MetaError:
        return MetaError(f"{where}: {problem} (see docs/run-format.md); fix the writer, or "
                         "restore the file from a copy of the run")

    version = meta["format_version"]
    if not _is_int(version):
        raise bad(f"format_version must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise MetaError(f"{where} has format version {version}; this version of "
                        f"crowd-volatility reads up to {FORMAT_VERSION}: upgrade it")
    if version < 1:
        raise bad(f"format_version must be 1 or more, got {version}")
    for key in ("algorithm", "task", "status"):
        if not isinstance(meta[key], str) or not meta[key]:
            raise bad(f"{key} must be a non-empty string, got {meta[key]!r}")
    if meta["status"] not in STATUSES:
        raise bad(f"status {meta['status']!r} is unknown; this reader knows "
                  f"{', '.join(STATUSES)}")
    for key, low in (("seed", 0), ("ensemble_size", 1), ("complete_updates", 0)):
        if not _is_int(meta[key]) or meta[key] < low:
            raise bad(f"{key} must be an integer >= {low}, got {meta[key]!r}")
    counts = meta["counts"]
    if not isinstance(counts, dict):
        raise bad(f"counts must be an object, got {counts!r}")
    for key in COUNT_KEYS:
        if key in counts and (not _is_int(counts[key]) or counts[key] < 0):
            raise bad(f"counts.{key} must be an integer >= 0, got {counts[key]!r}")
    if "updates" in counts and counts["updates"] != meta["complete_updates"]:
        zero = "zero complete updates but " if meta["complete_updates"] == 0 else ""
        raise bad(f"{zero}complete_updates is {meta['complete_updates']} and counts.updates "
                  f"{counts['updates']}; they must agree")
    for key in ("config", "network"):
        if not isinstance(meta[key], dict):
            raise bad(f"{key} must be an object, got {meta[key]!r}")
    threshold = meta["config"].get("solved_threshold", math.inf)
    if not isinstance(threshold, (int, float)) or isinstance(threshold, bool):
        raise bad(f"config.solved_threshold must be a number, got {threshold!r}")
    env = meta.get("environment")
    if env is not None:
        if not isinstance(env, dict):
            raise bad(f"environment must be an object, got {env!r}")
        names = env.get("state_variables")
        if names is not None and (not isinstance(names, list) or not names
                                  or not all(isinstance(n, str) for n in names)):
            raise bad(f"environment.state_variables must be a list of names, got {names!r}")
    return meta


