"""Two-dimensional grids of states: two state variables vary, the others are held fixed.

A grid's defaults come from the run's task (``run.json`` ``task.grid`` and ``task.fixed``, the
:class:`~volatility.data.runs.TaskView` that ``run.state_variables`` carries). The swing-up's
are the paper's Figures 6 and 7, the pole angle against its angular velocity with the cart at
rest in the middle of the track::

    StateGrid(state_variables=run.state_variables)  # theta in [-pi, pi] x theta_dot in
                                                    # [-10, 10], 64 x 64, x = x_dot = 0

and a grid built without a run (``StateGrid()``) takes the same swing-up defaults.

The first axis is the horizontal axis of plots, the second the vertical one. Arrays over a grid
have the dimensions ``(<axis 2>, <axis 1>)`` (rows, then columns), e.g. ``(theta_dot, theta)``.

An axis or a fixed value may also name an *angle coordinate* of the task (``task.angles``:
Pendulum-v1's ``theta``, whose state variables are ``cos_theta`` and ``sin_theta``): the grid's
states then hold the cosine and sine of the angle (:meth:`StateGrid.states`), so they lie on
the unit circle, and :meth:`StateGrid.project` gives the angle of a state back::

    StateGrid.for_run(pendulum_run)   # theta in [-pi, pi] x theta_dot in [-8, 8], 64 x 64
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["StateGrid", "STATE_VARIABLES", "UNITS", "DEFAULT_AXES", "DEFAULT_FIXED", "MAX_BOUND"]

STATE_VARIABLES = ("x", "x_dot", "theta", "theta_dot")
"""The swing-up's state variables in state order (used when a run does not name its own)."""
UNITS = {"x": "m", "x_dot": "m/s", "theta": "rad", "theta_dot": "rad/s"}
"""Units of the swing-up's state variables, for axis labels."""
DEFAULT_AXES = {"theta": (-math.pi, math.pi, 64), "theta_dot": (-10.0, 10.0, 64)}
"""The swing-up's default axes (used when no run's task gives them)."""
DEFAULT_FIXED = {"x": 0.0, "x_dot": 0.0}
MAX_BOUND = 1e300
"""The largest magnitude of a grid bound: the plots of wider grids overflow (their spans, tick
positions and cell edges are not finite)."""

Axis = tuple[float, float, int]


def _number(text: str, what: str) -> float:
    """A float from ``text``; ``pi`` and ``-pi`` are accepted for angles."""
    token = text.strip().lower()
    if token in ("pi", "+pi", "-pi"):
        return -math.pi if token.startswith("-") else math.pi
    try:
        value = float(token)
    except ValueError:
        raise ValueError(f"{what}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{what}: {text.strip()!r} is not a finite number")
    return value


class StateGrid:
    """A regular grid over two state variables, the others fixed.

    Args:
        axes: ``{name: (low, high, points)}`` for exactly two state variables; the first is the
            horizontal axis, the second the vertical one. Points are spaced evenly, both ends
            included.
            Default: the task's ``grid`` (the swing-up's theta x theta_dot, 64 x 64).
        fixed: values of the other state variables; any not given take the task's ``fixed``
            value (its reference state's, for ``"reference"``), else 0 (the swing-up: x = x_dot
            = 0, the cart at rest at the track's centre).
        state_variables: the state variables in state order (``run.state_variables``, which
            carries the run's task); default the swing-up's ``x, x_dot, theta, theta_dot``.
        task: the task whose defaults apply (a :class:`~volatility.data.runs.TaskView`);
            default the one ``state_variables`` carries, if any.
    """

    def __init__(
        self,
        axes: Mapping[str, Axis] | None = None,
        fixed: Mapping[str, float] | None = None,
        state_variables: Sequence[str] | None = None,
        *,
        task=None,
    ):
        # A run's state variables carry its task (volatility.data.runs.StateVariables).
        task = task if task is not None else getattr(state_variables, "task", None)
        self.task = task
        if state_variables is None and task is not None:
            state_variables = task.state_variables
        self.state_variables = tuple(state_variables or STATE_VARIABLES)
        self.angles: dict[str, tuple[str, str]] = {
            name: tuple(pair) for name, pair in (getattr(task, "angles", None) or {}).items()
            if all(v in self.state_variables for v in pair)}
        valid = ", ".join([*self.state_variables, *self.angles])
        if axes is None:
            if task is not None and len(task.grid) == 2:
                axes = dict(task.grid)
            elif task is None and all(v in self.state_variables for v in DEFAULT_AXES):
                axes = dict(DEFAULT_AXES)
            else:
                raise ValueError(f"the run's task has no default grid: give two axes, e.g. "
                                 f"--grid NAME=LOW:HIGH:POINTS,NAME=LOW:HIGH:POINTS, of {valid}")
        axes = dict(axes)
        given = dict(fixed or {})
        if len(axes) != 2:
            raise ValueError(f"a grid varies exactly two state variables, got {len(axes)} "
                             f"({', '.join(axes) or 'none'}); choose two of {valid}")
        for name in [*axes, *given]:
            if name not in self.state_variables and name not in self.angles:
                raise ValueError(f"unknown state variable {name!r}; the state variables are "
                                 f"{valid}")
        both = sorted(set(self._variables(axes)) & set(self._variables(given)))
        if both:
            raise ValueError(f"{', '.join(both)} cannot be both a grid axis and fixed")
        on_axes = set(self._variables(axes))
        if len(on_axes) != sum(len(self._variables([a])) for a in axes):
            raise ValueError(f"the axes {', '.join(axes)} vary one state variable twice (an "
                             "angle and its cosine or sine)")
        # The task's fixed values of the variables off the axes, then the ones given.
        defaults = dict(task.fixed) if task is not None else {}
        fixed = {**{k: v for k, v in self._expand(defaults).items() if k not in on_axes},
                 **self._expand(given)}
        self.axes: dict[str, Axis] = {}
        for name, spec in axes.items():
            try:
                low, high, points = spec
            except (TypeError, ValueError):
                raise ValueError(f"axis {name!r}: give (low, high, points), got {spec!r}") from None
            if int(points) != points or points < 2:
                raise ValueError(f"axis {name!r}: points must be an integer >= 2, got {points!r}")
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"axis {name!r}: need finite low < high, got {low} and {high}")
            low, high, points = float(low), float(high), int(points)
            if max(abs(low), abs(high)) > MAX_BOUND:  # its span, ticks and cells overflow
                raise ValueError(f"axis {name!r}: the bounds {low:g} and {high:g} must lie "
                                 f"within -{MAX_BOUND:g}..{MAX_BOUND:g} (beyond that the span "
                                 "and the plots overflow a float)")
            step = (high - low) / (points - 1)  # distinct floats: steps over their spacing
            if not step > 2 * max(np.spacing(abs(low)), np.spacing(abs(high))):
                raise ValueError(f"axis {name!r}: {points} points between {low!r} and {high!r} "
                                 "are not distinct floats; give wider bounds or fewer points")
            self.axes[name] = (low, high, points)
        # Every variable not on an axis has a value: the ones given, else 0 (the track centre,
        # at rest, for the swing-up's x and x_dot; an angle's cosine and sine: the angle 0).
        unset = self._expand({a: 0.0 for a, (c, s) in self.angles.items()
                              if c not in fixed and s not in fixed})
        self.fixed = {v: float(fixed.get(v, unset.get(v, 0.0))) for v in self.state_variables
                      if v not in on_axes}

    def _variables(self, names) -> list[str]:
        """The state variables that coordinates ``names`` set (an angle: its cosine and sine)."""
        return [v for n in names for v in self.angles.get(n, (n,))]

    def _expand(self, values: Mapping[str, float]) -> dict[str, float]:
        """Coordinate values as state-variable values: an angle as its cosine and sine."""
        out: dict[str, float] = {}
        for name, value in values.items():
            if name in self.angles:
                cos, sin = self.angles[name]
                out[cos], out[sin] = math.cos(float(value)), math.sin(float(value))
            else:
                out[name] = value
        return out
    @classmethod
    def parse(cls, grid_spec: str | None = None, fixed_spec: str | None = None,
              state_variables: Sequence[str] | None = None, *, task=None) -> StateGrid:
        """A grid from command-line strings.

        ``grid_spec`` like ``theta=-3.1416:3.1416:64,theta_dot=-10:10:64`` (``pi`` is accepted);
        ``fixed_spec`` like ``x=0,x_dot=0``. ``None`` or an empty string means the default.
        """
        axes = None
        if grid_spec and grid_spec.strip():
            axes = {}
            for item in grid_spec.split(","):
                name, sep, rest = item.partition("=")
                name = name.strip()
                parts = rest.split(":")
                if not sep or not name or len(parts) != 3:
                    raise ValueError(f"malformed grid axis {item.strip()!r}: write "
                                     "NAME=LOW:HIGH:POINTS, e.g. theta=-3.1416:3.1416:64")
                if name in axes:
                    raise ValueError(f"grid axis {name!r} is given twice")
                low = _number(parts[0], f"grid axis {name!r} low")
                high = _number(parts[1], f"grid axis {name!r} high")
                try:
                    points = int(parts[2])
                except ValueError:
                    raise ValueError(f"grid axis {name!r}: points {parts[2].strip()!r} is not "
                                     "an integer") from None
                axes[name] = (low, high, points)
        fixed = None
        if fixed_spec is not None and fixed_spec.strip():
            fixed = {}
            for item in fixed_spec.split(","):
                name, sep, value = item.partition("=")
                name = name.strip()
                if not sep or not name:
                    raise ValueError(f"malformed fixed value {item.strip()!r}: write NAME=VALUE, "
                                     "e.g. x=0,x_dot=0")
                fixed[name] = _number(value, f"fixed {name!r}")
        return cls(axes, fixed, state_variables, task=task)

    @classmethod
    def of_records(cls, run) -> StateGrid | None:
        """The grid a run's decision records were made on (run.json ``decision_records.grid``:
        its probe states are this grid's states, ``index = i2 * n1 + i1``), or ``None`` when
        the run declares none. A declaration that is not a grid over the run's state variables
        is a ``ValueError`` naming it."""
        records = run.meta.get("decision_records") or {}
        spec = records.get("grid")
        if not spec:
            return None
        try:
            axes = {str(k): (float(a), float(b), int(n)) for k, (a, b, n) in spec["axes"].items()}
            fixed = {str(k): float(v) for k, v in (spec.get("fixed") or {}).items()}
        except (KeyError, TypeError, ValueError, AttributeError):
            raise ValueError(f"{run.name}: run.json decision_records.grid must be {{\"axes\": "
                             "{name: [low, high, points], ...}, \"fixed\": {name: value}}, got "
                             f"{spec!r}") from None
        return cls(axes, fixed, run.state_variables, task=run.task_spec)

    def same_as(self, other: StateGrid | None) -> bool:
        """The same states in the same order: ``==`` and the axes in the same order."""
        return (other is not None and self == other
                and list(self.axes) == list(other.axes))

    # -- what the grid is ----------------------------------------------------------------------

    @classmethod
    def for_run(cls, run, axes: Mapping[str, Axis] | None = None,
                fixed: Mapping[str, float] | None = None) -> StateGrid:
        """A grid over ``run``'s state variables, with its task's defaults."""
        return cls(axes, fixed, run.state_variables, task=run.task_spec)

    @property
    def names(self) -> tuple[str, str]:
        """The varying variables: (horizontal axis, vertical axis)."""
        first, second = self.axes
        return first, second

    @property
    def dims(self) -> tuple[str, str]:
        """Dimension names of arrays over the grid: (vertical axis, horizontal axis)."""
        first, second = self.names
        return second, first

    @property
    def shape(self) -> tuple[int, int]:
        """``(points of axis 2, points of axis 1)``, the shape of arrays over the grid."""
        return tuple(self.axes[d][2] for d in self.dims)  # type: ignore[return-value]

    @property
    def coords(self) -> dict[str, np.ndarray]:
        """The grid values of each varying variable (1-D float64 arrays)."""
        return {name: np.linspace(low, high, n) for name, (low, high, n) in self.axes.items()}

    def units(self, name: str) -> str:
        """Unit of a state variable (the task's; '' if unknown)."""
        if self.task is not None and name in self.task.units:
            return self.task.units[name]
        return UNITS.get(name, "")

    def label(self, name: str) -> str:
        """Axis label such as ``theta_dot (rad/s)``."""
        unit = self.units(name)
        return f"{name} ({unit})" if unit else name

    def states(self) -> np.ndarray:
        """Every grid state, ``[points of axis 2, points of axis 1, n_variables]``, state order
        (an angle axis: its cosine and sine)."""
        first, second = self.names
        coords = self.coords
        along = {}
        for name, values in ((first, coords[first][None, :]), (second, coords[second][:, None])):
            if name in self.angles:
                cos, sin = self.angles[name]
                along[cos], along[sin] = np.cos(values), np.sin(values)
            else:
                along[name] = values
        out = np.empty((*self.shape, len(self.state_variables)), dtype=np.float64)
        for k, name in enumerate(self.state_variables):
            out[..., k] = along[name] if name in along else self.fixed[name]
        return out

    @property
    def linear(self) -> bool:
        """Whether every axis is a state variable itself (no angle axis): the grid's states are
        then affine in its coordinates, as the fused grid and slice kernels assume."""
        return not any(name in self.angles for name in self.names)

    @property
    def varied(self) -> tuple[str, ...]:
        """The state variables the axes set, in state order (an angle's cosine and sine)."""
        on_axes = set(self._variables(self.axes))
        return tuple(v for v in self.state_variables if v in on_axes)

    def project(self, states: np.ndarray) -> np.ndarray:
        """The grid coordinates ``[..., 2]`` (axis 1, axis 2) of ``states [..., n_variables]``:
        a variable's value, an angle's ``atan2(sin, cos)`` in [-pi, pi]."""
        states = np.asarray(states, dtype=np.float64)
        out = []
        for name in self.names:
            if name in self.angles:
                cos, sin = (self.state_variables.index(v) for v in self.angles[name])
                out.append(np.arctan2(states[..., sin], states[..., cos]))
            else:
                out.append(states[..., self.state_variables.index(name)])
        return np.stack(out, axis=-1)

    def check(self, state_variables: Sequence[str]) -> None:
        """Raise ``ValueError`` unless this grid is over ``state_variables`` (a run's)."""
        if tuple(state_variables) != self.state_variables:
            raise ValueError(
                f"the grid is over the state variables {', '.join(self.state_variables)} but the "
                f"run's are {', '.join(state_variables)}; build the grid with "
                "StateGrid(..., state_variables=run.state_variables)")

    @property
    def spec(self) -> str:
        """The axes as a ``--grid`` string (``repr`` precision, so it parses back exactly)."""
        return ",".join(f"{n}={lo!r}:{hi!r}:{p}" for n, (lo, hi, p) in self.axes.items())

    @property
    def fixed_spec(self) -> str:
        """The fixed values as a ``--fixed`` string."""
        return ",".join(f"{n}={v!r}" for n, v in self.fixed.items())

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, StateGrid) and self.axes == other.axes
                and self.fixed == other.fixed and self.state_variables == other.state_variables)

    def __repr__(self) -> str:
        return f"StateGrid(axes={self.axes!r}, fixed={self.fixed!r})"
