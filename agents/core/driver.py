"""Train learners and write them to the run store, with exact resume: one driver for all.

:func:`train` runs any :class:`agents.core.learner.Learner` (a lockstep group of seeds) on its
task and streams every update, transition and record into one run directory per seed
(:mod:`agents.core.store`), flushing every ``flush_every`` episodes and at the end; it locks the
runs, decides what to do with runs already there (:func:`plan_runs`), stops gracefully on
Ctrl-C / SIGTERM and resumes bit-identically. :func:`train_group` and :func:`plan_group`
train and plan any algorithm of the registry (:mod:`agents.core.registry`) through it;
:func:`train_swingup`, :func:`train_pixels` and :func:`train_ddpg` are the built-in three.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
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

from agents.core.divergence import Diverged, check_records, stop_diverged
from agents.core.learner import Learner
from agents.core.plan import Plan, flat_settings, plan_runs, run_settings
from agents.core.registry import algorithm
from agents.core.store import (
    FORMAT,
    WRITTEN_VERSION,
    RunGroupWriter,
    RunStoreError,
    environment_versions,
    lock_runs,
    run_name,
)
from agents.tasks import TaskSpec
from agents.tasks.swingup import SwingUpPhysics, SwingUpTask

__all__ = ["train", "train_group", "plan_group", "group_paths", "plan_runs", "Plan",
           "flat_settings", "run_settings", "EpisodeProgress", "run_metadata", "check_device",
           "swingup_task", "run_names", "TASK", "ALGORITHM", "train_swingup", "train_pixels",
           "train_ddpg", "plan_ddpg"]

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
    saturated: list[float] | None = None
    """Per seed, the highest over the action components of the fraction of probe actions
    within 1% of a bound at the episode's last update (:mod:`agents.core.saturation`), where
    the learner reports it (``EpisodeResult.extra["saturated_fraction"]``: box learners)."""


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch device; a one-line ``ValueError`` naming the available devices if
    torch cannot use it (``cuda`` without a GPU, a malformed name)."""
    available = ["cpu", *(f"cuda:{i}" for i in range(torch.cuda.device_count()))]
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}; available: {', '.join(available)}") from None
    if chosen.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} is not available: torch sees no GPU "
                             f"(available: {', '.join(available)})")
        if chosen.index is not None and chosen.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} does not exist (available: "
                             f"{', '.join(available)})")
    elif chosen.type != "cpu":
        raise ValueError(f"device {device!r} is not supported; available: "
                         f"{', '.join(available)}")
    return chosen


def run_metadata(learner: Learner, task: TaskSpec, seed: int, group: Sequence[int],
                 threads: int, algorithm: str) -> dict[str, Any]:
    """The fixed part of a run's ``run.json`` (format 2; the writer adds ``stores``,
    ``checkpoint_every``, ``decision_records``, status and counts)."""
    meta = {
        "format": FORMAT,
        "format_version": WRITTEN_VERSION,
        "algorithm": algorithm,
        "task": task.to_meta(),
        "action_space": dict(task.action_space),
        "decision_model": learner.decision_model(),
        "seed": seed,
        "ensemble_size": int(getattr(learner.config, "ensemble_size", 1)),
        "config": learner.config.to_dict(),
        "group": {"seeds": list(group), "threads": threads},
        "versions": environment_versions(),
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
    records = getattr(learner, "decision_records", None)
    grid = getattr(learner, "decision_records_grid", None)
    if records is not None:  # the learner describes its records itself
        meta["decision_records"] = records()
    elif grid is not None:  # the probe states are a regular grid: say which
        spec = learner.stores()["decisions.zarr"]
        meta["decision_records"] = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": list(spec.arrays), "grid": grid()}
    return meta


def _solved_so_far(writer: RunGroupWriter) -> list[bool]:
    """Whether each run has had a solved evaluation among its committed records."""
    out = []
    for run in writer.runs:
        n = run.meta["counts"]["evaluation_bytes"]
        text = (run.path / "evaluation.jsonl").read_bytes()[:n].decode()
        out.append(any(json.loads(line)["solved"] for line in text.splitlines() if line))
    return out


def swingup_task(config: Any, physics: SwingUpPhysics | None = None) -> SwingUpTask:
    """The swing-up under ``physics`` (default: :class:`SwingUpPhysics`'s), evaluated as
    ``config`` says (its ``evaluation_steps`` and ``solved_threshold``)."""
    return SwingUpTask(physics, evaluation_steps=config.evaluation_steps,
                       solved_threshold=config.solved_threshold)


def run_names(config: Any, seeds: Sequence[int]) -> list[str]:
    """The run directory names of ``seeds`` of a swing-up ``config``."""
    return [run_name(TASK, ALGORITHM, config.ensemble_size, s) for s in seeds]


def group_paths(kind: str, config: Any, seeds: Sequence[int], out: Path,
                settings: dict[str, Any] | None = None) -> list[Path]:
    """The run directories the algorithm ``kind`` (:func:`agents.core.registry.algorithm`)
    writes for ``seeds`` of ``config`` on the task of ``settings`` in ``out``."""
    spec = algorithm(kind)
    task = spec.make_task(config, settings)
    return [Path(out) / n for n in spec.run_names(task, config, seeds)]


def plan_group(kind: str, config: Any, seeds: Sequence[int], out: Path, *,
               settings: dict[str, Any] | None = None, resume: bool = False,
               force: bool = False, decode: bool = True) -> list[Plan]:
    """:func:`plan_runs` for each lockstep group :func:`train_group` would train (one for an
    algorithm whose seeds train in lockstep, one per seed otherwise), changing nothing."""
    spec = algorithm(kind)
    plans = []
    for chunk in spec.chunks(seeds):
        task = spec.make_task(config, settings)
        paths = [Path(out) / n for n in spec.run_names(task, config, chunk)]
        plans.append(plan_runs(config, task, chunk, paths, resume=resume, force=force,
                               decode=decode))
    return plans


def train_group(
    kind: str,
    config: Any,
    seeds: Sequence[int],
    out: Path,
    *,
    settings: dict[str, Any] | None = None,
    device: str | torch.device = "cpu",
    resume: bool = False,
    force: bool = False,
    flush_every: int = 10,
    threads: int | None = None,
    on_episode: Callable[[EpisodeProgress], None] | None = None,
    on_seed: Callable[[int], None] | None = None,
    stop_after_episodes: int | None = None,
    on_flush: Callable[[list[Path]], None] | None = None,
    **options: Any,
) -> list[Path]:
    """Train ``seeds`` of ``config`` with the registered algorithm ``kind``
    (:func:`agents.core.registry.algorithm`) on its task with ``settings`` (run.json
    ``task.settings``; ``None``: the task's defaults) into ``out/<run name>/``; return the run
    dirs. Seeds train in lockstep, or one after another where the algorithm says so
    (``on_seed(seed)`` is then called as each starts; each builds its own task). ``device``
    runs the networks and updates (simulators stay on the CPU); ``options`` go to the
    learner's factory. The rest is :func:`train`."""
    spec = algorithm(kind)
    device = check_device(device)
    if threads is not None:  # before the learner is built (a pixel learner renders its grid)
        torch.set_num_threads(threads)
    if not spec.lockstep:  # a task it cannot train is refused before the first seed
        spec.make_task(config, settings)
    paths: list[Path] = []
    for chunk in spec.chunks(seeds):
        if on_seed is not None and not spec.lockstep:
            on_seed(chunk[0])
        task = spec.make_task(config, settings)  # each group chooses its own grid, reference
        learner = spec.learner(task, config, chunk, device, **options)
        paths += train(learner, task, out, spec.run_names(task, config, chunk),
                       algorithm=spec.algorithm, resume=resume, force=force,
                       flush_every=flush_every, threads=threads, on_episode=on_episode,
                       stop_after_episodes=stop_after_episodes, on_flush=on_flush)
    return paths


def train_swingup(config: Any, seeds: Sequence[int], out: Path, *,
                  physics: SwingUpPhysics | None = None, probe_states: Any = None,
                  record_q: bool = False, **options: Any) -> list[Path]:
    """:func:`train_group` of ``swingup`` (crowd Q-learning by SCG) under ``physics``
    (default :class:`SwingUpPhysics`'s). ``probe_states [P, 4]`` keeps decision records (each
    member's greedy action there after every update; with ``record_q`` its Q of every action
    too)."""
    settings = None if physics is None else dataclasses.asdict(physics)
    return train_group("swingup", config, seeds, out, settings=settings,
                       probe_states=probe_states, record_q=record_q, **options)


def train_pixels(config: Any, seeds: Sequence[int], out: Path, **options: Any) -> list[Path]:
    """:func:`train_group` of ``swingup-pixels`` (the crowd DQN from frames; ``settings``:
    the physics and the screen)."""
    return train_group("swingup-pixels", config, seeds, out, **options)


def train_ddpg(config: Any, seeds: Sequence[int], out: Path, **options: Any) -> list[Path]:
    """:func:`train_group` of ``ddpg`` (a crowd of critics on the gym Box task of
    ``settings``; default BipedalWalker-v3), one seed after another."""
    return train_group("ddpg", config, seeds, out, **options)


def plan_ddpg(config: Any, seeds: Sequence[int], out: Path, **options: Any) -> list[Plan]:
    """:func:`plan_group` of ``ddpg`` (one plan per seed)."""
    return plan_group("ddpg", config, seeds, out, **options)


def train(
    learner: Learner,
    task: TaskSpec,
    out: Path,
    names: Sequence[str],
    *,
    algorithm: str,
    resume: bool = False,
    force: bool = False,
    flush_every: int = 10,
    threads: int | None = None,
    on_episode: Callable[[EpisodeProgress], None] | None = None,
    stop_after_episodes: int | None = None,
    on_flush: Callable[[list[Path]], None] | None = None,
) -> list[Path]:
    """Train ``learner`` (a lockstep group, one run per seed) on ``task`` into ``out/<name>``
    for each of ``names`` (one per seed); return the run directories.

    ``resume`` continues existing unfinished runs exactly where their last flush left them, and
    extends complete runs to a larger ``config.total_steps`` (bit-identical to training that
    long from the start); ``force`` replaces existing runs. Each run directory is locked while
    training (``RUN/.lock``): a second writer is refused. ``stop_after_episodes`` stops early
    (after a flush) -- for tests and for splitting long runs. ``on_flush(paths)`` is called
    after every flush and after the final status is written (a mirror to object storage
    uploads then: :mod:`agents.core.remote`). Store faults (a damaged run, a full disk) raise
    :class:`RunStoreError` in one line; what was flushed is kept. ``learner`` must be fresh.
    """
    if len(names) != len(learner.seeds):
        raise ValueError(f"give one run name per seed: {len(names)} names, "
                         f"{len(learner.seeds)} seeds")
    if threads is not None:
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    out = Path(out)
    seeds = list(learner.seeds)
    paths = [out / n for n in names]
    config = learner.config
    try:
        with lock_runs(paths):
            # Every check (the full integrity check included) before anything is written.
            plan = plan_runs(config, task, seeds, paths, resume=resume, force=force,
                             decision_model=learner.decision_model())
            if plan.action == "complete":
                return paths
            if plan.action in ("resume", "extend"):
                # The plan has just checked every run in full, under these locks; the learner
                # restores before the writer changes a byte (a refusal leaves the runs as they
                # were, run.json included).
                writer = RunGroupWriter.open_for_resume(
                    paths, config_updates={"total_steps": config.total_steps}, check=False,
                    restore=lambda opened: _restore(learner, opened))
            else:
                # A learner may act before its stores exist (DDPG's warm-up draws the probe set).
                early = learner.prepare() if hasattr(learner, "prepare") else []
                metas = [run_metadata(learner, task, s, seeds, threads, algorithm)
                         for s in seeds]
                writer = RunGroupWriter.create(out, names, metas, learner.stores(), force=True,
                                               checkpoint_every=learner.checkpoint_every)
                writer.add_update(learner.checkpoint(), step=0, episode=0, replay=0,
                                  decisions=learner.decision_record())
                for result in early:
                    _write_episode(writer, result)
            with _graceful_stop() as stop:
                return _train_loop(learner, writer, paths, flush_every, on_episode,
                                   stop_after_episodes, stop, on_flush or (lambda paths: None))
    except OSError as error:
        where = error.filename or out
        raise RunStoreError(
            f"cannot write {where} ({error.strerror or error}); every run is intact up to its "
            "last flush: fix that (free some space, permissions) and continue with --resume"
        ) from None


def _restore(learner: Learner, writer: RunGroupWriter) -> None:
    """``learner`` continued from the runs ``writer`` opened; a one-line ``RunStoreError``
    where their run.json and arrays do not make a state it can continue from exactly."""
    try:
        learner.restore(writer.resume_states(), writer.last_checkpoint(), writer.transitions())
    except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as error:
        where = writer.runs[0].path / "run.json"
        raise RunStoreError(f"{where}: its resume state does not fit its arrays "
                            f"({type(error).__name__}: {' '.join(str(error).split())}), so it "
                            "cannot be resumed exactly; restore the run from a copy, or retrain "
                            "with --force") from None


def _write_episode(writer: RunGroupWriter, result) -> None:
    """Buffer one episode: its updates (and decision records), transitions and records."""
    check_records(writer, result)  # before anything is buffered: standard JSON only
    decisions = result.decisions or [None] * len(result.updates)
    for k, (arrays, record) in enumerate(zip(result.updates, decisions), start=1):
        writer.add_update(arrays, step=result.step, episode=result.episode, replay=k,
                          decisions=record)
    writer.add_transitions(result.transitions)
    writer.add_training(result.training)
    if result.evaluation is not None:
        writer.add_evaluation(result.evaluation)


def _train_loop(learner, writer, paths, flush_every, on_episode, stop_after_episodes, stop,
                on_flush):
    seeds = learner.seeds
    if learner.done and writer.pending_updates:  # done by what the learner did beforehand
        writer.flush([learner.resume_state(i) for i in range(len(seeds))])
        on_flush(paths)
    solved = _solved_so_far(writer)
    episodes_here = 0
    # Resume states matching what is buffered (whole episodes only); ``start``: before any.
    snapshot, start = None, [learner.resume_state(i) for i in range(len(seeds))]
    consistent = True  # False while an episode is half-way into the buffers
    try:
        while not learner.done:
            result = learner.run_episode()
            consistent = False
            _write_episode(writer, result)
            last = None
            if result.evaluation is not None:
                last = [float(r["return"]) for r in result.evaluation]
                solved = [s or bool(r["solved"]) for s, r in zip(solved, result.evaluation)]
            episodes_here += 1
            snapshot = [learner.resume_state(i) for i in range(len(seeds))]
            consistent = True
            flush_seconds = None
            stopping = stop_after_episodes is not None and episodes_here >= stop_after_episodes
            if learner.done or stopping or result.episode % flush_every == 0:
                t0 = time.perf_counter()
                writer.flush(snapshot)
                on_flush(paths)
                flush_seconds = time.perf_counter() - t0
            if on_episode is not None:
                on_episode(EpisodeProgress(result.step, learner.config.total_steps,
                                           result.episode, sum(solved), len(seeds), last,
                                           flush_seconds,
                                           result.extra.get("saturated_fraction")))
            if stopping:
                break
            if stop.requested and not learner.done:
                raise KeyboardInterrupt("stop requested")
    except Diverged as diverged:  # raised between whole episodes: keep what came before
        raise stop_diverged(writer, paths, diverged, snapshot or start, on_flush) from None
    except KeyboardInterrupt:
        # Keep the whole episodes buffered, unless an episode or a flush was cut half-way.
        if snapshot is not None and consistent and not writer.flushing:
            writer.flush(snapshot)
        flushed = consistent and not writer.flushing and writer.pending_updates == 0
        writer.finish("complete" if learner.done and flushed else "running")
        on_flush(paths)
        raise
    except Exception as error:
        with contextlib.suppress(OSError):  # a full disk may refuse these writes too
            if snapshot is not None and consistent and not writer.flushing:
                writer.flush(snapshot)
            writer.finish("failed", error=f"{type(error).__name__}: {error}")
        with contextlib.suppress(Exception):  # the mirror too, where it can
            on_flush(paths)
        raise
    writer.finish("complete" if learner.done else "running")
    on_flush(paths)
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
