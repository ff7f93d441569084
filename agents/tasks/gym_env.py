"""What the two gymnasium tasks share: making the environment, reading its spaces and limits,
naming its variables, the default grid from visited states, and run names.

:class:`GymEnvTask` is the base of :class:`agents.tasks.gym_box.GymBoxTask` (id ``gym``: Box
actions, the DDPG learner's) and :class:`agents.tasks.gym_discrete.GymDiscreteTask` (id
``gym-discrete``: Discrete actions, Stable-Baselines3 DQN's).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.tasks.spec import StateVariable, TaskSpec

__all__ = ["GymEnvTask", "EnvFacts", "env_slug", "variable_names"]


def env_slug(env_id: str) -> str:
    """A gymnasium id as the first part of a run's name: ``BipedalWalker-v3`` ->
    ``bipedalwalker-v3`` (letters, digits and ``-`` only)."""
    return re.sub(r"[^a-z0-9]+", "-", env_id.split(":")[-1].lower()).strip("-")


def variable_names(known: tuple[str, ...] | None, count: int, prefix: str) -> tuple[str, ...]:
    """``known`` where it names ``count`` variables, else ``prefix0, prefix1, ...``."""
    if known is not None and len(known) == count:
        return tuple(known)
    return tuple(f"{prefix}{i}" for i in range(count))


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
        spread = states.std(0)
        spread[spread == 0] = 1.0
        distance = np.abs((states - np.median(states, 0)) / spread).sum(1)
        self.reference_state = tuple(float(v) for v in states[int(np.argmin(distance))])

    @property
    def control_dt(self) -> float:
        """Seconds per step: ``1 / metadata['render_fps']`` of the environment, else
        ``1 / default_fps``."""
        return 1.0 / (getattr(self, "fps", None) or self.default_fps)
