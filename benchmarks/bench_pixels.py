"""The pixel crowd DQN's costs, measured side by side in one process.

* ``update``: one Adam update of an N_e-member crowd, each member its own minibatch of ``B``
  through the shared trunk and the stacked heads, against (a) one network trained on one
  minibatch of ``N_e * B`` (goal: the crowd within 1.5x), (b) the same trunk call with a Python
  loop over the members' heads, and (c) a loop over the members, each through the trunk and its
  head (goal: the crowd at least 5x faster than a loop), for N_e = 10 and 50. The variants run
  interleaved, repetition by repetition, so machine noise hits them alike.
* ``shares``: where a training episode's time goes (acting, rendering, updates, decision
  records, evaluation) for N_e = 1 and 10 on the default settings; the renderer's share counts
  every frame drawn (acting, sampled batches, evaluation); goals: rendering < 10%, decision
  records < 1/3 of training time.
* ``throughput``: env steps/s and samples/s with updates of a whole run (ours: N_e of
  ``--members`` on 64 x 24, 1 on 84 x 84, its decision records after every update included)
  beside Stable-Baselines3 DQN on the same frames at the same minibatch (128) and update rate
  (100 per 1000 steps): with the paper's CNN as its features extractor
  (``agents.sb3.paper_cnn``, the same network as ours) on both screens, and with its
  CnnPolicy's NatureCNN (which needs frames of 36 pixels or more) on 84 x 84; one torch thread
  (``--throughput-threads``), one episode of each in turn, median of ``--repeats``
  (``pip install -e ".[sb3]"``).

* ``projection``: one episode per ensemble size of a protocol (``--sizes``, ``--seeds`` in
  lockstep, ``--steps`` per run) on ``--device``, projected to the whole protocol's hours
  (what ``benchmarks/reproduce_pixels.sh`` prints before it starts).

    python benchmarks/bench_pixels.py [--threads 2] [--parts update,shares,throughput]
        [--repeats 5] [--members 1,10] [--json PATH]
    python benchmarks/bench_pixels.py --parts projection --device cuda --seeds 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import agents.algorithms.crowddqn as crowddqn
import agents.tasks.swingup.pixel_task as pixel_task
from agents.algorithms.crowddqn import CrowdDQN, CrowdDQNConfig
from agents.core.convnets import ConvCrowd
from agents.tasks import get as get_task

FRAMES = (2, 24, 64)


# --- one update ---------------------------------------------------------------------------------


def _adam(net: ConvCrowd) -> torch.optim.Adam:
    return torch.optim.Adam(net.params, lr=1e-3, foreach=False)


def _head(net: ConvCrowd, features: torch.Tensor, member: int) -> torch.Tensor:
    """Member ``member``'s head alone on ``features [B, F]``."""
    head = net.params[2 * len(net.conv):]
    z = features
    for i in range(len(head) // 2):
        z = z @ head[2 * i][member] + head[2 * i + 1][member]
        if i < len(head) // 2 - 1:
            z = torch.tanh(z)
    return z


def update_variants(members: int, batch: int) -> dict:
    """Closures doing one Adam update each, on the same shapes of data."""
    frames = torch.randint(0, 256, (members, batch, *FRAMES), dtype=torch.uint8)
    targets = torch.randn(members, batch)
    actions = torch.randint(0, 3, (members, batch))
    crowd, single = ConvCrowd(members, 3, FRAMES), ConvCrowd(1, 3, FRAMES)
    heads_loop, members_loop = ConvCrowd(members, 3, FRAMES), ConvCrowd(members, 3, FRAMES)
    opts = {k: _adam(n) for k, n in (("crowd", crowd), ("single", single),
                                      ("heads_loop", heads_loop),
                                      ("members_loop", members_loop))}

    def td(q, m=None):
        a = actions if m is None else actions[m]
        t = targets if m is None else targets[m]
        return (q.gather(-1, a.unsqueeze(-1)).squeeze(-1) - t).square().mean(-1).sum()

    def step(name, loss_fn):
        opts[name].zero_grad(set_to_none=True)
        loss_fn().backward()
        opts[name].step()

    def crowd_update():
        step("crowd", lambda: td(crowd.q_members(frames)))

    def single_update():
        flat = frames.reshape(1, members * batch, *FRAMES)
        step("single", lambda: (single.q_members(flat).gather(
            -1, actions.reshape(1, -1, 1)).squeeze(-1) - targets.reshape(1, -1)).square()
            .mean())

    def heads_loop_update():
        def loss():
            features = heads_loop.trunk(frames.reshape(members * batch, *FRAMES))
            features = features.reshape(members, batch, -1)
            return sum(td(_head(heads_loop, features[m], m), m) for m in range(members))
        step("heads_loop", loss)

    def members_loop_update():
        def loss():
            return sum(td(_head(members_loop, members_loop.trunk(frames[m]), m), m)
                       for m in range(members))
        step("members_loop", loss)

    return {"crowd": crowd_update, "single": single_update, "heads_loop": heads_loop_update,
            "members_loop": members_loop_update}


def measure_update(members: int, batch: int, repeats: int) -> dict:
    variants = update_variants(members, batch)
    for run in variants.values():  # warm-up
        run()
    times = {k: [] for k in variants}
    for _ in range(repeats):
        for name, run in variants.items():
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    best = {k: statistics.median(v) for k, v in times.items()}
    return {"members": members, "batch": batch, "seconds": best,
            "crowd_over_single": best["crowd"] / best["single"],
            "heads_loop_over_crowd": best["heads_loop"] / best["crowd"],
            "members_loop_over_crowd": best["members_loop"] / best["crowd"]}


# --- where an episode's time goes ---------------------------------------------------------------


class RenderClock:
    """Counts the seconds spent in the renderer, wherever the learner and the task call it."""

    def __init__(self):
        self.seconds = 0.0
        self.frames = 0
        self._saved = []

    def __enter__(self):
        for module in (crowddqn, pixel_task):
            original = module.render_grey

            def timed(*args, _original=original, **kwargs):
                t0 = time.perf_counter()
                out = _original(*args, **kwargs)
                self.seconds += time.perf_counter() - t0
                self.frames += len(out)
                return out

            self._saved.append((module, original))
            module.render_grey = timed
        return self

    def __exit__(self, *exc):
        for module, original in self._saved:
            module.render_grey = original


def measure_shares(members: int, episodes: int, settings=None, seeds: int = 1) -> dict:
    """Time training episodes of ``seeds`` in lockstep (after a warm-up one), every one with
    its evaluation amortised as the default config schedules it (every ``evaluation_every``
    episodes)."""
    config = CrowdDQNConfig(ensemble_size=members, evaluation_every=1)
    task = get_task("swingup-pixels", settings)
    learner = CrowdDQN(config, list(range(seeds)), task=task)
    learner.run_episode()
    totals = dict.fromkeys(("act", "render", "update", "record", "evaluate"), 0.0)
    wall = 0.0
    with RenderClock() as clock:
        for _ in range(episodes):
            result = learner.run_episode()
            for k, v in result.timings.items():
                totals[k] += v
            wall += result.wall_time
    every = CrowdDQNConfig().evaluation_every
    per_episode = {k: v / episodes for k, v in totals.items()}
    per_episode["evaluate"] /= every  # the default schedule evaluates every `every` episodes
    renders = clock.seconds / episodes - (1 - 1 / every) * _eval_render_share(learner)
    wall = wall / episodes - (1 - 1 / every) * totals["evaluate"] / episodes
    return {"members": members, "seeds": seeds, "episode_seconds": wall, "seconds": per_episode,
            "renderer_seconds": renders, "renderer_share": renders / wall,
            "record_share": per_episode["record"] / wall,
            "steps_per_second": seeds * config.steps_per_episode / wall}


def _eval_render_share(learner: CrowdDQN) -> float:
    """Renderer seconds of one evaluation (measured on its own)."""
    with RenderClock() as clock:
        learner.evaluate()
    return clock.seconds


# --- whole-run throughput beside Stable-Baselines3 ------------------------------------------------

SB3_NETS = {"paper": "SB3 DQN paper CNN", "nature": "SB3 DQN CnnPolicy"}
"""The SB3 rows: its DQN with our network (agents.sb3.paper_cnn) or with its NatureCNN."""
SCREENS = {"64x24": None, "84x84": {"screen": {"width": 84, "height": 84}}}


def ours_episode(members: int, settings):
    """One episode of ours (1000 steps, 100 updates, the decision records after every update,
    the weights once; no evaluation) of one seed on ``settings``' screen, as a closure."""
    config = CrowdDQNConfig(ensemble_size=members, evaluation_every=10**9)
    learner = CrowdDQN(config, [0], task=get_task("swingup-pixels", settings))
    return learner.run_episode


def sb3_model(net: str, screen: str, budget: int):
    """Stable-Baselines3 DQN on CartPoleSwingUpPixels-v0 at ``screen`` with our minibatch (128)
    and update rate (100 gradient steps per 1000 steps, each on a fresh minibatch), replay room
    for ``budget`` steps; ``net`` ``paper`` (our network: :mod:`agents.sb3.paper_cnn`) or
    ``nature`` (its CnnPolicy's NatureCNN, 84 x 84 only). None without SB3."""
    try:
        import gymnasium
        from stable_baselines3 import DQN
    except ImportError:
        return None
    import agents  # noqa: F401  (registers the envs)
    from agents.sb3.paper_cnn import paper_policy_kwargs
    from agents.tasks.swingup.pixels import Screen

    config = CrowdDQNConfig()
    width, height = (int(v) for v in screen.split("x"))
    env = gymnasium.make("agents:CartPoleSwingUpPixels-v0",
                         screen=Screen.fit(None, width, height))
    kwargs = paper_policy_kwargs(normalize_images=True) if net == "paper" else \
        {"normalize_images": True}
    return DQN("CnnPolicy", env, batch_size=config.batch_size, learning_starts=0,
               train_freq=(config.steps_per_episode, "step"),
               gradient_steps=config.replays_per_episode * config.adam_steps,
               buffer_size=budget, learning_rate=1e-3,
               gamma=config.gamma, exploration_initial_eps=0.1, exploration_final_eps=0.1,
               policy_kwargs=kwargs, device="cpu", verbose=0, seed=0)


def sb3_episode(model, callback=None):
    """One episode's worth of SB3 training (1000 steps and its 100 gradient steps)."""
    steps = CrowdDQNConfig().steps_per_episode

    def run():
        model.learn(total_timesteps=steps, reset_num_timesteps=False, callback=callback)
    return run


def record_run_verdict(model) -> str | None:
    """None if agents.sb3.RecordRun records this SB3 DQN (on its image observations), else why
    not (its own message): tried on one step of training into a scratch folder."""
    import tempfile

    from agents.sb3 import RecordRun, SB3RecordError

    with tempfile.TemporaryDirectory() as folder:
        try:
            model.learn(total_timesteps=1, reset_num_timesteps=False,
                        callback=RecordRun(folder, force=True))
        except SB3RecordError as error:
            return str(error)
    return None


def measure_throughput(members: list[int], repeats: int, threads: int) -> dict:
    """Env steps/s and samples/s (minibatch x members x updates per second) of ours (``members``
    on 64 x 24, N_e = 1 on 84 x 84) and SB3's DQN (our network on both screens, NatureCNN on
    84 x 84), one seed, ``threads`` torch
    threads; every contender built and warmed up first, then one episode of each in turn,
    ``repeats`` times (the median episode counts); ``load_average``: the 1, 5 and 15 minute
    load averages at the end."""
    torch.set_num_threads(threads)
    config = CrowdDQNConfig()
    per_episode = config.replays_per_episode * config.adam_steps
    budget = (repeats + 3) * config.steps_per_episode
    contenders: dict[tuple, tuple] = {}
    verdict = None
    for screen, settings in SCREENS.items():
        for m in members if screen == "64x24" else [1]:  # a crowd at 84 x 84: minutes
            contenders[("crowd DQN", screen, m)] = (ours_episode(m, settings), m)
        for net in ("paper",) + (("nature",) if screen == "84x84" else ()):
            model = sb3_model(net, screen, budget)
            if model is None:
                continue
            if net == "paper" and screen == "64x24":
                verdict = record_run_verdict(model)
            contenders[(SB3_NETS[net], screen, 1)] = (sb3_episode(model), 1)
    times: dict[tuple, list[float]] = {k: [] for k in contenders}
    for run, _ in contenders.values():  # warm-up
        run()
    for _ in range(repeats):
        for key, (run, _) in contenders.items():
            t0 = time.perf_counter()
            run()
            times[key].append(time.perf_counter() - t0)
    rows = []
    for (learner, screen, m), seconds in times.items():
        episode = statistics.median(seconds)
        rows.append({"learner": learner, "screen": screen, "members": m,
                     "episode_seconds": episode,
                     "steps_per_second": config.steps_per_episode / episode,
                     "samples_per_second": m * config.batch_size * per_episode / episode,
                     "records_decisions": learner == "crowd DQN"})
    return {"threads": threads, "repeats": repeats, "batch": config.batch_size,
            "updates_per_1000_steps": per_episode, "rows": rows,
            "sb3_installed": any(r["learner"] != "crowd DQN" for r in rows),
            "record_run_on_pixels": "records" if verdict is None else f"cannot: {verdict}",
            "load_average": list(_load())}


def _load() -> tuple[float, float, float]:
    import os

    return os.getloadavg()


# --- the full protocol's expected time ----------------------------------------------------------


def measure_projection(sizes: list[int], seeds: int, steps: int, device: str) -> dict:
    """Seconds of one training episode (1000 steps and their 100 updates, with the default
    schedule's share of an evaluation) for every ensemble size, ``seeds`` in lockstep on
    ``device``, after a warm-up episode; and the whole protocol's projected hours."""
    rows = []
    for members in sizes:
        config = CrowdDQNConfig(ensemble_size=members, total_steps=steps)
        learner = CrowdDQN(config, list(range(seeds)), task=get_task("swingup-pixels"),
                           device=device)
        learner.run_episode()
        t0 = time.perf_counter()
        result = learner.run_episode()
        episode = time.perf_counter() - t0 - result.timings["evaluate"]
        t0 = time.perf_counter()
        learner.evaluate()
        episode += (time.perf_counter() - t0) / config.evaluation_every
        rows.append({"members": members, "episode_seconds": episode,
                     "run_hours": episode * config.episodes / 3600})
    return {"device": device, "seeds": seeds, "steps": steps, "sizes": rows,
            "total_hours": sum(r["run_hours"] for r in rows)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--parts", default="update,shares,throughput",
                        help="comma-separated parts to run (default all)")
    parser.add_argument("--repeats", type=int, default=5, help="update repetitions (default 5)")
    parser.add_argument("--episodes", type=int, default=2,
                        help="episodes per shares/throughput measurement (default 2)")
    parser.add_argument("--batch", type=int, default=CrowdDQNConfig.batch_size,
                        help="per-member minibatch of the update part (default: the config's)")
    parser.add_argument("--members", default="1",
                        help="throughput: our ensemble sizes on 64x24 (default 1; e.g. 1,10)")
    parser.add_argument("--throughput-threads", type=int, default=1,
                        help="throughput: torch threads of every contender (default 1)")
    parser.add_argument("--sizes", default="1,5,10,20,50",
                        help="projection: the ensemble sizes (default 1,5,10,20,50)")
    parser.add_argument("--seeds", type=int, default=10,
                        help="projection: seeds per size, trained in lockstep (default 10)")
    parser.add_argument("--steps", type=int, default=CrowdDQNConfig.total_steps,
                        help="projection: steps per run (default the paper's 1.5e6)")
    parser.add_argument("--device", default="cpu", help="projection: torch device (default cpu)")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/bench_pixels.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    parts = set(args.parts.split(","))
    print(f"pixel crowd DQN, torch threads = {args.threads}, screen 64x24 unless said")
    result: dict = {"threads": args.threads}
    if "update" in parts:
        print(f"\none Adam update, {args.batch} samples per member (median of {args.repeats})")
        print(f"{'N_e':>5}{'crowd ms':>10}{'single ms':>11}{'crowd/single':>14}"
              f"{'heads loop/crowd':>18}{'members loop/crowd':>20}")
        result["update"] = []
        for members in (10, 50):
            r = measure_update(members, args.batch, args.repeats)
            result["update"].append(r)
            s = r["seconds"]
            print(f"{members:>5}{1e3 * s['crowd']:>10.1f}{1e3 * s['single']:>11.1f}"
                  f"{r['crowd_over_single']:>14.2f}{r['heads_loop_over_crowd']:>18.2f}"
                  f"{r['members_loop_over_crowd']:>20.2f}")
    if "shares" in parts:
        print("\nwhere an episode (1000 steps, 100 updates) goes, default settings")
        print(f"{'N_e':>5}{'seeds':>6}{'s/episode':>11}{'act':>7}{'render':>8}{'update':>8}"
              f"{'record':>8}{'eval':>7}{'renderer %':>12}{'records %':>11}{'steps/s':>9}")
        result["shares"] = []
        for members, seeds in ((1, 1), (1, 3), (10, 1), (10, 3)):
            r = measure_shares(members, args.episodes, seeds=seeds)
            result["shares"].append(r)
            s = r["seconds"]
            print(f"{members:>5}{seeds:>6}{r['episode_seconds']:>11.2f}{s['act']:>7.2f}"
                  f"{s['render']:>8.2f}"
                  f"{s['update']:>8.2f}{s['record']:>8.2f}{s['evaluate']:>7.2f}"
                  f"{100 * r['renderer_share']:>12.1f}{100 * r['record_share']:>11.1f}"
                  f"{r['steps_per_second']:>9.0f}")
    if "throughput" in parts:
        members = [int(v) for v in args.members.split(",")]
        r = measure_throughput(members, args.repeats, args.throughput_threads)
        result["throughput"] = r
        torch.set_num_threads(args.threads)
        print(f"\nwhole-run throughput (1000 steps and 100 updates of {r['batch']} samples per "
              f"member; no evaluation), one seed, torch threads = {r['threads']}, median of "
              f"{r['repeats']} episodes interleaved; load average at the end "
              f"{' '.join(f'{v:.2f}' for v in r['load_average'])}")
        print(f"{'learner':>20}{'screen':>7}{'N_e':>5}{'s/episode':>11}{'steps/s':>9}"
              f"{'samples/s':>11}  decision records")
        for row in r["rows"]:
            print(f"{row['learner']:>20}{row['screen']:>7}{row['members']:>5}"
                  f"{row['episode_seconds']:>11.2f}{row['steps_per_second']:>9.0f}"
                  f"{row['samples_per_second']:>11.0f}  "
                  f"{'every update' if row['records_decisions'] else 'none'}")
        if not r["sb3_installed"]:
            print("Stable-Baselines3 is not installed: pip install -e \".[sb3]\"")
        else:
            print(f"agents.sb3.RecordRun on SB3 DQN with image observations: "
                  f"{r['record_run_on_pixels']}")
    if "projection" in parts:
        sizes = [int(v) for v in args.sizes.split(",")]
        r = measure_projection(sizes, args.seeds, args.steps, args.device)
        result["projection"] = r
        print(f"\nthe protocol on {args.device}: {args.seeds} seeds x {args.steps} steps per size")
        print(f"{'N_e':>5}{'s/episode':>11}{'hours':>8}")
        for row in r["sizes"]:
            print(f"{row['members']:>5}{row['episode_seconds']:>11.2f}{row['run_hours']:>8.1f}")
        print(f"total: {r['total_hours']:.1f} hours")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
