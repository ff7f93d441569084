"""Rollouts: the acting checkpoint of a run driven through its task, one API for every movie.

:func:`rollout` takes the task from the run (``run.json`` ``task``: its id and settings) through
the task registry of :mod:`agents.tasks`, and its decisions from the run's decision model and
decision space (:attr:`volatility.data.runs.Run.decision_space`): a :class:`Discrete` run acts by
the vote of its members' greedy actions (training's rule), a :class:`Box` run by its actor (the
decision model's forward pass, one state at a time as the learner acts). Two drivers:

* a simulator task (the swing-up, from states or from pixels): the evaluation protocol of
  training (the task's ``evaluate``) from its start state, for ``steps`` steps;
* a gymnasium task (``gym-discrete``, ``gym``, or a task of one's own whose ``run.json``
  ``task.env_id`` names a gymnasium environment: :func:`task_of`): the environment reset with
  an evaluation record's ``env_seed`` (:func:`choose_evaluation`), so the episode is that
  evaluation re-simulated; where the re-simulated rewards differ from the record's, a one-line
  :class:`ResimulationWarning`. :func:`replay_frames` renders the environment's pictures of an
  episode, replaying its actions (``frames=True`` keeps them in the Dataset).

Every rollout is one :class:`xarray.Dataset` along ``time`` (``0`` = the start state; ``t`` is
the state before the ``t``-th action; ``T + 1`` entries for ``T`` actions)::

    import volatility as vol
    from volatility.stats.rollout import rollout

    episode = rollout(run)                      # state (time, variable), action, reward, ...
    episode = rollout(walker_run, evaluation=-1, frames=True)   # and frame (time, row, ...)
    path = vol.trajectory(run, steps=120)      # the swing-up's, one variable per state variable

Nothing here imports matplotlib.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch
import xarray as xr

from volatility.data.records import RunError, printable, read_records
from volatility.data.runs import Run, open_run
from volatility.stats.deciders import DECIDERS, decider
from volatility.stats.slices import read_steps, reading

__all__ = ["rollout", "replay_frames", "trajectory", "driver", "decider", "task_of",
           "resolve_update", "choose_evaluation", "ResimulationWarning", "DECIDERS", "DRIVERS",
           "RETURN_RTOL", "REWARD_ATOL", "FLOAT32_ROUNDING", "return_tolerance"]

RunLike = Run | str | os.PathLike
OWN_TASK = "own"  # agents.record's task of an env the registry cannot describe: not simulated
RETURN_RTOL = 1e-9
REWARD_ATOL = 2e-6
FLOAT32_ROUNDING = 2.0 ** -24
"""A re-simulated episode matches its record when its return is the record's within
:func:`return_tolerance` and every step's reward the record's (rounded to 6 decimals) within
``REWARD_ATOL`` plus ``FLOAT32_ROUNDING`` of the reward, over the same number of steps.

Why float32: the episode's rewards are float32 numbers (gymnasium's classic-control and Box2D
environments compute in float32, and an agent's actions are float32), and a recorder may sum
them in float32 (a learner's own ``episode_return += reward`` on float32 arrays) where the
re-simulation sums them in float64. Summing ``n`` numbers in float32 is wrong by at most ``n *
u * sum |r_i|`` (``u`` = :data:`FLOAT32_ROUNDING`, float32's unit roundoff: the classical
bound of recursive summation), and a float32 action that differs in its last bit moves one
step's reward by about ``u |r|``. A return within that of the record's is the same episode;
a genuine difference (another action, another seed, other weights) is orders of magnitude
larger (a step's reward)."""


class ResimulationWarning(UserWarning):
    """The re-simulated evaluation episode does not reproduce its record (one line)."""


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


def task_of(run: Run):
    """The run's task from the task registry (:func:`agents.tasks.get`), with its stored
    settings (the swing-up: the physics, its version included).

    A task of one's own (an id the registry does not know) whose ``run.json`` ``task`` names a
    gymnasium environment (``env_id``, or ``settings.env_id``) is that environment as the
    registry's gymnasium task of the run's actions (``gym-discrete`` for discrete actions,
    ``gym`` for box ones), with ``settings.kwargs`` and ``task.evaluation.steps``: it is made
    with ``gymnasium.make`` when the id is registered with gymnasium (by gymnasium, by an
    installed package, or by ``gymnasium.register`` in this process before the call). A
    RunError where this version does not know the task, cannot read its settings or cannot
    make its environment (the message names the id and the fix)."""
    import agents.tasks

    settings = dict(run.task_spec.settings)
    where = printable(str(run.path / "run.json"))
    own = run.task not in agents.tasks.known_tasks()
    try:
        if own:
            return _gym_task(run, where)
        return agents.tasks.get(run.task, settings)
    except (TypeError, ValueError) as error:
        raise RunError(f"{where}: its task {run.task!r} cannot be simulated ({error}); "
                       + ("rollouts and movies of a task of one's own make its gymnasium "
                          "environment: register it (gymnasium.register) in your own process "
                          "and call volatility.movie(run) there, or install the package that "
                          "registers it" if own else
                          "rollouts and movies need a task this version knows (or a newer "
                          "crowd-volatility)")) from None


def _gym_task(run: Run, where: str):
    """A task of one's own as the registry's gymnasium task of its actions (:func:`task_of`)."""
    import agents.tasks

    view = run.task_spec
    if run.task == OWN_TASK:
        raise RunError(f"{where}: its task is {OWN_TASK!r} (agents.record's for an environment "
                       "the registry does not describe: unregistered, wrapped, or made with "
                       "settings run.json cannot hold), so it cannot be simulated: record it on "
                       "a registered id (gymnasium.register the wrapped env) for its movies")
    env_id = view.env_id or view.settings.get("env_id")
    if not isinstance(env_id, str) or not env_id:
        raise RunError(f"{where}: its task {run.task!r} is not one this version knows, and it "
                       "names no gymnasium environment (task.env_id), so it cannot be "
                       "simulated: write the gymnasium id of its environment as task.env_id "
                       "(docs/run-format.md) to roll it out")
    rule = DECIDERS.get(type(run.decision_space))
    if rule is None:
        raise RunError(f"{where}: no rollout acts with {run.decision_space.kind} actions")
    settings: dict[str, Any] = {"env_id": env_id, "kwargs": dict(view.settings.get("kwargs")
                                                                 or {})}
    steps = view.evaluation.get("steps")
    if isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1:
        settings["evaluation_steps"] = steps
    task = agents.tasks.get(rule.gym_task, settings)
    if not rule.acts_in(task, run):
        raise RunError(f"{where}: gymnasium's {printable(env_id)} has other actions than the "
                       f"run's ({task.action_space}), so it cannot be simulated: write the id "
                       "of the environment the agent acted in as task.env_id")
    if task.state_dim != len(run.state_variables):
        raise RunError(f"{where}: gymnasium's {printable(env_id)} observes {task.state_dim} "
                       f"numbers but the run's task has {len(run.state_variables)} state "
                       "variables (an environment wrapped to change its observations?), so it "
                       "cannot be simulated: register the wrapped environment under an id of "
                       "its own (gymnasium.register) and write that id as task.env_id")
    return task


def resolve_update(run: Run, update: int | str | None) -> int:
    """``"last"`` or an update index (negative from the end) -> the update index; ValueError
    naming the run's range otherwise."""
    n = run.complete_updates
    if update in ("last", None):
        return n - 1
    try:
        value = int(update)
    except (TypeError, ValueError):
        raise ValueError(f"update {update!r}: give 'last' or an update index "
                         f"(0..{n - 1}, negative counts from the end)") from None
    if not -n <= value < n:
        raise ValueError(f"update {value} is outside 0..{n - 1} ({run.name} has {n} complete "
                         "updates)")
    return value % n


def choose_evaluation(run: Run, evaluation: int | None = None,
                      update: int | None = None) -> tuple[int, dict[str, Any]]:
    """The evaluation record to re-simulate and its index in ``evaluation.jsonl``: the one at
    index ``evaluation`` (negative counts from the end), or the last one of checkpoint
    ``update``; by default the last one whose update has a checkpoint row (its weights kept).
    ``ValueError`` (one line) when there is none such."""
    records = read_records(run.path, "evaluation", run.meta)
    count = run.meta["counts"].get("evaluations")
    if count is not None:
        records = records[: int(count)]
    if not records:
        raise ValueError(f"{run.name} has no evaluation record yet: wait for its first "
                         "evaluation (every few episodes), or train it longer")
    if update is not None:
        if evaluation is not None:
            raise ValueError("give an evaluation index or an update, not both")
        updates = [int(r.get("update", -1)) for r in records]
        if int(update) not in updates:
            shown = ", ".join(map(str, updates[:8])) + (", ..." if len(updates) > 8 else "")
            raise ValueError(f"{run.name} has no evaluation of update {update}; its "
                             f"evaluations are of updates {shown}")
        index = len(updates) - 1 - updates[::-1].index(int(update))
        return index, records[index]
    if evaluation is None:
        kept = [i for i, r in enumerate(records)
                if 0 <= int(r.get("update", -1)) < run.complete_updates
                and run.has_weights([int(r["update"])])]
        if not kept:
            raise ValueError(f"{run.name} has no evaluation whose weights are kept yet (rows "
                             f"every {run.checkpoint_every} updates and at every flush): "
                             "train it longer")
        return kept[-1], records[kept[-1]]
    index = int(evaluation)
    if not -len(records) <= index < len(records):
        raise ValueError(f"evaluation {index}: {run.name} has {len(records)} evaluation "
                         f"records (0..{len(records) - 1}, or -1 for the last)")
    return index % len(records), records[index]


# --- the rollout ------------------------------------------------------------------------------


DRIVERS = ("simulator", "environment")
"""How a task is driven: its own simulator's evaluation protocol, or a gymnasium environment
stepped one action at a time."""


def driver(run: RunLike) -> str:
    """How :func:`rollout` drives the run's task: ``"environment"`` for a gymnasium task (one
    made with ``make``), else ``"simulator"``."""
    return _driver(task_of(_open(run)))


def _driver(task: Any) -> str:
    from agents.tasks.gym_env import GymEnvTask

    return DRIVERS[isinstance(task, GymEnvTask)]


def rollout(run: RunLike, update: int | str | None = "last", *, evaluation: int | None = None,
            steps: int | None = None, frames: bool = False, warn: bool = True) -> xr.Dataset:
    """Drive the acting checkpoint of ``run`` through its task (module docstring).

    Args:
        run: a run or its directory.
        update: the acting checkpoint, ``"last"`` or an index (a gymnasium task: the last
            evaluation of that checkpoint re-simulated).
        evaluation: a gymnasium task: the evaluation record re-simulated (its index; default
            the last one whose weights are kept).
        steps: at most this many actions (default: a simulator's evaluation length; a
            gymnasium task's record's length, or its evaluation length).
        frames: a gymnasium task: also the environment's picture at every state (``frame``).
        warn: a re-simulation that does not reproduce its record is a
            :class:`ResimulationWarning` (it is always in ``attrs["mismatch"]``).

    Returns:
        ``state (time, variable)``, ``reward`` (received on arriving; NaN at 0), ``action``
        (taken at that time; NaN at the last) and the decision's values: a discrete run's
        ``action_index`` and every member's ``q (time, member, action_value)``; a box run's
        ``action (time, action_dim)``, ``critic_q (member, time)``, ``critic_spread`` and
        ``value`` (the crowd's). Attrs ``run``, ``update``, ``step``, ``return``,
        ``ensemble_size``, ``seed``; a gymnasium task's also ``env_id``, ``env_seed``,
        ``evaluation`` (-1: none), ``episode``, ``recorded_return`` (NaN: none), ``fps``,
        ``matches`` and ``mismatch``.
    """
    run = _open(run)
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    task = task_of(run)
    if _driver(task) == "environment":
        return _episode(run, task, update, evaluation, steps, frames, warn)
    return _simulate(run, task, update, 120 if steps is None else steps)


def _simulate(run: Run, task: Any, update: int | str | None, steps: int) -> xr.Dataset:
    """A simulator task: its evaluation protocol from its start state."""
    read_steps(run)
    index = resolve_update(run, update)
    with reading(run):
        decide = decider(run, run.network(index))
    taken: list = []
    values: list = []
    actions = torch.tensor(run.actions, dtype=torch.float64)

    def policy(observed: torch.Tensor) -> torch.Tensor:
        chosen, q = decide(observed)
        taken.append(chosen)
        values.append(q)
        return actions[torch.as_tensor(chosen)]

    result = task.evaluate(policy, 1, steps, record_states=True)
    states = result.states[:, 0].numpy()
    rewards = np.concatenate([[np.nan], np.asarray(task.rewards(states[1:]), dtype=np.float64)])
    return _dataset(run, decide, index, states, rewards, taken, values,
                    float(result.returns[0]))


def _dataset(run: Run, decide: Any, index: int, states: np.ndarray, rewards: np.ndarray,
             taken: list, values: list, ret: float, **attrs: Any) -> xr.Dataset:
    """A rollout of checkpoint ``index`` as a Dataset along ``time``: ``states`` ``[T + 1,
    S]``, ``rewards`` (NaN at 0), the decisions ``taken`` and their ``values`` (the decision
    rule's variables); attrs the run's, the checkpoint's, the return ``ret`` and ``attrs``."""
    return xr.Dataset(
        {"state": (("time", "variable"), states), "reward": ("time", rewards),
         **decide.variables(taken, values, states)},
        coords={"time": np.arange(len(states)), "variable": list(run.state_variables),
                "member": np.arange(run.ensemble_size), **decide.coords()},
        attrs={"run": run.name, "update": index, "step": int(run.steps[index]), "return": ret,
               **attrs, "ensemble_size": run.ensemble_size, "seed": run.seed})


def _choose(run: Run, update: int | str | None, evaluation: int | None
            ) -> tuple[int, int, dict]:
    """``(checkpoint, env seed, record)`` of a gymnasium episode: an evaluation record's; a
    :class:`Box` run's record must have its checkpoint row (else a RunError); a
    :class:`Discrete` run's acts by the nearest kept checkpoint at or before, and without a
    record (none kept yet, no --evaluation) by the last, on a seed derived from the run's; so
    does a :class:`Box` run without any evaluation record (an agent of one's own that writes
    none). A record chosen by default that has no ``env_seed`` cannot be re-simulated: its
    checkpoint acts on the derived seed, compared with no record."""
    chosen = None if update in ("last", None) else int(update)
    strict = DECIDERS[type(run.decision_space)].strict
    try:
        index, record = choose_evaluation(run, evaluation, chosen)
    except ValueError:
        if evaluation is not None or (strict and read_records(run.path, "evaluation",
                                                               run.meta)):
            raise
        seed = _own_seed(run)
        index, record = resolve_update(run, "last" if chosen is None else chosen), {}
    else:
        if record.get("env_seed") is None and evaluation is not None:
            raise RunError(f"{run.name}: evaluation {index} has no env_seed, so its episode "
                           "cannot be re-simulated (a writer records the seed it reset the "
                           "environment with as env_seed)")
        if record.get("env_seed") is None:  # not re-simulable: its checkpoint on a seed of ours
            seed = _own_seed(run)
            index, record = max(0, int(record.get("update", -1))), {}
        else:
            seed, record = int(record["env_seed"]), {**record, "index": index}
            index = int(record.get("update", -1))
    if strict and record and not (0 <= index < run.complete_updates
                                  and run.has_weights([index])):
        raise RunError(f"{run.name}: evaluation {record['index']} is of update {index}, which "
                       f"has no checkpoint row (weights are kept every {run.checkpoint_every} "
                       "updates), so it cannot be re-simulated: choose another --evaluation")
    if not run.has_weights([index]):
        kept = run.weight_updates
        index = int(kept[kept <= index][-1]) if (kept <= index).any() else int(kept[0])
    return index, seed, record


def _own_seed(run: Run) -> int:
    """The env seed of an episode that re-simulates no record: derived from the run's seed."""
    return int(np.random.SeedSequence([run.seed, 13, 99]).generate_state(1)[0])


def _make(run: Run, task: Any, render: bool = False) -> Any:
    try:
        return task.make(max_episode_steps=task.evaluation_steps,
                         render_mode="rgb_array" if render else None)
    except ValueError as error:
        raise RunError(f"{printable(run.name)}: its environment cannot be made "
                       f"({error})") from None


def _render(run: Run, task: Any, env: Any) -> np.ndarray:
    """The environment's picture (``rgb_array``); a RunError naming the id and the fix where
    it cannot draw (a missing extra such as pygame, or no ``rgb_array`` mode)."""
    import gymnasium as gym

    try:
        picture = env.render()
    except gym.error.DependencyNotInstalled as error:
        raise RunError(f"{printable(run.name)}: {task.env_id} cannot draw its picture "
                       f"({printable(str(error))}); for gymnasium's own environments: pip "
                       "install 'gymnasium[classic-control]' (or [box2d])") from None
    if picture is None or np.ndim(picture) != 3:
        raise RunError(f"{printable(run.name)}: {task.env_id} draws no rgb_array picture "
                       "(render_mode='rgb_array' gave none), so no movie can show it: give the "
                       "environment an rgb_array render mode")
    return np.asarray(picture, dtype=np.uint8)


def _episode(run: Run, task: Any, update: int | str | None, evaluation: int | None,
             steps: int | None, frames: bool, warn: bool) -> xr.Dataset:
    """A gymnasium task: one episode from an evaluation record's seed."""
    index, seed, record = _choose(run, update, evaluation)
    decide = decider(run, run.network(index))
    limit = task.evaluation_steps  # a strict rule re-simulates its record's length
    if decide.strict and record.get("length", record.get("rewards")) is not None:
        limit = int(record.get("length", len(record.get("rewards") or [])))
    limit = limit if steps is None else min(limit, int(steps))
    env = _make(run, task, render=frames)
    states, taken, values, rewards, pictures = [], [], [], [np.nan], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one state at a time: a second thread only waits for a core
    try:
        observation, _ = env.reset(seed=seed)
        fps = float(env.metadata.get("render_fps") or task.default_fps)
        for t in range(limit + 1):
            states.append(np.asarray(observation, dtype=np.float32))
            pictures += [_render(run, task, env)] if frames else []
            chosen, q = decide(states[-1][None])
            values.append(q)
            if t == limit:
                break
            taken.append(chosen)
            observation, reward, terminated, truncated, _ = env.step(decide.env_action(chosen))
            rewards.append(float(reward))
            if terminated or truncated:
                states.append(np.asarray(observation, dtype=np.float32))
                pictures += [_render(run, task, env)] if frames else []
                values.append(decide(states[-1][None])[1])
                break
    finally:
        torch.set_num_threads(threads)
        env.close()
    rewards_a = np.asarray(rewards, dtype=np.float64)
    ret = float(np.sum(rewards_a[1:], dtype=np.float64))
    mismatch = _mismatch(run, record, rewards_a[1:], ret, limit) if record else ""
    if mismatch and warn:
        warnings.warn(printable(mismatch), ResimulationWarning, stacklevel=3)
    episode = _dataset(run, decide, index, np.stack(states), rewards_a, taken, values, ret,
                       env_id=task.env_id, env_seed=seed,
                       recorded_return=float(record["return"]) if record else math.nan,
                       evaluation=int(record["index"]) if record else -1,
                       episode=int(record.get("episode", -1)), fps=fps,
                       matches=int(not mismatch), mismatch=mismatch)
    if frames:
        episode["frame"] = (("time", "row", "column", "rgb"), np.stack(pictures))
    return episode


def _mismatch(run: Run, record: dict[str, Any], rewards: np.ndarray, ret: float,
              limit: int) -> str:
    """'' when the re-simulation reproduces the record (its first ``limit`` steps where the
    rollout was cut short), else the one-line warning."""
    length = int(record.get("length", len(record.get("rewards") or []) or rewards.size))
    recorded = np.asarray(record.get("rewards") or [], dtype=np.float64)
    cut = limit < length
    if cut:  # cut short: the first steps' rewards alone
        recorded, length = recorded[:limit], limit
    want = float(ret) if cut else float(record["return"])
    tolerance = return_tolerance(rewards)
    close = abs(ret - want) <= tolerance
    n = min(recorded.size, rewards.size)
    off = np.flatnonzero(np.abs(np.round(rewards[:n], 6) - recorded[:n])
                         > REWARD_ATOL + FLOAT32_ROUNDING * np.abs(recorded[:n]))
    same_length = rewards.size == length
    if close and same_length and (recorded.size == 0 or (off.size == 0
                                                         and n == recorded.size)):
        return ""
    at = int(off[0]) if off.size else 0
    first = (f"; the rewards first differ at step {at} ({float(rewards[at])!r} against "
             f"{float(recorded[at])!r} recorded)" if off.size else "")
    return (f"{run.name}: the re-simulated evaluation (episode {record.get('episode')}, update "
            f"{record.get('update')}, env seed {record.get('env_seed')}) does not reproduce its "
            f"record: return {ret!r} over {rewards.size} steps, recorded {want!r} over "
            f"{record.get('length')} (they differ by {ret - want:.3g}; float32 rounding allows "
            f"{tolerance:.3g}){first}; the movie shows the re-simulation")


def return_tolerance(rewards: np.ndarray) -> float:
    """How far a re-simulated return may lie from its record's and still be the same episode:
    float32's summation bound ``n * u * sum |r_i|`` over the episode's ``n`` rewards (``u``:
    :data:`FLOAT32_ROUNDING`; module docstring), at least ``RETURN_RTOL`` of the return and
    1e-9."""
    rewards = np.asarray(rewards, dtype=np.float64)
    total = float(np.sum(np.abs(rewards)))
    return max(rewards.size * FLOAT32_ROUNDING * total, RETURN_RTOL * abs(float(np.sum(rewards))),
               1e-9)


def replay_frames(run: RunLike, episode: xr.Dataset, times: Iterable[int]) -> Iterator[np.ndarray]:
    """The environment's pictures (``rgb_array``) of a gymnasium episode of :func:`rollout` at
    ``times`` (ascending), made again by replaying its actions from its seed: one picture at a
    time, never the whole episode in memory."""
    run = _open(run)
    task = task_of(run)
    decide = DECIDERS[type(run.decision_space)]
    taken = episode[decide.replayed].values
    wanted = sorted(set(int(t) for t in times))
    env = _make(run, task, render=True)
    try:
        env.reset(seed=int(episode.attrs["env_seed"]))
        for t in range(wanted[-1] + 1 if wanted else 0):
            if t in wanted:
                yield _render(run, task, env)
            if t < wanted[-1]:
                env.step(decide.env_action(taken[t]))
    finally:
        env.close()


def trajectory(run: RunLike, update: int | str = "last", steps: int = 120) -> xr.Dataset:
    """The swing-up's :func:`rollout` as one variable per state variable: along ``time`` (0 =
    the start state, ``steps + 1`` entries) the state variables, ``action`` (the action taken
    at that time; NaN at the last) and ``reward`` (received on arriving; NaN at 0); attrs
    ``run``, ``update``, ``step`` and ``return`` (the sum of the rewards)."""
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    episode = rollout(run, update, steps=steps)
    data = {str(name): ("time", episode["state"].values[:, k])
            for k, name in enumerate(episode["variable"].values)}
    data["action"] = ("time", episode["action"].values)
    data["reward"] = ("time", episode["reward"].values)
    return xr.Dataset(data, coords={"time": episode["time"].values}, attrs=episode.attrs)
