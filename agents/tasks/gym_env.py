"""What the two gymnasium tasks share: making the environment, reading its spaces and limits,
naming its variables, the default grid from visited states, angle coordinates, and run names.

An observation that holds an angle as two features ``cos_X`` and ``sin_X`` (Pendulum-v1's
``cos_theta``/``sin_theta``, Acrobot-v1's two joints) has the *angle coordinate* ``X``
(:func:`angle_pairs`): its default analysis grid (:attr:`GymEnvTask.angle_grid`, run.json
``task.coordinates``) sweeps ``X`` over [-pi, pi] and its velocity ``X_dot`` over the
observation's bounds, the cosine and sine derived from the angle, so every grid state is one
the environment can be in; the other angles are held at 0 (cos 1, sin 0).

:class:`GymEnvTask` is the base of :class:`agents.tasks.gym_box.GymBoxTask` (id ``gym``: Box
actions, the DDPG learner's) and :class:`agents.tasks.gym_discrete.GymDiscreteTask` (id
``gym-discrete``: Discrete actions, Stable-Baselines3 DQN's).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.tasks.spec import StateVariable, TaskSpec, grid_states

__all__ = ["GymEnvTask", "EnvFacts", "env_slug", "variable_names", "angle_pairs",
           "ANGLE_POINTS"]

ANGLE_POINTS = 64
"""Points per axis of an angle grid."""


def env_slug(env_id: str) -> str:
    """A gymnasium id as the first part of a run's name: ``BipedalWalker-v3`` ->
    ``bipedalwalker-v3`` (letters, digits and ``-`` only)."""
    return re.sub(r"[^a-z0-9]+", "-", env_id.split(":")[-1].lower()).strip("-")


def variable_names(known: tuple[str, ...] | None, count: int, prefix: str) -> tuple[str, ...]:
    """``known`` where it names ``count`` variables, else ``prefix0, prefix1, ...``."""
    if known is not None and len(known) == count:
        return tuple(known)
    return tuple(f"{prefix}{i}" for i in range(count))


def angle_pairs(names: tuple[str, ...]) -> dict[str, tuple[str, str]]:
    """``{X: (cos_X, sin_X)}`` for every angle whose cosine and sine are both among ``names``,
    in the order of the cosines."""
    present = set(names)
    return {name[4:]: (name, f"sin_{name[4:]}") for name in names
            if name.startswith("cos_") and len(name) > 4 and f"sin_{name[4:]}" in present}


@dataclass(frozen=True)
class EnvFacts:
    """What a task reads from one made environment: its spaces, ``spec.reward_threshold``,
    ``spec.max_episode_steps`` and ``metadata['render_fps']`` (``None`` where absent)."""

    observation_space: Any
    action_space: Any
    reward_threshold: float | None
    episode_limit: int | None
    fps: float | None


class GymEnvTask(TaskSpec):
    """A gymnasium environment with a 1-D Box observation, as a task. Subclasses set
    :attr:`example_id` (named in the error for an unknown id) and :attr:`default_fps`."""

    example_id = "CartPole-v1"
    default_fps = 30.0
    env_id: str
    kwargs: dict[str, Any]
    angles: dict[str, tuple[str, str]] = {}
    """The angle coordinates of the observation (:func:`angle_pairs`)."""
    angle_grid: dict[str, tuple[float, float, int]] = {}
    """The default grid over angle coordinates and state variables (run.json
    ``task.coordinates.grid``); empty without angles."""
    angle_fixed: dict[str, float] = {}
    """The values of the coordinates off :attr:`angle_grid` that the task sets (the other
    angles at 0; the rest: :attr:`fixed`)."""
    angle_axes: tuple[str, ...] = ()
    """The two axes of :attr:`angle_grid` (the second's range may wait for visited states)."""

    def inspect(self, check) -> EnvFacts:
        """Make the environment once and return its :class:`EnvFacts`. Its observation must
        be a 1-D Box, and ``check(action_space)`` raises the one-line ``ValueError`` for actions
        the task cannot take."""
        import gymnasium as gym

        env = self.make()
        try:
            obs, act = env.observation_space, env.action_space
            if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
                raise ValueError(f"{self.env_id} observes {obs}; this task needs a 1-D Box "
                                 "observation (a vector of numbers)")
            check(act)
            spec = env.spec
            limit = spec.max_episode_steps if spec is not None else None
            fps = env.metadata.get("render_fps")
            return EnvFacts(obs, act, spec.reward_threshold if spec is not None else None,
                            int(limit) if limit else None, float(fps) if fps else None)
        finally:
            env.close()

    def name_state(self, known: tuple[str, ...] | None, units: tuple[str, ...] | None,
                   dim: int) -> None:
        """Set :attr:`state`: the ``known`` names (and ``units``) where they fit ``dim``
        variables, else ``obs0, obs1, ...`` without units."""
        names = variable_names(known, dim, "obs")
        units = units if names == known and units is not None else ("",) * dim
        self.state = tuple(StateVariable(n, u) for n, u in zip(names, units))

    def set_angle_grid(self, low: Any, high: Any, fixed: dict[str, float] | None = None) -> None:
        """Set :attr:`angles`, :attr:`angle_grid` and :attr:`angle_fixed` from the state's
        names and the observation's bounds ``low``/``high``: the first angle over [-pi, pi]
        beside its velocity ``X_dot`` (else the second angle, else the first other variable)
        over its bounds where they are finite (else over visited states: :meth:`choose_grid`);
        the other angles at 0, and ``fixed`` (coordinate -> value) besides."""
        names = self.state_names
        self.angles = angle_pairs(names)
        self.angle_grid, self.angle_fixed, self.angle_axes = {}, {}, ()
        if not self.angles:
            return
        first, *others = self.angles
        paired = {v for pair in self.angles.values() for v in pair}
        plain = [n for n in names if n not in paired]
        second = (f"{first}_dot" if f"{first}_dot" in names
                  else others[0] if others else plain[0] if plain else None)
        if second is None:
            return
        self.angle_axes = (first, second)
        grid: dict[str, tuple[float, float, int]] = {first: (-math.pi, math.pi, ANGLE_POINTS)}
        if second in self.angles:
            grid[second] = (-math.pi, math.pi, ANGLE_POINTS)
        else:
            k = names.index(second)
            lo, hi = float(low[k]), float(high[k])
            if math.isfinite(lo) and math.isfinite(hi) and lo < hi:
                grid[second] = (lo, hi, ANGLE_POINTS)
        self.angle_grid = grid
        self.angle_fixed = {a: 0.0 for a in self.angles if a not in grid}
        self.angle_fixed.update({k: float(v) for k, v in (fixed or {}).items() if k not in grid})

    def coordinates_meta(self) -> dict[str, Any] | None:
        """run.json ``task.coordinates`` (docs/run-format.md): the angle coordinates, their
        grid and fixed values; ``None`` without a whole angle grid."""
        if len(self.angle_grid) != 2:
            return None
        return {"angles": {a: {"cos": c, "sin": s, "units": "rad"}
                           for a, (c, s) in self.angles.items()},
                "grid": {k: [float(lo), float(hi), int(n)]
                         for k, (lo, hi, n) in self.angle_grid.items()},
                "fixed": {k: float(v) for k, v in self.angle_fixed.items()}}

    def use_grid(self, grid: dict[str, tuple[float, float, int]]) -> None:
        """Make ``grid`` (over state variables) the default grid, in place of the angle grid."""
        super().use_grid(grid)
        self.angle_grid = {}

    def set_grid_points(self, points: int) -> None:
        """The default grid, and the angle grid where there is one, at ``points`` per axis."""
        super().set_grid_points(points)
        self.angle_grid = {k: (lo, hi, int(points)) for k, (lo, hi, _) in self.angle_grid.items()}

    def probe_grid(self, points: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """The states of the angle grid where there is a whole one (every state on the unit
        circle of each angle: ``cos_X``, ``sin_X`` from ``X``), else of the default grid
        (:meth:`TaskSpec.probe_grid`)."""
        if len(self.angle_grid) != 2:
            return super().probe_grid(points)
        axes = self.angle_grid if points is None else {
            k: (lo, hi, int(points)) for k, (lo, hi, _) in self.angle_grid.items()}
        covered = {v for pair in self.angles.values() for v in pair}
        rest = {k: v for k, v in self.resolved_fixed().items() if k not in covered}
        return grid_states(axes, dict(self.angles), {**rest, **self.angle_fixed},
                           self.state_names)

    def to_meta(self) -> dict[str, Any]:
        """run.json's ``task`` (format 2), with ``coordinates`` where the observation holds
        angles as cosine and sine."""
        meta = super().to_meta()
        coordinates = self.coordinates_meta()
        if coordinates is not None:
            meta["coordinates"] = coordinates
        return meta

    @property
    def slug(self) -> str:
        """The first part of this task's run names (:func:`env_slug`)."""
        return env_slug(self.env_id)

    def make(self, max_episode_steps: int | None = None, render_mode: str | None = None):
        """A new environment (``max_episode_steps`` replaces the registered time limit); a
        one-line ``ValueError`` if gymnasium cannot make it. The id passes
        :func:`agents.tasks.env_ids.resolve_env_id` first: only registered environments are
        made, and a ``module:`` prefix imports nothing the user did not allow."""
        import gymnasium as gym

        from agents.tasks.env_ids import resolve_env_id

        registered = resolve_env_id(self.env_id)
        options: dict[str, Any] = dict(self.kwargs)
        if max_episode_steps is not None:
            options["max_episode_steps"] = int(max_episode_steps)
        if render_mode is not None:
            options["render_mode"] = render_mode
        try:
            return gym.make(registered, **options)
        except gym.error.Error as error:
            raise ValueError(f"gymnasium cannot make {self.env_id!r} ({error}); give a "
                             f"registered id such as {self.example_id} (an environment of "
                             "your own must be registered before it is made)") from None
        except (ImportError, ModuleNotFoundError) as error:
            raise ValueError(f"{self.env_id} needs a package that is not installed ({error}); "
                             "for Box2D environments: pip install 'gymnasium[box2d]'") from None
        except TypeError as error:
            raise ValueError(f"{self.env_id} refuses the settings {options} ({error})") from None

    def choose_grid(self, states: np.ndarray) -> None:
        """Where no grid is known: the first two variables over the range of ``states``
        (visited ones, ``[N, state_dim]``) widened by a tenth, 64 x 64; and the reference
        state, the one of ``states`` nearest their median in units of their spread."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, self.state_dim)
        if not len(states):
            raise ValueError("choose_grid needs at least one visited state")
        if not self.grid:
            grid = {}
            for k, name in enumerate(self.state_names[:2]):
                lo, hi = float(states[:, k].min()), float(states[:, k].max())
                pad = 0.1 * (hi - lo) if hi > lo else 1.0
                grid[name] = (lo - pad, hi + pad, 64)
            self.grid = grid
        if self.angles and len(self.angle_grid) == 1:  # the velocity's range: the visited one
            second = self.angle_axes[1]
            k = self.state_names.index(second)
            lo, hi = float(states[:, k].min()), float(states[:, k].max())
            pad = 0.1 * (hi - lo) if hi > lo else 1.0
            self.angle_grid = {**self.angle_grid, second: (lo - pad, hi + pad, ANGLE_POINTS)}
        spread = states.std(0)
        spread[spread == 0] = 1.0
        distance = np.abs((states - np.median(states, 0)) / spread).sum(1)
        self.reference_state = tuple(float(v) for v in states[int(np.argmin(distance))])

    @property
    def control_dt(self) -> float:
        """Seconds per step: ``1 / metadata['render_fps']`` of the environment, else
        ``1 / default_fps``."""
        return 1.0 / (getattr(self, "fps", None) or self.default_fps)
