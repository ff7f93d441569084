"""The cost of the divergence check (:mod:`agents.core.divergence`) per optimiser update.

Interleaved, repetition by repetition, in one process: DDPG's update with its decision record
(``CrowdDDPG._update_and_record``, N_e critics of the paper's 400-300 networks on
BipedalWalker's 24/4 dimensions) with the check and with it replaced by a no-op; and the check
alone beside one SCG replay of the swing-up crowd (default CrowdQConfig: 10 members, 20 SCG
iterations, batch 1000). Prints the medians and the check's share.

    python benchmarks/bench_divergence.py [--threads 1] [--repeats 7] [--updates 50]
        [--device cpu] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import agents.algorithms.ddpg as ddpg_module
import agents.tasks
from agents.algorithms.crowdq import CrowdQConfig, crowdq_for
from agents.algorithms.ddpg import CrowdDDPG, DDPGConfig
from agents.core.critics import flush_denormals
from agents.core.divergence import check_update, finite_rows
from agents.core.driver import swingup_task


def _ddpg(members: int, device: str) -> CrowdDDPG:
    task = agents.tasks.get("gym", {"exploration_cap": 200})
    config = DDPGConfig.preset("paper", ensemble_size=members, total_steps=10_000,
                               warmup_steps=1000, probe_size=128)
    learner = CrowdDDPG(config, 0, task=task, device=device)
    learner.prepare()
    return learner


def _time_updates(learner: CrowdDDPG, n: int) -> float:
    updates, decisions, losses = [], [], []
    timings = dict.fromkeys(("act", "update", "record", "evaluate"), 0.0)
    t0 = time.perf_counter()
    with flush_denormals():  # as a training episode runs them
        for _ in range(n):
            learner._update_and_record(updates, decisions, losses, timings)
    return (time.perf_counter() - t0) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--updates", type=int, default=50)
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    learner = _ddpg(args.members, args.device)
    real = ddpg_module.check_update
    with_check, without = [], []
    for _ in range(args.repeats):
        ddpg_module.check_update = real
        with_check.append(_time_updates(learner, args.updates))
        ddpg_module.check_update = lambda *a, **k: None
        without.append(_time_updates(learner, args.updates))
    ddpg_module.check_update = real
    online = [*learner.actor.params, *learner.critics.params]
    record = [*learner.decision_record().values()]
    alone = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for _ in range(args.updates):
            check_update(1, learner.seeds, critic_loss=[0.5], actor_loss=[0.5], weights=online,
                         decision_records=record)
        alone.append((time.perf_counter() - t0) / args.updates)

    config = CrowdQConfig()
    crowd = crowdq_for(swingup_task(config), config, [0], args.device)
    crowd.run_episode()  # a replay of data
    replay, check = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        crowd.run_episode()
        replay.append((time.perf_counter() - t0) / config.replays_per_episode)
        t0 = time.perf_counter()
        for _ in range(args.updates):
            check_update(1, crowd.seeds, scg_loss=finite_rows([crowd.params[0][:, :, 0, 0]]),
                         weights=crowd.params)
        check.append((time.perf_counter() - t0) / args.updates)
    a, b = statistics.median(with_check), statistics.median(without)
    c, d = statistics.median(check), statistics.median(replay)
    result = {"device": args.device, "threads": args.threads, "members": args.members,
              "ddpg_update_ms_with_check": 1e3 * a, "ddpg_update_ms_without": 1e3 * b,
              "ddpg_check_share": (a - b) / b,
              "ddpg_check_alone_ms": 1e3 * statistics.median(alone), "crowdq_check_ms": 1e3 * c,
              "crowdq_episode_per_replay_ms": 1e3 * d, "crowdq_check_share": c / d}
    print(f"DDPG N_e={args.members} 400-300 update+record: {1e3 * a:.3f} ms with the check, "
          f"{1e3 * b:.3f} ms without ({100 * (a - b) / b:+.1f}%); the check alone "
          f"{1e3 * statistics.median(alone):.3f} ms")
    print(f"crowdq check {1e3 * c:.3f} ms per update, an episode per replay {1e3 * d:.1f} ms "
          f"({100 * c / d:.2f}%)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
