"""agents/algorithms/ddpg_config.py and the learner's options beside Lillicrap's layout (issue 25):
the paper preset is the old defaults, the default the warm preset; the action at the critics'
input against a hand-written critic and the reader's evaluation of the stored weights; TD3's
policy delay and a critic warm-up leave the actor alone when they say; Gaussian noise; an old
run's config reads as the paper's; exact resume with the options on."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

import agents.tasks
import volatility as vol
from agents.algorithms.ddpg import CrowdDDPG, DDPGConfig
from agents.algorithms.ddpg_config import PRESETS
from agents.core.critics import StackedCritics
from agents.core.driver import train_ddpg

torch.set_num_threads(1)

SETTINGS = {"evaluation_steps": 120, "exploration_cap": 100}
SMALL = DDPGConfig.preset("paper", ensemble_size=3, total_steps=700, warmup_steps=200,
                          probe_size=16, updates_per_episode=6, batch_size=8, evaluation_every=2,
                          checkpoint_every=4, hidden=(16, 12))
NEW_FIELDS = {"critic_action_layer": 1, "noise": "ou", "noise_sigma": 0.1, "policy_delay": 1,
              "critic_warmup_updates": 0}
"""The fields added beside Lillicrap's layout, at the values that train as before them."""


def warm(config: DDPGConfig, seed: int = 0) -> CrowdDDPG:
    learner = CrowdDDPG(config, seed, task=agents.tasks.get("gym", SETTINGS))
    learner.prepare()
    return learner


BEFORE = {"ensemble_size": 10, "total_steps": 1_000_000, "schedule": "episode",
          "updates_per_episode": 100, "batch_size": 128, "actor_learning_rate": 0.001,
          "critic_learning_rate": 0.001, "critic_weight_decay": 0.01, "gamma": 0.99,
          "tau": 0.001, "hidden": [400, 300], "ou_theta": 0.15, "ou_sigma": 0.2,
          "replay_capacity": 1_000_000, "combine": "mean", "warmup_steps": 2000,
          "warmup_policy": "actor", "probe_size": 128, "evaluation_every": 5,
          "solved_threshold": 300.0, "checkpoint_every": 1000, "critic_action_layer": 1,
          "noise": "ou", "noise_sigma": 0.1, "policy_delay": 1, "critic_warmup_updates": 0}
"""``DDPGConfig()`` before the default moved (commit e8c3c8c): what the paper preset must be."""


def test_the_paper_preset_is_the_old_defaults_and_an_old_config_reads_as_it():
    assert DDPGConfig.preset("paper").to_dict() == BEFORE
    assert DDPGConfig() == DDPGConfig.preset("warm") != DDPGConfig.preset("paper")
    default = DDPGConfig()
    assert (default.schedule, default.critic_action_layer, default.policy_delay,
            default.critic_warmup_updates, default.noise) == ("step", 0, 2, 1000, "gaussian")
    old = {k: v for k, v in SMALL.to_dict().items() if k not in NEW_FIELDS}  # written before
    assert DDPGConfig.from_dict(old) == SMALL
    assert DDPGConfig.from_dict({}) == DDPGConfig.preset("paper")  # every field read as before
    assert DDPGConfig.from_dict(default.to_dict()) == default
    zoo = DDPGConfig.preset("zoo", ensemble_size=3)
    assert zoo.ensemble_size == 3 and zoo.critic_action_layer == 0 and zoo.policy_delay == 2
    assert all(getattr(zoo, k) == v for k, v in PRESETS["zoo"].items())
    with pytest.raises(ValueError, match="unknown DDPG preset 'fast'; the presets are paper"):
        DDPGConfig.preset("fast")
    for field, value in (("critic_action_layer", 2), ("noise", "pink"), ("policy_delay", 0),
                         ("critic_warmup_updates", -1), ("noise_sigma", -0.1)):
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(SMALL, **{field: value})


def test_critics_with_the_action_at_their_input_are_the_mlp_of_state_and_action():
    g = torch.Generator().manual_seed(0)
    critics = StackedCritics(3, 24, 4, (32, 16), generator=g, action_layer=0)
    assert critics.layers == [[28, 32], [32, 16], [16, 1]]
    s, a = torch.randn(3, 10, 24), torch.rand(3, 10, 4) * 2 - 1
    q = critics(s, a)
    for i in range(3):
        w0, b0, w1, b1, w2, b2 = (p[i] for p in critics.params)
        h = torch.relu(torch.relu(torch.cat((s[i], a[i]), -1) @ w0 + b0) @ w1 + b1)
        torch.testing.assert_close(q[i], (h @ w2 + b2)[..., 0])
        torch.testing.assert_close(critics.on_shared(s[0], a[0])[i],
                                   critics(s[:1].expand(3, -1, -1), a[:1].expand(3, -1, -1))[i])
    assert critics.describe()["action_layer"] == 0


def test_a_run_with_the_action_at_the_input_is_read_back_by_its_decision_model(tmp_path):
    config = dataclasses.replace(SMALL, critic_action_layer=0, noise="gaussian",
                                 noise_sigma=0.3, total_steps=400)
    (path,) = train_ddpg(config, [0], tmp_path, settings=SETTINGS, flush_every=2)
    run = vol.open_run(path)
    assert run.meta["decision_model"]["critic"]["action_layer"] == 0
    recorded = vol.probe_policy(run, list(run.weight_updates), source="records")
    evaluated = vol.probe_policy(run, list(run.weight_updates), source="weights")
    np.testing.assert_allclose(evaluated["critic_q"].values, recorded["critic_q"].values,
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(evaluated["action"].values, recorded["action"].values, atol=1e-6)


def _moved(before, after) -> bool:
    return any(not torch.equal(x, y) for x, y in zip(before, after))


def test_the_policy_delay_and_the_critic_warm_up_leave_the_actor_alone_when_they_say():
    learner = warm(dataclasses.replace(SMALL, policy_delay=2, critic_warmup_updates=2))
    seen = []
    for _ in range(6):
        actor = [p.detach().clone() for p in learner.actor.params]
        targets = [p.clone() for p in learner.target_critics]
        critics = [p.detach().clone() for p in learner.critics.params]
        critic_loss, actor_loss = learner._update()
        learner.updates += 1
        seen.append((_moved(critics, learner.critics.params),
                     _moved(actor, learner.actor.params),
                     _moved(targets, learner.target_critics), actor_loss is not None))
    # updates 1..6: the critics every time; the targets at 2, 4, 6; the actor at 4 and 6 (its
    # steps are every second update, and not before update 3)
    assert seen == [(True, False, False, False), (True, False, True, False),
                    (True, False, False, False), (True, True, True, True),
                    (True, False, False, False), (True, True, True, True)]


def test_gaussian_noise_explores_around_the_actor_with_its_sigma():
    learner = warm(dataclasses.replace(SMALL, noise="gaussian", noise_sigma=0.2,
                                       warmup_policy="uniform"))
    rng = copy.deepcopy(learner.explore_rng)
    episode = learner._act([], [], [], dict.fromkeys(("act", "update", "record", "evaluate"),
                                                     0.0))
    noise = 0.2 * rng.standard_normal((learner.task.exploration_steps, 4))
    states = torch.as_tensor(np.asarray(episode["state"]), dtype=torch.float32)
    with torch.no_grad():
        mean = learner.actor(states).double().numpy()
    n = len(states)
    np.testing.assert_allclose(episode["action"], np.clip(mean + noise[:n], -1, 1), atol=1e-6)


def test_resume_with_the_options_on_is_bit_identical(tmp_path):
    config = dataclasses.replace(SMALL, critic_action_layer=0, noise="gaussian",
                                 policy_delay=2, critic_warmup_updates=3)
    (whole,) = train_ddpg(config, [0], tmp_path / "whole", settings=SETTINGS, flush_every=2)
    short = dataclasses.replace(config, total_steps=400)
    train_ddpg(short, [0], tmp_path / "split", settings=SETTINGS, flush_every=2,
               stop_after_episodes=1)
    (split,) = train_ddpg(config, [0], tmp_path / "split", settings=SETTINGS, flush_every=2,
                          resume=True)
    import zarr

    for store in ("checkpoints.zarr", "decisions.zarr", "replay.zarr"):
        left = zarr.open_group(str(whole / store), mode="r")
        right = zarr.open_group(str(split / store), mode="r")
        for name, array in left.arrays():
            assert np.array_equal(array[:], right[name][:]), (store, name)


def test_volatility_train_takes_a_preset_under_the_flags_given(tmp_path, capsys):
    import json

    from volatility.cli.main import main

    code = main(["train", "ddpg", "--preset", "zoo", "--env", "Pendulum-v1", "--ensemble-size",
                 "1", "--steps", "400", "--warmup-steps", "200", "--probe-size", "16",
                 "--batch-size", "16", "--replay-capacity", "2000", "--out", str(tmp_path),
                 "--no-progress"])
    assert code == 0, capsys.readouterr().err
    (run,) = tmp_path.glob("pendulum-v1-ddpg-e1-s0")
    config = json.loads((run / "run.json").read_text())["config"]
    assert config["critic_action_layer"] == 0 and config["policy_delay"] == 2
    assert config["noise"] == "gaussian" and config["warmup_steps"] == 200  # the flag wins
    assert config["batch_size"] == 16 and config["tau"] == 0.005
    code = main(["train", "ddpg", "--env", "Pendulum-v1", "--ensemble-size", "1", "--steps",
                 "300", "--warmup-steps", "200", "--probe-size", "16", "--batch-size", "16",
                 "--out", str(tmp_path / "default"), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    (run,) = (tmp_path / "default").glob("pendulum-v1-ddpg-e1-s0")
    config = json.loads((run / "run.json").read_text())["config"]
    assert config == {**DDPGConfig.preset("warm").to_dict(), "ensemble_size": 1,
                      "total_steps": 300, "warmup_steps": 200, "probe_size": 16,
                      "batch_size": 16}  # no --preset: the defaults, the warm preset
    code = main(["train", "ddpg", "--preset", "fast", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "ddpg has no preset 'fast'; its presets are paper, warm, zoo" in err


def test_the_warm_actor_does_not_saturate_where_the_paper_actor_saturates_and_stays(tmp_path):
    """BipedalWalker, one critic, the same seed and 1000 warm-up steps: the paper preset's actor
    puts (nearly) every probe action at a bound within its first updates and keeps it there;
    the warm preset's (its critics alone for 1000 updates, then the actor) never does."""
    from agents.core.saturation import saturated_fraction
    from volatility.stats.saturation import saturated_and_stayed

    fractions = {}
    for name, steps in (("paper", 2600), ("warm", 3300)):
        config = DDPGConfig.preset(name, ensemble_size=1, total_steps=steps, warmup_steps=1000,
                                   checkpoint_every=10**6, evaluation_every=10**6)
        (path,) = train_ddpg(config, [0], tmp_path / name, settings={"env_id": "BipedalWalker-v3"},
                             flush_every=50, threads=1)
        run = vol.open_run(path)
        actions = run.decision_records["action"].values  # [update, action_dim, probe]
        fractions[name] = saturated_fraction(actions, [-1.0] * 4, [1.0] * 4, axis=1)
    paper, warm = fractions["paper"], fractions["warm"]
    assert len(paper) > 300 and len(warm) > 2000  # the warm actor stepped 1000+ times
    stayed = saturated_and_stayed(paper, np.arange(len(paper)), ["hip1", "knee1", "hip2",
                                                                 "knee2"])
    assert stayed is not None and stayed.update <= 100
    assert warm.max() < 0.5 and saturated_and_stayed(warm, np.arange(len(warm)), list("abcd")) \
        is None
