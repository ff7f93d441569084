"""The cart-pole swing-up task: physics, a batched simulator, a gymnasium env, evaluation, and
the task description (:class:`SwingUpTask`, registry id ``swingup``)."""

from __future__ import annotations

import gymnasium

from agents.tasks.swingup.batch import START_STATE, SwingUpBatch, reward
from agents.tasks.swingup.evaluation import (
    EVALUATION_STEPS,
    SOLVED_THRESHOLD,
    EvaluationResult,
    evaluate,
)
from agents.tasks.swingup.gym_env import CartPoleSwingUp, render_state
from agents.tasks.swingup.physics import SwingUpPhysics
from agents.tasks.swingup.task import SwingUpTask

ENV_ID = "CartPoleSwingUp-v0"


def register_envs() -> None:
    """Register ``CartPoleSwingUp-v0`` with gymnasium (calling it again does nothing).

    Episodes are truncated after :data:`EVALUATION_STEPS` (2000) steps, the length of the
    evaluation protocol; the task itself never terminates.
    """
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=ENV_ID,
        entry_point="agents.tasks.swingup.gym_env:CartPoleSwingUp",
        max_episode_steps=EVALUATION_STEPS,
    )


__all__ = [
    "ENV_ID",
    "EVALUATION_STEPS",
    "SOLVED_THRESHOLD",
    "START_STATE",
    "CartPoleSwingUp",
    "EvaluationResult",
    "SwingUpBatch",
    "SwingUpPhysics",
    "SwingUpTask",
    "evaluate",
    "register_envs",
    "render_state",
    "reward",
]
