"""The environment steps, episodes and evaluations of :class:`agents.sb3.RecordRun`: a
mixin of the recorder's logic (:class:`agents.sb3.recorder.Recording`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from agents.sb3.common import (
    FLUSH_BYTES,
    SEED_SALT,
    derived_seed,
)


class EvaluationMixin:
    """The recorder's environment steps and evaluations (part of :class:`Recording`)."""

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
            self._keep_evaluated()
        if self._group is not None and (step - self.last_flush >= self.flush_every
                                        or self.buffered >= FLUSH_BYTES
                                        or len(self.rows) >= self.flush_rows):
            self._flush()
        return True

    def _keep_evaluated(self) -> None:
        """Keep the weights of the update just evaluated, so that every evaluation can be
        rolled out again (``volatility movie``): with ``weights="probe"`` an update between two
        kept checkpoints gets its weights by a flush now (the format keeps the last update
        before each flush; the networks have not moved since it, as evaluations are made
        between ``train`` calls)."""
        evaluated = self.updates - 1
        if self._group is not None and self.rows and evaluated % self.every:
            self._flush()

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
                env_seed = derived_seed(self.seed, SEED_SALT, 2, index)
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
