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
