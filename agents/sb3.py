"""Record a Stable-Baselines3 training in the run format, so ``volatility`` can analyse it.

:class:`RecordRun` is an SB3 callback (``stable_baselines3`` is imported only when it is first
asked for: ``pip install -e ".[sb3]"``). Given to ``learn``, it writes one run directory in run
format 2 (``docs/run-format.md``; ``docs/sb3.md`` is the user's page)::

    from stable_baselines3 import DQN
    from agents.sb3 import RecordRun

    model = DQN("MlpPolicy", "CartPole-v1", seed=0)
    model.learn(20_000, callback=RecordRun("runs/sb3"))
    # runs/sb3/cartpole-v1-sb3-dqn-e1-s0/ ; then: volatility analyze runs/sb3 --window all

What it records, for any gymnasium environment with a 1-D Box observation, trained with one
environment (``n_envs == 1``) and without ``VecNormalize``:

* **DQN** (Discrete actions): the ``q_net`` (SB3's ``QNetwork``: Flatten -> Linear/ReLU ... ->
  Linear) as decision model kind ``mlp`` (activation ``relu`` or ``tanh``, the state alone in,
  one Q per action out). With ``weights="every"`` its weights after *every* gradient step;
  with ``weights="probe"`` each gradient step's greedy action (and, with ``record_q``, its
  Q-values as float16) on a probe grid of states, and the full weights every
  ``checkpoint_every`` gradient steps and at every flush. ``weights="auto"`` (the default) is
  ``every`` while the network has at most :data:`AUTO_MAX_PARAMETERS` parameters (SB3's default
  64-64 network on CartPole-v1: 4 610), else ``probe``.
* **TD3, SAC, DDPG** (Box actions): the actor and every critic as decision model kind ``ddpg``;
  after every gradient step the actor's deterministic action and each critic's
  ``Q_i(s, pi(s))`` on a probe set of ``probe_size`` states visited before the first update,
  and the full weights every ``checkpoint_every`` gradient steps and at every flush (every step
  with ``weights="every"``, or ``"auto"`` and at most :data:`AUTO_MAX_PARAMETERS` parameters).

Gradient steps are detected exactly: an optimizer step hook on the DQN's optimizer (the
``q_net`` is recorded right after each ``step()``), on the critics' optimizer for the
actor-critics (their record of gradient step ``k`` is taken when step ``k + 1`` starts or the
``train`` call returns, so the actor's and the targets' updates of step ``k`` are in it); the
count is checked against SB3's ``_n_updates`` after every ``train`` call. Update 0 holds the
initial weights. Every transition is kept (``replay.zarr``, with ``terminated``), one training
record per episode and one evaluation every ``evaluation_every`` training steps: the
deterministic policy for ``evaluation_steps`` steps on a fresh environment reset with a seed
derived from the run's seed (stored as ``env_seed``); ``solved`` when the return reaches the
environment's ``spec.reward_threshold`` or ``solved_threshold``. On the swing-up
(``agents:CartPoleSwingUp-v0``) the task is :class:`~agents.tasks.swingup.SwingUpTask` and the
evaluation is the house's: the greedy policy for 2000 steps from the pole hanging down, every
1000 training steps, solved at 1800.

The run is created when the first gradient step starts (the probe set and, for an environment
without a known grid, the default grid come from the states visited by then) and flushed every
``flush_every`` training steps (or once :data:`FLUSH_BYTES` of weights are buffered) and at the
end, through the run store's crash-safe flushes (:class:`agents.core.store.RunGroupWriter`,
what :class:`~agents.core.store.RunWriter` uses): a process killed at any moment leaves the run
readable up to its last flush. A flush runs in a thread of its own while training goes on (the
next one waits for it; the last one, at the end of ``learn``, is waited for), so a free core
takes the compression. The run directory is locked from the start of ``learn`` to its end.
The recording draws no random numbers from the training's generators, so a run trains the same
with and without it.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

__all__ = ["RecordRun", "SB3RecordError", "check_spaces", "algorithm_of", "run_name",  # noqa: F822
           "AUTO_MAX_PARAMETERS", "CHECKPOINT_EVERY", "PROBE_POINTS", "PROBE_SIZE",
           "FLUSH_EVERY", "EVALUATION_EVERY", "SWINGUP_EVALUATION_EVERY", "ALGORITHMS",
           "INSTALL"]

AUTO_MAX_PARAMETERS = 20_000
"""``weights="auto"`` keeps the weights of every gradient step while the recorded networks
have at most this many parameters (80 kB a row as float32; 10 000 gradient steps: 800 MB before
compression), else decision records and the weights every ``checkpoint_every`` steps."""
CHECKPOINT_EVERY = 1000
"""Gradient steps between full weights where decision records are kept (and at every flush)."""
PROBE_POINTS = 32
"""Points per axis of a DQN's probe grid (32 x 32 = 1024 states), which is then the run's
default analysis grid."""
PROBE_SIZE = 128
"""States of an actor-critic's probe set, drawn from those visited before the first update."""
CHUNK_BYTES = 4 << 20
"""The size a chunk of the stores aims at (the largest array's rows in 4 MiB: 256 rows of the
64-64 CartPole network, 4 of TD3's 400-300 critics): zarr's cost is mostly per chunk."""
FLUSH_EVERY = 10_000
"""Training steps between flushes (at most)."""
FLUSH_BYTES = 16 << 20
"""A flush is also made once about this many bytes of weights are buffered (with the weights
of every gradient step: after a whole number of chunks, 768 gradient steps of the 64-64
CartPole network): it bounds the memory, and keeps the writer's buffers below the size glibc
serves by ``mmap``, whose fresh pages cost a page fault each (on a virtual machine, 10k faults
were 0.5 s a flush)."""
EVALUATION_EVERY = 5_000
"""Training steps between evaluations (the swing-up: :data:`SWINGUP_EVALUATION_EVERY`)."""
SWINGUP_EVALUATION_EVERY = 1000
"""The house swing-up learner evaluates after every 1000-step episode."""
SEED_SALT = 13
"""Keys the recorder's own random streams (the probe draw, the evaluation seeds)."""
ALGORITHMS = ("dqn", "td3", "sac", "ddpg")
"""The SB3 algorithms recorded (run.json ``algorithm``: ``sb3-<name>``)."""
INSTALL = 'pip install -e ".[sb3]"'
SWINGUP_IDS = ("CartPoleSwingUp-v0", "agents:CartPoleSwingUp-v0")
_ACTIVATIONS = {"ReLU": "relu", "Tanh": "tanh"}


class SB3RecordError(ValueError):
    """The model or its environment cannot be recorded (a one-line message naming the problem
    and the fix)."""


# --- what can be recorded ---------------------------------------------------------------------


def algorithm_of(model: Any) -> str:
    """``"dqn"``, ``"td3"``, ``"sac"`` or ``"ddpg"`` for an SB3 model; SB3RecordError for
    another algorithm."""
    from stable_baselines3 import DDPG, DQN, SAC, TD3

    for cls, name in ((DQN, "dqn"), (DDPG, "ddpg"), (TD3, "td3"), (SAC, "sac")):
        if isinstance(model, cls):
            return name
    raise SB3RecordError(f"RecordRun records DQN, TD3, SAC and DDPG models; got "
                         f"{type(model).__name__}: train one of those")


def check_spaces(algorithm: str, observation_space: Any, action_space: Any,
                 env_id: str = "the environment") -> None:
    """SB3RecordError (one line) unless ``algorithm`` (``dqn``, ``td3``, ``sac``, ``ddpg``)
    can be recorded on these gymnasium spaces: a 1-D Box observation of at least two variables
    (the analysis maps two of them), Discrete actions for DQN and 1-D Box actions with finite
    bounds for the actor-critics."""
    from gymnasium import spaces

    if algorithm not in ALGORITHMS:
        raise SB3RecordError(f"unknown algorithm {algorithm!r}; RecordRun records "
                             f"{', '.join(ALGORITHMS)}")
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise SB3RecordError(f"{env_id} observes {observation_space}; RecordRun needs a 1-D "
                             "Box observation (a vector of numbers): wrap the environment so "
                             "that it observes one (e.g. gymnasium's FlattenObservation)")
    if observation_space.shape[0] < 2:
        raise SB3RecordError(f"{env_id} observes a single number; the analysis maps decisions "
                             "over two observation variables, so RecordRun needs at least two")
    if algorithm == "dqn":
        if not isinstance(action_space, spaces.Discrete):
            raise SB3RecordError(f"{env_id} has {type(action_space).__name__} actions; the DQN "
                                 "recorder needs Discrete actions: record TD3, SAC or DDPG on "
                                 "continuous (Box) actions")
        if int(action_space.n) > 127:
            raise SB3RecordError(f"{env_id} has {int(action_space.n)} actions; a run keeps an "
                                 "action index in an int8, so at most 127")
        return
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
        raise SB3RecordError(f"{env_id} has {type(action_space).__name__} actions; the "
                             f"{algorithm.upper()} recorder needs 1-D Box actions: record DQN "
                             "on Discrete actions")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise SB3RecordError(f"{env_id}'s actions {action_space} need finite bounds (the "
                             "actor's tanh spans them)")


def _sequential(module: Any, where: str, *, squash: bool = False,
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
          and names <= set(_ACTIVATIONS))
    if not ok:
        raise SB3RecordError(f"{where} is {' -> '.join(type(m).__name__ for m in layers)}; "
                             "RecordRun reads SB3's MlpPolicy networks: Linear layers with one "
                             "ReLU or Tanh between them (net_arch and activation_fn may be "
                             "changed, not the layer types)")
    return linears, _ACTIVATIONS[names.pop()] if names else "relu"


def _flatten_only(extractor: Any, where: str) -> None:
    if type(extractor).__name__ != "FlattenExtractor":
        raise SB3RecordError(f"{where} uses the features extractor {type(extractor).__name__}; "
                             "RecordRun reads the default FlattenExtractor of MlpPolicy")


def run_name(task_slug: str, algorithm: str, members: int, seed: int) -> str:
    """The default run name: ``<task>-sb3-<algorithm>-e<members>-s<seed>``, e.g.
    ``cartpole-v1-sb3-dqn-e1-s0``, ``swingup-sb3-dqn-e1-s3``, ``pendulum-v1-sb3-td3-e2-s0``."""
    return f"{task_slug}-sb3-{algorithm}-e{members}-s{seed}"


def _jsonable(value: Any) -> Any:
    """``value`` as JSON can hold it: numbers, strings, lists and dicts as they are; classes
    and functions by their qualified name; anything else by its ``repr``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else repr(float(value))
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, type) or callable(value):
        name = getattr(value, "__qualname__", None) or type(value).__qualname__
        return f"{getattr(value, '__module__', '')}.{name}".lstrip(".")
    return repr(value)


_HYPERPARAMETERS = ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau",
                    "gamma", "gradient_steps", "target_update_interval", "exploration_fraction",
                    "exploration_initial_eps", "exploration_final_eps", "max_grad_norm",
                    "policy_delay", "target_policy_noise", "target_noise_clip", "ent_coef",
                    "target_entropy", "use_sde", "n_steps", "optimize_memory_usage")


def _chunk_rows(specs: dict[str, Any]) -> int:
    """Rows per zarr chunk: about :data:`CHUNK_BYTES` of the largest array (at most 1000
    rows, at least 1), so a flush writes few chunk files."""
    largest = max(int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize for s in specs.values())
    return int(max(1, min(1000, CHUNK_BYTES // max(largest, 1))))


def _derived_seed(*keys: int) -> int:
    """A 32-bit seed from ``keys`` (numpy's SeedSequence)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


# --- the networks -----------------------------------------------------------------------------


class _DQNNets:
    """The DQN's ``q_net`` as the run stores it: ``w<i> [fan_in, fan_out]``, ``b<i>``."""

    def __init__(self, model: Any):
        q_net = model.q_net
        _flatten_only(q_net.features_extractor, "the DQN's q_net")
        self.linears, self.activation = _sequential(q_net.q_net, "the DQN's q_net")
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
        from agents.core.store import ArraySpec

        n = len(self.linears)
        dims = ["input", *(f"hidden{k}" for k in range(n - 1)), "output"]
        out = {}
        for i, (fan_in, fan_out) in enumerate(self.layers()):
            out[f"w{i}"] = ArraySpec(("update", "member", dims[i], dims[i + 1]),
                                     (1, fan_in, fan_out), "float32", f"layer {i} weights")
            out[f"b{i}"] = ArraySpec(("update", "member", dims[i + 1]), (1, fan_out), "float32",
                                     f"layer {i} bias")
        return out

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


class _ActorCriticNets:
    """A TD3, DDPG or SAC model's actor and critics as the run stores them (kind ``ddpg``).

    The actor's arrays are SB3's, transposed to ``[fan_in, fan_out]``. SB3's critics see the
    action scaled to [-1, 1]; the stored first critic layer takes it in the environment's units
    instead (the scaling folded into ``critic_w0``'s action rows and ``critic_b0``), so the
    ``ddpg`` decision model evaluates ``Q_i(s, pi(s))`` with the action it reports.
    """

    def __init__(self, model: Any, algorithm: str):
        actor, critic = model.actor, model.critic
        _flatten_only(actor.features_extractor, f"the {algorithm.upper()} actor")
        _flatten_only(critic.features_extractor, f"the {algorithm.upper()} critic")
        if algorithm == "sac":
            if getattr(model, "use_sde", False):
                raise SB3RecordError("SAC with use_sde=True clips its mean before the tanh, "
                                     "which the ddpg decision model cannot express: train "
                                     "with use_sde=False to record it")
            hidden, act = ([], "relu") if not list(actor.latent_pi) else _sequential(
                actor.latent_pi, "the SAC actor's latent_pi", trailing=True)
            from torch import nn

            if not isinstance(actor.mu, nn.Linear):
                raise SB3RecordError("the SAC actor's mu is not a Linear layer; RecordRun "
                                     "reads SB3's MlpPolicy")
            self.actor_linears, self.actor_activation = [*hidden, actor.mu], act
        else:
            self.actor_linears, self.actor_activation = _sequential(
                actor.mu, f"the {algorithm.upper()} actor", squash=True)
        self.critics = list(critic.q_networks)
        parsed = [_sequential(q, f"the {algorithm.upper()} critic {i}")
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
        from agents.core.store import ArraySpec

        out = {}
        n = len(self.actor_linears)
        dims = ["observation", *(f"actor_hidden{k}" for k in range(n - 1)), "action_dim"]
        for i, (fan_in, fan_out) in enumerate(self._layers(self.actor_linears)):
            out[f"actor_w{i}"] = ArraySpec(("update", dims[i], dims[i + 1]), (fan_in, fan_out),
                                           "float32", f"actor layer {i} weights")
            out[f"actor_b{i}"] = ArraySpec(("update", dims[i + 1]), (fan_out,), "float32",
                                           f"actor layer {i} bias")
        n = len(self.critic_linears[0])
        dims = ["critic_input0", *(f"critic_hidden{k}" for k in range(n - 1)), "critic_output"]
        m = self.members
        for i, (fan_in, fan_out) in enumerate(self._layers(self.critic_linears[0])):
            what = " (action rows in the environment's units)" if i == 0 else ""
            out[f"critic_w{i}"] = ArraySpec(("update", "member", dims[i], dims[i + 1]),
                                            (m, fan_in, fan_out), "float32",
                                            f"critic layer {i} weights{what}")
            out[f"critic_b{i}"] = ArraySpec(("update", "member", dims[i + 1]), (m, fan_out),
                                            "float32", f"critic layer {i} bias{what}")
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
        """run.json ``decision_model`` (kind ``ddpg``)."""
        combine = "median" if self.members == 2 else "mean"
        return {
            "kind": "ddpg",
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


# --- the callback -----------------------------------------------------------------------------


class _Recording:
    """The recorder's logic; :class:`RecordRun` is it as an SB3 ``BaseCallback``."""

    def __init__(self, out: str | Path = "runs/sb3", *, name: str | None = None,
                 weights: str = "auto", probe: Any = None, probe_points: int = PROBE_POINTS,
                 probe_size: int = PROBE_SIZE, record_q: bool = False,
                 checkpoint_every: int = CHECKPOINT_EVERY, evaluation_every: int | None = None,
                 evaluation_steps: int | None = None, solved_threshold: float | None = None,
                 flush_every: int = FLUSH_EVERY, seed: int | None = None, force: bool = False,
                 verbose: int = 0):
        super().__init__(verbose=verbose)
        if weights not in ("auto", "every", "probe"):
            raise SB3RecordError(f"weights={weights!r}: give 'auto', 'every' (the weights after "
                                 "every gradient step) or 'probe' (decision records on a probe "
                                 "set, the weights every checkpoint_every steps)")
        for label, value, least in (("probe_points", probe_points, 2), ("probe_size", probe_size,
                                    1), ("checkpoint_every", checkpoint_every, 1),
                                    ("flush_every", flush_every, 1)):
            if not isinstance(value, (int, np.integer)) or value < least:
                raise SB3RecordError(f"{label} must be an integer >= {least}, got {value!r}")
        if evaluation_every is not None and (not isinstance(evaluation_every, int)
                                             or evaluation_every < 0):
            raise SB3RecordError(f"evaluation_every must be an integer >= 0 (0: no "
                                 f"evaluations), got {evaluation_every!r}")
        if evaluation_steps is not None and evaluation_steps < 1:
            raise SB3RecordError(f"evaluation_steps must be >= 1, got {evaluation_steps}")
        self.out = Path(out)
        self.run_name = name
        self.weights = weights
        self.probe = None if probe is None else np.asarray(probe, dtype=np.float32)
        if self.probe is not None and (self.probe.ndim != 2 or not len(self.probe)):
            raise SB3RecordError(f"probe must be an array of states [P, observation size], "
                                 f"got shape {list(self.probe.shape)}")
        self.probe_points = int(probe_points)
        self.probe_size = int(probe_size)
        self.record_q = bool(record_q)
        self.checkpoint_every = int(checkpoint_every)
        self.evaluation_every = evaluation_every
        self.evaluation_steps = evaluation_steps
        self.solved_threshold = solved_threshold
        self.flush_every = int(flush_every)
        self.seed = seed
        self.force = bool(force)
        self.path: Path | None = None
        """The run directory (known once ``learn`` has started)."""
        self._lock: contextlib.ExitStack | None = None
        self._group = None
        self._flusher: threading.Thread | None = None
        self._flush_error: BaseException | None = None
        self._used = False
        self._closed = False
        self._hooks: list = []

    # -- setting up (at the start of learn) ----------------------------------------------------

    def _init_callback(self) -> None:
        from agents.core.store import RunStoreError, read_run_json, run_contents

        if self._used:
            raise SB3RecordError("a RecordRun records one learn() call; give the next learn() "
                                 "a new RecordRun (with another name)")
        self._used = True
        model = self.model
        self.algorithm = algorithm_of(model)
        env = model.get_env()
        if env is None or env.num_envs != 1:
            raise SB3RecordError(f"RecordRun records one environment's transitions in order; "
                                 f"this model trains on {getattr(env, 'num_envs', 0)}: train "
                                 "with a single environment (n_envs=1)")
        if getattr(model, "_vec_normalize_env", None) is not None:
            raise SB3RecordError("the model's observations are normalised by VecNormalize, "
                                 "which the run format's decision models cannot express: "
                                 "train without VecNormalize to record it")
        spec = env.get_attr("spec")[0]
        if spec is None:
            raise SB3RecordError("the environment has no gymnasium spec (it was not made by "
                                 "gymnasium.make), so volatility could not make it again: "
                                 "register it and make it with gymnasium.make")
        check_spaces(self.algorithm, model.observation_space, model.action_space, spec.id)
        self.task = self._task(spec, env)
        self.nets = (_DQNNets(model) if self.algorithm == "dqn"
                     else _ActorCriticNets(model, self.algorithm))
        mode = self.weights
        if mode == "auto":
            mode = "every" if self.nets.parameters <= AUTO_MAX_PARAMETERS else "probe"
        self.mode = mode
        self.every = 1 if mode == "every" else self.checkpoint_every
        self.records = self.algorithm != "dqn" or mode == "probe" or self.probe is not None
        if self.probe is not None and self.probe.shape[1] != self.task.state_dim:
            raise SB3RecordError(f"probe states have {self.probe.shape[1]} variables; "
                                 f"{spec.id} observes {self.task.state_dim}")
        if self.evaluation_every is None:
            self.evaluation_every = (SWINGUP_EVALUATION_EVERY if self.task.id == "swingup"
                                     else EVALUATION_EVERY)
        if self.seed is None:
            self.seed = int(model.seed) if model.seed is not None else 0
        members = 1 if self.algorithm == "dqn" else self.nets.members
        slug = "swingup" if self.task.id == "swingup" else self.task.slug
        self.path = self.out / (self.run_name or run_name(slug, self.algorithm, members,
                                                          self.seed))
        try:
            held = run_contents(self.path)
            if held and "run.json" in held and not self.force:
                status = "unknown"
                with contextlib.suppress(RunStoreError):
                    status = read_run_json(self.path).get("status", "unknown")
                raise SB3RecordError(f"{self.path} already holds a run (status {status}); "
                                     "give RecordRun force=True to replace it, or another out "
                                     "or name")
            from agents.core.store import lock_runs

            self._lock = contextlib.ExitStack()
            self._lock.enter_context(lock_runs([self.path]))
        except RunStoreError as error:
            raise SB3RecordError(str(error).replace("--out", "out").replace(
                "--force", "force=True")) from None

    def _task(self, spec: Any, env: Any):
        """The run's task: the swing-up's for its env id, else ``gym-discrete`` (DQN) or
        ``gym`` (the actor-critics)."""
        if spec.id in SWINGUP_IDS:
            from agents.tasks.swingup import SwingUpTask

            physics = env.get_attr("unwrapped")[0].physics
            kwargs = {}
            if self.evaluation_steps is not None:
                kwargs["evaluation_steps"] = int(self.evaluation_steps)
            if self.solved_threshold is not None:
                kwargs["solved_threshold"] = float(self.solved_threshold)
            return SwingUpTask(physics, **kwargs)
        kwargs = {k: v for k, v in (spec.kwargs or {}).items() if k != "render_mode"}
        try:
            json.dumps(kwargs)
        except (TypeError, ValueError):
            raise SB3RecordError(f"{spec.id} was made with settings that JSON cannot hold "
                                 f"({sorted(kwargs)}); run.json must name them: make the "
                                 "environment with plain numbers and strings") from None
        env_id = spec.id
        try:
            if self.algorithm == "dqn":
                from agents.tasks.gym_discrete import GymDiscreteTask

                return GymDiscreteTask(env_id, kwargs, evaluation_steps=self.evaluation_steps,
                                       solved_threshold=self.solved_threshold)
            from agents.tasks.gym_box import GymBoxTask

            limit = spec.max_episode_steps
            return GymBoxTask(env_id, kwargs, evaluation_steps=self.evaluation_steps or limit,
                              exploration_cap=int(limit or 1_000_000),
                              solved_threshold=self.solved_threshold)
        except ValueError as error:
            raise SB3RecordError(str(error)) from None

    def _on_training_start(self) -> None:
        model = self.model
        self.start_updates = int(model._n_updates)
        self.seen = 0  # gradient steps counted by the hooks
        self.updates = 1  # update 0, the initial weights
        self.episodes = 0
        self.replay = 0
        self.pending = False
        self.stepped = False
        self._evaluated = 0
        self.episode_return, self.episode_length, self.episode_updates = 0.0, 0, 0
        self.losses: dict[str, list[float]] = {}
        self.start_time = time.perf_counter()
        self.last_flush = int(model.num_timesteps)
        self.transitions: list[tuple] = []
        self.training: list[dict] = []
        self.evaluations: list[dict] = []
        self.rows: list[list] = []  # [arrays or None, step, episode, replay, decisions]
        self.buffered = 0  # bytes of the weights in self.rows
        self.flush_rows = math.inf  # a flush when this many updates are buffered
        self.initial = {k: np.array(v, copy=True) for k, v in self.nets.arrays().items()}
        self.device = self.nets.device
        opt = self.nets.optimizer
        if self.algorithm == "dqn":
            self._hooks = [opt.register_step_pre_hook(self._before_step),
                           opt.register_step_post_hook(self._after_dqn_step)]
        else:
            self._hooks = [opt.register_step_pre_hook(self._before_step),
                           opt.register_step_post_hook(self._after_critic_step)]

    # -- gradient steps ------------------------------------------------------------------------

    def _before_step(self, optimizer, args, kwargs) -> None:
        if self._group is None:
            self._create()
        if self.pending:  # the previous gradient step (actor-critic) is complete now
            self._record()

    def _after_dqn_step(self, optimizer, args, kwargs) -> None:
        self.seen += 1
        self.stepped = True
        self.replay += 1
        self._record()

    def _after_critic_step(self, optimizer, args, kwargs) -> None:
        self.seen += 1
        self.stepped = True
        self.replay += 1
        self.pending = True

    def _record(self) -> None:
        """Buffer the update just made: a copy of its weights where they are kept (every
        ``every`` updates; the last before a flush gets them at the flush) and its decision
        record."""
        self.pending = False
        decisions = self._decisions() if self.records else None
        arrays = None
        if self.updates % self.every == 0:
            arrays = {k: v.copy() for k, v in self.nets.arrays().items()}
            self.buffered += sum(a.nbytes for a in arrays.values())
        self.rows.append([arrays, int(self.model.num_timesteps), self.episodes, self.replay,
                          decisions])
        self.updates += 1
        self.episode_updates += 1

    def _decisions(self) -> dict[str, np.ndarray]:
        if self.algorithm != "dqn":
            return self.nets.record(self.probe_tensor)
        q = self.nets.q_values(self.probe_tensor)  # [P, A]
        out = {"greedy": q.argmax(1).to(torch.int8).cpu().numpy()[None, None]}
        if self.record_q:
            out["q"] = q.T.to(torch.float16).cpu().numpy()[None, None]
        return out

    def _train_done(self) -> None:
        """After a ``train`` call: its last gradient step recorded, the count checked against
        SB3's, its losses kept for the episode's training record."""
        self.stepped = False
        if self.pending:
            self._record()
        counted = int(self.model._n_updates) - self.start_updates
        if counted != self.seen:
            raise SB3RecordError(f"SB3 counts {counted} gradient steps where RecordRun saw "
                                 f"{self.seen} optimizer steps; the recorder supports SB3's own "
                                 f"{self.algorithm.upper()}.train (one optimizer step per "
                                 "gradient step)")
        self.replay = 0
        values = getattr(self.model.logger, "name_to_value", {})
        for key in ("train/loss", "train/critic_loss", "train/actor_loss"):
            if key in values:
                self.losses.setdefault(key.split("/")[1], []).append(float(values[key]))

    # -- creating the run ----------------------------------------------------------------------

    def _visited(self) -> np.ndarray:
        return np.stack([t[0] for t in self.transitions]).astype(np.float32)

    def _create(self) -> None:
        """Create the run (at the first gradient step, or at the end without one): the probe
        set, the grid, run.json, the stores; then update 0 and what was buffered."""
        from agents.core.store import RunGroupWriter, StoreSpec, environment_versions, now

        task, algorithm = self.task, self.algorithm
        visited = self._visited() if self.transitions else np.zeros((0, task.state_dim),
                                                                    np.float32)
        records_meta = None
        if algorithm == "dqn":
            if task.id != "swingup" and not task.grid:
                task.choose_grid(visited if len(visited) else np.zeros((1, task.state_dim)))
            if self.mode == "probe" and self.probe is None:
                task.grid = {k: (lo, hi, self.probe_points) for k, (lo, hi, _) in
                             task.grid.items()}  # the probe grid is the default grid
            if self.records:
                if self.probe is not None:
                    probe = self.probe
                    records_meta = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": ["greedy"] + ["q"] * self.record_q}
                else:
                    probe, grid = self._probe_grid(task)
                    records_meta = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": ["greedy"] + ["q"] * self.record_q,
                                    "grid": grid}
        else:
            if not len(visited):
                raise SB3RecordError("no transition before the first gradient step; the probe "
                                     "states are drawn from them: give learning_starts >= 1")
            if self.probe is not None:
                probe, source = self.probe, {"transitions": 0, "rule": "given to RecordRun"}
            else:
                size = min(self.probe_size, len(visited))
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, SEED_SALT, 3]))
                pick = np.sort(rng.choice(len(visited), size=size, replace=False))
                probe = visited[pick]
                source = {"transitions": int(len(visited)),
                          "rule": "probe_size states of the transitions before the first "
                                  "gradient step, drawn without replacement"}
            task.choose_grid(probe.astype(np.float64))
            records_meta = {"store": "decisions.zarr", "probe": "probe_state", "every": 1,
                            "records": ["action", "critic_q"], "probe_from": source}
        self.probe_states = np.asarray(probe, np.float32) if self.records else None
        self.probe_tensor = (torch.as_tensor(self.probe_states, device=self.device)
                             if self.records else None)
        specs = self.nets.specs()
        chunk = _chunk_rows(specs)
        if self.mode == "every":  # whole chunks per flush, about FLUSH_BYTES of them
            row = sum(int(np.prod(a.shape)) * np.dtype(a.dtype).itemsize for a in specs.values())
            self.flush_rows = chunk * max(1, FLUSH_BYTES // (chunk * row))
        stores = {"checkpoints.zarr": StoreSpec("checkpoints", specs, chunk),
                  "replay.zarr": self._replay_spec()}
        if self.records:
            records = self._record_specs()
            stores["decisions.zarr"] = StoreSpec("decisions", records, _chunk_rows(records),
                                                 fixed={"probe_state": self.probe_states})
        members = 1 if algorithm == "dqn" else self.nets.members
        meta = {"format": "crowd-volatility-run", "format_version": 2,
                "algorithm": f"sb3-{algorithm}", "task": task.to_meta(), "seed": int(self.seed),
                "ensemble_size": members, "config": self._config(),
                "action_space": dict(task.action_space), "decision_model": self._model_meta(),
                "group": {"seeds": [int(self.seed)], "threads": torch.get_num_threads()},
                "versions": environment_versions(), "created": now()}
        if records_meta is not None:
            meta["decision_records"] = records_meta
        self._group = RunGroupWriter.create(self.path.parent, [self.path.name], [meta], stores,
                                            force=True, checkpoint_every=self.every)
        decisions = self._initial_decisions() if self.records else None
        self.rows.insert(0, [self.initial, 0, 0, 0, decisions])
        self.initial = None

    def _initial_decisions(self) -> dict[str, np.ndarray]:
        """Update 0's decision record: the current networks are still the initial ones (the
        first gradient step has not been made)."""
        return self._decisions()

    def _probe_grid(self, task: Any) -> tuple[np.ndarray, dict[str, Any]]:
        from agents.algorithms.crowddqn import probe_grid

        fixed = task.fixed
        if fixed == "reference":
            fixed = dict(zip(task.state_names, task.reference_state or ()))
        view = SimpleNamespace(grid=task.grid, fixed=fixed, state_names=task.state_names)
        return probe_grid(view)

    def _replay_spec(self) -> Any:
        from agents.core.store import ArraySpec, StoreSpec

        s = self.task.state_dim
        action = (ArraySpec(("transition",), (), "float32", "the action value")
                  if self.algorithm == "dqn" else
                  ArraySpec(("transition", "action_dim"), (self.nets.action_dim,), "float32",
                            "the action taken (exploration included), environment units"))
        return StoreSpec("transitions", {
            "state": ArraySpec(("transition", "variable"), (s,)),
            "action": action,
            "reward": ArraySpec(("transition",), ()),
            "next_state": ArraySpec(("transition", "variable"), (s,)),
            "terminated": ArraySpec(("transition",), (), "uint8",
                                    "1 where the environment ended the episode (no bootstrap)"),
        }, 10_000)

    def _record_specs(self) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        p = len(self.probe_states)
        if self.algorithm == "dqn":
            a = len(self.task.action_space["values"])
            out = {"greedy": ArraySpec(("update", "member", "probe"), (1, p), "int8",
                                       "the greedy action index (ties to the lowest)")}
            if self.record_q:
                out["q"] = ArraySpec(("update", "member", "action", "probe"), (1, a, p),
                                     "float16", "Q of every action")
            return out
        return {"action": ArraySpec(("update", "action_dim", "probe"),
                                    (self.nets.action_dim, p), "float32",
                                    "the actor's deterministic action at each probe state"),
                "critic_q": ArraySpec(("update", "member", "probe"), (self.nets.members, p),
                                      "float32", "each critic's Q_i(s, pi(s))")}

    def _model_meta(self) -> dict[str, Any]:
        if self.algorithm != "dqn":
            return self.nets.decision_model()
        return {"kind": "mlp", "layers": self.nets.layers(), "activation": self.nets.activation,
                "output": "q", "action_input": False, "parameters": self.nets.names,
                "inputs": [{"name": v.name, "scale": 1.0} for v in self.task.state]}

    def _config(self) -> dict[str, Any]:
        """run.json ``config``: SB3's hyper-parameters and the recorder's settings."""
        import stable_baselines3

        model = self.model
        config: dict[str, Any] = {"library": "stable-baselines3",
                                  "library_version": stable_baselines3.__version__,
                                  "sb3_class": type(model).__name__,
                                  "policy": type(model.policy).__name__,
                                  "total_steps": int(model._total_timesteps)}
        for key in _HYPERPARAMETERS:
            if hasattr(model, key):
                config[key] = _jsonable(getattr(model, key))
        freq = getattr(model, "train_freq", None)
        if freq is not None:
            config["train_freq"] = [int(freq.frequency), str(freq.unit.value)]
        config["policy_kwargs"] = _jsonable(dict(model.policy_kwargs or {}))
        if self.algorithm != "dqn":
            config["n_critics"] = self.nets.members
            config["action_noise"] = _jsonable(getattr(model, "action_noise", None))
        threshold = float(self.task.solved_threshold)
        if math.isfinite(threshold):
            config["solved_threshold"] = threshold
        config.update({"evaluation_every": int(self.evaluation_every),
                       "evaluation_steps": int(self.task.evaluation_steps),
                       "weights": self.mode, "parameters": int(self.nets.parameters),
                       "flush_every": self.flush_every, "record_q": self.record_q,
                       "probe_points": self.probe_points if self.algorithm == "dqn" else None,
                       "probe_size": self.probe_size if self.algorithm != "dqn" else None})
        return config

    # -- environment steps ---------------------------------------------------------------------

    def _on_step(self) -> bool:
        model, local = self.model, self.locals
        obs = np.asarray(model._last_obs, dtype=np.float32)[0]
        new_obs = np.asarray(local["new_obs"], dtype=np.float32)[0]
        done = bool(local["dones"][0])
        info = local["infos"][0]
        reward = float(local["rewards"][0])
        following = new_obs
        if done and info.get("terminal_observation") is not None:
            following = np.asarray(info["terminal_observation"], dtype=np.float32)
        terminated = done and not info.get("TimeLimit.truncated", False)
        action = np.asarray(local["actions"])[0]
        if self.algorithm == "dqn":
            action = np.float32(self.task.action_space["values"][int(action)])
        else:
            action = np.asarray(action, dtype=np.float32).reshape(-1)
        self.transitions.append((obs, action, np.float32(reward), following, np.uint8(terminated)))
        self.episode_return += reward
        self.episode_length += 1
        step = int(model.num_timesteps)
        if done:
            self._episode_done(step, terminated)
        if self.evaluation_every and step % self.evaluation_every == 0:
            self.evaluations.append(self._evaluate(step))
        if self._group is not None and (step - self.last_flush >= self.flush_every
                                        or self.buffered >= FLUSH_BYTES
                                        or len(self.rows) >= self.flush_rows):
            self._flush()
        return True

    def _on_rollout_start(self) -> None:
        if self.stepped:
            self._train_done()

    def _episode_done(self, step: int, terminated: bool) -> None:
        self.episodes += 1
        record: dict[str, Any] = {"episode": self.episodes, "step": step,
                                  "return": self.episode_return, "length": self.episode_length,
                                  "terminated": bool(terminated),
                                  "updates": self.episode_updates}
        for key in ("loss", "critic_loss", "actor_loss"):
            values = self.losses.get(key)
            if key == "loss" and self.algorithm == "dqn" or values:
                record[key] = float(np.mean(values)) if values else None
        if self.algorithm == "dqn":
            record["exploration_rate"] = float(self.model.exploration_rate)
        record["wall_time"] = round(time.perf_counter() - self.start_time, 3)
        self.training.append(record)
        self.episode_return, self.episode_length, self.episode_updates = 0.0, 0, 0
        self.losses = {}

    # -- evaluation ----------------------------------------------------------------------------

    def _evaluate(self, step: int) -> dict[str, Any]:
        """One evaluation of the newest update: the swing-up's protocol, or the deterministic
        policy on a fresh environment reset with a derived seed."""
        index = len(self.evaluations) + self._evaluated
        update = self.updates - 1
        threshold = float(self.task.solved_threshold)
        record: dict[str, Any] = {"episode": self.episodes, "step": step, "update": update}
        policy = self.model.policy
        training = policy.training
        policy.set_training_mode(False)
        try:
            if self.task.id == "swingup":
                values = torch.as_tensor(self.task.action_values, dtype=torch.float64)

                def greedy(state: torch.Tensor) -> torch.Tensor:
                    q = self.nets.q_values(state.to(self.device, torch.float32))
                    return values[q.argmax(-1).cpu()]

                result = self.task.evaluate(greedy, 1)
                ret = float(result.returns[0])
                record.update({"return": ret, "first_up_step": int(result.first_up_step[0]),
                               "length": int(self.task.evaluation_steps), "env_seed": None})
            else:
                env_seed = _derived_seed(self.seed, SEED_SALT, 2, index)
                env = self.task.make(max_episode_steps=self.task.evaluation_steps)
                rewards = []
                try:
                    obs, _ = env.reset(seed=env_seed)
                    for _ in range(self.task.evaluation_steps):
                        action, _ = self.model.predict(obs, deterministic=True)
                        obs, reward, terminated, truncated, _ = env.step(action)
                        rewards.append(float(reward))
                        if terminated or truncated:
                            break
                finally:
                    env.close()
                ret = float(np.sum(rewards, dtype=np.float64))
                record.update({"return": ret, "length": len(rewards), "env_seed": env_seed})
                if self.algorithm != "dqn":  # the ddpg records' fields
                    record.update({"distance": None, "traversed": None,
                                   "rewards": [round(r, 6) for r in rewards]})
        finally:
            policy.set_training_mode(training)
        record["solved"] = bool(ret >= threshold)
        return record

    # -- writing -------------------------------------------------------------------------------

    def _take(self) -> tuple:
        """What was buffered since the last flush, the buffers emptied. The last update gets
        its weights now (the networks have not moved since it: flushes are between
        ``train`` calls), as the format keeps them at every flush."""
        rows = self.rows
        if rows and rows[-1][0] is None:
            rows[-1][0] = {k: v.copy() for k, v in self.nets.arrays().items()}
        batch = (rows, self.transitions, self.training, self.evaluations)
        self._evaluated += len(self.evaluations)
        self.buffered = 0
        self.rows, self.transitions, self.training, self.evaluations = [], [], [], []
        return batch

    def _write(self, batch: tuple) -> None:
        """Hand ``batch`` to the run's writer and flush it (crash-safe: data, then
        ``run.json``). Runs in the flush thread; its error is raised by :meth:`_join`."""
        try:
            group = self._group
            rows, transitions, training, evaluations = batch
            for arrays, step, episode, replay, decisions in rows:
                group.add_update(arrays, step=step, episode=episode, replay=replay,
                                 decisions=decisions)
            if transitions:
                columns = list(zip(*transitions))
                names = ("state", "action", "reward", "next_state", "terminated")
                group.add_transitions({n: np.stack(c)[None] for n, c in zip(names, columns)})
            for record in training:
                group.add_training([record])
            for record in evaluations:
                group.add_evaluation([record])
            group.flush(None)
        except BaseException as error:  # raised in the training's thread at the next join
            self._flush_error = error

    def _join(self) -> None:
        """Wait for the flush in progress; raise its error, if it had one."""
        if self._flusher is not None:
            self._flusher.join()
            self._flusher = None
        if self._flush_error is not None:
            error, self._flush_error = self._flush_error, None
            raise SB3RecordError(f"writing {self.path} failed: {type(error).__name__}: "
                                 f"{error}") from error

    def _flush(self, background: bool = True) -> None:
        """Flush what was buffered: in a thread of its own while training goes on (the
        previous flush finished first), or here (``background=False``)."""
        self._join()
        batch = self._take()
        self.last_flush = int(self.model.num_timesteps)
        if background:
            self._flusher = threading.Thread(target=self._write, args=(batch,),
                                             name="RecordRun flush", daemon=True)
            self._flusher.start()
        else:
            self._write(batch)
            self._join()

    def _on_training_end(self) -> None:
        if self.stepped:
            self._train_done()
        self._remove_hooks()
        if self._group is None:  # no gradient step at all: update 0 only
            self._create()
        self.close("complete")

    def _remove_hooks(self) -> None:
        for handle in self._hooks:
            handle.remove()
        self._hooks = []

    def close(self, status: str = "complete", error: str | None = None) -> None:
        """Flush (unless ``status`` is ``failed``), set the run's status and release its lock.
        ``learn`` calls it at its end; a ``with RecordRun(...) as record:`` block calls it with
        ``failed`` when ``learn`` raises (without that, the run is left as a killed process
        leaves it: readable up to its last flush, status ``running``)."""
        if self._closed:
            return
        self._closed = True
        self._remove_hooks()
        try:
            if self._group is not None:
                try:
                    self._join()
                except SB3RecordError:
                    if status != "failed":
                        raise
                if status != "failed":
                    self._flush(background=False)
                self._group.finish(status, error=error)
                if self.verbose:
                    counts = self._group.runs[0].meta["counts"]
                    print(f"RecordRun: {self.path}: {counts['updates']} updates, "
                          f"{counts['checkpoints']} with weights, {counts['transitions']} "
                          f"transitions, {counts['evaluations']} evaluations")
        finally:
            if self._lock is not None:
                self._lock.close()
                self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        if error is not None:
            self.close("failed", error=f"{kind.__name__}: {error}")
        else:
            self.close("complete")
        return False


_CLASS: type | None = None

_DOC = """A Stable-Baselines3 callback that records the training as a run (run format 2).

    ``RecordRun(out="runs/sb3", *, name=None, weights="auto", probe=None, probe_points=32,
    probe_size=128, record_q=False, checkpoint_every=1000, evaluation_every=None,
    evaluation_steps=None, solved_threshold=None, flush_every=10_000, seed=None, force=False,
    verbose=0)``

    Args:
        out: the folder of runs; the run is ``out/<name>``.
        name: the run directory's name (default :func:`run_name`, e.g.
            ``cartpole-v1-sb3-dqn-e1-s0``).
        weights: ``"every"`` (the weights after every gradient step), ``"probe"`` (decision
            records after every step, the weights every ``checkpoint_every`` steps and at each
            flush) or ``"auto"`` (``every`` up to :data:`AUTO_MAX_PARAMETERS` parameters).
        probe: probe states ``[P, observation size]`` for the decision records (default: a DQN's
            default grid at ``probe_points`` per axis; an actor-critic's ``probe_size`` states
            visited before the first gradient step).
        record_q: DQN decision records keep every action's Q (float16) beside the greedy one.
        checkpoint_every: gradient steps between full weights where records are kept.
        evaluation_every: training steps between evaluations (default 5000; the swing-up's
            1000; 0: none).
        evaluation_steps: steps of one evaluation (default the environment's time limit; the
            swing-up's 2000).
        solved_threshold: the return that counts as solved (default the environment's
            ``spec.reward_threshold``; the swing-up's 1800).
        flush_every: training steps between crash-safe flushes (at most: a flush is also made
            once 16 MB of weights are buffered, :data:`FLUSH_BYTES`).
        seed: the run's seed (default the model's, else 0).
        force: replace a run already at the path.

    See the module :mod:`agents.sb3` for what is recorded and ``docs/sb3.md``.
    """


def _record_run_class() -> type:
    global _CLASS
    if _CLASS is None:
        try:
            from stable_baselines3.common.callbacks import BaseCallback
        except ImportError:
            raise ImportError(f"agents.sb3.RecordRun needs stable-baselines3: {INSTALL}") from None

        class RecordRun(_Recording, BaseCallback):
            __doc__ = _DOC

        RecordRun.__module__ = __name__
        RecordRun.__qualname__ = "RecordRun"
        _CLASS = RecordRun
    return _CLASS


def __getattr__(name: str) -> Any:
    if name == "RecordRun":
        return _record_run_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
