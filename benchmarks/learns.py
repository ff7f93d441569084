"""Does the crowd DDPG learn with its default settings? Ours against SB3 TD3, same budget.

Issue 25's must-show "the default learns". On one gymnasium continuous-control task this trains,
one run after another in this one process:

* our DDPG (``agents/algorithms/ddpg.py``) with the preset ``--preset`` (default ``warm``, the
  defaults: rl-baselines3-zoo's TD3 settings as a crowd DDPG takes them and 1000 critic-only
  updates first, ``agents/algorithms/ddpg_config.py``; ``zoo`` without those, ``paper`` the
  paper's), for every critic count of ``--sizes`` (N_e) and every seed of ``--seeds``;
* Stable-Baselines3's TD3 with the zoo's settings for the task (:data:`ZOO`) on the same seeds;

all for the zoo's budget for the task (``--steps``, default its ``n_timesteps``: :data:`ZOO`).
Then every final policy is evaluated the same way: the deterministic actor for 10 episodes of
the environment's own time limit, reset with seeds 10 000 .. 10 009 (ours: the run's last
stored actor weights, read back through ``volatility``'s ``run.network(-1).act``; SB3:
``model.predict(obs, deterministic=True)``). A run's score is its mean return over those 10
episodes; a row of the table is the mean and the standard deviation (ddof 1) of the scores over
the seeds, their range, the wall seconds a run took to train and its updates per second (ours:
recording and the in-training evaluations included, as a run of the toolkit costs; SB3: bare
``learn``). For our runs it also gives the final saturated fraction: of the run's probe states
(``decisions.zarr/probe_state``), the fraction whose action at the last update lies within 1%
of the action range of a bound (``agents/core/saturation.py``; the highest over the action
components), the failure issue 25 starts from (1.00 for the old defaults); for SB3 the
same fraction of its deterministic actions on the probe states of our run of the seed.

Runs go to ``--out`` (default ``runs/learns/<env>``): ours to ``ddpg-<preset>/<run name>``
(``volatility`` reads them), SB3's to ``sb3-td3/s<seed>`` (``model.zip``, ``result.json``). The
script is resumable: a run of ours that is complete is skipped, one left unfinished is resumed
exactly (the driver's ``resume``); an SB3 run with a ``result.json`` for the same steps is
skipped, any other is trained again from the start (SB3 cannot continue a run exactly). The
table is printed and written, with every run's numbers, to
``benchmarks/results/learns_<env>_<preset>.json``. torch runs on one thread (``--threads``).

    python benchmarks/learns.py [--env Pendulum-v1] [--seeds 0 1 2] [--sizes 1 3]
        [--preset warm] [--steps 20000] [--out runs/learns/Pendulum-v1] [--no-sb3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import zarr

import volatility as vol
from agents.algorithms.ddpg_config import DDPGConfig
from agents.core.driver import group_paths, train_ddpg
from agents.core.saturation import saturated_fraction

TD3_ZOO = {"gamma": 0.98, "buffer_size": 200_000, "learning_starts": 10_000,
           "noise_std": 0.1, "train_freq": 1, "gradient_steps": 1, "learning_rate": 1e-3,
           "net_arch": [400, 300]}
"""rl-baselines3-zoo's ``hyperparams/td3.yml`` for the three tasks below (the same for each);
SB3's TD3 defaults otherwise: batch 256, tau 0.005, policy_delay 2, target_policy_noise 0.2,
target_noise_clip 0.5."""
ZOO = {"Pendulum-v1": {"n_timesteps": 20_000, **TD3_ZOO},
       "BipedalWalker-v3": {"n_timesteps": 1_000_000, **TD3_ZOO},
       "LunarLanderContinuous-v3": {"n_timesteps": 300_000, **TD3_ZOO}}
"""The zoo's TD3 settings per task: its budget ``n_timesteps`` and the hyper-parameters."""
EVAL_SEEDS = range(10_000, 10_010)
"""The resets of the 10 evaluation episodes of every final policy."""
RESULTS = Path(__file__).resolve().parent / "results"


# -- evaluation: the same episodes for every learner -------------------------------------------


def evaluate(env_id: str, act) -> list[float]:
    """The return of ``act(obs) -> action`` for one episode from each reset of
    :data:`EVAL_SEEDS` (the environment's own time limit)."""
    returns = []
    env = gym.make(env_id)
    try:
        for seed in EVAL_SEEDS:
            obs, _ = env.reset(seed=seed)
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


# -- ours ------------------------------------------------------------------------------------


def run_is_complete(path: Path, steps: int) -> bool:
    try:
        meta = json.loads((path / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("status") == "complete" and meta["config"]["total_steps"] == steps


def train_ours(env_id: str, preset: str, size: int, seed: int, steps: int, out: Path) -> dict:
    """Train (or resume, or skip) one run of our DDPG; its evaluation and costs."""
    config = DDPGConfig.preset(preset, ensemble_size=size, total_steps=steps)
    settings = {"env_id": env_id}
    (path,) = group_paths("ddpg", config, [seed], out, settings=settings)
    timings = out / "timings.json"  # wall seconds per run, over every call that trained it
    wall = json.loads(timings.read_text()) if timings.exists() else {}
    if not run_is_complete(path, steps):
        start = time.perf_counter()
        train_ddpg(config, [seed], out, settings=settings, threads=1, resume=True)
        wall[path.name] = wall.get(path.name, 0.0) + time.perf_counter() - start
        timings.write_text(json.dumps(wall, indent=1))

    run = vol.open_run(path)
    net = run.network(-1)  # the last stored actor weights
    returns = evaluate(env_id, lambda obs: net.act(np.asarray(obs, dtype=np.float32)))
    decisions = zarr.open_group(str(path / "decisions.zarr"), mode="r")
    low, high = run.meta["action_space"]["low"], run.meta["action_space"]["high"]
    saturated = saturated_fraction(decisions["action"][-1], low, high)  # [A] at the last update
    updates = run.meta["complete_updates"] - 1  # optimiser updates (update 0: the initial)
    seconds = wall.get(path.name)
    return {"learner": f"ours ({preset})", "ensemble_size": size, "seed": seed,
            "path": str(path), "probe_states": decisions["probe_state"][:].tolist(),
            "evaluated_update": int(net.update), "updates": updates,
            "returns": returns, "mean_return": float(np.mean(returns)),
            "wall_seconds": seconds, "updates_per_second": updates / seconds if seconds else None,
            "final_saturated_fraction": float(np.nanmax(saturated)),
            "final_saturated_fraction_per_component": [float(f) for f in saturated]}


# -- SB3 TD3 ---------------------------------------------------------------------------------


def train_sb3(env_id: str, seed: int, steps: int, out: Path,
              probe_states: list | None = None) -> dict:
    """Train (or skip) one SB3 TD3 run with the zoo's settings; its evaluation and costs, and
    its final saturated fraction on ``probe_states`` (those of our run of the seed) if given."""
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    folder = out / "sb3-td3" / f"s{seed}"
    result_file = folder / "result.json"
    done = json.loads(result_file.read_text()) if result_file.exists() else None
    if done is not None and done["steps"] == steps:
        model = TD3.load(folder / "model.zip", device="cpu")
    else:
        zoo = ZOO[env_id]
        n_actions = gym.make(env_id).action_space.shape[0]
        noise = NormalActionNoise(np.zeros(n_actions), zoo["noise_std"] * np.ones(n_actions))
        model = TD3("MlpPolicy", env_id, gamma=zoo["gamma"], buffer_size=zoo["buffer_size"],
                    learning_starts=zoo["learning_starts"], train_freq=zoo["train_freq"],
                    gradient_steps=zoo["gradient_steps"], learning_rate=zoo["learning_rate"],
                    action_noise=noise, policy_kwargs={"net_arch": zoo["net_arch"]},
                    seed=seed, device="cpu", verbose=0)
        start = time.perf_counter()
        model.learn(steps)
        done = {"steps": steps, "wall_seconds": time.perf_counter() - start,
                "updates": int(model._n_updates)}
        folder.mkdir(parents=True, exist_ok=True)
        model.save(folder / "model.zip")
        result_file.write_text(json.dumps(done, indent=1))

    returns = evaluate(env_id, lambda obs: model.predict(obs, deterministic=True)[0])
    saturated = None
    if probe_states is not None:
        actions = model.predict(np.asarray(probe_states, dtype=np.float32), deterministic=True)[0]
        space = model.action_space
        saturated = float(np.nanmax(saturated_fraction(actions.T, space.low, space.high)))
    return {"learner": "SB3 TD3 (zoo)", "ensemble_size": 2, "seed": seed, "path": str(folder),
            "updates": done["updates"], "returns": returns,
            "mean_return": float(np.mean(returns)), "wall_seconds": done["wall_seconds"],
            "updates_per_second": done["updates"] / done["wall_seconds"],
            "final_saturated_fraction": saturated}


# -- the table -------------------------------------------------------------------------------


def summarise(runs: list[dict]) -> list[dict]:
    """One row per (learner, N_e): the scores' mean, std (ddof 1), range; mean costs."""
    rows = []
    for key in dict.fromkeys((r["learner"], r["ensemble_size"]) for r in runs):
        group = [r for r in runs if (r["learner"], r["ensemble_size"]) == key]
        scores = np.array([r["mean_return"] for r in group])
        walls = [r["wall_seconds"] for r in group if r["wall_seconds"]]
        rates = [r["updates_per_second"] for r in group if r["updates_per_second"]]
        saturated = [r["final_saturated_fraction"] for r in group
                     if r["final_saturated_fraction"] is not None]
        rows.append({"learner": key[0], "ensemble_size": key[1],
                     "seeds": [r["seed"] for r in group],
                     "mean": float(scores.mean()),
                     "std": float(scores.std(ddof=1)) if len(scores) > 1 else 0.0,
                     "min": float(scores.min()), "max": float(scores.max()),
                     "wall_seconds": float(np.mean(walls)) if walls else None,
                     "updates_per_second": float(np.mean(rates)) if rates else None,
                     "final_saturated_fraction": float(np.mean(saturated)) if saturated
                     else None})
    return rows


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    lines = ["| learner | N_e | seeds | mean return | std | min .. max | wall s / run "
             "| updates/s | final saturated |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        n_e = "2 (twin)" if r["learner"].startswith("SB3") else str(r["ensemble_size"])
        lines.append(f"| {r['learner']} | {n_e} | {' '.join(map(str, r['seeds']))} "
                     f"| {r['mean']:.1f} | {r['std']:.1f} | {r['min']:.1f} .. {r['max']:.1f} "
                     f"| {num(r['wall_seconds'], '.0f')} | {num(r['updates_per_second'], '.0f')}"
                     f" | {num(r['final_saturated_fraction'], '.2f')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Pendulum-v1", choices=sorted(ZOO),
                        help="the gymnasium task (default Pendulum-v1)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                        help="seeds of every learner (default 0 1 2)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 3],
                        help="our critic counts N_e (default 1 3)")
    parser.add_argument("--preset", default="warm",
                        help="our DDPG preset (default warm, the defaults; zoo; paper)")
    parser.add_argument("--steps", type=int, default=None,
                        help="env steps per run (default: the zoo's n_timesteps for --env)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default runs/learns/<env>)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-sb3", action="store_true", help="train and evaluate ours only")
    parser.add_argument("--no-ours", action="store_true",
                        help="train and evaluate SB3's only (another process may train ours: "
                        "a last run with neither flag, every run complete, gives the whole "
                        "table)")
    args = parser.parse_args(argv)
    steps = args.steps or ZOO[args.env]["n_timesteps"]
    out = args.out or Path("runs/learns") / args.env
    torch.set_num_threads(args.threads)
    ours = "" if args.no_ours else f"ours ({args.preset}) with N_e {args.sizes}"
    sb3 = "" if args.no_sb3 else "SB3 TD3 (zoo)"
    print(f"{args.env}: {steps} steps per run, seeds {args.seeds}, "
          f"{' and '.join(filter(None, (ours, sb3)))}, into {out}; "
          f"torch threads {torch.get_num_threads()}, {os.cpu_count()} cores", flush=True)

    runs = []
    for size in [] if args.no_ours else args.sizes:
        for seed in args.seeds:
            runs.append(train_ours(args.env, args.preset, size, seed, steps,
                                   out / f"ddpg-{args.preset}"))
            r = runs[-1]
            print(f"ours N_e={size} seed {seed}: return {r['mean_return']:.1f}, "
                  f"{r['wall_seconds'] or float('nan'):.0f} s, "
                  f"saturated {r['final_saturated_fraction']:.2f}", flush=True)
    if not args.no_sb3:
        for seed in args.seeds:
            probe = next((r["probe_states"] for r in runs if r["seed"] == seed), None)
            runs.append(train_sb3(args.env, seed, steps, out, probe))
            r = runs[-1]
            print(f"SB3 TD3 seed {seed}: return {r['mean_return']:.1f}, "
                  f"{r['wall_seconds']:.0f} s", flush=True)
    for r in runs:
        r.pop("probe_states", None)  # the runs hold them

    rows = summarise(runs)
    print(table(rows))
    RESULTS.mkdir(exist_ok=True)
    result = {"env": args.env, "steps": steps, "preset": args.preset,
              "preset_settings": DDPGConfig.preset(args.preset).to_dict(),
              "sb3_td3_zoo": ZOO[args.env], "evaluation_seeds": list(EVAL_SEEDS),
              "machine": {"cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                          "platform": platform.platform(), "load_average": os.getloadavg()},
              "command": " ".join(["python", *sys.argv]), "rows": rows, "runs": runs}
    path = RESULTS / f"learns_{args.env}_{args.preset}.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # the driver stops at an episode's end: the run resumes exactly
        print("learns.py: stopped; the same command resumes our runs exactly (an unfinished "
              "SB3 run trains again)", file=sys.stderr)
        sys.exit(130)
