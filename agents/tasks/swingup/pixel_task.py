"""The swing-up seen as two grey frames (registry id ``swingup-pixels``).

The simulator, actions, rewards and evaluation protocol are the swing-up's
(:class:`agents.tasks.swingup.SwingUpTask`); the observation is a pair of frames
``[2, H, W]`` uint8 drawn by :func:`agents.tasks.swingup.pixels.frame_pairs`: channel 0 the
previous state, channel 1 the current one. The default physics pushes with 0.2 N per unit
action (the authors' pixel variant) instead of 0.15; every physics setting stays an option.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from agents.tasks.swingup.evaluation import EVALUATION_STEPS, SOLVED_THRESHOLD, EvaluationResult
from agents.tasks.swingup.evaluation import evaluate as evaluate_states
from agents.tasks.swingup.physics import PHYSICS_VERSION, SwingUpPhysics
from agents.tasks.swingup.pixels import (
    PIXEL_FORCE,
    Screen,
    frame_pairs,
    previous_states,
    render_grey,
)
from agents.tasks.swingup.task import SwingUpTask

__all__ = ["PROBE_POINTS", "SwingUpPixelsTask"]

#: Points per axis of the default probe/analysis grid (theta x theta_dot). The crowd DQN records
#: every member's greedy action there after every update; 16 x 16 keeps that recording under a
#: third of a single DQN's training time (benchmarks/bench_pixels.py, docs/reproduction.md).
PROBE_POINTS = 16

FramePolicy = Callable[[torch.Tensor], torch.Tensor]


class SwingUpPixelsTask(SwingUpTask):
    """The swing-up observed through :class:`Screen` frames (default 64 x 24).

    ``physics`` defaults to :class:`SwingUpPhysics` with ``force = 0.2``; ``screen`` to
    :meth:`Screen.fit` of the physics at 64 x 24 (a screen that cannot show the whole scene is
    a ``ValueError``). ``evaluation_steps`` and ``solved_threshold`` as for
    :class:`SwingUpTask`.
    """

    id = "swingup-pixels"
    env_id = "agents:CartPoleSwingUpPixels-v0"
    grid = {"theta": (-math.pi, math.pi, PROBE_POINTS),
            "theta_dot": (-10.0, 10.0, PROBE_POINTS)}
    fixed = {"x": 0.0, "x_dot": 0.0}

    def __init__(self, physics: SwingUpPhysics | None = None, screen: Screen | None = None, *,
                 evaluation_steps: int = EVALUATION_STEPS,
                 solved_threshold: float = SOLVED_THRESHOLD) -> None:
        physics = physics if physics is not None else SwingUpPhysics(force=PIXEL_FORCE)
        super().__init__(physics, evaluation_steps=evaluation_steps,
                         solved_threshold=solved_threshold)
        self.screen = screen if screen is not None else Screen.fit(physics)
        if not isinstance(self.screen, Screen):
            raise ValueError(f"screen must be a Screen, got {type(self.screen).__name__}")
        if not self.screen.shows(physics):
            raise ValueError(f"the screen {self.screen} does not show the whole scene of this "
                             f"physics; use Screen.fit(physics, width, height)")

    @classmethod
    def from_settings(cls, settings: dict[str, Any] | None = None,
                      **options) -> SwingUpPixelsTask:
        """The task of run.json ``task.settings`` (:meth:`settings`; ``None``: the defaults).

        Missing physics fields take the pixel defaults (``force`` 0.2, the current physics
        ``version``: no pixel run predates versioning); a missing ``screen`` is the fitted
        64 x 24 one.
        """
        if settings is None:
            return cls(**options)
        values = dict(settings)
        screen = values.pop("screen", None)
        values.setdefault("force", PIXEL_FORCE)
        values.setdefault("version", PHYSICS_VERSION)
        physics = SwingUpPhysics.from_dict(values)
        return cls(physics, None if screen is None else Screen.from_dict(screen), **options)

    def settings(self) -> dict[str, Any]:
        """The physics constants (with ``version``) and ``"screen"``: :meth:`Screen.to_dict`."""
        return dataclasses.asdict(self.physics) | {"screen": self.screen.to_dict()}

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """``(2, H, W)``: previous and current frame."""
        return (2,) + self.screen.shape

    def observe(self, previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        """Frame pairs ``[N, 2, H, W]`` uint8 of states ``previous`` and ``current`` ``[N, 4]``,
        on their device (:func:`agents.tasks.swingup.pixels.frame_pairs`)."""
        return frame_pairs(previous, current, self.physics, self.screen)

    def previous_states(self, states: torch.Tensor) -> torch.Tensor:
        """The states one control step earlier at their own velocities (how a grid or probe
        state gets its previous frame; :func:`agents.tasks.swingup.pixels.previous_states`)."""
        return previous_states(states, self.control_dt)

    def evaluate(self, policy: FramePolicy, n: int, steps: int | None = None, *,
                 record_states: bool = False, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> EvaluationResult:
        """The swing-up's evaluation (:func:`agents.tasks.swingup.evaluate`) seen in frames.

        ``n`` fresh simulations from the start state, in lockstep, for ``steps`` (default
        :attr:`evaluation_steps`). ``policy`` maps frame pairs ``[n, 2, H, W]`` uint8 (drawn
        on ``device``, default the CPU) to actions ``[n]`` in {-1, 0, +1}; its first
        observation is (frame(start), frame(start)), then (frame(previous state),
        frame(state)). Each state is drawn once. ``record_states`` and ``dtype`` as there.
        """
        device = torch.device("cpu") if device is None else torch.device(device)
        memory: list[torch.Tensor] = []

        def state_policy(states: torch.Tensor) -> torch.Tensor:
            frame = render_grey(states.to(device), self.physics, self.screen)
            previous = memory.pop() if memory else frame
            memory.append(frame)
            return policy(torch.stack((previous, frame), dim=1))

        return evaluate_states(state_policy, n,
                               self.evaluation_steps if steps is None else steps,
                               self.physics, record_states=record_states, dtype=dtype)

    def render_observation(self, states: np.ndarray | torch.Tensor,
                           previous: np.ndarray | torch.Tensor | None = None) -> np.ndarray:
        """Frame pairs ``[N, 2, H, W]`` uint8 (numpy) of ``states [N, 4]`` (or one ``[4]``);
        ``previous`` defaults to :meth:`previous_states` of them."""
        current = _cpu_states(states)
        before = self.previous_states(current) if previous is None else _cpu_states(previous)
        return self.observe(before, current).numpy()

    def __repr__(self) -> str:
        return f"SwingUpPixelsTask({self.physics!r}, {self.screen!r})"


def _cpu_states(states: np.ndarray | torch.Tensor) -> torch.Tensor:
    """States as a float64 ``[N, 4]`` CPU tensor (one state ``[4]`` becomes ``[1, 4]``)."""
    values = torch.as_tensor(np.asarray(
        states.numpy(force=True) if isinstance(states, torch.Tensor) else states,
        dtype=np.float64))
    return values.reshape(1, 4) if values.shape == (4,) else values

