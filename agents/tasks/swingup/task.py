"""The cart-pole swing-up as a :class:`agents.tasks.TaskSpec` (registry id ``swingup``)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from agents.tasks.spec import StateVariable, TaskSpec
from agents.tasks.swingup.batch import START_STATE, SwingUpBatch, reward
from agents.tasks.swingup.evaluation import (
    EVALUATION_STEPS,
    SOLVED_THRESHOLD,
    EvaluationResult,
    evaluate,
)
from agents.tasks.swingup.gym_env import render_state
from agents.tasks.swingup.physics import SwingUpPhysics

__all__ = ["SwingUpTask", "SWINGUP_STATE", "SWINGUP_ACTION_SPACE"]

SWINGUP_STATE = (
    StateVariable("x", "m"),
    StateVariable("x_dot", "m/s"),
    StateVariable("theta", "rad", (-math.pi, math.pi)),
    StateVariable("theta_dot", "rad/s"),
)
"""The state vector: cart position and velocity, pole angle (0 upright, wrapped into
[-pi, pi)) and angular velocity."""

SWINGUP_ACTION_SPACE = {"kind": "discrete", "values": [-1.0, 0.0, 1.0], "name": "force",
                        "units": "N/unit"}
"""Push left, no push, push right (in units of ``SwingUpPhysics.force``)."""


class SwingUpTask(TaskSpec):
    """The swing-up task under ``physics`` (its settings, including the physics ``version``).

    ``evaluation_steps`` and ``solved_threshold`` set the evaluation protocol (default 2000
    steps, solved at 1800).
    """

    id = "swingup"
    env_id = "agents:CartPoleSwingUp-v0"
    state = SWINGUP_STATE
    action_space = SWINGUP_ACTION_SPACE
    grid = {"theta": (-math.pi, math.pi, 64), "theta_dot": (-10.0, 10.0, 64)}
    fixed = {"x": 0.0, "x_dot": 0.0}
    reference_state = None
    start_state = START_STATE
    settings_offline = True  # the physics constants (and the pixel task's screen)

    def __init__(self, physics: SwingUpPhysics | None = None, *,
                 evaluation_steps: int = EVALUATION_STEPS,
                 solved_threshold: float = SOLVED_THRESHOLD) -> None:
        if evaluation_steps < 1:
            raise ValueError(f"evaluation_steps must be >= 1, got {evaluation_steps}")
        self.physics = physics if physics is not None else SwingUpPhysics()
        self.evaluation_steps = int(evaluation_steps)
        self.solved_threshold = float(solved_threshold)

    @classmethod
    def from_settings(cls, settings: dict[str, Any] | None = None, **options) -> SwingUpTask:
        """The task of run.json ``task.settings`` (``None``: the default physics; a dict
        without ``version`` is physics version 1, as saved before versioning)."""
        physics = SwingUpPhysics() if settings is None else SwingUpPhysics.from_dict(settings)
        return cls(physics, **options)

    def settings(self) -> dict[str, Any]:
        """The physics constants, including ``version``."""
        return dataclasses.asdict(self.physics)

    def batch(self, n: int, dtype: torch.dtype = torch.float64) -> SwingUpBatch:
        """``n`` independent carts in lockstep, at :data:`START_STATE`."""
        return SwingUpBatch(n, self.physics, dtype=dtype)

    def evaluate(self, policy: Callable[[torch.Tensor], torch.Tensor], n: int,
                 steps: int | None = None, *, record_states: bool = False,
                 dtype: torch.dtype = torch.float64) -> EvaluationResult:
        """:func:`agents.tasks.swingup.evaluate` under this physics (``steps`` default
        :attr:`evaluation_steps`)."""
        return evaluate(policy, n, self.evaluation_steps if steps is None else steps,
                        self.physics, record_states=record_states, dtype=dtype)

    @property
    def control_dt(self) -> float:
        """Seconds per control step (the physics' sub-steps together)."""
        return self.physics.control_dt

    def rewards(self, states: np.ndarray) -> np.ndarray:
        """:func:`agents.tasks.swingup.reward` of each state's pole angle."""
        values = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        return np.asarray(reward(values[:, 2]), dtype=np.float64)

    def render(self, states: np.ndarray, width: int = 480, height: int = 240) -> np.ndarray:
        """Frames ``[N, height, width, 3]`` uint8 of states ``[N, 4]`` (or one state ``[4]``:
        ``[1, ...]``), each drawn by :func:`agents.tasks.swingup.render_state`."""
        values = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        frames = np.empty((len(values), height, width, 3), dtype=np.uint8)
        for k, state in enumerate(values):
            frames[k] = render_state(state, self.physics, width=width, height=height)
        return frames

    def __repr__(self) -> str:
        return f"SwingUpTask({self.physics!r})"
