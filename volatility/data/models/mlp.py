"""The ``mlp`` decision model: multilayer perceptrons giving Q(s, a), the paper's swing-up net.

``run.json`` ``decision_model`` (``docs/run-format.md``)::

    {"kind": "mlp", "layers": [[5, 20], [20, 1]], "activation": "tanh",
     "parameters": ["w0", "b0", "w1", "b1"], "inputs": [{"name": "x", "scale": 2.2}, ...],
     "action_input": true, "output": "q"}

with the actions from ``action_space.values``. A network evaluates ``h_0 = inputs``,
``h_{i+1} = act(h_i @ w_i + b_i)`` and a linear last layer, through the one MLP evaluator of the
code base (:func:`agents.core.nets.mlp_forward`). Two fast paths serve the swing-up's shape (one
hidden layer, the action an input):

* over a 2-D grid the first layer's pre-activation is an outer sum::

      pre[a, j, i] = b + (fixed inputs) @ w + a * w_action + v_j * w_axis2 + u_i * w_axis1

  so :meth:`NetworkSpec.grid_values` builds it from small vectors by broadcast adds, never a
  matmul over all cells, applies the activation in place and reduces the hidden units with one
  batched matvec, block by block in cache-sized buffers;
* over many slices (a movie's frames) :meth:`NetworkSpec.slice_changes` hands the same pieces to
  the compiled kernel :mod:`volatility.data.models.mlp_kernel`, which counts ensemble-decision
  changes without materialising any Q-value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.core.format import upgrade_meta
from agents.core.nets import ACTIVATIONS, mlp_forward
from volatility.data.models import DecisionModel, Networks, register
from volatility.data.records import check_declared

__all__ = ["NetworkSpec", "MemberNetworks", "network_inputs", "BLOCK_BYTES"]

BLOCK_BYTES = 1 << 20
"""Working buffer of the fast grid path: about an L2 cache, so the add, tanh and matvec stay
there."""


def _activation_names() -> tuple[str, ...]:
    return tuple(ACTIVATIONS)  # the names of agents.core.nets' table (a dict or a tuple)


@register("mlp")
@dataclass(frozen=True)
class NetworkSpec(DecisionModel):
    """A run's MLP description (``run.json`` ``decision_model``), checked and ready to evaluate."""

    space = "discrete"

    layers: tuple[tuple[int, int], ...]
    activation: str
    parameter_names: tuple[str, ...]
    state_inputs: tuple[int, ...]
    """The input index of each state variable, in state order."""
    state_scales: tuple[float, ...]
    """The network sees ``state / scale``, per state variable in state order."""
    action_input: bool
    action_index: int | None
    action_scale: float
    actions: tuple[float, ...]
    state_variables: tuple[str, ...] = ()

    @property
    def parameters(self) -> tuple[str, ...]:  # type: ignore[override]
        """The checkpoint arrays, in order: ``w0, b0, w1, b1, ...``."""
        return self.parameter_names

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer widths."""
        return tuple(fan_out for _, fan_out in self.layers[:-1])

    @property
    def fast_grid(self) -> bool:  # type: ignore[override]
        """One hidden layer and the action an input: the outer-sum grid path applies."""
        return self.action_input and len(self.layers) == 2

    @property
    def fast_slices(self) -> bool:  # type: ignore[override]
        """The fast grid shape with an activation the compiled kernel has."""
        from volatility.data.models.mlp_kernel import KERNEL_CODES as KERNEL

        return self.fast_grid and self.activation in KERNEL

    def hidden_width(self) -> int:
        """The widest hidden layer on the general (matmul) path; 0 on the fast grid path."""
        return 0 if self.fast_grid else max(self.hidden, default=1)

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path | str) -> NetworkSpec:
        """Parse and check a run.json's ``decision_model`` (any format version: v1's
        ``network`` is read through :func:`agents.core.format.upgrade_meta`) by the writer's
        checker (:func:`volatility.data.records.check_declared`); raise :class:`RunError`
        naming the problem."""
        meta = upgrade_meta(meta)
        check_declared(meta, where)  # the writer's checks (agents.core.declaration)
        net = meta["decision_model"]
        state_variables = tuple(v["name"] for v in meta["task"]["state"])
        layers = tuple((int(a), int(b)) for a, b in net["layers"])
        actions = tuple(float(a) for a in meta["action_space"]["values"])
        action_input = bool(net.get("action_input", True))
        inputs = list(net["inputs"])
        activation = net.get("activation", "tanh")
        names = tuple(net.get("parameters")
                      or [f"{k}{i}" for i in range(len(layers)) for k in "wb"])
        n_in, n_state = layers[0][0], len(state_variables)
        scales = [float(i.get("scale", 1.0)) for i in inputs]
        # State inputs by name when the inputs are named after the state variables, else in
        # state order; the action, when an input, is the last one (the format says so).
        input_names = [str(i.get("name")) for i in inputs[:n_state]]
        if sorted(input_names) == sorted(state_variables):
            state_inputs = tuple(input_names.index(v) for v in state_variables)
        else:
            state_inputs = tuple(range(n_state))
        return cls(
            layers=layers, activation=activation, parameter_names=names,
            state_inputs=state_inputs,
            state_scales=tuple(scales[i] for i in state_inputs),
            action_input=action_input,
            action_index=n_in - 1 if action_input else None,
            action_scale=scales[-1] if action_input else 1.0,
            actions=actions, state_variables=state_variables,
        )

    def networks(self, params: Sequence[torch.Tensor], update: int = -1,
                 step: int = -1) -> MemberNetworks:
        """One update's networks (``[member, ...]`` arrays)."""
        return MemberNetworks(self, params, update, step)

    # -- the general path ----------------------------------------------------------------------

    def evaluate(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """Q of stacked networks (any leading batch dims ``B``) at states ``[P, S]`` ->
        ``[*B, A, P]``: any depth, activation and either input layout, by batched matmuls
        (:func:`agents.core.nets.mlp_forward`)."""
        x = network_inputs(self, states.to(torch.float32))
        if self.action_input:  # inputs carry an action dimension: [A, P, n] against [*B, n, m]
            params = [p.unsqueeze(-3) if i % 2 == 0 else p.unsqueeze(-2)
                      for i, p in enumerate(params)]
        h = mlp_forward(params, x, self.activation)
        if self.action_input:
            return h[..., 0]  # [*B, A, P]
        return h.movedim(-1, -2)  # [*B, P, A] -> [*B, A, P]

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """Networks ``[N, ...]`` at states ``[P, S]`` -> ``[N, A, P]``, a block of networks at a
        time (so the activations stay small)."""
        n_nets = params[0].shape[0]
        widest = max(fan_out for _, fan_out in self.layers)
        per_net = 4 * len(self.actions) * states.shape[0] * widest
        step = max(1, (8 * BLOCK_BYTES) // per_net)
        out = torch.empty(n_nets, len(self.actions), states.shape[0], dtype=torch.float32,
                          device=states.device)
        for n0 in range(0, n_nets, step):
            out[n0:n0 + step] = self.evaluate([p[n0:n0 + step] for p in params], states)
        return out

    # -- the fast grid path --------------------------------------------------------------------

    def _grid_inputs(self, grid: Any) -> dict:
        """The grid in network-input terms: which inputs vary, their scaled values, the rest."""
        index = dict(zip(self.state_variables, self.state_inputs))
        scale = dict(zip(self.state_variables, self.state_scales))
        coords = grid.coords
        first, second = grid.names
        return {
            "axis1": (index[first],
                      torch.tensor(coords[first] / scale[first], dtype=torch.float32)),
            "axis2": (index[second],
                      torch.tensor(coords[second] / scale[second], dtype=torch.float32)),
            "fixed": [(index[v], value / scale[v]) for v, value in grid.fixed.items()],
        }

    def grid_values(self, params: Sequence[torch.Tensor], grid: Any, out: torch.Tensor) -> None:
        """One-hidden-layer, action-input networks ``[N, ...]`` over ``grid`` -> ``out [N, A,
        n2, n1]`` (where :attr:`fast_grid`)."""
        if not self.fast_grid:
            raise ValueError("grid_values needs one hidden layer and the action as an input")
        inputs = self._grid_inputs(grid)
        w0, b0, w1, b1 = params
        n_nets, _, hidden = w0.shape
        i1, u = inputs["axis1"]
        i2, v = inputs["axis2"]
        actions = torch.tensor(self.actions, dtype=torch.float32) / self.action_scale
        n_actions, n2, n1 = len(actions), len(v), len(u)

        # The outer sum's small pieces: everything but the horizontal axis, per (network,
        # action, row) "line", and the horizontal axis' part per (network, column).
        fixed = b0.clone()
        for k, value in inputs["fixed"]:
            fixed += value * w0[:, k, :]
        per_action = fixed[:, None, :] + actions[None, :, None] * w0[:, self.action_index, None, :]
        per_row = v[None, :, None] * w0[:, i2, None, :]
        lines = (per_action[:, :, None, :] + per_row[:, None, :, :]).reshape(n_nets, -1, hidden)
        columns = u[None, :, None] * w0[:, i1, None, :]  # [N, n1, H]
        w_out = w1.contiguous()  # [N, H, 1]
        b_out = b1.reshape(n_nets, 1, 1)

        n_lines = n_actions * n2
        lines_per_block = max(1, BLOCK_BYTES // (4 * n1 * hidden))
        if lines_per_block >= n_lines:  # small grids: several whole networks per block
            nets_per_block, lines_per_block = lines_per_block // n_lines, n_lines
        else:  # large grids: part of one network per block
            nets_per_block = 1
        buffer = torch.empty(nets_per_block * lines_per_block * n1 * hidden, dtype=torch.float32)
        q = out.view(n_nets, n_lines * n1)
        for n0 in range(0, n_nets, nets_per_block):
            n_end = min(n0 + nets_per_block, n_nets)
            m = n_end - n0
            for l0 in range(0, n_lines, lines_per_block):
                l_end = min(l0 + lines_per_block, n_lines)
                k = l_end - l0
                pre = buffer[: m * k * n1 * hidden].view(m, k, n1, hidden)
                torch.add(lines[n0:n_end, l0:l_end, None, :], columns[n0:n_end, None, :, :],
                          out=pre)
                if self.activation == "tanh":
                    torch.tanh(pre, out=pre)
                elif self.activation == "relu":
                    torch.relu_(pre)
                # The output slice is contiguous either way: whole networks, or lines of one.
                result = q[n0:n_end, l0 * n1:l_end * n1].view(m, k * n1, 1)
                if m == 1 and nets_per_block > 1:
                    # torch's baddbmm computes a batch of one by another path than a batch,
                    # with other bits: a network alone in its block (the last of a chunk or of
                    # a thread's share) goes as a batch of two of itself, so its Q is the same
                    # whichever networks share its chunk (a cluster's pieces, --threads).
                    result.copy_(torch.baddbmm(
                        b_out[n0:n_end].expand(2, 1, 1),
                        pre.view(1, k * n1, hidden).expand(2, k * n1, hidden),
                        w_out[n0:n_end].expand(2, hidden, 1))[:1])
                else:
                    torch.baddbmm(b_out[n0:n_end], pre.view(m, k * n1, hidden),
                                  w_out[n0:n_end], out=result)

    # -- the fast slice path (a movie's frames) ------------------------------------------------

    def slice_parts(self, params: Sequence[torch.Tensor], grid: Any, fixed: np.ndarray,
                    fixed_names: Sequence[str]) -> list[np.ndarray]:
        """The kernel's outer-sum pieces for a chunk of updates ``[c, M, ...]`` over the slices
        of ``grid`` through ``fixed [frames, len(fixed_names)]``
        (:func:`volatility.data.models.mlp_kernel.slice_decision_changes`)."""
        w0, b0, w1, b1 = (np.asarray(p) for p in params)  # [c, M, in, H], [c, M, H], ...
        index = dict(zip(self.state_variables, self.state_inputs))
        scale = dict(zip(self.state_variables, self.state_scales))
        first, second = grid.names
        frame_part = np.broadcast_to(b0[:, :, None, :], (*b0.shape[:2], len(fixed), b0.shape[2]))
        frame_part = frame_part.copy()
        for k, name in enumerate(fixed_names):
            frame_part += (fixed[:, k] / scale[name])[None, None, :, None] * w0[:, :, None,
                                                                                 index[name], :]
        rows = grid.coords[second] / scale[second]
        row_part = rows[None, None, :, None] * w0[:, :, None, index[second], :]
        actions = np.asarray(self.actions) / self.action_scale
        action_part = actions[None, None, :, None] * w0[:, :, None, self.action_index, :]
        columns = grid.coords[first] / scale[first]
        column_part = w0[:, :, index[first], :, None] * columns[None, None, None, :]
        return [frame_part, row_part, action_part, column_part, w1[..., 0], b1[..., 0]]

    def slice_changes(self, params: Sequence[torch.Tensor], grid: Any, fixed: np.ndarray,
                      fixed_names: Sequence[str], previous: np.ndarray,
                      counts: np.ndarray) -> None:
        """Add a chunk of consecutive updates' ensemble-decision changes over the slices of
        ``grid`` through ``fixed`` to ``counts [F, n2, n1]`` (int32), in place; ``previous``
        (int8) holds the decisions of the update before and is left holding the last."""
        from volatility.data.models.mlp_kernel import slice_decision_changes

        parts = self.slice_parts([p.numpy() for p in params], grid, fixed, fixed_names)
        slice_decision_changes(*parts, self.activation, previous, counts)


def network_inputs(spec: NetworkSpec, states: torch.Tensor) -> torch.Tensor:
    """Scaled network inputs ``[A, P, n_in]`` (``[P, n_in]`` without an action input)."""
    n_in = spec.layers[0][0]
    scaled = torch.zeros(*states.shape[:-1], n_in, dtype=states.dtype, device=states.device)
    scales = torch.tensor(spec.state_scales, dtype=states.dtype, device=states.device)
    scaled[..., list(spec.state_inputs)] = states / scales
    if not spec.action_input:
        return scaled
    out = scaled.expand(len(spec.actions), *scaled.shape).clone()
    out[..., spec.action_index] = (torch.tensor(spec.actions, dtype=states.dtype,
                                                device=states.device)
                                   / spec.action_scale).view(-1, *[1] * (states.ndim - 1))
    return out


class MemberNetworks(Networks):
    """One checkpoint's networks (all members): ``net(states [..., S]) -> Q [member, ..., action]``.

    ``params`` are ``[w0, b0, w1, b1, ...]`` with a leading ``member`` dimension (float32).
    NumPy states give a NumPy result, tensors a tensor. This is the plain, general evaluation;
    :func:`volatility.q_values` is the fast one over grids.
    """

    def __call__(self, states: Any) -> Any:
        as_numpy = not isinstance(states, torch.Tensor)
        s = torch.as_tensor(np.asarray(states) if as_numpy else states, dtype=torch.float32)
        if s.ndim < 1 or s.shape[-1] != len(self.spec.state_scales):
            raise ValueError(f"states must be [..., {len(self.spec.state_scales)}] (one value per "
                             f"state variable), got {tuple(s.shape)}")
        batch = s.shape[:-1]
        q = self.spec.evaluate(self.params, s.reshape(-1, s.shape[-1]))
        q = q.movedim(-2, -1).reshape(*q.shape[:-2], *batch, q.shape[-2])  # [member, ..., A]
        return q.numpy() if as_numpy else q

    def _shape(self) -> str:
        return f"layers={list(self.spec.layers)}"
