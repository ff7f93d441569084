"""A run's task as the run format describes it (``run.json`` ``task``): :class:`TaskView`, and
:class:`StateVariables`, the state variables' names carrying their task (re-exported by
:mod:`volatility.data.runs`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

__all__ = ["TaskView", "StateVariables", "angle_coordinates"]


@dataclass(frozen=True)
class TaskView:
    """A read-only view of a run's task (``run.json`` ``task``, format version 2).

    ``grid`` and ``fixed`` are the task's default analysis grid (``{name: (low, high,
    points)}``) and the values of the other state variables (``"reference"`` already resolved
    to the reference state's values).

    ``angles`` are the task's angle coordinates (run.json ``task.coordinates.angles``: ``{X:
    (cos variable, sin variable)}``, :func:`angle_coordinates`); where the task declares an
    angle grid (``task.coordinates.grid``) it is ``grid`` (its axes may be angles, whose
    cosine and sine a grid derives) and ``fixed`` may name angles too; ``units`` holds the
    angles' units. A run whose decision records were made on a grid of state variables
    (``decision_records.grid`` without an angle axis: every run recorded before angle grids)
    keeps ``task.grid``, the grid its records serve.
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
    angles: Mapping[str, tuple[str, str]] = field(
        default_factory=lambda: MappingProxyType({}))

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
        units = {v["name"]: str(v.get("units") or "") for v in state}
        angles, angle_units = angle_coordinates(task, names)
        coordinates = task.get("coordinates") or {}
        records = meta.get("decision_records") or {}
        if angles and coordinates.get("grid") and _records_on_angles(records, angles):
            grid, fixed = _angle_grid(coordinates, names, angles, fixed)
        units.update(angle_units)
        start = task.get("start_state")
        return cls(
            id=str(task["id"]), state_variables=names,
            units=MappingProxyType(units),
            wrap=MappingProxyType({v["name"]: (tuple(v["wrap"]) if v.get("wrap") else None)
                                   for v in state}),
            grid=MappingProxyType(grid), fixed=MappingProxyType(fixed),
            start_state=tuple(float(v) for v in start) if start is not None else None,
            reference_state=reference, env_id=task.get("env_id"),
            settings=MappingProxyType(dict(task.get("settings") or {})),
            evaluation=MappingProxyType(dict(task.get("evaluation") or {})),
            angles=MappingProxyType(angles))


def _records_on_angles(records: Mapping[str, Any], angles: Mapping[str, Any]) -> bool:
    """Whether a run's decision records (``decision_records``) leave the angle grid its
    default: none on a grid, or a grid with an angle axis."""
    grid = records.get("grid") if isinstance(records, Mapping) else None
    axes = grid.get("axes") if isinstance(grid, Mapping) else None
    return not grid or (isinstance(axes, Mapping) and any(a in angles for a in axes))


def _fault(problem: str) -> Exception:
    from volatility.data.records import RunError

    return RunError(f"run.json task.coordinates: {problem} (docs/run-format.md, "
                    "task.coordinates): fix the writer of the run")


def angle_coordinates(task: Mapping[str, Any], names: Sequence[str]
                      ) -> tuple[dict[str, tuple[str, str]], dict[str, str]]:
    """The angle coordinates of run.json ``task`` (``task.coordinates.angles``) over the state
    variables ``names``: ``({X: (cos variable, sin variable)}, {X: units})``; none for a task
    without ``coordinates`` (every run written before them). A malformed declaration is a
    RunError naming it."""
    declared = (task.get("coordinates") or {})
    if not isinstance(declared, Mapping):
        raise _fault(f"must be an object, got {declared!r}")
    angles, units = {}, {}
    entries = declared.get("angles") or {}
    if not isinstance(entries, Mapping):
        raise _fault(f"angles must be an object name -> {{cos, sin, units}}, got {entries!r}")
    for name, entry in entries.items():
        pair = (entry.get("cos"), entry.get("sin")) if isinstance(entry, Mapping) else ()
        if name in names or len(pair) != 2 or not all(v in names for v in pair) or \
                pair[0] == pair[1]:
            raise _fault(f"angles.{name} must name a new coordinate and two state variables "
                         f"{{\"cos\": ..., \"sin\": ...}} of {', '.join(names)}, got {entry!r}")
        angles[str(name)] = (str(pair[0]), str(pair[1]))
        units[str(name)] = str(entry.get("units") or "rad")
    used = [v for pair in angles.values() for v in pair]
    if len(set(used)) != len(used):
        raise _fault(f"angles use a state variable twice ({', '.join(used)})")
    return angles, units


def _angle_grid(coordinates: Mapping[str, Any], names: Sequence[str],
                angles: Mapping[str, tuple[str, str]], fixed: Mapping[str, float]
                ) -> tuple[dict[str, tuple[float, float, int]], dict[str, float]]:
    """``task.coordinates``' grid and the fixed values off it: the declared ones (angles or
    state variables), then the task's ``fixed`` for the other state variables."""
    known = (*names, *angles)
    try:
        grid = {str(k): (float(a), float(b), int(n))
                for k, (a, b, n) in coordinates["grid"].items()}
        declared = {str(k): float(v) for k, v in (coordinates.get("fixed") or {}).items()}
    except (AttributeError, TypeError, ValueError):
        raise _fault(f"grid must be {{name: [low, high, points]}} and fixed {{name: value}}, "
                     f"got {coordinates.get('grid')!r} and {coordinates.get('fixed')!r}") from None
    odd = [k for k in [*grid, *declared] if k not in known]
    if len(grid) != 2 or odd or not all(math.isfinite(a) and math.isfinite(b) and a < b
                                        and n >= 2 for a, b, n in grid.values()):
        raise _fault(f"grid must vary two of {', '.join(known)} with finite low < high and "
                     f"points >= 2, and fixed name only those, got {dict(coordinates)!r}")
    set_by = set(grid) | set(declared)
    covered = {v for a, pair in angles.items() if a in set_by for v in pair}
    rest = {k: v for k, v in fixed.items() if k not in covered and k not in set_by}
    return grid, {**rest, **{k: v for k, v in declared.items() if k not in grid}}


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
