"""``volatility analyze`` serially (one process, ``--threads 2``) against ``--workers 2`` (a
LocalCluster of 2 single-threaded worker processes) on the same folder and machine.

Each trial is a fresh child process running the whole command (``volatility analyze FOLDER
--out TMP``; for ``--workers`` the cluster's start and close are part of it); the modes are
interleaved (serial, workers, serial, workers, ...) so that a change in the machine's load
falls on both. Reported per mode: the whole command's wall time, the analysis' part of it
(``vol.analyze``, for every kind of run: cluster start included, figures and
page excluded), analysed runs per second of the analysis, and the ratio of the workers' time to
the serial one (< 1: faster). The two volatility.nc files are compared (every variable, bit for
bit, and the attributes): ``identical`` must be true.

Torch threads: serial, torch's own count in the child (2 on a 2-core machine) and ``--threads
2`` Q-evaluation threads; ``--workers 2``, one thread per worker process
(``agents.core.cluster.WORKER_ENV``) and one per task (the default ``--threads`` there).

    python benchmarks/bench_analyze_workers.py [FOLDER] [--window solved] [--grid SPEC]
                                                [--repeats 2] [--workers 2] [--json PATH]
                                                [--keep DIR]

``--keep DIR`` moves the last ``--workers`` trial's whole output folder (volatility.nc, figures,
index.html) to DIR (which must not exist) instead of deleting it, so the measured analysis is
also the one to read.

FOLDER defaults to runs/full30 (the 150-run reproduction: 5 ensemble sizes x 30 seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_FOLDER = Path("runs/full30")
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_analyze_workers.json"


def child(args: argparse.Namespace) -> None:
    """One trial (in this fresh process): the whole command, with the analysis timed inside."""
    import torch

    import volatility.stats.analysis as analysis
    from volatility.cli.main import main as volatility

    spent: dict[str, float] = {}

    def timed(function):
        def wrapper(*a, **k):
            start = time.perf_counter()
            try:
                return function(*a, **k)
            finally:
                spent["analysis_s"] = time.perf_counter() - start
        return wrapper

    analysis.analyze = timed(analysis.analyze)  # the one entry, for every kind of run
    argv = ["analyze", str(args.folder), "--out", str(args.out), "--no-progress"]
    if args.window:
        argv += ["--window", args.window]
    if args.grid:
        argv += ["--grid", args.grid]
    argv += (["--threads", "2"] if args.child == "serial" else ["--workers", str(args.workers)])
    start = time.perf_counter()
    with open(os.devnull, "w") as quiet:
        stdout, sys.stdout = sys.stdout, quiet
        try:
            status = volatility(argv)
        finally:
            sys.stdout = stdout
    wall = time.perf_counter() - start
    if status != 0:
        raise SystemExit(f"volatility {' '.join(argv)} exited with {status}")
    print(json.dumps({"wall_s": wall, **spent, "client_torch_threads": torch.get_num_threads(),
                      "argv": argv}))


def trial(mode: str, args: argparse.Namespace, out: Path) -> dict:
    command = [sys.executable, __file__, str(args.folder), "--child", mode, "--out", str(out),
               "--workers", str(args.workers)]
    if args.window:
        command += ["--window", args.window]
    if args.grid:
        command += ["--grid", args.grid]
    load = os.getloadavg()[0]
    done = subprocess.run(command, capture_output=True, text=True,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    if done.returncode != 0:
        raise SystemExit(f"the {mode} trial failed: {done.stderr.strip().splitlines()[-1:]}")
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    return {"mode": mode, "load_1min_before": load, **measured}


def identical(a: Path, b: Path) -> tuple[bool, str]:
    """Whether two volatility.nc files hold the same variables, bits and attributes."""
    import numpy as np
    import xarray as xr

    with xr.open_dataset(a) as x, xr.open_dataset(b) as y:
        x, y = x.load(), y.load()
    if set(x.variables) != set(y.variables):
        return False, "different variables"
    for name in x.variables:
        u, v = x.variables[name], y.variables[name]
        if u.dtype != v.dtype or u.dims != v.dims or u.attrs != v.attrs:
            return False, f"{name}: dtype, dims or attributes differ"
        same = (np.array_equal(u.values.view(np.uint8), v.values.view(np.uint8))
                if u.dtype.kind == "f" else np.array_equal(u.values, v.values))
        if not same:
            return False, f"{name}: values differ"
    if x.attrs != y.attrs:
        return False, "attributes differ"
    return True, f"{len(x.variables)} variables and {len(x.attrs)} attributes equal"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, nargs="?", default=DEFAULT_FOLDER)
    parser.add_argument("--window", default=None,
                        help="the --window of both (default the command's: solved)")
    parser.add_argument("--grid", default=None, help="the --grid of both (default the task's)")
    parser.add_argument("--repeats", type=int, default=2, help="trials per mode (default 2)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--keep", type=Path, default=None,
                        help="move the last --workers trial's output folder here (must not exist)")
    parser.add_argument("--child", choices=("serial", "workers"), help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    if not (args.folder / "run.json").exists() and not any(args.folder.rglob("run.json")):
        raise SystemExit(f"{args.folder} holds no runs: train them first, or give a folder")
    if args.keep is not None and args.keep.exists():
        raise SystemExit(f"--keep {args.keep} exists: give a new folder, or remove it first")
    import volatility as vol

    n_runs = len(vol.open_runs(args.folder))
    trials: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench-analyze-") as tmp:
        outs = {"serial": Path(tmp) / "serial", "workers": Path(tmp) / "workers"}
        for _ in range(args.repeats):
            for mode in ("serial", "workers"):
                trials.append(trial(mode, args, outs[mode]))
                print(f"  {mode}: {trials[-1]['wall_s']:.1f} s", file=sys.stderr)
        same, detail = identical(outs["serial"] / "volatility.nc",
                                 outs["workers"] / "volatility.nc")
        with xr_open(outs["serial"] / "volatility.nc") as ds:
            analysed = int(ds.sizes["run"])
        if args.keep is not None:
            args.keep.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(outs["workers"]), str(args.keep))
            print(f"kept the --workers output in {args.keep}", file=sys.stderr)
    summary = {}
    for mode in ("serial", "workers"):
        mine = [t for t in trials if t["mode"] == mode]
        wall = statistics.median(t["wall_s"] for t in mine)
        part = statistics.median(t["analysis_s"] for t in mine)
        summary[mode] = {"wall_s": wall, "analysis_s": part, "runs_per_s": analysed / part,
                         "client_torch_threads": mine[0]["client_torch_threads"]}
    ratio_wall = summary["workers"]["wall_s"] / summary["serial"]["wall_s"]
    ratio_part = summary["workers"]["analysis_s"] / summary["serial"]["analysis_s"]
    print(f"{args.folder}: {n_runs} runs, {analysed} analysed; {args.repeats} trial(s) per "
          f"mode, interleaved; {os.cpu_count()} CPUs")
    print(f"{'mode':<24}{'wall s':>9}{'analysis s':>12}{'runs/s':>9}{'ratio':>8}  torch threads")
    for mode, label, ratio in (("serial", "serial --threads 2", 1.0),
                               ("workers", f"--workers {args.workers}", ratio_part)):
        s = summary[mode]
        threads = (f"{s['client_torch_threads']}, Q pool of 2" if mode == "serial"
                   else f"1 per worker x {args.workers}")
        print(f"{label:<24}{s['wall_s']:>9.1f}{s['analysis_s']:>12.1f}{s['runs_per_s']:>9.2f}"
              f"{ratio:>8.2f}  {threads}")
    print(f"whole command, workers / serial: {ratio_wall:.2f}; volatility.nc identical: {same} "
          f"({detail})")
    record = {"folder": str(args.folder), "runs": n_runs, "analysed": analysed,
              "load_1min": [t["load_1min_before"] for t in trials],
              "window": args.window or "solved", "grid": args.grid or "the task's",
              "workers": args.workers, "repeats": args.repeats, "cpu_count": os.cpu_count(),
              "summary": summary, "ratio_analysis": ratio_part, "ratio_wall": ratio_wall,
              "identical": same, "identical_detail": detail, "trials": trials,
              "torch_threads": {"serial": "torch's own count in the process, --threads 2 Q "
                                          "threads", "workers": "1 per worker process, 1 per task"}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.json}")


def xr_open(path: Path):
    import xarray as xr

    return xr.open_dataset(path)


if __name__ == "__main__":
    main()
