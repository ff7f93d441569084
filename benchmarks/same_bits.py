"""Are two folders of runs, or two analyses, the same bits? (A redesign's before/after proof.)

    python benchmarks/same_bits.py runs OLD_RUNS NEW_RUNS
    python benchmarks/same_bits.py analysis OLD/volatility.nc NEW/volatility.nc
    python benchmarks/same_bits.py tree OLD_OUT NEW_OUT  # two same_bits_inputs.py outputs

``runs``: every run directory found in both folders (by name) is compared array by array: every
array of every zarr store (``checkpoints.zarr``, ``replay.zarr``, and ``decisions.zarr`` where
present), its dtype, shape and every value bit for bit (NaN payloads included: the raw bytes),
and ``training.jsonl`` / ``evaluation.jsonl`` record by record without ``wall_time`` (and the
pixel learner's ``seconds``: timings).
``run.json`` is not compared (a format upgrade changes it by design). ``analysis``: every
variable and coordinate of two ``volatility.nc`` files, dims and values bit for bit; the
attributes are listed where they differ. ``tree``: two folders made by
``benchmarks/same_bits_inputs.py`` (one per source tree): every run folder under ``runs/`` as
``runs``, every ``volatility.nc`` as ``analysis``, every PNG and GIF by its decoded pixels (frame
by frame), every other file by its bytes (listed as notes: reports carry timings and notes).
Prints one line per difference and a summary; exit 1
if anything differs, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

STORES = ("checkpoints.zarr", "replay.zarr", "decisions.zarr")
RECORDS = ("training.jsonl", "evaluation.jsonl")
VOLATILE = {"wall_time", "seconds"}


def _records(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in rows]


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal dtype, shape and bytes."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def compare_runs(old: Path, new: Path) -> tuple[int, list[str]]:
    """(arrays compared, differences) over the runs both folders hold."""
    names = sorted({p.parent.name for p in old.glob("*/run.json")}
                   & {p.parent.name for p in new.glob("*/run.json")})
    missing = sorted({p.parent.name for p in old.glob("*/run.json")} ^
                     {p.parent.name for p in new.glob("*/run.json")})
    problems = [f"only in one folder: {n}" for n in missing]
    compared = 0
    for name in names:
        for store in STORES:
            a_path, b_path = old / name / store, new / name / store
            if not a_path.exists() and not b_path.exists():
                continue
            if a_path.exists() != b_path.exists():
                problems.append(f"{name}/{store}: only in one run")
                continue
            ga, gb = zarr.open_group(a_path, mode="r"), zarr.open_group(b_path, mode="r")
            keys_a, keys_b = set(ga.array_keys()), set(gb.array_keys())
            problems += [f"{name}/{store}/{k}: only in one run" for k in sorted(keys_a ^ keys_b)]
            for key in sorted(keys_a & keys_b):
                compared += 1
                if not same_bits(np.asarray(ga[key][...]), np.asarray(gb[key][...])):
                    problems.append(f"{name}/{store}/{key}: differs")
        for record in RECORDS:
            if _records(old / name / record) != _records(new / name / record):
                problems.append(f"{name}/{record}: records differ")
            compared += 1
    if not names:
        problems.append("no run is in both folders")
    return compared, problems


def compare_analyses(old: Path, new: Path) -> tuple[int, list[str]]:
    """(variables compared, differences) of two volatility.nc files."""
    with xr.open_dataset(old) as a, xr.open_dataset(new) as b:
        problems = [f"{k}: only in one file" for k in sorted(set(a.variables) ^ set(b.variables))]
        compared = 0
        for key in sorted(set(a.variables) & set(b.variables)):
            compared += 1
            if a[key].dims != b[key].dims:
                problems.append(f"{key}: dims {a[key].dims} != {b[key].dims}")
            elif not same_bits(np.asarray(a[key].values), np.asarray(b[key].values)):
                problems.append(f"{key}: values differ")
        for key in sorted(set(a.attrs) | set(b.attrs)):
            if str(a.attrs.get(key)) != str(b.attrs.get(key)):
                print(f"note: attribute {key!r}: {a.attrs.get(key)!r} -> {b.attrs.get(key)!r}")
    return compared, problems


def _pixels(path: Path) -> list[np.ndarray]:
    """The decoded frames of an image or an animation (RGBA, uint8)."""
    from PIL import Image, ImageSequence

    with Image.open(path) as image:
        return [np.asarray(frame.convert("RGBA")) for frame in ImageSequence.Iterator(image)]


def compare_trees(old: Path, new: Path) -> tuple[int, list[str]]:
    """(things compared, differences) of two ``same_bits_inputs.py`` output folders."""
    compared, problems = 0, []
    runs = old / "runs"
    for kind in sorted(p.name for p in runs.iterdir()) if runs.is_dir() else []:
        if not (new / "runs" / kind).is_dir():
            problems.append(f"runs/{kind}: only in {old}")
            continue
        n, found = compare_runs(runs / kind, new / "runs" / kind)
        compared += n
        problems += [f"runs/{kind}/{line}" for line in found]
    for path in sorted(old.rglob("*")):
        rel = path.relative_to(old)
        if not path.is_file() or rel.parts[0] == "runs":
            continue
        other = new / rel
        if not other.is_file():
            problems.append(f"{rel}: only in {old}")
            continue
        compared += 1
        if path.suffix == ".nc":
            n, found = compare_analyses(path, other)
            compared += n
            problems += [f"{rel}: {line}" for line in found]
        elif path.suffix in (".png", ".gif"):
            a, b = _pixels(path), _pixels(other)
            if len(a) != len(b) or any(not same_bits(x, y) for x, y in zip(a, b)):
                problems.append(f"{rel}: pixels differ ({len(a)} vs {len(b)} frames)")
        elif path.read_bytes() != other.read_bytes():
            print(f"note: {rel}: bytes differ")
    for path in sorted(new.rglob("*")):
        rel = path.relative_to(new)
        if path.is_file() and rel.parts[0] != "runs" and not (old / rel).exists():
            print(f"note: {rel}: only in {new}")
    return compared, problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["runs", "analysis", "tree"])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    args = parser.parse_args()
    for path in (args.old, args.new):
        if not path.exists():
            print(f"same_bits: error: {path} does not exist", file=sys.stderr)
            return 2
    compare = {"runs": compare_runs, "analysis": compare_analyses,
               "tree": compare_trees}[args.what]
    compared, problems = compare(args.old, args.new)
    for line in problems:
        print(line)
    print(f"{compared} compared, {len(problems)} differ")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
