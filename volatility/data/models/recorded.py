"""The ``recorded`` decision model: decisions recorded by the agent's own module, on a grid.

An agent whose networks no reader can evaluate (a LayerNorm, a dueling head, an activation the
reader does not know, a convolutional net on images, any custom ``forward``) is recorded by
:func:`agents.record` as what its own module decided: after every update each member's greedy
action and Q (box actions: the actor's action and each critic's Q(s, pi(s))) at the probe
states, which are the states of a grid (``decision_records.grid``), kept in ``decisions.zarr``;
and every ``checkpoint_every`` updates, in ``checkpoints.zarr``, the same values as float32
(the model's :attr:`~RecordedQ.parameters`) beside the module's full ``state_dict`` (plain named
arrays, for resuming and later study; no reader evaluates them).

``run.json`` ``decision_model`` (``docs/run-format.md``, kind ``recorded``)::

    {"kind": "recorded", "output": "q", "parameters": ["probe_q"],
     "state_dict": {"sd.0.weight": {"key": "0.weight", "member": true}, ...},
     "module": {"class": "mypackage.QNet", "members": 3}}

(box: ``"parameters": ["probe_action", "probe_critic_q"]``, ``"combine"``, ``"action_low"``,
``"action_high"``). The model is a table: :meth:`RecordedQ.values` at states gives the
recorded values where the states are probe states (the grid's, bit for bit: the run's default
grid is the records' grid), and refuses any other state in one line, since only the agent's
own module could evaluate it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from volatility.data.grid import StateGrid
from volatility.data.models import DecisionModel, format_fault, register
from volatility.data.records import RunError
from volatility.data.taskview import angle_coordinates

__all__ = ["RecordedQ", "RecordedActorCritics", "RECORDED_PARAMETERS"]

RECORDED_PARAMETERS = {"discrete": ("probe_q",), "box": ("probe_action", "probe_critic_q")}
"""The checkpoint arrays a ``recorded`` model reads, by action-space kind."""
_COMBINES = ("mean", "median")


class _Angles:
    """The angle coordinates of a run's task, all a records' grid needs of it (an axis may be
    an angle: ``task.coordinates``)."""

    def __init__(self, meta: dict[str, Any], names: list[str]):
        self.angles = angle_coordinates((meta.get("task") or {}), names)[0]
        self.state_variables, self.grid, self.fixed, self.units = tuple(names), {}, {}, {}


class _ProbeTable:
    """The probe states of a run's records' grid and the index of each."""

    def __init__(self, meta: dict[str, Any], where: Path | str, bad):
        records = meta.get("decision_records") or {}
        spec = records.get("grid")
        names = [v["name"] for v in (meta.get("task") or {}).get("state", [])]
        if not isinstance(spec, dict):
            raise bad("needs decision_records with a grid (decision_records.grid): its "
                      "values are known only at the grid's states")
        try:
            axes = {str(k): (float(a), float(b), int(n)) for k, (a, b, n) in spec["axes"].items()}
            fixed = {str(k): float(v) for k, v in (spec.get("fixed") or {}).items()}
            grid = StateGrid(axes, fixed, names, task=_Angles(meta, names))
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise bad(f"has a decision_records.grid that is not a grid over the task's state "
                      f"variables ({error})") from None
        self.where = where
        self.grid = grid
        self.states = grid.states().reshape(-1, len(names)).astype(np.float32)
        self._index = {row.tobytes(): i for i, row in enumerate(self.states)}

    def index(self, states: torch.Tensor) -> torch.Tensor:
        """The probe index of each of ``states [P, S]``; a one-line RunError for any other."""
        rows = np.ascontiguousarray(states.detach().to("cpu", torch.float32).numpy())
        if rows.ndim != 2 or rows.shape[1] != self.states.shape[1]:
            raise RunError(f"{self.where}: states must be [P, {self.states.shape[1]}], got "
                           f"{list(rows.shape)}")
        found = [self._index.get(row.tobytes(), -1) for row in rows]
        if -1 in found:
            state = rows[found.index(-1)].tolist()
            raise RunError(f"{self.where}: its decision model is 'recorded': its decisions come "
                           f"from its records, made by the agent's own module at the "
                           f"{len(self.states)} states of its grid {self.grid.spec} only, and "
                           f"the state {state} is not one of them: use that grid (the run's "
                           "default)")
        return torch.as_tensor(found, dtype=torch.long, device=states.device)


def _common(meta: dict[str, Any], where: Path | str, kind: str):
    net = meta.get("decision_model")
    bad = format_fault(where, "recorded")
    if not isinstance(net, dict):
        raise bad("is not an object")
    expected = list(RECORDED_PARAMETERS[kind])
    listed = net.get("parameters", expected)
    if list(listed) != expected:
        raise bad(f"lists parameters {listed!r}; a {kind} recorded model reads {expected}")
    state_dict = net.get("state_dict", {})
    if not isinstance(state_dict, dict):
        raise bad("has a state_dict that is not an object {array: {key, member}}")
    return net, bad, _ProbeTable(meta, where, bad)


def _no_networks(table: _ProbeTable):
    raise RunError(f"{table.where}: its decision model is 'recorded': its decisions come from its "
                   f"records (the agent's own module at the {len(table.states)} states of its "
                   "grid), so no network can act at other states; a rollout (a movie of an "
                   "episode) needs the module: make the movie of its decisions over training "
                   "(volatility movie RUN --decisions), or record plain MLPs")


@register("recorded")
class RecordedQ(DecisionModel):
    """A discrete-action ``recorded`` model: each member's Q of every action at the probe states,
    as the agent's own module gave them (``probe_q [update, member, action, probe]``)."""

    space = "discrete"

    def __init__(self, actions: Sequence[float], state_variables: Sequence[str],
                 table: _ProbeTable, state_dict: dict[str, Any]):
        self.actions = tuple(float(a) for a in actions)
        self.state_variables = tuple(state_variables)
        self.table = table
        self.state_dict = dict(state_dict)
        self.parameters = RECORDED_PARAMETERS["discrete"]

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path | str) -> DecisionModel:
        """The model of a version-2 run.json with discrete actions."""
        space = meta.get("action_space") or {}
        kind = space.get("kind")
        if kind not in RECORDED_PARAMETERS:
            raise RunError(f"{where}: the recorded decision model needs a discrete or box "
                           f"action_space, got kind {kind!r}; fix the writer or the file")
        net, bad, table = _common(meta, where, "discrete")
        actions = space.get("values") or []
        if not actions:
            raise bad("has no actions (action_space.values)")
        return cls(actions, [v["name"] for v in meta["task"]["state"]], table,
                   net.get("state_dict", {}))

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """The recorded Q ``[N, A, P]`` of networks ``[N, ...]`` at probe states ``[P, S]``."""
        index = self.table.index(states)
        return params[0].to(states.device, torch.float32).index_select(-1, index)

    def networks(self, params: Sequence[torch.Tensor], update: int = -1, step: int = -1) -> Any:
        _no_networks(self.table)

    def hidden_width(self) -> int:
        return 1


@register("recorded")
class RecordedActorCritics(DecisionModel):
    """A box-action ``recorded`` model: the actor's action (``probe_action [update, action_dim,
    probe]``, shared by the members) and each critic's Q(s, pi(s)) (``probe_critic_q [update,
    member, probe]``) at the probe states, as the agent's own modules gave them."""

    space = "box"

    def __init__(self, *, action_low: Sequence[float], action_high: Sequence[float],
                 action_names: Sequence[str], combine: str, state_variables: Sequence[str],
                 table: _ProbeTable, state_dict: dict[str, Any]):
        self.action_low = tuple(float(v) for v in action_low)
        self.action_high = tuple(float(v) for v in action_high)
        self.action_names = tuple(action_names)
        self.combine = combine
        self.state_variables = tuple(state_variables)
        self.table = table
        self.state_dict = dict(state_dict)
        self.parameters = RECORDED_PARAMETERS["box"]
        self.shared = ("probe_action",)

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path | str) -> RecordedActorCritics:
        net, bad, table = _common(meta, where, "box")
        space = meta["action_space"]
        try:
            low = [float(v) for v in net.get("action_low", space["low"])]
            high = [float(v) for v in net.get("action_high", space["high"])]
        except (KeyError, TypeError, ValueError) as error:
            raise bad(f"lacks or mangles the action bounds ({error})") from None
        if not low or len(low) != len(high) or not all(math.isfinite(v) for v in low + high) \
                or any(a > b for a, b in zip(low, high)):
            raise bad(f"has action bounds {low} .. {high} (finite, one length, low <= high)")
        combine = net.get("combine", "mean")
        if combine not in _COMBINES:
            raise bad(f"has combine {combine!r}; this reader knows {', '.join(_COMBINES)}")
        names = [str(n) for n in space.get("names") or ()]
        return cls(action_low=low, action_high=high,
                   action_names=names if len(names) == len(low) else
                   [f"a{i}" for i in range(len(low))], combine=combine,
                   state_variables=[v["name"] for v in meta["task"]["state"]], table=table,
                   state_dict=net.get("state_dict", {}))

    @property
    def action_dim(self) -> int:
        return len(self.action_low)

    def policy_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """The recorded ``(action [U, action_dim, P], q [U, M, P])`` of a chunk of updates
        (``params`` as stored: ``probe_action [U, ...]``, ``probe_critic_q [U, M, ...]``) at
        probe states ``[P, S]``."""
        index = self.table.index(states)
        action, q = (p.to(states.device, torch.float32) for p in params[:2])
        return action.index_select(-1, index), q.index_select(-1, index)

    def combined(self, q: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """The crowd's value ``combine_i Q_i`` along the critics' dimension ``dim``."""
        return q.mean(dim) if self.combine == "mean" else q.median(dim).values

    def update_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> torch.Tensor:
        """Every critic's recorded Q(s, pi(s)) -> ``[U, M, 1, P]``."""
        return self.policy_values(params, states)[1].unsqueeze(2)

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """``N`` networks (``probe_critic_q [N, P]``) at probe states -> ``[N, 1, P]``."""
        index = self.table.index(states)
        return params[1].to(states.device, torch.float32).index_select(-1, index).unsqueeze(1)

    def networks(self, params: Sequence[torch.Tensor], update: int = -1, step: int = -1) -> Any:
        _no_networks(self.table)

    def hidden_width(self) -> int:
        return 1
