"""Training throughput of crowd-ensemble Q-learning, and the projected Figure-1 sweep.

Measured side by side in one process:

* agent-steps per second per seed (a seed's environment step plus its share of the acting,
  evaluation and updates) for N_e = 20 with R = 30 seeds in lockstep against R = 1;
* the episode time of every ensemble size of the sweep (1, 5, 10, 20, 50) with R = 30, for 5 and
  20 SCG iterations per replay, projected to the whole sweep (5 sizes x 30 seeds x 3e5 steps);
* the sweep's floor: its SCG iterations x the SCG floor (three tight forward passes of the same
  networks, as in ``bench_scg.py``) plus its simulator steps x the simulator's cost.

Goals: lockstep >= 10x the per-seed throughput of R = 1; the sweep within 2x of its floor, and
under 60 minutes with 5 SCG iterations per replay.

    python benchmarks/bench_train.py [--threads 1] [--episodes 2] [--device cpu] [--json PATH]

``--device cuda`` puts the networks, the replay and the updates on the GPU (the simulator stays
on the CPU); ``--quick`` measures only the lockstep episode time (for ``benchmarks/device.sh``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from bench_scg import floor_three_forwards

from agents.algorithms.crowdq import CrowdQConfig, crowdq_for
from agents.tasks.swingup import SwingUpBatch, SwingUpPhysics, SwingUpTask

SIZES = (1, 5, 10, 20, 50)
DEVICE = "cpu"
"""The torch device of the learners (``--device``)."""
TASK = SwingUpTask()
"""The task trained (``--physics-version``)."""
SWEEP_SEEDS = 30
SWEEP_STEPS = 300_000


def episode_seconds(ensemble_size: int, seeds: int, iterations: int, episodes: int) -> float:
    """Best wall time of one training episode (with its evaluation), after one warm-up."""
    config = CrowdQConfig(ensemble_size=ensemble_size, scg_iterations=iterations)
    learner = crowdq_for(TASK, config, list(range(seeds)), DEVICE)
    learner.run_episode()
    times = []
    for _ in range(episodes):
        t0 = time.perf_counter()
        learner.run_episode()
        times.append(time.perf_counter() - t0)
    return min(times)


def scg_floor_seconds(ensemble_size: int, seeds: int, repeats: int = 3) -> float:
    """Floor of one SCG iteration for ``seeds x ensemble_size`` networks on 1000 samples."""
    from agents.core.nets import swingup_q_network

    params = swingup_q_network((seeds, ensemble_size)).parameters_list()
    x = torch.rand(seeds, ensemble_size, 1000, 5)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        floor_three_forwards(params, x)
        best = min(best, time.perf_counter() - t0)
    return best


def simulator_step_seconds(n: int, steps: int = 2000) -> float:
    """Seconds per control step of ``n`` carts under random actions."""
    sim = SwingUpBatch(n, TASK.physics)
    actions = torch.randint(-1, 2, (steps, n)).double()
    for a in actions[:100]:
        sim.step(a)
    t0 = time.perf_counter()
    for a in actions:
        sim.step(a)
    return (time.perf_counter() - t0) / steps


def flush_seconds(ensemble_size: int, seeds: int, episodes: int, root: Path) -> float:
    """Wall time of one flush of ``episodes`` buffered episodes for ``seeds`` runs."""
    import shutil

    from agents.core.driver import run_metadata
    from agents.core.store import RunGroupWriter

    config = CrowdQConfig(ensemble_size=ensemble_size)
    task = TASK
    learner = crowdq_for(task, config, list(range(seeds)))
    names = [f"bench-s{s}" for s in range(seeds)]
    metas = [run_metadata(learner, task, s, list(range(seeds)), 1, "crowdq")
             for s in range(seeds)]
    shutil.rmtree(root, ignore_errors=True)
    writer = RunGroupWriter.create(root, names, metas, learner.stores())
    t = config.steps_per_episode
    for episode in range(episodes):
        for replay in range(config.replays_per_episode):
            writer.add_update(learner.checkpoint(), step=(episode + 1) * t, episode=episode + 1,
                              replay=replay + 1)
        writer.add_transitions({k: torch.zeros(seeds, t, 4 if "state" in k else 1).squeeze(-1)
                                for k in ("state", "action", "reward", "next_state")})
        writer.add_training([{"episode": episode, "scg_loss": [[0.0] * ensemble_size] * 5}
                             for _ in range(seeds)])
        writer.add_evaluation([{"episode": episode, "return": 0.0} for _ in range(seeds)])
    resume = [learner.resume_state(i) for i in range(seeds)]
    t0 = time.perf_counter()
    writer.flush(resume)
    elapsed = time.perf_counter() - t0
    shutil.rmtree(root, ignore_errors=True)
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--episodes", type=int, default=2, help="timed episodes (best of)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--physics-version", type=int, choices=(1, 2), default=None,
                        help="SwingUpPhysics.version (default: SwingUpPhysics's, 2)")
    parser.add_argument("--quick", action="store_true",
                        help="only the N_e = 20 episode times (R = 30 and R = 1)")
    parser.add_argument("--json", type=Path, default=None,
                        help="result file (default benchmarks/results/bench_train[-DEVICE].json)")
    args = parser.parse_args()
    global DEVICE, TASK
    DEVICE = args.device
    if args.physics_version is not None:
        TASK = SwingUpTask(SwingUpPhysics(version=args.physics_version))
    if args.json is None:
        suffix = "" if args.device == "cpu" else f"-{args.device.replace(':', '')}"
        args.json = Path(f"benchmarks/results/bench_train{suffix}.json")
    torch.set_num_threads(args.threads)
    config = CrowdQConfig()
    steps_per_episode = config.steps_per_episode
    episodes = SWEEP_STEPS // steps_per_episode
    # Simulator calls per episode: training steps plus a fresh evaluation.
    sim_calls = steps_per_episode + config.evaluation_steps

    print(f"crowd Q-learning training, torch threads = {args.threads}, device = {DEVICE}")
    lock = episode_seconds(20, 30, 5, args.episodes)
    alone = episode_seconds(20, 1, 5, args.episodes)
    per_seed_lock = 30 * steps_per_episode / lock
    per_seed_alone = steps_per_episode / alone
    print(f"N_e = 20, 5 SCG iterations: R = 30 lockstep {per_seed_lock:.0f} agent-steps/s, "
          f"R = 1 {per_seed_alone:.0f} agent-steps/s: {per_seed_lock / per_seed_alone:.1f}x "
          "(goal >= 10x)")
    if args.quick:
        result = {"benchmark": "bench_train", "quick": True, "device": DEVICE,
                  "threads": args.threads, "episode_seconds_e20_r30": lock,
                  "episode_seconds_e20_r1": alone,
                  "lockstep_agent_steps_per_s": per_seed_lock,
                  "single_seed_agent_steps_per_s": per_seed_alone}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
        return

    flush = flush_seconds(20, 30, 10, Path("benchmarks/results/flush-tmp"))
    print(f"one flush of 10 episodes (50 updates, 10k transitions) for 30 runs of N_e = 20: "
          f"{flush:.2f} s ({flush / 10:.3f} s per episode)")

    sim = simulator_step_seconds(SWEEP_SEEDS)
    rows, sweep = [], {}
    for iterations in (5, 20):
        total = floor = 0.0
        for size in SIZES:
            t = episode_seconds(size, SWEEP_SEEDS, iterations, args.episodes)
            f_scg = scg_floor_seconds(size, SWEEP_SEEDS)
            f = config.replays_per_episode * iterations * f_scg + sim_calls * sim
            rows.append((iterations, size, t, f))
            total += t * episodes
            floor += f * episodes
        sweep[iterations] = {"projected_minutes": total / 60, "floor_minutes": floor / 60,
                             "ratio": total / floor}

    print(f"\n{'SCG its':>8}{'N_e':>6}{'s / episode':>13}{'floor s':>10}{'x floor':>9}")
    for iterations, size, t, f in rows:
        print(f"{iterations:>8}{size:>6}{t:>13.2f}{f:>10.2f}{t / f:>9.2f}")
    print(f"\nsimulator: {1e6 * sim:.0f} us per step of {SWEEP_SEEDS} carts")
    for iterations, s in sweep.items():
        print(f"Figure-1 sweep (5 sizes x {SWEEP_SEEDS} seeds x {SWEEP_STEPS} steps), "
              f"{iterations} SCG iterations: projected {s['projected_minutes']:.0f} min, "
              f"floor {s['floor_minutes']:.0f} min, {s['ratio']:.2f}x floor (goal <= 2x)")
    result = {
        "benchmark": "bench_train",
        "device": DEVICE,
        "threads": args.threads,
        "lockstep_agent_steps_per_s": per_seed_lock,
        "single_seed_agent_steps_per_s": per_seed_alone,
        "lockstep_speedup": per_seed_lock / per_seed_alone,
        "simulator_us_per_step_30_carts": 1e6 * sim,
        "flush_seconds_10_episodes_30_runs_e20": flush,
        "episodes": [{"scg_iterations": i, "ensemble_size": n, "seconds": t, "floor_seconds": f}
                     for i, n, t, f in rows],
        "sweep": sweep,
        "goals": {"lockstep_speedup": 10, "max_over_floor": 2, "sweep_minutes_5_iterations": 60},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
