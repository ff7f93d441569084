"""The crowd's decision: every member's greedy action, then the majority (:func:`vote`).

Both crowd Q-learners (:mod:`agents.algorithms.crowdq`, :mod:`agents.algorithms.crowddqn`) act
by it and record it, and ``volatility`` recomputes it from stored Q-values.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["vote"]


def vote(q: Tensor) -> Tensor:
    """The ensemble decision from Q-values ``[..., member, action]`` -> action index ``[...]``.

    Each member votes for its greedy action (ties within a member go to the lowest index); the
    action with the most votes wins. A tie between actions goes to the tied action with the
    highest mean Q over members, then to the lowest action index.
    """
    n_actions = q.shape[-1]
    greedy = q.argmax(-1)  # argmax returns the first (lowest) index among equal maxima
    # Votes per action: a loop over the (three) actions, cheaper than a one-hot tensor.
    counts = torch.stack([(greedy == a).sum(-1) for a in range(n_actions)], dim=-1)
    top = counts == counts.amax(-1, keepdim=True)
    return q.mean(-2).masked_fill_(~top, -math.inf).argmax(-1)
