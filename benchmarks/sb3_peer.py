"""The peer row of the reproduction: Stable-Baselines3's DQN, with rl-baselines3-zoo's tuned
CartPole-v1 hyper-parameters, on the swing-up, evaluated by the house's protocol.

Each seed trains SB3's ``DQN("MlpPolicy", "agents:CartPoleSwingUp-v0", **ZOO, seed=seed)`` for
``--steps`` env steps (default 3e5, the paper's run length), recorded by
:class:`agents.sb3.RecordRun` into ``--out``/``swingup-sb3-dqn-e1-s<seed>``, so that

    volatility summary runs/sb3-peer

gives the same first-solve steps, late mean return and forgetting as for the crowd's runs
(``volatility summary runs/repro``; N_e = 1 and 20 beside it).

The hyper-parameters (:data:`ZOO`) are rl-baselines3-zoo's for DQN on CartPole-v1
(``hyperparams/dqn.yml`` of https://github.com/DLR-RM/rl-baselines3-zoo, commit ce95481b, the
entry marked "Almost Tuned"; the zoo's ``n_timesteps`` 5e4 is replaced by ``--steps``, so
``exploration_fraction`` 0.16 decays epsilon over the first 16% of the run: 48 000 steps of
3e5). The evaluation is the house swing-up learner's (``agents/algorithms/crowdq.py``,
``agents/tasks/swingup/evaluation.py``): after every 1000 training steps (the house's episode
length; it evaluates after every episode) the greedy policy acts for 2000 steps from the start
state (cart at rest in the middle, pole hanging down), and a return >= 1800 counts as solved.
One difference stays: SB3 trains on gymnasium episodes, so its cart is put back at the start
state every 2000 steps (the env's time limit), where the house's training simulation runs on
unreset.

The network (256-256, 67 843 parameters) is over :data:`agents.sb3.AUTO_MAX_PARAMETERS`, so the
run keeps the greedy action on a 16 x 16 probe grid (:data:`PROBE_POINTS`; theta x theta_dot,
x = x_dot = 0: the run's default analysis grid) after every gradient step and the full weights
every 1000 gradient steps and at every flush.

Resumable per seed: a seed whose run is complete with the same ``--steps`` is skipped; any
other run of that seed (killed, failed, other steps) is trained again from the start (an SB3
training cannot be continued exactly). A seed whose run another process is writing is left to
it. ``torch`` runs on ``--threads`` threads (default 1). Every seed prints its speed.

    python benchmarks/sb3_peer.py [--steps 300000] [--seeds 0-9] [--out runs/sb3-peer]
        [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ZOO = {
    "learning_rate": 2.3e-3,
    "batch_size": 64,
    "buffer_size": 100_000,
    "learning_starts": 1000,
    "gamma": 0.99,
    "target_update_interval": 10,
    "train_freq": 256,
    "gradient_steps": 128,
    "exploration_fraction": 0.16,
    "exploration_final_eps": 0.04,
    "policy_kwargs": {"net_arch": [256, 256]},
}
"""rl-baselines3-zoo, hyperparams/dqn.yml, CartPole-v1 (commit ce95481b): policy MlpPolicy,
n_timesteps 5e4 (here --steps), and these."""
ZOO_SOURCE = ("https://github.com/DLR-RM/rl-baselines3-zoo/blob/"
              "ce95481b041fe5314c1b2f1a53940d169b9253fc/hyperparams/dqn.yml (CartPole-v1)")
ENV_ID = "agents:CartPoleSwingUp-v0"
PROBE_POINTS = 16
"""The probe grid's points per axis (16 x 16): a forward pass of the 256-256 network over 1024
states after every gradient step would nearly double the training's time; the peer row needs
only the evaluations."""


def parse_seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,5-7`` -> the seeds, in order."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        low, dash, high = part.partition("-")
        try:
            seeds += list(range(int(low), int(high) + 1)) if dash else [int(part)]
        except ValueError:
            raise SystemExit(f"sb3_peer: --seeds {text!r}: give seeds like 0-9 or 0,3,5-7") \
                from None
    return seeds


def status_of(run: Path, steps: int) -> str:
    """``complete`` (same steps), ``absent`` or why the seed is trained again."""
    try:
        meta = json.loads((run / "run.json").read_text())
    except FileNotFoundError:
        return "absent"
    except (OSError, ValueError):
        return "unreadable run.json"
    if meta.get("status") == "complete":
        if int(meta.get("config", {}).get("total_steps", -1)) == steps:
            return "complete"
        return f"complete with {meta['config'].get('total_steps')} steps"
    return f"status {meta.get('status')}"


def train_seed(seed: int, steps: int, out: Path) -> dict:
    """Train and record one seed; its speed."""
    from stable_baselines3 import DQN

    import agents  # noqa: F401  (registers agents:CartPoleSwingUp-v0)
    from agents.sb3 import RecordRun

    model = DQN("MlpPolicy", ENV_ID, seed=seed, **ZOO)
    record = RecordRun(out, force=True, probe_points=PROBE_POINTS)
    start = time.perf_counter()
    model.learn(steps, callback=record)
    seconds = time.perf_counter() - start
    meta = json.loads((record.path / "run.json").read_text())
    return {"seed": seed, "seconds": seconds, "steps_per_second": steps / seconds,
            "updates": meta["counts"]["updates"], "path": str(record.path)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--out", default="runs/sb3-peer")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.threads < 1:
        raise SystemExit("sb3_peer: --steps and --threads must be at least 1")
    seeds = parse_seeds(args.seeds)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    from agents.sb3 import SB3RecordError, run_name

    print(f"SB3 DQN on {ENV_ID}, {args.steps} steps per seed, seeds {args.seeds}, into {out}; "
          f"hyper-parameters {ZOO_SOURCE}: {ZOO}; torch.set_num_threads({args.threads})",
          flush=True)
    done = []
    for seed in seeds:
        run = out / run_name("swingup", "dqn", 1, seed)
        status = status_of(run, args.steps)
        if status == "complete":
            print(f"seed {seed}: {run} is complete, skipped", flush=True)
            continue
        if status != "absent":
            print(f"seed {seed}: {run}: {status}; training it again", flush=True)
        try:
            result = train_seed(seed, args.steps, out)
        except SB3RecordError as error:  # another process writes it: leave it to that one
            print(f"seed {seed}: {error}", file=sys.stderr, flush=True)
            continue
        done.append(result)
        print(f"seed {seed}: {result['steps_per_second']:.0f} steps/s "
              f"({result['seconds']:.0f} s, {result['updates']} updates) -> {result['path']}",
              flush=True)
    if done:
        rate = sum(r["steps_per_second"] for r in done) / len(done)
        print(f"{len(done)} seed(s) trained, {rate:.0f} steps/s on average; then: volatility "
              f"summary {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
