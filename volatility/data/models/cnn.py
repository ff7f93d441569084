"""The ``cnn`` decision model: a shared convolutional trunk on rendered frames, one head per member.

``run.json`` ``decision_model`` (``docs/run-format.md``)::

    {"kind": "cnn", "observation": {"frames": 2, "scale": 1/255, "previous": "linear",
                                    "screen": {...}},
     "conv": [{"weights": "conv0_w", "bias": "conv0_b", "stride": 2}, ...],
     "conv_activation": "relu", "dense": [["fc0_w", "fc0_b"], ..., ["out_w", "out_b"]],
     "dense_activation": "tanh", "shared": ["conv0_w", "conv0_b", ...],
     "parameters": [...], "output": "q"}

The network sees a state as the frames its task renders (``task.observe(
task.previous_states(s), s)``, the task from ``run.json`` ``task`` through
:func:`agents.tasks.get`): ``x = frames * scale``; ``h = act(conv2d(h, w, b, stride))`` per
convolution (no padding); ``z = h.flatten(1)`` (channel, row, column); ``z = act(z @ w + b)``
per dense layer but the last, which is linear: one Q per action.

The convolutions (``shared``: no ``member`` dimension in ``checkpoints.zarr``) are evaluated
once per update for all its members, and the updates of a chunk together: the first layer as
one convolution with every update's filters side by side (the frames are the same), the next
ones as grouped convolutions (a group per update), in channels-last memory layout (oneDNN's
fast kernels: about 2-4x the default layout's speed on CPU; Q agrees with it to float32
rounding, about 1e-6). The members' heads are batched matrix products, never a Python loop over
members; every weight is laid out once per block of updates, not once per block of frames.
:meth:`ConvNetSpec.keep_frames` keeps the frames of a large set of states rendered while a
computation reuses them (a movie's slices). :func:`conv_features` gives the convolutional
layers' activations of one network (Figure 10).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from agents.core.nets import ACTIVATIONS
from volatility.data.models import DecisionModel, Networks, register
from volatility.data.records import RunError, check_declared

__all__ = ["ConvNetSpec", "ConvNetworks", "conv_features", "BLOCK_FLOATS", "FRAME_CACHE_BYTES"]

BLOCK_FLOATS = 1 << 25
"""The largest intermediate (float32 values) one block of updates x states may hold (128 MiB):
large blocks keep the number of kernel calls low, which on a busy CPU costs more than their
arithmetic (each parallel call waits for its threads)."""
FRAME_CACHE_BYTES = 64 << 20
"""States whose frames take at most this are rendered once and kept (a grid, a probe set)."""

_LAST = torch.channels_last


@register("cnn")
class ConvNetSpec(DecisionModel):
    """A run's convolutional crowd (``decision_model`` of kind ``cnn``), checked, ready to
    evaluate on states (rendered through the run's task) or on frames."""

    space = "discrete"
    feature_maps = True

    def __init__(self, *, conv: Sequence[tuple[str, str, int]], dense: Sequence[tuple[str, str]],
                 conv_activation: str, dense_activation: str, parameter_names: Sequence[str],
                 shared: Sequence[str], actions: Sequence[float], state_variables: Sequence[str],
                 observation: Mapping[str, Any], task_id: str, task_settings: Mapping[str, Any],
                 where: Path | str = "run"):
        self.conv = tuple((str(w), str(b), int(s)) for w, b, s in conv)
        self.dense = tuple((str(w), str(b)) for w, b in dense)
        self.conv_activation = conv_activation
        self.dense_activation = dense_activation
        self.parameter_names = tuple(parameter_names)
        self.shared = tuple(shared)
        self.actions = tuple(float(a) for a in actions)
        self.state_variables = tuple(state_variables)
        self.observation = dict(observation)
        self.scale = float(self.observation.get("scale", 1.0 / 255.0))
        self.task_id = task_id
        self.task_settings = dict(task_settings)
        self.where = where
        self._task = None
        self._frames: tuple[Any, torch.Tensor] | None = None
        position = {n: i for i, n in enumerate(self.parameter_names)}
        self._conv_at = [(position[w], position[b]) for w, b, _ in self.conv]
        self._dense_at = [(position[w], position[b]) for w, b in self.dense]

    @property
    def parameters(self) -> tuple[str, ...]:  # type: ignore[override]
        """The checkpoint arrays, in ``decision_model.parameters`` order."""
        return self.parameter_names

    @property
    def frame_bytes(self) -> int:
        """Bytes of one state's rendered frames (``frames x height x width`` uint8)."""
        screen = self.screen
        return (int(self.observation.get("frames", 2)) * int(screen.get("width", 84))
                * int(screen.get("height", 84)))

    @property
    def screen(self) -> dict[str, Any]:
        """``observation.screen`` (the renderer's screen, ``Screen.to_dict()``)."""
        return dict(self.observation.get("screen") or {})

    def hidden_width(self) -> int:
        """Per grid state and action, the float32 values the general path keeps beyond Q: the
        grid's rendered frames (uint8), kept while a grid is analysed; the activations are
        bounded by :data:`BLOCK_FLOATS` whatever the grid."""
        return max(1, math.ceil(self.frame_bytes / (4 * 3 * max(1, len(self.actions)))))

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path | str) -> ConvNetSpec:
        """Parse and check a version-2 run.json's ``decision_model`` by the writer's checker
        (:func:`volatility.data.records.check_declared`); raise :class:`RunError` naming the
        problem."""
        check_declared(meta, where)  # the writer's checks (agents.core.declaration)
        net = meta["decision_model"]
        conv = [(c["weights"], c["bias"], int(c.get("stride", 1))) for c in net["conv"]]
        dense = [(w, b) for w, b in net["dense"]]
        actions = [float(a) for a in meta["action_space"]["values"]]
        names = list(net.get("parameters") or [n for pair in [*(c[:2] for c in conv), *dense]
                                               for n in pair])
        shared = list(net.get("shared", [n for c in conv for n in c[:2]]))
        observation = dict(net.get("observation") or {})
        task = meta.get("task") or {}
        return cls(conv=conv, dense=dense, conv_activation=net.get("conv_activation", "relu"),
                   dense_activation=net.get("dense_activation", "tanh"), parameter_names=names,
                   shared=shared, actions=actions,
                   state_variables=[v["name"] for v in task.get("state", [])],
                   observation=observation, task_id=str(task.get("id")),
                   task_settings=task.get("settings") or {}, where=where)

    # -- the frames ----------------------------------------------------------------------------

    @property
    def task(self):
        """The run's task (:func:`agents.tasks.get` of ``task.id`` and ``task.settings``): it
        renders the frames the network sees."""
        if self._task is None:
            import agents.tasks

            try:
                task = agents.tasks.get(self.task_id, dict(self.task_settings))
            except (TypeError, ValueError, KeyError) as error:
                raise RunError(f"{self.where}: its task {self.task_id!r} cannot render frames "
                               f"({error}); a cnn run needs a task this version knows (or a "
                               "newer crowd-volatility)") from None
            if not hasattr(task, "observe") or not hasattr(task, "previous_states"):
                raise RunError(f"{self.where}: its task {self.task_id!r} draws no observations "
                               "(observe, previous_states), so its cnn cannot be evaluated")
            self._task = task
        return self._task

    def render(self, states: torch.Tensor) -> torch.Tensor:
        """The frames the network sees at ``states [P, S]``: ``uint8 [P, frames, H, W]`` on the
        states' device (``task.observe(task.previous_states(s), s)``, in float64).

        On one CPU thread: the drawing is hundreds of elementwise passes, as fast on one thread
        as on two, and each pass on several threads waits for all of them, which on a busy
        machine costs far more than the pass (the frames are the same on any thread count)."""
        s = states.to(torch.float64)
        before = torch.get_num_threads()
        if s.device.type == "cpu" and before > 1:
            torch.set_num_threads(1)
        try:
            frames = self.task.observe(self.task.previous_states(s), s)
        finally:
            if torch.get_num_threads() != before:
                torch.set_num_threads(before)
        return torch.as_tensor(frames).to(states.device)

    @staticmethod
    def _key(states: torch.Tensor) -> tuple:
        return (tuple(states.shape), str(states.device), states.dtype,
                hash(states.detach().cpu().numpy().tobytes()))

    def frames(self, states: torch.Tensor) -> torch.Tensor:
        """:meth:`render`, kept for the last states asked for when they are few (a grid) or
        while :meth:`keep_frames` keeps them."""
        key = self._key(states)
        if self._frames is not None and self._frames[0] == key:
            return self._frames[1]
        frames = self.render(states)
        if frames.numel() <= FRAME_CACHE_BYTES:
            self._frames = (key, frames)
        return frames

    @contextmanager
    def keep_frames(self, states: torch.Tensor) -> Iterator[torch.Tensor]:
        """Render ``states [P, S]`` once and keep their frames, whatever their size, while the
        block runs: every :meth:`update_values` or :meth:`values` at these states reuses them
        (a movie's slices, evaluated a chunk of updates at a time). Yields the frames; after
        the block only frames within :data:`FRAME_CACHE_BYTES` stay kept."""
        key = self._key(states)
        kept = self._frames if self._frames is not None and self._frames[0] == key else None
        frames = kept[1] if kept is not None else self.render(states)
        self._frames = (key, frames)
        try:
            yield frames
        finally:
            if frames.numel() > FRAME_CACHE_BYTES and self._frames is not None and \
                    self._frames[0] == key:
                self._frames = None

    # -- evaluation ----------------------------------------------------------------------------

    def _split(self, params: Sequence[torch.Tensor]):
        trunk = [(params[w], params[b], stride)
                 for (w, b), (_, _, stride) in zip(self._conv_at, self.conv)]
        heads = [(params[w], params[b]) for w, b in self._dense_at]
        return trunk, heads

    def forward(self, params: Sequence[torch.Tensor], frames: torch.Tensor) -> torch.Tensor:
        """Q of ``U`` updates: the convolutions ``[U, ...]`` (no member dimension), the heads
        ``[U, M, ...]``, at frames ``[P, C, H, W]`` (uint8 grey levels, or floats on the same
        scale) -> ``[U, M, A, P]`` float32, in blocks of updates and frames."""
        trunk, heads = self._split(params)
        n_updates, members = heads[0][0].shape[:2]
        n_frames = frames.shape[0]
        if frames.ndim != 4 or frames.shape[1] != trunk[0][0].shape[2]:
            raise ValueError(f"frames must be [n, {trunk[0][0].shape[2]}, H, W] (the first "
                             f"convolution's inputs), got {tuple(frames.shape)}")
        per_pair = self._floats_per_pair(frames.shape[1:], trunk, heads)
        updates_per_block = max(1, min(n_updates, BLOCK_FLOATS // (per_pair * min(n_frames, 64))))
        frames_per_block = max(1, BLOCK_FLOATS // (per_pair * updates_per_block))
        out = torch.empty(n_updates, members, len(self.actions), n_frames, dtype=torch.float32,
                          device=frames.device)
        for u0 in range(0, n_updates, updates_per_block):
            u1 = min(u0 + updates_per_block, n_updates)
            block_trunk = self._conv_weights([(w[u0:u1], b[u0:u1], s) for w, b, s in trunk])
            block_heads = self._dense_weights([(w[u0:u1], b[u0:u1]) for w, b in heads])
            for p0 in range(0, n_frames, frames_per_block):
                p1 = min(p0 + frames_per_block, n_frames)
                features = self._trunk(block_trunk, frames[p0:p1])
                out[u0:u1, :, :, p0:p1] = self._heads(block_heads, features)
        return out

    @staticmethod
    def _floats_per_pair(frame_shape, trunk, heads) -> int:
        """The float32 values one (update, frame) pair holds at once on the widest layer (the
        input, a convolution's output, or all members' widest dense layer), doubled for the
        temporaries."""
        channels, rows, cols = (int(v) for v in frame_shape)
        widest = channels * rows * cols
        for w, _, stride in trunk:
            rows = (rows - w.shape[-2]) // stride + 1
            cols = (cols - w.shape[-1]) // stride + 1
            widest = max(widest, w.shape[1] * max(rows, 1) * max(cols, 1))
        members = heads[0][0].shape[1]
        hidden = max(w.shape[-1] for w, _ in heads)
        return int(max(widest, members * hidden) * 2)

    @staticmethod
    def _conv_weights(trunk) -> tuple[int, list[tuple[torch.Tensor, torch.Tensor, int, int]]]:
        """``U`` updates' convolutions ``[(w [U, C_out, C_in, h, w], b, stride), ...]`` as the
        convolutions of all updates at once: ``(U, [(weights [U*C_out, C_in, h, w]
        (channels-last), bias [U*C_out], stride, groups), ...])``, the first over the shared
        frames, the next grouped by update."""
        n_updates = trunk[0][0].shape[0]
        layers = []
        for k, (w, b, stride) in enumerate(trunk):
            out_channels = n_updates * w.shape[1]
            layers.append((w.reshape(out_channels, *w.shape[2:]).contiguous(memory_format=_LAST),
                           b.reshape(out_channels), stride, 1 if k == 0 else n_updates))
        return n_updates, layers

    @staticmethod
    def _dense_weights(heads) -> tuple[int, int, list[tuple[torch.Tensor, torch.Tensor]]]:
        """``U`` updates' heads ``[(w [U, M, in, out], b [U, M, out]), ...]`` laid out for
        :meth:`_heads`: ``(U, M, [(first w [U, in, M*out], b [U, M, 1, out]), (w [U*M, in,
        out], b [U*M, 1, out]), ...])``."""
        w, b = heads[0]
        n_updates, members, fan_in, fan_out = w.shape
        first = (w.permute(0, 2, 1, 3).reshape(n_updates, fan_in, members * fan_out),
                 b[:, :, None, :])
        rest = [(w.reshape(n_updates * members, *w.shape[2:]),
                 b.reshape(n_updates * members, 1, -1)) for w, b in heads[1:]]
        return n_updates, members, [first, *rest]

    def _trunk(self, trunk, frames: torch.Tensor) -> torch.Tensor:
        """Features ``[U, P, F]`` of frames ``[P, C, H, W]`` under the ``U`` trunks of
        :meth:`_conv_weights`."""
        n_updates, layers = trunk
        # grey levels (uint8 or float) scaled as trained, channels-last as the kernels like:
        # one copy into (frame, row, column, channel) order, scaled in place
        x = frames.permute(0, 2, 3, 1).to(torch.float32, copy=True).mul_(self.scale)
        x = x.permute(0, 3, 1, 2)
        for w, b, stride, groups in layers:
            x = F.conv2d(x, w, b, stride=stride, groups=groups)
            x = ACTIVATIONS[self.conv_activation](x, out=x)  # in place: no allocation
        n_frames = x.shape[0]
        # (channel, row, column) per update, as the dense layers read them
        return x.reshape(n_frames, n_updates, -1).transpose(0, 1)  # [U, P, F]

    def _heads(self, heads, features: torch.Tensor) -> torch.Tensor:
        """Every member's head (:meth:`_dense_weights`) on its update's features ``[U, P, F]``
        -> ``[U, M, A, P]``."""
        n_updates, members, layers = heads
        n_frames = features.shape[1]
        (w, b), rest = layers[0], layers[1:]
        fan_out = w.shape[-1] // members
        # The first dense layer: one matmul per update for all its members.
        z = torch.bmm(features, w)
        z = z.view(n_updates, n_frames, members, fan_out).permute(0, 2, 1, 3)
        z = torch.add(z, b, out=z.new_empty(n_updates, members, n_frames, fan_out))
        z = z.view(n_updates * members, n_frames, fan_out)
        for w, b in rest:
            z = ACTIVATIONS[self.dense_activation](z, out=z)
            z = torch.baddbmm(b, z, w)
        return z.view(n_updates, members, n_frames, -1).transpose(2, 3)

    def update_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> torch.Tensor:
        """Q of a chunk of updates at states ``[P, S]``: ``params`` as
        :meth:`volatility.data.runs.Run.parameters` ``(broadcast=False)`` gives them (the
        convolutions ``[U, ...]``, the heads ``[U, M, ...]``) -> ``[U, M, A, P]``; the trunk
        runs once per update."""
        return self.forward(params, self.frames(states))

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """``N`` networks (every array ``[N, ...]``, the trunk too) at states ``[P, S]`` ->
        ``[N, A, P]``. Consecutive networks with equal trunks (the members of one update) share
        one trunk evaluation."""
        n = params[0].shape[0]
        trunk_at = [i for pair in self._conv_at for i in pair]
        same = torch.ones(max(n - 1, 0), dtype=torch.bool, device=params[0].device)
        for i in trunk_at:
            p = params[i].reshape(n, -1)
            same &= (p[1:] == p[:-1]).all(1)
        starts = [0] + [k + 1 for k in torch.nonzero(~same).flatten().tolist()]
        lengths = np.diff([*starts, n])
        frames = self.frames(states)
        if len(set(lengths.tolist())) == 1:  # groups of one size: all in one pass
            groups, size = len(starts), int(lengths[0])
            grouped = [p[::size] if i in trunk_at else p.reshape(groups, size, *p.shape[1:])
                       for i, p in enumerate(params)]
            return self.forward(grouped, frames).reshape(n, len(self.actions), -1)
        out = torch.empty(n, len(self.actions), states.shape[0], dtype=torch.float32,
                          device=frames.device)
        for start, length in zip(starts, lengths.tolist()):  # a loop over trunks, not members
            part = [p[start:start + 1] if i in trunk_at else p[None, start:start + length]
                    for i, p in enumerate(params)]
            out[start:start + length] = self.forward(part, frames)[0]
        return out

    def networks(self, params: Sequence[torch.Tensor], update: int = -1,
                 step: int = -1) -> ConvNetworks:
        """One update's networks (the trunk as stored, the heads ``[M, ...]``)."""
        return ConvNetworks(self, params, update, step)


def conv_features(spec: ConvNetSpec, params: Sequence[torch.Tensor] | Mapping[str, Any],
                  frames: Any) -> list[torch.Tensor]:
    """Each convolutional layer's activations (after its activation, ReLU) of one network at
    frames ``[N, C, H, W]`` (uint8 grey levels, NumPy or torch) -> ``[[N, C_k, h_k, w_k], ...]``.

    ``params`` are one update's arrays in ``spec.parameters`` order (the trunk without any
    leading dimension; the heads are not used) or a mapping name -> array.
    """
    if isinstance(params, Mapping):
        params = [params[n] if n in params else torch.zeros(0) for n in spec.parameters]
    tensors = [torch.as_tensor(np.asarray(p) if not isinstance(p, torch.Tensor) else p,
                               dtype=torch.float32) for p in params]
    x = torch.as_tensor(np.asarray(frames) if not isinstance(frames, torch.Tensor) else frames)
    if x.ndim == 3:
        x = x[None]
    x = x.to(torch.float32) * spec.scale
    out = []
    with torch.no_grad():
        for (w, b), (_, _, stride) in zip(spec._conv_at, spec.conv):
            x = F.conv2d(x, tensors[w], tensors[b], stride=stride)
            x = ACTIVATIONS[spec.conv_activation](x)
            out.append(x)
    return out


class ConvNetworks(Networks):
    """One checkpoint's networks (all members): ``net(x) -> Q [member, ..., action]``.

    ``x`` is frames ``[n, C, H, W]`` (uint8 grey levels, or floats on the same 0..255 scale:
    what a pixel task's ``evaluate`` gives its policy) or states ``[..., S]`` (rendered through
    the run's task first). NumPy in gives NumPy out.
    """

    takes_frames = True
    """The policy of a pixel task's rollout gets frames; pass them as they come."""

    def _stacked(self) -> list[torch.Tensor]:
        return [p[None] for p in self.params]  # one update: trunk [1, ...], heads [1, M, ...]

    def __call__(self, x: Any) -> Any:
        as_numpy = not isinstance(x, torch.Tensor)
        t = torch.as_tensor(np.asarray(x)) if as_numpy else x
        n_state = len(self.spec.state_variables)
        with torch.no_grad():
            if t.ndim == 4 and t.shape[-1] != n_state:  # frames [n, C, H, W]
                batch = t.shape[:1]
                q = self.spec.forward(self._stacked(), t)[0]  # [M, A, n]
            else:
                if t.ndim < 1 or t.shape[-1] != n_state:
                    raise ValueError(f"give frames [n, C, H, W] or states [..., {n_state}], got "
                                     f"{tuple(t.shape)}")
                batch = t.shape[:-1]
                q = self.spec.update_values(self._stacked(),
                                            t.reshape(-1, n_state).to(torch.float64))[0]
        q = q.movedim(-2, -1).reshape(q.shape[0], *batch, q.shape[-2])  # [M, ..., A]
        return q.numpy() if as_numpy else q

    def features(self, frames: Any) -> list[torch.Tensor]:
        """:func:`conv_features` of this checkpoint's trunk."""
        return conv_features(self.spec, self.params, frames)

    def _shape(self) -> str:
        return f"conv={[c[0] for c in self.spec.conv]}"
