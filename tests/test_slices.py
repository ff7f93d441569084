"""stats/slices.py: the change maps over moving slices of tiny real swing-up runs equal the analysis
slice by slice."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import train_tiny_runs  # noqa: E402

import volatility as vol  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Tiny real runs, N_e = 1 and 5, seed 0; every evaluation 'solves' (9 updates)."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"), sizes=(1, 5), seeds=(0,),
                           total_steps=800, batch_size=64, scg_iterations=3,
                           evaluation_steps=60)


@pytest.fixture(scope="module")
def single(runs):
    return vol.open_run(runs / "swingup-crowdq-e1-s0")


@pytest.fixture(scope="module")
def crowd(runs):
    return vol.open_run(runs / "swingup-crowdq-e5-s0")


def exact_change_fraction(run, state, grid_spec=GRID, window="all"):
    """The analysis path (torch, q_values -> vote -> change_fraction) on the slice at ``state``."""
    fixed = {v: float(x) for v, x in zip(run.state_variables, state)
             if v not in ("theta", "theta_dot")}
    grid = vol.StateGrid.parse(grid_spec, ",".join(f"{k}={v!r}" for k, v in fixed.items()))
    q = vol.q_values(run, grid, updates=vol.select_window(run, window), threads=1)
    return vol.change_fraction(vol.ensemble_decision(q)).values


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
