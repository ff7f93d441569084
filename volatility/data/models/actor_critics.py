"""The ``actor-critics`` decision model: one actor pi(s), a crowd of critics Q_i(s, a) (box
actions).

DDPG, and Stable-Baselines3's TD3 and SAC recordings, all write it; runs written before it had
this name say ``"kind": "ddpg"``, read as the same model (:data:`volatility.data.models.ALIASES`).

``run.json`` ``decision_model`` (``docs/run-format.md``)::

    {"kind": "actor-critics",
     "actor": {"layers": [[24, 400], [400, 300], [300, 4]], "activation": "relu",
               "output": "tanh", "parameters": ["actor_w0", ..., "actor_b2"],
               "action_low": [-1, ...], "action_high": [1, ...]},
     "critic": {"layers": [[24, 400], [404, 300], [300, 1]], "activation": "relu",
                "action_layer": 1, "parameters": ["critic_w0", ..., "critic_b2"]},
     "combine": "mean", "shared": [the actor's parameters], "parameters": [actor, critic],
     "output": "q"}

The actor (``shared``: no ``member`` dimension in ``checkpoints.zarr``) evaluates
``h = act(h @ w_k + b_k)`` per layer but the last, ``u = tanh(h @ w + b)`` and
``action = low + (u + 1) / 2 * (high - low)``. Critic ``i``: ``h = act(h @ w_k[i] + b_k[i])``,
the action joining the input of layer ``action_layer`` (``cat([h, action], -1)``; 0: the state
input), and a linear last layer giving one Q. The crowd's value of a state is
``combine_i Q_i(s, pi(s))`` (mean or median over critics).

Evaluation is batched: a chunk of updates' actors in one batched matmul per layer, every
critic of every update in one more (``[U*M]`` networks stacked), the action's part of the
action layer a separate product (``cat([h, a]) @ w = h @ w[:H] + a @ w[H:]``, so the action is
never copied per critic); states and updates go in blocks of at most :data:`BLOCK_FLOATS`
intermediates. Never a Python loop over critics or states.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.core.declaration import COMBINES
from agents.core.nets import ACTIVATIONS
from volatility.data.models import DecisionModel, Networks, register
from volatility.data.records import check_declared

__all__ = ["ActorCriticsModel", "ActorCriticsNetworks", "BLOCK_FLOATS", "COMBINES"]

BLOCK_FLOATS = 1 << 23
"""The most float32 intermediates (32 MiB) one block of updates x critics x states holds on its
widest layer: blocks bound the memory of a large grid whatever its size."""

_OUTPUTS = {"tanh": torch.tanh, "identity": ACTIVATIONS["identity"]}


def _layers(spec: Any) -> tuple[tuple[int, int], ...]:
    return tuple((int(a), int(b)) for a, b in spec)


@register("actor-critics")
class ActorCriticsModel(DecisionModel):
    """A run's actor and critics (``decision_model`` of kind ``actor-critics``), checked, ready to
    evaluate the actor's action and every critic's Q(s, pi(s)) at states."""

    space = "box"

    def __init__(self, *, actor_layers: Sequence[tuple[int, int]],
                 critic_layers: Sequence[tuple[int, int]], actor_parameters: Sequence[str],
                 critic_parameters: Sequence[str], action_low: Sequence[float],
                 action_high: Sequence[float], actor_activation: str = "relu",
                 actor_output: str = "tanh", critic_activation: str = "relu",
                 action_layer: int = 1, combine: str = "mean",
                 state_variables: Sequence[str] = (), action_names: Sequence[str] = ()):
        self.actor_layers = _layers(actor_layers)
        self.critic_layers = _layers(critic_layers)
        self.actor_parameters = tuple(actor_parameters)
        self.critic_parameters = tuple(critic_parameters)
        self.action_low = tuple(float(v) for v in action_low)
        self.action_high = tuple(float(v) for v in action_high)
        self.actor_activation = actor_activation
        self.actor_output = actor_output
        self.critic_activation = critic_activation
        self.action_layer = int(action_layer)
        self.combine = combine
        self.state_variables = tuple(state_variables)
        dim = len(self.action_low)
        self.action_names = tuple(action_names) or tuple(f"a{i}" for i in range(dim))
        self.shared = self.actor_parameters

    @property
    def parameters(self) -> tuple[str, ...]:  # type: ignore[override]
        """The checkpoint arrays, in order: the actor's, then the critics'."""
        return self.actor_parameters + self.critic_parameters

    @property
    def action_dim(self) -> int:
        return len(self.action_low)

    def hidden_width(self) -> int:
        """The widest hidden layer of the actor and the critics."""
        return max(b for _, b in (*self.actor_layers[:-1], *self.critic_layers[:-1]))

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path | str) -> ActorCriticsModel:
        """Parse and check a version-2 run.json's ``decision_model`` by the writer's checker
        (:func:`volatility.data.records.check_declared`); raise :class:`RunError` naming the
        problem."""
        check_declared(meta, where)  # the writer's checks (agents.core.declaration)
        net, space = meta["decision_model"], meta["action_space"]
        state_variables = [v["name"] for v in (meta.get("task") or {}).get("state", [])]
        actor, critic = dict(net["actor"]), dict(net["critic"])
        actor_layers, critic_layers = _layers(actor["layers"]), _layers(critic["layers"])
        actor_names = [str(n) for n in actor["parameters"]]
        critic_names = [str(n) for n in critic["parameters"]]
        low = [float(v) for v in actor.get("action_low", space["low"])]
        high = [float(v) for v in actor.get("action_high", space["high"])]
        action_layer = int(critic.get("action_layer", 1))
        combine = net.get("combine", "mean")
        n_action = len(low)
        names = space.get("names") or ()
        return cls(actor_layers=actor_layers, critic_layers=critic_layers,
                   actor_parameters=actor_names, critic_parameters=critic_names,
                   action_low=low, action_high=high,
                   actor_activation=actor.get("activation", "relu"),
                   actor_output=actor.get("output", "tanh"),
                   critic_activation=critic.get("activation", "relu"),
                   action_layer=action_layer, combine=combine,
                   state_variables=state_variables,
                   action_names=[str(n) for n in names] if len(names) == n_action else ())

    # -- evaluation ----------------------------------------------------------------------------

    def _split(self, params: Sequence[torch.Tensor]):
        n = len(self.actor_parameters)
        actor, critic = list(params[:n]), list(params[n:])
        return ([(actor[2 * k], actor[2 * k + 1]) for k in range(len(self.actor_layers))],
                [(critic[2 * k], critic[2 * k + 1]) for k in range(len(self.critic_layers))])

    def actor_forward(self, layers: Sequence[tuple[torch.Tensor, torch.Tensor]],
                      states: torch.Tensor) -> torch.Tensor:
        """The actions of ``U`` actors (``[(w [U, in, out], b [U, out]), ...]``) at states
        ``[P, S]`` -> ``[U, P, action_dim]`` float32, within the action bounds. One actor as
        stored (``w [in, out]``, ``b [out]``) -> ``[P, action_dim]``, a 2-D ``addmm`` per layer
        as the learner acts, so a rollout re-simulates the learner's actions bit for bit."""
        act = ACTIVATIONS[self.actor_activation]
        x = states.to(torch.float32)
        for k, (w, b) in enumerate(layers):
            z = torch.addmm(b, x, w) if w.ndim == 2 else \
                torch.matmul(x, w) + b.unsqueeze(-2)  # [P, in] @ [U, in, out] -> [U, P, out]
            x = act(z) if k < len(layers) - 1 else _OUTPUTS[self.actor_output](z)
        low = torch.tensor(self.action_low, dtype=torch.float32, device=x.device)
        high = torch.tensor(self.action_high, dtype=torch.float32, device=x.device)
        if self.actor_output == "tanh":
            return low + (x + 1) * 0.5 * (high - low)
        return x

    def critic_forward(self, layers: Sequence[tuple[torch.Tensor, torch.Tensor]],
                       states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q of ``U x M`` critics (``[(w [U, M, in, out], b [U, M, out]), ...]``) at states
        ``[P, S]`` and the actions ``[U, P, action_dim]`` of each update -> ``[U, M, P]``."""
        act = ACTIVATIONS[self.critic_activation]
        n_updates, members = layers[0][0].shape[:2]
        n_action = actions.shape[-1]
        x = states.to(torch.float32)
        a = actions.unsqueeze(1)  # [U, 1, P, A]: broadcast over the critics, never copied
        for k, (w, b) in enumerate(layers):
            bias = b.unsqueeze(-2)  # [U, M, 1, out]
            if k == self.action_layer:
                w_h, w_a = w[..., :-n_action, :], w[..., -n_action:, :]
                z = torch.matmul(a, w_a) + bias  # [U, M, P, out]
                if k == 0:
                    z = z + torch.matmul(x, w_h)
                else:  # x [U*M, P, in]
                    z = torch.baddbmm(z.reshape(n_updates * members, *z.shape[2:]), x,
                                      w_h.reshape(n_updates * members, *w_h.shape[2:]))
            elif k == 0:
                z = torch.matmul(x, w) + bias  # [P, S] @ [U, M, S, out]
            else:
                z = torch.baddbmm(bias.reshape(n_updates * members, 1, -1), x,
                                  w.reshape(n_updates * members, *w.shape[2:]))
            z = z.reshape(n_updates * members, -1, z.shape[-1])
            x = act(z) if k < len(layers) - 1 else z
        return x.view(n_updates, members, -1)

    def policy_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's action and every critic's Q(s, pi(s)) for a chunk of updates.

        ``params`` as :meth:`volatility.data.runs.Run.parameters` ``(broadcast=False)`` gives
        them (the actor ``[U, ...]``, the critics ``[U, M, ...]``), ``states [P, S]`` ->
        ``(action [U, action_dim, P], q [U, M, P])`` float32 on the states' device, in blocks
        of updates and states (:data:`BLOCK_FLOATS`). Denormal floats are flushed to zero
        meanwhile: a trained critic's decayed weights are denormal, and arithmetic on them is
        several times slower (``docs/analysis.md``).
        """
        torch.set_flush_denormal(True)
        try:
            return self._policy_values(params, states)
        finally:
            torch.set_flush_denormal(False)

    def _policy_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        actor, critic = self._split(params)
        n_updates, members = critic[0][0].shape[:2]
        n_states = states.shape[0]
        states = states.to(torch.float32)
        widest = max(b for _, b in (*self.actor_layers, *self.critic_layers))
        per_pair = 2 * widest * (members + 1)  # floats per (update, state), temporaries too
        block_u = max(1, min(n_updates, BLOCK_FLOATS // (per_pair * min(n_states, 256))))
        block_p = max(1, BLOCK_FLOATS // (per_pair * block_u))
        action = torch.empty(n_updates, self.action_dim, n_states, device=states.device)
        q = torch.empty(n_updates, members, n_states, device=states.device)
        with torch.no_grad():
            for u0 in range(0, n_updates, block_u):
                u = slice(u0, min(u0 + block_u, n_updates))
                a_layers = [(w[u], b[u]) for w, b in actor]
                c_layers = [(w[u], b[u]) for w, b in critic]
                for p0 in range(0, n_states, block_p):
                    p = slice(p0, min(p0 + block_p, n_states))
                    a = self.actor_forward(a_layers, states[p])  # [u, p, A]
                    q[u, :, p] = self.critic_forward(c_layers, states[p], a)
                    action[u, :, p] = a.transpose(1, 2)
        return action, q

    def combined(self, q: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """The crowd's value ``combine_i Q_i`` along the critics' dimension ``dim`` of ``q``
        (the median: the lower middle value for an even crowd, as ``torch.median``)."""
        return q.mean(dim) if self.combine == "mean" else q.median(dim).values

    def update_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> torch.Tensor:
        """Every critic's Q(s, pi(s)) for a chunk of updates -> ``[U, M, 1, P]`` (one
        "action": the actor's); :meth:`policy_values` gives the actions too."""
        return self.policy_values(params, states)[1].unsqueeze(2)

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """``N`` networks (every array ``[N, ...]``: the actor repeated per critic) at states
        ``[P, S]`` -> Q(s, pi(s)) ``[N, 1, P]``."""
        n = len(self.actor_parameters)
        stacked = [p if i < n else p.unsqueeze(1) for i, p in enumerate(params)]
        return self.policy_values(stacked, states)[1].reshape(-1, 1, states.shape[0])

    def networks(self, params: Sequence[torch.Tensor], update: int = -1,
                 step: int = -1) -> ActorCriticsNetworks:
        """One update's actor (as stored) and critics (``[M, ...]``)."""
        return ActorCriticsNetworks(self, params, update, step)


class ActorCriticsNetworks(Networks):
    """One checkpoint's actor and critics: ``net.act(states) -> action [..., action_dim]``,
    ``net(states) -> Q_i(s, pi(s)) [member, ...]``, ``net.value(states)`` the crowd's combined
    value. States ``[..., S]``; NumPy in gives NumPy out; :attr:`members` counts the critics."""

    def evaluate(self, x: Any) -> tuple[Any, Any]:
        """``(action [..., action_dim], q [member, ...])`` at states ``x [..., S]``."""
        as_numpy = not isinstance(x, torch.Tensor)
        t = torch.as_tensor(np.asarray(x, dtype=np.float32) if as_numpy else x)
        n_state = len(self.model.state_variables)
        if t.ndim < 1 or t.shape[-1] != n_state:
            raise ValueError(f"give states [..., {n_state}], got {tuple(t.shape)}")
        batch = t.shape[:-1]
        action, q = self.model.policy_values([p[None] for p in self.params],
                                             t.reshape(-1, n_state))
        action = action[0].T.reshape(*batch, -1)
        q = q[0].reshape(q.shape[1], *batch)
        return (action.numpy(), q.numpy()) if as_numpy else (action, q)

    def act(self, x: Any) -> Any:
        """The actor's action at states ``x [..., S]`` -> ``[..., action_dim]``."""
        return self.evaluate(x)[0]

    def __call__(self, x: Any) -> Any:
        """Every critic's Q(s, pi(s)) at states ``x [..., S]`` -> ``[member, ...]``."""
        return self.evaluate(x)[1]

    def value(self, x: Any) -> Any:
        """The crowd's value ``combine_i Q_i(s, pi(s))`` at states ``x [..., S]``."""
        q = self(x)
        combined = self.model.combined(torch.as_tensor(q), 0)
        return combined.numpy() if isinstance(q, np.ndarray) else combined

    def _shape(self) -> str:
        return f"actor={[list(x) for x in self.model.actor_layers]}"
