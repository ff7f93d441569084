"""The cart-pole swing-up task: physics, a batched simulator, gymnasium envs, evaluation, and
the task descriptions (:class:`SwingUpTask`, registry id ``swingup``; seen through grey frames,
:class:`SwingUpPixelsTask`, registry id ``swingup-pixels``, drawn by :func:`render_grey`)."""

from __future__ import annotations

import gymnasium

from agents.tasks.swingup.batch import START_STATE, SwingUpBatch, reward
from agents.tasks.swingup.evaluation import (
    EVALUATION_STEPS,
    SOLVED_THRESHOLD,
    EvaluationResult,
    evaluate,
)
from agents.tasks.swingup.gym_env import CartPoleSwingUp, CartPoleSwingUpPixels, render_state
from agents.tasks.swingup.physics import SwingUpPhysics
from agents.tasks.swingup.pixel_task import PROBE_POINTS, SwingUpPixelsTask
from agents.tasks.swingup.pixels import (
    PIXEL_FORCE,
    Screen,
    frame_pairs,
    previous_states,
    render_grey,
)
from agents.tasks.swingup.task import SwingUpTask

ENV_ID = "CartPoleSwingUp-v0"
PIXELS_ENV_ID = "CartPoleSwingUpPixels-v0"


def register_envs() -> None:
    """Register ``CartPoleSwingUp-v0`` and ``CartPoleSwingUpPixels-v0`` (grey-frame
    observations) with gymnasium (calling it again does nothing).

    Episodes are truncated after :data:`EVALUATION_STEPS` (2000) steps, the length of the
    evaluation protocol; the task itself never terminates.
    """
    for env_id, entry_point in (
        (ENV_ID, "agents.tasks.swingup.gym_env:CartPoleSwingUp"),
        (PIXELS_ENV_ID, "agents.tasks.swingup.gym_env:CartPoleSwingUpPixels"),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=entry_point, max_episode_steps=EVALUATION_STEPS
            )


__all__ = [
    "ENV_ID",
    "EVALUATION_STEPS",
    "PIXELS_ENV_ID",
    "PIXEL_FORCE",
    "PROBE_POINTS",
    "SOLVED_THRESHOLD",
    "START_STATE",
    "CartPoleSwingUp",
    "CartPoleSwingUpPixels",
    "EvaluationResult",
    "Screen",
    "SwingUpBatch",
    "SwingUpPhysics",
    "SwingUpPixelsTask",
    "SwingUpTask",
    "evaluate",
    "frame_pairs",
    "previous_states",
    "register_envs",
    "render_grey",
    "render_state",
    "reward",
]
