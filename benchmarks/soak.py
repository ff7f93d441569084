"""Soak: K ``kill -9`` trials at random moments of distributed training and of analysis.

Not part of the quick suite (minutes). Each training trial starts a small sweep with
``volatility train ... --workers 2`` in a fresh folder and, at a random moment, kills either one
worker process (dask restarts it and retries its task; the sweep must finish by itself) or the
whole process tree (client, scheduler and workers; the sweep is then resumed with ``--resume``).
Then ``volatility check`` reads every run in full, and every run is compared bit for bit with
a straight serial sweep of the same groups (``--seeds-per-group``).

Each analysis trial kills ``volatility analyze RUNS --out OUT --workers 2`` (the whole tree) at a
random moment; ``OUT`` must then be absent or a complete analysis identical to the reference, and
a rerun must give the reference's volatility.nc.

Reported: trials, corrupt stores (``volatility check`` exit 1), unresumable sweeps (the resume or
the retried sweep failing), resumed runs that differ from the straight ones, half-written
analysis outputs. Goal: 0, 0, 0, 0.

    python benchmarks/soak.py [--trials 10] [--analysis-trials 5] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from same_bits import compare_analyses, compare_runs  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "soak.json"
SWEEP = ["train", "swingup", "--ensemble-size", "1", "3", "--seeds", "0-3", "--steps", "2000",
         "--steps-per-episode", "200", "--scg-iterations", "2", "--flush-every", "1",
         "--threads", "1", "--no-progress"]


def volatility(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True, timeout=timeout)


def start(*args: str) -> subprocess.Popen:
    """``volatility ARGS`` in a process group of its own (so the whole tree can be killed)."""
    return subprocess.Popen([sys.executable, "-m", "volatility", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def worker_processes(pid: int) -> list[int]:
    """The dask worker processes of the sweep ``pid`` (spawned by the nannies)."""
    found = []
    for child in descendants(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"multiprocessing" in cmdline and b"resource_tracker" not in cmdline:
            found.append(child)
    return found


def timed(args: list[str]) -> float:
    t0 = time.perf_counter()
    result = volatility(*args)
    if result.returncode != 0:
        raise SystemExit(f"volatility {' '.join(args)} failed: {result.stderr.strip()}")
    return time.perf_counter() - t0


def training_trial(root: Path, reference: Path, length: float, rng: random.Random,
                   k: int) -> dict:
    out = root / f"train-{k}"
    mode = rng.choice(["worker", "all"])
    at = rng.uniform(0.15, 0.95) * length
    proc = start(*SWEEP, "--workers", "2", "--out", str(out))
    time.sleep(at)
    killed = []
    if proc.poll() is None:
        if mode == "worker":
            workers = worker_processes(proc.pid)
            if workers:
                victim = rng.choice(workers)
                os.kill(victim, signal.SIGKILL)
                killed.append(victim)
        else:
            killed = [proc.pid, *descendants(proc.pid)]
            os.killpg(proc.pid, signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
    record = {"trial": k, "mode": mode, "at_s": round(at, 2), "killed": len(killed),
              "exit": proc.returncode}
    unresumable = False
    if mode == "worker" and proc.returncode != 0:
        unresumable = True
        record["error"] = (err or "").strip().splitlines()[-1:] if err else []
    corrupt_before = volatility("check", str(out), "--no-progress").returncode == 1 \
        if out.exists() else False
    if mode == "all" or proc.returncode != 0:
        resumed = volatility(*SWEEP, "--workers", "2", "--out", str(out), "--resume")
        if resumed.returncode != 0:
            unresumable = True
            record["resume_error"] = resumed.stderr.strip().splitlines()[-1:]
    check = volatility("check", str(out), "--no-progress")
    compared, problems = compare_runs(reference, out) if out.exists() else (0, ["no runs"])
    record.update({"corrupt_after_kill": corrupt_before, "corrupt": check.returncode == 1,
                   "unresumable": unresumable, "compared": compared,
                   "differ": len(problems), "problems": problems[:5]})
    shutil.rmtree(out, ignore_errors=True)
    return record


def analysis_trial(root: Path, runs: Path, reference_nc: Path, length: float,
                   rng: random.Random, k: int) -> dict:
    out = root / f"analysis-{k}"
    at = rng.uniform(0.1, 1.0) * length
    proc = start("analyze", str(runs), "--out", str(out), "--window", "all", "--workers", "2",
                 "--no-progress")
    time.sleep(at)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    record = {"trial": k, "at_s": round(at, 2), "exit": proc.returncode}
    half_written = False
    if out.exists() and (out / "volatility.nc").exists():
        compared, problems = compare_analyses(reference_nc, out / "volatility.nc")
        half_written = bool(problems)
    elif out.exists() and any(out.iterdir()):
        half_written = True  # a folder with outputs but without volatility.nc
    rerun = volatility("analyze", str(runs), "--out", str(out), "--window", "all",
                       "--workers", "2", "--no-progress")
    compared, problems = (compare_analyses(reference_nc, out / "volatility.nc")
                          if rerun.returncode == 0 else (0, ["rerun failed: "
                                                            + rerun.stderr.strip()[-200:]]))
    record.update({"half_written": half_written, "rerun_differs": bool(problems),
                   "problems": problems[:5]})
    shutil.rmtree(out, ignore_errors=True)
    return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="training trials")
    parser.add_argument("--analysis-trials", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="the kill moments' random seed")
    parser.add_argument("--json", type=Path, default=RESULTS)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    root = Path(tempfile.mkdtemp(prefix="soak-"))
    try:
        reference = root / "reference"
        timed([*SWEEP, "--seeds-per-group", "2", "--out", str(reference)])
        length = timed([*SWEEP, "--workers", "2", "--out", str(root / "timing")])
        shutil.rmtree(root / "timing")
        print(f"a straight sweep on 2 workers takes {length:.1f} s; kill moments drawn in it")
        trials = []
        for k in range(args.trials):
            trials.append(training_trial(root, reference, length, rng, k))
            t = trials[-1]
            print(f"train {k}: kill {t['mode']} at {t['at_s']} s: corrupt {t['corrupt']}, "
                  f"unresumable {t['unresumable']}, {t['differ']} of {t['compared']} differ")
        reference_out = root / "reference-analysis"
        analyses = []
        if args.analysis_trials:
            a_length = timed(["analyze", str(reference), "--out", str(reference_out),
                              "--window", "all", "--workers", "2", "--no-progress"])
        for k in range(args.analysis_trials):
            analyses.append(analysis_trial(root, reference, reference_out / "volatility.nc",
                                           a_length, rng, k))
            a = analyses[-1]
            print(f"analyze {k}: kill at {a['at_s']} s: half-written {a['half_written']}, "
                  f"rerun differs {a['rerun_differs']}")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    summary = {
        "training_trials": len(trials),
        "corrupt_stores": sum(t["corrupt"] for t in trials),
        "unresumable": sum(t["unresumable"] for t in trials),
        "resumed_runs_differ": sum(t["differ"] > 0 for t in trials),
        "analysis_trials": len(analyses),
        "half_written_outputs": sum(a["half_written"] for a in analyses),
        "analysis_reruns_differ": sum(a["rerun_differs"] for a in analyses),
    }
    print("| trials | corrupt stores | unresumable | resumed runs not bit-identical | "
          "analysis trials | half-written outputs | reruns differing |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print(f"| {summary['training_trials']} | {summary['corrupt_stores']} | "
          f"{summary['unresumable']} | {summary['resumed_runs_differ']} | "
          f"{summary['analysis_trials']} | {summary['half_written_outputs']} | "
          f"{summary['analysis_reruns_differ']} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"summary": summary, "trials": trials,
                                     "analyses": analyses}, indent=1))
    print(f"wrote {args.json}")
    bad = (summary["corrupt_stores"] + summary["unresumable"] + summary["resumed_runs_differ"]
           + summary["half_written_outputs"] + summary["analysis_reruns_differ"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
