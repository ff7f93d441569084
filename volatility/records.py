"""Reading runs' metadata and training/evaluation records through the documented run format.

Everything here follows ``docs/run-format.md`` only (never the writer's code), so runs written
by other programs read the same. Records are sliced to the counts in ``run.json``: a run still
being written, or killed, reads up to its last complete flush.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = ["RunError", "find_runs", "read_meta", "read_records", "evaluation_dataset",
           "solved_threshold"]

FORMAT = "crowd-volatility-run"
SUPPORTED_VERSION = 1
REQUIRED = ("format", "format_version", "algorithm", "task", "seed", "ensemble_size", "status",
            "complete_updates", "counts", "config", "network")


class RunError(Exception):
    """A run directory that cannot be read; the message names the problem and the fix."""


def read_meta(run_dir: Path) -> dict[str, Any]:
    """``run.json`` of a run, checked against the format; raises :class:`RunError`."""
    run_dir = Path(run_dir)
    path = run_dir / "run.json"
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} does not exist or is not a folder")
    if not path.is_file():
        raise RunError(f"{run_dir} has no run.json, so it is not a run (see docs/run-format.md)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunError(f"{path} is corrupt ({type(error).__name__}); restore it or remove "
                       "the run") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RunError(f"{path} is not a {FORMAT} file: it lacks \"format\": \"{FORMAT}\"")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise RunError(f"{path} lacks {', '.join(missing)} (see docs/run-format.md)")
    if meta["format_version"] > SUPPORTED_VERSION:
        raise RunError(f"{path} has format version {meta['format_version']}; this version of "
                       f"crowd-volatility reads up to {SUPPORTED_VERSION}: upgrade it")
    return meta


def find_runs(root: Path) -> list[Path]:
    """Every run directory at or below ``root`` (a folder holding ``run.json``), sorted.

    Symbolic links to folders are followed, so a folder of links to runs gathered from
    elsewhere (say, the N_e = 1 and N_e = 20 runs of a sweep) reads like any other.
    """
    root = Path(root)
    if not root.exists():
        raise RunError(f"{root} does not exist: give the folder your runs were written to")
    if (root / "run.json").is_file():
        return [root]
    runs, seen = [], set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link loop, or the same folder reached twice
            subfolders[:] = []
            continue
        seen.add(real)
        if "run.json" in files:
            runs.append(Path(folder))
            subfolders[:] = []  # a run's own folders hold no runs
    if not runs:
        raise RunError(f"no runs below {root} (no run.json found): train some with "
                       "'volatility train' or point at the right folder")
    return sorted(runs)


def read_records(run_dir: Path, kind: str, meta: dict[str, Any] | None = None) -> list[dict]:
    """The complete lines of ``training.jsonl`` or ``evaluation.jsonl`` as dictionaries."""
    meta = meta or read_meta(run_dir)
    path = Path(run_dir) / f"{kind}.jsonl"
    n_bytes = meta["counts"].get(f"{kind}_bytes")
    if not path.is_file():
        if n_bytes:
            raise RunError(f"{path} is missing but run.json counts {n_bytes} bytes of it")
        return []
    data = path.read_bytes()
    if n_bytes is not None:
        data = data[:n_bytes]
    try:
        return [json.loads(line) for line in data.decode().splitlines() if line.strip()]
    except ValueError:
        raise RunError(f"{path} has a corrupt line; the run cannot be read") from None


def solved_threshold(meta: dict[str, Any]) -> float:
    """The run's solved threshold (``config.solved_threshold``; infinite if absent)."""
    return float(meta["config"].get("solved_threshold", math.inf))


def evaluation_dataset(run_dir: Path, meta: dict[str, Any] | None = None) -> xr.Dataset:
    """Evaluation records along ``evaluation``: ``return``, ``first_up_step``, ``solved``.

    Coordinates ``step``, ``update`` (the checkpoint evaluated) and ``episode``; -1 where a
    record lacks them. ``solved`` is recomputed from the threshold where a record lacks it.
    """
    meta = meta or read_meta(run_dir)
    records = read_records(run_dir, "evaluation", meta)
    count = meta["counts"].get("evaluations")
    if count is not None:
        records = records[: int(count)]
    threshold = solved_threshold(meta)

    def ints(key: str) -> np.ndarray:
        return np.array([r.get(key, -1) for r in records], dtype=np.int64)

    returns = np.array([float(r.get("return", np.nan)) for r in records], dtype=np.float64)
    solved = np.array([bool(r["solved"]) if "solved" in r else ret >= threshold
                       for r, ret in zip(records, returns)], dtype=bool)
    return xr.Dataset(
        {"return": ("evaluation", returns), "first_up_step": ("evaluation", ints("first_up_step")),
         "solved": ("evaluation", solved)},
        coords={"step": ("evaluation", ints("step")), "update": ("evaluation", ints("update")),
                "episode": ("evaluation", ints("episode"))},
        attrs={"run": Path(run_dir).name, "solved_threshold": threshold,
               "seed": int(meta["seed"]), "ensemble_size": int(meta["ensemble_size"])},
    )
