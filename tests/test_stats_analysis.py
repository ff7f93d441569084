"""stats/analysis.py: analyze's documented variables, windows and a real run (the discrete space).
"""

import json

import numpy as np
import pytest
import xarray as xr
from handmade_runs import evaluation, write_run

import volatility as vol
from volatility.data.windows import EmptyWindowError

# --- windows ----------------------------------------------------------------------------------


STEPS = [0] + [s for s in range(40_000, 200_001, 40_000) for _ in range(2)]  # 2 updates a step


# --- analyze ----------------------------------------------------------------------------------


def test_analyze_has_the_documented_variables_and_round_trips_through_netcdf(tmp_path):
    root = tmp_path / "runs"
    evals = [evaluation(40_000, 2, 150), evaluation(120_000, 6, 150)]
    for seed in (0, 1):
        write_run(root, f"e1-s{seed}", steps=STEPS, evaluations=evals, members=1, seed=seed)
    write_run(root, "e3-s0", steps=STEPS, evaluations=evals, members=3, seed=0)
    write_run(root, "e3-s1", steps=STEPS, evaluations=[evaluation(40_000, 2, 5)], members=3,
              seed=1)
    grid = vol.StateGrid({"theta": (-3, 3, 6), "theta_dot": (-5, 5, 4)})
    ds = vol.analyze(vol.open_runs(root), grid, window="solved", progress=False, chunk=4)

    cells = ("theta_dot", "theta")
    expected = {
        "q_final": ("ensemble_size", "action", *cells), "q_surface": ("ensemble_size", *cells),
        "q_difference": ("ensemble_size", *cells), "decision_changes": ("ensemble_size", *cells),
        "change_fraction": ("ensemble_size", *cells), "majority_size": ("ensemble_size", *cells),
        "churn_mean": ("ensemble_size",), "runs_total": ("ensemble_size",),
        "runs_analyzed": ("ensemble_size",), "runs_solved": ("ensemble_size",),
        "run_q_final": ("run", "action", *cells), "run_decision_changes": ("run", *cells),
        "run_change_fraction": ("run", *cells), "run_majority_size": ("run", *cells),
        "run_churn": ("run", "window_update"), "run_churn_mean": ("run",),
    }
    for name, dims in expected.items():
        assert ds[name].dims == dims, name
    assert ds["ensemble_size"].values.tolist() == [1, 3]
    assert ds["runs_analyzed"].values.tolist() == [2, 1]
    assert ds["runs_solved"].values.tolist() == [2, 1]
    assert ds["seed"].values.tolist() == [0, 1, 0]
    assert ds["run_ensemble_size"].values.tolist() == [1, 1, 3]
    left_out = json.loads(ds.attrs["left_out"])
    assert [(x["run"], x["reason"]) for x in left_out] == [("e3-s1", "never solved")]
    assert ds.attrs["window"] == "solved" and ds.attrs["grid"] == grid.spec

    # The means are the reruns' values, which are the metric functions on the window.
    run = vol.open_run(root / "e3-s0")
    q = vol.q_values(run, grid, updates=vol.select_window(run, "solved"))
    decisions = vol.ensemble_decision(q)
    np.testing.assert_array_equal(ds["decision_changes"].sel(ensemble_size=3),
                                  vol.decision_changes(decisions))
    np.testing.assert_allclose(ds["majority_size"].sel(ensemble_size=3),
                               vol.majority_size(q).mean("update"))
    np.testing.assert_allclose(ds["churn_mean"].sel(ensemble_size=3),
                               vol.policy_churn(decisions).mean())
    assert ds["majority_size"].sel(ensemble_size=1).values.min() == 1.0  # one member agrees
    final = q.isel(update=-1).mean("member")
    np.testing.assert_allclose(ds["q_difference"].sel(ensemble_size=3),
                               final.sel(action=-1) - final.sel(action=1), rtol=1e-6)
    np.testing.assert_allclose(ds["q_surface"].sel(ensemble_size=3), final.max("action"),
                               rtol=1e-6)

    path = tmp_path / "volatility.nc"
    ds.to_netcdf(path)
    with xr.open_dataset(path) as back:
        xr.testing.assert_identical(back.load(), ds)


def test_analyze_with_no_window_anywhere_is_an_error(trained):
    with pytest.raises(EmptyWindowError, match="none of the 2 runs"):
        vol.analyze(trained, window="solved", progress=False)


def test_analyze_a_real_run_over_all_updates(trained):
    grid = vol.StateGrid({"theta": (-3, 3, 5), "theta_dot": (-5, 5, 3)})
    ds = vol.analyze(trained, grid, window="all", progress=False)
    assert ds.sizes["run"] == 2 and ds.sizes["window_update"] == 6
    assert float(ds["change_fraction"].max()) <= 1.0
