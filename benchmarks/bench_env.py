"""Microseconds per control step of the batched swing-up simulator.

Run: ``python benchmarks/bench_env.py [--json PATH] [--threads N] [--steps S] [--repeats R]``.
Two scenarios, each replaying the same pre-generated actions several times after a warm-up and
keeping the best repeat:

- ``random``: actions uniform over -1, 0, +1 from the start state, for 1, 30 and 1000 carts;
- ``contact``: 30 carts from random states pushed always into the right wall. After the
  warm-up (200 steps) they rest against it, bouncing a little every internal RK4 step, so
  nearly every internal step takes the wall-collision path; each repeat restarts from the
  state saved after the warm-up. This is what Q-learning agents often do in training.

The goal is at most 250 us per control step for 30 carts (one training step of a 30-seed
lockstep run) in both scenarios. The first call in a process compiles the numba kernel (or
loads it from numba's cache); its time is reported separately and excluded from the rest.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import torch

from agents.tasks.swingup import SwingUpBatch, SwingUpPhysics

GOAL_CARTS = 30
GOAL_US = 250.0
CONTACT_WARMUP = 200
DEFAULT_JSON = Path(__file__).parent / "results" / "bench_env.json"


def random_starts(n: int, seed: int) -> np.ndarray:
    """States ``[n, 4]`` anywhere on the track, moving at up to 2 m/s and 3 rad/s."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-3.0, 3.0, n),
        ],
        axis=1,
    )


@dataclass
class Scenario:
    """A simulation warmed up for one scenario, and the actions each timed pass replays."""

    name: str
    simulation: SwingUpBatch
    actions: torch.Tensor
    saved: dict

    def restart(self) -> None:
        """Back to where every timed pass starts (the start state, or the state after the
        contact warm-up)."""
        if self.name == "random":
            self.simulation.reset()
        else:
            self.simulation.set_state_dict(self.saved)

    def seconds_per_step(self) -> float:
        """One timed pass over the actions, from the restart point."""
        self.restart()
        start = time.perf_counter()
        for a in self.actions:
            self.simulation.step(a)
        return (time.perf_counter() - start) / len(self.actions)

    def carts_on_a_wall(self) -> int:
        """Carts within 1 mm of a wall now (all of them after a contact pass)."""
        limit = self.simulation.physics.x_limit
        return int((self.simulation.state[:, 0].abs() > limit - 1e-3).sum())


def scenario(name: str, n: int, steps: int, physics: SwingUpPhysics, seed: int = 0) -> Scenario:
    """``n`` carts under ``physics``: ``random`` actions from the start state, or ``contact``
    (pushed right from random states, warmed up until they rest on the wall)."""
    simulation = SwingUpBatch(n, physics)
    if name == "random":
        generator = torch.Generator().manual_seed(seed)
        actions = torch.randint(-1, 2, (steps, n), generator=generator).to(torch.float64)
        warmup = actions[: min(steps, 100)]
    elif name == "contact":
        actions = torch.ones(steps, n, dtype=torch.float64)
        warmup = torch.ones(CONTACT_WARMUP, n, dtype=torch.float64)
        simulation.reset(random_starts(n, seed))
    else:
        raise ValueError(f"unknown scenario {name!r}")
    for a in warmup:
        simulation.step(a)
    return Scenario(name, simulation, actions, simulation.get_state_dict())


def time_steps(
    name: str, n: int, steps: int, repeats: int, seed: int = 0,
    physics: SwingUpPhysics | None = None,
) -> dict[str, float | int | str]:
    """Best-of-``repeats`` microseconds per step of ``n`` carts over ``steps`` steps."""
    case = scenario(name, n, steps, physics or SwingUpPhysics(), seed)
    times = [case.seconds_per_step() for _ in range(repeats)]
    best = min(times)
    return {
        "scenario": name,
        "n": n,
        "us_per_step": best * 1e6,
        "median_us_per_step": float(np.median(times)) * 1e6,
        "cart_steps_per_s": n / best,
        "carts_on_a_wall_at_the_end": case.carts_on_a_wall(),
        "steps": steps,
        "repeats": repeats,
    }


def first_call_ms(physics: SwingUpPhysics) -> float:
    """Milliseconds of the first step in this process: compiling, or loading numba's cache."""
    simulation = SwingUpBatch(1, physics)
    start = time.perf_counter()
    simulation.step([0.0])
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON, help="where to write results")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument("--steps", type=int, default=2000, help="control steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the best is kept")
    parser.add_argument("--physics-version", type=int, choices=(1, 2), default=None,
                        help="SwingUpPhysics.version (default: SwingUpPhysics's, 2)")
    args = parser.parse_args()

    # The simulator's arithmetic is a single-threaded numba kernel; torch only wraps inputs and
    # outputs. One thread keeps the measurement honest for runs that give each seed its core.
    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")
    physics = (SwingUpPhysics() if args.physics_version is None
               else SwingUpPhysics(version=args.physics_version))
    print(f"physics version {physics.version}")
    print(
        f"integrator: RK4, {physics.integrator_steps} step(s) per sub-step "
        f"(h = {physics.integrator_dt:.5f} s), {physics.substeps} sub-steps per control step; "
        f"compiled with numba {numba.__version__}"
    )
    first = first_call_ms(physics)
    print(f"first step in this process (compile or cache load): {first:.0f} ms")

    cases = [("random", 1), ("random", GOAL_CARTS), ("random", 1000), ("contact", GOAL_CARTS)]
    rows = [time_steps(name, n, args.steps, args.repeats, physics=physics) for name, n in cases]
    print(
        f"{'scenario':>8} {'n':>6} {'us/step':>10} {'median':>10} {'cart-steps/s':>14} "
        f"{'on wall':>8}  goal"
    )
    for row in rows:
        goal = ""
        if row["n"] == GOAL_CARTS:
            met = "met" if row["us_per_step"] <= GOAL_US else "MISSED"
            goal = f"<= {GOAL_US:.0f} us: {met}"
        print(
            f"{row['scenario']:>8} {row['n']:>6} {row['us_per_step']:>10.1f} "
            f"{row['median_us_per_step']:>10.1f} {row['cart_steps_per_s']:>14.0f} "
            f"{row['carts_on_a_wall_at_the_end']:>8}  {goal}"
        )

    result = {
        "benchmark": "SwingUpBatch.step: random actions, and 30 carts pushed into the right wall",
        "threads": torch.get_num_threads(),
        "integrator_steps": physics.integrator_steps,
        "first_call_ms": first,
        "goal": {"n": GOAL_CARTS, "us_per_step": GOAL_US},
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "numpy": np.__version__,
            "numba": numba.__version__,
            "torch": torch.__version__,
        },
        "results": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
