"""DDPG's networks as plain tensors: one actor, and a crowd of critics stacked ``[M, ...]``.

:class:`StackedCritics` holds ``M`` critics of Lillicrap et al. (2016) with every weight stacked
along a leading member dimension: one ``baddbmm`` per layer evaluates all critics, each on its
own batch, and one optimiser step updates them all (Adam is elementwise, so a step on the
stacked tensors is exactly ``M`` separate steps). A critic is ``h = relu(s W0 + b0)``,
``h = relu([h, a] W1 + b1)`` (the action joins the second layer, as in Lillicrap et al.),
``q = h W2 + b2``. :class:`Actor` is ``a = low + (tanh(relu(relu(s W0 + b0) W1 + b1) W2 + b2)
+ 1) (high - low) / 2``. Initialisation as Lillicrap et al.: hidden layers uniform in
``+-1/sqrt(fan_in)``, the last layer in ``+-3e-3``; member ``i`` of a crowd of any size draws
the same initial weights (the critics are drawn one after another from one generator), so a
crowd's first critic is the ``N_e = 1`` critic of the same seed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["Actor", "StackedCritics", "FINAL_SCALE", "PAPER_HIDDEN", "uniform_layer", "copy_params",
           "critic_values", "flush_denormals"]

FINAL_SCALE = 3e-3
"""Half-width of the uniform initialisation of both networks' last layer (Lillicrap et al.)."""
PAPER_HIDDEN = (400, 300)
"""Hidden widths of actor and critics (Lillicrap et al.)."""


def uniform_layer(fan_in: int, fan_out: int, scale: float | None,
                  generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Weights ``[fan_in, fan_out]`` and biases ``[fan_out]`` uniform in ``+-scale`` (default
    ``1/sqrt(fan_in)``), float32, drawn from ``generator`` (weights first)."""
    bound = scale if scale is not None else fan_in ** -0.5
    w = (torch.rand(fan_in, fan_out, generator=generator, dtype=torch.float64) * 2 - 1) * bound
    b = (torch.rand(fan_out, generator=generator, dtype=torch.float64) * 2 - 1) * bound
    return w.float(), b.float()


def _dims(prefix: str, sizes: Sequence[int]) -> list[str]:
    return [f"{prefix}_hidden{k}" for k in range(len(sizes))]


class Actor:
    """The deterministic policy ``[..., S] -> [..., A]`` within the action bounds."""

    prefix = "actor"

    def __init__(self, obs_dim: int, low: Sequence[float], high: Sequence[float],
                 hidden: Sequence[int] = PAPER_HIDDEN, *, generator: torch.Generator,
                 device: torch.device | str = "cpu"):
        self.obs_dim, self.hidden = int(obs_dim), tuple(int(h) for h in hidden)
        self.action_dim = len(low)
        sizes = [self.obs_dim, *self.hidden, self.action_dim]
        params: list[Tensor] = []
        for k in range(len(sizes) - 1):
            last = k == len(sizes) - 2
            params.extend(uniform_layer(sizes[k], sizes[k + 1], FINAL_SCALE if last else None,
                                        generator))
        self.params = [p.to(device).requires_grad_() for p in params]
        self.low = torch.tensor(low, dtype=torch.float32, device=device)
        self.high = torch.tensor(high, dtype=torch.float32, device=device)
        self.names = [f"{self.prefix}_{kind}{k}" for k in range(len(sizes) - 1)
                      for kind in ("w", "b")]
        self.layers = [[sizes[k], sizes[k + 1]] for k in range(len(sizes) - 1)]

    def __call__(self, states: Tensor) -> Tensor:
        h = states
        n = len(self.params) // 2
        for k in range(n):
            w, b = self.params[2 * k], self.params[2 * k + 1]
            h = torch.addmm(b, h, w) if h.dim() == 2 else h @ w + b
            h = torch.relu(h) if k < n - 1 else torch.tanh(h)
        return self.low + (h + 1) * (0.5 * (self.high - self.low))

    def array_dims(self) -> dict[str, tuple[str, ...]]:
        """Each array's dims after the update dim (run format ``stores``)."""
        dims = ["observation", *_dims(self.prefix, self.hidden), "action_dim"]
        return {name: ((dims[k // 2], dims[k // 2 + 1]) if k % 2 == 0 else (dims[k // 2 + 1],))
                for k, name in enumerate(self.names)}

    def describe(self) -> dict[str, Any]:
        return {"layers": self.layers, "activation": "relu", "output": "tanh",
                "parameters": list(self.names), "action_low": self.low.tolist(),
                "action_high": self.high.tolist()}


class StackedCritics:
    """``members`` critics Q(s, a), every weight stacked ``[M, ...]``."""

    prefix = "critic"

    def __init__(self, members: int, obs_dim: int, action_dim: int,
                 hidden: Sequence[int] = PAPER_HIDDEN, *, generator: torch.Generator,
                 device: torch.device | str = "cpu", action_layer: int = 1):
        if len(hidden) != 2:
            raise ValueError("a critic has two hidden layers")
        if action_layer not in (0, 1):
            raise ValueError(f"action_layer must be 0 (the action joins the state at the input) "
                             f"or 1 (it joins the second layer, Lillicrap's), got {action_layer}")
        self.members, self.obs_dim, self.action_dim = int(members), int(obs_dim), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.action_layer = int(action_layer)
        h0, h1 = self.hidden
        a0, a1 = (self.action_dim, 0) if self.action_layer == 0 else (0, self.action_dim)
        self.layers = [[self.obs_dim + a0, h0], [h0 + a1, h1], [h1, 1]]
        per_member = []
        for _ in range(self.members):  # member by member: member i's draw is the same for any M
            drawn: list[Tensor] = []
            for k, (fan_in, fan_out) in enumerate(self.layers):
                drawn.extend(uniform_layer(fan_in, fan_out, FINAL_SCALE if k == 2 else None,
                                           generator))
            per_member.append(drawn)
        self.params = [torch.stack([m[j] for m in per_member]).to(device).requires_grad_()
                       for j in range(6)]
        self.names = [f"{self.prefix}_{kind}{k}" for k in range(3) for kind in ("w", "b")]

    def __call__(self, states: Tensor, actions: Tensor) -> Tensor:
        """Every critic on its own batch: ``states [M, B, S]``, ``actions [M, B, A]`` ->
        ``[M, B]``."""
        return critic_values(self.params, states, actions, self.action_layer)

    def on_shared(self, states: Tensor, actions: Tensor) -> Tensor:
        """Every critic on one batch: ``states [B, S]``, ``actions [B, A]`` -> ``[M, B]`` (the
        first layer as one matmul of the batch with all critics' weights side by side)."""
        w0, b0, w1, b1, w2, b2 = self.params
        m, s, h0 = w0.shape
        x = states if self.action_layer else torch.cat((states, actions), -1)
        first = (x @ w0.permute(1, 0, 2).reshape(s, m * h0)).view(-1, m, h0)
        h = torch.relu(first.transpose(0, 1) + b0.unsqueeze(1))
        if self.action_layer:
            a = actions.unsqueeze(0).expand(m, *actions.shape)
            h = torch.cat((h, a), -1)
        h = torch.relu(torch.baddbmm(b1.unsqueeze(1), h, w1))
        return torch.baddbmm(b2.unsqueeze(1), h, w2).squeeze(-1)

    def array_dims(self) -> dict[str, tuple[str, ...]]:
        """Each array's dims after the update and member dims (run format ``stores``)."""
        first = "observation" if self.action_layer else "critic_input0"
        second = "critic_input1" if self.action_layer else "critic_hidden0"
        return {"critic_w0": (first, "critic_hidden0"), "critic_b0": ("critic_hidden0",),
                "critic_w1": (second, "critic_hidden1"),
                "critic_b1": ("critic_hidden1",),
                "critic_w2": ("critic_hidden1", "critic_output"),
                "critic_b2": ("critic_output",)}

    def describe(self) -> dict[str, Any]:
        return {"layers": self.layers, "activation": "relu", "action_layer": self.action_layer,
                "parameters": list(self.names)}


def critic_values(params: Sequence[Tensor], states: Tensor, actions: Tensor,
                  action_layer: int) -> Tensor:
    """Stacked critics ``params`` (a :class:`StackedCritics`' or its target's) on their own
    batches: ``states [M, B, S]``, ``actions [M, B, A]`` -> ``[M, B]``, the action joining the
    input of layer ``action_layer`` (0 or 1)."""
    w0, b0, w1, b1, w2, b2 = params
    x = states if action_layer else torch.cat((states, actions), -1)
    h = torch.relu(torch.baddbmm(b0.unsqueeze(1), x, w0))
    if action_layer:
        h = torch.cat((h, actions), -1)
    h = torch.relu(torch.baddbmm(b1.unsqueeze(1), h, w1))
    return torch.baddbmm(b2.unsqueeze(1), h, w2).squeeze(-1)


def copy_params(params: Sequence[Tensor]) -> list[Tensor]:
    """Detached copies (target networks start as copies of the online ones)."""
    return [p.detach().clone() for p in params]


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush denormal floats to zero while training (then back to torch's default, off).

    The critics' L2 weight decay shrinks the weights of dead units geometrically once Adam's
    step on them falls below its ``eps``: after ~1e5 steps about a tenth of a critic's weights
    are denormal, and denormal arithmetic made an update of one 400-300 critic 6.6x slower
    (69 ms against 10 ms, measured on a trained run). Flushed, they are zero."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
