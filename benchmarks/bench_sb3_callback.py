"""The cost of recording a Stable-Baselines3 DQN run with ``agents.sb3.RecordRun``.

SB3's DQN on CartPole-v1 with its defaults (``MlpPolicy``: a 64-64 ReLU network, 4 610
parameters; one gradient step every 4 env steps after 100 warm-up steps), trained for
``--steps`` env steps from the same seed:

* ``plain``: ``model.learn(steps)``, no callback;
* ``every``: with ``RecordRun(weights="every")``: the weights after every gradient step, every
  transition, a training record per episode, a flush every 10 000 steps (evaluations off, as
  they are a cost of their own: ``--evaluate`` adds them every 5 000 steps);
* ``probe``: with ``RecordRun(weights="probe")``: the greedy action on the 32 x 32 probe grid
  after every gradient step and the weights every 1000.

The variants run interleaved, repetition by repetition (the order rotating), each a fresh
model writing a fresh folder (replacing an old run would add the time of deleting it). The
table gives the medians of the wall time of ``learn``, env steps/s and the overhead against
``plain`` (goal for ``every``: under 20%), the same for the process's CPU time (every thread
of it, zarr's writers too: steadier than wall time on a shared machine), the best (lowest)
CPU time of the repetitions (the least disturbed by other processes) and the run's size on
disk. ``torch`` runs on ``--threads`` threads (1 by default: the network is too small for a
second one), which the output states.

    python benchmarks/bench_sb3_callback.py [--steps 20000] [--repeats 5] [--threads 1]
        [--evaluate] [--json benchmarks/results/bench_sb3_callback.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

VARIANTS = ("plain", "every", "probe")
GOAL = 0.20


def one_run(variant: str, steps: int, out: Path, evaluate: bool) -> tuple[float, float, int]:
    """Wall seconds and CPU seconds of ``learn``, and the bytes written, for one fresh model
    of ``variant``."""
    from stable_baselines3 import DQN

    from agents.sb3 import RecordRun

    model = DQN("MlpPolicy", "CartPole-v1", seed=0)
    callback = None
    if variant != "plain":
        callback = RecordRun(out, weights=variant, evaluation_every=5000 if evaluate else 0)
    gc.collect()
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(steps, callback=callback)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    written = 0
    if callback is not None:
        written = sum(p.stat().st_size for p in callback.path.rglob("*") if p.is_file())
    return seconds, cpu, written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--evaluate", action="store_true",
                        help="the recorded variants also evaluate every 5000 steps")
    parser.add_argument("--json", default=str(Path(__file__).parent / "results"
                                              / "bench_sb3_callback.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import stable_baselines3

    print(f"SB3 {stable_baselines3.__version__} DQN MlpPolicy (64-64) on CartPole-v1, "
          f"{args.steps} steps, {args.repeats} interleaved repetitions, "
          f"torch.set_num_threads({args.threads}), evaluations "
          f"{'every 5000 steps' if args.evaluate else 'off'}")
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    cpus: dict[str, list[float]] = {v: [] for v in VARIANTS}
    sizes: dict[str, int] = {}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        one_run("every", 500, Path(tmp) / "warm-up", False)  # imports, caches
        for rep in range(args.repeats):
            order = VARIANTS[rep % len(VARIANTS):] + VARIANTS[:rep % len(VARIANTS)]
            for variant in order:
                seconds, cpu, written = one_run(variant, args.steps,
                                                Path(tmp) / f"{variant}-{rep}", args.evaluate)
                times[variant].append(seconds)
                cpus[variant].append(cpu)
                sizes[variant] = written
                load.append(os.getloadavg()[0])
                print(f"  repetition {rep + 1} {variant:5s} {seconds:7.2f} s wall "
                      f"{cpu:7.2f} s CPU", flush=True)
    base = statistics.median(times["plain"])
    base_cpu = statistics.median(cpus["plain"])
    rows = []
    best, best_cpu = min(times["plain"]), min(cpus["plain"])
    print(f"\n{'variant':8s} {'wall s':>8s} {'steps/s':>8s} {'overhead':>9s} {'CPU s':>8s} "
          f"{'overhead':>9s} {'best CPU':>9s} {'overhead':>9s} {'on disk':>10s}")
    for variant in VARIANTS:
        median, cpu = statistics.median(times[variant]), statistics.median(cpus[variant])
        overhead, cpu_overhead = median / base - 1, cpu / base_cpu - 1
        low = min(cpus[variant])
        rows.append({"variant": variant, "seconds": times[variant],
                     "cpu_seconds": cpus[variant], "median_seconds": median,
                     "median_cpu_seconds": cpu, "steps_per_second": args.steps / median,
                     "overhead": overhead, "cpu_overhead": cpu_overhead,
                     "best_seconds": min(times[variant]), "best_cpu_seconds": low,
                     "best_overhead": min(times[variant]) / best - 1,
                     "best_cpu_overhead": low / best_cpu - 1, "bytes": sizes[variant]})
        print(f"{variant:8s} {median:8.2f} {args.steps / median:8.0f} {overhead:+9.1%} "
              f"{cpu:8.2f} {cpu_overhead:+9.1%} {low:9.2f} {low / best_cpu - 1:+9.1%} "
              f"{sizes[variant] / 1e6:8.1f} MB")
    every = next(r for r in rows if r["variant"] == "every")
    print(f"\nmedians of {args.repeats}; load average during the runs {min(load):.1f}.."
          f"{max(load):.1f} on {os.cpu_count()} cores (wall time on a shared machine is noisy; "
          "CPU time counts this process's own work)")
    for what, key in (("median wall time", "overhead"), ("median CPU time", "cpu_overhead"),
                      ("best CPU time", "best_cpu_overhead")):
        verdict = "met" if every[key] < GOAL else "NOT met"
        print(f"goal: weights every gradient step under {GOAL:.0%} overhead ({what}): "
              f"{verdict} ({every[key]:+.1%})")
    result = {"benchmark": "bench_sb3_callback", "env": "CartPole-v1", "algorithm": "DQN",
              "policy": "MlpPolicy 64-64", "steps": args.steps, "repeats": args.repeats,
              "threads": args.threads, "evaluate": args.evaluate,
              "sb3_version": stable_baselines3.__version__, "torch": torch.__version__,
              "platform": platform.platform(), "processor": platform.processor(),
              "cpu_count": os.cpu_count(), "load_average": load, "goal_overhead": GOAL,
              "goal_met_wall": every["overhead"] < GOAL,
              "goal_met_cpu": every["cpu_overhead"] < GOAL,
              "goal_met_best_cpu": every["best_cpu_overhead"] < GOAL, "rows": rows,
              "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
