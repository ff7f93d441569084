"""volatility/stats/rollout.py: one rollout API for every run kind, deciding by the run's
decision space (the vote of a discrete crowd; a box run's actor through the decision model's
own forward pass), and the movie composer picking its canvas from the same two facts."""

import json

import numpy as np
import pytest
import torch
from conftest import train_tiny_runs

import volatility as vol
from agents.algorithms.ddpg import DDPGConfig
from agents.core.driver import train_ddpg
from agents.core.voting import vote
from volatility.data.models.actor_critics import ActorCriticsModel
from volatility.data.spaces import Box, Discrete
from volatility.plots.movies import canvas_of
from volatility.stats import rollout as ro

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def swingup(tmp_path_factory):
    root = train_tiny_runs(tmp_path_factory.mktemp("swingup"), sizes=(3,), seeds=(0,),
                           total_steps=400, batch_size=64, scg_iterations=2,
                           evaluation_steps=40)
    return vol.open_run(root / "swingup-crowdq-e3-s0")


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    root = tmp_path_factory.mktemp("pendulum")
    config = DDPGConfig.preset("paper", ensemble_size=2, total_steps=400, warmup_steps=100,
                               probe_size=8, updates_per_episode=5, batch_size=8,
                               evaluation_every=1, checkpoint_every=5, hidden=(8, 8))
    train_ddpg(config, [0], root, settings={"env_id": "Pendulum-v1", "evaluation_steps": 25},
               flush_every=1, threads=1)
    return vol.open_run(next(root.glob("pendulum-v1-*")))


def test_a_simulator_rollout_is_the_vote_of_the_members_q(swingup):
    episode = ro.rollout(swingup, steps=12)
    assert ro.driver(swingup) == "simulator" and isinstance(swingup.decision_space, Discrete)
    assert episode["state"].dims == ("time", "variable") and episode.sizes["time"] == 13
    q = torch.as_tensor(episode["q"].values[:-1])  # [time, member, action]
    np.testing.assert_array_equal(vote(q).numpy(), episode["action_index"].values[:-1])
    assert np.isnan(episode["q"].values[-1]).all() and episode["action_index"].values[-1] == -1
    values = np.asarray(swingup.actions)[episode["action_index"].values[:-1]]
    np.testing.assert_array_equal(episode["action"].values[:-1], values)
    # trajectory() is the same rollout, one variable per state variable
    path = vol.trajectory(swingup, steps=12)
    for k, name in enumerate(swingup.state_variables):
        np.testing.assert_array_equal(path[name].values, episode["state"].values[:, k])
    assert path.attrs["return"] == episode.attrs["return"]
    assert canvas_of(swingup).__name__ == "volatility.plots.canvases.swingup"


def test_a_box_rollout_acts_through_the_decision_models_actor(pendulum, monkeypatch):
    calls = []
    forward = ActorCriticsModel.actor_forward

    def counted(self, layers, states):
        calls.append(tuple(states.shape))
        return forward(self, layers, states)

    monkeypatch.setattr(ActorCriticsModel, "actor_forward", counted)
    episode = ro.rollout(pendulum)
    assert ro.driver(pendulum) == "environment" and isinstance(pendulum.decision_space, Box)
    assert episode.attrs["matches"], episode.attrs["mismatch"]  # the learner's actions
    acted = episode.sizes["time"] - 1
    assert calls.count((1, 3)) >= acted  # one state at a time, by the decision model
    net = pendulum.network(episode.attrs["update"])
    np.testing.assert_allclose(episode["action"].values[:-1],
                               net.act(episode["state"].values[:-1]), atol=1e-6)
    assert np.isnan(episode["action"].values[-1]).all()
    assert episode["critic_q"].dims == ("member", "time") and episode.sizes["member"] == 2
    assert canvas_of(pendulum).__name__ == "volatility.plots.canvases.walker"


def test_frames_replayed_are_the_frames_rendered_while_acting(pendulum):
    episode = ro.rollout(pendulum, frames=True, steps=6)
    assert episode.sizes["time"] == 7 and episode["frame"].dtype == np.uint8
    replayed = np.stack(list(ro.replay_frames(pendulum, episode, range(7))))
    np.testing.assert_array_equal(replayed, episode["frame"].values)
    assert not episode.attrs["mismatch"]  # cut short: the first six rewards are the record's


def test_one_decider_per_space_one_canvas_per_kind_and_other_options_refused(swingup):
    assert set(ro.DECIDERS) == {Discrete, Box}
    from volatility.plots import movies

    assert set(movies.MOVIES) == {("simulator", "discrete"), ("environment", "discrete"),
                                  ("environment", "box")}
    with pytest.raises(ValueError, match="evaluation does not apply to the movie of"):
        vol.movie_frames(swingup, evaluation=0, slice="fixed", decisions=True, every=1,
                         steps=2, window="all")


# --- the swing-up rollout against what training evaluated -----------------------------------


def test_the_rollout_is_the_agent_that_training_evaluated(crowd):
    records = [json.loads(line) for line in
               (crowd.path / "evaluation.jsonl").read_text().splitlines()]
    last = records[-1]
    path = vol.trajectory(crowd, update=last["update"], steps=crowd.config["evaluation_steps"])
    assert path.attrs["return"] == last["return"]
    assert path.sizes["time"] == crowd.config["evaluation_steps"] + 1
    np.testing.assert_array_equal(path["theta"].values[0], np.pi)  # the start state: hanging
    assert np.nansum(path["reward"].values) == last["return"]
    assert set(np.unique(path["action"].values[:-1])) <= {-1.0, 0.0, 1.0}


def test_a_member_with_nan_weights_casts_no_vote_and_a_checkpoint_without_any_is_refused(
        swingup, tmp_path):
    import shutil

    import zarr

    def poisoned(name, members):
        copy = shutil.copytree(swingup.path, tmp_path / name)
        for array_name in ("w1", "b1"):
            array = zarr.open_array(copy / "checkpoints.zarr" / array_name, mode="r+")
            values = array[:]
            values[-1, 0] *= -1  # member 0 turned round: its greedy action another one's
            values[-1, members] = np.nan  # the last checkpoint: Q NaN everywhere for these
            array[:] = values
        return vol.open_run(copy)

    episode = ro.rollout(poisoned("two", [1, 2]), steps=12)
    q = episode["q"].values[:-1]  # [time, member, action]: members 1 and 2 NaN
    assert np.isnan(q[:, 1:]).all() and np.isfinite(q[:, 0]).all()
    # member 0 decides alone (not two NaN votes for the first action, as a raw vote counts)
    np.testing.assert_array_equal(episode["action_index"].values[:-1], q[:, 0].argmax(-1))
    assert (q[:, 0].argmax(-1) != vote(torch.as_tensor(q)).numpy()).any()
    with pytest.raises(vol.RunError, match="no member of the checkpoint has a finite Q"):
        ro.rollout(poisoned("all", [0, 1, 2]), steps=12)
