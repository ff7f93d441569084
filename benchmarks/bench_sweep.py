"""Sweep throughput: ``volatility train --workers 2`` against the serial sweep on the same cores,
and what the engine moves per task.

Each repetition trains the same small sweep (``--sizes`` x ``--seeds`` x ``--steps``) three ways,
interleaved, each into a fresh folder:

* ``serial``: one process, ``--threads 2`` (torch's own choice on two cores), every ensemble
  size's seeds in one lockstep group (the default without ``--workers``);
* ``serial-1``: the same on one thread (what one worker does alone);
* ``workers``: ``--workers 2``: a LocalCluster of two single-threaded worker processes, the
  seeds cut into an even share per worker (``--seeds-per-group`` default), one task per group;
* ``workers-whole``: the same with ``--seeds-per-group`` = all seeds, so the groups (and the
  bits) are the serial sweep's and only the ensemble sizes run side by side.

Goal: ``workers`` within 10% of ``serial`` in env steps per second (the engine costs nothing).
The table also gives the scaling model: tasks per sweep, the bytes a task moves between the
client and a worker (the pickled group in, the result out, the progress messages) against the
bytes it writes to the run store, and the projected wall time on W workers,
``max(sum of task times / W, longest task) + cluster start``.

    python benchmarks/bench_sweep.py [--repeats 2] [--sizes 1 5 20] [--seeds 4] [--steps 4000]
"""

from __future__ import annotations

import argparse
import json
import pickle
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "bench_sweep.json"


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def train(out: Path, sizes, seeds: int, steps: int, extra: list[str]) -> tuple[float, str]:
    command = [sys.executable, "-m", "volatility", "train", "swingup", "--ensemble-size",
               *map(str, sizes), "--seeds", f"0-{seeds - 1}", "--steps", str(steps),
               "--out", str(out), "--no-progress", *extra]
    t0 = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed: {result.stderr.strip()}")
    return seconds, result.stdout


def task_bytes(sizes, seeds: int, steps: int, workers: int) -> dict:
    """What the engine moves per task: the pickled :class:`Group` and options, the result."""
    import cloudpickle

    from agents.algorithms.crowdq import CrowdQConfig
    from agents.core.sweep import default_group_size, sweep_groups

    configs = [CrowdQConfig(ensemble_size=n, total_steps=steps) for n in sizes]
    groups = sweep_groups("swingup", configs, range(seeds), "/tmp/runs",
                          group_size=default_group_size(seeds, workers),
                          task_options={})
    options = {"resume": False, "force": False, "flush_every": 10, "threads": 1,
               "device": "cpu", "started": "2026-12-15T00:00:00+00:00"}
    sent = [len(cloudpickle.dumps((g, options, "volatility-sweep-" + "0" * 32, 0)))
            for g in groups]
    result = {"paths": ["/tmp/runs/swingup-crowdq-e50-s10"] * len(groups[0].seeds),
              "seconds": 1.0, "label": groups[0].label}
    return {"tasks": len(groups), "seeds_per_group": len(groups[0].seeds),
            "bytes_in_per_task": max(sent), "bytes_out_per_task": len(pickle.dumps(result)),
            "progress_message_bytes": len(pickle.dumps((0, 300000, 15)))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 5, 20])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--ways", nargs="+", default=["serial", "serial-1", "workers"],
                        choices=["serial", "serial-1", "workers", "workers-whole"],
                        help="which ways to time (serial is always timed: the reference)")
    parser.add_argument("--json", type=Path, default=RESULTS)
    args = parser.parse_args()
    ways = {"serial": ["--threads", "2"], "serial-1": ["--threads", "1"],
            "workers": ["--workers", "2"],
            "workers-whole": ["--workers", "2", "--seeds-per-group", str(args.seeds)]}
    ways = {w: extra for w, extra in ways.items() if w == "serial" or w in args.ways}
    seconds: dict[str, list[float]] = {w: [] for w in ways}
    written: dict[str, int] = {}
    busy: dict[str, list[str]] = {}
    root = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    try:
        for _ in range(args.repeats):
            for way, extra in ways.items():
                out = root / way
                took, printed = train(out, args.sizes, args.seeds, args.steps, extra)
                seconds[way].append(took)
                busy[way] = [line for line in printed.splitlines()
                             if "s of worker time" in line or " groups on " in line]
                written[way] = folder_bytes(out)
                shutil.rmtree(out)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    steps = len(args.sizes) * args.seeds * args.steps
    best = {w: min(s) for w, s in seconds.items()}
    moved = task_bytes(args.sizes, args.seeds, args.steps, 2)
    print(f"sweep: N_e {' '.join(map(str, args.sizes))} x {args.seeds} seeds x {args.steps} "
          f"steps ({steps} env steps); best of {args.repeats} interleaved; torch threads: "
          "serial 2, serial-1 1, workers 1 per worker process (2 workers); wall times of "
          "whole commands (the cluster's start and the workers' imports included)")
    print("| way | wall s | env steps/s | vs serial |")
    print("| --- | --- | --- | --- |")
    for way in ways:
        print(f"| {way} | {best[way]:.1f} | {steps / best[way]:.0f} | "
              f"{best['serial'] / best[way]:.2f} |")
    for way, lines in busy.items():
        if lines:
            print(f"{way}, last repetition: " + "; ".join(lines))
    if "workers" not in best:
        return
    per_task_write = written["workers"] / moved["tasks"]
    print(f"\nper task: {moved['bytes_in_per_task']} B in (group + options), "
          f"{moved['bytes_out_per_task']} B out (result), {moved['progress_message_bytes']} B "
          f"per progress message (at most one per 2 s); it writes {per_task_write / 1e6:.1f} MB "
          f"of runs to the store: the engine moves "
          f"{moved['bytes_in_per_task'] / per_task_write:.1e}"
          " of what a task writes")
    record = {"machine": platform.processor() or platform.machine(), "python": sys.version,
              "sizes": args.sizes, "seeds": args.seeds, "steps": args.steps,
              "repeats": args.repeats, "seconds": seconds, "best_seconds": best,
              "env_steps_per_second": {w: steps / b for w, b in best.items()},
              "workers_vs_serial": best["serial"] / best["workers"],
              "bytes_written": written, "worker_time": busy, **moved}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
