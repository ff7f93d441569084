"""Whole commands of two source trees side by side: training, analysis and movies of every kind.

    python benchmarks/same_bits_inputs.py /tmp/inputs --no-workers   # runs to analyse (once)
    python benchmarks/bench_commands.py --old /tmp/old --inputs /tmp/inputs [--rounds 3]

Each command runs as ``python -m volatility ...`` with ``PYTHONPATH`` the old tree, then this
tree, then the old again and so on (``--rounds`` times each), every time into a fresh output
folder, so both sides see the same load of this shared machine; each side's best wall time is
kept. One torch thread everywhere (``--threads 1``). The commands: ``volatility train`` of the
three algorithms (small budgets), ``volatility analyze --window all`` of the swing-up, pixel and
DDPG inputs (serially, and the swing-up with ``--workers 2``), and the swing-up and walker
movies. The inputs are only read. Prints a table with the ratio new / old (above 1: slower) and
writes ``benchmarks/results/bench_commands.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(HERE / "benchmarks"))
from same_bits_inputs import TRAIN  # noqa: E402  (the same small trainings)

ONE = ["--threads", "1", "--no-progress"]


def commands(inputs: Path) -> dict[str, list[str]]:
    """The benchmarked commands by name ({out}: a fresh output path)."""
    runs = inputs / "runs"
    crowd = sorted((runs / "swingup").glob("*e3-s1"))[0]
    walker = sorted((runs / "walker").glob("*"))[0]
    return {
        "train swingup (N_e 1 and 3, 2 seeds, 2000 steps)": ["train", *TRAIN["swingup"],
                                                             "--out", "{out}", *ONE],
        "train swingup-pixels (N_e 2, 2 seeds, 160 steps)": ["train", *TRAIN["pixels"],
                                                             "--out", "{out}", *ONE],
        "train ddpg Pendulum (N_e 2, 2 seeds, 1000 steps)": ["train", *TRAIN["ddpg"],
                                                             "--out", "{out}", *ONE],
        "analyze swingup (4 runs)": ["analyze", str(runs / "swingup"), "--window", "all",
                                     "--out", "{out}", *ONE],
        "analyze swingup --workers 2": ["analyze", str(runs / "swingup"), "--window", "all",
                                        "--workers", "2", "--out", "{out}", "--no-progress"],
        "analyze pixels (2 runs, records)": ["analyze", str(runs / "pixels"), "--window", "all",
                                             "--out", "{out}", *ONE],
        "analyze ddpg (2 runs)": ["analyze", str(runs / "ddpg"), "--window", "all", "--out",
                                  "{out}", *ONE],
        "movie swingup (40 steps)": ["movie", str(crowd), "--steps", "40", "--window", "all",
                                     "--width", "320", "--format", "gif", "--out",
                                     "{out}.gif", *ONE],
        "movie walker (30 steps)": ["movie", str(walker), "--steps", "30", "--width", "320",
                                    "--format", "gif", "--out", "{out}.gif", *ONE],
    }


def run_once(tree: Path, argv: list[str]) -> float | None:
    """Wall seconds of one command of ``tree`` (None when it fails)."""
    with tempfile.TemporaryDirectory() as tmp:
        args = [a.replace("{out}", str(Path(tmp) / "out")) for a in argv]
        env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "volatility", *args], env=env, cwd=tmp,
                              capture_output=True, text=True)
        took = time.perf_counter() - started
    if done.returncode != 0:
        print(f"  failed ({tree}): {(done.stderr or done.stdout).strip()[-300:]}")
        return None
    return took


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="the old source tree")
    parser.add_argument("--inputs", type=Path, required=True,
                        help="a benchmarks/same_bits_inputs.py output folder (read only)")
    parser.add_argument("--rounds", type=int, default=3, help="runs per side (best kept)")
    parser.add_argument("--only", nargs="+", default=None, help="names starting with these")
    parser.add_argument("--json", type=Path,
                        default=HERE / "benchmarks/results/bench_commands.json")
    args = parser.parse_args()
    if not (args.inputs / "runs").is_dir() or not (args.old / "volatility").is_dir():
        print("bench_commands: error: --inputs needs a runs/ folder and --old a source tree",
              file=sys.stderr)
        return 2
    table = commands(args.inputs)
    if args.only:
        table = {k: v for k, v in table.items() if any(k.startswith(o) for o in args.only)}
    rows = []
    print(f"threads: 1 per command; rounds: {args.rounds} per side, alternating; best kept")
    print(f"{'command':<52} {'old s':>7} {'new s':>7} {'new/old':>8}")
    for name, argv in table.items():
        best = {"old": None, "new": None}
        for _ in range(args.rounds):
            for side, tree in (("old", args.old), ("new", HERE)):
                took = run_once(tree, argv)
                if took is not None and (best[side] is None or took < best[side]):
                    best[side] = took
        ratio = best["new"] / best["old"] if best["old"] and best["new"] else None
        rows.append({"command": name, "old_s": best["old"], "new_s": best["new"],
                     "ratio": ratio})

        def fmt(x):
            return "failed" if x is None else f"{x:.2f}"

        print(f"{name:<52} {fmt(best['old']):>7} {fmt(best['new']):>7} {fmt(ratio):>8}",
              flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"threads": 1, "rounds": args.rounds, "old": str(args.old),
                                     "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
