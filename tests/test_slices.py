"""stats/slices.py: the change maps over moving slices of tiny real swing-up runs equal the analysis
slice by slice."""


import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import exact_change_fraction  # noqa: E402

import volatility as vol  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


def test_change_maps_over_moving_slices_equal_the_analysis_slice_by_slice(crowd, single):
    for run in (crowd, single):
        path = vol.trajectory(run, steps=40)
        states = np.stack([path[v].values for v in run.state_variables], axis=-1)[::8]
        maps = vol.slice_change_fraction(run, states, GRID, "all", threads=1)
        assert maps.dims == ("frame", "theta_dot", "theta")
        assert maps.shape == (len(states), 12, 20)
        assert maps.attrs["window_updates"] == run.complete_updates
        for k, state in enumerate(states):
            np.testing.assert_array_equal(maps.values[k], exact_change_fraction(run, state))
        # The slices really move with the agent: the cart's x and x_dot change the maps.
        assert len({maps.values[k].tobytes() for k in range(len(states))}) > 1


def test_the_general_network_path_gives_the_same_maps(crowd):
    states = np.array([[0.3, -0.5, 2.0, 1.0], [-1.0, 1.0, 0.0, 0.0]])
    fast = vol.slice_change_fraction(crowd, states, GRID, "all", threads=1)
    general = vol.slice_change_fraction(crowd, states, GRID, "all", threads=1, fast=False)
    np.testing.assert_array_equal(fast.values, general.values)


def test_the_solved_window_of_a_short_run_opens_with_a_lower_min_step(single):
    with pytest.raises(vol.EmptyWindowError):
        vol.slice_change_fraction(single, np.zeros((1, 4)), GRID, "solved")
    maps = vol.slice_change_fraction(single, np.zeros((1, 4)), GRID, "solved", min_step=0)
    assert maps.attrs["window_updates"] == len(vol.select_window(single, "solved", 0))


def test_slices_of_an_angle_grid_keep_the_angle_and_hold_the_frame_elsewhere(tmp_path):
    """An Acrobot ensemble recorded as mlp weights; a slice over (theta1, theta1_dot) sets
    cos/sin theta1 from the axis and takes every other feature from the frame, so the maps are
    the hand count of vote changes over those states (and the default grid is the task's)."""
    import gymnasium as gym
    import torch
    from torch import nn

    import agents
    from agents.core.voting import vote

    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(6, 8), nn.ReLU(), nn.Linear(8, 3)) for _ in range(3)]
    env = gym.make("Acrobot-v1")
    rec = agents.record(tmp_path / "runs", env, q=nets)
    s, _ = env.reset(seed=0)
    for update in range(6):
        for _ in range(4):
            s2, r, term, trunc, _ = env.step(int(update % 3))
            rec.transition(s, update % 3, r, s2, term)
            s = s2
        with torch.no_grad():  # a large random step: decisions change over the slice
            for p in (p for n in nets for p in n.parameters()):
                p.add_(torch.randn_like(p) * 0.3)
        rec.update(step=4 * (update + 1))
    rec.close()
    run = vol.open_run(rec.path)
    frames = np.array([[0.6, 0.8, -0.28, 0.96, 0.5, -1.0], [1.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    maps = vol.slice_change_fraction(run, frames, "theta1=-pi:pi:9,theta1_dot=-4:4:5", "all")
    grid = vol.StateGrid.parse("theta1=-pi:pi:9,theta1_dot=-4:4:5", None, run.state_variables,
                               task=run.task_spec)
    for k, frame in enumerate(frames):
        states = grid.states()
        states[..., [2, 3, 5]] = frame[[2, 3, 5]]  # cos/sin theta2 and theta2_dot: the frame's
        flat = torch.tensor(states.reshape(-1, 6), dtype=torch.float32)
        decisions = [vote(run.network(u)(flat).movedim(0, -2)).numpy()
                     for u in range(run.complete_updates)]
        changes = sum((a != b) for a, b in zip(decisions, decisions[1:]))
        np.testing.assert_array_equal(maps.values[k].ravel(), changes / (len(decisions) - 1))
    assert maps.values.std() > 0  # the angle varies across the slice
    default = vol.slice_change_fraction(run, frames[:1], None, "all")
    assert default.dims[1:] == ("theta1_dot", "theta1") and default.shape[1:] == (32, 32)
