"""``volatility train``: build configurations from the options and train them with progress bars."""

from __future__ import annotations

import argparse
import dataclasses
import time

from tqdm.auto import tqdm

from agents.crowd import CrowdQConfig
from agents.runs import RunStoreError
from agents.training import EpisodeProgress, train_swingup
from volatility.cli import parse_seeds
from volatility.errors import UsageError


def config_from_args(args: argparse.Namespace, ensemble_size: int) -> CrowdQConfig:
    """A :class:`CrowdQConfig` with the command line's overrides; UsageError if invalid."""
    overrides = {
        "ensemble_size": ensemble_size,
        "total_steps": args.steps,
        "scg_iterations": args.scg_iterations,
        "scg_rule": args.scg_rule,
        "sampling": args.sampling,
        "epsilon": args.epsilon,
        "steps_per_episode": args.steps_per_episode,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    try:
        config = CrowdQConfig(**overrides)
        if args.restitution is not None:
            config = dataclasses.replace(
                config, physics=dataclasses.replace(config.physics, restitution=args.restitution))
    except ValueError as error:
        raise UsageError(f"invalid option: {error}") from None
    return config


def run_training(args: argparse.Namespace) -> int:
    """Train every requested ensemble size in turn; print where the runs are."""
    if args.device != "cpu":
        raise UsageError(f"device {args.device!r} is not supported: this version trains the "
                         "swing-up on the CPU (use --device cpu)")
    if args.threads is not None and args.threads < 1:
        raise UsageError("--threads must be >= 1")
    if args.flush_every < 1:
        raise UsageError("--flush-every must be >= 1")
    if args.resume and args.force:
        raise UsageError("--resume and --force contradict each other: choose one")
    seeds = parse_seeds(args.seeds)
    sizes = args.ensemble_size
    if min(sizes) < 1:
        raise UsageError("--ensemble-size values must be >= 1")
    configs = [config_from_args(args, n) for n in sizes]
    for config in configs:
        started = time.perf_counter()
        try:
            paths = train_with_progress(config, seeds, args.out, resume=args.resume,
                                        force=args.force, flush_every=args.flush_every,
                                        threads=args.threads, progress=not args.no_progress)
        except RunStoreError as error:
            raise UsageError(str(error)) from None
        print(f"N_e={config.ensemble_size}: {len(paths)} runs in {args.out} "
              f"({time.perf_counter() - started:.0f} s)")
    return 0


def train_with_progress(config: CrowdQConfig, seeds: list[int], out, *, progress: bool = True,
                        **options) -> list:
    """:func:`agents.training.train_swingup` with a progress bar (steps, steps/s, solved seeds,
    the range of the latest evaluation returns)."""
    bar = tqdm(total=config.total_steps, unit="step", unit_scale=True, dynamic_ncols=True,
               desc=f"N_e={config.ensemble_size} x {len(seeds)} seeds", disable=not progress)

    def show(p: EpisodeProgress) -> None:
        if bar.n == 0 and p.step > config.steps_per_episode:
            # A resumed run: start the bar where it left off, so the rate counts only new steps.
            bar.n = bar.initial = p.step - config.steps_per_episode
        bar.update(p.step - bar.n)
        post = {"solved": f"{p.solved}/{p.seeds}"}
        if p.last_returns:
            post["eval"] = f"{min(p.last_returns):.0f}..{max(p.last_returns):.0f}"
        if p.flush_seconds is not None:
            post["flush"] = f"{p.flush_seconds:.2f}s"
        bar.set_postfix(post, refresh=False)

    try:
        return train_swingup(config, seeds, out, on_episode=show, **options)
    finally:
        bar.close()
