"""stats/metrics.py: greedy actions, the ensemble decision, majority size, decision changes and
churn, on hand-made arrays and a real run."""


import numpy as np
import pytest
import torch
import xarray as xr
from handmade_runs import ACTIONS

import volatility as vol
from agents.algorithms.crowdq import vote

# --- metrics on hand-made arrays --------------------------------------------------------------


def q_array(values, **extra_dims):
    """Q ``[*extra, member, action]`` as a DataArray with action values -1, 0, 1."""
    values = np.asarray(values, dtype=np.float32)
    dims = (*extra_dims, "member", "action")
    return xr.DataArray(values, dims=dims, coords={"action": [-1, 0, 1], **extra_dims})


def test_greedy_actions_are_action_values_with_ties_to_the_first():
    q = q_array([[1, 3, 2], [5, 5, 0], [0, 0, 0]])
    assert vol.greedy_actions(q).values.tolist() == [0, -1, -1]
    assert vol.greedy_actions(q).dims == ("member",)


@pytest.mark.parametrize("members, expected", [
    ([[1, 3, 2], [0, 2, 1], [3, 0, 0]], 0),          # votes 0, 0, -1: the majority
    ([[3, 0, 0], [0, 1, 0], [0, 0, 1]], -1),         # one vote each: highest mean Q (-1: 1.0)
    ([[0, 0, 2], [2, 0, 0], [0, 2, 0], [0, 0, 2]], 1),  # +1 has two votes
    ([[1, 0, 0], [0, 0, 1]], -1),                    # a tie with equal means: the first action
    ([[1, 1, 0], [1, 1, 0]], -1),                    # ties within members: their first action
    ([[2, 0, 0], [0, 0, 1], [0, 0, 1.5]], 1),        # +1 wins 2 votes to 1 despite a lower mean
])
def test_ensemble_decision_is_the_training_vote(members, expected):
    q = q_array(members)
    decision = vol.ensemble_decision(q)
    assert decision.item() == expected
    assert decision.item() == ACTIONS[int(vote(torch.tensor(members, dtype=torch.float32)))]


def test_ensemble_decision_and_majority_size_per_cell_match_vote_on_random_ties():
    rng = np.random.default_rng(3)
    q = rng.integers(0, 3, size=(4, 5, 6, 7, 3)).astype(np.float32)  # many exact ties
    da = xr.DataArray(q, dims=("update", "theta_dot", "theta", "member", "action"),
                      coords={"action": [-1, 0, 1]})
    expected = np.array(ACTIONS)[vote(torch.from_numpy(q)).numpy()]
    decision = vol.ensemble_decision(da.transpose("update", "member", "action", ...))
    assert decision.dims == ("update", "theta_dot", "theta")
    np.testing.assert_array_equal(decision.values, expected)
    greedy = np.array(ACTIONS)[q.argmax(-1)]
    np.testing.assert_array_equal(vol.majority_size(da).values,
                                  (greedy == expected[..., None]).sum(-1))
    xr.testing.assert_identical(vol.majority_size(da, vol.ensemble_decision(da)),
                                vol.majority_size(da))


def test_majority_size_counts_members_agreeing_with_the_decision():
    q = q_array([[[1, 3, 2], [0, 2, 1], [3, 0, 0]],     # votes 0, 0, -1 -> decision 0: 2 agree
                 [[0, 0, 1], [0, 0, 1], [0, 0, 1]]],    # unanimous +1: 3 agree
                theta=[0.0, 1.0])
    size = vol.majority_size(q)
    assert size.values.tolist() == [2, 3] and size.dims == ("theta",)


def decisions_array(values):
    values = np.asarray(values)
    return xr.DataArray(values, dims=("update", "theta"),
                        coords={"update": np.arange(len(values)),
                                "step": ("update", 100 * np.arange(len(values)))})


def test_decision_changes_and_change_fraction_count_consecutive_pairs():
    d = decisions_array([[-1, 1, 0], [-1, -1, 0], [1, 1, 0], [1, -1, 0], [-1, 1, 0]])
    assert vol.decision_changes(d).values.tolist() == [2, 4, 0]
    np.testing.assert_allclose(vol.change_fraction(d).values, [0.5, 1.0, 0.0])
    # Only consecutive pairs count: going away and coming back is two changes.
    assert vol.decision_changes(decisions_array([[0], [1], [0]])).item() == 2


def test_policy_churn_is_the_fraction_of_cells_changed_per_update():
    d = decisions_array([[-1, 1, 0, 0], [-1, -1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]])
    churn = vol.policy_churn(d)
    np.testing.assert_allclose(churn.values, [0.25, 1.0, 0.0])
    assert churn["update"].values.tolist() == [1, 2, 3]
    assert churn["step"].values.tolist() == [100, 200, 300]


def test_change_metrics_need_two_updates():
    with pytest.raises(ValueError, match="at least two"):
        vol.decision_changes(decisions_array([[1, 0]]))


def test_policy_churn_on_visited_states_is_reproducible(trained):
    run = vol.open_run(trained / "swingup-crowdq-e2-s0")
    churn = vol.policy_churn_on_states(run, n_states=50, seed=1)
    assert churn.dims == ("update",) and churn.sizes["update"] == run.complete_updates - 1
    assert ((churn >= 0) & (churn <= 1)).all() and churn.attrs["n_states"] == 50
    xr.testing.assert_identical(churn, vol.policy_churn_on_states(run, n_states=50, seed=1))
