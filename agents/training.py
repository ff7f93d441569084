"""Train crowd-ensemble Q-learners and write them to the run store, with exact resume.

:func:`train_swingup` runs one configuration's seeds in lockstep (:class:`agents.crowd.CrowdQ`)
and streams every update, transition and record into one run directory per seed
(:mod:`agents.runs`), flushing every ``flush_every`` episodes and at the end.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from agents.crowd import CrowdQ, CrowdQConfig
from agents.nets import SWINGUP_ACTIONS, SWINGUP_INPUT_NAMES, SWINGUP_INPUT_SCALES
from agents.runs import (
    FORMAT,
    FORMAT_VERSION,
    RunGroupWriter,
    RunStoreError,
    environment_versions,
    read_run_json,
    run_name,
)

__all__ = ["train_swingup", "EpisodeProgress", "run_metadata", "TASK", "ALGORITHM"]

TASK = "swingup"
ALGORITHM = "crowdq"


@dataclass
class EpisodeProgress:
    """What a progress display gets after each episode."""

    step: int
    total_steps: int
    episode: int
    solved: int
    """Seeds whose evaluation has reached the threshold at least once."""
    seeds: int
    last_returns: list[float] | None
    flush_seconds: float | None
    """Duration of the flush that ended with this episode, if one did."""


def run_metadata(config: CrowdQConfig, seed: int, group: Sequence[int], threads: int,
                 network: dict[str, Any]) -> dict[str, Any]:
    """The fixed part of a run's ``run.json``."""
    import datetime as dt

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "algorithm": ALGORITHM,
        "task": TASK,
        "seed": seed,
        "ensemble_size": config.ensemble_size,
        "config": config.to_dict(),
        "environment": {"id": "CartPoleSwingUp-v0", "physics": config.to_dict()["physics"],
                        "state_variables": list(SWINGUP_INPUT_NAMES[:4]),
                        "state_units": ["m", "m/s", "rad", "rad/s"]},
        "network": {
            **{k: v for k, v in network.items() if k != "batch_shape"},
            "inputs": [{"name": n, "scale": s} for n, s in zip(SWINGUP_INPUT_NAMES,
                                                                SWINGUP_INPUT_SCALES)],
            "action_input": True,
            "actions": list(SWINGUP_ACTIONS),
            "output": "q",
        },
        "group": {"seeds": list(group), "threads": threads},
        "versions": environment_versions(),
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _run_names(config: CrowdQConfig, seeds: Sequence[int]) -> list[str]:
    return [run_name(TASK, ALGORITHM, config.ensemble_size, s) for s in seeds]


def _solved_so_far(writer: RunGroupWriter) -> list[bool]:
    """Whether each run has had a solved evaluation among its committed records."""
    out = []
    for run in writer.runs:
        n = run.meta["counts"]["evaluation_bytes"]
        text = (run.path / "evaluation.jsonl").read_bytes()[:n].decode()
        out.append(any(json.loads(line)["solved"] for line in text.splitlines() if line))
    return out


def train_swingup(
    config: CrowdQConfig,
    seeds: Sequence[int],
    out: Path,
    *,
    resume: bool = False,
    force: bool = False,
    flush_every: int = 10,
    threads: int | None = None,
    on_episode: Callable[[EpisodeProgress], None] | None = None,
    stop_after_episodes: int | None = None,
) -> list[Path]:
    """Train ``seeds`` of ``config`` in lockstep into ``out/<run name>/``; return the run dirs.

    ``resume`` continues existing unfinished runs exactly where their last flush left them
    (complete runs are left alone); ``force`` replaces existing runs. ``stop_after_episodes``
    stops early (after a flush) -- for tests and for splitting long runs.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    out = Path(out)
    seeds = list(seeds)
    names = _run_names(config, seeds)
    paths = [out / n for n in names]
    learner = CrowdQ(config, seeds)
    param_shapes = [tuple(p.shape[1:]) for p in learner.params]

    existing = [p for p in paths if (p / "run.json").exists()]
    if resume and existing:
        metas = [read_run_json(p) for p in existing]
        if all(m["status"] == "complete" for m in metas) and len(existing) == len(paths):
            return paths
        if len(existing) != len(paths):
            raise RunStoreError(f"only {len(existing)} of {len(paths)} runs of this group exist "
                                f"in {out}; resume them with the seeds they were started with")
        for m, p in zip(metas, paths):
            if m["group"]["seeds"] != seeds:
                raise RunStoreError(
                    f"{p} was trained in lockstep with seeds {m['group']['seeds']}; resume with "
                    "exactly those seeds so the checkpoints stay bit-identical")
            if CrowdQConfig.from_dict(m["config"]) != config:
                raise RunStoreError(f"{p} was trained with a different configuration; resume it "
                                    "with the options it was started with, or use --force")
        writer = RunGroupWriter.open_for_resume(paths)
        learner.restore(writer.resume_states(), writer.last_parameters(), writer.transitions())
    else:
        metas = [run_metadata(config, s, seeds, threads, learner.network) for s in seeds]
        writer = RunGroupWriter.create(out, names, metas, param_shapes, state_dim=4, force=force)
        writer.add_update(learner.params, step=0, episode=0, replay=0)

    with _graceful_stop() as stop:
        return _train_loop(config, learner, writer, paths, flush_every, on_episode,
                           stop_after_episodes, stop)


def _train_loop(config, learner, writer, paths, flush_every, on_episode, stop_after_episodes,
                stop):
    seeds = learner.seeds
    solved = _solved_so_far(writer)
    episodes_here = 0
    snapshot = None  # resume states matching what is buffered (whole episodes only)
    consistent = True  # False while an episode is half-way into the buffers
    try:
        while not learner.done:
            result = learner.run_episode()
            consistent = False
            for k, params in enumerate(result.updates, start=1):
                writer.add_update(params, step=result.step, episode=result.episode, replay=k)
            writer.add_transitions(result.transitions)
            writer.add_training([
                {"episode": result.episode, "step": result.step,
                 "return": float(result.training_return[i]),
                 "td_error": float(result.td_error[:, i].mean()) if len(result.td_error) else None,
                 "scg_loss": result.scg_loss[:, i].tolist(),
                 "wall_time": result.wall_time}
                for i in range(len(seeds))
            ])
            last = None
            if result.evaluation is not None:
                last = result.evaluation["return"].tolist()
                first_up = result.evaluation["first_up_step"].tolist()
                records = []
                for i, ret in enumerate(last):
                    solved[i] = solved[i] or ret >= config.solved_threshold
                    records.append({"episode": result.episode, "step": result.step,
                                    "update": result.episode * config.replays_per_episode,
                                    "return": ret, "first_up_step": int(first_up[i]),
                                    "solved": ret >= config.solved_threshold})
                writer.add_evaluation(records)
            episodes_here += 1
            snapshot = [learner.resume_state(i) for i in range(len(seeds))]
            consistent = True
            flush_seconds = None
            stopping = stop_after_episodes is not None and episodes_here >= stop_after_episodes
            if learner.done or stopping or result.episode % flush_every == 0:
                t0 = time.perf_counter()
                writer.flush(snapshot)
                flush_seconds = time.perf_counter() - t0
            if on_episode is not None:
                on_episode(EpisodeProgress(result.step, config.total_steps, result.episode,
                                           sum(solved), len(seeds), last, flush_seconds))
            if stopping:
                break
            if stop.requested:
                raise KeyboardInterrupt("stop requested")
    except KeyboardInterrupt:
        # Keep the whole episodes buffered, unless an episode or a flush was cut half-way.
        if snapshot is not None and consistent and not writer.flushing:
            writer.flush(snapshot)
        writer.finish("running")
        raise
    except Exception as error:
        if snapshot is not None and consistent and not writer.flushing:
            writer.flush(snapshot)
        writer.finish("failed", error=f"{type(error).__name__}: {error}")
        raise
    writer.finish("complete" if learner.done else "running")
    return paths


class _StopRequest:
    """Signal handler: the first Ctrl-C or SIGTERM asks training to stop after the current
    episode (flushed, resumable); a second one stops at once."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"signal {signum}")
        self.requested = True
        print("\nstopping after this episode (again to stop now)", file=sys.stderr)


@contextlib.contextmanager
def _graceful_stop():
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
