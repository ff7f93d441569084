"""Crowd-ensemble reinforcement-learning agents.

Importing :mod:`agents` registers the swing-up task with gymnasium as
``CartPoleSwingUp-v0``, so ``gymnasium.make("agents:CartPoleSwingUp-v0")`` works.
:func:`agents.record` records the training of your own torch agent as a run
(:mod:`agents.recording`, imported when first asked for).
"""

from typing import Any

from agents.tasks.swingup import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["__version__", "record", "Recorder"]  # noqa: F822 (record, Recorder: __getattr__)


def __getattr__(name: str) -> Any:
    if name in ("record", "Recorder"):
        import importlib

        value = getattr(importlib.import_module("agents.recording"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
