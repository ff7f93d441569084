"""Train crowd-ensemble Q-learners and write them to the run store, with exact resume.

:func:`train_swingup` runs one configuration's seeds in lockstep (:class:`agents.algorithms.crowdq.CrowdQ`)
and streams every update, transition and record into one run directory per seed
(:mod:`agents.core.store`), flushing every ``flush_every`` episodes and at the end.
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

from agents.algorithms.crowdq import CrowdQ, CrowdQConfig
from agents.core.nets import SWINGUP_ACTIONS, SWINGUP_INPUT_NAMES, SWINGUP_INPUT_SCALES
from agents.core.store import (
    FORMAT,
    FORMAT_VERSION,
    RunGroupWriter,
    RunStoreError,
    environment_versions,
    exists_error,
    lock_runs,
    read_run_json,
    run_contents,
    run_name,
)

__all__ = ["train_swingup", "plan_group", "Plan", "flat_settings", "EpisodeProgress",
           "run_metadata", "TASK", "ALGORITHM"]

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


def flat_settings(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"physics": {"restitution": 0.5}}`` -> ``{"physics.restitution": 0.5}`` (a saved
    config's settings by dotted name, as refusals and the report name them)."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(flat_settings(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@dataclass(frozen=True)
class Plan:
    """What training a group will do with the run directories it finds (:func:`plan_group`)."""

    action: str
    """``create`` (no runs yet), ``replace`` (``--force``, or runs never flushed), ``resume``
    (continue unfinished runs; also to a changed ``total_steps``), ``extend`` (complete runs to a
    larger ``total_steps``) or ``complete`` (nothing to do)."""
    existing: int = 0
    """How many of the group's runs exist."""


def plan_group(config: CrowdQConfig, seeds: Sequence[int], out: Path, *, resume: bool = False,
               force: bool = False) -> Plan:
    """Decide what :func:`train_swingup` would do with ``out``'s runs, changing nothing.

    Raise :class:`RunStoreError` with a one-line message where it would refuse: runs that exist
    without ``--resume`` or ``--force``; a resume with other seeds, other settings (the message
    names the setting and its stored value), fewer steps than already trained, or a run.json
    this version cannot read.
    """
    seeds = list(seeds)
    paths = [Path(out) / n for n in _run_names(config, seeds)]
    present = ["run.json" in (run_contents(p) or ()) for p in paths]
    if not any(present):
        return Plan("create")
    if force:
        return Plan("replace", sum(present))
    metas = [read_run_json(p) if here else None for p, here in zip(paths, present)]
    if not resume:
        path, meta = next((p, m) for p, m in zip(paths, metas) if m is not None)
        raise exists_error(path, meta.get("status", "unknown"))
    never_flushed = all(m is None or m["counts"].get("flushes", 0) == 0 for m in metas)
    if never_flushed:
        return Plan("replace", sum(present))  # killed before its first flush: nothing to keep
    if not all(present):
        raise RunStoreError(f"only {sum(present)} of {len(paths)} runs of this group exist in "
                            f"{out}; resume them with the seeds they were started with")
    asked = flat_settings(config.to_dict())
    for path, meta in zip(paths, metas):
        group = meta.get("group")
        if not isinstance(group, dict) or not isinstance(group.get("seeds"), list):
            raise RunStoreError(f"{path / 'run.json'} has no 'group' with the seeds trained in "
                                "lockstep, so it cannot be resumed exactly; retrain with --force")
        if group["seeds"] != seeds:
            raise RunStoreError(
                f"{path} was trained in lockstep with seeds {group['seeds']}; resume with "
                "exactly those seeds so the checkpoints stay bit-identical")
        try:
            stored = CrowdQConfig.from_dict(meta["config"])
        except (TypeError, ValueError) as error:
            raise RunStoreError(f"{path / 'run.json'} has a config this version cannot resume "
                                f"({error}); retrain with --force") from None
        kept = flat_settings(stored.to_dict())
        for key in sorted(asked):
            if key != "total_steps" and kept.get(key) != asked[key]:
                raise RunStoreError(
                    f"{path} was trained with {key} = {kept.get(key)!r}, not {asked[key]!r}; "
                    "resume with the options it was started with, or retrain with --force")
    stored = CrowdQConfig.from_dict(metas[0]["config"])
    done = min(int((m.get("resume") or {}).get("step", 0)) for m in metas)
    if config.total_steps < done:
        raise RunStoreError(f"{paths[0]} has trained {done} steps already; --steps "
                            f"{config.total_steps} would shorten it: give --steps >= {done}, or "
                            "retrain with --force")
    complete = all(m.get("status") == "complete" for m in metas)
    if not complete:
        return Plan("resume", len(paths))
    if config.total_steps == stored.total_steps:
        return Plan("complete", len(paths))
    if stored.total_steps % stored.steps_per_episode or stored.episodes % stored.evaluation_every:
        raise RunStoreError(
            f"{paths[0]} ended with a short episode or an unscheduled evaluation (total_steps "
            f"{stored.total_steps}), so training on would not match a run trained to "
            f"{config.total_steps} from the start; retrain with --force")
    return Plan("extend", len(paths))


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

    ``resume`` continues existing unfinished runs exactly where their last flush left them, and
    extends complete runs to a larger ``config.total_steps`` (bit-identical to training that
    long from the start); ``force`` replaces existing runs. Each run directory is locked while
    training (``RUN/.lock``): a second writer is refused. ``stop_after_episodes`` stops early
    (after a flush) -- for tests and for splitting long runs. Store faults (a damaged run, a
    full disk) raise :class:`RunStoreError` with a one-line message; what was flushed is kept.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    out = Path(out)
    seeds = list(seeds)
    names = _run_names(config, seeds)
    paths = [out / n for n in names]
    try:
        with lock_runs(paths):
            plan = plan_group(config, seeds, out, resume=resume, force=force)
            if plan.action == "complete":
                return paths
            learner = CrowdQ(config, seeds)
            if plan.action in ("resume", "extend"):
                writer = RunGroupWriter.open_for_resume(
                    paths, config_updates={"total_steps": config.total_steps})
                learner.restore(writer.resume_states(), writer.last_parameters(),
                                writer.transitions())
            else:
                param_shapes = [tuple(p.shape[1:]) for p in learner.params]
                metas = [run_metadata(config, s, seeds, threads, learner.network) for s in seeds]
                writer = RunGroupWriter.create(out, names, metas, param_shapes, state_dim=4,
                                               force=True)
                writer.add_update(learner.params, step=0, episode=0, replay=0)
            with _graceful_stop() as stop:
                return _train_loop(config, learner, writer, paths, flush_every, on_episode,
                                   stop_after_episodes, stop)
    except OSError as error:
        where = error.filename or out
        raise RunStoreError(
            f"cannot write {where} ({error.strerror or error}); every run is intact up to its "
            "last flush: fix that (free some space, permissions) and continue with --resume"
        ) from None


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
            if stop.requested and not learner.done:
                raise KeyboardInterrupt("stop requested")
    except KeyboardInterrupt:
        # Keep the whole episodes buffered, unless an episode or a flush was cut half-way.
        if snapshot is not None and consistent and not writer.flushing:
            writer.flush(snapshot)
        flushed = consistent and not writer.flushing and writer.pending_updates == 0
        writer.finish("complete" if learner.done and flushed else "running")
        raise
    except Exception as error:
        with contextlib.suppress(OSError):  # a full disk may refuse these writes too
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
