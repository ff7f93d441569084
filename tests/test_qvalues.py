"""stats/qvalues.py: Q over grids agrees with each member's network, chunked and iterated alike, on
runs written by hand in the documented format."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr
import zarr
from handmade_runs import ACTIONS, SCALES, write_run

import volatility as vol

# --- Q over grids -----------------------------------------------------------------------------


def direct_q(run_dir: Path, update: int, member: int, states: np.ndarray) -> np.ndarray:
    """Q [action, ...] of one member from the stored weights, with a plain torch.nn module."""
    store = zarr.open_group(run_dir / "checkpoints.zarr", mode="r")
    net = torch.nn.Sequential(torch.nn.Linear(5, 20), torch.nn.Tanh(), torch.nn.Linear(20, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.from_numpy(store["w0"][update, member]).T)
        net[0].bias.copy_(torch.from_numpy(store["b0"][update, member]))
        net[2].weight.copy_(torch.from_numpy(store["w1"][update, member]).T)
        net[2].bias.copy_(torch.from_numpy(store["b1"][update, member]))
        s = torch.tensor(states, dtype=torch.float32) / torch.tensor(SCALES[:4])
        out = [net(torch.cat([s, torch.full((*s.shape[:-1], 1), a)], -1))[..., 0]
               for a in ACTIONS]
    return torch.stack(out).numpy()


def test_q_values_agree_with_each_members_network(trained):
    run_dir = trained / "swingup-crowdq-e2-s0"
    run = vol.open_run(run_dir)
    grid = vol.StateGrid({"theta": (-math.pi, math.pi, 17), "theta_dot": (-10, 10, 9)},
                         {"x": 0.3, "x_dot": -0.5})
    q = vol.q_values(run, grid, updates=[0, 3, run.complete_updates - 1])
    assert q.dims == ("update", "member", "action", "theta_dot", "theta")
    assert q.shape == (3, 2, 3, 9, 17) and q.dtype == np.float32
    assert q["action"].values.tolist() == [-1, 0, 1]
    assert q["step"].values.tolist() == run.checkpoints["step"].values[q["update"]].tolist()
    assert q.attrs["fixed_x"] == 0.3
    for update in (0, 3):
        for member in (0, 1):
            expected = direct_q(run_dir, update, member, grid.states())
            np.testing.assert_allclose(q.sel(update=update, member=member).values, expected,
                                       atol=2e-6)
    # run.network(update) is the same Q, laid out [member, ..., action].
    net_q = run.network(3)(grid.states())
    np.testing.assert_allclose(np.moveaxis(net_q, -1, 1), q.sel(update=3).values, atol=2e-6)


def test_q_values_chunks_slices_and_iteration_agree(trained):
    run = vol.open_run(trained / "swingup-crowdq-e2-s1")
    grid = vol.StateGrid({"theta": (-3, 3, 8), "x": (-2, 2, 5)})
    whole = vol.q_values(run, grid)
    assert whole.dims == ("update", "member", "action", "x", "theta")
    assert whole.sizes["update"] == run.complete_updates
    xr.testing.assert_identical(vol.q_values(run, grid, chunk=2), whole)
    xr.testing.assert_identical(vol.q_values(run, grid, threads=2), whole)  # split networks
    xr.testing.assert_identical(vol.q_values(run, grid, updates=slice(2, 5)),
                                whole.isel(update=slice(2, 5)))
    parts = list(vol.iter_q_values(run, grid, chunk=3))
    assert [p.sizes["update"] for p in parts] == [3, 3, 1]
    xr.testing.assert_identical(xr.concat(parts, "update"), whole)


@pytest.mark.parametrize("layers, action_input", [(((5, 4), (4, 3), (3, 1)), True),
                                                  (((4, 6), (6, 3)), False)])
def test_q_values_of_general_mlps_take_the_generic_path(tmp_path, layers, action_input):
    run_dir = write_run(tmp_path, "deep", steps=[0, 10, 20], layers=layers,
                        action_input=action_input)
    run = vol.open_run(run_dir)
    grid = vol.StateGrid({"theta": (-3, 3, 5), "theta_dot": (-2, 2, 4)})
    q = vol.q_values(run, grid)
    store = zarr.open_group(run_dir / "checkpoints.zarr", mode="r")
    s = torch.tensor(grid.states(), dtype=torch.float32) / torch.tensor(SCALES[:4])
    for update in range(3):
        for member in range(2):
            def layer(i, h, update=update, member=member):
                w = torch.from_numpy(store[f"w{i}"][update, member])
                return h @ w + torch.from_numpy(store[f"b{i}"][update, member])

            if action_input:
                expected = []
                for a in ACTIONS:
                    h = torch.cat([s, torch.full((*s.shape[:-1], 1), a)], -1)
                    h = layer(2, torch.tanh(layer(1, torch.tanh(layer(0, h)))))
                    expected.append(h[..., 0])
                expected = torch.stack(expected)
            else:
                expected = layer(1, torch.tanh(layer(0, s))).movedim(-1, 0)
            np.testing.assert_allclose(q.sel(update=update, member=member).values,
                                       expected.numpy(), atol=2e-6)


def test_a_run_being_written_reads_up_to_its_last_complete_update(tmp_path):
    path = write_run(tmp_path, "live", steps=[0, 10, 20, 30], status="running", extra_updates=3)
    run = vol.open_run(path)
    assert run.checkpoints.sizes["update"] == 4 and not run.is_complete
    assert "last complete update, 3" in run.note
    assert vol.q_values(run, vol.StateGrid({"theta": (-1, 1, 2), "x": (0, 1, 2)})
                        ).sizes["update"] == 4


def test_a_grid_over_other_state_variables_is_refused(tmp_path):
    run = vol.open_run(write_run(tmp_path, "r", steps=[0, 10]))
    grid = vol.StateGrid({"a": (0, 1, 2), "b": (0, 1, 2)}, {}, state_variables=["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="state variables"):
        vol.q_values(run, grid)
    with pytest.raises(ValueError, match="updates must lie"):
        vol.q_values(run, updates=[5])
