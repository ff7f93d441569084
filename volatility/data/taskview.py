"""A run's task as the run format describes it (``run.json`` ``task``): :class:`TaskView`, and
:class:`StateVariables`, the state variables' names carrying their task (re-exported by
:mod:`volatility.data.runs`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

__all__ = ["TaskView", "StateVariables"]


@dataclass(frozen=True)
class TaskView:
    """A read-only view of a run's task (``run.json`` ``task``, format version 2).

    ``grid`` and ``fixed`` are the task's default analysis grid (``{name: (low, high,
    points)}``) and the values of the other state variables (``"reference"`` already resolved
    to the reference state's values).
    """

    id: str
    state_variables: tuple[str, ...]
    units: Mapping[str, str]
    wrap: Mapping[str, tuple[float, float] | None]
    grid: Mapping[str, tuple[float, float, int]]
    fixed: Mapping[str, float]
    start_state: tuple[float, ...] | None
    reference_state: tuple[float, ...] | None
    env_id: str | None
    settings: Mapping[str, Any]
    evaluation: Mapping[str, Any]

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> TaskView:
        """The view of a version-2 ``run.json``'s ``task`` (checked by ``check_meta``)."""
        task = meta["task"]
        state = task["state"]
        names = tuple(v["name"] for v in state)
        reference = task.get("reference_state")
        reference = tuple(float(v) for v in reference) if reference is not None else None
        fixed = task.get("fixed") or {}
        if fixed == "reference":
            fixed = dict(zip(names, reference or ()))
        grid = {k: (float(a), float(b), int(n)) for k, (a, b, n) in (task.get("grid") or
                                                                     {}).items()}
        fixed = {k: float(v) for k, v in fixed.items() if k not in grid}
        start = task.get("start_state")
        return cls(
            id=str(task["id"]), state_variables=names,
            units=MappingProxyType({v["name"]: str(v.get("units") or "") for v in state}),
            wrap=MappingProxyType({v["name"]: (tuple(v["wrap"]) if v.get("wrap") else None)
                                   for v in state}),
            grid=MappingProxyType(grid), fixed=MappingProxyType(fixed),
            start_state=tuple(float(v) for v in start) if start is not None else None,
            reference_state=reference, env_id=task.get("env_id"),
            settings=MappingProxyType(dict(task.get("settings") or {})),
            evaluation=MappingProxyType(dict(task.get("evaluation") or {})))


class StateVariables(tuple):
    """A run's state variables in state order: a tuple of names that also carries the run's
    task (:class:`TaskView`), so a :class:`~volatility.data.grid.StateGrid` built over them
    takes the task's default grid, fixed values and units."""

    task: TaskView | None

    def __new__(cls, names: Sequence[str], task: TaskView | None = None) -> StateVariables:
        out = super().__new__(cls, names)
        out.task = task
        return out

    def __reduce__(self):
        return (StateVariables, (tuple(self), self.task))
