"""What a task is to the learners, the training driver and the run format.

A :class:`TaskSpec` describes a task's state variables, its actions, the default analysis grid
over its states, its start state and evaluation protocol, and gives a batched simulator
(:meth:`TaskSpec.batch`), the evaluation (:meth:`TaskSpec.evaluate`) and a renderer
(:meth:`TaskSpec.render`). :meth:`TaskSpec.to_meta` is run.json's ``task`` object (format 2,
``docs/run-format.md``). Tasks are found by id with :func:`agents.tasks.get`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["StateVariable", "TaskSpec", "grid_states"]


@dataclass(frozen=True)
class StateVariable:
    """One variable of a task's state vector."""

    name: str
    units: str
    wrap: tuple[float, float] | None = None
    """``(low, high)`` if the variable is an angle wrapped into that interval, else ``None``."""

    def to_meta(self) -> dict[str, Any]:
        """run.json's description of the variable: ``{"name", "units", "wrap"}``."""
        return {"name": self.name, "units": self.units,
                "wrap": None if self.wrap is None else [float(w) for w in self.wrap]}


class TaskSpec:
    """A task: subclasses set the class attributes and implement :meth:`settings`,
    :meth:`batch` and :meth:`evaluate` (and :meth:`render` where frames can be drawn)."""

    id: str = ""
    """The registry id (:func:`agents.tasks.get`), also the first part of run names."""
    env_id: str | None = None
    """The gymnasium id of the same task, if registered."""
    state: tuple[StateVariable, ...] = ()
    """The state variables, in the order of the state vector."""
    action_space: dict[str, Any] = {}
    """run.json ``action_space``: ``{"kind": "discrete", "values": [...], ...}`` or
    ``{"kind": "box", "low": [...], "high": [...], "names": [...]}``."""
    grid: dict[str, tuple[float, float, int]] = {}
    """Default analysis grid: variable name -> ``(low, high, points)``."""
    fixed: dict[str, float] | str = {}
    """Values of the variables off the grid, or ``"reference"`` (use :attr:`reference_state`)."""
    reference_state: tuple[float, ...] | None = None
    """A visited state, for ``fixed = "reference"``."""
    start_state: tuple[float, ...] | None = ()
    """Where training and evaluation start (``None`` where the environment's reset decides)."""
    evaluation_steps: int = 0
    """Steps of one evaluation."""
    solved_threshold: float = 0.0
    """An evaluation return at or above this counts as solved."""
    settings_offline: bool = False
    """Whether :meth:`from_settings` reads ``task.settings`` without making anything outside
    this project (no gymnasium environment), so every reader of run.json checks them when it
    reads the file; a gymnasium task's settings are checked when its environment is made."""

    @property
    def state_names(self) -> tuple[str, ...]:
        """The state variables' names."""
        return tuple(v.name for v in self.state)

    @property
    def state_dim(self) -> int:
        """Length of the state vector."""
        return len(self.state)

    @property
    def action_values(self) -> tuple[float, ...]:
        """The values of a discrete action space (``ValueError`` for a box)."""
        if self.action_space.get("kind") != "discrete":
            raise ValueError(f"task {self.id!r} has no discrete actions")
        return tuple(float(v) for v in self.action_space["values"])

    def settings(self) -> dict[str, Any]:
        """The task's own configuration (run.json ``task.settings``)."""
        raise NotImplementedError

    def to_meta(self) -> dict[str, Any]:
        """run.json's ``task`` object (format 2)."""
        return {
            "id": self.id,
            "env_id": self.env_id,
            "settings": self.settings(),
            "state": [v.to_meta() for v in self.state],
            "grid": {k: [float(lo), float(hi), int(n)] for k, (lo, hi, n) in self.grid.items()},
            "fixed": (self.fixed if isinstance(self.fixed, str)
                      else {k: float(v) for k, v in self.fixed.items()}),
            "reference_state": (None if self.reference_state is None
                                else [float(v) for v in self.reference_state]),
            "start_state": (None if self.start_state is None
                            else [float(v) for v in self.start_state]),
            "evaluation": {"steps": int(self.evaluation_steps),
                           "solved_threshold": float(self.solved_threshold)},
        }

    def resolved_fixed(self) -> dict[str, float]:
        """:attr:`fixed` as values (``"reference"``: the reference state's)."""
        if self.fixed == "reference":
            return dict(zip(self.state_names, self.reference_state or ()))
        return dict(self.fixed) if isinstance(self.fixed, dict) else {}

    def use_grid(self, grid: dict[str, tuple[float, float, int]]) -> None:
        """Make ``grid`` (over state variables) the default analysis grid."""
        self.grid = dict(grid)

    def set_grid_points(self, points: int) -> None:
        """The default analysis grid at ``points`` per axis (a run whose decision records are
        made on :meth:`probe_grid` analyses that grid by default)."""
        self.grid = {k: (lo, hi, int(points)) for k, (lo, hi, _) in self.grid.items()}

    def probe_grid(self, points: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """The states ``[n2 * n1, state_dim]`` float32 of the default grid (at ``points`` per
        axis; ``None``: its own) and run.json's ``decision_records.grid`` for them: the first
        axis varies fastest (``index = i2 * n1 + i1``), the other variables at the fixed values
        (0 where none is given). The task is left as it is."""
        grid = self.grid if points is None else {
            k: (lo, hi, int(points)) for k, (lo, hi, _) in self.grid.items()}
        return grid_states(grid, {}, self.resolved_fixed(), self.state_names)

    def batch(self, n: int):
        """A batched simulator of ``n`` independent copies of the task."""
        raise NotImplementedError

    def evaluate(self, policy: Callable, n: int, steps: int | None = None):
        """The evaluation protocol: ``n`` fresh copies under ``policy`` for ``steps`` steps
        (default :attr:`evaluation_steps`)."""
        raise NotImplementedError

    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per control step (what a movie's clock shows)."""
        raise NotImplementedError

    def rewards(self, states: np.ndarray) -> np.ndarray:
        """The reward of arriving in each of ``states [N, state_dim]`` -> ``[N]`` float64."""
        raise NotImplementedError

    def render(self, states: np.ndarray) -> np.ndarray | None:
        """Frames ``[N, H, W, 3]`` uint8 of states ``[N, state_dim]``; ``None`` if the task
        cannot draw itself."""
        return None


def grid_states(axes: dict[str, tuple[float, float, int]], angles: dict[str, tuple[str, str]],
                fixed: dict[str, float], names: tuple[str, ...]
                ) -> tuple[np.ndarray, dict[str, Any]]:
    """The states ``[n2 * n1, len(names)]`` float32 of a grid over two ``axes`` (state variables,
    or angle coordinates of ``angles``: ``{X: (cos variable, sin variable)}``, whose cosine and
    sine the states hold), the first varying fastest, the other variables at ``fixed`` (state
    variables or angles; 0 where none is given), and run.json's ``decision_records.grid``
    (``fixed`` there as state variables: an angle's cosine and sine). The same states as a
    reader's ``StateGrid`` of that declaration, to the bit."""
    (first, (lo1, hi1, n1)), (second, (lo2, hi2, n2)) = list(axes.items())
    along: dict[str, np.ndarray] = {}
    for name, values in ((first, np.linspace(lo1, hi1, n1)[None, :]),
                         (second, np.linspace(lo2, hi2, n2)[:, None])):
        cos_sin = angles.get(name)
        if cos_sin:
            along[cos_sin[0]], along[cos_sin[1]] = np.cos(values), np.sin(values)
        else:
            along[name] = values
    values: dict[str, float] = {}
    for name, value in fixed.items():
        cos_sin = angles.get(name)
        if cos_sin:
            values[cos_sin[0]], values[cos_sin[1]] = math.cos(value), math.sin(value)
        else:
            values[name] = float(value)
    states = np.zeros((n2, n1, len(names)), dtype=np.float64)
    for k, name in enumerate(names):
        states[..., k] = along[name] if name in along else values.get(name, 0.0)
    meta = {"axes": {first: [float(lo1), float(hi1), int(n1)],
                     second: [float(lo2), float(hi2), int(n2)]},
            "fixed": {n: float(values.get(n, 0.0)) for n in names if n not in along}}
    return states.reshape(n2 * n1, len(names)).astype(np.float32), meta
