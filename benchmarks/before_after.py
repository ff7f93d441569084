"""The benchmarks of two source trees side by side: a redesign must not be slower.

Runs each benchmark script of an old tree (e.g. a ``git worktree`` of the commit before a
change) and of this tree alternately, ``--rounds`` times each (old, new, old, new, ...), so
that both see the same load of this shared machine, keeps each side's best round per metric,
and prints one table of the headline numbers with the ratio new / old::

    git worktree add /tmp/old <commit before the change>
    python benchmarks/before_after.py --old /tmp/old [--rounds 2] [--only env scg ...]

Every benchmark runs as its own process with its own thread setting (the scripts'
``--threads``; printed in the table); the scripts' quick settings are used, so one round of
all five takes a few minutes. ``bench_movie`` needs a trained run (``--movie-run``; any
complete swing-up run: it is read, never written). Results go to
``benchmarks/results/before_after.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Metric:
    name: str
    unit: str
    higher_is_better: bool
    read: Callable[[dict], float]


def _env_row(scenario: str, n: int) -> Callable[[dict], float]:
    def read(result: dict) -> float:
        return next(r["us_per_step"] for r in result["results"]
                    if r["scenario"] == scenario and r["n"] == n)
    return read


BENCHMARKS: dict[str, tuple[list[str], list[Metric]]] = {
    "env": (["bench_env.py", "--threads", "1", "--steps", "1000", "--repeats", "3"], [
        Metric("random, 30 carts", "us/step", False, _env_row("random", 30)),
        Metric("contact, 30 carts", "us/step", False, _env_row("contact", 30)),
    ]),
    "scg": (["bench_scg.py", "--threads", "2", "--iterations", "4", "--repeats", "2",
             "--loop-sample", "10"], [
        Metric("batched SCG iteration, 1500 nets", "ms", False,
               lambda r: r["ms_per_iteration"]["batched"]),
    ]),
    "train": (["bench_train.py", "--threads", "1", "--episodes", "1"], [
        Metric("lockstep agent-steps/s per seed (N_e=20, R=30)", "steps/s", True,
               lambda r: r["lockstep_agent_steps_per_s"]),
        Metric("single-seed agent-steps/s (N_e=20, R=1)", "steps/s", True,
               lambda r: r["single_seed_agent_steps_per_s"]),
    ]),
    "analysis": (["bench_analysis.py", "--threads", "2", "--updates", "300", "--members", "50",
                  "--naive-updates", "2"], [
        Metric("q_values evaluations/s", "evals/s", True,
               lambda r: r["q_values_evaluations_per_second"]),
        Metric("q_values peak memory", "MiB", False, lambda r: r["peak_mib"]),
    ]),
    "movie": (["bench_movie.py", "--threads", "2", "--frames", "40", "--sample-frames", "1"], [
        Metric("slice kernel, 40 frames", "s", False,
               lambda r: next(v for k, v in r["seconds"].items() if k.endswith("kernel"))),
        Metric("whole movie, 40 frames", "s", False,
               lambda r: next(v for k, v in r["seconds"].items() if k.startswith("whole"))),
    ]),
}


NEW_ONLY = {"env": ["--physics-version", "1"], "train": ["--physics-version", "1"]}
"""Options only the new tree knows, to measure the same work on both sides: the simulator and
training with physics version 1 (the old tree's; bench_contact.py compares the versions)."""


def run_once(tree: Path, args: list[str], extra: list[str]) -> tuple[dict | None, str]:
    """One benchmark process in ``tree``; its JSON result (None on failure) and stderr tail."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
        command = [sys.executable, str(tree / "benchmarks" / args[0]), *args[1:], *extra,
                   "--json", str(out)]
        done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
        if done.returncode != 0 or not out.exists():
            lines = (done.stderr or done.stdout or "no output").strip().splitlines()
            return None, lines[-1] if lines else f"exit {done.returncode}"
        return json.loads(out.read_text()), ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="the old source tree")
    parser.add_argument("--rounds", type=int, default=2, help="rounds per side (best kept)")
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), default=None)
    parser.add_argument("--movie-run", type=Path, default=None,
                        help="a complete swing-up run for bench_movie (skipped without one)")
    parser.add_argument("--json", type=Path, default=HERE / "benchmarks/results/before_after.json")
    args = parser.parse_args()
    trees = {"old": args.old.resolve(), "new": HERE}
    names = args.only or list(BENCHMARKS)
    if "movie" in names and args.movie_run is None:
        print("bench_movie skipped: give --movie-run RUN", file=sys.stderr)
        names = [n for n in names if n != "movie"]
    best: dict[tuple[str, str, str], float] = {}
    failures: dict[tuple[str, str], str] = {}
    started = time.perf_counter()
    for name in names:
        script, metrics = BENCHMARKS[name]
        extra = ["--run", str(args.movie_run.resolve())] if name == "movie" else []
        for _ in range(args.rounds):
            for side, tree in trees.items():
                more = NEW_ONLY.get(name, []) if side == "new" else []
                result, why = run_once(tree, script, extra + more)
                if result is None:
                    failures[(name, side)] = why
                    continue
                for metric in metrics:
                    key = (name, metric.name, side)
                    try:
                        value = metric.read(result)
                    except (KeyError, StopIteration, TypeError) as error:
                        failures[(name, side)] = f"no {metric.name!r} in its JSON ({error!r})"
                        continue
                    keep = max if metric.higher_is_better else min
                    best[key] = keep(best.get(key, value), value)
        print(f"  {name}: done ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    rows = []
    for name in names:
        threads = BENCHMARKS[name][0][BENCHMARKS[name][0].index("--threads") + 1]
        for metric in BENCHMARKS[name][1]:
            old = best.get((name, metric.name, "old"))
            new = best.get((name, metric.name, "new"))
            ratio = new / old if old and new else None
            rows.append({"benchmark": name, "metric": metric.name, "unit": metric.unit,
                         "threads": int(threads), "old": old, "new": new,
                         "new_over_old": ratio, "higher_is_better": metric.higher_is_better})
    print("| benchmark | metric | threads | old | new | new/old |\n| --- | --- | --- | --- | --- "
          "| --- |")
    def fmt(value: float | None, unit: str) -> str:
        return "failed" if value is None else f"{value:.4g} {unit}"

    for r in rows:
        ratio = "" if r["new_over_old"] is None else f"{r['new_over_old']:.2f}"
        print(f"| {r['benchmark']} | {r['metric']} | {r['threads']} | {fmt(r['old'], r['unit'])} | "
              f"{fmt(r['new'], r['unit'])} | {ratio} |")
    for (name, side), why in failures.items():
        print(f"{name} failed on the {side} tree: {why}", file=sys.stderr)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"old": str(trees["old"]), "rounds": args.rounds,
                                     "rows": rows}, indent=2) + "\n")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
