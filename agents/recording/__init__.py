"""Record the training of your own torch agent as a run, so ``volatility`` can analyse it.

::

    import agents

    rec = agents.record("runs/mine", env, q=[net0, net1, net2], seed=0)   # an ensemble
    for step in range(1, steps + 1):
        ...                                    # act, env.step, learn
        rec.transition(s, a, r, s2, terminated)
        optimizer.step()
        rec.update(step=step, episode=episode)
    rec.close()                                # or: with agents.record(...) as rec:

The recorder reads the modules themselves: the task from the env (its variables' names where
the task registry knows the env), the actions from its action space, and the decision model:

* plain MLPs (``Linear`` layers with one ReLU or Tanh between them, none after the last;
  nested ``Sequential`` s flattened) are stored as weights, every update: decision model ``mlp``
  (Q-networks) or ``actor-critics`` (an actor, optionally ending in Tanh, and critics of
  ``cat([state, action])``);
* any other module (LayerNorm, a dueling head, GELU, a convolutional net on images, a custom
  ``forward``), and plain MLPs above :data:`AUTO_MAX_PARAMETERS` parameters, are recorded as
  decision records: after every update each member's greedy action and Q (box actions: the
  actor's action and each critic's Q(s, pi(s))) at the states of a probe grid, evaluated by the
  module itself (eval mode, no gradients); and every ``checkpoint_every`` updates its full
  ``state_dict`` as plain named arrays (decision model ``recorded``; never a pickle).

``docs/own-agent.md`` is the user's page; ``docs/run-format.md`` (kind ``recorded``) the format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from agents.recording.recorder import (
    AUTO_MAX_PARAMETERS,
    CHECKPOINT_EVERY,
    FLUSH_EVERY,
    PROBE_POINTS,
    Recorder,
)

__all__ = ["record", "Recorder", "AUTO_MAX_PARAMETERS", "CHECKPOINT_EVERY", "FLUSH_EVERY",
           "PROBE_POINTS"]


def record(out: str | Path, env: Any, q: Any = None, *, actor: Any = None, critics: Any = None,
           name: str | None = None, algorithm: str = "own", seed: int = 0,
           config: dict[str, Any] | None = None, weights: str = "auto",
           checkpoint_every: int = CHECKPOINT_EVERY, probe_points: int = PROBE_POINTS,
           grid: dict[str, Any] | None = None, flush_every: int = FLUSH_EVERY,
           combine: str = "mean", tensorboard: Any = None, force: bool = False) -> Recorder:
    """Start recording a run of your own agent in ``out/<name>``; returns its :class:`Recorder`.

    Args:
        out: the folder of runs.
        env: the gymnasium environment trained on (or a task spec, :mod:`agents.tasks`).
        q: discrete actions: the Q-network (``states -> [P, actions]``), or a list of them (an
            ensemble; its members vote).
        actor, critics: box actions: the actor (``states -> [P, action_dim]``) and one critic
            or a list (``critic(s, a)`` where its forward takes two inputs, else
            ``critic(cat([s, a], -1))``; ``-> [P, 1]``).
        name: the run directory's name (default ``<env>-<algorithm>-e<members>-s<seed>``).
        algorithm: run.json ``algorithm``.
        seed: the run's seed.
        config: your hyper-parameters (JSON values), kept in run.json ``config``.
        weights: ``"auto"`` (plain MLPs up to :data:`AUTO_MAX_PARAMETERS` parameters as
            weights, anything else as records), ``"every"`` (weights; plain MLPs only) or
            ``"records"``.
        checkpoint_every: updates between full ``state_dict`` copies of a records run (and the
            last update before each flush).
        probe_points: points per axis of the probe grid (the records' states; the run's
            default analysis grid then).
        grid: ``{name: (low, high, points)}`` of two state variables: the default grid
            (default: the env's known grid, else two variables over their finite bounds or the
            states visited before the first update).
        flush_every: updates between crash-safe flushes.
        combine: how the critics' values combine into the crowd's (``mean`` or ``median``).
        tensorboard: a ``SummaryWriter``: after every update the churn of the decisions on the
            probe grid (``volatility/churn``, ``volatility/member_change_fraction``; box:
            ``volatility/moved_fraction``, ``volatility/action_change``).
        force: replace a run already there.

    A ``ValueError`` names a bad argument and the fix, in one line.
    """
    return Recorder(out, env, q, actor=actor, critics=critics, name=name, algorithm=algorithm,
                    seed=seed, config=config, weights=weights, checkpoint_every=checkpoint_every,
                    probe_points=probe_points, grid=grid, flush_every=flush_every,
                    combine=combine, tensorboard=tensorboard, force=force)
