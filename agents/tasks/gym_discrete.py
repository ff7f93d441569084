"""Any gymnasium environment with a 1-D Box observation and Discrete actions, as a task (id
``gym-discrete``).

Stable-Baselines3 DQN runs recorded by :mod:`agents.sb3` on such an environment (CartPole-v1,
MountainCar-v0, Acrobot-v1, ...) carry this task in ``run.json``, so ``volatility`` knows the
state variables, the action values and the default analysis grid. The task's ``settings`` name
the environment (``env_id`` and its ``kwargs`` for ``gymnasium.make``) and the length of an
evaluation (``evaluation_steps``: the environment's own time limit by default). A state is the
environment's observation; its variables are named where the environment documents them
(:data:`OBSERVATION_NAMES`: CartPole's ``x``, ``x_dot``, ``theta``, ``theta_dot``) and ``obs0,
obs1, ...`` otherwise. The action *values* are the action indices (0, 1, ...), except where an
environment's actions have a sign (:data:`ACTION_VALUES`: CartPole's push left / right are -1
and +1).

The default grid (:data:`TASK_GRIDS`) is CartPole's pole angle ``theta`` in [-0.21, 0.21] rad
(the +-12 degrees at which an episode ends) x ``theta_dot`` in [-2, 2] rad/s, with the cart at
rest in the middle (``x = x_dot = 0``); MountainCar's ``position`` x ``velocity`` over the
whole observation box. Other environments grid their first two variables over the range of
states visited before the first update (:meth:`GymDiscreteTask.choose_grid`), the others fixed
at a visited state (``fixed = "reference"``). An observation with angles as cosine and sine
(Acrobot-v1) also has an angle grid (:meth:`~agents.tasks.gym_env.GymEnvTask.set_angle_grid`:
``theta1`` x ``theta1_dot``, the second link in line at rest), the analysis's default.

Environments are made with :meth:`GymDiscreteTask.make`; an id gymnasium does not know, or an
environment whose spaces are not a 1-D Box and Discrete, is a one-line ``ValueError`` saying why.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agents.tasks.gym_env import GymEnvTask

__all__ = ["GymDiscreteTask", "OBSERVATION_NAMES", "OBSERVATION_UNITS", "ACTION_VALUES",
           "TASK_GRIDS", "TASK_FIXED", "ANGLE_FIXED", "DEFAULT_EVALUATION_STEPS"]

DEFAULT_EVALUATION_STEPS = 1000
"""Steps of one evaluation of an environment without a time limit of its own."""

OBSERVATION_NAMES: dict[str, tuple[str, ...]] = {
    "CartPole-v0": ("x", "x_dot", "theta", "theta_dot"),
    "CartPole-v1": ("x", "x_dot", "theta", "theta_dot"),
    "MountainCar-v0": ("position", "velocity"),
    "Acrobot-v1": ("cos_theta1", "sin_theta1", "cos_theta2", "sin_theta2", "theta1_dot",
                   "theta2_dot"),
    "LunarLander-v3": ("x", "y", "x_dot", "y_dot", "angle", "angular_velocity",
                       "leg1_contact", "leg2_contact"),
}
"""The names of the observation variables of environments whose documentation gives them."""
OBSERVATION_UNITS: dict[str, tuple[str, ...]] = {
    "CartPole-v0": ("m", "m/s", "rad", "rad/s"),
    "CartPole-v1": ("m", "m/s", "rad", "rad/s"),
    "Acrobot-v1": ("", "", "", "", "rad/s", "rad/s"),
}
"""Their units, where the documentation gives them (else ``""``)."""
ACTION_VALUES: dict[str, tuple[tuple[float, ...], str]] = {
    "CartPole-v0": ((-1.0, 1.0), "push"),
    "CartPole-v1": ((-1.0, 1.0), "push"),
    "MountainCar-v0": ((-1.0, 0.0, 1.0), "acceleration"),
    "Acrobot-v1": ((-1.0, 0.0, 1.0), "torque"),
}
"""The value and name of each action index, where the actions have a sign; else the values are
the indices 0, 1, ... and the name ``action``."""
TASK_GRIDS: dict[str, dict[str, tuple[float, float, int]]] = {
    "CartPole-v0": {"theta": (-0.21, 0.21, 64), "theta_dot": (-2.0, 2.0, 64)},
    "CartPole-v1": {"theta": (-0.21, 0.21, 64), "theta_dot": (-2.0, 2.0, 64)},
    "MountainCar-v0": {"position": (-1.2, 0.6, 64), "velocity": (-0.07, 0.07, 64)},
}
"""Default analysis grids where a sensible range is known."""
TASK_FIXED: dict[str, dict[str, float]] = {
    "CartPole-v0": {"x": 0.0, "x_dot": 0.0},
    "CartPole-v1": {"x": 0.0, "x_dot": 0.0},
    "MountainCar-v0": {},
}
"""The values of the variables off a known grid (the cart at rest in the middle)."""
ANGLE_FIXED: dict[str, dict[str, float]] = {"Acrobot-v1": {"theta2_dot": 0.0}}
"""The values of the coordinates off an angle grid, besides the other angles at 0 (Acrobot:
the second link in line with the first, at rest)."""


class GymDiscreteTask(GymEnvTask):
    """A gymnasium environment with a 1-D Box observation and Discrete actions.

    ``solved_threshold`` defaults to the environment's ``spec.reward_threshold`` (CartPole-v1:
    475), or infinity where it has none (then no evaluation counts as solved).
    """

    id = "gym-discrete"
    example_id = "CartPole-v1"
    default_fps = 30.0

    def __init__(self, env_id: str = "CartPole-v1", kwargs: dict[str, Any] | None = None, *,
                 evaluation_steps: int | None = None, solved_threshold: float | None = None):
        import gymnasium as gym

        self.env_id = str(env_id)
        self.kwargs = dict(kwargs or {})
        if evaluation_steps is not None and evaluation_steps < 1:
            raise ValueError(f"evaluation_steps must be >= 1, got {evaluation_steps}")

        def check(act) -> None:
            if not isinstance(act, gym.spaces.Discrete):
                raise ValueError(f"{self.env_id} has {type(act).__name__} actions; this task "
                                 "needs Discrete actions (continuous ones are the task 'gym')")
            if int(act.n) > 127:
                raise ValueError(f"{self.env_id} has {int(act.n)} actions; the run format "
                                 "keeps an action index in an int8, so at most 127")

        facts = self.inspect(check)
        obs, act, threshold = facts.observation_space, facts.action_space, facts.reward_threshold
        low, high = np.asarray(obs.low, np.float64), np.asarray(obs.high, np.float64)
        self.episode_limit, self.fps = facts.episode_limit, facts.fps
        self.evaluation_steps = int(evaluation_steps if evaluation_steps is not None
                                    else self.episode_limit or DEFAULT_EVALUATION_STEPS)
        self.observation_low, self.observation_high = low, high
        known_names = OBSERVATION_NAMES.get(self.env_id)
        self.name_state(known_names, OBSERVATION_UNITS.get(self.env_id), int(obs.shape[0]))
        names = self.state_names
        values, name = ACTION_VALUES.get(self.env_id, ((), "action"))
        if len(values) != int(act.n):
            values, name = tuple(float(i) for i in range(int(act.n))), "action"
        self.action_space = {"kind": "discrete", "values": [float(v) for v in values],
                             "name": name, "units": ""}
        self.solved_threshold = float(solved_threshold if solved_threshold is not None
                                      else (threshold if threshold is not None else math.inf))
        known = TASK_GRIDS.get(self.env_id) if names == OBSERVATION_NAMES.get(self.env_id) \
            else None
        self.grid = dict(known or {})
        self.fixed = dict(TASK_FIXED.get(self.env_id, {})) if known else "reference"
        self.set_angle_grid(low, high, ANGLE_FIXED.get(self.env_id))
        self.reference_state = None
        self.start_state = None  # where the environment's (seeded) reset puts it

    @classmethod
    def from_settings(cls, settings: dict[str, Any] | None) -> GymDiscreteTask:
        """The task of run.json ``task.settings`` (``None``: CartPole-v1)."""
        settings = dict(settings or {})
        unknown = set(settings) - {"env_id", "kwargs", "evaluation_steps"}
        if unknown:
            raise ValueError(f"unknown gym-discrete task settings: {sorted(unknown)}")
        return cls(settings.get("env_id", "CartPole-v1"), settings.get("kwargs"),
                   evaluation_steps=settings.get("evaluation_steps"))

    def settings(self) -> dict[str, Any]:
        """run.json ``task.settings``: the environment and the evaluation length."""
        return {"env_id": self.env_id, "kwargs": dict(self.kwargs),
                "evaluation_steps": self.evaluation_steps}

    def to_meta(self) -> dict[str, Any]:
        """run.json's ``task`` (format 2); an infinite ``solved_threshold`` is written as
        ``null`` (JSON has no infinity)."""
        meta = super().to_meta()
        if not math.isfinite(self.solved_threshold):
            meta["evaluation"]["solved_threshold"] = None
        return meta

    @property
    def action_count(self) -> int:
        """The number of actions."""
        return len(self.action_space["values"])

    def __repr__(self) -> str:
        return f"GymDiscreteTask({self.env_id!r})"
