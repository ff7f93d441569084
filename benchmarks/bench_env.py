"""Microseconds per control step of the batched swing-up simulator.

Run: ``python benchmarks/bench_env.py [--json PATH] [--threads N]``. For each batch size it
replays the same pre-generated random actions (uniform over -1, 0, +1) from the start state
several times after a warm-up, and keeps the best repeat. The goal is at most 250 us per
control step for 30 carts (one training step of a 30-seed lockstep run).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from agents.envs import SwingUpBatch, SwingUpPhysics

GOAL_CARTS = 30
GOAL_US = 250.0
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_env.json"


def time_steps(n: int, steps: int, repeats: int, seed: int = 0) -> dict[str, float]:
    """Best-of-``repeats`` microseconds per step of ``n`` carts over ``steps`` steps."""
    generator = torch.Generator().manual_seed(seed)
    actions = torch.randint(-1, 2, (steps, n), generator=generator).to(torch.float64)
    simulation = SwingUpBatch(n)
    for a in actions[: min(steps, 100)]:  # warm-up
        simulation.step(a)
    times = []
    for _ in range(repeats):
        simulation.reset()
        start = time.perf_counter()
        for a in actions:
            simulation.step(a)
        times.append((time.perf_counter() - start) / steps)
    best = min(times)
    return {
        "n": n,
        "us_per_step": best * 1e6,
        "median_us_per_step": float(np.median(times)) * 1e6,
        "cart_steps_per_s": n / best,
        "steps": steps,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON, help="where to write results")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument("--steps", type=int, default=2000, help="control steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the best is kept")
    args = parser.parse_args()

    # The simulator does its arithmetic in numpy; torch only wraps inputs and outputs. One
    # thread keeps the measurement honest for runs that give each seed its own core.
    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")
    physics = SwingUpPhysics()
    print(
        f"integrator: RK4, {physics.integrator_steps} step(s) per sub-step "
        f"(h = {physics.integrator_dt:.5f} s), {physics.substeps} sub-steps per control step"
    )

    rows = [time_steps(n, args.steps, args.repeats) for n in (1, GOAL_CARTS, 1000)]
    print(f"{'n':>6} {'us/step':>10} {'cart-steps/s':>14}  goal")
    for row in rows:
        goal = ""
        if row["n"] == GOAL_CARTS:
            met = "met" if row["us_per_step"] <= GOAL_US else "MISSED"
            goal = f"<= {GOAL_US:.0f} us: {met}"
        print(f"{row['n']:>6} {row['us_per_step']:>10.1f} {row['cart_steps_per_s']:>14.0f}  {goal}")

    result = {
        "benchmark": "SwingUpBatch.step, random actions",
        "threads": torch.get_num_threads(),
        "integrator_steps": physics.integrator_steps,
        "goal": {"n": GOAL_CARTS, "us_per_step": GOAL_US},
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "numpy": np.__version__,
            "torch": torch.__version__,
        },
        "results": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
