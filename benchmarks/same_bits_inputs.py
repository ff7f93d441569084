"""Make the same small inputs and outputs of every run kind with one tree, for a before/after.

    PYTHONPATH=/tmp/old python benchmarks/same_bits_inputs.py /tmp/before   # the old tree
    python benchmarks/same_bits_inputs.py /tmp/after                        # this tree
    python benchmarks/same_bits.py tree /tmp/before /tmp/after

Everything goes through the command line (``python -m volatility``) and ``agents.sb3.RecordRun``,
the interfaces both trees share, so the script runs unchanged against a tree from before a
redesign. It writes, under OUT:

- ``runs/<kind>/``: small trainings of every kind, one thread: ``swingup`` (N_e = 1 and 3, two
  seeds), ``pixels`` (N_e = 2, two seeds), ``ddpg`` (Pendulum-v1 and BipedalWalker-v3, N_e = 2,
  the paper preset: the defaults before issue 25),
  ``sb3-dqn`` (CartPole-v1), ``sb3-sac`` and ``sb3-td3`` (Pendulum-v1; stable-baselines3 needed);
- ``analysis/<kind>/``: ``volatility analyze`` of each folder (``--window all``), serially, and
  ``analysis-workers/<kind>/`` with ``--workers 2``;
- ``plots/<kind>/``: ``volatility plot`` of each folder;
- ``movies/``: the rollout movie of a swing-up run, its decision movie, a gym-env movie (the
  SB3 DQN recording), and a DDPG movie (Pendulum-v1 and the walker).

``--only KIND ...`` limits it; ``--no-workers`` skips the dask analyses.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMON = ["--threads", "1", "--no-progress"]
NEUTRAL = tempfile.mkdtemp(prefix="same-bits-")
"""An empty folder the commands run in (nothing there to import)."""
TRAIN = {
    "swingup": ["swingup", "--ensemble-size", "1", "3", "--seeds", "0-1", "--steps", "2000",
                "--steps-per-episode", "200", "--scg-iterations", "2"],
    "pixels": ["swingup-pixels", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "160",
               "--steps-per-episode", "40", "--batch-size", "8", "--adam-steps", "2",
               "--replays-per-episode", "1", "--checkpoint-every", "3",
               "--evaluation-every", "2"],
    "ddpg": ["ddpg", "--preset", "paper", "--env", "Pendulum-v1", "--ensemble-size", "2",
             "--seeds", "0-1", "--steps", "1000", "--warmup-steps", "200", "--probe-size", "8",
             "--updates-per-episode", "5", "--batch-size", "8", "--checkpoint-every", "3",
             "--evaluation-every", "2", "--evaluation-steps", "30"],
    "walker": ["ddpg", "--preset", "paper", "--env", "BipedalWalker-v3", "--ensemble-size", "2",
               "--seeds", "0", "--steps", "300", "--warmup-steps", "100", "--probe-size", "8",
               "--updates-per-episode", "5", "--batch-size", "8", "--checkpoint-every", "2",
               "--evaluation-every", "1", "--evaluation-steps", "40"],
}
SB3 = ("sb3-dqn", "sb3-sac", "sb3-td3")
KINDS = (*TRAIN, *SB3)


def tree_root() -> Path:
    """The source tree whose ``volatility`` this process imports (``PYTHONPATH``)."""
    import volatility
    return Path(volatility.__file__).resolve().parent.parent


def volatility(*args: str) -> None:
    """One ``volatility`` command of the tree on ``sys.path``; its output shown on failure.

    The command runs in a neutral folder with that tree first on ``PYTHONPATH``: ``python -m``
    puts its working folder first on ``sys.path``, so run from a checkout it would otherwise
    run that checkout's code, not the tree under test."""
    started = time.perf_counter()
    path = os.pathsep.join([str(tree_root()), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    done = subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True, cwd=NEUTRAL,
                          env={**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": path})
    took = time.perf_counter() - started
    print(f"  {took:6.1f} s  volatility {' '.join(args)}  -> {done.returncode}", flush=True)
    if done.returncode != 0:
        print(done.stdout[-2000:], done.stderr[-2000:], sep="\n")


def record_sb3(kind: str, out: Path) -> None:
    """A short SB3 training recorded by RecordRun: DQN on CartPole, SAC/TD3 on Pendulum."""
    import stable_baselines3 as sb3
    import torch

    from agents.sb3 import RecordRun

    torch.manual_seed(0)
    torch.set_num_threads(1)
    if kind == "sb3-dqn":
        model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=200,
                        learning_rate=2e-3, train_freq=4, target_update_interval=100)
        model.learn(1500, callback=RecordRun(out, evaluation_every=500, flush_every=600))
        return
    cls = sb3.SAC if kind == "sb3-sac" else sb3.TD3
    model = cls("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=100,
                policy_kwargs={"net_arch": [32, 32]})
    model.learn(300, callback=RecordRun(out, weights="probe", checkpoint_every=40,
                                        probe_size=50, evaluation_every=150, flush_every=120))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="an empty or new folder")
    parser.add_argument("--only", nargs="+", choices=KINDS, default=list(KINDS))
    parser.add_argument("--no-workers", action="store_true", help="skip --workers 2 analyses")
    args = parser.parse_args()
    args.out = args.out.resolve()  # the commands run in another folder
    print(f"tree: {tree_root()}")
    for kind in args.only:
        runs = args.out / "runs" / kind
        print(f"{kind}:")
        if kind in TRAIN:
            volatility("train", *TRAIN[kind], "--out", str(runs), *COMMON)
        else:
            started = time.perf_counter()
            record_sb3(kind, runs)
            print(f"  {time.perf_counter() - started:6.1f} s  recorded {kind}")
        volatility("analyze", str(runs), "--window", "all", "--out",
                   str(args.out / "analysis" / kind), *COMMON)
        if not args.no_workers:
            volatility("analyze", str(runs), "--window", "all", "--workers", "2", "--out",
                       str(args.out / "analysis-workers" / kind), "--no-progress")
        volatility("plot", str(runs), "--out", str(args.out / "plots" / kind))
    movies = args.out / "movies"
    movies.mkdir(parents=True, exist_ok=True)
    run = {kind: sorted((args.out / "runs" / kind).glob("*/run.json")) for kind in args.only}
    if run.get("swingup"):
        crowd = str(run["swingup"][-1].parent)
        volatility("movie", crowd, "--steps", "40", "--window", "all", "--width", "320",
                   "--format", "gif", "--out", str(movies / "swingup.gif"), *COMMON)
        volatility("movie", crowd, "--decisions", "--every", "20", "--window", "all",
                   "--width", "320", "--format", "gif", "--out",
                   str(movies / "swingup-decisions.gif"), *COMMON)
    if run.get("sb3-dqn"):
        volatility("movie", str(run["sb3-dqn"][0].parent), "--steps", "40", "--width", "320",
                   "--format", "gif", "--out", str(movies / "gym.gif"), *COMMON)
    for kind in ("ddpg", "walker"):
        if run.get(kind):
            volatility("movie", str(run[kind][0].parent), "--steps", "30", "--width", "320",
                       "--format", "gif", "--out", str(movies / f"{kind}.gif"), *COMMON)
    return 0


if __name__ == "__main__":
    sys.exit(main())
