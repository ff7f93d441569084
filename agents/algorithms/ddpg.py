"""DDPG with a crowd of critics (the paper's section 4): one actor, ``N_e`` critics.

Every critic has its own target network and samples its own minibatch; the actor maximises the
mean (or median) over critics of ``Q_i(s, pi(s))`` on a minibatch of its own; ``N_e = 1`` is
plain DDPG (Lillicrap et al. 2016). The critics are stacked tensors
(:class:`agents.core.critics.StackedCritics`): one batched matmul per layer for all of them, one
Adam step, Polyak averaging on the stacked targets.

One episode of :class:`CrowdDDPG`: act with the actor plus exploration noise (Gaussian by
default, Ornstein-Uhlenbeck in the paper preset) until the environment ends the episode or the
exploration cap (1600 steps) cuts it. With the ``step`` schedule (the default, Lillicrap's), one
optimiser update follows every step; with the ``episode`` schedule (the authors'),
``updates_per_episode`` updates follow the episode. Each update is: every critic ``i``
regresses ``Q_i(s, a)`` on ``r + gamma (1 - terminated) Q'_i(s', pi'(s'))`` (its own batch, its
own target ``Q'_i``, the target actor ``pi'``); then, at every ``policy_delay``-th update once
the first ``critic_warmup_updates`` are done, the actor ascends the combined ``Q_i(s, pi(s))``
of the updated critics and every target moves ``tau`` of the way to its network (the targets
move at every such update during the critic warm-up too).

The first ``warmup_steps`` steps (whole episodes) take uniformly random actions (the default)
or the initial actor's with the noise (the paper preset), and no update; ``probe_size`` of
their states, drawn without replacement, are the *probe set*. After every update the actor's
action and each critic's ``Q_i(s, pi(s))`` there are recorded (``decisions.zarr``); the full
weights (and targets and Adam moments, for an exact resume) every ``checkpoint_every`` updates
and at every flush. The settings (:mod:`agents.algorithms.ddpg_config`: the defaults that
learn, and the paper's as the preset ``paper``) and their measurements are in
``docs/reproduction.md`` (BipedalWalker).

A learner trains one seed (a lockstep group of one): the environment's episodes have their own
lengths, so seeds cannot share a step count.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.algorithms.ddpg_config import (
    COMBINES,
    NOISES,
    PRESETS,
    SCHEDULES,
    WARMUP_POLICIES,
    DDPGConfig,
)
from agents.core.critics import (
    Actor,
    StackedCritics,
    copy_params,
    critic_values,
    flush_denormals,
)
from agents.core.divergence import check_update
from agents.core.layout import ArraySpec, StoreSpec
from agents.core.learner import EpisodeResult
from agents.core.replay import RingReplay
from agents.core.saturation import episode_saturation
from agents.core.streams import (
    acting_threads,
    ou_path,
    restore_streams,
    seed_streams,
    stream_states,
)

__all__ = ["DDPGConfig", "CrowdDDPG", "ddpg_for", "PRESETS", "SCHEDULES", "COMBINES",
           "WARMUP_POLICIES", "NOISES"]

SEED_SALT = 12
"""Keys this learner's random streams (:func:`agents.core.streams.seed_streams`)."""
CHECKPOINT_CHUNK = 1
"""Weight rows per zarr chunk (a row of ten critics, their targets and Adam moments is ~23 MB)."""
DECISION_CHUNK = 100
TRANSITION_CHUNK = 10_000


def ddpg_for(task: Any, config: DDPGConfig, seed: int,
             device: torch.device | str = "cpu") -> CrowdDDPG:
    """A :class:`CrowdDDPG` of ``config`` on a gym Box ``task`` (:class:`GymBoxTask`)."""
    return CrowdDDPG(config, seed, task=task, device=device)


def _derived_seed(*key: int) -> int:
    """A 31-bit integer seed for an environment reset, from ``key`` (run seed, salt, ...)."""
    return int(np.random.SeedSequence(list(key)).generate_state(1)[0] >> np.uint32(1))


class CrowdDDPG:
    """One seed of the crowd DDPG on a gym Box task (a lockstep group of one)."""

    def __init__(self, config: DDPGConfig, seed: int, *, task: Any,
                 device: torch.device | str = "cpu"):
        self.config = config
        self.seeds = [int(seed)]
        self.seed = int(seed)
        self.task = task
        self.device = torch.device(device)
        self.checkpoint_every = config.checkpoint_every
        init, self.explore_rng, self.sample_rng = seed_streams(self.seed, SEED_SALT)
        generator = torch.Generator().manual_seed(init)
        low, high = task.action_space["low"], task.action_space["high"]
        s, a = task.state_dim, len(low)
        self.actor = Actor(s, low, high, config.hidden, generator=generator, device=self.device)
        self.critics = StackedCritics(config.ensemble_size, s, a, config.hidden,
                                      generator=generator, device=self.device,
                                      action_layer=config.critic_action_layer)
        self.target_actor = copy_params(self.actor.params)
        self.target_critics = copy_params(self.critics.params)
        self.actor_opt = self._adam(self.actor.params, config.actor_learning_rate, 0.0)
        self.critic_opt = self._adam(self.critics.params, config.critic_learning_rate,
                                     config.critic_weight_decay)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.half_range = (self.high - self.low) / 2
        self.env = task.make(max_episode_steps=task.exploration_steps)
        self.capacity = min(config.replay_capacity, config.total_steps + task.exploration_steps)
        if self.capacity < config.warmup_steps + task.exploration_steps:
            raise ValueError(f"replay_capacity {config.replay_capacity} cannot hold the warm-up "
                             f"({config.warmup_steps} steps and an episode of up to "
                             f"{task.exploration_steps}): give at least "
                             f"{config.warmup_steps + task.exploration_steps}")
        shapes = {"state": (s,), "action": (a,), "reward": (), "next_state": (s,),
                  "terminated": ()}
        self.replay = RingReplay(self.capacity, shapes, self.device)
        self.probe_states: Tensor | None = None
        self.probe_from = 0
        self.step = 0
        self.episode = 0
        self.updates = 0

    @staticmethod
    def _adam(params: list[Tensor], lr: float, weight_decay: float) -> torch.optim.Adam:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, foreach=True)

    # -- the replay ------------------------------------------------------------------------------

    @property
    def transitions(self) -> int:
        """Transitions ever stored (the replay holds the last ``capacity`` of them)."""
        return self.replay.count

    @transitions.setter
    def transitions(self, value: int) -> None:
        self.replay.count = int(value)

    @property
    def replay_size(self) -> int:
        """Transitions the replay holds."""
        return self.replay.size

    # -- acting ----------------------------------------------------------------------------------

    def act(self, observations: Tensor) -> Tensor:
        """The deterministic actor at ``observations [N, S]`` -> actions ``[N, A]`` (float32)."""
        with torch.inference_mode():
            return self.actor(observations.to(self.device, torch.float32)).cpu()

    def run_episode(self) -> EpisodeResult:
        """Act for one episode (updating after every step with the ``step`` schedule), then
        update (``episode`` schedule); evaluate when due. Denormals are flushed to zero."""
        with flush_denormals():
            return self._episode()

    def _episode(self) -> EpisodeResult:
        cfg = self.config
        started = time.perf_counter()
        timings = dict.fromkeys(("act", "update", "record", "evaluate"), 0.0)
        updates: list[dict[str, Tensor] | None] = []
        decisions: list[dict[str, Tensor]] = []
        losses: list[tuple[float, float]] = []
        warm = self.probe_states is not None  # the warm-up's episodes update nothing
        episode = self._act(updates, decisions, losses, timings)
        self.episode += 1
        self.step += len(episode["reward"])
        self.replay.store(episode)
        if not warm and self.transitions >= cfg.warmup_steps:
            first = self.replay.fields["state"][:self.transitions].cpu()
            self._choose_probe(first, self.transitions)
        if cfg.schedule == "episode" and warm:
            for _ in range(cfg.updates_per_episode):
                self._update_and_record(updates, decisions, losses, timings)
        if updates and updates[-1] is None:  # a flush may follow: keep the last weights
            updates[-1] = self.checkpoint()
        evaluation = None
        if self.episode % cfg.evaluation_every == 0:
            t0 = time.perf_counter()
            evaluation = [self.evaluate()]
            timings["evaluate"] = time.perf_counter() - t0
        wall_time = time.perf_counter() - started
        critic = [c for c, _ in losses]
        actor = [a for _, a in losses if a is not None]  # updates that stepped the actor
        training = [{"episode": self.episode, "step": self.step,
                     "return": float(np.sum(episode["reward"], dtype=np.float64)),
                     "length": int(len(episode["reward"])),
                     "terminated": bool(episode["terminated"][-1]),
                     "updates": len(losses),
                     "critic_loss": float(np.mean(critic)) if critic else None,
                     "actor_loss": float(np.mean(actor)) if actor else None,
                     "wall_time": wall_time,
                     "seconds": {k: round(v, 4) for k, v in timings.items()}}]
        transitions = {k: torch.from_numpy(np.asarray(v, dtype=np.float32 if k != "terminated"
                                                      else np.uint8)).unsqueeze(0)
                       for k, v in episode.items()}
        return EpisodeResult(episode=self.episode, step=self.step, updates=updates,
                             transitions=transitions, training=training, evaluation=evaluation,
                             decisions=decisions, wall_time=wall_time,
                             extra=episode_saturation(decisions, self.low, self.high))

    def _act(self, updates: list, decisions: list, losses: list,
             timings: dict[str, float]) -> dict[str, np.ndarray]:
        """One exploration episode from a reset seeded by (seed, episode)."""
        cfg, task = self.config, self.task
        cap = task.exploration_steps
        if cfg.noise == "ou":
            noise = ou_path(self.explore_rng, cap, len(self.low), cfg.ou_theta, cfg.ou_sigma)
        else:  # one draw per episode of the same size: its length never depends on the episode
            noise = cfg.noise_sigma * self.explore_rng.standard_normal((cap, len(self.low)))
        noise *= self.half_range
        uniform = self.probe_states is None and cfg.warmup_policy == "uniform"
        if uniform:  # the warm-up: uniformly random actions, from the exploration stream
            random_actions = self.explore_rng.uniform(self.low, self.high, (cap, len(self.low)))
        # A fresh environment every episode: a reused Box2D world keeps state across resets
        # (contacts, proxy order), so the same seed would not give the same episode after a
        # resume. Making one costs ~4 ms.
        self.env.close()
        self.env = task.make(max_episode_steps=cap)
        obs, _ = self.env.reset(seed=_derived_seed(self.seed, SEED_SALT, 1, self.episode))
        rows: dict[str, list] = {k: [] for k in ("state", "action", "reward", "next_state",
                                                 "terminated")}
        per_step = cfg.schedule == "step"
        t0 = time.perf_counter()
        for t in range(cap):
            if uniform:
                action = random_actions[t]
            else:
                with acting_threads(), torch.inference_mode():
                    mean = self.actor(torch.as_tensor(obs, dtype=torch.float32,
                                                      device=self.device)[None])[0]
                action = np.clip(mean.double().cpu().numpy() + noise[t], self.low, self.high)
            nxt, reward, terminated, truncated, _ = self.env.step(action.astype(np.float32))
            for name, value in (("state", obs), ("action", action), ("reward", reward),
                                ("next_state", nxt), ("terminated", terminated)):
                rows[name].append(value)
            obs = nxt
            if per_step and self.probe_states is not None:
                self._store_step(rows)
                timings["act"] += time.perf_counter() - t0
                self._update_and_record(updates, decisions, losses, timings)
                t0 = time.perf_counter()
            if terminated or truncated:
                break
        timings["act"] += time.perf_counter() - t0
        episode = {k: np.asarray(v) for k, v in rows.items()}
        if per_step and self.probe_states is not None:
            self.transitions -= len(episode["reward"])  # stored step by step: store it once
        return episode

    def _store_step(self, rows: dict[str, list]) -> None:
        """With the ``step`` schedule, put the step just taken into the replay at once (the
        episode is stored again, whole, at its end, over the same slots)."""
        self.replay.store({k: np.asarray(v[-1:]) for k, v in rows.items()})

    # -- updates ---------------------------------------------------------------------------------

    def _update_and_record(self, updates: list, decisions: list, losses: list,
                           timings: dict[str, float]) -> None:
        t0 = time.perf_counter()
        losses.append(self._update())
        self.updates += 1
        updates.append(self.checkpoint() if self.updates % self.checkpoint_every == 0 else None)
        t1 = time.perf_counter()
        timings["update"] += t1 - t0
        decisions.append(self.decision_record())
        timings["record"] += time.perf_counter() - t1
        critic_loss, actor_loss = losses[-1]  # a non-finite update stops the run
        stepped = {} if actor_loss is None else {"actor_loss": [actor_loss]}  # a delayed actor
        check_update(self.updates, self.seeds, critic_loss=[critic_loss], **stepped,
                     weights=[*self.actor.params, *self.critics.params],
                     decision_records=[*decisions[-1].values()])

    def _combine(self, q: Tensor) -> Tensor:
        return q.mean(0) if self.config.combine == "mean" else q.median(0).values

    def _update(self) -> tuple[float, float]:
        """One optimiser update of the critics, the actor and the targets; the critics' mean
        squared TD error (mean over critics) and the actor's loss, before the update."""
        cfg = self.config
        m = cfg.ensemble_size
        batch = self.replay.sample(self.sample_rng, (m + 1, cfg.batch_size))  # critics', actor's
        with torch.no_grad():
            nxt = batch["next_state"][:m]
            target_action = self._target_actor(nxt)
            target_q = self._target_critics(nxt, target_action)
            y = batch["reward"][:m] + cfg.gamma * (1 - batch["terminated"][:m]) * target_q
        q = self.critics(batch["state"][:m], batch["action"][:m])
        td = (q - y).square().mean(1)  # [M]: every critic's own mean squared error
        self.critic_opt.zero_grad(set_to_none=True)
        td.sum().backward()
        self.critic_opt.step()
        k = self.updates + 1  # this update's index
        if k % cfg.policy_delay:  # TD3's delay: the critics alone this time
            return float(td.detach().mean()), None
        actor_loss = None
        if k > cfg.critic_warmup_updates:
            states = batch["state"][m]
            for p in self.critics.params:  # the actor's step needs no gradient of the critics
                p.requires_grad_(False)
            try:
                actor_loss = -self._combine(self.critics.on_shared(states,
                                                                   self.actor(states))).mean()
                self.actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                self.actor_opt.step()
            finally:
                for p in self.critics.params:
                    p.requires_grad_(True)
        with torch.no_grad():
            for target, online in ((self.target_critics, self.critics.params),
                                   (self.target_actor, self.actor.params)):
                for t, p in zip(target, online):
                    t.lerp_(p, cfg.tau)
        return (float(td.detach().mean()),
                None if actor_loss is None else float(actor_loss.detach()))

    def _target_actor(self, states: Tensor) -> Tensor:
        """The target actor on ``states [M, B, S]``."""
        h = states
        n = len(self.target_actor) // 2
        for k in range(n):
            h = h @ self.target_actor[2 * k] + self.target_actor[2 * k + 1]
            h = torch.relu(h) if k < n - 1 else torch.tanh(h)
        return self.actor.low + (h + 1) * (0.5 * (self.actor.high - self.actor.low))

    def _target_critics(self, states: Tensor, actions: Tensor) -> Tensor:
        return critic_values(self.target_critics, states, actions, self.critics.action_layer)

    # -- evaluation ------------------------------------------------------------------------------

    def evaluation_seed(self, episode: int) -> int:
        """The seed the evaluation after ``episode`` resets its environment with."""
        return _derived_seed(self.seed, SEED_SALT, 2, episode)

    def evaluate(self) -> dict[str, Any]:
        """The deterministic actor for one episode of ``evaluation_steps`` on a fresh
        environment: the evaluation record (``docs/run-format.md``)."""
        task = self.task
        env = task.make(max_episode_steps=task.evaluation_steps)
        env_seed = self.evaluation_seed(self.episode)
        try:
            obs, _ = env.reset(seed=env_seed)
            hull = getattr(env.unwrapped, "hull", None)
            start = float(hull.position.x) if hull is not None else None
            rewards = []
            terminated = False
            for _ in range(task.evaluation_steps):
                with acting_threads(), torch.inference_mode():
                    action = self.actor(torch.as_tensor(obs, dtype=torch.float32,
                                                        device=self.device)[None])[0]
                obs, reward, terminated, truncated, _ = env.step(action.cpu().numpy())
                rewards.append(float(reward))
                if terminated or truncated:
                    break
            distance = traversed = None
            if hull is not None:
                end = float(env.unwrapped.hull.position.x)
                distance = end - start
                traversed = bool(terminated and not env.unwrapped.game_over and end > start)
        finally:
            env.close()
        ret = float(np.sum(rewards, dtype=np.float64))
        return {"episode": self.episode, "step": self.step, "update": self.updates,
                "return": ret, "length": len(rewards), "distance": distance,
                "traversed": traversed, "solved": ret >= self.config.solved_threshold,
                "env_seed": env_seed, "rewards": [round(r, 6) for r in rewards]}

    @property
    def done(self) -> bool:
        """Whether the step budget is spent (checked between episodes)."""
        return self.step >= self.config.total_steps

    # -- the probe set and the records -------------------------------------------------------------

    def _choose_probe(self, states: Tensor, probe_from: int) -> None:
        """``probe_size`` of the first ``probe_from`` transitions' states (the warm-up's),
        drawn without replacement (kept in time order) by a generator of their own."""
        self.probe_from = probe_from
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, SEED_SALT, 3]))
        pick = np.sort(rng.choice(probe_from, size=self.config.probe_size, replace=False))
        self.probe_states = states[torch.from_numpy(pick)].to(self.device, torch.float32).clone()

    def prepare(self) -> list[EpisodeResult]:
        """The warm-up episodes (before the run's stores exist, since the probe set is drawn
        from them): their results, in order, for the driver to write after update 0."""
        results = []
        while self.probe_states is None:
            results.append(self.run_episode())
        self.task.choose_grid(self.probe_states.cpu().numpy().astype(np.float64))
        return results

    def decision_record(self) -> dict[str, Tensor]:
        """The actor's action ``action [1, A, P]`` and every critic's ``Q_i(s, pi(s))``
        ``critic_q [1, M, P]`` at the probe states (float32)."""
        with torch.no_grad():
            actions = self.actor(self.probe_states)
            q = self.critics.on_shared(self.probe_states, actions)
        return {"action": actions.T.unsqueeze(0).cpu(), "critic_q": q.unsqueeze(0).cpu()}

    # -- what is stored --------------------------------------------------------------------------

    def _names(self) -> list[tuple[str, Tensor, bool]]:
        """(name, tensor, shared) of every stored array, in the stored order."""
        out = [(n, p, True) for n, p in zip(self.actor.names, self.actor.params)]
        out += [(n, p, False) for n, p in zip(self.critics.names, self.critics.params)]
        out += [(f"target_{n}", p, True) for n, p in zip(self.actor.names, self.target_actor)]
        out += [(f"target_{n}", p, False)
                for n, p in zip(self.critics.names, self.target_critics)]
        for opt, names, params, shared in (
                (self.actor_opt, self.actor.names, self.actor.params, True),
                (self.critic_opt, self.critics.names, self.critics.params, False)):
            for n, p in zip(names, params):
                held = opt.state.get(p, {})
                out.append((f"adam_m_{n}", held.get("exp_avg", torch.zeros_like(p)), shared))
                out.append((f"adam_v_{n}", held.get("exp_avg_sq", torch.zeros_like(p)), shared))
        return out

    def checkpoint(self) -> dict[str, Tensor]:
        """Every stored array ``{name: [1, ...]}`` (copies on the CPU)."""
        with torch.no_grad():
            return {n: t.detach().unsqueeze(0).cpu().clone() for n, t, _ in self._names()}

    def stores(self) -> dict[str, StoreSpec]:
        """checkpoints.zarr (actor, critics, targets, Adam moments), replay.zarr (every
        transition, with ``terminated``) and decisions.zarr (the probe records)."""
        dims = {**self.actor.array_dims(), **self.critics.array_dims()}
        arrays = {}
        for name, tensor, shared in self._names():
            base = name.removeprefix("target_").removeprefix("adam_m_").removeprefix("adam_v_")
            lead = ("update",) if shared else ("update", "member")
            shape = tuple(tensor.shape)
            what = ("the target of " + base if name.startswith("target_")
                    else f"Adam's {'first' if name.startswith('adam_m_') else 'second'} moment "
                    f"of {base}" if name.startswith("adam_") else base)
            arrays[name] = ArraySpec((*lead, *dims[base]), shape, "float32", what)
        s, a = self.task.state_dim, len(self.low)
        m, p = self.config.ensemble_size, len(self.probe_states)
        replay = {
            "state": ArraySpec(("transition", "variable"), (s,)),
            "action": ArraySpec(("transition", "action_dim"), (a,)),
            "reward": ArraySpec(("transition",), ()),
            "next_state": ArraySpec(("transition", "variable"), (s,)),
            "terminated": ArraySpec(("transition",), (), "uint8",
                                    "1 where the environment ended the episode (no bootstrap)"),
        }
        records = {
            "action": ArraySpec(("update", "action_dim", "probe"), (a, p), "float32",
                                "the actor's action at each probe state"),
            "critic_q": ArraySpec(("update", "member", "probe"), (m, p), "float32",
                                  "each critic's Q_i(s, pi(s))"),
        }
        return {
            "checkpoints.zarr": StoreSpec("checkpoints", arrays, CHECKPOINT_CHUNK),
            "replay.zarr": StoreSpec("transitions", replay, TRANSITION_CHUNK),
            "decisions.zarr": StoreSpec("decisions", records, DECISION_CHUNK,
                                        fixed={"probe_state": self.probe_states.cpu().numpy()}),
        }

    def decision_model(self) -> dict[str, Any]:
        """run.json ``decision_model`` (kind ``actor-critics``): the actor and the critics."""
        return {"kind": "actor-critics", "actor": self.actor.describe(),
                "critic": self.critics.describe(), "combine": self.config.combine,
                "shared": list(self.actor.names),
                "parameters": [*self.actor.names, *self.critics.names], "output": "q"}

    def decision_records(self) -> dict[str, Any]:
        """run.json ``decision_records``: the probe set and where it came from."""
        return {"store": "decisions.zarr", "probe": "probe_state", "every": 1,
                "records": ["action", "critic_q"],
                "probe_from": {"transitions": int(self.probe_from),
                               "rule": "probe_size states of the warm-up's first "
                                       "probe_from transitions, drawn without replacement"}}

    # -- exact resume ----------------------------------------------------------------------------

    def resume_state(self, index: int) -> dict[str, Any]:
        """What the run needs, beside its checkpoint and replay, to continue exactly."""
        return {"step": self.step, "episode": self.episode, "updates": self.updates,
                "transitions": self.transitions, "probe_from": self.probe_from,
                **stream_states(self.explore_rng, self.sample_rng)}

    def restore(self, states: list[dict[str, Any]], checkpoint: dict[str, Tensor],
                transitions: dict[str, Tensor]) -> None:
        """Continue from the saved state, the last checkpoint (every array) and the replay."""
        (state,) = states
        self.step, self.episode = int(state["step"]), int(state["episode"])
        self.updates = int(state["updates"])
        restore_streams([self.explore_rng], [self.sample_rng], states)
        stored = {k: v[0] for k, v in transitions.items()}
        total = int(stored["reward"].shape[0])
        keep = max(0, total - self.capacity)
        self.transitions = keep
        self.replay.store({k: v[keep:].numpy() for k, v in stored.items()})
        if int(state["probe_from"]):
            self._choose_probe(stored["state"], int(state["probe_from"]))
        with torch.no_grad():
            for name, tensor, _ in self._names():
                if not name.startswith("adam_"):
                    tensor.copy_(checkpoint[name][0].to(tensor.device))
        cfg = self.config  # the actor has stepped at every policy_delay-th update after the
        stepped = max(0, self.updates // cfg.policy_delay  # critics' warm-up
                      - cfg.critic_warmup_updates // cfg.policy_delay)
        for opt, names, params, steps in (
                (self.actor_opt, self.actor.names, self.actor.params, stepped),
                (self.critic_opt, self.critics.names, self.critics.params, self.updates)):
            if steps == 0:
                continue
            for n, p in zip(names, params):
                opt.state[p] = {"step": torch.tensor(float(steps)),
                                "exp_avg": checkpoint[f"adam_m_{n}"][0].to(p.device).clone(),
                                "exp_avg_sq": checkpoint[f"adam_v_{n}"][0].to(p.device).clone()}
