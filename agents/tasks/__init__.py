"""Tasks: one package each (``swingup``: the cart-pole swing-up; ``gym``: any gymnasium
environment with Box observations and actions), found by id with :func:`get`."""

from __future__ import annotations

import importlib
from typing import Any

from agents.tasks.spec import StateVariable, TaskSpec

__all__ = ["StateVariable", "TaskSpec", "get", "known_tasks", "task_class"]

_REGISTRY: dict[str, str] = {
    "swingup": "agents.tasks.swingup.task:SwingUpTask",
    "swingup-pixels": "agents.tasks.swingup.pixel_task:SwingUpPixelsTask",
    "gym": "agents.tasks.gym_box:GymBoxTask",
    "gym-discrete": "agents.tasks.gym_discrete:GymDiscreteTask",
}
"""Task id -> ``module:class``; the class has ``from_settings(settings | None)``. Imported only
when asked for, so listing tasks imports no simulator."""


def known_tasks() -> tuple[str, ...]:
    """The ids :func:`get` knows."""
    return tuple(_REGISTRY)


def task_class(task_id: str) -> type[TaskSpec]:
    """The class of task ``task_id`` (its module imported; no environment made): what the task
    is without its settings (``TaskSpec`` class attributes). An unknown id is a one-line
    ``ValueError`` naming the known ones."""
    if task_id not in _REGISTRY:
        raise ValueError(f"unknown task {task_id!r}; known tasks: {', '.join(_REGISTRY)}")
    module, name = _REGISTRY[task_id].split(":")
    return getattr(importlib.import_module(module), name)


def get(task_id: str, settings: dict[str, Any] | None = None) -> TaskSpec:
    """The task ``task_id`` with its ``settings`` (run.json ``task.settings``; ``None``: the
    task's defaults). An unknown id is a one-line ``ValueError`` naming the known ones."""
    return task_class(task_id).from_settings(settings)
