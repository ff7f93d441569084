"""Time a 120-frame movie of an N_e = 20 run (Figure 9), and its change maps three ways.

On a real run (default ``runs/repro/swingup-crowdq-e20-s3``, 3e5 steps: its ``solved`` window
holds about 1000 updates), every frame needs the decision-change counts over the slice through
the agent's state: frames x updates x members x actions x cells Q evaluations. Measured side by
side in this process, on the same frames:

* kernel: :func:`volatility.slice_change_fraction` (the compiled fused kernel, all frames in
  one pass per chunk of updates), for all frames;
* torch, batched: the same function on its general torch path (all frames' states at once);
* analysis loop: per frame, ``q_values`` on that frame's slice + ``ensemble_decision`` +
  ``change_fraction`` (what a user would write with the analysis API);
* the whole movie (rollout, maps, drawing, H.264 encoding) end to end: ``volatility.movie``.

The two slower ways are timed on a few frames and scaled to all of them (they are linear in the
number of frames). Goal: the whole movie in under 60 s at the default resolution.

    python benchmarks/bench_movie.py [--run PATH] [--frames 120] [--grid N] [--threads 2]
                                     [--sample-frames 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import volatility as vol

GOAL_SECONDS = 60.0
DEFAULT_RUN = Path("runs/repro/swingup-crowdq-e20-s3")
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_movie.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=DEFAULT_RUN)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--grid", type=int, default=32, help="points per slice axis (default "
                        "32, the movie's default)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sample-frames", type=int, default=3)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    if not (args.run / "run.json").is_file():
        sys.exit(f"bench_movie: {args.run} is not a run; make one with `volatility train "
                 "swingup --ensemble-size 20 --seeds 3 --steps 300000 --out runs/repro` or "
                 "give --run")
    torch.set_num_threads(args.threads)
    run = vol.open_run(args.run)
    grid = vol.StateGrid.parse(f"theta=-pi:pi:{args.grid},theta_dot=-10:10:{args.grid}")
    window = vol.select_window(run, "solved")

    started = time.perf_counter()
    path = vol.trajectory(run, steps=args.frames - 1)
    rollout = time.perf_counter() - started
    states = np.stack([path[v].values for v in run.state_variables], axis=-1)
    sample = states[:: max(1, len(states) // args.sample_frames)][: args.sample_frames]

    started = time.perf_counter()
    maps = vol.slice_change_fraction(run, states, grid, "solved", threads=args.threads)
    kernel = time.perf_counter() - started

    started = time.perf_counter()
    general = vol.slice_change_fraction(run, sample, grid, "solved", threads=args.threads,
                                        fast=False)
    torch_batched = (time.perf_counter() - started) * len(states) / len(sample)

    started = time.perf_counter()
    loop_maps = []
    for state in sample:
        fixed = ",".join(f"{v}={float(x)!r}" for v, x in zip(run.state_variables, state)
                         if v not in grid.names)
        frame_grid = vol.StateGrid.parse(grid.spec, fixed)
        q = vol.q_values(run, frame_grid, updates=window, threads=args.threads)
        loop_maps.append(vol.change_fraction(vol.ensemble_decision(q)).values)
    loop = (time.perf_counter() - started) * len(states) / len(sample)

    index = [int(np.flatnonzero((states == s).all(axis=1))[0]) for s in sample]
    agree_general = float(np.mean(maps.values[index] == general.values))
    agree_loop = float(np.mean(maps.values[index] == np.stack(loop_maps)))

    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        info: dict = {}
        vol.movie(run, Path(folder) / "movie.mp4", steps=args.frames, grid=grid,
                  threads=args.threads, info=info)
        whole = time.perf_counter() - started
        size = (Path(folder) / "movie.mp4").stat().st_size

    cells = grid.shape[0] * grid.shape[1]
    evaluations = len(states) * len(window) * run.ensemble_size * len(run.actions) * cells
    rows = [
        ("rollout (greedy ensemble, 120 steps)", rollout, None),
        ("change maps: kernel", kernel, evaluations / kernel),
        ("change maps: torch, batched (scaled)", torch_batched, evaluations / torch_batched),
        ("change maps: analysis loop per frame (scaled)", loop, evaluations / loop),
        ("whole movie: rollout + maps + drawing + H.264", whole, None),
    ]
    print(f"bench_movie: {run.name}, N_e = {run.ensemble_size}, {len(states)} frames, "
          f"{args.grid} x {args.grid} slices, window 'solved' = {len(window)} updates, "
          f"torch/numba threads = {args.threads}")
    print(f"{'':48}{'seconds':>10}{'Q evals/s':>12}")
    for name, seconds, rate in rows:
        print(f"{name:48}{seconds:>10.1f}{(f'{rate:.3g}' if rate else ''):>12}")
    print(f"kernel vs torch batched: {torch_batched / kernel:.1f}x; vs the analysis loop: "
          f"{loop / kernel:.1f}x; identical cells: {agree_general:.4%} (torch), "
          f"{agree_loop:.4%} (loop)")
    verdict = "met" if whole < GOAL_SECONDS else "NOT met"
    print(f"goal: whole movie < {GOAL_SECONDS:.0f} s -> {verdict} ({whole:.1f} s; movie "
          f"{size / 1e6:.1f} MB)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({
        "run": run.name, "ensemble_size": run.ensemble_size, "frames": len(states),
        "grid": args.grid, "window_updates": len(window), "threads": args.threads,
        "q_evaluations": evaluations, "seconds": {name: s for name, s, _ in rows},
        "agreement": {"torch": agree_general, "loop": agree_loop},
        "goal_seconds": GOAL_SECONDS, "met": whole < GOAL_SECONDS, "bytes": size,
    }, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
