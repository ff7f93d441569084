"""data/grid.py: the default state grid and parsing grids from text."""

import math

import pytest

import volatility as vol

# --- grids ------------------------------------------------------------------------------------


def test_default_grid_and_parsing():
    grid = vol.StateGrid()
    assert grid.dims == ("theta_dot", "theta") and grid.shape == (64, 64)
    assert grid.fixed == {"x": 0.0, "x_dot": 0.0}
    states = grid.states()
    assert states.shape == (64, 64, 4)
    assert states[0, -1, 2] == pytest.approx(math.pi) and states[-1, 0, 3] == 10.0
    parsed = vol.StateGrid.parse("theta=-pi:pi:64,theta_dot=-10:10:64", "x=0,x_dot=0")
    assert parsed == grid
    assert vol.StateGrid.parse(grid.spec, grid.fixed_spec) == grid
    custom = vol.StateGrid.parse("x=-2:2:5,theta_dot=-1:1:3", "theta=3.1416")
    assert custom.dims == ("theta_dot", "x") and custom.fixed == {"x_dot": 0.0, "theta": 3.1416}
    assert custom.label("x") == "x (m)" and custom.label("theta_dot") == "theta_dot (rad/s)"


@pytest.mark.parametrize("grid, fixed, message", [
    ("theta=-3:3:64,omega=-1:1:8", "", "unknown state variable 'omega'.*x, x_dot, theta"),
    ("theta=-3:3:64", "", "exactly two"),
    ("theta=-3:3,theta_dot=-1:1:8", "", "NAME=LOW:HIGH:POINTS"),
    ("theta=-3:3:sixty,theta_dot=-1:1:8", "", "not an integer"),
    ("theta=3:-3:64,theta_dot=-1:1:8", "", "low < high"),
    ("theta=-3:3:64,theta_dot=-1:1:8", "x=zero", "not a number"),
    ("theta=-3:3:64,theta_dot=-1:1:8", "theta=1", "both a grid axis and fixed"),
    ("theta=-3:3:64,theta_dot=-1:1:8", "x", "NAME=VALUE"),
])
def test_malformed_grids_are_value_errors(grid, fixed, message):
    with pytest.raises(ValueError, match=message):
        vol.StateGrid.parse(grid, fixed)
