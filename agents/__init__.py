"""Crowd-ensemble reinforcement-learning agents.

Importing :mod:`agents` registers the swing-up task with gymnasium as
``CartPoleSwingUp-v0``, so ``gymnasium.make("agents:CartPoleSwingUp-v0")`` works.
"""

from agents.tasks.swingup import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["__version__"]
