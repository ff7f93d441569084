"""The training driver over the Learner protocol: a second, tiny learner (linear Q-learning,
whose store has no member dim) trains, flushes, is stopped and resumes bit-identically; the
task registry and the --device refusals."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import zarr

from agents.core.driver import plan_runs, run_metadata, train, train_swingup
from agents.core.learner import EpisodeResult, Learner
from agents.core.store import ArraySpec, RunStoreError, StoreSpec, read_run_json
from agents.tasks.swingup import SwingUpPhysics, SwingUpTask

ROOT = Path(__file__).resolve().parents[1]


# --- a second learner: linear Q-learning with one weight matrix per seed ------------------------


@dataclass(frozen=True)
class LinearQConfig:
    """Semi-gradient Q-learning of a linear Q over fixed features, one TD step per episode."""

    total_steps: int = 600
    steps_per_episode: int = 100
    learning_rate: float = 0.05
    gamma: float = 0.9
    epsilon: float = 0.2

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LinearQConfig:
        return cls(**values)


def features(states: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` -> ``[..., 6]``: a bias, the scaled cart state and the pole angle's cos, sin."""
    x, v, theta, w = states.to(torch.float32).unbind(-1)
    return torch.stack([torch.ones_like(x), x / 2.2, v / 6, torch.cos(theta), torch.sin(theta),
                        w / 14], dim=-1)


class LinearQ:
    """``len(seeds)`` linear Q-learners in lockstep: Q(s, a) = weights[a] . features(s)."""

    checkpoint_every = 1

    def __init__(self, config: LinearQConfig, seeds: list[int], task: SwingUpTask):
        self.config, self.seeds, self.task = config, list(seeds), task
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.weights = torch.stack([torch.from_numpy(r.normal(0, 0.1, (3, 6)).astype(np.float32))
                                    for r in self.rngs])
        self.actions = torch.tensor(task.action_values, dtype=torch.float64)
        self.env = task.batch(len(seeds))
        self.replay = {k: torch.empty(len(seeds), 0, *s) for k, s in
                       (("state", (4,)), ("action", ()), ("reward", ()), ("next_state", (4,)))}
        self.step = self.episode = 0

    @property
    def done(self) -> bool:
        return self.step >= self.config.total_steps

    def q(self, states: torch.Tensor) -> torch.Tensor:
        return torch.einsum("raf,r...f->r...a", self.weights, features(states))

    def run_episode(self) -> EpisodeResult:
        cfg = self.config
        steps = min(cfg.steps_per_episode, cfg.total_steps - self.step)
        draws = [(r.random(steps) < cfg.epsilon, r.integers(0, 3, steps)) for r in self.rngs]
        rows = []
        state = self.env.state
        for t in range(steps):
            greedy = self.q(state).argmax(-1)
            action = torch.tensor([int(d[1][t]) if d[0][t] else int(g)
                                   for d, g in zip(draws, greedy)])
            next_state, reward = self.env.step(self.actions[action])
            rows.append((state, self.actions[action], reward, next_state))
            state = next_state
        new = {k: torch.stack([r[i] for r in rows], 1).float()
               for i, k in enumerate(("state", "action", "reward", "next_state"))}
        self.replay = {k: torch.cat([self.replay[k], new[k]], 1) for k in new}
        # One semi-gradient TD step on everything stored.
        s, a, r, s2 = (self.replay[k] for k in ("state", "action", "reward", "next_state"))
        index = (a + 1).long()
        target = r + cfg.gamma * self.q(s2).amax(-1)
        error = target - self.q(s).gather(-1, index[..., None])[..., 0]
        grad = torch.zeros_like(self.weights)
        grad.scatter_add_(1, index[..., None].expand(*index.shape, 6),
                          error[..., None] * features(s))
        self.weights = self.weights + cfg.learning_rate * grad / s.shape[1]
        self.step += steps
        self.episode += 1
        returns = new["reward"].sum(1).tolist()
        return EpisodeResult(
            episode=self.episode, step=self.step, updates=[self.checkpoint()], transitions=new,
            training=[{"episode": self.episode, "step": self.step, "return": ret}
                      for ret in returns],
            evaluation=[{"episode": self.episode, "step": self.step, "return": ret,
                         "solved": ret >= self.task.solved_threshold} for ret in returns])

    def stores(self) -> dict[str, StoreSpec]:
        return {
            "checkpoints.zarr": StoreSpec("checkpoints", {
                "weights": ArraySpec(("update", "action", "feature"), (3, 6))}, 50),
            "replay.zarr": StoreSpec("transitions", {
                "state": ArraySpec(("transition", "variable"), (4,)),
                "action": ArraySpec(("transition",), ()),
                "reward": ArraySpec(("transition",), ()),
                "next_state": ArraySpec(("transition", "variable"), (4,))}, 10_000),
        }

    def checkpoint(self) -> dict[str, torch.Tensor]:
        return {"weights": self.weights}

    def decision_record(self) -> None:
        return None

    def decision_model(self) -> dict[str, Any]:
        return {"kind": "linear", "features": ["1", "x/2.2", "x_dot/6", "cos theta",
                                               "sin theta", "theta_dot/14"]}

    def resume_state(self, index: int) -> dict[str, Any]:
        return {"step": self.step, "episode": self.episode,
                "simulator_state": self.env.get_state_dict()["state"][index].tolist(),
                "rng": self.rngs[index].bit_generator.state}

    def restore(self, states, checkpoint, transitions) -> None:
        self.step, self.episode = states[0]["step"], states[0]["episode"]
        for rng, saved in zip(self.rngs, states):
            rng.bit_generator.state = saved["rng"]
        sim = self.env.get_state_dict()
        sim["state"] = np.array([s["simulator_state"] for s in states])
        self.env.set_state_dict(sim)
        self.weights = checkpoint["weights"].clone()
        self.replay = {k: v.clone() for k, v in transitions.items()}


TASK = SwingUpTask(SwingUpPhysics(version=1))
SEEDS = [3, 5]
NAMES = ["swingup-linearq-s3", "swingup-linearq-s5"]


def train_linear(out: Path, config: LinearQConfig = LinearQConfig(), **options) -> list[Path]:
    return train(LinearQ(config, SEEDS, TASK), TASK, out, NAMES, algorithm="linearq", **options)


def arrays(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for store in ("checkpoints.zarr", "replay.zarr"):
        group = zarr.open_group(path / store, mode="r")
        out.update({f"{store}/{k}": np.asarray(group[k][:]) for k in group.array_keys()})
    return out


def test_a_learner_without_a_member_dim_trains_through_the_driver(tmp_path):
    assert isinstance(LinearQ(LinearQConfig(), SEEDS, TASK), Learner)
    paths = train_linear(tmp_path, flush_every=2)
    assert [p.name for p in paths] == NAMES
    meta = read_run_json(paths[0])
    assert meta["status"] == "complete" and meta["format_version"] == 2
    assert meta["algorithm"] == "linearq" and meta["config"] == LinearQConfig().to_dict()
    assert meta["task"] == TASK.to_meta() and meta["action_space"] == TASK.action_space
    assert meta["decision_model"]["kind"] == "linear" and meta["ensemble_size"] == 1
    assert meta["stores"]["checkpoints.zarr"]["arrays"]["weights"]["dims"] == [
        "update", "action", "feature"]
    # 6 episodes, one update each, plus the initial weights; flushed every 2 episodes.
    assert meta["counts"]["updates"] == 7 and meta["counts"]["transitions"] == 600
    assert meta["counts"]["flushes"] == 3 and meta["counts"]["evaluations"] == 6
    stored = arrays(paths[1])
    assert stored["checkpoints.zarr/weights"].shape == (7, 3, 6)
    assert stored["checkpoints.zarr/update"].tolist() == list(range(7))
    assert stored["replay.zarr/state"].shape == (600, 4)
    # Each run holds its own seed's weights, the first row the initial ones.
    first = LinearQ(LinearQConfig(), SEEDS, TASK).weights[1].numpy()
    np.testing.assert_array_equal(stored["checkpoints.zarr/weights"][0], first)
    records = (paths[1] / "training.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in records] == [100, 200, 300, 400, 500, 600]


def test_stopped_and_resumed_it_is_bit_identical_and_extends_exactly(tmp_path):
    reference = train_linear(tmp_path / "ref", flush_every=10)
    train_linear(tmp_path / "run", flush_every=1, stop_after_episodes=2)
    meta = read_run_json(tmp_path / "run" / NAMES[0])
    assert meta["status"] == "running" and meta["resume"]["step"] == 200
    resumed = train_linear(tmp_path / "run", resume=True, flush_every=1, stop_after_episodes=3)
    resumed = train_linear(tmp_path / "run", resume=True, flush_every=1)
    for a, b in zip(reference, resumed):
        want, got = arrays(a), arrays(b)
        assert want.keys() == got.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert (a / "evaluation.jsonl").read_text() == (b / "evaluation.jsonl").read_text()
    # Complete runs extend to more steps exactly like training that long from the start.
    longer = LinearQConfig(total_steps=800)
    extended = train_linear(tmp_path / "run", longer, resume=True)
    direct = train_linear(tmp_path / "direct", longer)
    for a, b in zip(direct, extended):
        want, got = arrays(a), arrays(b)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_a_resume_names_a_changed_learner_or_task_setting(tmp_path):
    train_linear(tmp_path, stop_after_episodes=1)
    config = LinearQConfig(gamma=0.5)
    paths = [tmp_path / n for n in NAMES]
    with pytest.raises(RunStoreError, match=r"was trained with gamma = 0.9, not 0.5"):
        plan_runs(config, TASK, SEEDS, paths, resume=True)
    other = SwingUpTask(SwingUpPhysics(version=2))
    with pytest.raises(RunStoreError, match=r"was trained with task.version = 1, not 2;"):
        plan_runs(LinearQConfig(), other, SEEDS, paths, resume=True)
    elastic = SwingUpTask(SwingUpPhysics(version=1, restitution=1.0))
    with pytest.raises(RunStoreError, match=r"task.restitution = 0.5, not 1.0"):
        plan_runs(LinearQConfig(), elastic, SEEDS, paths, resume=True)
    assert plan_runs(LinearQConfig(), TASK, SEEDS, paths, resume=True).action == "resume"
    with pytest.raises(RunStoreError, match="already exists"):
        plan_runs(LinearQConfig(), TASK, SEEDS, paths)


def test_run_metadata_keeps_the_learner_config_apart_from_the_task():
    from agents.algorithms.crowdq import CrowdQConfig, crowdq_for

    config = CrowdQConfig(ensemble_size=2, total_steps=10)
    learner = crowdq_for(TASK, config, [0])
    meta = run_metadata(learner, TASK, 0, [0], 1, "crowdq")
    assert "physics" not in meta["config"] and meta["config"] == config.to_dict()
    assert meta["task"]["settings"]["version"] == 1 and meta["ensemble_size"] == 2
    assert "network" not in meta and "environment" not in meta
    assert meta["decision_model"]["inputs"][0] == {"name": "x", "scale": 2.2}


def test_crowdq_decision_records_are_written_per_update(tmp_path):
    from agents.algorithms.crowdq import CrowdQConfig

    config = CrowdQConfig(ensemble_size=2, total_steps=200, steps_per_episode=100,
                          replays_per_episode=2, batch_size=32, scg_iterations=2,
                          evaluation_steps=20)
    probe = np.array([[0.0, 0.0, math.pi, 0.0], [0.0, 0.0, 0.2, 0.0]])
    (path,) = train_swingup(config, [1], tmp_path, physics=SwingUpPhysics(version=1),
                            probe_states=probe, threads=1)
    meta = read_run_json(path)
    assert meta["decision_records"]["records"] == ["greedy"]
    assert meta["counts"]["decisions"] == meta["counts"]["updates"] == 5
    group = zarr.open_group(path / "decisions.zarr", mode="r")
    assert group["greedy"].shape == (5, 2, 2) and group["greedy"].dtype == np.int8
    np.testing.assert_array_equal(np.asarray(group["probe_state"][:]), probe.astype(np.float32))


# --- refusals in one line ---------------------------------------------------------------------


def test_the_task_registry_refuses_an_unknown_id_in_one_line():
    from agents.tasks import get

    with pytest.raises(ValueError) as error:
        get("acrobot")
    assert str(error.value) == ("unknown task 'acrobot'; known tasks: swingup, swingup-pixels, "
                                "gym, gym-discrete")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_device_cuda_without_a_gpu_is_one_line_and_exit_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "volatility", "train", "swingup", "--steps", "10",
         "--out", str(tmp_path / "runs"), "--device", "cuda", "--no-progress"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cuda" in lines[0] and "available: cpu" in lines[0], lines
    assert "Traceback" not in result.stderr and not (tmp_path / "runs").exists()
    with pytest.raises(ValueError, match="torch sees no GPU"):
        train_swingup(None, [0], tmp_path, device="cuda")


def test_the_physics_version_flag_help_names_the_simulators_default():
    from volatility.cli.flags import TRAINING_OPTIONS

    (option,) = [o for o in TRAINING_OPTIONS if o.flag == "--physics-version"]
    assert option.setting == "task.version" and option.choices == (1, 2)
    # The help says which version is the default: it must follow SwingUpPhysics's.
    assert SwingUpPhysics().version == 2 and "2 (exact resting contact" in option.help
    assert "; the default)" in option.help
