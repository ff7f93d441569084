"""The user's torch modules as a run stores them (:func:`agents.record`).

:class:`QModules` holds the Q-networks of a discrete-action agent (one, or an ensemble whose
members vote), :class:`ActorCriticModules` an actor and its critics (box actions). Each is
either stored as *weights* a reader evaluates (plain MLPs: decision model ``mlp`` or
``actor-critics``) or as *records*: what the module itself decides at the probe states after
every update (decision model ``recorded``), with its full ``state_dict`` every few updates.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.core.nets import ACTIVATIONS
from agents.core.recorders import layer_specs

__all__ = ["QModules", "ActorCriticModules", "plain_mlp", "state_arrays", "ACTIVATION_MODULES"]

ACTIVATION_MODULES = {cls: name for cls, name in ((nn.ReLU, "relu"), (nn.Tanh, "tanh"))
                      if name in ACTIVATIONS}
"""The activation modules the readers evaluate (``agents.core.nets.ACTIVATIONS``)."""


def _leaves(module: nn.Module) -> list[nn.Module] | None:
    """The layers of ``module`` with nested plain ``Sequential``s flattened, or ``None`` where
    it holds a module of another kind (a subclass of ``Sequential`` has its own forward)."""
    if type(module) is nn.Sequential:
        out: list[nn.Module] = []
        for child in module:
            inner = _leaves(child)
            if inner is None:
                return None
            out += inner
        return out
    if type(module) in (nn.Linear, nn.Identity, nn.Flatten) or type(module) in ACTIVATION_MODULES:
        return [module]
    return None


def plain_mlp(module: nn.Module, *, tanh_output: bool = False
              ) -> tuple[list[nn.Linear], str, bool] | None:
    """``(linears, activation, tanh_out)`` where ``module`` is Linear layers with one known
    activation between them and none after the last (with ``tanh_output``, a final Tanh is
    allowed: an actor's squash); else ``None``. A leading ``Flatten`` (of 1-D inputs) and
    ``Identity`` layers are no-ops."""
    layers = _leaves(module)
    if not layers:
        return None
    layers = [m for m in layers if type(m) is not nn.Identity]
    if layers and type(layers[0]) is nn.Flatten and layers[0].start_dim == 1:
        layers = layers[1:]
    squash = False
    if tanh_output and layers and type(layers[-1]) is nn.Tanh:
        layers, squash = layers[:-1], True
    linears, acts = layers[0::2], layers[1::2]
    if not linears or len(acts) != len(linears) - 1:
        return None
    if not all(type(x) is nn.Linear for x in linears):
        return None
    kinds = {type(a) for a in acts}
    if len(kinds) > 1 or not kinds <= set(ACTIVATION_MODULES):
        return None
    if any(a.out_features != b.in_features for a, b in zip(linears, linears[1:])):
        return None
    return linears, ACTIVATION_MODULES[kinds.pop()] if kinds else "relu", squash


def _layers(linears: Sequence[nn.Linear]) -> list[list[int]]:
    return [[int(x.in_features), int(x.out_features)] for x in linears]


def _weights(linears: Sequence[nn.Linear], copy: bool = True
             ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each layer's ``(w [fan_in, fan_out], b [fan_out])`` float32 (no bias: zeros), copies
    (on the CPU ``numpy()`` is a view of the parameter, which the optimiser changes in place)."""
    out = []
    for x in linears:
        w = np.array(x.weight.detach().to("cpu", torch.float32).numpy().T, copy=copy)
        b = (np.array(x.bias.detach().to("cpu", torch.float32).numpy(), copy=copy)
             if x.bias is not None else np.zeros(x.out_features, np.float32))
        out.append((w, b))
    return out


def _safe(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", key)


def _numpy_dtype(tensor: torch.Tensor) -> str:
    if tensor.is_floating_point():
        return {torch.float64: "float64", torch.float16: "float16"}.get(tensor.dtype, "float32")
    return "uint8" if tensor.dtype == torch.bool else "int64"


def state_arrays(prefix: str, modules: Sequence[nn.Module], member: bool
                 ) -> dict[str, tuple[str, bool, Any]]:
    """``name -> (state_dict key, member, tensors)`` of ``modules`` (one, or the members of an
    ensemble, which must share their keys and shapes)."""
    dicts = [m.state_dict() for m in modules]
    keys = list(dicts[0])
    for i, d in enumerate(dicts[1:], 1):
        if list(d) != keys or any(d[k].shape != dicts[0][k].shape for k in keys):
            raise ValueError(f"{prefix} member {i} has other parameters than member 0; the "
                             "members of an ensemble must be modules of one architecture")
    return {f"{prefix}.{_safe(k)}": (k, member, [d[k] for d in dicts]) for k in keys}


def _host(tensor: torch.Tensor) -> np.ndarray:
    t = tensor.detach().cpu()
    return (t.float() if t.dtype == torch.bfloat16 else t).numpy()


class _Arrays:
    """The ``state_dict`` of modules as named numpy arrays, copied into buffers made once."""

    def __init__(self, parts: dict[str, tuple[str, bool, Any]]):
        self.parts = parts
        self.buffers = {n: np.empty(self._shape(v), _numpy_dtype(v[2][0]))
                        for n, v in parts.items()}

    @staticmethod
    def _shape(value) -> tuple[int, ...]:
        key, member, tensors = value
        shape = tuple(tensors[0].shape)
        return (len(tensors), *shape) if member else shape

    def specs(self) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        out = {}
        for name, (key, member, _) in self.parts.items():
            shape = self.buffers[name].shape
            axes = shape[1:] if member else shape
            dims = ("update", *(("member",) if member else ()),
                    *(f"{name}.{i}" for i in range(len(axes))))
            out[name] = ArraySpec(dims, shape, str(self.buffers[name].dtype),
                                  f"state_dict[{key!r}]" + (" of each member" if member else ""))
        return out

    def meta(self) -> dict[str, Any]:
        return {name: {"key": key, "member": member}
                for name, (key, member, _) in self.parts.items()}

    def copy_now(self) -> None:
        """Copy the modules' current tensors into the buffers (they are updated in place;
        CPU tensors through NumPy views of them made once)."""
        if getattr(self, "_pairs", None) is None:
            self._pairs = []
            for name, (_, member, tensors) in self.parts.items():
                out = self.buffers[name]
                for i, t in enumerate(tensors):
                    view = (_host(t) if t.device.type == "cpu" and t.dtype != torch.bfloat16
                            else None)
                    self._pairs.append((out[i] if member else out, t, view))
        with torch.no_grad():
            for out, tensor, view in self._pairs:
                out[...] = _host(tensor) if view is None else view

    def snapshot(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self.buffers.items()}


class _Modules:
    """What both families share: the input layout, eval mode, the state dict, the device."""

    weights: bool
    members: int

    def __init__(self, modules: Sequence[nn.Module], observation_shape: tuple[int, ...]):
        self.all = list(modules)
        self.observation_shape = tuple(observation_shape)
        params = [p for m in self.all for p in m.parameters()]
        self.device = params[0].device if params else torch.device("cpu")
        floating = [p.dtype for p in params if p.is_floating_point()]
        self.dtype = floating[0] if floating else torch.float32

    def inputs(self, states: torch.Tensor) -> torch.Tensor:
        """States ``[P, S]`` as the modules take them: on their device, in the observation's
        shape ``[P, *shape]``."""
        return states.to(self.device, self.dtype).reshape(-1, *self.observation_shape)

    def evaluating(self):
        """A context: no gradients, every module in eval mode (restored after)."""
        modules = self.all
        if getattr(self, "_submodules", None) is None:
            inner = [s for m in modules for s in m.modules()]
            # where no module has a train() of its own, eval() only sets every submodule's
            # flag: set them directly (a recursive train() per update costs 0.1 ms)
            plain = all(type(s).train is nn.Module.train and "training" in vars(s)
                        and not isinstance(s, torch.jit.ScriptModule) for s in inner)
            self._submodules = inner if plain else None
        submodules = self._submodules

        class _Eval:
            def __enter__(self_inner):
                self_inner.grad = torch.no_grad()
                self_inner.grad.__enter__()
                if submodules is not None:
                    self_inner.flags = [s.training for s in submodules]
                    for s in submodules:
                        s.__dict__["training"] = False
                    return
                self_inner.modes = [m.training for m in modules]
                for m in modules:
                    m.eval()

            def __exit__(self_inner, *exc):
                if submodules is not None:
                    for s, flag in zip(submodules, self_inner.flags):
                        s.__dict__["training"] = flag
                else:
                    for m, mode in zip(modules, self_inner.modes):
                        m.train(mode)
                self_inner.grad.__exit__(*exc)
                return False

        return _Eval()

    def with_state(self, state: dict[int, dict[str, torch.Tensor]]):
        """A context in which the modules hold ``state`` (one ``state_dict`` per module index),
        theirs put back after."""
        modules = self.all

        class _Swap:
            def __enter__(self_inner):
                self_inner.now = [{k: v.detach().clone() for k, v in m.state_dict().items()}
                                  for m in modules]
                for i, m in enumerate(modules):
                    m.load_state_dict(state[i])

            def __exit__(self_inner, *exc):
                for m, now in zip(modules, self_inner.now):
                    m.load_state_dict(now)
                return False

        return _Swap()

    def initial_state(self) -> dict[int, dict[str, torch.Tensor]]:
        return {i: {k: v.detach().clone() for k, v in m.state_dict().items()}
                for i, m in enumerate(self.all)}


class QModules(_Modules):
    """The Q-network(s) of a discrete-action agent: ``members`` modules, each taking states
    (in the observation's shape) to one Q per action ``[P, actions]``."""

    def __init__(self, members: Sequence[nn.Module], n_actions: int, state_dim: int,
                 observation_shape: tuple[int, ...], records: bool):
        super().__init__(members, observation_shape)
        self.members = len(self.all)
        self.n_actions = int(n_actions)
        parsed = [plain_mlp(m) for m in self.all]
        shapes = {None if p is None else (tuple(map(tuple, _layers(p[0]))), p[1])
                  for p in parsed}
        plain = (None not in shapes and len(shapes) == 1 and len(observation_shape) == 1)
        if plain:
            layers, activation = next(iter(shapes))
            plain = layers[0][0] == state_dim and layers[-1][1] == self.n_actions
        self.plain = plain
        self.weights = plain and not records
        self.linears = [p[0] for p in parsed] if plain else []
        self.activation = parsed[0][1] if plain else None
        self.state = _Arrays(state_arrays("q", self.all, True))

    @property
    def parameters(self) -> int:
        return sum(p.numel() for m in self.all for p in m.parameters())

    def q(self, states: torch.Tensor) -> torch.Tensor:
        """Every member's Q at states ``[P, S]`` -> ``[M, A, P]`` float32 on the CPU, by the
        user's own modules (eval mode, no gradients)."""
        return self.q_by_state(states).transpose(1, 2).contiguous()

    def q_by_state(self, states: torch.Tensor) -> torch.Tensor:
        """Every member's Q at states ``[P, S]`` as the modules give it, ``[M, P, A]``."""
        x = self.inputs(states)
        with self.evaluating():
            out = []
            for i, m in enumerate(self.all):
                q = m(x)
                if not isinstance(q, torch.Tensor) or tuple(q.shape) != (len(x), self.n_actions):
                    shape = tuple(q.shape) if isinstance(q, torch.Tensor) else type(q).__name__
                    raise ValueError(f"q member {i} gives {shape} for {len(x)} states; it must "
                                     f"give one Q per action, [{len(x)}, {self.n_actions}]")
                out.append(q)
            return torch.stack(out).to("cpu", torch.float32)

    # -- the mlp kind --------------------------------------------------------------------------

    def specs(self) -> dict[str, Any]:
        if not self.weights:
            return {**self.table_specs(None), **self.state.specs()}
        n = len(self.linears[0])
        dims = ["input", *(f"hidden{k}" for k in range(n - 1)), "output"]
        return layer_specs("", _layers(self.linears[0]), dims, self.members,
                           lambda i: f"layer {i} weights [fan_in, fan_out]",
                           lambda i: f"layer {i} bias")

    def table_specs(self, probes: int | None) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        return {"probe_q": ArraySpec(("update", "member", "action", "probe"),
                                     (self.members, self.n_actions, probes or 0), "float32",
                                     "each member's Q at the probe states, by its own module")}

    def arrays(self) -> dict[str, np.ndarray]:
        """The mlp kind's arrays now: ``w<i> [M, fan_in, fan_out]``, ``b<i> [M, fan_out]``
        (new arrays, views of one buffer, copied from views of the parameters made again only
        when a parameter's storage moved: the optimiser updates them in place)."""
        if getattr(self, "_parameters", None) is None:  # walking the modules costs 80 us
            self._parameters = [p for linears in self.linears for x in linears
                                for p in (x.weight, x.bias) if p is not None]
        where = tuple(p.data_ptr() for p in self._parameters)
        if (where != getattr(self, "_where", None) or self.device.type != "cpu"
                or self.dtype != torch.float32):  # else numpy() gives copies, not views
            self._views = [_weights(linears, copy=False) for linears in self.linears]
            self._where = where
            shapes = [(f"{k}{i}", (self.members, *pair[j].shape))
                      for i, pair in enumerate(self._views[0]) for j, k in enumerate("wb")]
            sizes = [int(np.prod(shape)) for _, shape in shapes]
            ends = np.cumsum(sizes).tolist()
            self._layout = [(name, shape, end - size, end)
                            for (name, shape), size, end in zip(shapes, sizes, ends)]
        flat = np.empty(self._layout[-1][3], np.float32)
        out = {name: flat[start:end].reshape(shape)  # one allocation; each member copied once
               for name, shape, start, end in self._layout}
        for m, layers in enumerate(self._views):
            for i, (w, b) in enumerate(layers):
                out[f"w{i}"][m] = w
                out[f"b{i}"][m] = b
        return out

    def decision_model(self, state_names: Sequence[str], module_meta: dict[str, Any]
                       ) -> dict[str, Any]:
        if self.weights:
            n = len(self.linears[0])
            return {"kind": "mlp", "layers": _layers(self.linears[0]),
                    "activation": self.activation, "output": "q", "action_input": False,
                    "parameters": [f"{k}{i}" for i in range(n) for k in "wb"],
                    "inputs": [{"name": v, "scale": 1.0} for v in state_names]}
        return {"kind": "recorded", "output": "q", "parameters": ["probe_q"],
                "state_dict": self.state.meta(), "module": module_meta}

    def record(self, probe: torch.Tensor) -> tuple[dict[str, np.ndarray], torch.Tensor]:
        """The decision record at the probe states (``greedy [M, P]`` int8, ``q [M, A, P]``
        float32) and the Q ``[M, A, P]``."""
        by_state = self.q_by_state(probe)  # [M, P, A]: the argmax along its last axis
        q = by_state.transpose(1, 2).contiguous()
        return {"greedy": by_state.argmax(2).to(torch.int8).numpy(), "q": q.numpy()}, q


def _takes_two(module: nn.Module) -> bool:
    """Whether ``module``'s forward takes (state, action) rather than one input."""
    if type(module) is nn.Sequential:
        return False
    try:
        params = inspect.signature(module.forward).parameters.values()
    except (TypeError, ValueError):
        return False
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return len(positional) >= 2 or any(p.kind == p.VAR_POSITIONAL for p in params)


class ActorCriticModules(_Modules):
    """An actor ``pi(s) -> [P, action_dim]`` and critics ``Q_i(s, a) -> [P, 1]`` (box actions).
    A critic whose forward takes two inputs is called ``critic(s, a)``, any other
    ``critic(torch.cat([s, a], -1))``."""

    def __init__(self, actor: nn.Module, critics: Sequence[nn.Module], action_low, action_high,
                 state_dim: int, observation_shape: tuple[int, ...], records: bool,
                 combine: str):
        super().__init__([actor, *critics], observation_shape)
        self.actor, self.critics = actor, list(critics)
        self.members = len(self.critics)
        self.low = np.asarray(action_low, np.float64)
        self.high = np.asarray(action_high, np.float64)
        self.action_dim = len(self.low)
        self.combine = combine
        self.two = [_takes_two(c) for c in self.critics]
        actor_mlp = plain_mlp(actor, tanh_output=True)
        critic_mlps = [plain_mlp(c) for c in self.critics]
        shapes = {None if p is None else (tuple(map(tuple, _layers(p[0]))), p[1])
                  for p in critic_mlps}
        plain = (actor_mlp is not None and None not in shapes and len(shapes) == 1
                 and len(observation_shape) == 1 and not any(self.two))
        if plain:
            layers = next(iter(shapes))[0]
            a_layers = _layers(actor_mlp[0])
            plain = (a_layers[0][0] == state_dim and a_layers[-1][1] == self.action_dim
                     and layers[0][0] == state_dim + self.action_dim and layers[-1][1] == 1)
        self.plain = plain
        self.weights = plain and not records
        if plain:
            self.actor_linears, self.actor_activation, self.squash = actor_mlp
            self.critic_linears = [p[0] for p in critic_mlps]
            self.critic_activation = critic_mlps[0][1]
        self.state = _Arrays({**state_arrays("actor", [actor], False),
                              **state_arrays("critic", self.critics, True)})

    @property
    def parameters(self) -> int:
        return sum(p.numel() for m in self.all for p in m.parameters())

    def policy(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's action ``[A, P]`` and each critic's ``Q_i(s, pi(s))`` ``[M, P]`` at
        states ``[P, S]``, float32 on the CPU, by the user's own modules."""
        x = self.inputs(states)
        with self.evaluating():
            a = self.actor(x)
            if a.ndim == 1 and self.action_dim == 1:
                a = a[:, None]
            if tuple(a.shape) != (len(x), self.action_dim):
                raise ValueError(f"the actor gives {tuple(a.shape)} for {len(x)} states; it must "
                                 f"give [{len(x)}, {self.action_dim}] actions")
            q = []
            for i, critic in enumerate(self.critics):
                value = critic(x, a) if self.two[i] else critic(torch.cat([x.flatten(1), a], -1))
                if value.numel() != len(x):
                    raise ValueError(f"critic {i} gives {tuple(value.shape)} for {len(x)} "
                                     f"states and actions; it must give one Q each, "
                                     f"[{len(x)}, 1]")
                q.append(value.reshape(-1))
            return a.T.to("cpu", torch.float32), torch.stack(q).to("cpu", torch.float32)

    def specs(self) -> dict[str, Any]:
        if not self.weights:
            return {**self.table_specs(None), **self.state.specs()}
        n = len(self.actor_linears)
        dims = ["observation", *(f"actor_hidden{k}" for k in range(n - 1)), "action_dim"]
        out = layer_specs("actor_", _layers(self.actor_linears), dims, None,
                          lambda i: f"actor layer {i} weights", lambda i: f"actor layer {i} bias")
        n = len(self.critic_linears[0])
        dims = ["critic_input0", *(f"critic_hidden{k}" for k in range(n - 1)), "critic_output"]
        out.update(layer_specs("critic_", _layers(self.critic_linears[0]), dims, self.members,
                               lambda i: f"critic layer {i} weights",
                               lambda i: f"critic layer {i} bias"))
        return out

    def table_specs(self, probes: int | None) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        p = probes or 0
        return {"probe_action": ArraySpec(("update", "action_dim", "probe"),
                                          (self.action_dim, p), "float32",
                                          "the actor's action at the probe states"),
                "probe_critic_q": ArraySpec(("update", "member", "probe"), (self.members, p),
                                            "float32", "each critic's Q_i(s, pi(s)) at the "
                                                       "probe states")}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for i, (w, b) in enumerate(_weights(self.actor_linears)):
            out[f"actor_w{i}"], out[f"actor_b{i}"] = w, b
        per_member = [_weights(linears, copy=False) for linears in self.critic_linears]
        for i in range(len(per_member[0])):
            out[f"critic_w{i}"] = np.stack([m[i][0] for m in per_member])
            out[f"critic_b{i}"] = np.stack([m[i][1] for m in per_member])
        return out

    @property
    def actor_bounds(self) -> tuple[list[float], list[float]]:
        """What the actor's output spans: [-1, 1] after a Tanh, else the action box."""
        if self.weights and self.squash:
            return [-1.0] * self.action_dim, [1.0] * self.action_dim
        return self.low.tolist(), self.high.tolist()

    def decision_model(self, state_names: Sequence[str], module_meta: dict[str, Any]
                       ) -> dict[str, Any]:
        if not self.weights:
            return {"kind": "recorded", "output": "q",
                    "parameters": ["probe_action", "probe_critic_q"], "combine": self.combine,
                    "state_dict": self.state.meta(), "module": module_meta}
        actor = [f"actor_{k}{i}" for i in range(len(self.actor_linears)) for k in "wb"]
        critic = [f"critic_{k}{i}" for i in range(len(self.critic_linears[0])) for k in "wb"]
        low, high = self.actor_bounds
        return {"kind": "actor-critics",
                "actor": {"layers": _layers(self.actor_linears),
                          "activation": self.actor_activation,
                          "output": "tanh" if self.squash else "identity",
                          "parameters": actor, "action_low": low, "action_high": high},
                "critic": {"layers": _layers(self.critic_linears[0]),
                           "activation": self.critic_activation, "action_layer": 0,
                           "parameters": critic},
                "combine": self.combine, "shared": actor, "parameters": actor + critic,
                "output": "q"}

    def record(self, probe: torch.Tensor) -> tuple[dict[str, np.ndarray], Any]:
        """The decision record at the probe states (``action [A, P]``, ``critic_q [M, P]``)."""
        action, q = self.policy(probe)
        return {"action": action.numpy(), "critic_q": q.numpy()}, (action, q)
