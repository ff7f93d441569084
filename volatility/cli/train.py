"""``volatility train``: build configurations from the options and train them with progress bars."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time
from pathlib import Path

from tqdm.auto import tqdm

from agents.core.driver import EpisodeProgress, check_device, train_group
from agents.core.registry import AlgorithmSpec, algorithm, algorithms
from agents.core.store import RunStoreError
from agents.core.sweep import default_group_size, group_names, run_sweep, staged, sweep_groups
from agents.core.sweep import plan_group as plan_sweep_group
from volatility.cli.allow import add_allow_flag, env_modules
from volatility.cli.flags import (
    add_shared_options,
    add_training_options,
    parse_seeds,
    training_options,
)
from volatility.cli.train_memory import allocation_failure, check_training_memory
from volatility.data.records import printable
from volatility.errors import UsageError

MAX_THREADS = 256
"""The most torch threads ``--threads`` accepts (far more crashes torch's thread pool)."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    specs = algorithms()
    words = list(specs)
    train = subparsers.add_parser(
        "train",
        help="train crowd ensembles (one run directory per ensemble size and seed)",
        description="Train crowd ensembles: every ensemble size in turn, every optimiser update "
        "checkpointed into OUT. " + "; ".join(f"{w}: {s.summary}" for w, s in specs.items())
        + ". Each algorithm's flags are named by the algorithms they apply to.",
    )
    train.add_argument("task", choices=words,
                       help=f"what to train: {', '.join(words)} (the registered algorithms, "
                       "agents.core.registry)")
    train.add_argument("--ensemble-size", type=int, nargs="+", default=[10], metavar="N",
                       help="ensemble sizes N_e, trained one after another (default 10)")
    train.add_argument("--seeds", nargs="+", default=["0"], metavar="S",
                       help="seeds: a range 0-29, a list 0,1,2 or several values (default 0)")
    budgets = ", ".join(f"{w} {s.config().total_steps}" for w, s in specs.items())
    train.add_argument("--steps", type=int, default=None,
                       help=f"training steps per run (default: {budgets}, the paper's budgets; "
                       "ddpg stops at the end of the episode that reaches it)")
    add_shared_options(train, out=("folder of run directories (default runs), or a URL such as "
                                    "s3://bucket/runs (trained into a local staging copy, pushed "
                                    "after every flush: docs/object-storage.md)", "runs"))
    train.add_argument("--resume", action="store_true",
                       help="continue unfinished runs from their last flush (bit-identical)")
    train.add_argument("--force", action="store_true", help="replace existing runs")
    presets = {w: sorted(s.presets) for w, s in specs.items() if s.presets}
    defaults = [f"{w}'s are {n}" for w, s in specs.items() for n, v in (s.presets or {}).items()
                if not v]  # the preset that changes nothing is the defaults
    train.add_argument("--preset", default=None, metavar="NAME",
                       help="named settings of the algorithm's config, the flags given besides "
                       "over them (" + "; ".join(f"{w}: {', '.join(p)}" for w, p in
                                                 presets.items())
                       + "; docs/reproduction.md); default the config's own defaults"
                       + (f" ({'; '.join(defaults)})" if defaults else ""))
    add_training_options(train)
    train.add_argument("--flush-every", type=int, default=10,
                       help="episodes between flushes to disk (default 10)")
    add_shared_options(
        train, threads="torch threads (default: torch's choice, usually the core count)",
        device=("torch device of the networks and updates: cpu (default) or cuda (the "
                "simulator runs on the CPU)", "cpu"),
        workers="train on a local dask.distributed cluster of N worker processes, one lockstep "
        "group (ensemble size x seed chunk) per task, one torch thread each unless --threads "
        "(docs/distributed.md)",
        scheduler="train on an existing dask cluster (tcp://host:8786); its workers must see "
        "--out")
    train.add_argument("--seeds-per-group", type=int, default=None, metavar="K",
                       help="seeds trained in lockstep per group (task): default all of them, "
                       "or an even share per worker with --workers/--scheduler; runs being "
                       "resumed keep the group they were started in. Like --threads, the "
                       "group is part of what makes the bits")
    add_shared_options(train, no_progress="no progress bar")
    add_allow_flag(train)
    train.set_defaults(handler=run_training)
    return train


def _check_task_options(args: argparse.Namespace) -> None:
    """Refuse options of another task's learner (``--scg-iterations`` for swingup-pixels...)."""
    task = getattr(args, "task", "swingup")
    for option in training_options():
        if task not in option.tasks and getattr(args, option.dest, None) is not None:
            raise UsageError(f"{option.flag} does not apply to {task} (it is a setting of "
                             f"{' and '.join(option.tasks)})")


def _given(args: argparse.Namespace, spec: AlgorithmSpec, task: bool) -> dict:
    """Setting -> value (``None``: not given) of ``spec``'s task (or config) options."""
    return {o.setting.removeprefix("task."): getattr(args, o.dest, None) for o in
            training_options() if spec.word in o.tasks and o.setting.startswith("task.") == task}


def config_from_args(args: argparse.Namespace, ensemble_size: int):
    """The task's learner config (its algorithm's config dataclass,
    :attr:`agents.core.registry.AlgorithmSpec.config`) with the command line's overrides;
    UsageError if invalid."""
    spec = algorithm(getattr(args, "task", "swingup"))
    _check_task_options(args)
    overrides = {"ensemble_size": ensemble_size, "total_steps": args.steps,
                 **_given(args, spec, task=False)}
    try:
        return spec.build_config({k: v for k, v in overrides.items() if v is not None},
                                 getattr(args, "preset", None))
    except ValueError as error:
        raise UsageError(f"invalid option: {error}") from None


def task_settings(args: argparse.Namespace, spec: AlgorithmSpec) -> dict:
    """The settings of ``spec``'s task (run.json ``task.settings``) with the command line's
    task flags (``--restitution``, ``--screen``, ``--env``...); UsageError for settings the
    task refuses (an environment DDPG cannot train, a malformed value)."""
    given = _given(args, spec, task=True)
    where = "--env" if "env_id" in given else "invalid option"
    given = {k: dict(v) if isinstance(v, dict) else v for k, v in given.items() if v is not None}
    try:
        return spec.task_settings(given)
    except (TypeError, ValueError) as error:
        raise UsageError(f"{where}: {error}") from None


def check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file, lies inside a run directory, or cannot be written."""
    from volatility.data.outputs import enclosing_runs, unwritable_folder

    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")
    inside = enclosing_runs(out)
    if inside:
        raise UsageError(f"--out {out} lies inside the run directory {inside[-1]}: give the "
                         "folder that holds the runs (e.g. its parent)")


def run_training(args: argparse.Namespace) -> int:
    """Train every requested ensemble size in turn; print where the runs are.

    Every option, and what each ensemble size would do with the runs already in ``--out``, is
    checked before any training starts. The environment may import the modules of
    ``--allow-env-module`` and the one ``--env module:Name`` names (typed by the user; the
    workers of a local cluster inherit the permission).
    """
    with env_modules(args, getattr(args, "env", None), export=True):
        return _run_training(args)


def _run_training(args: argparse.Namespace) -> int:
    try:
        device = check_device(args.device)
    except ValueError as error:
        raise UsageError(f"--device: {error}") from None
    if args.threads is not None and not 1 <= args.threads <= MAX_THREADS:
        raise UsageError(f"--threads must lie in 1..{MAX_THREADS}, got {args.threads}")
    if args.flush_every < 1:
        raise UsageError("--flush-every must be >= 1")
    if args.resume and args.force:
        raise UsageError("--resume and --force contradict each other: choose one")
    seeds = parse_seeds(args.seeds)
    sizes = args.ensemble_size
    if min(sizes) < 1:
        raise UsageError("--ensemble-size values must be >= 1")
    if len(set(sizes)) != len(sizes):
        given = " ".join(map(str, sizes))
        raise UsageError(f"an ensemble size is repeated in --ensemble-size {given}")
    from agents.core.remote import is_url

    remote_url = str(args.out).rstrip("/") if is_url(args.out) else None
    out = Path(args.out) if remote_url is None else remote_url
    if remote_url is None:
        check_out(out)
    spec = algorithm(args.task)
    settings = task_settings(args, spec)  # the task first: an env it cannot train is the
    configs = [config_from_args(args, n) for n in sizes]  # worse problem
    task_options = {"settings": settings}
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    distributed = workers is not None or scheduler is not None
    if workers is not None and scheduler is not None:
        raise UsageError("--workers and --scheduler contradict each other: a local cluster of "
                         "N workers, or an existing one at ADDRESS")
    if workers is not None and not 1 <= workers <= MAX_THREADS:
        raise UsageError(f"--workers must lie in 1..{MAX_THREADS}, got {workers}")
    group_size = getattr(args, "seeds_per_group", None)
    if group_size is not None and group_size < 1:
        raise UsageError(f"--seeds-per-group must be >= 1, got {group_size}")
    if distributed and args.threads is None:
        args.threads = 1  # one task per single-threaded worker process
    if args.threads is None:
        args.threads = spec.threads  # ddpg's: one (small matmuls and a Python environment)
    with contextlib.ExitStack() as stack:
        client = None
        if scheduler is not None:  # its size sets the default chunk
            client = stack.enter_context(_client(None, scheduler))
        if distributed and group_size is None:
            group_size = default_group_size(
                len(seeds), workers if client is None else _worker_count(client))
        check_training_memory(args.task, configs, min(group_size or len(seeds), len(seeds)),
                              settings)
        local = out if remote_url is None else _pull_for_planning(
            remote_url, args.task, configs, seeds, task_options, force=args.force)
        groups = sweep_groups(args.task, configs, seeds, local, group_size=group_size,
                              task_options=task_options, resume=args.resume)
        try:
            for group in groups:  # refuse before training any group, not after the first
                plan_sweep_group(group, resume=args.resume, force=args.force)
        except RunStoreError as error:
            message = str(error)
            if remote_url is not None:  # name the remote run, not its staging copy
                message = message.replace(str(local), remote_url)
            raise UsageError(message) from None
        if remote_url is not None:  # each group trains into a staging copy and pushes
            groups = [dataclasses.replace(g, out=remote_url) for g in groups]
        if workers is not None:  # the local cluster only once everything is checked
            client = stack.enter_context(_client(workers, None))
        options = {"resume": args.resume, "force": args.force, "flush_every": args.flush_every,
                   "threads": args.threads}
        if client is not None:
            _train_on_cluster(client, groups, configs, out, str(device), options,
                              progress=not args.no_progress)
        else:
            _train_serially(groups, configs, out, device, options, spec,
                            progress=not args.no_progress)
    return 0


def _pull_for_planning(url: str, kind: str, configs, seeds, task_options, *, force: bool):
    """The staging folder of the runs at ``url``, with every run of this command pulled (under
    the remote locks, released again) so that the plan sees them; nothing is pulled under
    ``--force`` (each group replaces its runs when it starts)."""
    from agents.core.remote import RemoteRuns

    names = [name for group in sweep_groups(kind, configs, seeds, "/", task_options=task_options)
             for name in group_names(group)]
    try:
        with RemoteRuns(url) as remote:
            if not force:
                with remote.lock(names):
                    remote.pull(names)
            return remote.local
    except RunStoreError as error:
        raise UsageError(str(error)) from None


@contextlib.contextmanager
def _client(workers, scheduler):
    """:func:`agents.core.cluster.cluster_client`, its faults as one-line UsageErrors."""
    from agents.core.cluster import ClusterError, cluster_client

    try:
        manager = cluster_client(workers, scheduler)
        client = manager.__enter__()
    except ClusterError as error:
        raise UsageError(str(error)) from None
    with contextlib.ExitStack() as stack:
        stack.push(manager.__exit__)
        yield client


@contextlib.contextmanager
def _stop_on_sigterm():
    """SIGTERM stops a sweep as Ctrl-C does: the tasks are cancelled and the cluster closed
    (its workers stop wherever they are; their runs resume from their last flush)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _worker_count(client) -> int:
    """The cluster's worker processes (at least 1)."""
    try:
        return max(1, len(client.scheduler_info()["workers"]))
    except Exception:
        return 1


def _train_serially(groups, configs, out, device, options, spec, *, progress: bool) -> None:
    """Every group in this process, one after another, each with its progress bar."""
    for config in configs:
        started = time.perf_counter()
        paths = []
        for group in (g for g in groups if g.config is config):
            try:
                with staged(group, force=options["force"]) as (folder, push):
                    paths += train_with_progress(config, list(group.seeds), folder,
                                                 device=device, progress=progress,
                                                 kind=spec.word, on_flush=push, **options,
                                                 **group.task_options)
            except RunStoreError as error:
                raise UsageError(str(error)) from None
            except ValueError as error:  # a screen too small for the network, ...
                raise UsageError(f"invalid option: {error}") from None
            except (MemoryError, RuntimeError) as error:  # an allocation the check let by
                line = allocation_failure(error, group.kind)
                if line is None:
                    raise
                raise UsageError(line) from None
        print(printable(f"N_e={config.ensemble_size}: {len(paths)} runs in {out} "
                        f"({time.perf_counter() - started:.0f} s)"))


def _train_on_cluster(client, groups, configs, out, device, options, *, progress: bool) -> None:
    """Every group as a dask task on ``client``'s cluster; one progress bar over all steps."""
    bar = tqdm(total=sum(g.steps for g in groups), unit="step", unit_scale=True,
               dynamic_ncols=True, disable=not progress,
               desc=f"{len(groups)} groups on {_worker_count(client)} workers")
    finished = []

    def show(done: int, total: int) -> None:
        bar.update(done - bar.n)
        bar.set_postfix({"groups": f"{len(finished)}/{len(groups)}"}, refresh=False)

    started = time.perf_counter()
    try:
        with _stop_on_sigterm():
            results = run_sweep(client, groups, device=device, progress=show,
                                done=finished.append, **options)
    except KeyboardInterrupt:
        bar.close()
        print(f"stopped: {len(finished)} of {len(groups)} groups finished; every run is "
              "intact up to its last flush and continues with the same command and --resume",
              file=sys.stderr)
        raise
    except RunStoreError as error:
        raise UsageError(f"{error} (the other groups were stopped; what they flushed "
                         "continues with --resume)") from None
    except ValueError as error:
        raise UsageError(f"invalid option: {error}") from None
    finally:
        bar.close()
    for config in configs:
        runs = sum(len(r["paths"]) for g, r in zip(groups, results) if g.config is config)
        busy = sum(r["seconds"] for g, r in zip(groups, results) if g.config is config)
        print(printable(f"N_e={config.ensemble_size}: {runs} runs in {out} ({busy:.0f} s of "
                        "worker time)"))
    print(f"{len(groups)} groups on {_worker_count(client)} workers in "
          f"{time.perf_counter() - started:.0f} s")


def train_with_progress(config, seeds: list[int], out, *, progress: bool = True,
                        kind: str = "swingup", **options) -> list:
    """:func:`agents.core.driver.train_group` of the algorithm ``kind`` with a progress bar
    (steps, steps/s, solved seeds, the range of the latest evaluation returns, a box learner's
    saturated fraction of probe actions at its last update; a bar per seed
    where seeds train one after another)."""
    lockstep = algorithm(kind).lockstep
    bar = tqdm(total=config.total_steps, unit="step", unit_scale=True, dynamic_ncols=True,
               desc=f"N_e={config.ensemble_size} x {len(seeds)} seeds", disable=not progress)

    def show(p: EpisodeProgress) -> None:
        if lockstep and bar.n == 0 and p.step > config.steps_per_episode:
            # A resumed run: start the bar where it left off, so the rate counts only new steps.
            bar.n = bar.initial = p.step - config.steps_per_episode
        bar.update(min(p.step, config.total_steps) - bar.n)
        post = {"solved": f"{p.solved}/{p.seeds}"}
        if p.last_returns:
            post["eval"] = f"{min(p.last_returns):.0f}..{max(p.last_returns):.0f}"
        if p.saturated:  # box learners: probe actions within 1% of a bound
            low, high = f"{min(p.saturated):.2f}", f"{max(p.saturated):.2f}"
            post["saturated"] = low if low == high else f"{low}..{high}"
        if p.flush_seconds is not None:
            post["flush"] = f"{p.flush_seconds:.2f}s"
        bar.set_postfix(post, refresh=False)

    if not lockstep:  # one seed after another: a bar per seed
        def next_seed(seed: int) -> None:
            bar.reset(total=config.total_steps)
            bar.set_postfix({}, refresh=False)
            bar.set_description(f"N_e={config.ensemble_size} seed {seed}")

        options["on_seed"] = next_seed
    try:
        return train_group(kind, config, seeds, out, on_episode=show, **options)
    finally:
        bar.close()
