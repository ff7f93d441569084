"""The evaluation protocol of the swing-up task.

A policy is evaluated on a fresh simulation started from :data:`START_STATE` (cart at the
centre, at rest, pole hanging down), acting greedily (no exploration: epsilon 0) for
:data:`EVALUATION_STEPS` = 2000 control steps of 1/15 s. Its return is the undiscounted sum of
the 2000 rewards (each -1, 0 or +1, computed on the state after the step), so it lies in
[-2000, 2000]. Evaluation never touches the training simulation, which runs on unreset.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from agents.tasks.swingup.batch import SwingUpBatch
from agents.tasks.swingup.physics import SwingUpPhysics

#: Control steps of one evaluation (also the gymnasium episode length).
EVALUATION_STEPS = 2000

#: An evaluation return at or above this counts as solved; how it was chosen from the reference
#: controller is in ``docs/reproduction.md``.
SOLVED_THRESHOLD = 1800.0

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class EvaluationResult:
    """What :func:`evaluate` measured for each of its ``n`` simulations."""

    returns: torch.Tensor
    """Sum of the rewards, ``[n]`` (at most ``steps``)."""
    first_up_step: torch.Tensor
    """``[n]`` int64: the first step k (1-based, after k actions) whose reward is +1, i.e.
    ``abs(theta) < 0.25 pi`` in ``states[k]``; -1 if the pole never got up."""
    states: torch.Tensor | None = None
    """``[steps + 1, n, 4]``: the start state and the state after every step, when recorded."""


def evaluate(
    policy: Policy,
    n: int,
    steps: int = EVALUATION_STEPS,
    physics: SwingUpPhysics | None = None,
    *,
    record_states: bool = False,
    dtype: torch.dtype = torch.float64,
) -> EvaluationResult:
    """Run ``n`` fresh simulations in lockstep under ``policy`` for ``steps`` steps.

    ``policy`` maps states ``[n, 4]`` (of ``dtype``) to actions ``[n]`` in {-1, 0, +1}; it is
    called under ``torch.no_grad()``. ``physics`` defaults to :class:`SwingUpPhysics`.
    """
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    simulation = SwingUpBatch(n, physics, dtype=dtype)
    state = simulation.reset()
    rewards = torch.empty(steps, n, dtype=dtype)
    states = torch.empty(steps + 1, n, 4, dtype=dtype) if record_states else None
    if states is not None:
        states[0] = state
    with torch.no_grad():
        for step in range(steps):
            state, rewards[step] = simulation.step(policy(state))
            if states is not None:
                states[step + 1] = state
    up = rewards > 0
    first_up = torch.where(up.any(dim=0), up.to(torch.int8).argmax(dim=0) + 1, -1)
    return EvaluationResult(rewards.sum(dim=0), first_up.to(torch.int64), states)
