"""Ensembles of small multilayer perceptrons stored as stacked tensors.

An :class:`EnsembleMLP` with ``batch_shape=(seeds, members)`` holds ``seeds * members``
independent networks; layer ``i`` is a weight tensor ``[*batch_shape, fan_in, fan_out]`` and a
bias ``[*batch_shape, fan_out]``. All networks are evaluated in one batched matrix product, and
:func:`mse_value_and_grad` gives the squared-error loss with a hand-written gradient that walks
over the networks in cache-sized chunks (what SCG needs, at a fraction of autograd's cost).

The swing-up Q-network of the paper (scaled state and raw action in, 20 tanh units, Q(s, a) out)
is built by :func:`swingup_q_network`; :func:`q_all_actions` evaluates it for every action.

This module holds the project's only activation table (:data:`ACTIVATIONS`) and its only
general MLP forward pass (:func:`mlp_forward`); ``volatility`` evaluates stored decision models
(run.json ``decision_model`` of kind ``"mlp"``) with them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "ACTIVATIONS",
    "EnsembleMLP",
    "mlp_forward",
    "mse_value_and_grad",
    "mse_objective",
    "SWINGUP_ACTIONS",
    "SWINGUP_INPUT_NAMES",
    "SWINGUP_INPUT_SCALES",
    "swingup_q_network",
    "swingup_q_inputs",
    "q_all_actions",
    "SingleStateQ",
]

def _relu(x: Tensor, out: Tensor | None = None) -> Tensor:
    """max(x, 0) (torch's relu is this clamp), optionally into ``out``."""
    return torch.clamp_min(x, 0, out=out) if out is not None else torch.relu(x)


def _identity(x: Tensor, out: Tensor | None = None) -> Tensor:
    """x itself, or copied into ``out``."""
    if out is None or out is x:
        return x
    return out.copy_(x)


ACTIVATIONS: dict[str, Callable[..., Tensor]] = {
    "tanh": torch.tanh,
    "relu": _relu,
    "identity": _identity,
}
"""Hidden-layer activations by name (run.json ``decision_model.activation``): each is
``f(x, out=None) -> Tensor``, elementwise; ``out=x`` works in place."""

Generators = torch.Generator | Sequence[torch.Generator] | None


def _check_activation(activation: str) -> Callable[..., Tensor]:
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose one of "
                         f"{', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[activation]


def mlp_forward(params: Sequence[Tensor], x: Tensor, activation: str = "tanh") -> Tensor:
    """Evaluate stacked MLPs: ``params = [W0, b0, W1, b1, ...]``, hidden layers activated.

    Layer ``i`` computes ``h @ W_i + b_i`` with ``W_i [*batch, in_i, out_i]`` and
    ``b_i [*batch, out_i]``; every hidden layer is followed by ``ACTIVATIONS[activation]``, the
    output layer is linear. ``batch`` is any number of leading dimensions (none for a single
    network; ``(seed, member)`` for the checkpoints of a crowd). ``x`` is ``[*batch, N, in]``, or
    anything that broadcasts against the weights' batch dimensions (``[N, in]`` feeds the same
    inputs to every network); the result is ``[*batch, N, out]``. Autograd-friendly; works on
    any device and dtype the parameters share.
    """
    act = _check_activation(activation)
    n_layers = len(params) // 2
    h = x
    for i in range(n_layers):
        w, b = params[2 * i], params[2 * i + 1]
        h = torch.matmul(h, w) + b.unsqueeze(-2)
        if i < n_layers - 1:
            h = act(h)
    return h


def _chunk_size(n_networks: int, n_samples: int, widest: int, budget_bytes: int) -> int:
    per_network = max(1, n_samples * widest * 4)
    return max(1, min(n_networks, budget_bytes // per_network))


def mse_value_and_grad(
    params: Sequence[Tensor],
    x: Tensor,
    y: Tensor,
    *,
    batch_ndim: int,
    activation: str = "tanh",
    chunk_bytes: int = 1 << 20,
) -> tuple[Tensor, list[Tensor]]:
    """Mean squared error of stacked MLPs and its gradient, by hand, in cache-sized chunks.

    Args:
        params: ``[W0, b0, ...]`` with ``batch_ndim`` leading batch dimensions.
        x: inputs ``[*batch, N, in]``.
        y: targets ``[*batch, N, out]`` (or ``[*batch, N]`` for one output).
        batch_ndim: number of leading batch dimensions.
        activation: hidden-layer activation.
        chunk_bytes: size of one chunk's widest activation; ~1 MiB stays in L2 cache.

    Returns:
        ``(loss, grads)``: ``loss[*batch] = mean_n sum_out (f(x) - y)^2`` and the gradients of
        every network's own loss, shaped like ``params``.
    """
    act = _check_activation(activation)
    batch_shape = params[0].shape[:batch_ndim]
    n_networks = math.prod(batch_shape)
    n_layers = len(params) // 2
    flat = [p.reshape(n_networks, *p.shape[batch_ndim:]) for p in params]
    xs = x.reshape(n_networks, *x.shape[batch_ndim:])
    n_samples = xs.shape[-2]
    ys = y.reshape(n_networks, n_samples, -1)
    widths = [flat[2 * i].shape[-1] for i in range(n_layers)]
    chunk = _chunk_size(n_networks, n_samples, max(widths), chunk_bytes)

    loss = torch.empty(n_networks, dtype=xs.dtype, device=xs.device)
    grads = [torch.empty_like(p) for p in flat]
    scale = 2.0 / n_samples
    # Buffers reused by every chunk: allocation, not arithmetic, is the first cost at this size.
    def buffer(width: int) -> Tensor:
        return torch.empty(chunk, n_samples, width, dtype=xs.dtype, device=xs.device)

    acts = [buffer(w) for w in widths]  # each layer's output (activated for hidden layers)
    backs = [buffer(w) for w in widths[:-1]]  # dL/d(pre-activation) of each hidden layer
    scratch = buffer(max(widths))
    for start in range(0, n_networks, chunk):
        stop = min(start + chunk, n_networks)
        m = stop - start
        layer_inputs = [xs[start:stop]]
        for i in range(n_layers):
            h = acts[i][:m]
            w, b = flat[2 * i][start:stop], flat[2 * i + 1][start:stop]
            torch.baddbmm(b.unsqueeze(-2), layer_inputs[-1], w, out=h)
            if i < n_layers - 1:
                act(h, out=h)
            layer_inputs.append(h)
        err = layer_inputs.pop()
        err.sub_(ys[start:stop])
        torch.linalg.vector_norm(err.reshape(m, -1), dim=-1, out=loss[start:stop])
        # Backward: err becomes dL/d(pre-activation) layer by layer.
        err.mul_(scale)
        for i in reversed(range(n_layers)):
            a_in = layer_inputs[i]
            torch.bmm(a_in.transpose(-2, -1), err, out=grads[2 * i][start:stop])
            torch.sum(err, dim=-2, out=grads[2 * i + 1][start:stop])
            if i == 0:
                break
            upstream = backs[i - 1][:m]
            torch.bmm(err, flat[2 * i][start:stop].transpose(-2, -1), out=upstream)
            if activation == "tanh":
                # d tanh = 1 - tanh^2, with a_in holding tanh of the pre-activation.
                d = scratch[:m, :, : a_in.shape[-1]]
                torch.mul(a_in, a_in, out=d)
                torch.mul(upstream, d, out=d)
                upstream.sub_(d)
            elif activation == "relu":
                upstream.mul_(a_in > 0)
            err = upstream
    loss.square_().div_(n_samples)
    grads = [g.reshape(p.shape) for g, p in zip(grads, params)]
    return loss.reshape(batch_shape), grads


def mse_objective(
    x: Tensor, y: Tensor, *, batch_ndim: int, activation: str = "tanh"
) -> Callable[..., tuple[Tensor, list[Tensor]]]:
    """``f(*params) -> (loss, grads)`` for :func:`agents.optim.scg` by hand."""

    def value_and_grad(*params: Tensor) -> tuple[Tensor, list[Tensor]]:
        return mse_value_and_grad(params, x, y, batch_ndim=batch_ndim, activation=activation)

    return value_and_grad


class EnsembleMLP(nn.Module):
    """Independent MLPs with stacked weights: one per element of ``batch_shape``.

    Initialisation: every weight and bias of a layer with ``fan_in`` inputs is drawn
    independently from U(-1/sqrt(fan_in), +1/sqrt(fan_in)) (torch's ``nn.Linear`` default, and
    the scale of Anderson's neural-network code the paper's authors used). ``generators`` makes it
    reproducible: one generator for the whole ensemble, or a sequence with one generator per
    index of the first batch dimension (per seed), so that a seed's networks are the same whether
    it is initialised alone or beside other seeds. The weights are drawn on the CPU and then
    moved to ``device``, so they are the same on every device.
    """

    def __init__(
        self,
        batch_shape: Sequence[int],
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        activation: str = "tanh",
        *,
        generators: Generators = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        _check_activation(activation)
        self.batch_shape = tuple(int(b) for b in batch_shape)
        self.in_features = int(in_features)
        self.hidden = tuple(int(h) for h in hidden)
        self.out_features = int(out_features)
        self.activation = activation
        sizes = [self.in_features, *self.hidden, self.out_features]
        self.layer_shapes = list(zip(sizes[:-1], sizes[1:]))
        # Drawn on the CPU (the generators are CPU generators), then moved: the same initial
        # weights on every device.
        params = [p.to(device) for p in self._initial_parameters(generators, dtype)]
        self.params = nn.ParameterList([nn.Parameter(p) for p in params])

    def _initial_parameters(self, generators: Generators, dtype: torch.dtype) -> list[Tensor]:
        if generators is None or isinstance(generators, torch.Generator):
            groups = [(self.batch_shape, generators)]
        else:
            if not self.batch_shape or len(generators) != self.batch_shape[0]:
                raise ValueError(
                    "give one generator per index of the first batch dimension "
                    f"({self.batch_shape[:1]}), got {len(generators)}"
                )
            groups = [(self.batch_shape[1:], g) for g in generators]
        per_group = []
        for shape, gen in groups:
            tensors = []
            for fan_in, fan_out in self.layer_shapes:
                bound = 1.0 / math.sqrt(fan_in)
                for s in ((*shape, fan_in, fan_out), (*shape, fan_out)):
                    u = torch.rand(s, generator=gen, dtype=torch.float64)
                    tensors.append(((2 * u - 1) * bound).to(dtype))
            per_group.append(tensors)
        if len(groups) == 1 and groups[0][0] == self.batch_shape:
            return per_group[0]
        return [torch.stack(ts) for ts in zip(*per_group)]

    def parameters_list(self) -> list[Tensor]:
        """The weights as ``[W0, b0, W1, b1, ...]`` (detached views, for SCG)."""
        return [p.detach() for p in self.params]

    def set_parameters(self, params: Sequence[Tensor]) -> None:
        """Copy ``params`` (as from :meth:`parameters_list` or SCG) into this ensemble."""
        if len(params) != len(self.params):
            raise ValueError(f"expected {len(self.params)} tensors, got {len(params)}")
        with torch.no_grad():
            for mine, new in zip(self.params, params):
                if mine.shape != new.shape:
                    raise ValueError(f"shape mismatch: {tuple(mine.shape)} vs {tuple(new.shape)}")
                mine.copy_(new)

    @classmethod
    def from_parameters(
        cls,
        params: Sequence[Tensor],
        activation: str = "tanh",
        batch_ndim: int | None = None,
    ) -> EnsembleMLP:
        """Build an ensemble around existing stacked weights ``[W0, b0, ...]``."""
        if len(params) < 2 or len(params) % 2:
            raise ValueError("params must be [W0, b0, W1, b1, ...]")
        w0 = params[0]
        if batch_ndim is None:
            batch_ndim = w0.ndim - 2
        batch_shape = w0.shape[:batch_ndim]
        sizes = [w0.shape[-2]] + [params[2 * i].shape[-1] for i in range(len(params) // 2)]
        net = cls(batch_shape, sizes[0], sizes[1:-1], sizes[-1], activation, dtype=w0.dtype,
                  device=w0.device)
        net.set_parameters(params)
        return net

    def forward(self, x: Tensor) -> Tensor:
        """``x``: ``[*batch_shape, N, in]`` (or broadcastable) -> ``[*batch_shape, N, out]``."""
        return mlp_forward(list(self.params), x, self.activation)

    def describe(self) -> dict:
        """A JSON-friendly description of the architecture."""
        return {
            "kind": "mlp",
            "batch_shape": list(self.batch_shape),
            "layers": [list(s) for s in self.layer_shapes],
            "activation": self.activation,
            "parameter_names": [f"{k}{i}" for i in range(len(self.layer_shapes)) for k in "wb"],
        }


# --- the swing-up Q-network -------------------------------------------------------------------

SWINGUP_ACTIONS = (-1.0, 0.0, 1.0)
"""Action values of the swing-up task: push left, no push, push right."""
SWINGUP_INPUT_NAMES = ("x", "x_dot", "theta", "theta_dot", "action")
SWINGUP_INPUT_SCALES = (2.2, 6.0, math.pi, 14.0, 1.0)
"""Each network input is the state variable divided by its scale; the action is raw."""


def swingup_q_network(
    batch_shape: Sequence[int],
    hidden: Sequence[int] = (20,),
    *,
    generators: Generators = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> EnsembleMLP:
    """The paper's swing-up Q-network ensemble: 5 inputs (the scaled state and the raw action),
    ``hidden`` tanh units, Q(s, a) out; ``batch_shape`` is ``(seeds, members)`` for a crowd."""
    return EnsembleMLP(batch_shape, 5, hidden, 1, "tanh", generators=generators, dtype=dtype,
                       device=device)


def swingup_q_inputs(states: Tensor, actions: Tensor) -> Tensor:
    """Network inputs ``[..., 5]`` from states ``[..., 4]`` and action values ``[...]``."""
    scales = torch.tensor(SWINGUP_INPUT_SCALES[:4], dtype=states.dtype, device=states.device)
    return torch.cat([states / scales, actions.to(states.dtype).unsqueeze(-1)], dim=-1)


class SingleStateQ:
    """Fast Q(s, a) for every action at ONE state per seed, for acting step by step.

    The weights ``[R, M, ...]`` of a one-hidden-layer swing-up network are rearranged once
    (call again after every update), so each call is about ten small tensor operations:
    ``states [R, 4] -> Q [R, M, n_actions]``. Equal to :func:`q_all_actions` up to rounding.
    """

    def __init__(self, params: Sequence[Tensor], actions: Sequence[float] = SWINGUP_ACTIONS):
        if len(params) != 4:
            raise ValueError("SingleStateQ handles one hidden layer; use q_all_actions")
        w0, b0, w1, b1 = params
        r, m, _, h = w0.shape
        self.shape = (r, m, h)
        self.dtype = w0.dtype
        scales = torch.tensor(SWINGUP_INPUT_SCALES[:4], dtype=w0.dtype, device=w0.device)
        # State weights as [R, 4, M*H], pre-divided by the input scales.
        self.w_state = (w0[:, :, :4, :] / scales[:, None]).permute(0, 2, 1, 3).reshape(r, 4, m * h)
        self.bias = b0.reshape(r, 1, m * h)
        self.w_action = w0[:, :, 4, :].reshape(r, 1, m * h)
        self.actions = torch.tensor(actions, dtype=w0.dtype, device=w0.device).reshape(1, -1, 1)
        self.w_out = w1[..., 0].reshape(r, 1, m, h)
        self.b_out = b1[..., 0].reshape(r, 1, m)

    def __call__(self, states: Tensor) -> Tensor:
        r, m, h = self.shape
        pre = torch.baddbmm(self.bias, states.to(self.w_state.device, self.dtype).unsqueeze(1),
                            self.w_state)
        hidden = torch.tanh(pre + self.actions * self.w_action)  # [R, A, M*H]
        q = (hidden.view(r, -1, m, h) * self.w_out).sum(-1) + self.b_out  # [R, A, M]
        return q.transpose(1, 2).contiguous()  # argmax over a strided last dim is slow


def q_all_actions(
    params: Sequence[Tensor],
    states: Tensor,
    actions: Sequence[float] = SWINGUP_ACTIONS,
) -> Tensor:
    """Q(s, a) for every action at once: ``states [*batch, N, 4]`` -> ``[*batch, N, n_actions]``.

    The first layer's state part is computed once and the action column added per action (the
    action is one raw input), so three actions cost little more than one.
    """
    n_layers = len(params) // 2
    w0, b0 = params[0], params[1]
    dtype = w0.dtype
    scales = torch.tensor(SWINGUP_INPUT_SCALES[:4], dtype=dtype, device=w0.device)
    s = (states.to(w0.device, dtype) / scales)
    base = torch.matmul(s, w0[..., :4, :]) + b0.unsqueeze(-2)  # [*batch, N, H]
    action_row = w0[..., 4:5, :]  # [*batch, 1, H]
    out = []
    for a in actions:
        h = torch.tanh(base + a * action_row)
        for i in range(1, n_layers):
            h = torch.matmul(h, params[2 * i]) + params[2 * i + 1].unsqueeze(-2)
            if i < n_layers - 1:
                h = torch.tanh(h)
        out.append(h[..., 0])
    return torch.stack(out, dim=-1)
