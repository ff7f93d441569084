"""What the run store's promises cost: the integrity check, checksummed chunks and the lock.

Measured side by side in one process, on runs of the reproduction's shapes (10 seeds x N_e in
{1, 5, 10, 20, 50}, 3e5 steps: 1501 checkpoints of a 5-20-1 network per member, 3e5
transitions, 30 flushes of 10 episodes), written through :class:`agents.core.store.RunGroupWriter`
(format 2, the stores declared as the swing-up learner declares them) with random-walk weights
(they compress no better than trained ones):

* the quick check (``check_run(decode=False)``: every implied chunk file and record exists; run
  by every reader when it opens a run) and the full check (every chunk decoded and its checksum
  verified, every record parsed; ``volatility check`` and ``train --resume``), over all runs,
  per run and per flush;
* one flush of 10 episodes for a group of 10 runs of N_e = 20, with and without chunk checksums;
* taking and dropping a run's writer lock.

    python benchmarks/bench_integrity.py [--seeds 10] [--threads 1] [--json PATH] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from zarr.codecs import ZstdCodec

import agents.core.layout as layout
from agents.core.integrity import check_run
from agents.core.layout import CHECKPOINT_CHUNK, ArraySpec, StoreSpec, replay_spec
from agents.core.locking import exclusive_lock
from agents.core.store import FORMAT, WRITTEN_VERSION, RunGroupWriter, read_run_json
from agents.tasks.swingup import SwingUpTask

SIZES = (1, 5, 10, 20, 50)
EPISODES, REPLAYS, STEPS = 300, 5, 1000
FLUSH_EVERY = 10
SHAPES = {"w0": (5, 20), "b0": (20,), "w1": (20, 1), "b1": (1,)}
DIMS = {"w0": ("input", "hidden0"), "b0": ("hidden0",), "w1": ("hidden0", "output"),
        "b1": ("output",)}


def swingup_stores(size: int) -> dict[str, StoreSpec]:
    """The stores of a 5-20-1 ensemble of ``size`` members, as the swing-up learner declares."""
    arrays = {n: ArraySpec(("update", "member", *DIMS[n]), (size, *s)) for n, s in SHAPES.items()}
    return {"checkpoints.zarr": StoreSpec("checkpoints", arrays, CHECKPOINT_CHUNK),
            "replay.zarr": replay_spec(4)}


def write_group(root: Path, size: int, seeds: int, episodes: int = EPISODES,
                rng: np.random.Generator | None = None) -> tuple[list[Path], list[float]]:
    """A group of ``seeds`` runs of N_e = ``size`` in the reproduction's shapes; flush times."""
    rng = rng or np.random.default_rng(0)
    names = [f"swingup-crowdq-e{size}-s{s}" for s in range(seeds)]
    task = SwingUpTask()
    meta = {"format": FORMAT, "format_version": WRITTEN_VERSION, "algorithm": "crowdq",
            "task": task.to_meta(), "action_space": task.action_space, "ensemble_size": size,
            "config": {"total_steps": episodes * STEPS}, "group": {"seeds": list(range(seeds))},
            "decision_model": {"kind": "mlp", "parameters": list(SHAPES)}}
    metas = [{**meta, "seed": s} for s in range(seeds)]
    writer = RunGroupWriter.create(root, names, metas, swingup_stores(size), force=True)
    params = {n: torch.from_numpy(rng.standard_normal((seeds, size, *s), dtype=np.float32))
              for n, s in SHAPES.items()}
    writer.add_update(params, step=0, episode=0, replay=0)
    flushes = []
    for episode in range(1, episodes + 1):
        for replay in range(1, REPLAYS + 1):
            params = {n: p + 0.01 * torch.from_numpy(rng.standard_normal(p.shape,
                                                                         dtype=np.float32))
                      for n, p in params.items()}
            writer.add_update(params, step=episode * STEPS, episode=episode, replay=replay)
        state = torch.from_numpy(rng.standard_normal((seeds, STEPS, 4), dtype=np.float32))
        writer.add_transitions({"state": state, "action": state[..., 0].sign(),
                                "reward": state[..., 1].sign(), "next_state": state})
        writer.add_training([{"episode": episode, "step": episode * STEPS}] * seeds)
        writer.add_evaluation([{"episode": episode, "return": 0.0, "solved": False}] * seeds)
        if episode % FLUSH_EVERY == 0:
            t0 = time.perf_counter()
            writer.flush([{"step": episode * STEPS}] * seeds)
            flushes.append(time.perf_counter() - t0)
    writer.finish("complete")
    return [root / n for n in names], flushes


def check_seconds(paths: list[Path], decode: bool) -> float:
    t0 = time.perf_counter()
    for path in paths:
        damage = check_run(path, read_run_json(path), decode=decode)
        assert not damage, damage
    return time.perf_counter() - t0


def flush_seconds(root: Path, checksum: bool, repeats: int) -> float:
    """Median time of one flush (10 episodes) of 10 runs of N_e = 20."""
    saved = layout.COMPRESSORS
    layout.COMPRESSORS = (ZstdCodec(level=0, checksum=checksum),)
    try:
        times = []
        for r in range(repeats):
            _, flushes = write_group(root / f"flush-{checksum}-{r}", 20, 10, episodes=20)
            times += flushes
        return float(np.median(times))
    finally:
        layout.COMPRESSORS = saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="runs per ensemble size (10)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1)")
    parser.add_argument("--json", type=Path,
                        default=Path("benchmarks/results/bench_integrity.json"))
    parser.add_argument("--keep", type=Path, default=None,
                        help="write the runs here and keep them (default: a temporary folder)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench-integrity-"))
    print(f"run store integrity, torch threads = {args.threads}, runs in {root}")
    try:
        paths: dict[int, list[Path]] = {}
        t0 = time.perf_counter()
        for size in SIZES:
            paths[size], _ = write_group(root / "repro", size, args.seeds)
        print(f"wrote {len(SIZES) * args.seeds} runs in {time.perf_counter() - t0:.0f} s")
        every = [p for size in SIZES for p in paths[size]]
        check_seconds(every[:1], decode=True)  # warm-up
        rows, result = [], {"threads": args.threads, "seeds": args.seeds, "sizes": {}}
        for size in SIZES:
            quick = check_seconds(paths[size], decode=False) / args.seeds
            full = check_seconds(paths[size], decode=True) / args.seeds
            flushes = EPISODES // FLUSH_EVERY
            rows.append((size, quick, full, full / flushes))
            result["sizes"][size] = {"quick_s_per_run": quick, "full_s_per_run": full,
                                     "full_s_per_flush": full / flushes}
        quick_all = check_seconds(every, decode=False)
        full_all = check_seconds(every, decode=True)
        print(f"\n{'N_e':>5}{'quick s/run':>13}{'full s/run':>12}{'full ms/flush':>15}")
        for size, quick, full, per_flush in rows:
            print(f"{size:>5}{quick:>13.3f}{full:>12.3f}{1e3 * per_flush:>15.1f}")
        print(f"all {len(every)} runs: quick check {quick_all:.2f} s, full check {full_all:.2f} s")
        result |= {"quick_all_s": quick_all, "full_all_s": full_all, "runs": len(every)}

        plain = flush_seconds(root, checksum=False, repeats=2)
        summed = flush_seconds(root, checksum=True, repeats=2)
        print(f"one flush of 10 episodes, 10 runs of N_e = 20: {1e3 * plain:.0f} ms without "
              f"chunk checksums, {1e3 * summed:.0f} ms with ({summed / plain:.2f}x)")
        lock_path = root / "bench.lock"
        t0 = time.perf_counter()
        for _ in range(1000):
            with exclusive_lock(lock_path, "bench"):
                pass
        lock = (time.perf_counter() - t0) / 1000
        print(f"taking and dropping a writer lock: {1e6 * lock:.0f} us")
        result |= {"flush_s_plain": plain, "flush_s_checksum": summed, "lock_s": lock}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
