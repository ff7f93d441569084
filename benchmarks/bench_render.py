"""Frames per second of the batched grey-frame renderer (the pixel task's observations).

Run: ``python benchmarks/bench_render.py [--json PATH] [--threads N] [--device D]
[--seconds S] [--repeats R]``.

For each screen (64 x 24, the default, and 84 x 84) and batch size (1, 256, 4096), the same
random states (anywhere between the walls, any pole angle) are drawn by
:func:`agents.tasks.swingup.render_grey` repeatedly, after a warm-up call that also builds the
cached background; each repeat makes as many calls as fill about ``--seconds`` (judged from the
warm-up; at least one) and the best repeat is kept. The goal is at least 50,000 frames/s at
64 x 24 for batches of 4096 on 2 threads. On a machine shared with other work the numbers
drop (the median shows it): measure on an idle one.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from agents.tasks.swingup import Screen, SwingUpPhysics, render_grey

SIZES = ((64, 24), (84, 84))
BATCHES = (1, 256, 4096)
GOAL = {"size": "64x24", "batch": 4096, "frames_per_s": 50_000.0}
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_render.json"


def random_states(n: int, physics: SwingUpPhysics, seed: int = 0) -> torch.Tensor:
    """States ``[n, 4]`` float64: cart anywhere between the walls, pole at any angle."""
    rng = np.random.default_rng(seed)
    limit = physics.x_limit
    return torch.tensor(np.stack([rng.uniform(-limit, limit, n), rng.normal(0.0, 2.0, n),
                                  rng.uniform(-np.pi, np.pi, n), rng.normal(0.0, 5.0, n)], 1))


def time_render(size: tuple[int, int], batch: int, seconds: float, repeats: int,
                device: torch.device, physics: SwingUpPhysics) -> dict[str, float | int | str]:
    """Best-of-``repeats`` frames per second drawing ``batch`` states per call."""
    screen = Screen.fit(physics, *size)
    states = random_states(batch, physics).to(device)
    calls = 1

    def one_repeat() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(calls):
            render_grey(states, physics, screen)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    one_repeat()  # warm-up: the cached background, the allocator
    calls = max(1, round(seconds / one_repeat()))
    times = [one_repeat() for _ in range(repeats)]
    drawn = calls * batch
    return {
        "size": f"{size[0]}x{size[1]}",
        "batch": batch,
        "frames_per_s": drawn / min(times),
        "median_frames_per_s": drawn / float(np.median(times)),
        "us_per_call": min(times) / calls * 1e6,
        "frames_per_repeat": drawn,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON, help="where to write results")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--seconds", type=float, default=0.3,
                        help="about how long each repeat draws (default 0.3)")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the best is kept")
    args = parser.parse_args()

    # Two threads: what one training process gets on the 2-core machines the goal is set for.
    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")
    device = torch.device(args.device)
    print(f"device: {device}")
    physics = SwingUpPhysics(force=0.2)
    rows = [time_render(size, batch, args.seconds, args.repeats, device, physics)
            for size in SIZES for batch in BATCHES]
    print(f"{'screen':>7} {'batch':>6} {'frames/s':>10} {'median':>10} {'us/call':>10}  goal")
    for row in rows:
        goal = ""
        if row["size"] == GOAL["size"] and row["batch"] == GOAL["batch"]:
            met = "met" if row["frames_per_s"] >= GOAL["frames_per_s"] else "MISSED"
            goal = f">= {GOAL['frames_per_s']:.0f} frames/s: {met}"
        print(f"{row['size']:>7} {row['batch']:>6} {row['frames_per_s']:>10.0f} "
              f"{row['median_frames_per_s']:>10.0f} {row['us_per_call']:>10.1f}  {goal}")

    result = {
        "benchmark": "render_grey: frames/s of random states, best of the repeats",
        "threads": torch.get_num_threads(),
        "device": str(device),
        "goal": GOAL,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "numpy": np.__version__,
            "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        },
        "results": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
