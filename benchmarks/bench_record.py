"""What agents.record costs a training loop (issue 24): the same loop timed without recording
and with it, side by side in one process, rounds alternating, one torch thread.

The loop is real: one Acrobot-v1 step (epsilon-greedy on the ensemble's vote), one replay
sample of 64, one Adam step of every member's TD loss, per update. Cases:

* ``mlp``: three 6-64-64-3 ReLU Q-networks, weights kept every update (kind ``mlp``);
* ``records``: one 6-256-256-3 ReLU Q-network, ``weights="records"`` (each update: its Q on the
  32 x 32 probe grid; every 100 updates its state_dict).

Each round trains ``--updates`` updates. Printed: the plain loop's milliseconds per update
and the recorded loop's *per update* (without the run's creation at the first ``rec.update``
and the last flush at ``rec.close()``: what each update costs in a long run), as a fraction of
the plain loop (of the medians, and the median of the rounds' paired ratios); the *fixed*
seconds of creation and close, once per run; the whole round's milliseconds per update and
fraction (fixed costs included, which a 2000-update round makes large); the bytes on disk per
update. Written to
``benchmarks/results/bench_record.json``, with where the mlp case's time goes (the hot path
of ``rec.transition`` / ``rec.update``, and the flush)::

    python benchmarks/bench_record.py      # about 4 minutes on a loaded 2-core machine
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import agents
from agents.core.voting import vote

RESULTS = Path(__file__).resolve().parent / "results" / "bench_record.json"
BATCH = 64


def make_nets(hidden: int, members: int, seed: int) -> list[nn.Module]:
    torch.manual_seed(seed)
    return [nn.Sequential(nn.Linear(6, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, 3)) for _ in range(members)]


def train(nets: list[nn.Module], updates: int, seed: int, rec=None
          ) -> tuple[float, float, float]:
    """``updates`` updates at one per env step; the wall seconds of the whole round (the
    recorder's close, its last flush, included), of its training loop alone, and of the first
    ``rec.update`` (which creates the run: stores, run.json)."""
    env = gym.make("Acrobot-v1")
    rng = np.random.default_rng(seed)
    adam = torch.optim.Adam([p for n in nets for p in n.parameters()], lr=1e-3)
    size = updates + BATCH
    memory = {"s": np.zeros((size, 6), np.float32), "a": np.zeros(size, np.int64),
              "r": np.zeros(size, np.float32), "s2": np.zeros((size, 6), np.float32),
              "d": np.zeros(size, np.float32)}
    s, episode, filled, created = env.reset(seed=seed)[0], 0, 0, None
    start = time.perf_counter()
    for t in range(1, updates + BATCH):
        if rng.random() < 0.1:
            a = int(rng.integers(3))
        else:
            with torch.no_grad():
                x = torch.as_tensor(s)[None]
                a = int(vote(torch.stack([n(x)[0] for n in nets])))
        s2, r, terminated, truncated, _ = env.step(a)
        if rec is not None:
            rec.transition(s, a, r, s2, terminated)
        for key, value in zip("s a r s2 d".split(), (s, a, r, s2, terminated)):
            memory[key][filled] = value
        filled += 1
        s = s2
        if terminated or truncated:
            s, episode = env.reset()[0], episode + 1
        if t < BATCH:
            continue
        i = rng.integers(filled, size=BATCH)
        S, A, R, S2, D = (torch.as_tensor(memory[k][i]) for k in ("s", "a", "r", "s2", "d"))
        loss = 0.0
        for net in nets:
            with torch.no_grad():
                target = R + 0.99 * net(S2).amax(1) * (1 - D)
            loss = loss + (net(S).gather(1, A[:, None])[:, 0] - target).square().mean()
        adam.zero_grad()
        loss.backward()
        adam.step()
        if rec is not None and created is None:
            before = time.perf_counter()
            rec.update(step=t, episode=episode)
            created = time.perf_counter() - before
        elif rec is not None:
            rec.update(step=t, episode=episode)
    looped = time.perf_counter() - start
    if rec is not None:
        rec.close()
    return time.perf_counter() - start, looped, created or 0.0


def disk(path: Path) -> dict[str, int]:
    """Bytes on disk (``du``: allocated blocks) of each store of the run, and in all."""
    out: dict[str, int] = {}
    for file in path.rglob("*"):
        if file.is_file():
            part = file.relative_to(path).parts[0]
            key = part if part.endswith(".zarr") else "other"
            out[key] = out.get(key, 0) + file.stat().st_blocks * 512
    out["total"] = sum(out.values())
    return out


def case(name: str, hidden: int, members: int, weights: str, updates: int, rounds: int,
         root: Path) -> dict:
    plain, recorded, looped, steady, fixed, sizes = [], [], [], [], [], None
    for k in range(rounds):  # alternating: the machine's load falls on both alike
        plain.append(train(make_nets(hidden, members, k), updates, k)[0] / updates)
        nets = make_nets(hidden, members, k)
        rec = agents.record(root / name, gym.make("Acrobot-v1"), q=nets, weights=weights,
                            seed=k, force=True)
        whole, loop, created = train(nets, updates, k, rec)
        recorded.append(whole / updates)
        looped.append(loop / updates)
        steady.append((loop - created) / updates)  # what each update costs in a long run
        fixed.append(created + whole - loop)  # the run's creation and the close's last flush
        sizes = disk(rec.path)
        kind = rec.meta["decision_model"]["kind"]
    plain_ms, rec_ms = statistics.median(plain) * 1e3, statistics.median(recorded) * 1e3
    loop_ms = statistics.median(looped) * 1e3
    steady_ms = statistics.median(steady) * 1e3
    ratios = [r / p for r, p in zip(steady, plain)]  # round by round, side by side
    per_update = {k: v / (updates + 1) for k, v in sizes.items()}
    return {"case": name, "hidden": [hidden, hidden], "members": members, "weights": weights,
            "kind": kind, "parameters": sum(p.numel() for n in nets for p in n.parameters()),
            "updates": updates, "rounds": rounds,
            "plain_ms_per_update": [round(x * 1e3, 4) for x in plain],
            "recorded_ms_per_update": [round(x * 1e3, 4) for x in recorded],
            "plain_ms": round(plain_ms, 4), "recorded_ms": round(rec_ms, 4),
            "overhead_ms": round(rec_ms - plain_ms, 4),
            "overhead_fraction": round((rec_ms - plain_ms) / plain_ms, 4),
            "recorded_loop_ms_per_update": [round(x * 1e3, 4) for x in looped],
            "recorded_loop_ms": round(loop_ms, 4),
            "loop_overhead_fraction": round((loop_ms - plain_ms) / plain_ms, 4),
            "steady_ms_per_update": [round(x * 1e3, 4) for x in steady],
            "steady_ms": round(steady_ms, 4),
            "steady_overhead_fraction": round((steady_ms - plain_ms) / plain_ms, 4),
            "steady_overhead_fraction_paired_median": round(statistics.median(ratios) - 1, 4),
            "fixed_s": [round(x, 4) for x in fixed],
            "fixed_s_median": round(statistics.median(fixed), 4),
            "bytes_per_update": {k: round(v, 1) for k, v in per_update.items()}}


def parts(root: Path, updates: int = 2000) -> dict:
    """Where the mlp case's overhead goes: ``rec.transition`` and ``rec.update`` alone (no
    flush: the hot path in the training's thread) and one flush of ``updates`` buffered
    updates (the run store's writing: zarr, zstd; in a thread of its own while training)."""
    nets = make_nets(64, 3, 0)
    rec = agents.record(root / "parts", gym.make("Acrobot-v1"), q=nets, weights="every",
                        force=True, flush_every=10**9)
    s = np.zeros(6, np.float32)
    rec.update(step=0)
    start = time.perf_counter()
    for _ in range(updates):
        rec.transition(s, 0, -1.0, s, False)
    middle = time.perf_counter()
    for t in range(updates):
        with torch.no_grad():  # the weights change every update, as Adam changes them
            nets[t % 3][0].weight.add_(1e-3)
        rec.update(step=t + 1)
    end = time.perf_counter()
    rec.flush()
    flushed = time.perf_counter()
    rec.close()
    return {"transition_us": round((middle - start) / updates * 1e6, 2),
            "update_us": round((end - middle) / updates * 1e6, 2),
            "flush_ms_per_update": round((flushed - end) / updates * 1e3, 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=2000, help="updates per round (mlp)")
    parser.add_argument("--records-updates", type=int, default=300,
                        help="updates per round (records)")
    parser.add_argument("--rounds", type=int, default=7,
                        help="rounds of each case, plain and recorded alternating")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    print(f"torch threads: {torch.get_num_threads()}; cpus: {os.cpu_count()}; load: {load:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        rows = [case("mlp 3 x 64-64", 64, 3, "every", args.updates, args.rounds, Path(tmp)),
                case("records 1 x 256-256", 256, 1, "records", args.records_updates,
                     args.rounds, Path(tmp))]
        where = parts(Path(tmp))
    print(f"{'case':22} {'kind':9} {'plain ms':>9} {'per update':>10} {'  %':>6} "
          f"{'paired %':>8} {'fixed s':>8} {'round ms':>9} {'round %':>8} {'bytes/update':>13}")
    for r in rows:
        print(f"{r['case']:22} {r['kind']:9} {r['plain_ms']:9.3f} {r['steady_ms']:10.3f} "
              f"{100 * r['steady_overhead_fraction']:6.1f} "
              f"{100 * r['steady_overhead_fraction_paired_median']:8.1f} "
              f"{r['fixed_s_median']:8.3f} {r['recorded_ms']:9.3f} "
              f"{100 * r['overhead_fraction']:8.1f} {r['bytes_per_update']['total']:13.0f}")
    print("per update: the recorded loop without the run's creation (its first rec.update) and "
          "close (the last flush), what a long run pays per update; paired: the median of the "
          "rounds' ratios; fixed: creation + close, once per run; round: all of it over "
          f"{args.updates} updates")
    print(f"mlp 3 x 64-64 parts: rec.transition {where['transition_us']} us, rec.update "
          f"{where['update_us']} us (the training's thread), flush "
          f"{where['flush_ms_per_update']} ms per update (the writer's thread)")
    result = {"benchmark": "bench_record", "command": " ".join(["python", *sys.argv]),
              "mlp_parts": where,
              "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
              "load_at_start": load, "load_at_end": os.getloadavg()[0],
              "python": platform.python_version(),
              "torch": torch.__version__, "env": "Acrobot-v1", "batch": BATCH, "cases": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
