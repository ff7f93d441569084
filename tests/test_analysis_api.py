"""The analysis API: metrics on hand-made arrays, Q over grids, windows, analyze, bad inputs."""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr
import zarr

import volatility as vol
from agents.algorithms.crowdq import CrowdQConfig, vote
from agents.core.driver import train_swingup
from volatility.data.windows import EmptyWindowError, NeverSolvedError, parse_window

SCALES = [2.2, 6.0, math.pi, 14.0, 1.0]
ACTIONS = [-1.0, 0.0, 1.0]


# --- runs written by hand in the documented format (no code of this package) -----------------


def network_description(layers, action_input=True):
    names = ["x", "x_dot", "theta", "theta_dot"] + (["action"] if action_input else [])
    return {"kind": "mlp", "layers": layers, "activation": "tanh",
            "parameter_names": [f"{k}{i}" for i in range(len(layers)) for k in "wb"],
            "inputs": [{"name": n, "scale": s} for n, s in zip(names, SCALES)],
            "action_input": action_input, "actions": ACTIONS, "output": "q"}


def write_run(root: Path, name: str, *, steps, evaluations=(), members=2, layers=((5, 6), (6, 1)),
              action_input=True, complete_updates=None, status="complete", threshold=100.0,
              seed=0, extra_updates=0) -> Path:
    """A run directory written with zarr and json only; ``extra_updates`` beyond the counts."""
    run = root / name
    run.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    steps = np.asarray(steps, dtype=np.int64)
    n_held = len(steps) + extra_updates
    group = zarr.open_group(run / "checkpoints.zarr", mode="w", zarr_format=3)
    n_layers = len(layers)
    for i, (fan_in, fan_out) in enumerate(layers):
        unit = "output" if i == n_layers - 1 else f"hidden{i}"
        fan = "input" if i == 0 else f"hidden{i - 1}"
        for kind, shape, dims in (("w", (fan_in, fan_out), [fan, unit]), ("b", (fan_out,), [unit])):
            values = rng.normal(size=(n_held, members, *shape)).astype(np.float32)
            group.create_array(f"{kind}{i}", data=values, chunks=(50, members, *shape),
                               config={"write_empty_chunks": True},
                               dimension_names=["update", "member", *dims],
                               attributes={"coordinates": "step episode replay"})
    all_steps = np.concatenate([steps, steps[-1] + 100 * np.arange(1, extra_updates + 1)])
    for coord, values in (("update", np.arange(n_held)), ("step", all_steps),
                          ("episode", all_steps // 100), ("replay", np.zeros(n_held))):
        group.create_array(coord, data=values.astype(np.int64), dimension_names=["update"],
                           config={"write_empty_chunks": True})
    with warnings.catch_warnings():  # zarr 3: consolidated metadata is not in its v3 spec yet
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(run / "checkpoints.zarr")
    lines = "".join(json.dumps(e) + "\n" for e in evaluations)
    (run / "evaluation.jsonl").write_text(lines)
    meta = {"format": "crowd-volatility-run", "format_version": 1, "algorithm": "handmade",
            "task": "swingup", "seed": seed, "ensemble_size": members, "status": status,
            "complete_updates": len(steps) if complete_updates is None else complete_updates,
            "counts": {"updates": len(steps), "evaluations": len(evaluations),
                       "evaluation_bytes": len(lines.encode())},
            "config": {"solved_threshold": threshold, "ensemble_size": members},
            "network": network_description([list(x) for x in layers], action_input),
            "environment": {"state_variables": ["x", "x_dot", "theta", "theta_dot"]}}
    (run / "run.json").write_text(json.dumps(meta))
    return run


def evaluation(step, update, ret, threshold=100.0):
    return {"step": step, "update": update, "return": ret, "first_up_step": -1,
            "solved": ret >= threshold}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two tiny real runs (N_e = 2, seeds 0 and 1) from the training code, about 3 s."""
    root = tmp_path_factory.mktemp("trained")
    config = CrowdQConfig(ensemble_size=2, total_steps=600, steps_per_episode=200,
                          replays_per_episode=2, batch_size=32, scg_iterations=2,
                          evaluation_steps=50)
    train_swingup(config, [0, 1], root, threads=1)
    return root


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


def test_policy_churn_on_visited_states_is_reproducible(trained):
    run = vol.open_run(trained / "swingup-crowdq-e2-s0")
    churn = vol.policy_churn_on_states(run, n_states=50, seed=1)
    assert churn.dims == ("update",) and churn.sizes["update"] == run.complete_updates - 1
    assert ((churn >= 0) & (churn <= 1)).all() and churn.attrs["n_states"] == 50
    xr.testing.assert_identical(churn, vol.policy_churn_on_states(run, n_states=50, seed=1))


# --- windows ----------------------------------------------------------------------------------


STEPS = [0] + [s for s in range(40_000, 200_001, 40_000) for _ in range(2)]  # 2 updates a step


def test_solved_window_starts_at_the_later_of_solving_and_1e5_steps(tmp_path):
    # Solves at step 40k (update 2): the window starts at the first update at >= 1e5 (120k).
    early = write_run(tmp_path, "early", steps=STEPS, evaluations=[
        evaluation(40_000, 2, 150), evaluation(80_000, 4, 10), evaluation(120_000, 6, 150)])
    index = vol.select_window(vol.open_run(early), "solved")
    assert index.tolist() == [5, 6, 7, 8, 9, 10]
    # Solves at step 160k (update 8; the update recorded, not the step, decides).
    late = write_run(tmp_path, "late", steps=STEPS, evaluations=[
        evaluation(40_000, 2, 10), evaluation(160_000, 8, 150), evaluation(200_000, 10, 150)])
    assert vol.select_window(vol.open_run(late), "solved").tolist() == [8, 9, 10]
    # A writer that records no update field: the last update made by that step.
    no_update = write_run(tmp_path, "no-update", steps=STEPS, evaluations=[
        {"step": 160_000, "return": 150.0}])
    assert vol.select_window(vol.open_run(no_update), "solved").tolist() == [8, 9, 10]


def test_step_and_all_windows(tmp_path):
    run = vol.open_run(write_run(tmp_path, "r", steps=STEPS))
    assert vol.select_window(run, (80_000, 120_000)).tolist() == [3, 4, 5, 6]
    assert vol.select_window(run, "8e4:1.2e5").tolist() == [3, 4, 5, 6]
    assert vol.select_window(run, "all").tolist() == list(range(len(STEPS)))
    assert vol.select_window(run, "160000:").tolist() == [7, 8, 9, 10]


def test_a_run_that_never_solved_has_no_solved_window(tmp_path):
    run = vol.open_run(write_run(tmp_path, "never", steps=STEPS,
                                 evaluations=[evaluation(40_000, 2, 10)]))
    with pytest.raises(NeverSolvedError, match="never solved"):
        vol.select_window(run, "solved")


@pytest.mark.parametrize("window", [(1e6, 2e6), (0, 0), "solved"])
def test_empty_windows_are_errors(tmp_path, window):
    # Solved at update 2, but the run ends before 1e5 steps: the solved window is empty too.
    run = vol.open_run(write_run(tmp_path, "short", steps=STEPS[:3],
                                 evaluations=[evaluation(40_000, 2, 150)]))
    with pytest.raises(EmptyWindowError, match="empty"):
        vol.select_window(run, window)


@pytest.mark.parametrize("text", ["", "sometimes", "1:2:3", "a:b", "5:1"])
def test_malformed_windows_are_value_errors(text):
    with pytest.raises(ValueError, match="window"):
        parse_window(text)


def test_parse_window():
    assert parse_window("solved") == "solved" and parse_window("ALL") == "all"
    assert parse_window("1e5:3e5") == (1e5, 3e5) and parse_window(":5") == (0.0, 5.0)


# --- reading runs -----------------------------------------------------------------------------


def test_open_runs_groups_reruns_by_configuration(trained, tmp_path):
    runs = vol.open_runs(trained)
    assert list(runs.groups) == ["swingup-crowdq-e2"]
    assert [r.seed for r in runs.groups["swingup-crowdq-e2"]] == [0, 1] and len(runs) == 2
    run = runs.runs[0]
    assert run.ensemble_size == 2 and run.is_complete and run.note is None
    assert run.config["batch_size"] == 32
    assert run.checkpoints.sizes["update"] == run.complete_updates == 7
    assert set(run.evaluations.data_vars) >= {"return", "first_up_step", "solved"}
    assert run.evaluations["update"].values.tolist() == [2, 4, 6]
    assert run.training.sizes["episode"] == 3 and "td_error" in run.training


def test_a_run_being_written_reads_up_to_its_last_complete_update(tmp_path):
    path = write_run(tmp_path, "live", steps=[0, 10, 20, 30], status="running", extra_updates=3)
    run = vol.open_run(path)
    assert run.checkpoints.sizes["update"] == 4 and not run.is_complete
    assert "last complete update, 3" in run.note
    assert vol.q_values(run, vol.StateGrid({"theta": (-1, 1, 2), "x": (0, 1, 2)})
                        ).sizes["update"] == 4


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


# --- bad inputs -------------------------------------------------------------------------------


def bad_run(tmp_path: Path, problem: str) -> Path:
    path = write_run(tmp_path, "r", steps=[0, 10])
    meta = json.loads((path / "run.json").read_text())
    if problem == "corrupt":
        (path / "run.json").write_text('{"format": "crowd-volatility-run", ')
    elif problem == "foreign":
        (path / "run.json").write_text(json.dumps({"format": "someone-elses", "seed": 0}))
    elif problem == "zero updates":
        meta["complete_updates"] = 0
        (path / "run.json").write_text(json.dumps(meta))
    elif problem == "no checkpoints":
        import shutil

        shutil.rmtree(path / "checkpoints.zarr")
    elif problem == "bad network":
        meta["network"]["layers"] = [[7, 6], [6, 1]]
        (path / "run.json").write_text(json.dumps(meta))
    return path


@pytest.mark.parametrize("problem, message", [
    ("corrupt", "corrupt"),
    ("foreign", "not a crowd-volatility-run file"),
    ("zero updates", "zero complete updates"),
    ("no checkpoints", "no checkpoints.zarr"),
    ("bad network", "inputs"),
])
def test_bad_runs_raise_one_line_run_errors(tmp_path, problem, message):
    path = bad_run(tmp_path, problem)
    for opener in (vol.open_run, vol.open_runs):
        with pytest.raises(vol.RunError, match=message) as error:
            opener(path)
        assert "\n" not in str(error.value)


def test_missing_folders_and_folders_without_runs(tmp_path):
    with pytest.raises(vol.RunError, match="does not exist"):
        vol.open_run(tmp_path / "nowhere")
    with pytest.raises(vol.RunError, match="does not exist"):
        vol.open_runs(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(vol.RunError, match="no runs below"):
        vol.open_runs(tmp_path / "empty")


def test_a_grid_over_other_state_variables_is_refused(tmp_path):
    run = vol.open_run(write_run(tmp_path, "r", steps=[0, 10]))
    grid = vol.StateGrid({"a": (0, 1, 2), "b": (0, 1, 2)}, {}, state_variables=["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="state variables"):
        vol.q_values(run, grid)
    with pytest.raises(ValueError, match="updates must lie"):
        vol.q_values(run, updates=[5])


def test_update_at_picks_the_last_update_made_by_a_step(trained):
    run = vol.open_run(trained / "swingup-crowdq-e2-s0")
    steps = run.steps  # 0, then two updates at 200, two at 400, two at 600
    assert list(steps) == [0, 200, 200, 400, 400, 600, 600]
    assert run.update_at(0) == 0
    assert run.update_at(399) == 2 and run.update_at(400) == 4
    assert run.update_at(10**9) == run.complete_updates - 1
    with pytest.raises(ValueError, match="no update at or before step -1"):
        run.update_at(-1)
