"""The task of a run recorded by :func:`agents.record`: from a task spec, or derived from a
gymnasium environment (its id, its spaces, its variables' names where known), and the default
analysis grid chosen when the run is created (known grids, finite observation bounds, or the
states visited by then)."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np

from agents.tasks.spec import StateVariable, TaskSpec

__all__ = ["OwnTask", "derive_task", "choose_grid", "GRID_POINTS", "SWINGUP_IDS"]

GRID_POINTS = 64
"""Points per axis of the default analysis grid of a run whose weights are kept."""
SWINGUP_IDS = ("CartPoleSwingUp-v0", "agents:CartPoleSwingUp-v0")
_TRIG = ("cos", "sin")


class OwnTask(TaskSpec):
    """An environment the task registry does not describe (observations that are not a vector,
    an unregistered env, a wrapper that changes the observation): its variables ``obs0, obs1,
    ...`` (the observation flattened), its actions, its grid. A reader shows such runs but
    cannot simulate them (``task.id`` ``own``)."""

    id = "own"

    def __init__(self, env_id: str | None, observation_shape: tuple[int, ...],
                 action_space: dict[str, Any], evaluation_steps: int,
                 solved_threshold: float | None):
        self.env_id = env_id
        self.observation_shape = tuple(int(n) for n in observation_shape)
        size = int(np.prod(self.observation_shape))
        self.state = tuple(StateVariable(f"obs{i}", "") for i in range(size))
        self.action_space = action_space
        self.grid, self.fixed, self.reference_state = {}, "reference", None
        self.start_state = None
        self.evaluation_steps = int(evaluation_steps)
        self.solved_threshold = math.inf if solved_threshold is None else float(solved_threshold)

    def settings(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "observation_shape": list(self.observation_shape)}

    @property
    def slug(self) -> str:
        """The first part of the run's name: the env's id (``own`` without one)."""
        from agents.tasks.gym_env import env_slug

        return env_slug(self.env_id) if self.env_id else "own"

    def to_meta(self) -> dict[str, Any]:
        meta = super().to_meta()
        if not math.isfinite(self.solved_threshold):
            meta["evaluation"]["solved_threshold"] = None
        return meta


def _action_space(env: Any, spec_id: str | None) -> dict[str, Any]:
    from gymnasium import spaces

    act = env.action_space
    if isinstance(act, spaces.Discrete):
        n = int(act.n)
        if n > 127:
            raise ValueError(f"env has {n} actions; a run keeps an action index in an int8, so "
                             "at most 127: record another environment")
        from agents.tasks.gym_discrete import ACTION_VALUES

        values, name = ACTION_VALUES.get(spec_id or "", ((), "action"))
        if len(values) != n:
            values, name = tuple(float(i) for i in range(n)), "action"
        return {"kind": "discrete", "values": [float(v) for v in values], "name": name,
                "units": ""}
    if isinstance(act, spaces.Box) and len(act.shape) == 1 and np.all(np.isfinite(act.low)) \
            and np.all(np.isfinite(act.high)):
        from agents.tasks.gym_box import ACTION_NAMES
        from agents.tasks.gym_env import variable_names

        names = variable_names(ACTION_NAMES.get(spec_id or ""), int(act.shape[0]), "a")
        return {"kind": "box", "low": [float(v) for v in act.low],
                "high": [float(v) for v in act.high], "names": list(names)}
    raise ValueError(f"env has {act} actions; agents.record records Discrete actions or 1-D Box "
                     "actions with finite bounds")


def derive_task(env: Any) -> tuple[TaskSpec, tuple[int, ...]]:
    """The run's task of ``env`` (a gymnasium environment, or a :class:`TaskSpec` as it is)
    and the observation's shape (what the modules take; ``(state_dim,)`` for a vector)."""
    if isinstance(env, TaskSpec):
        if not env.state or env.action_space.get("kind") not in ("discrete", "box"):
            raise ValueError(f"env is the task {env!r}, which has no state variables or no "
                             "discrete/box action_space; give a complete task spec or the env")
        return copy.copy(env), (env.state_dim,)
    from gymnasium import spaces

    observation = getattr(env, "observation_space", None)
    if not isinstance(observation, spaces.Box) or not observation.shape:
        raise ValueError(f"env observes {observation}; agents.record records Box observations "
                         "(a vector, or an image: an array of numbers); give a gymnasium env or "
                         "a task spec (agents.tasks)")
    spec = getattr(env, "spec", None)
    spec_id = getattr(spec, "id", None)
    space = _action_space(env, spec_id)
    shape = tuple(int(n) for n in observation.shape)
    limit = getattr(spec, "max_episode_steps", None)
    threshold = getattr(spec, "reward_threshold", None)
    task = _registered_task(env, spec, space, shape) if spec_id and len(shape) == 1 else None
    if task is None:
        task = OwnTask(spec_id, shape, space, int(limit or 1000), threshold)
    task.observation_low = np.asarray(observation.low, np.float64).reshape(-1)
    task.observation_high = np.asarray(observation.high, np.float64).reshape(-1)
    return task, shape


def _registered_task(env: Any, spec: Any, space: dict[str, Any], shape: tuple[int, ...]
                     ) -> TaskSpec | None:
    """The registry's task of a registered env with vector observations (the swing-up's,
    ``gym-discrete`` or ``gym``), or ``None`` where the env does not match it (a wrapper that
    changes the observation or the actions, settings JSON cannot hold)."""
    kwargs = {k: v for k, v in (spec.kwargs or {}).items() if k != "render_mode"}
    try:
        json.dumps(kwargs)
    except (TypeError, ValueError):
        return None
    try:
        if spec.id in SWINGUP_IDS:
            from agents.tasks.swingup import SwingUpTask

            physics = getattr(env.unwrapped, "physics", None)
            task = SwingUpTask(physics) if physics is not None else SwingUpTask()
        elif space["kind"] == "discrete":
            from agents.tasks.gym_discrete import GymDiscreteTask

            task = GymDiscreteTask(spec.id, kwargs)
        else:
            from agents.tasks.gym_box import GymBoxTask

            limit = spec.max_episode_steps
            task = GymBoxTask(spec.id, kwargs, evaluation_steps=limit,
                              exploration_cap=int(limit or 1_000_000))
    except ValueError:
        return None
    if task.state_dim != shape[0] or task.action_space.get("kind") != space["kind"]:
        return None
    if space["kind"] == "discrete" and len(task.action_space["values"]) != len(space["values"]):
        return None
    return task


def _reference(states: np.ndarray) -> tuple[float, ...]:
    """The visited state nearest the states' median, in units of their spread."""
    spread = states.std(0)
    spread[spread == 0] = 1.0
    distance = np.abs((states - np.median(states, 0)) / spread).sum(1)
    return tuple(float(v) for v in states[int(np.argmin(distance))])


def _pick(task: TaskSpec, visited: np.ndarray, image: bool) -> list[int]:
    """The two variables the default grid spans: an image's two that vary most over the
    visited states; else the first two that are not a cos/sin feature (then those)."""
    if image:
        if not len(visited):
            raise ValueError("the grid of an image observation comes from the visited states: "
                             "call rec.transition(...) before the first rec.update(), or give "
                             "grid={name: (low, high, points), ...}")
        order = np.argsort(-visited.std(0), kind="stable")[:2]
        return sorted(int(i) for i in order)
    names = task.state_names
    plain = [i for i, n in enumerate(names) if not n.startswith(_TRIG)]
    trig = [i for i, n in enumerate(names) if n.startswith(_TRIG)]
    return sorted((plain + trig)[:2])


def choose_grid(task: TaskSpec, visited: np.ndarray, points: int, image: bool) -> None:
    """Set ``task.grid`` (where it has none), ``fixed`` and ``reference_state``: a known grid;
    else two variables over their finite observation bounds, or over the visited states' range
    widened by a tenth; the other variables at the visited state nearest the median (no
    visited state: the bounds' middle, else 0)."""
    visited = np.asarray(visited, np.float64).reshape(-1, task.state_dim)
    if task.state_dim < 2:
        raise ValueError(f"the task has {task.state_dim} state variable; the analysis maps "
                         "decisions over two")
    if not task.grid:
        low = getattr(task, "observation_low", np.full(task.state_dim, -np.inf))
        high = getattr(task, "observation_high", np.full(task.state_dim, np.inf))
        grid = {}
        for k in _pick(task, visited, image):
            lo, hi = float(low[k]), float(high[k])
            if image or not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo > 1e6:
                if not len(visited):
                    raise ValueError(f"{task.state_names[k]} has no finite bounds, so the grid "
                                     "comes from the visited states: call rec.transition(...) "
                                     "before the first rec.update(), or give grid=")
                lo, hi = float(visited[:, k].min()), float(visited[:, k].max())
                pad = 0.1 * (hi - lo) if hi > lo else 1.0
                lo, hi = lo - pad, hi + pad
            grid[task.state_names[k]] = (lo, hi, points)
        task.grid = grid
    if task.fixed == "reference" or not isinstance(task.fixed, dict):
        if len(visited):
            task.fixed = "reference"
            task.reference_state = _reference(visited)
        else:
            low = getattr(task, "observation_low", None)
            high = getattr(task, "observation_high", None)
            mid = [0.5 * (a + b) if low is not None and math.isfinite(a + b) else 0.0
                   for a, b in zip(low if low is not None else [0.0] * task.state_dim,
                                   high if high is not None else [0.0] * task.state_dim)]
            task.fixed = {n: float(v) for n, v in zip(task.state_names, mid)
                          if n not in task.grid}
