"""Crowd-ensemble Q-learning on the cart-pole swing-up (the paper's Algorithm 1, section 8.1).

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
behaves the same whether it trains alone or beside others.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.tasks.swingup import EVALUATION_STEPS, SwingUpBatch, SwingUpPhysics, evaluate
from agents.core.nets import (
    SWINGUP_ACTIONS,
    SingleStateQ,
    mse_objective,
    q_all_actions,
    swingup_q_inputs,
    swingup_q_network,
)
from agents.optim import scg
from agents.core.replay import SAMPLING_MODES, ReplayMemory, sample_indices

__all__ = ["CrowdQConfig", "CrowdQ", "vote", "td_targets", "EpisodeResult", "DEFAULT_SOLVED"]

DEFAULT_SOLVED = 1800.0
"""Default solved threshold; how it was chosen from the reference controller is in
``docs/reproduction.md``."""


@dataclass(frozen=True)
class CrowdQConfig:
    """Every hyper-parameter of crowd-ensemble Q-learning on the swing-up task."""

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
    scg_rule: str = "nabney"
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
    sampling: str = "transitions"
    """``transitions``: uniform transitions (the authors' code); ``sequences``: whole stored
    ``steps_per_episode``-step sequences (the paper's Algorithm 1)."""
    physics: SwingUpPhysics = field(default_factory=SwingUpPhysics)
    """The simulator's constants."""

    def __post_init__(self) -> None:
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

    @property
    def episodes(self) -> int:
        """Episodes of a run (the last one may be shorter than ``steps_per_episode``)."""
        return math.ceil(self.total_steps / self.steps_per_episode)

    def epsilon_at(self, steps: np.ndarray) -> np.ndarray:
        """Exploration probability at each of the training steps ``steps``."""
        if self.epsilon_final is None or self.epsilon_decay_steps <= 0:
            return np.full(steps.shape, self.epsilon)
        fraction = np.clip(steps / self.epsilon_decay_steps, 0.0, 1.0)
        return self.epsilon + fraction * (self.epsilon_final - self.epsilon)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary (``from_dict`` inverts it)."""
        out = dataclasses.asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CrowdQConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        values = dict(values)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown CrowdQConfig fields: {sorted(unknown)}")
        if "physics" in values and isinstance(values["physics"], dict):
            values["physics"] = SwingUpPhysics(**values["physics"])
        if "hidden" in values:
            values["hidden"] = tuple(values["hidden"])
        return cls(**values)


# --- the pure maths ---------------------------------------------------------------------------


def vote(q: Tensor) -> Tensor:
    """The ensemble decision from Q-values ``[..., member, action]`` -> action index ``[...]``.

    Each member votes for its greedy action (ties within a member go to the lowest index); the
    action with the most votes wins. A tie between actions goes to the tied action with the
    highest mean Q over members, then to the lowest action index.
    """
    n_actions = q.shape[-1]
    greedy = q.argmax(-1)  # argmax returns the first (lowest) index among equal maxima
    # Votes per action: a loop over the (three) actions, cheaper than a one-hot tensor.
    counts = torch.stack([(greedy == a).sum(-1) for a in range(n_actions)], dim=-1)
    top = counts == counts.amax(-1, keepdim=True)
    return q.mean(-2).masked_fill_(~top, -math.inf).argmax(-1)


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
    best = torch.empty(r * m, states.shape[1], dtype=flat[0].dtype)
    with torch.no_grad():
        for start in range(0, r * m, chunk):
            sl = slice(start, start + chunk)
            best[sl] = q_all_actions([p[sl] for p in flat], states[sl]).amax(-1)
    return reward.to(best.dtype) + gamma * best.reshape(r, m, -1)


# --- the learner ------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """What one episode of :class:`CrowdQ` produced, per seed."""

    episode: int
    step: int
    """Training steps done after this episode."""
    training_return: Tensor
    """Sum of training rewards over the episode, ``[R]``."""
    td_error: Tensor
    """Mean squared TD error before each replay's update, ``[replay, R, M]``."""
    scg_loss: Tensor
    """Mean squared TD error after each replay's SCG minimisation, ``[replay, R, M]``."""
    updates: list[list[Tensor]]
    """The parameters after each replay (one list of ``[R, M, ...]`` tensors per update)."""
    transitions: dict[str, Tensor]
    """This episode's transitions ``[R, T, ...]``."""
    wall_time: float
    evaluation: dict[str, Tensor] | None = None
    """``return`` and ``first_up_step`` ``[R]``, if the episode ended with an evaluation."""


ACTION_VALUES = torch.tensor(SWINGUP_ACTIONS, dtype=torch.float64)


def _seed_streams(seed: int) -> tuple[int, np.random.Generator, np.random.Generator]:
    """Independent streams of one seed: weight initialisation, exploration, replay sampling."""
    init, explore, sample = np.random.SeedSequence(seed).spawn(3)
    init_seed = int(init.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
    return init_seed, np.random.Generator(np.random.PCG64(explore)), np.random.Generator(
        np.random.PCG64(sample))


class CrowdQ:
    """``len(seeds)`` crowd-ensemble Q-learners of one configuration, trained in lockstep."""

    def __init__(self, config: CrowdQConfig, seeds: list[int]):
        if not seeds:
            raise ValueError("give at least one seed")
        self.config = config
        self.seeds = list(seeds)
        n = len(self.seeds)
        streams = [_seed_streams(s) for s in self.seeds]
        generators = [torch.Generator().manual_seed(init) for init, _, _ in streams]
        self.explore_rngs = [e for _, e, _ in streams]
        self.sample_rngs = [s for _, _, s in streams]
        net = swingup_q_network((n, config.ensemble_size), config.hidden, generators=generators)
        self.network = net.describe()
        self.params = net.parameters_list()
        self.env = SwingUpBatch(n, config.physics)
        self.replay = ReplayMemory(n, 4, capacity=min(config.total_steps, 1 << 16))
        self.step = 0
        self.episode = 0

    # -- acting ---------------------------------------------------------------------------

    @property
    def params(self) -> list[Tensor]:
        """The members' weights ``[W0, b0, W1, b1]``, each ``[R, M, ...]``."""
        return self._params

    @params.setter
    def params(self, values: list[Tensor]) -> None:
        self._params = values
        self._acting_q = SingleStateQ(values) if len(values) == 4 else None

    def q_values(self, states: Tensor) -> Tensor:
        """Every member's Q for every action at one state per seed: ``[R, 4] -> [R, M, 3]``."""
        with torch.no_grad():
            if self._acting_q is not None:
                return self._acting_q(states)
            return q_all_actions(self.params, states[:, None, None, :])[:, :, 0, :]

    def greedy_actions(self, states: Tensor) -> Tensor:
        """The ensemble's greedy action values at ``states [R, 4]`` (vote, then tally)."""
        return ACTION_VALUES[vote(self.q_values(states))]

    def _exploration(self, steps: int) -> tuple[Tensor, Tensor]:
        """Per seed, this episode's uniforms and random action indices (one draw per episode)."""
        explore = np.stack([rng.random(steps) for rng in self.explore_rngs])
        random_actions = np.stack([rng.integers(0, 3, steps) for rng in self.explore_rngs])
        epsilon = self.config.epsilon_at(self.step + np.arange(steps))
        return torch.from_numpy(explore < epsilon), torch.from_numpy(random_actions)

    # -- one episode ------------------------------------------------------------------------

    def run_episode(self) -> EpisodeResult:
        """Act for one episode, then replay and update; evaluate when due."""
        cfg = self.config
        started = time.perf_counter()
        steps = min(cfg.steps_per_episode, cfg.total_steps - self.step)
        explore, random_actions = self._exploration(steps)
        first = self.replay.size
        state = self.env.state
        for t in range(steps):
            with torch.no_grad():
                greedy = vote(self.q_values(state))                         # vote, tally
            action = torch.where(explore[:, t], random_actions[:, t], greedy)  # act
            next_state, reward = self.env.step(ACTION_VALUES[action])
            self.replay.append(state, ACTION_VALUES[action], reward, next_state)  # observe
            state = next_state
        self.step += steps
        self.episode += 1
        transitions = {k: v.clone() for k, v in self.replay.arrays(first).items()}

        updates, td_errors, losses = [], [], []
        for _ in range(cfg.replays_per_episode):
            indices = sample_indices(self.sample_rngs, cfg.ensemble_size, cfg.batch_size,
                                     self.replay.size, cfg.sampling, cfg.steps_per_episode)
            batch = self.replay.gather(indices)                                  # sample
            targets = td_targets(self.params, batch["reward"], batch["next_state"], cfg.gamma)
            inputs = swingup_q_inputs(batch["state"], batch["action"])          # compute errors
            result = scg(None, self.params, iterations=cfg.scg_iterations, batch_ndim=2,
                         rule=cfg.scg_rule,
                         value_and_grad=mse_objective(inputs, targets.unsqueeze(-1),
                                                      batch_ndim=2))            # update
            self.params = result.params
            updates.append(self.params)  # SCG returns new tensors; nothing writes to them
            td_errors.append(result.initial_loss)
            losses.append(result.loss)

        n_seeds, members = len(self.seeds), cfg.ensemble_size
        result = EpisodeResult(
            episode=self.episode,
            step=self.step,
            training_return=transitions["reward"].sum(1),
            td_error=(torch.stack(td_errors) if td_errors else torch.empty(0, n_seeds, members)),
            scg_loss=(torch.stack(losses) if losses else torch.empty(0, n_seeds, members)),
            updates=updates,
            transitions=transitions,
            wall_time=0.0,
        )
        if self.episode % cfg.evaluation_every == 0 or self.step >= cfg.total_steps:
            result.evaluation = self.evaluate()
        result.wall_time = time.perf_counter() - started
        return result

    def evaluate(self) -> dict[str, Tensor]:
        """Greedy ensemble, fresh simulations from the start state, all seeds in lockstep."""
        outcome = evaluate(self.greedy_actions, len(self.seeds), self.config.evaluation_steps,
                           self.config.physics)
        return {"return": outcome.returns, "first_up_step": outcome.first_up_step}

    @property
    def done(self) -> bool:
        """Whether every training step has been taken."""
        return self.step >= self.config.total_steps

    # -- exact resume -------------------------------------------------------------------------

    def resume_state(self, index: int) -> dict[str, Any]:
        """What seed ``index`` needs, beside its checkpoints and replay, to continue exactly."""
        return {
            "step": self.step,
            "episode": self.episode,
            "simulator_state": self.env.get_state_dict()["state"][index].tolist(),
            "explore_rng": self.explore_rngs[index].bit_generator.state,
            "sample_rng": self.sample_rngs[index].bit_generator.state,
        }

    def restore(self, states: list[dict[str, Any]], params: list[Tensor],
                transitions: dict[str, Tensor]) -> None:
        """Continue from saved per-seed states, the last checkpoint and the stored replay."""
        steps = {s["step"] for s in states}
        if len(steps) != 1:
            raise ValueError("the seeds of a lockstep group must resume from the same step")
        self.step = steps.pop()
        self.episode = states[0]["episode"]
        for i, saved in enumerate(states):
            self.explore_rngs[i].bit_generator.state = saved["explore_rng"]
            self.sample_rngs[i].bit_generator.state = saved["sample_rng"]
        sim = self.env.get_state_dict()
        sim["state"] = np.array([s["simulator_state"] for s in states], dtype=np.float64)
        self.env.set_state_dict(sim)
        self.params = [p.clone() for p in params]
        self.replay = ReplayMemory(len(self.seeds), 4,
                                   capacity=max(transitions["state"].shape[1], 1024))
        self.replay.extend(transitions["state"], transitions["action"], transitions["reward"],
                           transitions["next_state"])
