"""DDPG with a crowd of critics: stacked critics against per-critic networks, the update against
a hand-written reference, the probe records, exact resume (a stop and a kill -9) and the CLI."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import zarr

import agents.tasks
from agents.algorithms.ddpg import CrowdDDPG, DDPGConfig
from agents.core.critics import Actor, StackedCritics
from agents.core.driver import train_ddpg
from agents.core.streams import ou_path

torch.set_num_threads(1)

SMALL = DDPGConfig.preset("paper", ensemble_size=3, total_steps=700, warmup_steps=200,
                          probe_size=16, updates_per_episode=6, batch_size=8, evaluation_every=2,
                          checkpoint_every=4, hidden=(16, 12))


SETTINGS = {"evaluation_steps": 120, "exploration_cap": 100}
"""Short episodes, so that a few hundred steps hold several."""


def walker():
    return agents.tasks.get("gym", SETTINGS)


def _net_critic(params, i):
    """Critic ``i`` of stacked ``params`` as a plain function of (s, a)."""
    w0, b0, w1, b1, w2, b2 = (p[i] for p in params)

    def q(s, a):
        h = torch.relu(s @ w0 + b0)
        h = torch.relu(torch.cat((h, a), -1) @ w1 + b1)
        return (h @ w2 + b2)[..., 0]
    return q


def test_stacked_critics_equal_each_critic_on_its_own_batch():
    g = torch.Generator().manual_seed(0)
    critics = StackedCritics(4, 24, 4, (32, 16), generator=g)
    s, a = torch.randn(4, 10, 24), torch.rand(4, 10, 4) * 2 - 1
    q = critics(s, a)
    for i in range(4):
        torch.testing.assert_close(q[i], _net_critic(critics.params, i)(s[i], a[i]))
    shared = critics.on_shared(s[0], a[0])
    for i in range(4):
        torch.testing.assert_close(shared[i], _net_critic(critics.params, i)(s[0], a[0]))


def test_each_critic_gets_its_own_gradient_and_member_i_is_drawn_alike_for_any_size():
    one = StackedCritics(1, 6, 2, (8, 5), generator=torch.Generator().manual_seed(7))
    three = StackedCritics(3, 6, 2, (8, 5), generator=torch.Generator().manual_seed(7))
    for p1, p3 in zip(one.params, three.params):
        assert torch.equal(p1[0], p3[0])
        assert not torch.equal(p3[0], p3[1])
    s, a = torch.randn(3, 9, 6), torch.randn(3, 9, 2)
    loss = three(s, a).square().mean(1)
    loss.sum().backward()
    reference = [p.detach()[1].clone().requires_grad_() for p in three.params]
    alone = StackedCritics(1, 6, 2, (8, 5), generator=torch.Generator().manual_seed(0))
    alone.params = [r.unsqueeze(0) for r in reference]
    alone(s[1:2], a[1:2]).square().mean().backward()
    for p, r in zip(three.params, reference):
        torch.testing.assert_close(p.grad[1], r.grad)


def test_actor_spans_the_action_bounds_and_starts_near_the_middle():
    actor = Actor(5, [-2.0, 0.0], [2.0, 1.0], (8, 8), generator=torch.Generator().manual_seed(1))
    out = actor(torch.randn(100, 5))
    assert out.shape == (100, 2)
    assert torch.all(out[:, 0].abs() < 0.05) and torch.all((out[:, 1] - 0.5).abs() < 0.02)
    with torch.no_grad():
        actor.params[-2].mul_(1e4)
    out = actor(torch.randn(100, 5))
    assert out[:, 0].min() >= -2 and out[:, 0].max() <= 2 and out[:, 1].min() >= 0


def test_ou_noise_follows_its_recursion():
    rng = np.random.default_rng(3)
    path = ou_path(np.random.default_rng(3), 50, 2, 0.15, 0.2)
    x = np.zeros(2)
    normals = rng.standard_normal((50, 2))
    for t in range(50):
        x = x - 0.15 * x + 0.2 * normals[t]
        np.testing.assert_allclose(path[t], x)


def _warm(config=SMALL, seed=0):
    learner = CrowdDDPG(config, seed, task=walker())
    learner.prepare()
    return learner


def test_one_update_matches_a_hand_written_ddpg_step():
    learner = _warm()
    cfg, m = learner.config, learner.config.ensemble_size
    rng = copy.deepcopy(learner.sample_rng)
    index = torch.from_numpy(rng.integers(0, learner.replay_size, size=(m + 1, cfg.batch_size)))
    batch = {k: v[index] for k, v in learner.replay.fields.items()}
    critics = [p.detach().clone().requires_grad_() for p in learner.critics.params]
    actor = [p.detach().clone().requires_grad_() for p in learner.actor.params]
    t_critics = [p.clone() for p in learner.target_critics]
    t_actor = [p.clone() for p in learner.target_actor]

    def pi(params, s):
        h = torch.relu(s @ params[0] + params[1])
        h = torch.relu(h @ params[2] + params[3])
        return torch.tanh(h @ params[4] + params[5])  # the walker's bounds are -1..1

    critic_opt = torch.optim.Adam(critics, lr=cfg.critic_learning_rate,
                                  weight_decay=cfg.critic_weight_decay)
    actor_opt = torch.optim.Adam(actor, lr=cfg.actor_learning_rate)
    loss = 0
    for i in range(m):
        s, a, r = batch["state"][i], batch["action"][i], batch["reward"][i]
        s2, done = batch["next_state"][i], batch["terminated"][i]
        with torch.no_grad():
            y = r + cfg.gamma * (1 - done) * _net_critic(t_critics, i)(s2, pi(t_actor, s2))
        loss = loss + (_net_critic(critics, i)(s, a) - y).square().mean()
    critic_opt.zero_grad()
    loss.backward()
    critic_opt.step()
    s = batch["state"][m]
    frozen = [c.detach() for c in critics]
    combined = torch.stack([_net_critic(frozen, i)(s, pi(actor, s)) for i in range(m)]).mean(0)
    actor_opt.zero_grad()
    (-combined.mean()).backward()
    actor_opt.step()
    learner._update()
    for mine, ref in zip(learner.critics.params, critics):
        torch.testing.assert_close(mine, ref.detach(), rtol=1e-5, atol=1e-6)
    for mine, ref in zip(learner.actor.params, actor):
        torch.testing.assert_close(mine, ref.detach(), rtol=1e-5, atol=1e-6)
    for mine, old, new in zip(learner.target_critics, t_critics, critics):
        torch.testing.assert_close(mine, old + cfg.tau * (new.detach() - old), rtol=1e-5,
                                   atol=1e-7)


def test_the_median_combines_the_critics_for_the_actor():
    learner = _warm(dataclasses.replace(SMALL, combine="median"))
    q = torch.tensor([[1.0, 5.0], [2.0, -1.0], [9.0, 0.0]])
    assert torch.equal(learner._combine(q), torch.tensor([2.0, 0.0]))


def test_warm_up_draws_the_probe_set_and_records_follow_the_networks():
    learner = _warm()
    assert learner.updates == 0 and learner.transitions >= SMALL.warmup_steps
    assert learner.critic_opt.state == {}  # update 0 is still the initial weights
    assert learner.probe_states.shape == (SMALL.probe_size, 24)
    first = learner.replay.fields["state"][:learner.probe_from]
    assert all(bool((first == p).all(1).any()) for p in learner.probe_states)
    learner.run_episode()
    record = learner.decision_record()
    with torch.no_grad():
        actions = learner.actor(learner.probe_states)
        q = learner.critics.on_shared(learner.probe_states, actions)
    assert torch.equal(record["action"][0], actions.T) and torch.equal(record["critic_q"][0], q)


def _arrays(path, store):
    group = zarr.open_group(str(path / store), mode="r")
    return {k: np.asarray(v[:]) for k, v in group.arrays()}


def _same_runs(a, b):
    for store in ("checkpoints.zarr", "decisions.zarr", "replay.zarr"):
        left, right = _arrays(a, store), _arrays(b, store)
        assert left.keys() == right.keys()
        for name in left:
            assert np.array_equal(left[name], right[name]), (store, name)
    for records in ("evaluation.jsonl", "training.jsonl"):
        strip = [{k: v for k, v in json.loads(line).items() if k not in ("wall_time", "seconds")}
                 for line in (a / records).read_text().splitlines()]
        other = [{k: v for k, v in json.loads(line).items() if k not in ("wall_time", "seconds")}
                 for line in (b / records).read_text().splitlines()]
        assert strip == other, records


def test_resume_after_a_stop_and_extension_are_bit_identical(tmp_path):
    settings = SETTINGS
    (whole,) = train_ddpg(SMALL, [0], tmp_path / "whole", settings=settings, flush_every=2)
    short = dataclasses.replace(SMALL, total_steps=400)
    train_ddpg(short, [0], tmp_path / "split", settings=settings, flush_every=2,
               stop_after_episodes=1)
    stopped = tmp_path / "split" / whole.name / "run.json"
    meta = json.loads(stopped.read_text())
    assert meta["status"] == "running"
    meta["decision_model"]["kind"] = "ddpg"  # as runs were written before the kind's rename
    stopped.write_text(json.dumps(meta, indent=1))
    train_ddpg(short, [0], tmp_path / "split", settings=settings, flush_every=2, resume=True)
    (split,) = train_ddpg(SMALL, [0], tmp_path / "split", settings=settings, flush_every=2,
                          resume=True)  # extended to the longer budget
    _same_runs(whole, split)
    meta = json.loads((whole / "run.json").read_text())
    assert meta["status"] == "complete" and meta["counts"]["decisions"] == \
        meta["counts"]["updates"]


def test_run_json_declares_the_ddpg_model_box_actions_and_records(tmp_path):
    (path,) = train_ddpg(SMALL, [1], tmp_path, settings=SETTINGS)
    meta = json.loads((path / "run.json").read_text())
    assert path.name == "bipedalwalker-v3-ddpg-e3-s1"
    assert meta["algorithm"] == "ddpg" and meta["task"]["id"] == "gym"
    assert meta["action_space"] == {"kind": "box", "low": [-1.0] * 4, "high": [1.0] * 4,
                                    "names": ["hip1", "knee1", "hip2", "knee2"]}
    model = meta["decision_model"]
    assert model["kind"] == "actor-critics"  # one actor, N critics: not one algorithm's name
    assert model["critic"]["layers"] == [[24, 16], [20, 12], [12, 1]]
    assert meta["decision_records"]["records"] == ["action", "critic_q"]
    assert len(meta["task"]["reference_state"]) == 24 and meta["task"]["fixed"] == "reference"
    checkpoints = zarr.open_group(str(path / "checkpoints.zarr"), mode="r")
    assert checkpoints["actor_w0"].metadata.dimension_names == (
        "update", "observation", "actor_hidden0")
    assert checkpoints["critic_w1"].shape[1:] == (3, 20, 12)
    decisions = zarr.open_group(str(path / "decisions.zarr"), mode="r")
    n = meta["counts"]["decisions"]
    assert decisions["action"].shape[1:] == (4, 16) and decisions["critic_q"].shape[1:] == (3, 16)
    # the record of a kept update is the checkpoint's actor and critics at the probe states
    update = np.asarray(checkpoints["update"][:meta["counts"]["checkpoints"]])
    row = len(update) - 1
    task = walker()
    learner = CrowdDDPG(SMALL, 1, task=task)
    with torch.no_grad():
        for name, tensor, _ in learner._names():
            tensor.copy_(torch.from_numpy(np.asarray(checkpoints[name][row])))
        probe = torch.from_numpy(np.asarray(decisions["probe_state"][:]))
        actions = learner.actor(probe)
    assert update[-1] == n - 1
    np.testing.assert_array_equal(np.asarray(decisions["action"][update[-1]]), actions.T.numpy())
    evaluation = [json.loads(line) for line in (path / "evaluation.jsonl").read_text().splitlines()]
    assert evaluation and {"return", "length", "distance", "traversed", "solved", "env_seed",
                           "rewards"} <= set(evaluation[0])
    assert all(abs(sum(e["rewards"]) - e["return"]) < 1e-3 * len(e["rewards"]) for e in evaluation)
    assert all(e["length"] == len(e["rewards"]) <= 120 for e in evaluation)
    training = [json.loads(line) for line in (path / "training.jsonl").read_text().splitlines()]
    assert sum(t["updates"] for t in training) == n - 1
    assert all(t["updates"] in (0, SMALL.updates_per_episode) for t in training)


def test_the_step_schedule_updates_after_every_step_once_warm(tmp_path):
    config = dataclasses.replace(SMALL, schedule="step", total_steps=400)
    (path,) = train_ddpg(config, [0], tmp_path, settings=SETTINGS)
    training = [json.loads(line) for line in (path / "training.jsonl").read_text().splitlines()]
    warm = [t for t in training if t["updates"]]
    assert warm and all(t["updates"] == t["length"] for t in warm)
    assert training[0]["updates"] == 0


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True)


TINY = ["train", "ddpg", "--preset", "paper", "--ensemble-size", "2", "--seeds", "0", "--steps",
        "500", "--warmup-steps", "150", "--probe-size", "16", "--updates-per-episode", "5",
        "--batch-size", "8", "--checkpoint-every", "3", "--evaluation-every", "2",
        "--evaluation-steps", "80", "--exploration-cap", "60", "--flush-every", "1",
        "--no-progress"]


def test_kill_9_then_resume_is_bit_identical(tmp_path):
    out = tmp_path / "killed"
    code = "import sys; from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, *TINY, "--out", str(out)],
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    meta_path = out / "bipedalwalker-v3-ddpg-e2-s0" / "run.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if json.loads(meta_path.read_text())["counts"]["flushes"] >= 2:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads(meta_path.read_text())["status"] == "running"
    resumed = _cli(*TINY, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert _cli(*TINY, "--out", str(tmp_path / "straight")).returncode == 0
    name = "bipedalwalker-v3-ddpg-e2-s0"
    _same_runs(out / name, tmp_path / "straight" / name)
    checked = _cli("check", str(out))
    assert checked.returncode == 0, checked.stdout + checked.stderr


@pytest.mark.parametrize("args, message", [
    (["--env", "CartPole-v1"], "CartPole-v1 has Discrete actions; DDPG needs continuous"),
    (["--env", "NoSuchEnv-v9"], "gymnasium cannot make 'NoSuchEnv-v9'"),
    (["--env-kwargs", "[1]"], "malformed --env-kwargs"),
    (["--screen", "84x84"], "--screen does not apply to ddpg"),
    (["--schedule", "weekly"], "invalid choice"),
    (["--warmup-steps", "10", "--probe-size", "20"], "warmup_steps must be >= probe_size"),
    ([], "total_steps (100, --steps) must exceed warmup_steps (10000, --warmup-steps"),
])
def test_bad_options_get_one_line(tmp_path, args, message):
    done = _cli("train", "ddpg", "--steps", "100", "--out", str(tmp_path), *args)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and not any(tmp_path.iterdir())


def test_any_box_environment_trains_unchanged(tmp_path):
    done = _cli("train", "ddpg", "--preset", "paper", "--env", "Pendulum-v1", "--steps", "450",
                "--warmup-steps",
                "200", "--probe-size", "8", "--updates-per-episode", "3", "--batch-size", "8",
                "--evaluation-every", "1", "--evaluation-steps", "30", "--out", str(tmp_path),
                "--no-progress", "--ensemble-size", "2")
    assert done.returncode == 0, done.stderr
    meta = json.loads((tmp_path / "pendulum-v1-ddpg-e2-s0" / "run.json").read_text())
    assert [v["name"] for v in meta["task"]["state"]] == ["cos_theta", "sin_theta", "theta_dot"]
    assert meta["action_space"]["high"] == [2.0] and list(meta["task"]["grid"]) == [
        "cos_theta", "sin_theta"]
    # Pendulum's own 200-step limit bounds exploration and evaluation (not the walker's 1600
    # and 2000), unless --evaluation-steps says otherwise
    assert meta["task"]["settings"]["evaluation_steps"] == 30
    lines = (tmp_path / "pendulum-v1-ddpg-e2-s0" / "training.jsonl").read_text().splitlines()
    assert [json.loads(line)["length"] for line in lines] == [200] * len(lines)
    assert agents.tasks.get("gym", {"env_id": "Pendulum-v1"}).evaluation_steps == 200
    assert agents.tasks.get("gym").evaluation_steps == 2000


def test_the_warm_up_acts_with_the_initial_actor_or_uniformly():
    spreads = {}
    for policy in ("actor", "uniform"):
        learner = _warm(dataclasses.replace(SMALL, warmup_policy=policy))
        actions = learner.replay.fields["action"][:learner.probe_from]
        spreads[policy] = float(actions.abs().mean())
    # OU noise around a near-zero actor, against uniform over [-1, 1] (mean |a| = 0.5)
    assert spreads["actor"] < 0.4 and abs(spreads["uniform"] - 0.5) < 0.05
