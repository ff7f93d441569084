"""One SCG iteration for 1500 swing-up Q-networks (30 seeds x 50 members), 1000 samples each.

Compares, in one process and side by side:

* ``batched``: :func:`agents.optim.scg` over all 1500 networks at once with the hand-written,
  chunked gradient (:func:`agents.core.nets.mse_value_and_grad`) -- what training uses;
* ``batched-autograd``: the same batched SCG with autograd gradients;
* ``loop``: the same SCG and gradient code on one network at a time (a sample, scaled to 1500);
* ``floor``: three forward passes of the 1500 networks written as tightly as torch allows
  (preallocated outputs, chunks that stay in cache). An SCG iteration needs about two gradient
  evaluations, so ~1.7x this floor is near the best possible.

Goals: batched >= 5x faster than the loop, and <= 2.5x the floor.

    python benchmarks/bench_scg.py [--threads 2] [--json benchmarks/results/bench_scg.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from agents.core.nets import mlp_forward, mse_objective, swingup_q_network
from agents.optim import scg

SEEDS, MEMBERS, SAMPLES, HIDDEN = 30, 50, 1000, 20


def best_of(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls, in seconds (the machine is shared and noisy)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def per_iteration(run, iterations: int, repeats: int) -> float:
    """Seconds per SCG iteration: the difference between ``iterations`` and 1 iteration."""
    long = best_of(lambda: run(iterations), repeats)
    short = best_of(lambda: run(1), repeats)
    return (long - short) / (iterations - 1)


def make_problem(generator: torch.Generator):
    net = swingup_q_network((SEEDS, MEMBERS), (HIDDEN,), generators=generator)
    params = net.parameters_list()
    x = torch.rand(SEEDS, MEMBERS, SAMPLES, 5, generator=generator) * 2 - 1
    x[..., 4] = torch.randint(-1, 2, (SEEDS, MEMBERS, SAMPLES), generator=generator).float()
    y = torch.randn(SEEDS, MEMBERS, SAMPLES, 1, generator=generator)
    return params, x, y


def floor_three_forwards(params, x, chunk: int = 50) -> None:
    """Three forward passes written tightly: preallocated buffers, cache-sized chunks.

    ``params`` ``[*batch, ...]`` of a one-hidden-layer network, ``x`` ``[*batch, N, in]``.
    """
    batch_ndim = x.ndim - 2
    w0, b0, w1, b1 = (p.reshape(-1, *p.shape[batch_ndim:]) for p in params)
    xs = x.reshape(-1, *x.shape[batch_ndim:])
    n, samples, hidden_units = xs.shape[0], xs.shape[1], w0.shape[-1]
    chunk = min(chunk, n)
    hidden = torch.empty(chunk, samples, hidden_units)
    out = torch.empty(chunk, samples, w1.shape[-1])
    for _ in range(3):
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            h = hidden[:m]
            torch.baddbmm(b0[start : start + m].unsqueeze(1), xs[start : start + m],
                          w0[start : start + m], out=h)
            torch.tanh(h, out=h)
            torch.baddbmm(b1[start : start + m].unsqueeze(1), h, w1[start : start + m],
                          out=out[:m])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--iterations", type=int, default=6, help="SCG iterations per timing")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many timings")
    parser.add_argument("--loop-sample", type=int, default=30, help="networks timed one by one")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/bench_scg.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    params, x, y = make_problem(gen)
    n_networks = SEEDS * MEMBERS

    hand = mse_objective(x, y, batch_ndim=2)

    def autograd_loss(*p):
        return (mlp_forward(p, x) - y).square().mean((-2, -1))

    def batched(k):
        scg(None, params, iterations=k, batch_ndim=2, value_and_grad=hand)

    def batched_autograd(k):
        scg(autograd_loss, params, iterations=k, batch_ndim=2)

    stride = n_networks // args.loop_sample
    sample = [(i // MEMBERS, i % MEMBERS) for i in range(0, n_networks, stride)]

    def loop(k):
        for s, m in sample:
            p_one = [p[s, m] for p in params]
            scg(None, p_one, iterations=k, batch_ndim=0,
                value_and_grad=mse_objective(x[s, m], y[s, m], batch_ndim=0))

    batched(2)  # warm-up
    t_floor = best_of(lambda: floor_three_forwards(params, x), args.repeats)
    t_batched = per_iteration(batched, args.iterations, args.repeats)
    t_autograd = per_iteration(batched_autograd, args.iterations, args.repeats)
    t_loop = per_iteration(loop, args.iterations, args.repeats) * n_networks / len(sample)

    rows = [
        ("batched (hand-written gradient)", t_batched),
        ("batched (autograd)", t_autograd),
        (f"one network at a time (x{n_networks // len(sample)} of {len(sample)})", t_loop),
        ("floor: 3 tight forward passes", t_floor),
    ]
    print(f"SCG iteration, {SEEDS} seeds x {MEMBERS} members = {n_networks} networks "
          f"(5-{HIDDEN}-1 tanh), {SAMPLES} samples, float32, torch threads = {args.threads}")
    print(f"{'variant':<46}{'ms / iteration':>16}{'x floor':>10}")
    for name, t in rows:
        print(f"{name:<46}{1e3 * t:>16.1f}{t / t_floor:>10.2f}")
    speedup = t_loop / t_batched
    over_floor = t_batched / t_floor
    print(f"batched vs loop: {speedup:.1f}x faster (goal >= 5x); "
          f"batched vs floor: {over_floor:.2f}x (goal <= 2.5x); "
          f"autograd vs floor: {t_autograd / t_floor:.2f}x")
    result = {
        "benchmark": "bench_scg",
        "threads": args.threads,
        "networks": n_networks,
        "samples": SAMPLES,
        "hidden": HIDDEN,
        "dtype": "float32",
        "ms_per_iteration": {
            "batched": 1e3 * t_batched,
            "batched_autograd": 1e3 * t_autograd,
            "loop": 1e3 * t_loop,
            "floor_three_forwards": 1e3 * t_floor,
        },
        "batched_speedup_over_loop": speedup,
        "batched_over_floor": over_floor,
        "autograd_over_floor": t_autograd / t_floor,
        "goals": {"speedup_over_loop": 5.0, "max_over_floor": 2.5},
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
