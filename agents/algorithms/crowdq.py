"""Crowd-ensemble Q-learning (the paper's Algorithm 1, section 8.1), on a discrete-action task.

``R`` seeds x ``N_e`` members train in lockstep as batched tensors ``[seed, member, ...]``. One
episode of :class:`CrowdQ` reads like Algorithm 1:

1. vote    -- every member's greedy action at the current state;
2. tally   -- the majority (:func:`vote`, also used by ``volatility``);
3. act     -- epsilon-greedy over the tally;
4. observe -- store the transition in the replay memory, which keeps everything;
5. sample  -- every member draws its own batch;
6. compute errors -- each member's targets from its own network (no target network);
7. update  -- a fresh SCG minimisation per replay, all members of all seeds in one call.

Every seed has its own random streams (initial weights, exploration, sampling), so a seed
behaves the same whether it trains alone or beside others. The task (:class:`agents.tasks.TaskSpec`,
the swing-up by default), the network (:func:`agents.core.nets.swingup_q_network`) and the
optimiser (:class:`agents.optim.SCG`) are given to the learner; :func:`crowdq_for` builds the
defaults. The simulator runs on the CPU; the networks, the replay and the updates on ``device``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from agents.core.configs import config_from_dict, config_to_dict
from agents.core.divergence import check_finite_fields, check_update
from agents.core.layout import ArraySpec, StoreSpec
from agents.core.learner import EpisodeResult
from agents.core.nets import (
    SWINGUP_INPUT_SCALES,
    EnsembleMLP,
    SingleStateQ,
    mse_objective,
    q_all_actions,
    swingup_q_inputs,
    swingup_q_network,
)
from agents.core.replay import SAMPLING_MODES, ReplayMemory, sample_indices
from agents.core.streams import (
    EpisodeSchedule,
    exploration,
    restore_streams,
    seed_streams,
    stream_states,
)
from agents.core.voting import vote  # re-exported: the crowd decision lives in agents.core
from agents.optim import SCG
from agents.tasks.spec import TaskSpec
from agents.tasks.swingup import EVALUATION_STEPS, SOLVED_THRESHOLD

__all__ = ["CrowdQConfig", "CrowdQ", "CrowdQEpisode", "crowdq_for", "crowdq_network",
           "crowdq_optimiser", "split_v1_config", "vote", "td_targets", "DEFAULT_SOLVED"]

DEFAULT_SOLVED = SOLVED_THRESHOLD
"""Default solved threshold (the swing-up's); how it was chosen from the reference controller is
in ``docs/reproduction.md``."""

CHECKPOINT_CHUNK = 50
"""Checkpoint rows per zarr chunk."""
TRANSITION_CHUNK = 10_000
"""Transitions per zarr chunk."""


@dataclass(frozen=True)
class CrowdQConfig(EpisodeSchedule):
    """Every hyper-parameter of crowd-ensemble Q-learning (the task's settings are the task's)."""

    ensemble_size: int = 10
    """N_e: independently initialised Q-networks voting on each action (1 = plain Q-learning)."""
    total_steps: int = 300_000
    """Training steps (environment interactions) of a run."""
    steps_per_episode: int = 1000
    """Steps between two rounds of replays (N_B of Algorithm 1); the task itself never resets."""
    replays_per_episode: int = 5
    """Replays (fresh SCG minimisations) after each episode (N_R)."""
    batch_size: int = 1000
    """Transitions each member samples per replay."""
    scg_iterations: int = 20
    """SCG iterations per replay: the paper says 5, the authors' later code 20 (see
    docs/reproduction.md for the measurement that chose the default)."""
    scg_rule: Literal["nabney", "moller"] = "nabney"
    """SCG scale-update rule: ``nabney`` (NETLAB, the authors' code) or ``moller``."""
    gamma: float = 0.9
    """Discount factor."""
    epsilon: float = 0.1
    """Probability of a uniformly random action while training."""
    epsilon_final: float | None = None
    """If set, epsilon decays linearly to this value over ``epsilon_decay_steps``."""
    epsilon_decay_steps: int = 0
    """Steps of the linear epsilon decay (used only with ``epsilon_final``)."""
    evaluation_every: int = 1
    """Evaluate after every this many episodes."""
    evaluation_steps: int = EVALUATION_STEPS
    """Length of a greedy evaluation from the start state (at most this return)."""
    solved_threshold: float = DEFAULT_SOLVED
    """An evaluation return at or above this counts as solved."""
    hidden: tuple[int, ...] = (20,)
    """Hidden layer sizes of each member (tanh units)."""
    sampling: Literal["transitions", "sequences"] = "transitions"
    """``transitions``: uniform transitions (the authors' code); ``sequences``: whole stored
    ``steps_per_episode``-step sequences (the paper's Algorithm 1)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # inf and nan are refused as settings
        checks = [
            (self.ensemble_size >= 1, "ensemble_size must be >= 1"),
            (self.total_steps >= 1, "total_steps must be >= 1"),
            (self.steps_per_episode >= 1, "steps_per_episode must be >= 1"),
            (self.replays_per_episode >= 0, "replays_per_episode must be >= 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.scg_iterations >= 0, "scg_iterations must be >= 0"),
            (self.scg_rule in ("nabney", "moller"), "scg_rule must be 'nabney' or 'moller'"),
            (0.0 <= self.gamma < 1.0, "gamma must lie in [0, 1)"),
            (0.0 <= self.epsilon <= 1.0, "epsilon must lie in [0, 1]"),
            (self.evaluation_every >= 1, "evaluation_every must be >= 1"),
            (self.evaluation_steps >= 1, "evaluation_steps must be >= 1"),
            (self.sampling in SAMPLING_MODES, f"sampling must be one of {SAMPLING_MODES}"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, "hidden needs positive sizes"),
        ]
        if self.sampling == "sequences":
            checks.append((self.batch_size == self.steps_per_episode,
                           "sampling='sequences' replays whole episodes: batch_size must equal "
                           "steps_per_episode"))
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary (``from_dict`` inverts it)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CrowdQConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error. A version-1 run's config
        still holds ``physics`` (now the task's settings): it is dropped here; take it first
        with :func:`split_v1_config`."""
        return config_from_dict(cls, split_v1_config(values)[0], ("hidden",))


def split_v1_config(config: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(learner config, physics)`` of a stored config: version 1 kept the swing-up's physics
    in the config (``config.physics``); format 2 keeps it in ``task.settings``. ``physics`` is
    ``None`` where the config has none. Neither input nor outputs share dicts."""
    values = dict(config)
    physics = values.pop("physics", None)
    return values, (dict(physics) if isinstance(physics, dict) else None)


# --- the pure maths ---------------------------------------------------------------------------


def td_targets(params: list[Tensor], reward: Tensor, next_state: Tensor, gamma: float,
               chunk: int = 32) -> Tensor:
    """Q-learning targets ``r + gamma * max_a Q_member(s', a)``, each member by its own network.

    ``params`` has batch ``[R, M]``; ``reward [R, M, B]``, ``next_state [R, M, B, 4]``.
    The task is continuing (no terminal states), so every target bootstraps. The networks are
    evaluated ``chunk`` at a time, so the intermediates stay in cache.
    """
    r, m = params[0].shape[:2]
    flat = [p.reshape(r * m, *p.shape[2:]) for p in params]
    states = next_state.reshape(r * m, *next_state.shape[2:])
    best = torch.empty(r * m, states.shape[1], dtype=flat[0].dtype, device=flat[0].device)
    with torch.no_grad():
        for start in range(0, r * m, chunk):
            sl = slice(start, start + chunk)
            best[sl] = q_all_actions([p[sl] for p in flat], states[sl]).amax(-1)
    return reward.to(best.dtype) + gamma * best.reshape(r, m, -1)


# --- the learner ------------------------------------------------------------------------------


@dataclass(kw_only=True)
class CrowdQEpisode(EpisodeResult):
    """An :class:`EpisodeResult` with the crowd's own measurements."""

    training_return: Tensor
    """Sum of training rewards over the episode, ``[R]``."""
    td_error: Tensor
    """Mean squared TD error before each replay's update, ``[replay, R, M]``."""
    scg_loss: Tensor
    """Mean squared TD error after each replay's SCG minimisation, ``[replay, R, M]``."""
    evaluated: dict[str, Tensor] | None = None
    """``return`` and ``first_up_step`` ``[R]``, if the episode ended with an evaluation."""


def param_name(index: int) -> str:
    """Name of the ``index``-th tensor of ``[W0, b0, W1, b1, ...]``: ``w0, b0, w1, b1, ...``."""
    return f"{'wb'[index % 2]}{index // 2}"


def crowdq_network(config: CrowdQConfig, seeds: list[int],
                   device: torch.device | str = "cpu") -> EnsembleMLP:
    """The members' Q-networks ``[R, N_e]``, each seed initialised from its own stream."""
    generators = [torch.Generator().manual_seed(seed_streams(s)[0]) for s in seeds]
    return swingup_q_network((len(seeds), config.ensemble_size), config.hidden,
                             generators=generators, device=device)


def crowdq_optimiser(config: CrowdQConfig) -> SCG:
    """SCG with the config's iterations and rule, over ``[seed, member]`` problems."""
    return SCG(iterations=config.scg_iterations, rule=config.scg_rule, batch_ndim=2)


def crowdq_for(task: TaskSpec, config: CrowdQConfig, seeds: list[int],
               device: torch.device | str = "cpu", **options) -> CrowdQ:
    """A :class:`CrowdQ` with the default network and optimiser (``options``: ``probe_states``,
    ``record_q``)."""
    return CrowdQ(config, seeds, task=task, network=crowdq_network(config, seeds, device),
                  optimiser=crowdq_optimiser(config), device=device, **options)


class CrowdQ:
    """``len(seeds)`` crowd-ensemble Q-learners of one configuration, trained in lockstep.

    ``task`` is a discrete-action task with the swing-up's 4 state variables; ``network`` the
    members' Q-networks ``[R, N_e]`` (inputs: the scaled state and the raw action value; default
    :func:`crowdq_network`) and ``optimiser`` the per-replay minimiser (default
    :func:`crowdq_optimiser`). ``probe_states [P, 4]``, if given, makes every update record each
    member's greedy action index at those states (``decision_record``), and with ``record_q``
    its Q of every action (float16).
    """

    checkpoint_every = 1
    """Every update's weights are checkpointed."""

    def __init__(self, config: CrowdQConfig, seeds: list[int], *, task: TaskSpec,
                 network: EnsembleMLP | None = None, optimiser: SCG | None = None,
                 device: torch.device | str = "cpu", probe_states: Any = None,
                 record_q: bool = False):
        if not seeds:
            raise ValueError("give at least one seed")
        if task.state_dim != len(SWINGUP_INPUT_SCALES) - 1:
            raise ValueError(f"CrowdQ's network takes 4 state variables; task {task.id!r} "
                             f"has {task.state_dim}")
        self.config = config
        self.seeds = list(seeds)
        self.task = task
        self.device = torch.device(device)
        n = len(self.seeds)
        streams = [seed_streams(s) for s in self.seeds]
        self.explore_rngs = [e for _, e, _ in streams]
        self.sample_rngs = [s for _, _, s in streams]
        net = network if network is not None else crowdq_network(config, self.seeds, device)
        if tuple(net.batch_shape) != (n, config.ensemble_size):
            raise ValueError(f"the network's batch shape {tuple(net.batch_shape)} is not "
                             f"(seeds, ensemble_size) = {(n, config.ensemble_size)}")
        self.network = net.describe()
        self.params = [p.to(self.device) for p in net.parameters_list()]
        self.optimiser = optimiser if optimiser is not None else crowdq_optimiser(config)
        self.actions = torch.tensor(task.action_values, dtype=torch.float64)
        self.action_values = self.actions.to(self.device)
        self.env = task.batch(n)
        self.replay = ReplayMemory(n, task.state_dim, capacity=min(config.total_steps, 1 << 16),
                                   device=self.device)
        self.probe_states = None
        if probe_states is not None:
            probe = torch.as_tensor(np.asarray(probe_states, dtype=np.float32))
            if probe.ndim != 2 or probe.shape[1] != task.state_dim or len(probe) == 0:
                raise ValueError(f"probe_states must be [P, {task.state_dim}] with P >= 1, got "
                                 f"{list(probe.shape)}")
            self.probe_states = probe
        self.record_q = bool(record_q)
        self.step = 0
        self.episode = 0

    # -- acting ---------------------------------------------------------------------------

    @property
    def params(self) -> list[Tensor]:
        """The members' weights ``[W0, b0, W1, b1]``, each ``[R, M, ...]`` on ``device``."""
        return self._params

    @params.setter
    def params(self, values: list[Tensor]) -> None:
        """Replace the weights (and the fast single-state evaluator built from them)."""
        self._params = values
        self._acting_q = SingleStateQ(values, self.task.action_values) if len(values) == 4 \
            else None

    def q_values(self, states: Tensor) -> Tensor:
        """Every member's Q for every action at one state per seed: ``[R, 4] -> [R, M, A]``."""
        with torch.no_grad():
            if self._acting_q is not None:
                return self._acting_q(states)
            return q_all_actions(self.params, states.to(self.device)[:, None, None, :],
                                 self.task.action_values)[:, :, 0, :]

    def greedy_actions(self, states: Tensor) -> Tensor:
        """The ensemble's greedy action values at ``states [R, 4]`` (vote, then tally), on the
        CPU for the simulator."""
        return self.actions[vote(self.q_values(states)).cpu()]

    def _exploration(self, steps: int) -> tuple[Tensor, Tensor]:
        """Per seed, whether each step of this episode explores and its random action."""
        return exploration(self.explore_rngs, len(self.actions),
                           self.config.epsilon_at(self.step + np.arange(steps)))

    # -- one episode ------------------------------------------------------------------------

    def run_episode(self) -> CrowdQEpisode:
        """Act for one episode, then replay and update; evaluate when due."""
        cfg = self.config
        started = time.perf_counter()
        steps = min(cfg.steps_per_episode, cfg.total_steps - self.step)
        explore, random_actions = self._exploration(steps)
        explore, random_actions = explore.to(self.device), random_actions.to(self.device)
        first = self.replay.size
        state = self.env.state
        for t in range(steps):
            with torch.no_grad():
                greedy = vote(self.q_values(state))                          # vote, tally
            action = torch.where(explore[:, t], random_actions[:, t], greedy).cpu()  # act
            next_state, reward = self.env.step(self.actions[action])
            self.replay.append(state, self.actions[action], reward, next_state)  # observe
            state = next_state
        self.step += steps
        self.episode += 1
        transitions = {k: v.clone() for k, v in self.replay.arrays(first).items()}

        updates, decisions, td_errors, losses = [], [], [], []
        for _ in range(cfg.replays_per_episode):
            indices = sample_indices(self.sample_rngs, cfg.ensemble_size, cfg.batch_size,
                                     self.replay.size, cfg.sampling, cfg.steps_per_episode)
            batch = self.replay.gather(indices)                                  # sample
            targets = td_targets(self.params, batch["reward"], batch["next_state"], cfg.gamma)
            inputs = swingup_q_inputs(batch["state"], batch["action"])          # compute errors
            result = self.optimiser(self.params, mse_objective(
                inputs, targets.unsqueeze(-1), batch_ndim=2))                    # update
            self.params = result.params
            check_update((self.episode - 1) * cfg.replays_per_episode + len(updates) + 1,
                         self.seeds, scg_loss=result.loss, weights=self.params)  # else stop
            updates.append(self.checkpoint())  # SCG returns new tensors; nothing writes to them
            decisions.append(self.decision_record())
            td_errors.append(result.initial_loss)
            losses.append(result.loss)

        n_seeds, members = len(self.seeds), cfg.ensemble_size
        empty = torch.empty(0, n_seeds, members)
        td_error = torch.stack(td_errors).cpu() if td_errors else empty
        scg_loss = torch.stack(losses).cpu() if losses else empty
        evaluated = None
        if self.episode % cfg.evaluation_every == 0 or self.step >= cfg.total_steps:
            evaluated = self.evaluate()
        wall_time = time.perf_counter() - started
        training_return = transitions["reward"].sum(1).cpu()
        training = [{"episode": self.episode, "step": self.step,
                     "return": float(training_return[i]),
                     "td_error": float(td_error[:, i].mean()) if len(td_error) else None,
                     "scg_loss": scg_loss[:, i].tolist(), "wall_time": wall_time}
                    for i in range(n_seeds)]
        evaluation = None
        if evaluated is not None:
            returns, first_up = evaluated["return"].tolist(), evaluated["first_up_step"].tolist()
            evaluation = [{"episode": self.episode, "step": self.step,
                           "update": self.episode * cfg.replays_per_episode,
                           "return": ret, "first_up_step": int(first_up[i]),
                           "solved": ret >= cfg.solved_threshold}
                          for i, ret in enumerate(returns)]
        return CrowdQEpisode(
            episode=self.episode, step=self.step, updates=updates, transitions=transitions,
            training=training, evaluation=evaluation,
            decisions=decisions if self.probe_states is not None else None,
            wall_time=wall_time, training_return=training_return, td_error=td_error,
            scg_loss=scg_loss, evaluated=evaluated)

    def evaluate(self) -> dict[str, Tensor]:
        """Greedy ensemble, fresh simulations from the start state, all seeds in lockstep."""
        outcome = self.task.evaluate(self.greedy_actions, len(self.seeds),
                                     self.config.evaluation_steps)
        return {"return": outcome.returns, "first_up_step": outcome.first_up_step}

    @property
    def done(self) -> bool:
        """Whether every training step has been taken."""
        return self.step >= self.config.total_steps

    # -- what is stored -------------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Tensor]:
        """The current weights ``{"w0": [R, M, in, h], "b0": ..., ...}``."""
        return {param_name(i): p for i, p in enumerate(self.params)}

    def decision_record(self) -> dict[str, Tensor] | None:
        """Each member's greedy action index at the probe states ``greedy [R, M, P]`` int8 (and
        ``q [R, M, A, P]`` float16 with ``record_q``), or ``None`` without probe states."""
        if self.probe_states is None:
            return None
        r, m = len(self.seeds), self.config.ensemble_size
        probe = self.probe_states.to(self.device).expand(r, m, *self.probe_states.shape)
        with torch.no_grad():
            q = q_all_actions(self.params, probe, self.task.action_values)  # [R, M, P, A]
        record = {"greedy": q.argmax(-1).to(torch.int8)}
        if self.record_q:
            record["q"] = q.transpose(-1, -2).to(torch.float16)
        return record

    def stores(self) -> dict[str, StoreSpec]:
        """checkpoints.zarr (the weights per update), replay.zarr (every transition) and, with
        probe states, decisions.zarr."""
        n_layers = len(self.params) // 2
        arrays = {}
        for i, p in enumerate(self.params):
            layer = i // 2
            unit = "output" if layer == n_layers - 1 else f"hidden{layer}"
            fan_in = "input" if layer == 0 else f"hidden{layer - 1}"
            weights = i % 2 == 0
            arrays[param_name(i)] = ArraySpec(
                ("update", "member", fan_in, unit) if weights else ("update", "member", unit),
                tuple(p.shape[1:]), "float32",
                f"layer {layer} {'weights' if weights else 'biases'}")
        d = self.task.state_dim
        out = {
            "checkpoints.zarr": StoreSpec("checkpoints", arrays, CHECKPOINT_CHUNK),
            "replay.zarr": StoreSpec("transitions", {
                "state": ArraySpec(("transition", "variable"), (d,)),
                "action": ArraySpec(("transition",), ()),
                "reward": ArraySpec(("transition",), ()),
                "next_state": ArraySpec(("transition", "variable"), (d,)),
            }, TRANSITION_CHUNK),
        }
        if self.probe_states is not None:
            m, p, a = self.config.ensemble_size, len(self.probe_states), len(self.actions)
            records = {"greedy": ArraySpec(("update", "member", "probe"), (m, p), "int8",
                                           "each member's greedy action index")}
            if self.record_q:
                records["q"] = ArraySpec(("update", "member", "action", "probe"), (m, a, p),
                                         "float16", "each member's Q of every action")
            out["decisions.zarr"] = StoreSpec("decisions", records, CHECKPOINT_CHUNK,
                                              fixed={"probe_state": self.probe_states.numpy()})
        return out

    def decision_model(self) -> dict[str, Any]:
        """run.json ``decision_model``: the members' MLP, its inputs and their scales."""
        names = [*self.task.state_names, "action"]
        return {"kind": "mlp", "layers": self.network["layers"],
                "activation": self.network["activation"],
                "parameters": list(self.network["parameter_names"]),
                "inputs": [{"name": n, "scale": s} for n, s in zip(names, SWINGUP_INPUT_SCALES)],
                "action_input": True, "output": "q"}

    # -- exact resume -------------------------------------------------------------------------

    def resume_state(self, index: int) -> dict[str, Any]:
        """What seed ``index`` needs, beside its checkpoints and replay, to continue exactly."""
        return {
            "step": self.step,
            "episode": self.episode,
            "simulator_state": self.env.get_state_dict()["state"][index].tolist(),
            **stream_states(self.explore_rngs[index], self.sample_rngs[index]),
        }

    def restore(self, states: list[dict[str, Any]], checkpoint: dict[str, Tensor],
                transitions: dict[str, Tensor]) -> None:
        """Continue from saved per-seed states, the last checkpoint and the stored replay."""
        steps = {s["step"] for s in states}
        if len(steps) != 1:
            raise ValueError("the seeds of a lockstep group must resume from the same step")
        self.step = steps.pop()
        self.episode = states[0]["episode"]
        restore_streams(self.explore_rngs, self.sample_rngs, states)
        sim = self.env.get_state_dict()
        sim["state"] = np.array([s["simulator_state"] for s in states], dtype=np.float64)
        self.env.set_state_dict(sim)
        self.params = [checkpoint[param_name(i)].to(self.device).clone()
                       for i in range(len(self.params))]
        self.replay = ReplayMemory(len(self.seeds), self.task.state_dim,
                                   capacity=max(transitions["state"].shape[1], 1024),
                                   device=self.device)
        self.replay.extend(transitions["state"], transitions["action"], transitions["reward"],
                           transitions["next_state"])
