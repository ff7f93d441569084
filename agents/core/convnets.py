"""The crowd's convolutional Q-network: one shared trunk, the members' heads as stacked tensors.

The paper's network for the swing-up from pixels (section 4): two grey frames in, convolution
20 features 6x6 stride 2 and 40 features 4x4 stride 2 (ReLU, no batch norm), fully connected
layers of 100 and 20 tanh units, one output per action. A crowd of ``M`` members shares the
convolutional layers (the *trunk*) and has one fully connected *head* per member; the heads'
weights are stacked ``[M, ...]`` and evaluated together by batched matrix products, never by a
Python loop over members. Each member may see its own minibatch: :meth:`ConvCrowd.q_members`
runs all members' samples through the trunk in one call and each member's features through its
own head, so the trunk's gradient is the sum of every member's gradient (the paper's shared
layers).

The parameters are named as run.json's ``decision_model`` of kind ``cnn`` names them
(``docs/run-format.md``): ``conv0_w, conv0_b, conv1_w, conv1_b`` (shared, no member dimension)
and ``fc0_w, fc0_b, fc1_w, fc1_b, out_w, out_b`` (``[M, ...]``, ``x @ W + b``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["ConvCrowd", "conv_output_shape", "PAPER_CONV", "PAPER_HIDDEN", "PIXEL_SCALE"]

PAPER_CONV = ((20, 6, 2), (40, 4, 2))
"""(features, kernel size, stride) of each convolutional layer (the paper's)."""
PAPER_HIDDEN = (100, 20)
"""Widths of the fully connected tanh layers of each head (the paper's)."""
PIXEL_SCALE = 1.0 / 255.0
"""Frames are uint8 grey levels; the network sees them times this."""
TRUNK_CHUNK = 256
"""Samples per trunk call: the convolutions run fastest on batches of a few hundred on a CPU
(larger ones spill out of cache: ``benchmarks/bench_pixels.py``), so larger batches go through in
chunks of this many (the same numbers for every batch size)."""


def conv_output_shape(height: int, width: int, conv: Sequence[Sequence[int]] = PAPER_CONV
                      ) -> tuple[int, int, int]:
    """``(channels, rows, columns)`` of the trunk's output for frames of ``height x width``
    (no padding); a ``ValueError`` if the frames are too small for the kernels."""
    rows, cols, channels = height, width, 0
    for features, kernel, stride in conv:
        rows, cols = (rows - kernel) // stride + 1, (cols - kernel) // stride + 1
        channels = features
        if rows < 1 or cols < 1:
            raise ValueError(f"frames of {height}x{width} are too small for the convolutions "
                             f"{list(map(list, conv))}: choose a larger screen")
    return channels, rows, cols


def _uniform(shape: Sequence[int], fan_in: int, generator: torch.Generator) -> Tensor:
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) in float64 on the CPU, as float32 (torch's default
    scale for linear and convolutional layers; drawn on the CPU so every device starts alike)."""
    bound = 1.0 / math.sqrt(fan_in)
    return ((2 * torch.rand(tuple(shape), generator=generator, dtype=torch.float64) - 1)
            * bound).to(torch.float32)


class ConvCrowd:
    """One seed's crowd: a shared convolutional trunk and ``members`` stacked heads.

    ``frames`` are ``(2, H, W)`` (two grey frames); ``n_actions`` outputs per member. The
    weights are drawn from ``generator`` (trunk first, then each member's head in turn, so a
    member's head does not depend on how many members follow it) and live on ``device`` as
    leaf tensors with ``requires_grad`` (:attr:`params`, in :attr:`names` order).
    """

    def __init__(self, members: int, n_actions: int, frames: Sequence[int], *,
                 conv: Sequence[Sequence[int]] = PAPER_CONV,
                 hidden: Sequence[int] = PAPER_HIDDEN,
                 generator: torch.Generator | None = None,
                 device: torch.device | str = "cpu"):
        if members < 1 or n_actions < 1:
            raise ValueError("a crowd needs at least one member and one action")
        channels, height, width = (int(v) for v in frames)
        self.members, self.n_actions = int(members), int(n_actions)
        self.frames = (channels, height, width)
        self.conv = tuple(tuple(int(v) for v in layer) for layer in conv)
        self.hidden = tuple(int(h) for h in hidden)
        self.strides = tuple(layer[2] for layer in self.conv)
        c, rows, cols = conv_output_shape(height, width, self.conv)
        self.features = c * rows * cols
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        shapes: dict[str, tuple[tuple[int, ...], int]] = {}
        inputs = channels
        for i, (features, kernel, _) in enumerate(self.conv):
            fan_in = inputs * kernel * kernel
            shapes[f"conv{i}_w"] = ((features, inputs, kernel, kernel), fan_in)
            shapes[f"conv{i}_b"] = ((features,), fan_in)
            inputs = features
        self.shared = tuple(shapes)
        trunk = {name: _uniform(shape, fan_in, gen) for name, (shape, fan_in) in shapes.items()}
        sizes = [self.features, *self.hidden, self.n_actions]
        head_names = [f"fc{i}" for i in range(len(self.hidden))] + ["out"]
        per_member: list[dict[str, Tensor]] = []
        for _ in range(self.members):
            head = {}
            for name, fan_in, fan_out in zip(head_names, sizes[:-1], sizes[1:]):
                head[f"{name}_w"] = _uniform((fan_in, fan_out), fan_in, gen)
                head[f"{name}_b"] = _uniform((fan_out,), fan_in, gen)
            per_member.append(head)
        heads = {k: torch.stack([h[k] for h in per_member]) for k in per_member[0]}
        self.names = (*self.shared, *heads)
        self.device = torch.device(device)
        self.params = [t.to(self.device).requires_grad_(True) for t in (*trunk.values(),
                                                                         *heads.values())]

    # -- the parameters ----------------------------------------------------------------------

    def state_dict(self) -> dict[str, Tensor]:
        """The weights by name: detached views on ``device``, which change when the weights
        are updated in place (clone them to keep them)."""
        return {n: p.detach() for n, p in zip(self.names, self.params)}

    def load(self, values: dict[str, Tensor]) -> None:
        """Copy ``values`` (name -> tensor of the same shape) into the weights."""
        with torch.no_grad():
            for name, p in zip(self.names, self.params):
                if tuple(values[name].shape) != tuple(p.shape):
                    raise ValueError(f"{name}: shape {tuple(values[name].shape)}, expected "
                                     f"{tuple(p.shape)}")
                p.copy_(values[name].to(p.device, p.dtype))

    # -- evaluation ----------------------------------------------------------------------------

    def trunk(self, frames: Tensor) -> Tensor:
        """Features ``[B, F]`` of frame pairs ``[B, 2, H, W]`` (uint8 grey levels, or floats
        already scaled)."""
        if len(frames) > TRUNK_CHUNK:
            return torch.cat([self.trunk(frames[i:i + TRUNK_CHUNK])
                              for i in range(0, len(frames), TRUNK_CHUNK)])
        x = frames.to(torch.float32) * PIXEL_SCALE if frames.dtype == torch.uint8 else frames
        for i in range(len(self.conv)):
            x = torch.relu(F.conv2d(x, self.params[2 * i], self.params[2 * i + 1],
                                    stride=self.strides[i]))
        return x.flatten(1)

    def heads(self, features: Tensor) -> Tensor:
        """Every member's head: ``features [M, B, F]`` (each member its own samples) or
        ``[B, F]`` (the same samples for all) -> Q ``[M, B, A]``."""
        offset = 2 * len(self.conv)
        head = self.params[offset:]
        z = features
        last = len(head) // 2 - 1
        for i in range(last + 1):
            w, b = head[2 * i], head[2 * i + 1]
            z = torch.baddbmm(b.unsqueeze(1), z, w) if z.ndim == 3 else \
                torch.matmul(z, w) + b.unsqueeze(1)
            if i < last:
                z = torch.tanh(z)
        return z

    def q_members(self, frames: Tensor) -> Tensor:
        """Each member on its own samples: ``frames [M, B, 2, H, W]`` -> Q ``[M, B, A]``; one
        trunk call over all ``M * B`` samples."""
        m, b = frames.shape[:2]
        features = self.trunk(frames.reshape(m * b, *frames.shape[2:]))
        return self.heads(features.reshape(m, b, -1))

    def q_all(self, frames: Tensor) -> Tensor:
        """Every member on the same samples: ``frames [B, 2, H, W]`` -> Q ``[M, B, A]``."""
        return self.heads(self.trunk(frames))

    def describe(self, observation: dict) -> dict:
        """run.json ``decision_model`` (kind ``cnn``) of this network, seeing ``observation``
        (how a state becomes frames)."""
        n = len(self.conv)
        dense = [[f"fc{i}_w", f"fc{i}_b"] for i in range(len(self.hidden))] + [["out_w",
                                                                                  "out_b"]]
        return {
            "kind": "cnn",
            "observation": observation,
            "conv": [{"weights": f"conv{i}_w", "bias": f"conv{i}_b", "stride": self.strides[i]}
                     for i in range(n)],
            "conv_activation": "relu",
            "dense": dense,
            "dense_activation": "tanh",
            "shared": list(self.shared),
            "parameters": list(self.names),
            "output": "q",
        }

    def array_dims(self) -> dict[str, tuple[str, ...]]:
        """The dimension names of each parameter (after ``update`` and, for the heads,
        ``member``), as checkpoints.zarr declares them."""
        dims: dict[str, tuple[str, ...]] = {}
        inputs = "frame"
        for i in range(len(self.conv)):
            dims[f"conv{i}_w"] = (f"conv{i}_out", inputs, f"conv{i}_kh", f"conv{i}_kw")
            dims[f"conv{i}_b"] = (f"conv{i}_out",)
            inputs = f"conv{i}_out"
        units = [f"fc{i}" for i in range(len(self.hidden))]
        fan_in = "feature"
        for name in [*units, "out"]:
            fan_out = "action" if name == "out" else name
            dims[f"{name}_w"] = (fan_in, fan_out)
            dims[f"{name}_b"] = (fan_out,)
            fan_in = fan_out
        return dims
