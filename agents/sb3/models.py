"""The networks of an SB3 model as a run stores them: the DQN's ``q_net`` (decision model
kind ``mlp``) and a TD3, DDPG or SAC model's actor and critics (kind ``actor-critics``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from agents.sb3.common import (
    ACTIVATIONS,
    SB3RecordError,
)


def sequential(module: Any, where: str, *, squash: bool = False,
                trailing: bool = False) -> tuple[list, str]:
    """The Linear layers of an MLP ``Sequential`` (Linear, activation, ..., Linear[, Tanh];
    with ``trailing``, an activation after the last Linear too: SAC's ``latent_pi``) and its
    hidden activation's name; SB3RecordError for any other shape."""
    from torch import nn

    layers = list(module) if isinstance(module, nn.Sequential) else [module]
    if squash:
        if not layers or not isinstance(layers[-1], nn.Tanh):
            raise SB3RecordError(f"{where} does not end in Tanh; RecordRun reads SB3's "
                                 "MlpPolicy actors (Linear, activation, ..., Linear, Tanh)")
        layers = layers[:-1]
    linears = layers[0::2]
    activations = layers[1::2]
    names = {type(a).__name__ for a in activations}
    ok = (linears and all(isinstance(x, nn.Linear) for x in linears)
          and len(activations) == len(linears) - (0 if trailing else 1) and len(names) <= 1
          and names <= set(ACTIVATIONS))
    if not ok:
        raise SB3RecordError(f"{where} is {' -> '.join(type(m).__name__ for m in layers)}; "
                             "RecordRun reads SB3's MlpPolicy networks: Linear layers with one "
                             "ReLU or Tanh between them (net_arch and activation_fn may be "
                             "changed, not the layer types)")
    return linears, ACTIVATIONS[names.pop()] if names else "relu"


def flatten_only(extractor: Any, where: str) -> None:
    if type(extractor).__name__ != "FlattenExtractor":
        raise SB3RecordError(f"{where} uses the features extractor {type(extractor).__name__}; "
                             "RecordRun reads the default FlattenExtractor of MlpPolicy")


class DQNNets:
    """The DQN's ``q_net`` as the run stores it: ``w<i> [fan_in, fan_out]``, ``b<i>``."""

    def __init__(self, model: Any):
        q_net = model.q_net
        flatten_only(q_net.features_extractor, "the DQN's q_net")
        self.linears, self.activation = sequential(q_net.q_net, "the DQN's q_net")
        self.q_net = q_net
        self._views: dict[str, np.ndarray] = {}
        self._where: tuple[int, ...] = ()
        self.optimizer = model.policy.optimizer
        self.device = model.device

    @property
    def names(self) -> list[str]:
        return [f"{k}{i}" for i in range(len(self.linears)) for k in "wb"]

    @property
    def parameters(self) -> int:
        return sum(p.numel() for layer in self.linears for p in layer.parameters())

    def layers(self) -> list[list[int]]:
        return [[int(x.in_features), int(x.out_features)] for x in self.linears]

    def specs(self) -> dict[str, Any]:
        from agents.core.recorders import layer_specs

        n = len(self.linears)
        dims = ["input", *(f"hidden{k}" for k in range(n - 1)), "output"]
        return layer_specs("", self.layers(), dims, 1, lambda i: f"layer {i} weights",
                           lambda i: f"layer {i} bias")

    def arrays(self) -> dict[str, np.ndarray]:
        """The weights now, ``name -> [run, member, ...]``: on the CPU, views of the
        parameters (made again whenever a parameter's storage moved; the optimizer updates
        them in place), which the writer copies."""
        params = [p for layer in self.linears for p in (layer.weight, layer.bias)]
        where = tuple(p.data_ptr() for p in params)
        if where == self._where:
            return self._views
        out = {}
        with torch.no_grad():
            for i, layer in enumerate(self.linears):
                out[f"w{i}"] = layer.weight.detach().cpu().numpy().T[None, None]
                out[f"b{i}"] = layer.bias.detach().cpu().numpy()[None, None]
        if all(p.device.type == "cpu" for p in params):
            self._views, self._where = out, where
        return out

    def q_values(self, states: torch.Tensor) -> torch.Tensor:
        """Q of every action at ``states [P, S]`` -> ``[P, A]`` (SB3's own network)."""
        with torch.no_grad():
            return self.q_net(states)


class ActorCriticNets:
    """A TD3, DDPG or SAC model's actor and critics as the run stores them (kind
    ``actor-critics``).

    The actor's arrays are SB3's, transposed to ``[fan_in, fan_out]``. SB3's critics see the
    action scaled to [-1, 1]; the stored first critic layer takes it in the environment's units
    instead (the scaling folded into ``critic_w0``'s action rows and ``critic_b0``), so the
    ``actor-critics`` decision model evaluates ``Q_i(s, pi(s))`` with the action it reports.
    """

    def __init__(self, model: Any, algorithm: str):
        actor, critic = model.actor, model.critic
        flatten_only(actor.features_extractor, f"the {algorithm.upper()} actor")
        flatten_only(critic.features_extractor, f"the {algorithm.upper()} critic")
        if algorithm == "sac":
            if getattr(model, "use_sde", False):
                raise SB3RecordError("SAC with use_sde=True clips its mean before the tanh, "
                                     "which the actor-critics decision model cannot express: "
                                     "train with use_sde=False to record it")
            hidden, act = ([], "relu") if not list(actor.latent_pi) else sequential(
                actor.latent_pi, "the SAC actor's latent_pi", trailing=True)
            from torch import nn

            if not isinstance(actor.mu, nn.Linear):
                raise SB3RecordError("the SAC actor's mu is not a Linear layer; RecordRun "
                                     "reads SB3's MlpPolicy")
            self.actor_linears, self.actor_activation = [*hidden, actor.mu], act
        else:
            self.actor_linears, self.actor_activation = sequential(
                actor.mu, f"the {algorithm.upper()} actor", squash=True)
        self.critics = list(critic.q_networks)
        parsed = [sequential(q, f"the {algorithm.upper()} critic {i}")
                  for i, q in enumerate(self.critics)]
        self.critic_linears = [p[0] for p in parsed]
        activations = {p[1] for p in parsed}
        if len(activations) != 1:
            raise SB3RecordError("the critics use different activations; RecordRun reads "
                                 "SB3's MlpPolicy")
        self.critic_activation = activations.pop()
        self.actor, self.critic = actor, critic
        self.sac = algorithm == "sac"
        self.optimizer = critic.optimizer
        self.device = model.device
        space = model.action_space
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self.action_dim = len(self.low)
        # a = low + (u + 1) / 2 (high - low)  <=>  u = scale * a - offset
        self.scale = 2.0 / (self.high - self.low)
        self.offset = (self.high + self.low) / (self.high - self.low)

    @property
    def members(self) -> int:
        return len(self.critics)

    @property
    def actor_names(self) -> list[str]:
        return [f"actor_{k}{i}" for i in range(len(self.actor_linears)) for k in "wb"]

    @property
    def critic_names(self) -> list[str]:
        return [f"critic_{k}{i}" for i in range(len(self.critic_linears[0])) for k in "wb"]

    @property
    def names(self) -> list[str]:
        return self.actor_names + self.critic_names

    @property
    def parameters(self) -> int:
        layers = [*self.actor_linears, *(x for c in self.critic_linears for x in c)]
        return sum(p.numel() for layer in layers for p in layer.parameters())

    @staticmethod
    def _layers(linears: list) -> list[list[int]]:
        return [[int(x.in_features), int(x.out_features)] for x in linears]

    def specs(self) -> dict[str, Any]:
        from agents.core.recorders import layer_specs

        n = len(self.actor_linears)
        dims = ["observation", *(f"actor_hidden{k}" for k in range(n - 1)), "action_dim"]
        out = layer_specs("actor_", self._layers(self.actor_linears), dims, None,
                          lambda i: f"actor layer {i} weights", lambda i: f"actor layer {i} bias")
        n = len(self.critic_linears[0])
        dims = ["critic_input0", *(f"critic_hidden{k}" for k in range(n - 1)), "critic_output"]

        def what(i: int) -> str:
            return " (action rows in the environment's units)" if i == 0 else ""

        out.update(layer_specs("critic_", self._layers(self.critic_linears[0]), dims,
                               self.members, lambda i: f"critic layer {i} weights{what(i)}",
                               lambda i: f"critic layer {i} bias{what(i)}"))
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The weights now, ``name -> [run, (member,) ...]``."""
        out = {}
        with torch.no_grad():
            for i, layer in enumerate(self.actor_linears):
                out[f"actor_w{i}"] = layer.weight.detach().cpu().numpy().T[None]
                out[f"actor_b{i}"] = layer.bias.detach().cpu().numpy()[None]
            for i in range(len(self.critic_linears[0])):
                w = np.stack([c[i].weight.detach().cpu().numpy().T for c in self.critic_linears])
                b = np.stack([c[i].bias.detach().cpu().numpy() for c in self.critic_linears])
                if i == 0:  # fold SB3's action scaling into the first layer
                    a = self.action_dim
                    rows = w[:, -a:, :]
                    b = (b - np.einsum("a,mah->mh", self.offset, rows)).astype(np.float32)
                    w = w.copy()
                    w[:, -a:, :] = rows * self.scale.astype(np.float32)[None, :, None]
                out[f"critic_w{i}"] = w[None]
                out[f"critic_b{i}"] = b[None]
        return out

    def decision_model(self) -> dict[str, Any]:
        """run.json ``decision_model`` (kind ``actor-critics``)."""
        combine = "median" if self.members == 2 else "mean"
        return {
            "kind": "actor-critics",
            "actor": {"layers": self._layers(self.actor_linears),
                      "activation": self.actor_activation, "output": "tanh",
                      "parameters": self.actor_names, "action_low": self.low.tolist(),
                      "action_high": self.high.tolist()},
            "critic": {"layers": self._layers(self.critic_linears[0]),
                       "activation": self.critic_activation, "action_layer": 0,
                       "parameters": self.critic_names,
                       "action_units": "environment (SB3's [-1, 1] scaling folded into "
                                       "critic_w0 and critic_b0)"},
            "combine": combine, "shared": self.actor_names, "parameters": self.names,
            "output": "q"}

    def record(self, states: torch.Tensor) -> dict[str, np.ndarray]:
        """The actor's deterministic action (environment units) ``action [1, A, P]`` and each
        critic's ``Q_i(s, pi(s))`` ``critic_q [1, M, P]`` at ``states [P, S]``, by SB3's own
        networks."""
        with torch.no_grad():
            u = self.actor(states, deterministic=True) if self.sac else self.actor(states)
            q = torch.cat(self.critic(states, u), dim=1)  # [P, M]
        low = torch.as_tensor(self.low, dtype=u.dtype, device=u.device)
        high = torch.as_tensor(self.high, dtype=u.dtype, device=u.device)
        action = low + 0.5 * (u + 1.0) * (high - low)
        return {"action": action.T[None].cpu().numpy(), "critic_q": q.T[None].cpu().numpy()}
