"""DDPG with a crowd of critics: its costs, measured side by side in one process.

* ``update``: one optimiser update (critics, actor, Polyak) of N_e stacked critics
  (:class:`agents.algorithms.ddpg.CrowdDDPG`) against the same update written as a Python loop
  over ``torch.nn`` critics (what Stable-Baselines3's ``ContinuousCritic`` does: a ``ModuleList``
  evaluated critic by critic, one optimiser over all of them), and against one critic
  (N_e = 1, plain DDPG). Goals: the stacked crowd >= 5x faster than the loop, and within 3x of
  one critic, for N_e = 10 and 50, with the paper's 400-300 networks and with small 64-64 ones
  (where per-call overhead, not arithmetic, dominates). The variants run interleaved,
  repetition by repetition. The
  loop is checked to compute the same update (same weights after one step, to float tolerance).
* ``throughput``: env steps/s of a whole run including its updates, for N_e = 1 and 10, beside
  Stable-Baselines3 with the same networks (400-300), minibatch, warm-up and update schedule
  (``pip install -e ".[sb3]"``), in three settings: the paper preset with the ``step`` schedule
  (one update per env step; steps/s is then updates/s, free of episode lengths) and with the
  ``episode`` schedule (100 updates after each episode, the authors'; episodes of different
  policies last differently long, so updates/s is shown too), both beside SB3's DDPG (one
  critic) and TD3 (``n_critics`` = N_e) with minibatch 128; and ``zoo``, the preset of the
  defaults' per-update cost (the defaults are ``zoo`` after their first 1000 critic-only
  updates: minibatch 256, the actor and targets every second update, one update per step)
  beside SB3's TD3 with the zoo's settings and ``n_critics`` = N_e (N_e = 1 too).
* ``records``: the decision records' share of training time (goal < 15%), from a short run of
  the default settings per N_e: the learner's own timings (``seconds`` in training.jsonl).

    python benchmarks/bench_ddpg.py [--threads 1] [--parts update,throughput,records]
        [--repeats 5] [--json PATH] [--device cpu]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

import agents.tasks
from agents.algorithms.ddpg import CrowdDDPG, DDPGConfig

ENV = "BipedalWalker-v3"


# --- one update: stacked critics against a loop over nn critics -----------------------------------


class LoopCritic(nn.Module):
    """One Lillicrap critic as torch.nn layers (the action joins the second layer)."""

    def __init__(self, params: list[torch.Tensor], member: int):
        super().__init__()
        self.layers = nn.ModuleList()
        for k in range(3):
            w, b = params[2 * k][member], params[2 * k + 1][member]
            layer = nn.Linear(w.shape[0], w.shape[1])
            with torch.no_grad():
                layer.weight.copy_(w.T)
                layer.bias.copy_(b)
            self.layers.append(layer)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.layers[0](s))
        h = torch.relu(self.layers[1](torch.cat((h, a), -1)))
        return self.layers[2](h)[..., 0]


class LoopUpdate:
    """The crowd's update with a Python loop over ``nn`` critics (SB3's ContinuousCritic way):
    the same math as :meth:`CrowdDDPG._update`, critic by critic."""

    def __init__(self, learner: CrowdDDPG):
        cfg = learner.config
        self.learner = learner
        m = cfg.ensemble_size
        self.critics = nn.ModuleList(LoopCritic(learner.critics.params, i) for i in range(m))
        self.targets = copy.deepcopy(self.critics)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=cfg.critic_learning_rate,
                                           weight_decay=cfg.critic_weight_decay, foreach=True)
        self.actor = [p.detach().clone().requires_grad_() for p in learner.actor.params]
        self.target_actor = [p.clone() for p in learner.target_actor]
        self.actor_opt = torch.optim.Adam(self.actor, lr=cfg.actor_learning_rate, foreach=True)
        self.rng = copy.deepcopy(learner.sample_rng)

    def _pi(self, params, s):
        h = torch.relu(s @ params[0] + params[1])
        h = torch.relu(h @ params[2] + params[3])
        return torch.tanh(h @ params[4] + params[5])

    def __call__(self) -> None:
        learner, cfg = self.learner, self.learner.config
        m, b = cfg.ensemble_size, cfg.batch_size
        index = torch.from_numpy(self.rng.integers(0, learner.replay_size, size=(m + 1, b)))
        batch = {k: v[index] for k, v in learner.replay.fields.items()}
        loss = 0.0
        for i, (critic, target) in enumerate(zip(self.critics, self.targets)):
            with torch.no_grad():
                s2 = batch["next_state"][i]
                y = batch["reward"][i] + cfg.gamma * (1 - batch["terminated"][i]) * target(
                    s2, self._pi(self.target_actor, s2))
            loss = loss + (critic(batch["state"][i], batch["action"][i]) - y).square().mean()
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        s = batch["state"][m]
        self.critics.requires_grad_(False)
        a = self._pi(self.actor, s)
        q = torch.stack([critic(s, a) for critic in self.critics]).mean(0)
        self.actor_opt.zero_grad(set_to_none=True)
        (-q.mean()).backward()
        self.actor_opt.step()
        self.critics.requires_grad_(True)
        with torch.no_grad():
            for t, p in zip(self.targets.parameters(), self.critics.parameters()):
                t.lerp_(p, cfg.tau)
            for t, p in zip(self.target_actor, self.actor):
                t.lerp_(p, cfg.tau)


def _warm_learner(members: int, device: str, hidden: tuple[int, int] = (400, 300)
                  ) -> CrowdDDPG:
    config = DDPGConfig.preset("paper", ensemble_size=members, warmup_steps=1000, hidden=hidden)
    learner = CrowdDDPG(config, 0, task=agents.tasks.get("gym", {"env_id": ENV}), device=device)
    learner.prepare()
    return learner


def check_loop_matches(device: str) -> float:
    """The loop's weights after one update against the stacked learner's: the largest
    difference of the critics' first layer."""
    learner = _warm_learner(3, device)
    loop = LoopUpdate(learner)
    loop()
    learner._update()
    return max(float((learner.critics.params[0][i] - c.layers[0].weight.T).abs().max().detach())
               for i, c in enumerate(loop.critics))


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_update(sizes: list[int], repeats: int, device: str,
                 hidden: tuple[int, int] = (400, 300)) -> list[dict]:
    """Seconds per update: stacked N_e, loop N_e, and one critic; interleaved repetitions."""
    single = _warm_learner(1, device, hidden)
    rows = []
    for members in sizes:
        stacked = _warm_learner(members, device, hidden)
        loop = LoopUpdate(_warm_learner(members, device, hidden))
        variants = {"stacked": stacked._update, "loop": loop, "one critic": single._update}
        times: dict[str, list[float]] = {k: [] for k in variants}
        for fn in variants.values():  # warm up
            fn()
        n = max(2, 40 // members)
        for _ in range(repeats):
            for name, fn in variants.items():
                _sync(device)
                t0 = time.perf_counter()
                for _ in range(n):
                    fn()
                _sync(device)
                times[name].append((time.perf_counter() - t0) / n)
        best = {k: statistics.median(v) for k, v in times.items()}
        rows.append({"hidden": list(hidden), "members": members,
                     "stacked_ms": 1e3 * best["stacked"],
                     "loop_ms": 1e3 * best["loop"], "one_critic_ms": 1e3 * best["one critic"],
                     "loop_over_stacked": best["loop"] / best["stacked"],
                     "stacked_over_one": best["stacked"] / best["one critic"]})
    return rows


# --- whole-run throughput beside Stable-Baselines3 ----------------------------------------------


SETTINGS = ("step", "episode", "zoo")
"""The throughput part's settings: the paper preset on either schedule, and the zoo preset."""


def _ours(members: int, setting: str, steps: int, warmup: int) -> dict:
    from agents.core.driver import train_ddpg

    if setting == "zoo":
        config = DDPGConfig.preset("zoo", ensemble_size=members, total_steps=steps,
                                   warmup_steps=warmup, evaluation_every=10 ** 6)
    else:
        config = DDPGConfig.preset("paper", ensemble_size=members, total_steps=steps,
                                   schedule=setting, warmup_steps=warmup,
                                   evaluation_every=10 ** 6)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        (path,) = train_ddpg(config, [0], Path(out), flush_every=10 ** 6)
        seconds = time.perf_counter() - t0
        meta = json.loads((path / "run.json").read_text())
    done = meta["counts"]["transitions"]
    return {"steps": done, "updates": meta["counts"]["updates"] - 1, "seconds": seconds}


def _sb3(kind: str, members: int, schedule: str, steps: int, warmup: int) -> dict:
    import gymnasium as gym
    from stable_baselines3 import DDPG, TD3
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    env = gym.make(ENV, max_episode_steps=1600)
    if schedule == "zoo":  # rl-baselines3-zoo's TD3 for the walker; SB3's TD3 defaults else
        model = TD3("MlpPolicy", env, policy_kwargs=dict(net_arch=[400, 300], n_critics=members),
                    learning_rate=1e-3, buffer_size=200_000, learning_starts=warmup,
                    batch_size=256, tau=0.005, gamma=0.98, train_freq=1, gradient_steps=1,
                    action_noise=NormalActionNoise(np.zeros(4), 0.1 * np.ones(4)), seed=0,
                    device="cpu")
        return _learned(model, steps)
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(4), 0.2 * np.ones(4), theta=0.15)
    common = dict(learning_rate=1e-3, buffer_size=steps + 2000, learning_starts=warmup,
                  batch_size=128, tau=1e-3, gamma=0.99, action_noise=noise, seed=0, device="cpu",
                  train_freq=(1, "episode") if schedule == "episode" else 1,
                  gradient_steps=100 if schedule == "episode" else 1)
    if kind == "DDPG":
        model = DDPG("MlpPolicy", env, policy_kwargs=dict(net_arch=[400, 300]), **common)
    else:
        model = TD3("MlpPolicy", env, policy_kwargs=dict(net_arch=[400, 300], n_critics=members),
                    policy_delay=1, target_policy_noise=0.0, **common)
    return _learned(model, steps)


def _learned(model, steps: int) -> dict:
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t0
    updates = int(model._n_updates)
    return {"steps": int(model.num_timesteps), "updates": updates, "seconds": seconds}


def bench_throughput(schedules: list[str], steps: int, warmup: int) -> list[dict]:
    rows = []
    try:
        import stable_baselines3  # noqa: F401
        have_sb3 = True
    except ImportError:
        have_sb3 = False
    for schedule in schedules:
        for members in (1, 10):
            runs = {f"ours N_e={members}": _ours(members, schedule, steps, warmup)}
            if have_sb3:
                kind = "DDPG" if members == 1 and schedule != "zoo" else "TD3"
                critics = f" n_critics={members}" if kind == "TD3" else ""
                runs[f"SB3 {kind}{critics}"] = _sb3(
                    kind, members, schedule, steps, warmup)
            for name, r in runs.items():
                rows.append({"schedule": schedule, "members": members, "learner": name,
                             **r, "steps_per_s": r["steps"] / r["seconds"],
                             "updates_per_s": r["updates"] / r["seconds"]})
    return rows


# --- the decision records' share -----------------------------------------------------------------


def bench_records(sizes: list[int], steps: int) -> list[dict]:
    """Share of training time spent recording, from the learner's own episode timings."""
    from agents.core.driver import train_ddpg

    rows = []
    for members in sizes:
        config = DDPGConfig(ensemble_size=members, total_steps=steps, warmup_steps=2000,
                            evaluation_every=5)
        with tempfile.TemporaryDirectory() as out:
            (path,) = train_ddpg(config, [0], Path(out), flush_every=10)
            lines = [json.loads(x) for x in (path / "training.jsonl").read_text().splitlines()]
        total = sum(line["wall_time"] for line in lines)
        parts = {k: sum(line["seconds"][k] for line in lines)
                 for k in ("act", "update", "record", "evaluate")}
        rows.append({"members": members, "episodes": len(lines), "seconds": total,
                     **{f"{k}_share": v / total for k, v in parts.items()}})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--parts", default="update,throughput,records",
                        help="comma-separated: update, throughput, records")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repetitions")
    parser.add_argument("--sizes", default="10,50", help="ensemble sizes of the update part")
    parser.add_argument("--steps", type=int, default=6000,
                        help="env steps of each throughput and records run (default 6000)")
    parser.add_argument("--settings", default=",".join(SETTINGS),
                        help="comma-separated settings of the throughput part: step, episode "
                        "(the paper preset on that schedule), zoo (the defaults' per-update "
                        "cost)")
    parser.add_argument("--device", default="cpu", help="torch device of the update part")
    parser.add_argument("--json", default="benchmarks/results/bench_ddpg.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    parts = args.parts.split(",")
    sizes = [int(s) for s in args.sizes.split(",")]
    out: dict = {"threads": args.threads, "device": args.device,
                 "torch": torch.__version__}
    print(f"torch {torch.__version__}, {args.threads} thread(s), device {args.device}")
    if "update" in parts:
        out["loop_check_max_diff"] = check_loop_matches(args.device)
        print(f"loop computes the same update: max |difference| {out['loop_check_max_diff']:.2e}")
        out["update"] = [row for hidden in ((400, 300), (64, 64))
                         for row in bench_update(sizes, args.repeats, args.device, hidden)]
        print(f"\n{'hidden':>8} {'N_e':>4} {'stacked ms':>11} {'loop ms':>9} "
              f"{'one critic ms':>14} {'loop/stacked':>13} {'stacked/one':>12}")
        for r in out["update"]:
            print(f"{'-'.join(map(str, r['hidden'])):>8} {r['members']:>4} "
                  f"{r['stacked_ms']:>11.2f} {r['loop_ms']:>9.2f} "
                  f"{r['one_critic_ms']:>14.2f} {r['loop_over_stacked']:>13.2f} "
                  f"{r['stacked_over_one']:>12.2f}")
    if "throughput" in parts:
        out["throughput"] = bench_throughput(args.settings.split(","), args.steps, 2000)
        print(f"\n{'settings':>8} {'learner':<22} {'steps':>6} {'updates':>8} {'steps/s':>8} "
              f"{'updates/s':>10}")
        for r in out["throughput"]:
            print(f"{r['schedule']:>8} {r['learner']:<22} {r['steps']:>6} {r['updates']:>8} "
                  f"{r['steps_per_s']:>8.1f} {r['updates_per_s']:>10.1f}")
    if "records" in parts:
        out["records"] = bench_records([1, 10], max(args.steps, 12000))
        print(f"\n{'N_e':>4} {'episodes':>9} {'seconds':>8} {'act':>6} {'update':>7} "
              f"{'record':>7} {'evaluate':>9}")
        for r in out["records"]:
            print(f"{r['members']:>4} {r['episodes']:>9} {r['seconds']:>8.1f} "
                  f"{r['act_share']:>6.1%} {r['update_share']:>7.1%} {r['record_share']:>7.1%} "
                  f"{r['evaluate_share']:>9.1%}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
