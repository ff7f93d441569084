"""Any gymnasium environment with Box observations and Box actions, as a task (id ``gym``).

The DDPG learner (:mod:`agents.algorithms.ddpg`) trains on these; BipedalWalker-v3 is the
paper's. The task's ``settings`` name the environment (``env_id`` and its ``kwargs``), the length
of an evaluation (2000 steps by default, what the paper's Figure 5 uses; BipedalWalker's own
limit is 1600) and the cap on exploration episodes (1600, the authors'). A state is the
environment's observation; its variables are named where the environment is known
(:data:`OBSERVATION_NAMES`) and ``obs0, obs1, ...`` otherwise.

Environments are created with :meth:`GymBoxTask.make`; an id gymnasium does not know, or an
environment whose spaces are not 1-D Boxes, is a one-line ``ValueError`` saying why.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.tasks.gym_env import GymEnvTask, env_slug, variable_names

__all__ = ["GymBoxTask", "OBSERVATION_NAMES", "ACTION_NAMES", "TASK_GRIDS", "env_slug",
           "EVALUATION_STEPS", "EXPLORATION_CAP"]

EVALUATION_STEPS = 2000
"""Steps of one evaluation of the walker (the paper's Figure 5 counts 2000 evaluation steps;
other environments default to their own time limit)."""
EXPLORATION_CAP = 1600
"""Steps after which an exploration episode is cut (the authors'; BipedalWalker's own limit)."""

_LEGS = [f"{part}{leg}_{what}" for leg in (1, 2)
         for part, what in (("hip", "angle"), ("hip", "speed"), ("knee", "angle"),
                            ("knee", "speed"), ("leg", "contact"))]
_BIPED = ("hull_angle", "hull_angular_velocity", "hull_velocity_x", "hull_velocity_y",
          *_LEGS, *(f"lidar{i}" for i in range(10)))
OBSERVATION_NAMES: dict[str, tuple[str, ...]] = {
    "BipedalWalker-v3": _BIPED,
    "BipedalWalkerHardcore-v3": _BIPED,
    "Pendulum-v1": ("cos_theta", "sin_theta", "theta_dot"),
    "MountainCarContinuous-v0": ("position", "velocity"),
}
"""The names of the observation variables of environments whose documentation gives them."""
ACTION_NAMES: dict[str, tuple[str, ...]] = {
    "BipedalWalker-v3": ("hip1", "knee1", "hip2", "knee2"),
    "BipedalWalkerHardcore-v3": ("hip1", "knee1", "hip2", "knee2"),
    "Pendulum-v1": ("torque",),
    "MountainCarContinuous-v0": ("force",),
}
TASK_GRIDS: dict[str, dict[str, tuple[float, float, int]]] = {
    "BipedalWalker-v3": {"hull_angle": (-0.5, 0.5, 64), "hull_angular_velocity": (-0.2, 0.2, 64)},
    "BipedalWalkerHardcore-v3": {"hull_angle": (-0.5, 0.5, 64),
                                 "hull_angular_velocity": (-0.2, 0.2, 64)},
}
"""Default analysis grids where a sensible range is known: the walker's hull tilt and its rate
(observation units: radians, and 2 x angular velocity / FPS), which cover the upright gaits. Other
environments grid their first two variables over the probe states' range; one whose observation
holds an angle as cosine and sine (Pendulum-v1) also has an angle grid, the analysis's default
(:meth:`~agents.tasks.gym_env.GymEnvTask.set_angle_grid`: ``theta`` x ``theta_dot``)."""


class GymBoxTask(GymEnvTask):
    """A gymnasium environment with 1-D Box observations and Box actions."""

    id = "gym"
    example_id = "BipedalWalker-v3"
    default_fps = 50.0

    def __init__(self, env_id: str = "BipedalWalker-v3", kwargs: dict[str, Any] | None = None,
                 *, evaluation_steps: int | None = None,
                 exploration_cap: int = EXPLORATION_CAP, solved_threshold: float | None = None):
        import gymnasium as gym

        self.env_id = str(env_id)
        self.kwargs = dict(kwargs or {})
        if (evaluation_steps is not None and evaluation_steps < 1) or exploration_cap < 1:
            raise ValueError("evaluation_steps and exploration_cap must be >= 1")
        self.exploration_cap = int(exploration_cap)
        self.episode_limit: int | None = None

        def check(act) -> None:
            if not isinstance(act, gym.spaces.Box):
                raise ValueError(
                    f"{self.env_id} has {type(act).__name__} actions; DDPG needs continuous "
                    "(Box) actions: train a discrete-action task with the crowd Q-learners")
            if len(act.shape) != 1 or not (np.all(np.isfinite(act.low))
                                           and np.all(np.isfinite(act.high))):
                raise ValueError(f"{self.env_id}'s actions {act} need finite bounds and one "
                                 "dimension, as DDPG's tanh actor spans them")

        facts = self.inspect(check)
        obs, act, threshold = facts.observation_space, facts.action_space, facts.reward_threshold
        self.episode_limit, self.fps = facts.episode_limit, facts.fps
        if evaluation_steps is None:  # the paper's 2000 for the walker, else the env's own limit
            evaluation_steps = (EVALUATION_STEPS if self.env_id.startswith("BipedalWalker")
                                else self.episode_limit or EVALUATION_STEPS)
        self.evaluation_steps = int(evaluation_steps)
        self.name_state(OBSERVATION_NAMES.get(self.env_id), None, int(obs.shape[0]))
        actions = variable_names(ACTION_NAMES.get(self.env_id), int(act.shape[0]), "a")
        self.action_space = {"kind": "box", "low": [float(v) for v in act.low],
                             "high": [float(v) for v in act.high], "names": list(actions)}
        self.solved_threshold = float(solved_threshold if solved_threshold is not None
                                      else (threshold if threshold is not None else 0.0))
        self.grid = dict(TASK_GRIDS.get(self.env_id, {}))
        self.fixed = "reference"
        self.set_angle_grid(obs.low, obs.high)
        self.reference_state = None
        self.start_state = None  # where the environment's (seeded) reset puts it

    @classmethod
    def from_settings(cls, settings: dict[str, Any] | None) -> GymBoxTask:
        """The task of run.json ``task.settings`` (``None``: BipedalWalker-v3)."""
        settings = dict(settings or {})
        unknown = set(settings) - {"env_id", "kwargs", "evaluation_steps", "exploration_cap"}
        if unknown:
            raise ValueError(f"unknown gym task settings: {sorted(unknown)}")
        return cls(settings.get("env_id", "BipedalWalker-v3"), settings.get("kwargs"),
                   evaluation_steps=settings.get("evaluation_steps"),
                   exploration_cap=int(settings.get("exploration_cap", EXPLORATION_CAP)))

    def settings(self) -> dict[str, Any]:
        """run.json ``task.settings``: the environment and the episode lengths."""
        return {"env_id": self.env_id, "kwargs": dict(self.kwargs),
                "evaluation_steps": self.evaluation_steps,
                "exploration_cap": self.exploration_cap}

    @property
    def exploration_steps(self) -> int:
        """The longest exploration episode: the cap, or the environment's own time limit where
        that is shorter (Pendulum's 200 steps)."""
        if self.episode_limit is None:
            return self.exploration_cap
        return min(self.exploration_cap, self.episode_limit)

    @property
    def action_dim(self) -> int:
        return len(self.action_space["low"])
