"""Crowd-ensemble DQN from pixels: the swing-up seen as two grey frames (the paper's section 4).

``R`` seeds train in lockstep (the simulator and the renderer batched over seeds), each seed a
crowd of ``N_e`` members that share a convolutional trunk and have their own fully connected
heads (:class:`agents.core.convnets.ConvCrowd`), trained by Adam. One episode of
:class:`CrowdDQN` follows Algorithm 1 as the low-dimensional learner does:

1. vote, tally, act -- every member's greedy action on the current frame pair, the majority
   (:func:`agents.core.voting.vote`), epsilon-greedy over it;
2. observe -- the replay stores the *physical* states of every transition (never frames), so
   keeping every experience of 1.5e6 steps takes a few hundred MB; the sampled batch is
   rendered when it is sampled (the frame pair of a stored state is the frame of the state
   before it and its own; the training simulation never resets, so that is the previous
   stored state);
3. sample, compute errors, update -- ``replays_per_episode`` times: every member draws its own
   batch, its targets ``r + gamma max_a Q_member(s', a)`` are fixed from its own current
   weights (no separate target network: the targets stay fixed for the replay's
   ``adam_steps`` Adam updates on that batch), then ``adam_steps`` updates of the mean
   squared TD error summed over members (so the trunk gets the sum of the members' gradients).

Every Adam update is an optimiser update of the run format: each member's greedy action (and
the crowd's vote) on a probe grid of physical states is recorded after every one
(``decisions.zarr``), and the full weights every ``checkpoint_every`` updates. Adam's moments
are kept with the weights, so a run resumes exactly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.core.configs import config_from_dict, config_to_dict
from agents.core.convnets import PAPER_CONV, PAPER_HIDDEN, PIXEL_SCALE, ConvCrowd
from agents.core.divergence import check_finite_fields, check_update, finite_rows
from agents.core.layout import ArraySpec, StoreSpec, replay_spec
from agents.core.learner import EpisodeResult
from agents.core.replay import ReplayMemory
from agents.core.streams import (
    EpisodeSchedule,
    acting_threads,
    exploration,
    restore_streams,
    seed_streams,
    stream_states,
)
from agents.core.voting import vote
from agents.tasks.spec import TaskSpec, grid_states
from agents.tasks.swingup.pixels import render_grey

__all__ = ["CrowdDQNConfig", "CrowdDQN", "crowddqn_for", "probe_grid"]

SEED_SALT = 11
"""Keys this learner's random streams (:func:`agents.core.streams.seed_streams`): a pixel run
of seed s draws other numbers than a low-dimensional run of seed s."""
CHECKPOINT_CHUNK = 4
"""Weight rows per zarr chunk (rows are large and few)."""
DECISION_CHUNK = 100
"""Decision-record rows per zarr chunk."""


@dataclass(frozen=True)
class CrowdDQNConfig(EpisodeSchedule):
    """Every hyper-parameter of the pixel crowd DQN (the task's settings are the task's).

    The defaults and the reasons for them are in ``docs/reproduction.md`` (Pixels)."""

    ensemble_size: int = 10
    """N_e: members voting on each action (1 = a single DQN)."""
    total_steps: int = 1_500_000
    """Training steps of a run (the paper's budget)."""
    steps_per_episode: int = 1000
    """Steps between two rounds of replays; the task itself never resets."""
    replays_per_episode: int = 5
    """Replays after each episode (each: a fresh batch per member, fixed targets)."""
    adam_steps: int = 20
    """Adam updates per replay, on the replay's batch and targets."""
    batch_size: int = 128
    """Transitions each member samples per replay."""
    learning_rate: float = 1e-3
    """Adam's step size."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    gamma: float = 0.9
    """Discount factor (the low-dimensional learner's)."""
    epsilon: float = 0.1
    """Probability of a uniformly random action while training."""
    epsilon_final: float | None = None
    """If set, epsilon decays linearly to this value over ``epsilon_decay_steps``."""
    epsilon_decay_steps: int = 0
    evaluation_every: int = 5
    """Evaluate after every this many episodes (and after the last)."""
    evaluation_steps: int = 2000
    """Length of a greedy evaluation from the start state."""
    solved_threshold: float = 1800.0
    """An evaluation return at or above this counts as solved (the paper's, for pixels)."""
    conv: tuple[tuple[int, int, int], ...] = PAPER_CONV
    """(features, kernel, stride) of each shared convolutional layer."""
    hidden: tuple[int, ...] = PAPER_HIDDEN
    """Widths of each member's fully connected tanh layers."""
    checkpoint_every: int = 1000
    """Keep the full weights every this many updates (and at every flush)."""
    record_q: bool = False
    """Record every member's Q of every action on the probe grid too (float16)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # inf and nan are refused as settings
        checks = [
            (self.ensemble_size >= 1, "ensemble_size must be >= 1"),
            (self.total_steps >= 1, "total_steps must be >= 1"),
            (self.steps_per_episode >= 1, "steps_per_episode must be >= 1"),
            (self.replays_per_episode >= 0, "replays_per_episode must be >= 0"),
            (self.adam_steps >= 1, "adam_steps must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.learning_rate > 0, "learning_rate must be > 0"),
            (0.0 <= self.gamma < 1.0, "gamma must lie in [0, 1)"),
            (0.0 <= self.epsilon <= 1.0, "epsilon must lie in [0, 1]"),
            (self.evaluation_every >= 1, "evaluation_every must be >= 1"),
            (self.evaluation_steps >= 1, "evaluation_steps must be >= 1"),
            (self.checkpoint_every >= 1, "checkpoint_every must be >= 1"),
            (len(self.conv) >= 1 and all(len(c) == 3 and min(c) >= 1 for c in self.conv),
             "conv needs (features, kernel, stride) triples of positive integers"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, "hidden needs positive sizes"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary (``from_dict`` inverts it)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CrowdDQNConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``."""
        return config_from_dict(cls, values, ("hidden", "adam_betas", "conv"))


def probe_grid(task: TaskSpec) -> tuple[np.ndarray, dict[str, Any]]:
    """The probe states ``[n2 * n1, D]`` float32 of the task's default grid, and run.json's
    ``decision_records.grid``: the first grid axis varies fastest (``index = i2 * n1 + i1``),
    the other variables take the task's fixed values (0 where it gives none)
    (:func:`agents.tasks.spec.grid_states`)."""
    fixed = task.fixed if isinstance(task.fixed, dict) else {}
    return grid_states(dict(task.grid), {}, fixed, tuple(task.state_names))


def crowddqn_for(task: TaskSpec, config: CrowdDQNConfig, seeds: list[int],
                 device: torch.device | str = "cpu") -> CrowdDQN:
    """A :class:`CrowdDQN` of ``config`` on a pixel ``task`` (``swingup-pixels``)."""
    return CrowdDQN(config, seeds, task=task, device=device)


@dataclass(kw_only=True)
class CrowdDQNEpisode(EpisodeResult):
    """An :class:`EpisodeResult` with the pixel crowd's own measurements."""

    td_error: Tensor
    """Mean squared TD error (mean over members) before each replay's updates, ``[replay, R]``."""
    loss: Tensor
    """The same after each replay's updates, ``[replay, R]``."""
    timings: dict[str, float]
    """Seconds spent acting, rendering, updating, recording decisions and evaluating."""


class CrowdDQN:
    """``len(seeds)`` pixel crowd DQNs of one configuration, trained in lockstep.

    ``task`` is a pixel task (``observe``, ``previous_states``, ``observation_shape``, an
    ``evaluate`` whose policy takes frames). Every seed has its own random streams and its own
    network and Adam state, so a seed trains the same alone or beside others (on the same
    device and thread count).
    """

    def __init__(self, config: CrowdDQNConfig, seeds: list[int], *, task: TaskSpec,
                 device: torch.device | str = "cpu"):
        if not seeds:
            raise ValueError("give at least one seed")
        if not hasattr(task, "observe"):
            raise ValueError(f"CrowdDQN learns from frames; task {task.id!r} renders none "
                             "(use swingup-pixels)")
        self.config = config
        self.seeds = list(seeds)
        self.task = task
        self.device = torch.device(device)
        self.checkpoint_every = config.checkpoint_every
        streams = [seed_streams(s, SEED_SALT) for s in self.seeds]
        self.explore_rngs = [e for _, e, _ in streams]
        self.sample_rngs = [s for _, _, s in streams]
        self.actions = torch.tensor(task.action_values, dtype=torch.float64)
        shape = tuple(task.observation_shape)
        self.nets = [ConvCrowd(config.ensemble_size, len(self.actions), shape, conv=config.conv,
                               hidden=config.hidden, device=self.device,
                               generator=torch.Generator().manual_seed(init))
                     for init, _, _ in streams]
        self.optimisers = [self._adam(net) for net in self.nets]
        self.env = task.batch(len(self.seeds))
        self.previous = self.env.state.clone()  # the start state is its own previous state
        self.replay = ReplayMemory(len(self.seeds), task.state_dim,
                                   capacity=min(config.total_steps, 1 << 16), device=self.device)
        probe, self.probe_meta = probe_grid(task)
        self.probe_states = torch.from_numpy(probe)
        probe64 = self.probe_states.to(torch.float64)
        self.probe_frames = task.observe(task.previous_states(probe64), probe64).to(self.device)
        self.step = 0
        self.episode = 0
        self.updates = 0

    def _adam(self, net: ConvCrowd) -> torch.optim.Adam:
        cfg = self.config
        return torch.optim.Adam(net.params, lr=cfg.learning_rate, betas=cfg.adam_betas,
                                eps=cfg.adam_eps, foreach=False)

    # -- acting ------------------------------------------------------------------------------

    def q_values(self, frames: Tensor) -> Tensor:
        """Every member's Q at one frame pair per seed: ``[R, 2, H, W] -> [R, M, A]``."""
        frames = frames.to(self.device)
        with torch.inference_mode():
            return torch.stack([net.q_all(frames[i:i + 1])[:, 0]
                                for i, net in enumerate(self.nets)])

    def greedy_actions(self, frames: Tensor) -> Tensor:
        """The crowd's vote at ``frames [R, 2, H, W]`` as action values (CPU, float64)."""
        return self.actions[vote(self.q_values(frames)).cpu()]

    def _exploration(self, steps: int) -> tuple[Tensor, Tensor]:
        """Per seed, whether each step of this episode explores and its random action."""
        return exploration(self.explore_rngs, len(self.actions),
                           self.config.epsilon_at(self.step + np.arange(steps)))

    # -- one episode -------------------------------------------------------------------------

    def run_episode(self) -> CrowdDQNEpisode:
        """Act for one episode, then replay and update; evaluate when due."""
        cfg = self.config
        started = time.perf_counter()
        timings = dict.fromkeys(("act", "render", "update", "record", "evaluate"), 0.0)
        steps = min(cfg.steps_per_episode, cfg.total_steps - self.step)
        explore, random_actions = self._exploration(steps)
        first = self.replay.size
        state = self.env.state
        with acting_threads():
            self._act(steps, explore, random_actions, state)
        self.step += steps
        self.episode += 1
        timings["act"] = time.perf_counter() - started
        transitions = {k: v.clone() for k, v in self.replay.arrays(first).items()}
        updates, decisions, td_errors, losses = self._replays(timings)
        n = len(self.seeds)
        td_error = torch.stack(td_errors) if td_errors else torch.empty(0, n)
        loss = torch.stack(losses) if losses else torch.empty(0, n)
        evaluation = None
        if self.episode % cfg.evaluation_every == 0 or self.step >= cfg.total_steps:
            t0 = time.perf_counter()
            evaluation = self._evaluation_records()
            timings["evaluate"] = time.perf_counter() - t0
        wall_time = time.perf_counter() - started
        training_return = transitions["reward"].sum(1).cpu()
        training = [{"episode": self.episode, "step": self.step,
                     "return": float(training_return[i]),
                     "td_error": float(td_error[:, i].mean()) if len(td_error) else None,
                     "loss": loss[:, i].tolist(), "wall_time": wall_time,
                     "seconds": {k: round(v, 4) for k, v in timings.items()}}
                    for i in range(n)]
        return CrowdDQNEpisode(
            episode=self.episode, step=self.step, updates=updates, transitions=transitions,
            training=training, evaluation=evaluation, decisions=decisions, wall_time=wall_time,
            td_error=td_error, loss=loss, timings=timings)

    def _act(self, steps: int, explore: Tensor, random_actions: Tensor, state: Tensor) -> None:
        """Vote, tally, act and observe for ``steps`` steps from ``state``."""
        before = self._draw(self.previous)
        for t in range(steps):
            now = self._draw(state)  # each state drawn once: its frame is next step's previous
            greedy = vote(self.q_values(torch.stack((before, now), dim=1))).cpu()  # vote, tally
            action = torch.where(explore[:, t], random_actions[:, t], greedy)  # act
            next_state, reward = self.env.step(self.actions[action])
            self.replay.append(state, self.actions[action], reward, next_state)  # observe
            self.previous, state, before = state, next_state, now

    def _replays(self, timings: dict[str, float]) -> tuple[list, list, list, list]:
        """Sample, compute errors and update, ``replays_per_episode`` times: the checkpoints
        (``None`` where no weights are kept) and decision records after every update, and the
        TD errors before and after each replay."""
        cfg = self.config
        updates: list[dict[str, Tensor] | None] = []
        decisions: list[dict[str, Tensor]] = []
        td_errors, losses = [], []
        per_episode = cfg.replays_per_episode * cfg.adam_steps
        for _ in range(cfg.replays_per_episode):
            t0 = time.perf_counter()
            batch = self._sample()                                           # sample
            t1 = time.perf_counter()
            timings["render"] += t1 - t0
            targets = self._targets(batch)                                   # compute errors
            timings["update"] += time.perf_counter() - t1
            for k in range(cfg.adam_steps):                                  # update
                t1 = time.perf_counter()
                loss = self._adam_step(batch, targets)
                if k == 0:
                    td_errors.append(loss)
                self.updates += 1
                check_update(self.updates, self.seeds, td_loss=loss, weights=torch.cat(
                    [finite_rows(net.params) for net in self.nets]))  # else the run stops
                # Full weights every k updates, and after an episode's last update (a flush
                # may follow: the writer keeps that row so a resume continues exactly).
                keep = (self.updates % self.checkpoint_every == 0
                        or len(updates) == per_episode - 1)
                updates.append(self.checkpoint() if keep else None)
                t2 = time.perf_counter()
                timings["update"] += t2 - t1
                decisions.append(self.decision_record())
                timings["record"] += time.perf_counter() - t2
            losses.append(self._losses(batch, targets))
        return updates, decisions, td_errors, losses

    def _draw(self, states: Tensor) -> Tensor:
        """Grey frames ``[N, H, W]`` uint8 of states ``[N, D]`` on ``device`` (what
        ``task.observe`` stacks in pairs; drawing each state once, then pairing, is cheaper)."""
        return render_grey(states.to(self.device, torch.float64), self.task.physics,
                           self.task.screen)

    def _sample(self) -> dict[str, Tensor]:
        """Every member's own batch, rendered: ``frames`` and ``next_frames``
        ``[R, M, B, 2, H, W]`` uint8, ``reward`` and ``action`` (index) ``[R, M, B]``."""
        cfg = self.config
        r, m, b = len(self.seeds), cfg.ensemble_size, cfg.batch_size
        size = self.replay.size
        index = torch.from_numpy(np.stack([rng.integers(0, size, size=(m, b))
                                           for rng in self.sample_rngs]))
        batch = self.replay.gather(index)
        before = self.replay.gather(torch.clamp_min(index - 1, 0))["state"]
        # The first transition's state is the start state, its own previous state.
        before = torch.where((index == 0).to(self.device).unsqueeze(-1), batch["state"], before)
        d = self.task.state_dim
        drawn = self._draw(torch.cat([before.reshape(-1, d), batch["state"].reshape(-1, d),
                                      batch["next_state"].reshape(-1, d)]))
        previous, state, nxt = drawn.reshape(3, r * m * b, *drawn.shape[1:])
        frames = torch.stack((previous, state), dim=1)
        next_frames = torch.stack((state, nxt), dim=1)
        shape = (r, m, b, *frames.shape[1:])
        action = torch.bucketize(batch["action"].to(torch.float64),
                                 self.actions.to(self.device))  # action value -> index
        return {"frames": frames.reshape(shape), "next_frames": next_frames.reshape(shape),
                "reward": batch["reward"], "action": action}

    def _targets(self, batch: dict[str, Tensor]) -> Tensor:
        """``r + gamma max_a Q_member(s', a)`` from each member's current weights, ``[R, M, B]``
        (the task is continuing: every target bootstraps)."""
        with torch.no_grad():
            best = torch.stack([net.q_members(batch["next_frames"][i]).amax(-1)
                                for i, net in enumerate(self.nets)])
        return batch["reward"].to(best.dtype) + self.config.gamma * best

    def _td(self, i: int, batch: dict[str, Tensor], targets: Tensor) -> Tensor:
        """Seed ``i``'s squared TD errors, mean over each member's batch: ``[M]``."""
        q = self.nets[i].q_members(batch["frames"][i])
        chosen = q.gather(-1, batch["action"][i].unsqueeze(-1)).squeeze(-1)
        return (chosen - targets[i]).square().mean(-1)

    def _adam_step(self, batch: dict[str, Tensor], targets: Tensor) -> Tensor:
        """One Adam update of every seed. A seed's loss is the sum over its members of their
        mean squared TD errors, so each head gets its own gradient and the shared trunk the sum
        of all of them. Returns the mean over members before the update, ``[R]``."""
        out = []
        for i, opt in enumerate(self.optimisers):
            opt.zero_grad(set_to_none=True)
            per_member = self._td(i, batch, targets)
            per_member.sum().backward()
            opt.step()
            out.append(per_member.detach().mean())
        return torch.stack(out).cpu()

    def _losses(self, batch: dict[str, Tensor], targets: Tensor) -> Tensor:
        """The mean squared TD error (mean over members) at the current weights, ``[R]``."""
        with torch.no_grad():
            return torch.stack([self._td(i, batch, targets).mean()
                                for i in range(len(self.nets))]).cpu()

    def evaluate(self) -> dict[str, Tensor]:
        """Greedy crowd, fresh simulations from the start state, all seeds in lockstep."""
        with acting_threads():
            outcome = self.task.evaluate(self.greedy_actions, len(self.seeds),
                                         self.config.evaluation_steps)
        return {"return": outcome.returns, "first_up_step": outcome.first_up_step}

    def _evaluation_records(self) -> list[dict[str, Any]]:
        evaluated = self.evaluate()
        returns = evaluated["return"].tolist()
        first_up = evaluated["first_up_step"].tolist()
        return [{"episode": self.episode, "step": self.step, "update": self.updates,
                 "return": ret, "first_up_step": int(first_up[i]),
                 "solved": ret >= self.config.solved_threshold} for i, ret in enumerate(returns)]

    @property
    def done(self) -> bool:
        """Whether every training step has been taken."""
        return self.step >= self.config.total_steps

    # -- what is stored ------------------------------------------------------------------------

    def _moments(self, i: int) -> dict[str, Tensor]:
        """Seed ``i``'s Adam moments by parameter name (zeros before the first update)."""
        state = self.optimisers[i].state
        out = {}
        for name, p in zip(self.nets[i].names, self.nets[i].params):
            held = state.get(p, {})
            out[f"adam_m_{name}"] = held["exp_avg"] if "exp_avg" in held else torch.zeros_like(p)
            out[f"adam_v_{name}"] = (held["exp_avg_sq"] if "exp_avg_sq" in held
                                     else torch.zeros_like(p))
        return out

    def checkpoint(self) -> dict[str, Tensor]:
        """The current weights and Adam moments of every seed, ``{name: [R, ...]}`` (copies)."""
        per_seed = [{**net.state_dict(), **self._moments(i)} for i, net in enumerate(self.nets)]
        with torch.no_grad():
            return {k: torch.stack([s[k] for s in per_seed]).detach().cpu().clone()
                    for k in per_seed[0]}

    def decision_record(self) -> dict[str, Tensor]:
        """Each member's greedy action index on the probe grid ``greedy [R, M, P]`` and the
        crowd's vote ``decision [R, P]`` (int8); with ``record_q``, ``q [R, M, A, P]`` float16."""
        with torch.no_grad():
            q = torch.stack([net.q_all(self.probe_frames) for net in self.nets])  # [R, M, P, A]
        record = {"greedy": q.argmax(-1).to(torch.int8).cpu(),
                  "decision": vote(q.transpose(1, 2)).to(torch.int8).cpu()}
        if self.config.record_q:
            record["q"] = q.transpose(-1, -2).to(torch.float16).cpu()
        return record

    def stores(self) -> dict[str, StoreSpec]:
        """checkpoints.zarr (weights and Adam moments, every ``checkpoint_every`` updates and
        at every flush), replay.zarr (the physical states of every transition) and
        decisions.zarr (the probe-grid decisions after every update)."""
        net = self.nets[0]
        dims = net.array_dims()
        arrays = {}
        for name, p in zip(net.names, net.params):
            lead = ("update",) if name in net.shared else ("update", "member")
            shape = tuple(p.shape)
            part = "shared trunk" if name in net.shared else "heads"
            arrays[name] = ArraySpec((*lead, *dims[name]), shape, "float32", f"{name} ({part})")
        for name in list(arrays):
            spec = arrays[name]
            for moment, what in (("m", "first"), ("v", "second")):
                arrays[f"adam_{moment}_{name}"] = ArraySpec(
                    spec.dims, spec.shape, "float32", f"Adam's {what} moment of {name}")
        d = self.task.state_dim
        m, p, a = self.config.ensemble_size, len(self.probe_states), len(self.actions)
        records = {
            "greedy": ArraySpec(("update", "member", "probe"), (m, p), "int8",
                                "each member's greedy action index"),
            "decision": ArraySpec(("update", "probe"), (p,), "int8",
                                  "the crowd's vote (action index), as it acts"),
        }
        if self.config.record_q:
            records["q"] = ArraySpec(("update", "member", "action", "probe"), (m, a, p),
                                     "float16", "each member's Q of every action")
        return {
            "checkpoints.zarr": StoreSpec("checkpoints", arrays, CHECKPOINT_CHUNK),
            "replay.zarr": replay_spec(d),
            "decisions.zarr": StoreSpec("decisions", records, DECISION_CHUNK,
                                        fixed={"probe_state": self.probe_states.numpy()}),
        }

    def decision_model(self) -> dict[str, Any]:
        """run.json ``decision_model``: the crowd's CNN and how a state becomes its frames."""
        screen = self.task.settings().get("screen")
        return self.nets[0].describe({"frames": int(self.task.observation_shape[0]),
                                      "scale": PIXEL_SCALE, "previous": "linear",
                                      "screen": screen})

    def decision_records_grid(self) -> dict[str, Any]:
        """run.json ``decision_records.grid``: the probe states are this grid."""
        return dict(self.probe_meta)

    # -- exact resume ---------------------------------------------------------------------------

    def resume_state(self, index: int) -> dict[str, Any]:
        """What seed ``index`` needs, beside its checkpoints and replay, to continue exactly."""
        sim = self.env.get_state_dict()["state"][index]
        return {
            "step": self.step,
            "episode": self.episode,
            "updates": self.updates,
            "simulator_state": np.asarray(sim).tolist(),
            "previous_state": self.previous[index].tolist(),
            **stream_states(self.explore_rngs[index], self.sample_rngs[index]),
        }

    def restore(self, states: list[dict[str, Any]], checkpoint: dict[str, Tensor],
                transitions: dict[str, Tensor]) -> None:
        """Continue from saved per-seed states, the last checkpoint (weights and Adam moments)
        and the stored replay."""
        if len({s["step"] for s in states}) != 1:
            raise ValueError("the seeds of a lockstep group must resume from the same step")
        self.step = states[0]["step"]
        self.episode = states[0]["episode"]
        self.updates = states[0]["updates"]
        restore_streams(self.explore_rngs, self.sample_rngs, states)
        sim = self.env.get_state_dict()
        sim["state"] = np.array([s["simulator_state"] for s in states], dtype=np.float64)
        self.env.set_state_dict(sim)
        self.previous = torch.tensor([s["previous_state"] for s in states],
                                     dtype=self.env.state.dtype)
        for i, net in enumerate(self.nets):
            net.load({name: checkpoint[name][i] for name in net.names})
            self.optimisers[i] = self._adam(net)
            if self.updates > 0:
                opt = self.optimisers[i]
                for name, p in zip(net.names, net.params):
                    opt.state[p] = {
                        "step": torch.tensor(float(self.updates)),
                        "exp_avg": checkpoint[f"adam_m_{name}"][i].to(p.device).clone(),
                        "exp_avg_sq": checkpoint[f"adam_v_{name}"][i].to(p.device).clone()}
        self.replay = ReplayMemory(len(self.seeds), self.task.state_dim,
                                   capacity=max(transitions["state"].shape[1], 1024),
                                   device=self.device)
        self.replay.extend(transitions["state"], transitions["action"], transitions["reward"],
                           transitions["next_state"])
