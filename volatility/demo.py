"""``volatility demo``: a small end-to-end run of the toolkit on this machine.

1. The simulator under three policies (no push, random, the reference swing-up controller),
   scored with the evaluation protocol, and a drawing of the controller's swing-up.
2. A short training of a single Q-learner (N_e = 1) and a crowd (N_e = 5) on two seeds each,
   written to the run store, with their evaluation returns summarised.
3. ``volatility analyze`` of those runs: Q surfaces, decision changes, majority size, churn.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from agents.controllers import SwingUpController
from agents.crowd import CrowdQConfig
from agents.envs import EVALUATION_STEPS, SwingUpPhysics, evaluate, render_state
from volatility.training import train_with_progress


def _random_policy(seed: int):
    generator = torch.Generator().manual_seed(seed)

    def policy(states: torch.Tensor) -> torch.Tensor:
        return torch.randint(-1, 2, (states.shape[0],), generator=generator).to(states.dtype)

    return policy


def simulate(out: Path, carts: int, steps: int) -> dict[str, float]:
    """Score three policies on ``carts`` fresh simulations; draw the controller's swing-up."""
    physics = SwingUpPhysics()
    policies = {
        "no push": lambda s: torch.zeros(s.shape[0], dtype=s.dtype),
        "random": _random_policy(0),
        "reference controller": SwingUpController(physics),
    }
    scores = {}
    for name, policy in policies.items():
        result = evaluate(policy, carts, steps, physics, record_states=name != "random")
        scores[name] = float(result.returns.float().mean())
        if name == "reference controller":
            frames = [render_state(result.states[k, 0].numpy(), physics)
                      for k in (0, 10, 20, 30, 40, min(steps, 200))]
            import matplotlib.image

            matplotlib.image.imsave(out / "swingup.png", np.concatenate(frames, axis=0))
    return scores


def run_demo(out: Path, carts: int = 30, steps: int = EVALUATION_STEPS,
             train_steps: int = 20_000, seeds: tuple[int, ...] = (0, 1)) -> None:
    """Run the demo into ``out`` and print what it did and where the files are."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    scores = simulate(out, carts, steps)
    print(f"Swing-up simulator: {carts} carts, {steps} steps each, mean evaluation return")
    for name, score in scores.items():
        print(f"  {name:<22}{score:>8.0f}   (at most {steps})")
    print(f"  drawing of the controller's swing-up: {out / 'swingup.png'}")

    print(f"\nTraining N_e = 1 and N_e = 5 on seeds {list(seeds)}, {train_steps} steps each")
    summary = {}
    for ensemble_size in (1, 5):
        config = CrowdQConfig(ensemble_size=ensemble_size, total_steps=train_steps,
                              evaluation_steps=steps)
        paths = train_with_progress(config, list(seeds), out / "runs", force=True)
        returns = []
        for path in paths:
            lines = (path / "evaluation.jsonl").read_text().splitlines()
            returns.append([json.loads(line)["return"] for line in lines])
        best = [max(r) for r in returns]
        summary[ensemble_size] = best
        print(f"  N_e = {ensemble_size}: best evaluation return per seed {best}, "
              f"last {[r[-1] for r in returns]}")
    print(f"  runs (checkpoints of every update, replay, records): {out / 'runs'}")

    print("\nDecision-space volatility of those runs (every update; `volatility analyze`):")
    from volatility.analyze_cli import run_analyze
    from volatility.cli import build_parser

    run_analyze(build_parser().parse_args([
        "analyze", str(out / "runs"), "--out", str(out / "analysis"), "--window", "all",
        "--grid", "theta=-3.1416:3.1416:32,theta_dot=-10:10:32", "--no-progress"]))
    print(f"\nDone in {time.perf_counter() - started:.0f} s. A full reproduction: "
          "docs/reproduction.md")
