"""Throughput of ``volatility.q_values`` against a naive loop, its floor, and its peak memory.

On a synthetic run in the documented format (default 1500 updates x 50 members, the paper's
swing-up network: 5 inputs, 20 tanh units, one output), Q is evaluated for every update, member
and action over a 128 x 128 grid of states, and reported as member-action-cell evaluations per
second:

* ``q_values``: the whole run, streamed a chunk of updates at a time (``iter_q_values``), in a
  fresh subprocess that also reports its peak resident memory (``ru_maxrss``);
* naive: one ``torch.nn.Sequential`` per member and update, loaded from the store and evaluated
  on the grid's states, timed on a sample of updates and scaled to the run;
* floor: every evaluation needs one tanh per hidden unit, so this machine's tanh rate
  (``torch.tanh`` with ``out=`` on a big preallocated float32 tensor) / 20 bounds it.

Goals: >= 20x the naive loop; >= 3e7 evaluations/s; peak memory < 2 GiB.

    python benchmarks/bench_analysis.py [--updates 1500] [--members 50] [--grid 128]
                                        [--threads 2] [--naive-updates 4] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import zarr

HIDDEN = 20
SCALES = (2.2, 6.0, math.pi, 14.0, 1.0)
ACTIONS = (-1.0, 0.0, 1.0)
GOALS = {"speedup": 20.0, "evaluations_per_second": 3e7, "peak_mib": 2048.0}
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_analysis.json"


def write_synthetic_run(path: Path, updates: int, members: int, seed: int = 0) -> Path:
    """A run directory in the documented format, written with zarr and json only.

    Weights start at torch's ``nn.Linear`` scale and drift by a small random walk, so decisions
    change from update to update as in training.
    """
    rng = np.random.default_rng(seed)
    layers = [(5, HIDDEN), (HIDDEN, 1)]
    group = zarr.open_group(path / "checkpoints.zarr", mode="w", zarr_format=3)
    for i, (fan_in, fan_out) in enumerate(layers):
        dims = (["input", "hidden0"], ["hidden0"]) if i == 0 else (["hidden0", "output"],
                                                                     ["output"])
        for kind, shape, names in (("w", (fan_in, fan_out), dims[0]), ("b", (fan_out,), dims[1])):
            bound = 1 / math.sqrt(fan_in)
            start = rng.uniform(-bound, bound, size=(1, members, *shape))
            walk = np.cumsum(rng.normal(0, 0.01, size=(updates, members, *shape)), axis=0)
            group.create_array(f"{kind}{i}", data=(start + walk).astype(np.float32),
                               chunks=(50, members, *shape),
                               dimension_names=["update", "member", *names],
                               attributes={"coordinates": "step episode replay"})
    update = np.arange(updates, dtype=np.int64)
    steps = ((update + 4) // 5) * 1000  # 5 replays per 1000-step episode
    for name, values in (("update", update), ("step", steps), ("episode", steps // 1000),
                         ("replay", (update - 1) % 5 + (update > 0))):
        group.create_array(name, data=values.astype(np.int64), dimension_names=["update"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # consolidated metadata: not in v3 spec
        zarr.consolidate_metadata(path / "checkpoints.zarr")
    names = ("x", "x_dot", "theta", "theta_dot", "action")
    meta = {
        "format": "crowd-volatility-run", "format_version": 1, "algorithm": "synthetic",
        "task": "swingup", "seed": seed, "ensemble_size": members, "status": "complete",
        "complete_updates": updates,
        "counts": {"updates": updates, "transitions": 0, "episodes": 0, "evaluations": 0,
                   "training_bytes": 0, "evaluation_bytes": 0, "flushes": 1},
        "config": {"solved_threshold": 1800.0},
        "network": {"kind": "mlp", "layers": [list(x) for x in layers], "activation": "tanh",
                    "parameter_names": ["w0", "b0", "w1", "b1"],
                    "inputs": [{"name": n, "scale": s} for n, s in zip(names, SCALES)],
                    "action_input": True, "actions": list(ACTIONS), "output": "q"},
        "environment": {"state_variables": list(names[:4])},
    }
    (path / "run.json").write_text(json.dumps(meta))
    return path


def tanh_rate(elements: int = 1 << 24, repeats: int = 5) -> float:
    """tanh evaluations per second on a big preallocated float32 tensor (best of ``repeats``)."""
    x = torch.empty(elements).uniform_(-3, 3)
    out = torch.empty_like(x)
    torch.tanh(x, out=out)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.tanh(x, out=out)
        best = min(best, time.perf_counter() - t0)
    return elements / best


def naive_seconds(run_dir: Path, grid_points: int, sample: list[int]) -> float:
    """Seconds of the naive loop over ``sample`` updates x every member."""
    import volatility as vol

    grid = vol.StateGrid({"theta": (-math.pi, math.pi, grid_points),
                          "theta_dot": (-10.0, 10.0, grid_points)})
    s = torch.tensor(grid.states().reshape(-1, 4), dtype=torch.float32) / torch.tensor(SCALES[:4])
    inputs = torch.cat([torch.cat([s, torch.full((len(s), 1), a)], -1) for a in ACTIONS])
    store = zarr.open_group(run_dir / "checkpoints.zarr", mode="r")
    t0 = time.perf_counter()
    with torch.no_grad():
        for u in sample:
            w0, b0, w1, b1 = (store[n][u] for n in ("w0", "b0", "w1", "b1"))
            for m in range(w0.shape[0]):
                net = torch.nn.Sequential(torch.nn.Linear(5, HIDDEN), torch.nn.Tanh(),
                                          torch.nn.Linear(HIDDEN, 1))
                net[0].weight.copy_(torch.from_numpy(w0[m].T))
                net[0].bias.copy_(torch.from_numpy(b0[m]))
                net[2].weight.copy_(torch.from_numpy(w1[m].T))
                net[2].bias.copy_(torch.from_numpy(b1[m]))
                net(inputs)
    return time.perf_counter() - t0


def child(run_dir: Path, grid_points: int, threads: int, device: str) -> None:
    """Evaluate the whole run with ``iter_q_values`` on ``device``; print seconds and peak
    memory as JSON."""
    torch.set_num_threads(threads)
    import volatility as vol

    run = vol.open_run(run_dir)
    grid = vol.StateGrid({"theta": (-math.pi, math.pi, grid_points),
                          "theta_dot": (-10.0, 10.0, grid_points)})
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    evaluations = 0
    for q in vol.iter_q_values(run, grid, device=device):
        evaluations += q.size
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    print(json.dumps({"seconds": seconds, "evaluations": evaluations,
                      "maxrss_before_mib": before / 1024, "maxrss_mib": after / 1024}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=1500)
    parser.add_argument("--members", type=int, default=50)
    parser.add_argument("--grid", type=int, default=128, help="points per grid axis")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--naive-updates", type=int, default=4,
                        help="updates the naive loop is timed on, then scaled (default 4)")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--device", default="cpu",
                        help="torch device of q_values (default cpu; cuda on a GPU)")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.grid, args.threads, args.device)
        return

    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()} (--threads)")
    cells = args.grid ** 2
    total = args.updates * args.members * len(ACTIONS) * cells
    print(f"synthetic run: {args.updates} updates x {args.members} members x {len(ACTIONS)} "
          f"actions x {args.grid}x{args.grid} cells = {total:.3g} evaluations")

    rate = tanh_rate()
    floor = rate / HIDDEN
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = write_synthetic_run(Path(tmp) / "synthetic-run", args.updates, args.members)
        sample = np.linspace(0, args.updates - 1, min(args.naive_updates, args.updates))
        sample = sorted({int(u) for u in sample})
        naive_sample = naive_seconds(run_dir, args.grid, sample)
        naive_rate = len(sample) * args.members * len(ACTIONS) * cells / naive_sample
        out = subprocess.run(
            [sys.executable, __file__, "--child", str(run_dir), "--grid", str(args.grid),
             "--threads", str(args.threads), "--device", args.device], capture_output=True,
            text=True, check=True)
        measured = json.loads(out.stdout.strip().splitlines()[-1])
    fast_rate = measured["evaluations"] / measured["seconds"]
    speedup = fast_rate / naive_rate
    result = {
        "threads": args.threads, "device": args.device, "updates": args.updates,
        "members": args.members,
        "grid": args.grid, "evaluations": total,
        "tanh_per_second": rate, "floor_evaluations_per_second": floor,
        "naive_sample_updates": len(sample), "naive_evaluations_per_second": naive_rate,
        "naive_seconds_projected": total / naive_rate,
        "q_values_seconds": measured["seconds"], "q_values_evaluations_per_second": fast_rate,
        "speedup_over_naive": speedup, "times_the_floor": floor / fast_rate,
        "peak_mib": measured["maxrss_mib"],
        "peak_mib_before_evaluation": measured["maxrss_before_mib"],
        "goals": GOALS,
    }
    rows = [
        ("tanh rate (torch.tanh out=, 2^24 float32)", f"{rate:.3g} /s", ""),
        (f"floor ({HIDDEN} tanh per evaluation)", f"{floor:.3g} eval/s", ""),
        (f"naive loop ({len(sample)} updates sampled)", f"{naive_rate:.3g} eval/s",
         f"{total / naive_rate:.0f} s projected"),
        ("q_values, whole run streamed", f"{fast_rate:.3g} eval/s",
         f"{measured['seconds']:.1f} s; goal >= {GOALS['evaluations_per_second']:.0e}"),
        ("speed-up over the naive loop", f"{speedup:.1f}x", f"goal >= {GOALS['speedup']:.0f}x"),
        ("distance from the floor", f"{floor / fast_rate:.2f}x slower", ""),
        ("peak memory (ru_maxrss, subprocess)", f"{measured['maxrss_mib']:.0f} MiB",
         f"{measured['maxrss_before_mib']:.0f} MiB before evaluating; goal < 2048 MiB"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"| {'measure':<{width}} | value | note |\n| {'-' * width} | --- | --- |")
    for name, value, note in rows:
        print(f"| {name:<{width}} | {value} | {note} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
