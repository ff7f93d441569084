"""Sweeps: every (configuration, seed chunk) of a training command as one task, run one after
another in this process or as dask.distributed tasks on a cluster.

A *group* is what :func:`agents.core.driver.train` trains in lockstep: one configuration (one
ensemble size) and a chunk of its seeds. :func:`sweep_groups` cuts a command's seeds into groups
(runs already on disk keep the group they were started in, so a sweep resumes with any number of
workers), :func:`run_group` trains one group (the body of a task), and :func:`run_sweep` submits
every group to a :class:`distributed.Client`, the largest first, reports the steps done through a
:class:`distributed.Queue` and returns when all are done.

A group's checkpoints do not depend on where it runs: a task calls the same trainer with the
same seeds and thread count as the serial path (tests/test_sweep.py checks the bits). Like the
thread count, the group's seeds are part of what makes the bits (the lockstep tensors of a
group of two seeds are summed in another order than one seed's), so run.json records them
(``group.seeds``) and a resume keeps them; ``--seeds-per-group K`` serially reproduces a
cluster's chunks.

A worker killed mid-task leaves its runs as a killed process does (readable up to the last
flush); dask reschedules the task, which then resumes them (:func:`run_group` treats runs this
sweep created as its own: even under ``force`` a retry resumes rather than starting again).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Group", "sweep_groups", "run_group", "run_sweep", "group_paths",
           "default_group_size", "staged", "group_names", "plan_group"]


@dataclass(frozen=True)
class Group:
    """One task of a sweep: a configuration and the seeds trained with it in lockstep."""

    kind: str
    """The algorithm's word (:func:`agents.core.registry.algorithm`: ``swingup``...)."""
    config: Any
    """The learner's config (its ``ensemble_size`` and ``total_steps`` among others)."""
    seeds: tuple[int, ...]
    out: str
    """The folder of run directories (absolute: workers may run elsewhere), or a URL
    (``s3://bucket/runs``: each task trains into a staging copy and pushes every flush,
    :mod:`agents.core.remote`)."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """:func:`agents.core.driver.train_group`'s task keyword ``settings`` (run.json
    ``task.settings``; absent: the task's defaults)."""

    @property
    def cost(self) -> float:
        """A relative cost for ordering: members x seeds x steps (the largest run first)."""
        return float(self.config.ensemble_size + 1) * len(self.seeds) * self.config.total_steps

    @property
    def steps(self) -> int:
        """Environment steps the group trains in all (seeds x ``total_steps``)."""
        return len(self.seeds) * int(self.config.total_steps)

    @property
    def label(self) -> str:
        seeds = (f"{self.seeds[0]}-{self.seeds[-1]}" if len(self.seeds) > 1
                 and list(self.seeds) == list(range(self.seeds[0], self.seeds[-1] + 1))
                 else ",".join(map(str, self.seeds)))
        return f"N_e={self.config.ensemble_size} seeds {seeds}"


def _driver():
    from agents.core import driver

    return driver


def group_paths(kind: str, config: Any, seeds: Sequence[int], out: str | Path,
                task_options: dict[str, Any]) -> list[Path]:
    """The run directories ``kind``'s trainer writes for ``seeds`` of ``config`` in ``out``."""
    return _driver().group_paths(kind, config, seeds, Path(out), **task_options)


def group_names(group: Group) -> list[str]:
    """The run directory names of ``group`` (whether its ``out`` is a folder or a URL)."""
    return [p.name for p in group_paths(group.kind, group.config, group.seeds, "/",
                                        group.task_options)]


@contextlib.contextmanager
def staged(group: Group, *, force: bool = False):
    """``(folder, push)`` to train ``group`` into: its ``out`` and ``None``; for a URL, the
    local staging copy of :class:`agents.core.remote.RemoteRuns` (the group's remote locks
    held, its runs pulled, ``force``: replaced) and the push to call after every flush."""
    from agents.core.remote import RemoteRuns, is_url

    if not is_url(group.out):
        yield Path(group.out), None
        return
    names = group_names(group)
    with RemoteRuns(group.out) as remote:
        remote.lock(names)
        remote.pull(names, replace=force)
        yield remote.local, remote.push


def _chain(*hooks):
    hooks = [h for h in hooks if h is not None]
    if not hooks:
        return None

    def both(paths):
        for hook in hooks:
            hook(paths)

    return both


def default_group_size(seeds: int, workers: int) -> int:
    """Seeds per group on ``workers`` workers: an even share (every configuration then has at
    least ``workers`` tasks, so the workers stay busy to the end)."""
    return max(1, math.ceil(seeds / max(1, workers)))


def _stored_group(path: Path) -> list[int] | None:
    from agents.core.store import RunStoreError, read_run_json, run_contents

    if "run.json" not in (run_contents(path) or ()):
        return None
    try:
        group = read_run_json(path).get("group")
    except RunStoreError:
        return None  # the plan names the problem
    seeds = group.get("seeds") if isinstance(group, dict) else None
    return [int(s) for s in seeds] if isinstance(seeds, list) else None


def sweep_groups(kind: str, configs: Sequence[Any], seeds: Sequence[int], out: str | Path, *,
                 group_size: int | None = None, task_options: dict[str, Any] | None = None,
                 resume: bool = False) -> list[Group]:
    """The groups of a sweep: each configuration's ``seeds`` in chunks of ``group_size``
    (default: all in one group; an algorithm whose seeds do not train in lockstep, ``ddpg``:
    always one seed per group, its episodes have their own lengths). With ``resume``, seeds
    whose runs exist keep the group they were started with (its seeds must all be among
    ``seeds``; :func:`agents.core.driver.plan_runs` refuses otherwise)."""
    from agents.core.registry import algorithm
    from agents.core.remote import is_url

    lockstep = algorithm(kind).lockstep
    task_options = dict(task_options or {})
    seeds = [int(s) for s in seeds]
    out = str(out).rstrip("/") if is_url(out) else str(Path(out).absolute())
    size = (group_size or len(seeds)) if lockstep else 1
    if size < 1:
        raise ValueError(f"seeds per group must be >= 1, got {size}")
    groups = []
    for config in configs:
        left = list(seeds)
        if resume and lockstep:
            paths = group_paths(kind, config, seeds, out, task_options)
            for seed, path in zip(seeds, paths):
                stored = _stored_group(path)
                if seed in left and stored and seed in stored and set(stored) <= set(left):
                    groups.append(Group(kind, config, tuple(stored), out, task_options))
                    left = [s for s in left if s not in stored]
        for i in range(0, len(left), size):
            groups.append(Group(kind, config, tuple(left[i:i + size]), out, task_options))
    return groups


def plan_group(group: Group, *, resume: bool, force: bool, decode: bool = False) -> Any:
    """What training ``group`` would do (raises the driver's one-line ``RunStoreError``): the
    planning :func:`run_group`'s trainer does again under the runs' locks, before it writes.

    A check before a sweep starts, so that no group trains when another would be refused; its
    integrity check is the quick form unless ``decode`` (every chunk is decoded by the trainer
    itself, under the locks, before it changes anything)."""
    return _driver().plan_group(group.kind, group.config, list(group.seeds), Path(group.out),
                                resume=resume, force=force, decode=decode,
                                **group.task_options)


def _created_by_sweep(paths: Sequence[Path], started: str | None) -> bool:
    """Whether every existing run of ``paths`` was created at or after ``started`` (ISO time):
    a retried task finds the runs its killed first attempt began."""
    from agents.core.store import RunStoreError, read_run_json, run_contents

    if started is None:
        return False
    found = False
    for path in paths:
        if "run.json" not in (run_contents(path) or ()):
            continue
        try:
            created = read_run_json(path).get("created", "")
        except RunStoreError:
            return False
        if not isinstance(created, str) or created < started:
            return False
        found = True
    return found


def run_group(group: Group, *, resume: bool = False, force: bool = False, flush_every: int = 10,
              threads: int | None = 1, device: str = "cpu", started: str | None = None,
              on_episode: Callable[[Any], None] | None = None,
              on_flush: Callable[[list[Path]], None] | None = None) -> dict[str, Any]:
    """Train one group (the body of a sweep's task); return ``{"paths", "seconds", "label"}``.

    Without ``resume`` or ``force`` the runs must not exist, except runs created by this sweep
    (at or after ``started``): a task retried after its worker died resumes what the first
    attempt flushed. Under ``force`` likewise: only the first attempt replaces.
    """
    t0 = time.perf_counter()
    with staged(group, force=force) as (out, push):
        paths = group_paths(group.kind, group.config, group.seeds, out, group.task_options)
        if (force or not resume) and _created_by_sweep(paths, started):
            resume, force = True, False
        trained = _driver().train_group(
            group.kind, group.config, list(group.seeds), out, resume=resume, force=force,
            flush_every=flush_every, threads=threads, device=device, on_episode=on_episode,
            on_flush=_chain(on_flush, push), **group.task_options)
        if push is not None:
            # A staging copy killed after its last flush but before that push ("ahead"), then
            # resumed: training has nothing left to do and flushes nothing, so push here.
            push(trained)
    where = group.out.rstrip("/")
    return {"paths": [f"{where}/{Path(p).name}" for p in trained],
            "seconds": time.perf_counter() - t0, "label": group.label}


def _task(group: Group, options: dict[str, Any], queue_name: str | None, index: int
          ) -> dict[str, Any]:
    """A sweep's task on a worker: :func:`run_group`, reporting each episode's step to the
    client's queue (at most every 2 s)."""
    queue = None
    if queue_name is not None:
        import distributed

        queue = distributed.Queue(queue_name)
    last = [0.0]

    def report(progress: Any) -> None:
        now = time.monotonic()
        if queue is not None and (now - last[0] > 2.0 or progress.step >= progress.total_steps):
            last[0] = now
            try:
                queue.put((index, int(progress.step), len(group.seeds)), timeout=5)
            except Exception:  # progress is a courtesy: never let it stop training
                pass

    return run_group(group, on_episode=report, **options)


def run_sweep(client: Any, groups: Sequence[Group], *, resume: bool = False, force: bool = False,
              flush_every: int = 10, threads: int | None = 1, device: str = "cpu",
              progress: Callable[[int, int], None] | None = None,
              done: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Train every group as a task on ``client``'s cluster, the costliest first; return each
    group's :func:`run_group` result in the order of ``groups``.

    ``progress(steps_done, steps_total)`` is called as workers report episodes, ``done(result)``
    as each group finishes. The runs are written where each group's ``out`` says: on a cluster of
    several machines that folder must be shared. A task that fails raises its error here after
    the other tasks are cancelled (what they flushed stays resumable).
    """
    import uuid

    import distributed

    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    queue_name = f"volatility-sweep-{uuid.uuid4().hex}"
    queue = distributed.Queue(queue_name, client=client)
    options = {"resume": resume, "force": force, "flush_every": flush_every,
               "threads": threads, "device": device, "started": started}
    futures = {}
    for index, group in sorted(enumerate(groups), key=lambda item: -item[1].cost):
        future = client.submit(_task, group, options, queue_name, index, pure=False,
                               priority=int(group.cost // 1e6) + 1,
                               key=f"train-{group.kind}-e{group.config.ensemble_size}-"
                                   f"s{group.seeds[0]}-{uuid.uuid4().hex[:8]}")
        futures[future] = index
    total = sum(g.steps for g in groups)
    reached = [0] * len(groups)
    results: list[dict[str, Any] | None] = [None] * len(groups)
    pending = set(futures)

    def drain() -> None:
        try:
            items = queue.get(batch=True, timeout=1) if queue.qsize() else []
        except Exception:
            items = []
        for index, step, n_seeds in items:
            reached[index] = max(reached[index], min(step, groups[index].config.total_steps)
                                 * n_seeds)
        if progress is not None:
            progress(sum(reached), total)

    try:
        while pending:
            finished = [f for f in pending if f.done()]
            if not finished:
                time.sleep(1.0)
            pending -= set(finished)
            drain()
            for future in finished:
                index = futures[future]
                results[index] = future.result()  # re-raises a task's error
                reached[index] = groups[index].steps
                if progress is not None:
                    progress(sum(reached), total)
                if done is not None:
                    done(results[index])
    except BaseException:
        client.cancel(list(pending))
        raise
    finally:
        try:
            queue.close()
        except Exception:
            pass
    return [r for r in results if r is not None]
