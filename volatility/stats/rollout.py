"""Rollouts: the greedy ensemble of one checkpoint driven through its task's simulator.

The task comes from the run (``run.json`` ``task``: its id and settings) through the task
registry of :mod:`agents.tasks`, so a rollout uses the very simulation and evaluation protocol
the run was trained and evaluated with.
"""

from __future__ import annotations

import os

import numpy as np
import torch
import xarray as xr

from agents.algorithms.crowdq import vote
from volatility.data.records import RunError
from volatility.data.runs import Run, open_run
from volatility.stats.slices import read_steps, reading

__all__ = ["trajectory", "task_of", "resolve_update"]

RunLike = Run | str | os.PathLike


def task_of(run: Run):
    """The run's task from the task registry (:func:`agents.tasks.get`), with its stored
    settings (the swing-up: the physics, its version included); a RunError where this version
    does not know the task or cannot read its settings."""
    import agents.tasks

    settings = dict(run.task_spec.settings)
    try:
        return agents.tasks.get(run.task, settings)
    except (TypeError, ValueError) as error:
        raise RunError(f"{run.path / 'run.json'}: its task {run.task!r} cannot be simulated "
                       f"({error}); rollouts and movies need a task this version knows (or "
                       "a newer crowd-volatility)") from None


def resolve_update(run: Run, update: int | str) -> int:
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


# --- the rollout ------------------------------------------------------------------------------


def trajectory(run: RunLike, update: int | str = "last", steps: int = 120) -> xr.Dataset:
    """The greedy ensemble of checkpoint ``update`` driven from the start state for ``steps``.

    The evaluation protocol of training (the task's ``evaluate``, with the run's task settings,
    and the training vote over members); a pixel task's policy sees the frames it renders, and a
    cnn run's networks evaluate them as they come. Returns a Dataset along ``time`` (0 = the start
    state, ``steps + 1`` entries) with one variable per state variable, ``action`` (the action
    taken at that time; NaN at the last) and ``reward`` (received on arriving; NaN at 0);
    attrs ``run``, ``update``, ``step`` and ``return`` (the sum of the rewards).
    """
    run = open_run(run) if not isinstance(run, Run) else run
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    task = task_of(run)
    read_steps(run)
    index = resolve_update(run, update)
    with reading(run):
        net = run.network(index)
    actions_taken: list[float] = []
    values = torch.tensor(run.actions, dtype=torch.float64)

    frames = getattr(net, "takes_frames", False)  # a cnn: a pixel task's policy gets frames

    def policy(observed: torch.Tensor) -> torch.Tensor:
        q = net(observed if frames else observed.to(torch.float32))  # [member, n, action]
        chosen = values[vote(q.movedim(0, -2))]
        actions_taken.append(float(chosen[0]))
        return chosen

    result = task.evaluate(policy, 1, steps, record_states=True)
    states = result.states[:, 0].numpy()
    rewards = np.asarray(task.rewards(states[1:]), dtype=np.float64)
    data = {name: ("time", states[:, k]) for k, name in enumerate(run.state_variables)}
    data["action"] = ("time", np.append(actions_taken, np.nan))
    data["reward"] = ("time", np.concatenate([[np.nan], rewards]))
    return xr.Dataset(data, coords={"time": np.arange(steps + 1)},
                      attrs={"run": run.name, "update": index, "step": int(run.steps[index]),
                             "return": float(result.returns[0]), "ensemble_size":
                             run.ensemble_size, "seed": run.seed})
