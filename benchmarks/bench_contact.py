"""Resting contact at the walls: accuracy against a fine-step reference and cost, versions 1 and 2.

Run: ``python benchmarks/bench_contact.py [--json PATH] [--threads N] [--steps S] [--repeats R]``
(about half a minute on a 2-core machine). Writes ``benchmarks/results/bench_contact.json``.

Accuracy. The reference is the same physics (same version) with 100 times more RK4 steps per
sub-step (``integrator_steps`` 2 -> 200, h = 1/60 s -> 1/6000 s). Departures are absolute, per
state variable (x m, x_dot m/s, theta rad, theta_dot rad/s):

- ``scripted``: one cart from x = 1.5 m at rest, pole hanging, pushed right for 100 control
  steps (it hits the wall at step ~20, bounces lower and lower, then rests on it while the pole
  swings), then left for 30 (release), then 20 without a push. Whole trajectory against the
  whole reference trajectory (global error).
- ``random``: 30 carts x 1000 steps of a fixed-seed random policy biased towards the right wall
  (P(+1) = 0.6, P(0) = P(-1) = 0.2) from the start state. Chaotic swinging makes whole
  trajectories of different step sizes part within some hundred steps whatever the wall model,
  so here each control step is compared with one reference step from the same state (local
  error), and the scripted episode gives the global error.
- ``free``: the friction/integration error: walls out of reach, 30 carts x 300 steps of
  uniform random pushes, local error, with and without friction.

"pinned" steps: those whose end state is held on a wall (``x = +-x_limit``, ``x_dot = 0``
exactly) in the fine-step version-2 reference from the same state (the same trajectory, for
the scripted episode); ``pinned_max_abs_x_dot`` is the largest abs(x_dot) of the simulation
there and ``==0`` the fraction where it is exactly 0. (Version 2 at the default step can still
be finishing a last tiny bounce, below the settle speed, where the reference has settled.)

Cost: microseconds per ``SwingUpBatch.step`` of 30 carts in the ``random`` and ``contact``
scenarios of ``benchmarks/bench_env.py`` (same set-up: actions pre-generated, best of the
repeats), version 1 and version 2 interleaved in one process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path

import numba
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_env import scenario  # noqa: E402

from agents.tasks.swingup import SwingUpBatch, SwingUpPhysics  # noqa: E402
from agents.tasks.swingup.batch import START_STATE  # noqa: E402
from agents.tasks.swingup.physics import Dynamics  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "bench_contact.json"
FINE = 100  # reference: this many times more RK4 steps
CARTS = 30
GOAL_US = 250.0
VARIABLES = ("x", "x_dot", "theta", "theta_dot")


def fine(physics: SwingUpPhysics) -> SwingUpPhysics:
    return dataclasses.replace(physics, integrator_steps=physics.integrator_steps * FINE)


def angle_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


def departures(sim: np.ndarray, ref: np.ndarray) -> dict[str, dict[str, float]]:
    """Max and mean absolute difference per variable of states ``[..., 4]``."""
    out = {}
    for i, name in enumerate(VARIABLES):
        d = (
            angle_difference(sim[..., i], ref[..., i])
            if i == 2
            else np.abs(sim[..., i] - ref[..., i])
        )
        out[name] = {"max": float(d.max()), "mean": float(d.mean())}
    return out


def wall_stats(sim: np.ndarray, truth: np.ndarray, limit: float) -> dict[str, float | int]:
    """``abs(x_dot)`` of ``sim`` where the fine version-2 ``truth`` is held on a wall."""
    pinned = (np.abs(truth[..., 0]) == limit) & (truth[..., 1] == 0.0)
    v = np.abs(sim[..., 1][pinned])
    return {
        "pinned_steps": int(pinned.sum()),
        "pinned_max_abs_x_dot": float(v.max()) if v.size else 0.0,
        "pinned_mean_abs_x_dot": float(v.mean()) if v.size else 0.0,
        "pinned_fraction_x_dot_exactly_0": float((v == 0.0).mean()) if v.size else 1.0,
    }


def trajectory(physics: SwingUpPhysics, start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """States ``[steps + 1, n, 4]`` (theta unwrapped) under ``actions`` ``[steps, n]``."""
    dynamics = Dynamics(physics)
    s = np.ascontiguousarray(start.T, dtype=np.float64)
    out = [s.T.copy()]
    for a in actions:
        s = dynamics.integrate(s, dynamics.generalized_force(a))
        out.append(s.T.copy())
    return np.array(out)


def scripted(version: int) -> dict:
    physics = SwingUpPhysics(version=version)
    start = np.array([[1.5, 0.0, math.pi, 0.0]])
    actions = np.concatenate([np.ones(100), -np.ones(30), np.zeros(20)])[:, None]
    sim = trajectory(physics, start, actions)
    ref = trajectory(fine(physics), start, actions)
    truth = ref if version == 2 else trajectory(fine(SwingUpPhysics()), start, actions)
    return {
        "departure": departures(sim, ref),
        "departure_while_pushed_into_wall": departures(sim[:101], ref[:101]),
        **wall_stats(sim, truth, physics.x_limit),
    }


def local_errors(
    physics: SwingUpPhysics, start: np.ndarray, actions: np.ndarray, with_pinned: bool = True
) -> dict:
    """Run ``actions``; at every step compare with one reference step from the same state."""
    dynamics, reference = Dynamics(physics), Dynamics(fine(physics))
    pinned = Dynamics(fine(dataclasses.replace(physics, version=2)))
    s = np.ascontiguousarray(start.T, dtype=np.float64)
    sims, refs, truths = [], [], []
    for a in actions:
        push = dynamics.generalized_force(a)
        new = dynamics.integrate(s, push)
        refs.append(reference.integrate(s, push).T)
        if with_pinned:
            truths.append(pinned.integrate(s, push).T if physics.version == 1 else refs[-1])
        sims.append(new.T)
        s = new
    sims, refs = np.array(sims), np.array(refs)
    if not with_pinned:
        return {"departure": departures(sims, refs)}
    stats = wall_stats(sims, np.array(truths), physics.x_limit)
    return {"departure": departures(sims, refs), **stats}


def random_policy(version: int, steps: int = 1000, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    actions = rng.choice([-1.0, 0.0, 1.0], p=[0.2, 0.2, 0.6], size=(steps, CARTS))
    start = np.tile(np.array(START_STATE), (CARTS, 1))
    return local_errors(SwingUpPhysics(version=version), start, actions)


def free_flight(version: int, friction: float, steps: int = 300, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    start = np.stack(
        [
            np.zeros(CARTS),
            rng.uniform(-0.3, 0.3, CARTS),
            rng.uniform(-np.pi, np.pi, CARTS),
            rng.uniform(-2.0, 2.0, CARTS),
        ],
        axis=1,
    )
    actions = rng.integers(-1, 2, size=(steps, CARTS)).astype(np.float64)
    physics = SwingUpPhysics(version=version, wall_x=1e4, cart_friction=friction)
    return local_errors(physics, start, actions, with_pinned=False)["departure"]


def timing(steps: int, repeats: int) -> list[dict]:
    """bench_env's ``random`` and ``contact`` scenarios for 30 carts, v1 and v2 interleaved."""
    cases = [(name, version, scenario(name, CARTS, steps, SwingUpPhysics(version=version)))
             for name in ("random", "contact") for version in (1, 2)]
    times: dict[tuple[str, int], list[float]] = {(n, v): [] for n, v, _ in cases}
    for _ in range(repeats):
        for name, version, case in cases:
            times[(name, version)].append(case.seconds_per_step())
    return [{"scenario": name, "version": version, "n": CARTS,
             "us_per_step": min(times[(name, version)]) * 1e6,
             "median_us_per_step": float(np.median(times[(name, version)])) * 1e6,
             "carts_on_a_wall_at_the_end": case.carts_on_a_wall()}
            for name, version, case in cases]


def print_departures(label: str, result: dict) -> None:
    d = result["departure"] if "departure" in result else result
    cells = "  ".join(f"{d[v]['max']:9.2e} {d[v]['mean']:9.2e}" for v in VARIABLES)
    extra = ""
    if "pinned_max_abs_x_dot" in result:
        extra = (
            f"  {result['pinned_steps']:7d} {result['pinned_max_abs_x_dot']:9.2e}"
            f" {result['pinned_fraction_x_dot_exactly_0']:7.3f}"
        )
    print(f"{label:<26} {cells}{extra}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--threads", type=int, default=1, help="torch and numba threads")
    parser.add_argument("--steps", type=int, default=2000, help="control steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    # The kernels are serial numba code; torch only wraps inputs and outputs.
    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    print(f"torch threads: {torch.get_num_threads()}, numba threads: {numba.get_num_threads()}")
    start = time.perf_counter()
    SwingUpBatch(1, SwingUpPhysics(version=1)).step([1.0])
    SwingUpBatch(1, SwingUpPhysics(version=2)).step([1.0])
    print(f"first steps (compile or cache load): {(time.perf_counter() - start) * 1e3:.0f} ms")

    accuracy: dict[str, dict] = {}
    for version in (1, 2):
        accuracy[f"scripted_v{version}"] = scripted(version)
        accuracy[f"random_v{version}"] = random_policy(version)
        for friction in (0.001, 0.0):
            accuracy[f"free_friction{friction:g}_v{version}"] = free_flight(version, friction)

    header = "  ".join(f"{v + ' max':>9} {'mean':>9}" for v in VARIABLES)
    print(f"\ndeparture from the reference ({FINE}x smaller RK4 step)")
    print(f"{'case':<26} {header}  {'pinned':>7} {'max|xdot|':>9} {'==0':>7}")
    for version in (1, 2):
        print_departures(f"scripted (global) v{version}", accuracy[f"scripted_v{version}"])
    for version in (1, 2):
        print_departures(f"random (per step) v{version}", accuracy[f"random_v{version}"])
    for friction in (0.001, 0.0):
        for version in (1, 2):
            print_departures(
                f"free mu={friction:g} (per step) v{version}",
                accuracy[f"free_friction{friction:g}_v{version}"],
            )

    rows = timing(args.steps, args.repeats)
    print(f"\nus per control step, {CARTS} carts (best of {args.repeats} x {args.steps} steps)")
    print(f"{'scenario':>8} {'version':>7} {'us/step':>9} {'median':>9} {'on wall':>8}  goal")
    for row in rows:
        met = "met" if row["us_per_step"] <= GOAL_US else "MISSED"
        print(
            f"{row['scenario']:>8} {row['version']:>7} {row['us_per_step']:>9.1f} "
            f"{row['median_us_per_step']:>9.1f} {row['carts_on_a_wall_at_the_end']:>8}  "
            f"<= {GOAL_US:.0f} us: {met}"
        )

    result = {
        "benchmark": "resting contact: departure from a 100x finer step, and us per step, v1 vs v2",
        "threads": {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()},
        "reference": f"same physics, integrator_steps x {FINE}",
        "accuracy": accuracy,
        "timing": rows,
        "goal_us_per_step": GOAL_US,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "numpy": np.__version__,
            "numba": numba.__version__,
            "torch": torch.__version__,
        },
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
