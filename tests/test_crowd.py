"""Crowd-ensemble Q-learning: voting, targets, sampling, determinism, seeds alone vs together."""

import dataclasses

import numpy as np
import pytest
import torch

from agents.algorithms.crowdq import (
    CrowdQ,
    CrowdQConfig,
    crowdq_for,
    crowdq_network,
    split_v1_config,
    td_targets,
    vote,
)
from agents.core.nets import q_all_actions, swingup_q_network
from agents.core.replay import ReplayMemory, sample_indices
from agents.optim import SCG
from agents.tasks.swingup import SwingUpBatch, SwingUpPhysics, SwingUpTask, evaluate
from agents.tasks.swingup.controllers import SwingUpController

TASK = SwingUpTask()
ACTION_VALUES = torch.tensor(TASK.action_values, dtype=torch.float64)


def small_config(**changes) -> CrowdQConfig:
    base = dict(ensemble_size=3, total_steps=400, steps_per_episode=200, replays_per_episode=2,
                batch_size=64, scg_iterations=3, evaluation_steps=50)
    base.update(changes)
    return CrowdQConfig(**base)


def learner(config: CrowdQConfig, seeds: list[int], **options) -> CrowdQ:
    return crowdq_for(TASK, config, seeds, **options)


# --- vote ---------------------------------------------------------------------------------------


def q_from_greedy(greedy: list[int], n_actions: int = 3) -> torch.Tensor:
    """Q-values [member, action] whose greedy actions are ``greedy`` (value 1 there, else 0)."""
    q = torch.zeros(len(greedy), n_actions)
    q[torch.arange(len(greedy)), torch.tensor(greedy)] = 1.0
    return q


@pytest.mark.parametrize(
    ("greedy", "expected"),
    [([0, 0, 2], 0), ([2, 1, 2, 1, 2], 2), ([1], 1), ([1, 1, 1, 0, 2], 1)],
)
def test_vote_takes_the_majority(greedy, expected):
    assert vote(q_from_greedy(greedy)).item() == expected


def test_vote_tie_goes_to_highest_mean_q():
    # Two votes each for actions 0 and 2; action 2 has the higher mean Q.
    q = torch.tensor([[1.0, 0.0, 0.2], [0.9, 0.0, 0.3], [0.0, 0.1, 2.0], [0.5, 0.0, 0.6]])
    assert vote(q).item() == 2
    # Same votes, but action 0 has the higher mean Q.
    q2 = torch.tensor([[3.0, 0.0, 0.2], [3.0, 0.0, 0.3], [0.0, 0.1, 0.4], [0.5, 0.0, 0.6]])
    assert vote(q2).item() == 0


def test_vote_tie_in_votes_and_mean_goes_to_lowest_index():
    q = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # one vote each for 0 and 2, equal means
    assert vote(q).item() == 0
    assert vote(torch.zeros(4, 3)).item() == 0  # every member tied within itself: all vote 0


def test_vote_ignores_mean_q_of_actions_outside_the_tie():
    # Action 1 has by far the highest mean Q but only one vote; 0 and 2 tie with two.
    q = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.5], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0],
                      [0.0, 90.0, 0.0]])
    assert vote(q).item() == 2


def test_vote_is_batched():
    q = torch.stack([q_from_greedy([0, 0, 1]), q_from_greedy([2, 2, 1])]).reshape(2, 1, 3, 3)
    assert vote(q).tolist() == [[0], [2]]


# --- targets and sampling -----------------------------------------------------------------------


def test_td_targets_on_a_hand_computed_example():
    # One seed, one member, 1 input->1 hidden unit network simplified by zero weights except
    # the output bias, so Q(s, a) = b for every state and action.
    params = [torch.zeros(1, 1, 5, 2), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2, 1),
              torch.full((1, 1, 1), 0.5)]
    reward = torch.tensor([[[1.0, -1.0, 0.0]]])
    next_state = torch.zeros(1, 1, 3, 4)
    targets = td_targets(params, reward, next_state, gamma=0.9)
    torch.testing.assert_close(targets, torch.tensor([[[1.45, -0.55, 0.45]]]))

    # A network whose Q depends on the action: hidden = tanh(a), output = 2 * hidden.
    params = [torch.zeros(1, 1, 5, 1), torch.zeros(1, 1, 1), torch.full((1, 1, 1, 1), 2.0),
              torch.zeros(1, 1, 1)]
    params[0][0, 0, 4, 0] = 1.0
    targets = td_targets(params, torch.zeros(1, 1, 1), torch.zeros(1, 1, 1, 4), gamma=0.5)
    # max_a 2 tanh(a) over a in {-1, 0, 1} is 2 tanh(1).
    torch.testing.assert_close(targets, torch.full((1, 1, 1), 0.5 * 2 * np.tanh(1.0),
                                                   dtype=torch.float32))


def test_members_draw_different_samples_and_seeds_their_own():
    rngs = [np.random.default_rng(1), np.random.default_rng(2)]
    idx = sample_indices(rngs, n_members=4, batch_size=50, size=1000)
    assert idx.shape == (2, 4, 50)
    for s in range(2):
        for a in range(4):
            for b in range(a + 1, 4):
                assert not torch.equal(idx[s, a], idx[s, b])
    again = sample_indices([np.random.default_rng(2)], n_members=4, batch_size=50, size=1000)
    assert torch.equal(again[0], idx[1]), "a seed samples the same alone or beside others"
    assert int(idx.max()) < 1000 and int(idx.min()) >= 0


def test_sequence_sampling_draws_whole_stored_sequences():
    idx = sample_indices([np.random.default_rng(0)], n_members=3, batch_size=100, size=450,
                         mode="sequences", sequence_length=100)
    starts = idx[0, :, 0]
    assert (starts % 100 == 0).all() and (starts < 400).all()
    assert torch.equal(idx[0] - starts[:, None], torch.arange(100).expand(3, 100))


def test_replay_gather_returns_the_stored_transitions():
    memory = ReplayMemory(2, 4, capacity=2)
    for t in range(5):  # grows past its capacity
        s = torch.full((2, 4), float(t))
        s[1] += 100
        memory.append(s, torch.tensor([t % 3 - 1.0, 0.0]), torch.tensor([t, -t]), s + 1)
    got = memory.gather(torch.tensor([[[4, 0]], [[2, 2]]]))
    assert got["state"][0, 0, :, 0].tolist() == [4.0, 0.0]
    assert got["state"][1, 0, :, 0].tolist() == [102.0, 102.0]
    assert got["next_state"][0, 0, 0, 0].item() == 5.0
    assert got["reward"][1, 0].tolist() == [-2.0, -2.0]
    assert memory.size == 5


# --- the learner --------------------------------------------------------------------------------


def test_a_seed_alone_and_in_a_batch_starts_identically_and_acts_identically():
    config = small_config(epsilon=0.3)
    together = learner(config, [4, 7, 9])
    alone = learner(config, [7])
    for a, b in zip(together.params, alone.params):
        assert torch.equal(a[1], b[0])
    both = together.run_episode()
    single = alone.run_episode()
    # Identical actions (and so states) until the first update.
    torch.testing.assert_close(both.transitions["action"][1], single.transitions["action"][0],
                               rtol=0, atol=0)
    torch.testing.assert_close(both.transitions["state"][1], single.transitions["state"][0])
    assert not torch.equal(both.transitions["action"][0], both.transitions["action"][1])


def test_same_seed_gives_bit_identical_training():
    config = small_config()
    a, b = learner(config, [0, 1]), learner(config, [0, 1])
    for _ in range(2):
        ra, rb = a.run_episode(), b.run_episode()
    for pa, pb in zip(a.params, b.params):
        assert torch.equal(pa, pb)
    assert torch.equal(ra.evaluated["return"], rb.evaluated["return"])
    assert ra.evaluation == rb.evaluation and ra.training[0]["scg_loss"] == rb.training[0][
        "scg_loss"]


def test_an_episode_makes_the_configured_updates_and_records():
    config = small_config(replays_per_episode=3)
    crowd = learner(config, [0, 1])
    result = crowd.run_episode()
    assert len(result.updates) == 3
    assert set(result.updates[0]) == {"w0", "b0", "w1", "b1"}
    assert result.scg_loss.shape == (3, 2, 3)
    assert result.transitions["state"].shape == (2, 200, 4)
    assert crowd.replay.size == 200 and crowd.step == 200
    assert result.evaluated is not None and result.evaluated["return"].shape == (2,)
    assert [r["return"] for r in result.evaluation] == result.evaluated["return"].tolist()
    assert [r["solved"] for r in result.evaluation] == [False, False]
    assert result.evaluation[0]["update"] == 3 and result.decisions is None
    assert result.training[1]["scg_loss"] == result.scg_loss[:, 1].tolist()
    # SCG only accepts steps that lower the loss: every member ends no worse on its sample.
    assert (result.scg_loss <= result.td_error).all()
    assert (result.scg_loss < result.td_error).any()
    assert torch.isfinite(result.scg_loss).all()
    assert not torch.equal(result.updates[0]["w0"], result.updates[1]["w0"])


def test_exploration_rate_is_respected():
    config = small_config(epsilon=1.0, steps_per_episode=400, total_steps=400,
                          replays_per_episode=0)
    crowd = learner(config, [3])
    actions = crowd.run_episode().transitions["action"][0]
    counts = torch.stack([(actions == v).sum() for v in ACTION_VALUES.float()])
    assert (counts > 90).all(), "epsilon = 1 acts uniformly at random"
    config = small_config(epsilon=0.0, replays_per_episode=0)
    crowd = learner(config, [3])
    state = crowd.env.state
    greedy = crowd.greedy_actions(state)
    assert crowd.run_episode().transitions["action"][0, 0] == greedy[0].float()


def test_config_round_trips_and_rejects_bad_values():
    config = small_config(gamma=0.8, hidden=(7, 5))
    assert CrowdQConfig.from_dict(config.to_dict()) == config
    assert "physics" not in config.to_dict()
    with pytest.raises(ValueError, match="gamma"):
        small_config(gamma=1.5)
    with pytest.raises(ValueError, match="sampling"):
        small_config(sampling="prioritised")
    with pytest.raises(ValueError, match="batch_size"):
        small_config(sampling="sequences", batch_size=10)
    with pytest.raises(ValueError, match="unknown"):
        CrowdQConfig.from_dict({"ensemble_size": 2, "learning_rate": 0.1})


def test_epsilon_schedule_decays_linearly():
    config = small_config(epsilon=0.5, epsilon_final=0.1, epsilon_decay_steps=100)
    eps = config.epsilon_at(np.array([0, 50, 100, 1000]))
    np.testing.assert_allclose(eps, [0.5, 0.3, 0.1, 0.1])


def test_reference_controller_swings_up_and_balances():
    result = evaluate(SwingUpController(), 1, 2000, SwingUpPhysics())
    assert result.returns[0] >= 1900
    assert 0 < result.first_up_step[0] < 100


def test_q_values_used_for_acting_match_the_network():
    crowd = learner(small_config(), [0, 1])
    states = SwingUpBatch(2).reset(torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 3.0, 0.0]]))
    q = crowd.q_values(states)
    expected = q_all_actions(crowd.params, states[:, None, None, :].float())[:, :, 0]
    torch.testing.assert_close(q, expected)


def test_default_solved_threshold_follows_the_reference_controller():
    # docs/reproduction.md: 1800 if the controller reaches 1900, else its return minus 100.
    from agents.algorithms.crowdq import DEFAULT_SOLVED
    from agents.tasks.swingup.controllers import evaluate_controller

    achievable = evaluate_controller()["return"]
    expected = 1800.0 if achievable >= 1900 else achievable - 100
    assert DEFAULT_SOLVED == expected == CrowdQConfig().solved_threshold


# --- the learner's parts, its stores and its decision records ------------------------------------


def test_a_stored_v1_config_with_physics_loads_and_gives_up_its_physics():
    physics = {**dataclasses.asdict(SwingUpPhysics()), "restitution": 1.0}
    physics.pop("version")
    stored = {**small_config().to_dict(), "physics": physics}
    assert CrowdQConfig.from_dict(stored) == small_config()
    config, moved = split_v1_config(stored)
    assert moved == physics and "physics" not in config and "physics" in stored
    assert SwingUpPhysics.from_dict(moved).version == 1
    assert split_v1_config(small_config().to_dict())[1] is None


def test_the_learner_uses_the_network_optimiser_and_task_it_is_given():
    config = small_config(replays_per_episode=1)
    default = learner(config, [0, 1])
    # The same network and optimiser passed in explicitly: the same training.
    given = CrowdQ(config, [0, 1], task=TASK, network=crowdq_network(config, [0, 1]),
                   optimiser=SCG(iterations=3, batch_ndim=2))
    a, b = default.run_episode(), given.run_episode()
    assert all(torch.equal(a.updates[0][k], b.updates[0][k]) for k in a.updates[0])
    # No SCG iterations: the weights do not move.
    frozen = CrowdQ(config, [0, 1], task=TASK, optimiser=SCG(iterations=0, batch_ndim=2))
    before = {k: v.clone() for k, v in frozen.checkpoint().items()}
    update = frozen.run_episode().updates[0]
    assert all(torch.equal(before[k], update[k]) for k in before)
    # The task's physics is the simulator's.
    elastic = SwingUpTask(SwingUpPhysics(restitution=1.0, version=1))
    assert crowdq_for(elastic, config, [0]).env.physics == elastic.physics
    with pytest.raises(ValueError, match="batch shape"):
        CrowdQ(config, [0, 1], task=TASK, network=swingup_q_network((1, 3)))


def test_stores_declare_every_array_with_todays_dims():
    crowd = learner(small_config(hidden=(6,)), [0, 1])
    stores = crowd.stores()
    assert set(stores) == {"checkpoints.zarr", "replay.zarr"}
    ckpt = stores["checkpoints.zarr"]
    assert ckpt.rows == "checkpoints" and ckpt.chunk_rows == 50
    assert ckpt.arrays["w0"].dims == ("update", "member", "input", "hidden0")
    assert ckpt.arrays["w0"].shape == (3, 5, 6)
    assert ckpt.arrays["b0"].dims == ("update", "member", "hidden0")
    assert ckpt.arrays["w1"].dims == ("update", "member", "hidden0", "output")
    assert ckpt.arrays["b1"].shape == (3, 1)
    replay = stores["replay.zarr"]
    assert replay.rows == "transitions" and replay.chunk_rows == 10_000
    assert replay.arrays["state"].dims == ("transition", "variable")
    assert replay.arrays["reward"].shape == ()
    model = crowd.decision_model()
    assert model["layers"] == [[5, 6], [6, 1]] and model["parameters"] == ["w0", "b0", "w1", "b1"]
    assert [i["name"] for i in model["inputs"]] == ["x", "x_dot", "theta", "theta_dot", "action"]
    assert model["action_input"] is True and model["output"] == "q"


def test_probe_states_record_each_members_greedy_action_after_every_update():
    probe = np.array([[0.0, 0.0, np.pi, 0.0], [0.0, 0.0, 0.1, 1.0], [1.0, -1.0, 2.0, -3.0]])
    crowd = learner(small_config(replays_per_episode=2), [0, 1], probe_states=probe,
                    record_q=True)
    stores = crowd.stores()
    spec = stores["decisions.zarr"]
    assert spec.rows == "decisions" and spec.arrays["greedy"].dtype == "int8"
    assert spec.arrays["q"].dims == ("update", "member", "action", "probe")
    np.testing.assert_array_equal(spec.fixed["probe_state"], probe.astype(np.float32))
    result = crowd.run_episode()
    assert len(result.decisions) == 2
    last = result.decisions[-1]
    assert last["greedy"].dtype == torch.int8 and last["greedy"].shape == (2, 3, 3)
    assert last["q"].dtype == torch.float16 and last["q"].shape == (2, 3, 3, 3)
    states = torch.tensor(probe, dtype=torch.float32)
    q = q_all_actions(crowd.params, states.expand(2, 3, 3, 4))  # [R, M, P, A]
    assert torch.equal(last["greedy"].long(), q.argmax(-1))
    torch.testing.assert_close(last["q"].float(), q.transpose(-1, -2), atol=1e-2, rtol=1e-3)
    with pytest.raises(ValueError, match="probe_states"):
        learner(small_config(), [0], probe_states=np.zeros((2, 3)))
