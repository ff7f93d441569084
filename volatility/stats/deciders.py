"""Deciders: how a run of each decision space acts on states, for rollouts and movies.

A :class:`~volatility.data.spaces.Discrete` run acts by the vote of its members' greedy actions
(training's rule; a member with a non-finite Q casts no vote), a
:class:`~volatility.data.spaces.Box` run by its actor (the decision model's forward pass, one
state at a time as the learner acts). :func:`decider` picks one by the run's decision space
(:data:`DECIDERS`); each also gives its decision map over many states at once
(:meth:`map`, as the movies draw it) and the gymnasium task of its actions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from volatility.data.records import RunError
from volatility.data.runs import Run
from volatility.data.spaces import Box, Discrete
from volatility.stats.slices import NO_DECISION, crowd_decisions

__all__ = ["DECIDERS", "decider"]

class _Vote:
    """A :class:`Discrete` run's decision: the vote of the members' greedy actions of ``net``
    (``net(states) -> Q [member, ..., action]``) at states ``[n, S]`` (torch or NumPy)."""

    strict = False
    """An episode without a record whose weights are kept acts by the nearest kept
    checkpoint, on a seed derived from the run's (SB3 recordings keep few)."""
    gym_task = "gym-discrete"
    """The registry's task of a gymnasium environment with these actions."""

    @staticmethod
    def acts_in(task: Any, run: Run) -> bool:
        """Whether ``task``'s environment has the run's actions."""
        return task.action_count == len(run.actions)

    def __init__(self, run: Run, net: Any):
        self.net, self.values = net, np.asarray(run.actions, dtype=np.float64)
        self.frames = getattr(net, "takes_frames", False)  # a cnn takes a pixel task's frames

    def __call__(self, observed: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(action index [n], Q [member, n, action])``."""
        if isinstance(observed, torch.Tensor) and not self.frames:
            observed = observed.to(torch.float32)
        q = self.net(observed)
        decisions = crowd_decisions(torch.as_tensor(q).movedim(0, -2))  # NaN members: no vote
        if (decisions == NO_DECISION).any():
            raise RunError("no member of the checkpoint has a finite Q at a state of the "
                           "episode (every member non-finite), so it decides nothing there: "
                           "roll out another update (--update)")
        return decisions, np.asarray(q)

    map_dtype = np.int64

    def map(self, states: np.ndarray) -> np.ndarray:
        """The decision index at states ``[..., S]`` (:data:`NO_DECISION` where no member is
        finite): what a movie's decision map shows."""
        return crowd_decisions(torch.as_tensor(self.net(states)).movedim(0, -2))

    replayed = "action_index"
    """The variable of an episode whose entries are given to the environment again."""

    @staticmethod
    def env_action(index: Any) -> Any:
        """What the environment is given: the action index."""
        return int(np.asarray(index).reshape(-1)[0])

    def variables(self, taken: list, values: list, states: np.ndarray) -> dict:
        """The decision's variables of the Dataset along the ``len(states)`` times: the
        action, its index (-1 where none was taken) and Q (NaN where it was not evaluated)."""
        n = len(states)
        index = np.asarray([int(i[0]) for i in taken] + [-1] * (n - len(taken)), np.int64)
        action = np.where(index >= 0, self.values[np.maximum(index, 0)], np.nan)
        q = np.asarray(np.stack([v[:, 0] for v in values]), dtype=np.float32)
        q = np.concatenate([q, np.full((n - len(q), *q.shape[1:]), np.nan, np.float32)])
        return {"action": ("time", action), "action_index": ("time", index),
                "q": (("time", "member", "action_value"), q)}

    def coords(self) -> dict:
        return {"action_value": list(self.values)}


class _Actor:
    """A :class:`Box` run's decision: its actor, the decision model's forward pass on the
    checkpoint's stored weights, one state at a time (a 2-D ``addmm`` per layer, as the learner
    acts); the critics' ``Q_i(s, pi(s))`` along the whole episode afterwards."""

    strict = True
    """Only an evaluation whose checkpoint row is kept is re-simulated (a RunError else), for
    its record's length."""
    gym_task = "gym"

    @staticmethod
    def acts_in(task: Any, run: Run) -> bool:
        return task.action_dim == len(run.action_space.get("low") or ())

    def __init__(self, run: Run, net: Any):
        model = net.model
        n = len(model.actor_parameters)
        self.net, self.model = net, model
        self.layers = [(net.params[2 * k], net.params[2 * k + 1]) for k in range(n // 2)]

    map_dtype = np.float64

    def map(self, states: np.ndarray) -> np.ndarray:
        """The actor's first action component at states ``[..., S]``: a movie's map."""
        return np.asarray(self.net.act(states))[..., 0]

    def __call__(self, observed: Any) -> tuple[np.ndarray, None]:
        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(observed), dtype=torch.float32).reshape(1, -1)
            return self.model.actor_forward(self.layers, x)[0].numpy(), None

    replayed = "action"
    """The variable of an episode whose entries are given to the environment again."""

    @staticmethod
    def env_action(action: Any) -> Any:
        """What the environment is given: the action vector."""
        return action

    def variables(self, taken: list, values: list, states: np.ndarray) -> dict:
        """The action and the critics' values at the ``len(taken)`` states acted on, and at the
        last state (evaluated by itself, so the acting states' values are as before)."""
        dim = self.model.action_dim
        actions = np.concatenate([np.stack(taken) if taken else np.zeros((0, dim), np.float32),
                                  np.full((1, dim), np.nan, np.float32)])
        with torch.inference_mode():
            q = np.concatenate([np.asarray(self.net(states[: len(taken)]), dtype=np.float64),
                                np.asarray(self.net(states[len(taken):]), dtype=np.float64)],
                               axis=1)  # [member, time]
        combined = q.mean(0) if self.model.combine == "mean" else np.median(q, 0)
        return {"action": (("time", "action_dim"), actions),
                "critic_q": (("member", "time"), q),
                "critic_spread": ("time", q.std(0)), "value": ("time", combined)}

    def coords(self) -> dict:
        return {"action_dim": list(self.model.action_names)}


DECIDERS: dict[type, Callable[[Run, Any], Any]] = {Discrete: _Vote, Box: _Actor}
"""How a run of each decision space decides, by the space's class."""


def decider(run: Run, net: Any) -> Any:
    """The run's decision rule over checkpoint networks ``net`` (:data:`DECIDERS`)."""
    return DECIDERS[type(run.decision_space)](run, net)
