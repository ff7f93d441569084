"""Continuous-action volatility (DDPG runs): the metrics against hand computations, the ddpg
decision model against torch.nn, the decision records read as xarray, the maps, integrity.

The runs here are written by hand in the documented format (run format 2, the DDPG layout of
docs/run-format.md) with zarr and json only; their decision records come from a torch.nn
reference of the actor and critics, so the model's evaluation is checked against it.
"""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr
import zarr
from torch import nn

import volatility as vol
from agents.core.integrity import check_run
from volatility.data.records import RunError
from volatility.stats import box as vb

torch.set_num_threads(1)

STATE = ["hull_angle", "hull_angular_velocity", "v_x"]
ACTION_NAMES = ["hip", "knee"]
LOW, HIGH = [-1.0, -2.0], [1.0, 2.0]


# --- a DDPG run written by hand ------------------------------------------------------------------


def actor_reference(weights: dict, low=LOW, high=HIGH) -> nn.Module:
    """The actor as torch.nn layers (Linear's weight is w.T)."""
    n = sum(k.startswith("actor_w") for k in weights)
    layers = []
    for k in range(n):
        w, b = weights[f"actor_w{k}"], weights[f"actor_b{k}"]
        lin = nn.Linear(*w.shape)
        lin.weight.data = torch.tensor(w.T.copy())
        lin.bias.data = torch.tensor(b.copy())
        layers += [lin, nn.ReLU() if k < n - 1 else nn.Tanh()]
    net = nn.Sequential(*layers)
    lo, hi = torch.tensor(low), torch.tensor(high)
    return lambda s: lo + (net(s) + 1) / 2 * (hi - lo)


def critic_reference(weights: dict, member: int):
    """Critic ``member`` as torch.nn layers: relu(L0(s)), relu(L1(cat(h, a))), L2(h)."""
    lins = []
    for k in range(3):
        w, b = weights[f"critic_w{k}"][member], weights[f"critic_b{k}"][member]
        lin = nn.Linear(*w.shape)
        lin.weight.data = torch.tensor(w.T.copy())
        lin.bias.data = torch.tensor(b.copy())
        lins.append(lin)

    def q(s, a):
        h = torch.relu(lins[0](s))
        h = torch.relu(lins[1](torch.cat([h, a], -1)))
        return lins[2](h)[..., 0]

    return q


def _array(group, name, data, dims, chunk=4):
    group.create_array(name, data=data, chunks=(chunk, *data.shape[1:]),
                       config={"write_empty_chunks": True}, dimension_names=dims)


def ddpg_weights(rng, members, hidden, updates, drift=0.3):
    """Weights of every update: a random start, then a random walk (float32)."""
    h0, h1 = hidden
    d, a = len(STATE), len(ACTION_NAMES)
    shapes = {"actor_w0": (d, h0), "actor_b0": (h0,), "actor_w1": (h0, h1), "actor_b1": (h1,),
              "actor_w2": (h1, a), "actor_b2": (a,),
              "critic_w0": (members, d, h0), "critic_b0": (members, h0),
              "critic_w1": (members, h0 + a, h1), "critic_b1": (members, h1),
              "critic_w2": (members, h1, 1), "critic_b2": (members, 1)}
    out = {}
    for name, shape in shapes.items():
        start = rng.normal(size=shape)
        steps = rng.normal(scale=drift, size=(updates, *shape))
        steps[0] = 0
        out[name] = (start + np.cumsum(steps, 0)).astype(np.float32)
    return out


def write_ddpg_run(root: Path, members=2, seed=0, updates=7, checkpoint_every=3, hidden=(5, 4),
                   probes=6, combine="mean", grid_points=(5, 4), records_listed=True,
                   evaluations=(), drift=0.3, name=None) -> Path:
    """A complete DDPG run (contract layout, small): weights of every update from
    :func:`ddpg_weights`, checkpoints at 0, k, 2k, ... and the last update, decision records of
    every update from the torch.nn reference."""
    rng = np.random.default_rng(seed)
    run = root / (name or f"toy-v0-ddpg-e{members}-s{seed}")
    run.mkdir(parents=True)
    weights = ddpg_weights(rng, members, hidden, updates, drift)
    probe = rng.normal(size=(probes, len(STATE))).astype(np.float32)
    steps = 10 * np.arange(updates, dtype=np.int64) + 50
    rows = sorted(set(range(0, updates, checkpoint_every)) | {updates - 1})
    arrays = {}
    group = zarr.open_group(run / "checkpoints.zarr", mode="w", zarr_format=3)
    for name, values in weights.items():
        h0, h1 = hidden
        part, k = name.split("_")[0], int(name[-1])
        kind = name.split("_")[1][0]
        if part == "actor":
            fan_in = ["observation", "actor_hidden0", "actor_hidden1"][k]
            fan_out = ["actor_hidden0", "actor_hidden1", "action_dim"][k]
            lead = ["update"]
        else:
            fan_in = ["observation", "critic_input1", "critic_hidden1"][k]
            fan_out = ["critic_hidden0", "critic_hidden1", "critic_output"][k]
            lead = ["update", "member"]
        dims = [*lead, fan_in, fan_out] if kind == "w" else [*lead, fan_out]
        _array(group, name, values[rows], dims)
        arrays[name] = {"dims": dims, "dtype": "float32"}
    for coord, values in (("update", np.array(rows)), ("step", steps[rows]),
                          ("episode", np.array(rows) // 3), ("replay", np.zeros(len(rows)))):
        _array(group, coord, values.astype(np.int64), ["update"], 20)
        arrays[coord] = {"dims": ["update"], "dtype": "int64"}
    # decision records of every update, from the torch.nn reference
    actions = np.empty((updates, len(ACTION_NAMES), probes), np.float32)
    critic_q = np.empty((updates, members, probes), np.float32)
    s = torch.from_numpy(probe)
    with torch.no_grad():
        for u in range(updates):
            at = {k: v[u] for k, v in weights.items()}
            a = actor_reference(at)(s)
            actions[u] = a.numpy().T
            for m in range(members):
                critic_q[u, m] = critic_reference(at, m)(s, a).numpy()
    records = zarr.open_group(run / "decisions.zarr", mode="w", zarr_format=3)
    _array(records, "update", np.arange(updates, dtype=np.int64), ["update"], 20)
    _array(records, "step", steps, ["update"], 20)
    _array(records, "action", actions, ["update", "action_dim", "probe"])
    _array(records, "critic_q", critic_q, ["update", "member", "probe"])
    records.create_array("probe_state", data=probe, dimension_names=["probe", "variable"],
                         config={"write_empty_chunks": True})
    transitions = 40
    replay = zarr.open_group(run / "replay.zarr", mode="w", zarr_format=3)
    replay_arrays = {"state": (["transition", "variable"], (transitions, len(STATE))),
                     "action": (["transition", "action_dim"], (transitions, 2)),
                     "reward": (["transition"], (transitions,)),
                     "next_state": (["transition", "variable"], (transitions, len(STATE)))}
    for key, (dims, shape) in replay_arrays.items():
        _array(replay, key, rng.normal(size=shape).astype(np.float32), dims, 20)
    _array(replay, "terminated", np.zeros(transitions, np.uint8), ["transition"], 20)
    for store in (run / "checkpoints.zarr", run / "decisions.zarr", run / "replay.zarr"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            zarr.consolidate_metadata(store)
    lines = "".join(json.dumps(e) + "\n" for e in evaluations)
    (run / "evaluation.jsonl").write_text(lines)
    h0, h1 = hidden
    actor_names = [f"actor_{k}{i}" for i in range(3) for k in "wb"]
    critic_names = [f"critic_{k}{i}" for i in range(3) for k in "wb"]
    decision_records = {"store": "decisions.zarr", "probe": "probe_state", "every": 1}
    if records_listed:
        decision_records["records"] = ["action", "critic_q"]
    grid_axes = {"hull_angle": [-0.5, 0.5, grid_points[0]],
                 "hull_angular_velocity": [-0.2, 0.2, grid_points[1]]}
    meta = {
        "format": "crowd-volatility-run", "format_version": 2, "algorithm": "ddpg",
        "task": {"id": "gym", "env_id": "Toy-v0",
                 "settings": {"env_id": "Toy-v0", "kwargs": {}},
                 "state": [{"name": n, "units": "", "wrap": None} for n in STATE],
                 "grid": grid_axes, "fixed": "reference",
                 "reference_state": [float(v) for v in probe[0]], "start_state": None,
                 "evaluation": {"steps": 20, "solved_threshold": 300.0}},
        "action_space": {"kind": "box", "low": LOW, "high": HIGH, "names": ACTION_NAMES},
        "decision_model": {
            "kind": "ddpg",
            "actor": {"layers": [[3, h0], [h0, h1], [h1, 2]], "activation": "relu",
                      "output": "tanh", "parameters": actor_names,
                      "action_low": LOW, "action_high": HIGH},
            "critic": {"layers": [[3, h0], [h0 + 2, h1], [h1, 1]], "activation": "relu",
                       "action_layer": 1, "parameters": critic_names},
            "combine": combine, "shared": actor_names,
            "parameters": actor_names + critic_names, "output": "q"},
        "seed": seed, "ensemble_size": members,
        "config": {"ensemble_size": members, "seed": seed, "checkpoint_every": checkpoint_every},
        "stores": {
            "checkpoints.zarr": {"rows": "checkpoints", "arrays": arrays},
            "decisions.zarr": {"rows": "decisions", "arrays": {
                "update": {"dims": ["update"], "dtype": "int64"},
                "step": {"dims": ["update"], "dtype": "int64"},
                "action": {"dims": ["update", "action_dim", "probe"], "dtype": "float32"},
                "critic_q": {"dims": ["update", "member", "probe"], "dtype": "float32"},
                "probe_state": {"dims": ["probe", "variable"], "dtype": "float32"}}},
            "replay.zarr": {"rows": "transitions", "arrays": {
                **{k: {"dims": d, "dtype": "float32"} for k, (d, _) in replay_arrays.items()},
                "terminated": {"dims": ["transition"], "dtype": "uint8"}}}},
        "checkpoint_every": checkpoint_every, "decision_records": decision_records,
        "status": "complete", "complete_updates": updates,
        "counts": {"updates": updates, "checkpoints": len(rows), "decisions": updates,
                   "transitions": transitions, "episodes": 0,
                   "evaluations": len(evaluations), "evaluation_bytes": len(lines.encode())},
    }
    (run / "run.json").write_text(json.dumps(meta))
    return run


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddpg")
    return write_ddpg_run(root, members=3, updates=7, checkpoint_every=3)


def da(values, dims, **coords):
    return xr.DataArray(np.asarray(values, dtype=np.float32), dims=dims, coords=coords)


# --- the metrics on hand-made arrays --------------------------------------------------------------


def test_action_change_is_the_euclidean_norm_of_consecutive_differences():
    # update x action_dim x probe: probe 0 moves (3, 4) then (0, 0); probe 1 moves (1, 0), (0, 2)
    actions = da([[[0, 1], [0, 1]], [[3, 2], [4, 1]], [[3, 2], [4, 3]]],
                 ("update", "action_dim", "probe"), update=[5, 6, 7])
    change = vb.action_change(actions)
    assert change.dims == ("update", "probe")
    assert change["update"].values.tolist() == [5, 6, 7]
    assert np.isnan(change.values[0]).all()  # the first update has no predecessor
    np.testing.assert_allclose(change.values[1:], [[5.0, 1.0], [0.0, 2.0]])
    # any order of the dimensions, any state dims (a grid's two)
    grid = actions.rename(probe="x").expand_dims(y=2).transpose("x", "action_dim", "y",
                                                                "update")
    np.testing.assert_allclose(vb.action_change(grid).transpose("update", "y", "x").values[1:,
                               0], [[5.0, 1.0], [0.0, 2.0]])


def test_moves_and_moved_fraction_count_changes_strictly_above_the_tolerance():
    changes = da([[np.nan, np.nan, np.nan], [0.5, 0.1, 0.2], [0.05, np.nan, 0.3]],
                 ("update", "probe"), update=[0, 1, 2])
    fraction = vb.moved_fraction(changes, tolerance=0.1)
    assert np.isnan(fraction.values[0])                    # no finite change at update 0
    np.testing.assert_allclose(fraction.values[1:], [2 / 3, 1 / 2])  # 0.1 is not above 0.1
    assert vb.moves(changes, 0.1).values.tolist() == [1, 0, 2]
    assert vb.moves(changes, 0.0).values.tolist() == [2, 1, 2]
    changes.attrs["tolerance"] = 0.25                        # the default the records carry
    assert vb.moves(changes).values.tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="give the tolerance"):
        vb.moved_fraction(changes.assign_attrs(tolerance=None).drop_attrs())
    with pytest.raises(ValueError, match=">= 0"):
        vb.moves(changes, -1.0)


def test_default_tolerance_is_five_percent_of_the_mean_action_range():
    assert vb.default_tolerance([-1] * 4, [1] * 4) == pytest.approx(0.1)  # BipedalWalker
    assert vb.default_tolerance(LOW, HIGH) == pytest.approx(0.05 * 3)
    assert vb.TOLERANCE_FRACTION == 0.05


def test_critic_disagreement_is_the_population_std_and_range_over_critics():
    q = da([[[1, 10], [3, 10], [5, 13]]], ("update", "member", "probe"))
    spread = vb.critic_disagreement(q)
    np.testing.assert_allclose(spread["critic_std"].values, [[np.sqrt(8 / 3), np.sqrt(2)]])
    np.testing.assert_allclose(spread["critic_range"].values, [[4.0, 3.0]])
    assert spread["critic_std"].dims == ("update", "probe")
    single = vb.critic_disagreement(q.isel(member=[0]))  # N_e = 1: undefined, NaN
    assert np.isnan(single["critic_std"].values).all()
    assert np.isnan(single["critic_range"].values).all()
    assert single["critic_std"].dims == ("update", "probe")


# --- the ddpg decision model against torch.nn -----------------------------------------------------


def weights_at(run, update):
    params = run.parameters([update], broadcast=False)
    return {n: p[0].numpy() for n, p in zip(run.decision_model.parameters, params)}


def test_the_model_reproduces_the_torch_nn_records_at_every_checkpoint(toy):
    run = vol.open_run(toy)
    assert run.decision_model.kind == "actor-critics" and run.decision_space.kind == "box"
    assert run.weight_updates.tolist() == [0, 3, 6]
    evaluated = vb.probe_policy(run, source="weights")
    recorded = vb.probe_policy(run, source="records")
    assert recorded.sizes == {"update": 7, "action_dim": 2, "probe": 6, "member": 3}
    at = recorded.sel(update=evaluated["update"].values)
    np.testing.assert_allclose(evaluated["action"].values, at["action"].values, atol=1e-5)
    np.testing.assert_allclose(evaluated["critic_q"].values, at["critic_q"].values, atol=1e-4,
                               rtol=1e-5)
    assert evaluated["action_dim"].values.tolist() == ACTION_NAMES
    np.testing.assert_array_equal(evaluated["step"].values, [50, 80, 110])


@pytest.mark.parametrize("combine", ["mean", "median"])
def test_networks_act_and_value_like_torch_nn_at_any_states(tmp_path, combine):
    run = vol.open_run(write_ddpg_run(tmp_path, members=4, seed=3, combine=combine))
    net = run.network(-1)
    states = np.random.default_rng(0).normal(size=(2, 5, len(STATE))).astype(np.float32)
    action, q = net.evaluate(states)
    assert action.shape == (2, 5, 2) and q.shape == (4, 2, 5)
    w = weights_at(run, run.complete_updates - 1)
    s = torch.from_numpy(states)
    with torch.no_grad():
        a_ref = actor_reference(w)(s)
        q_ref = torch.stack([critic_reference(w, m)(s, a_ref) for m in range(4)])
    np.testing.assert_allclose(action, a_ref.numpy(), atol=1e-5)
    assert (action >= np.array(LOW) - 1e-6).all() and (action <= np.array(HIGH) + 1e-6).all()
    np.testing.assert_allclose(net(states), q_ref.numpy(), atol=1e-4, rtol=1e-5)
    combined = q_ref.mean(0) if combine == "mean" else q_ref.median(0).values
    np.testing.assert_allclose(net.value(states), combined.numpy(), atol=1e-4, rtol=1e-5)
    assert isinstance(net.act(s), torch.Tensor)  # torch in, torch out


def test_the_model_evaluates_in_blocks_of_states_and_updates(toy, monkeypatch):
    run = vol.open_run(toy)
    model = run.decision_model
    params = run.parameters(run.weight_updates, broadcast=False)
    states = torch.from_numpy(np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32))
    whole = model.policy_values(params, states)
    from volatility.data.models import actor_critics

    monkeypatch.setattr(actor_critics, "BLOCK_FLOATS", 64)  # an update, a state or two a block
    blocked = model.policy_values(params, states)
    for a, b in zip(whole, blocked):
        torch.testing.assert_close(a, b)
    assert model.update_values(params, states).shape == (3, 3, 1, 50)


def test_a_bad_ddpg_decision_model_is_one_line(toy, tmp_path):
    meta = json.loads((toy / "run.json").read_text())
    bad = json.loads(json.dumps(meta))
    bad["decision_model"]["critic"]["layers"][1][0] = 5  # the action does not join layer 1
    from volatility.data.models import model_from_meta

    with pytest.raises(RunError, match=r"critic\.layers is .*: declare inputs \[3, 7, 4\]") as e:
        model_from_meta(bad, "run")
    assert "\n" not in str(e.value)
    bad = json.loads(json.dumps(meta))
    bad["decision_model"]["combine"] = "max"
    with pytest.raises(RunError, match="combine is 'max'"):
        model_from_meta(bad, "run")
    bad = json.loads(json.dumps(meta))
    bad["action_space"] = {"kind": "discrete", "values": [-1, 1]}
    with pytest.raises(RunError, match="needs a box action_space"):
        model_from_meta(bad, "run")


# --- the decision records, integrity --------------------------------------------------------------


def test_records_are_named_xarray_sliced_to_the_counts(tmp_path):
    run_dir = write_ddpg_run(tmp_path, members=2, updates=7, checkpoint_every=3)
    meta = json.loads((run_dir / "run.json").read_text())
    meta["counts"].update(updates=5, decisions=5, checkpoints=2)  # rows past them: unflushed
    meta.update(complete_updates=5, status="running")
    (run_dir / "run.json").write_text(json.dumps(meta))
    run = vol.open_run(run_dir)
    records = run.decision_records
    assert records["action"].dims == ("update", "action_dim", "probe")
    assert records["critic_q"].dims == ("update", "member", "probe")
    assert records.sizes["update"] == 5 and records["action"].dtype == np.float32
    assert run.steps.tolist() == [50, 60, 70, 80, 90]  # from the records (weights every 3)
    assert run.weight_updates.tolist() == [0, 3]
    assert vb.probe_policy(run)["update"].values.tolist() == [0, 1, 2, 3, 4]
    assert run.actions == ()


def test_integrity_requires_the_continuous_records_not_greedy(tmp_path):
    run_dir = write_ddpg_run(tmp_path, members=2)
    meta = json.loads((run_dir / "run.json").read_text())
    assert check_run(run_dir, meta) == []
    import shutil

    shutil.rmtree(run_dir / "decisions.zarr" / "critic_q")
    damage = check_run(run_dir, meta, decode=False)
    assert [d.path.name for d in damage] == ["critic_q"] and "is missing" in damage[0].problem
    with pytest.raises(RunError, match="critic_q"):
        vol.open_run(run_dir)


# --- maps and the per-update curves ---------------------------------------------------------------


def test_policy_maps_count_checkpoint_moves_per_cell_like_a_hand_computation(tmp_path):
    run = vol.open_run(write_ddpg_run(tmp_path, members=3, updates=10, checkpoint_every=2,
                                      drift=0.15))
    grid = vol.StateGrid.for_run(run)
    assert grid.fixed == {"v_x": pytest.approx(run.task_spec.reference_state[2])}
    maps = vol.policy_maps(run, grid, chunk=2)  # the pieces paired across chunks
    states = torch.from_numpy(grid.states().reshape(-1, 3).astype(np.float32))
    actions, spreads = [], []
    with torch.no_grad():
        for update in run.weight_updates:
            w = weights_at(run, int(update))
            a = actor_reference(w)(states)
            q = torch.stack([critic_reference(w, m)(states, a) for m in range(3)])
            actions.append(a.numpy())
            spreads.append(q.numpy().std(0))
    actions = np.stack(actions)
    change = np.linalg.norm(np.diff(actions, axis=0), axis=-1)  # [pairs, cells]
    tol = vb.default_tolerance(LOW, HIGH)
    shape = grid.shape
    assert maps.attrs["pairs"] == len(run.weight_updates) - 1 == 5
    np.testing.assert_array_equal(maps["moves"].values, (change > tol).sum(0).reshape(shape))
    assert 0 < maps["moves"].values.sum() < change.size  # the test data moves some cells
    np.testing.assert_allclose(maps["mean_action_change"].values, change.mean(0).reshape(shape),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(maps["move_fraction"].values, maps["moves"].values / 5)
    np.testing.assert_allclose(maps["mean_critic_std"].values,
                               np.mean(spreads, 0).reshape(shape), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(maps["final_action"].transpose("action_dim", *grid.dims).values,
                               actions[-1].T.reshape(2, *shape), atol=1e-5)
    assert maps["moves"].dims == grid.dims == ("hull_angular_velocity", "hull_angle")


def test_run_curves_stream_the_records_in_chunks_like_the_whole(toy):
    run = vol.open_run(toy)
    whole = vb.run_curves(run, tolerance=0.3)
    pieces = vb.run_curves(run, tolerance=0.3, chunk=2)
    xr.testing.assert_allclose(whole, pieces)
    records = vb.probe_policy(run)
    change = np.linalg.norm(np.diff(records["action"].values, axis=0), axis=1)  # [U-1, P]
    np.testing.assert_allclose(whole["action_change"].values[1:], change.mean(1), rtol=1e-6)
    np.testing.assert_allclose(whole["moved_fraction"].values[1:], (change > 0.3).mean(1))
    assert np.isnan(whole["action_change"].values[0])
    np.testing.assert_allclose(whole["critic_std"].values,
                               records["critic_q"].values.astype(np.float64).std(1).mean(1),
                               rtol=1e-6)


def test_vol_analyze_takes_every_space_and_refuses_a_mix_in_one_line(tmp_path):
    # vol.analyze is the one entry: a box run goes the box way (it used to reach iter_q_values
    # with no actions); the runs' spaces must agree; a tolerance is the box's alone
    from conftest import train_tiny_runs

    box = vol.open_run(write_ddpg_run(tmp_path / "box", members=3, updates=6))
    ds = vol.analyze(box, progress=False)
    assert ds.attrs["kind"] == "continuous" and ds.attrs["window"] == "all"
    assert ds.attrs["tolerance"] == pytest.approx(vb.default_tolerance(LOW, HIGH))
    assert vol.analyze(box, progress=False, tolerance=0.2).attrs["tolerance"] == 0.2
    discrete = vol.open_runs(train_tiny_runs(tmp_path / "discrete", sizes=(1,), seeds=(0,)))
    with pytest.raises(ValueError, match=r"mix box actions .* and discrete actions"):
        vol.analyze([box, *discrete], progress=False)
    with pytest.raises(ValueError, match="tolerance applies to box"):
        vol.analyze(discrete, window="all", progress=False, tolerance=0.2)


@pytest.mark.parametrize("chunk", [2, 3])
def test_a_non_finite_checkpoint_is_out_of_the_moves_and_of_their_pairs(tmp_path, chunk):
    # one rule for both kinds: the pairs touching a NaN checkpoint are neither moves nor pairs
    # (they used to count as pairs that did not move); chunk 2 puts the NaN checkpoint first
    # in its chunk, chunk 3 last: the pair across the chunk boundary touches it either way
    path = write_ddpg_run(tmp_path, members=3, updates=10, checkpoint_every=2, drift=0.15)
    clean = vol.policy_maps(vol.open_run(path), chunk=chunk)
    w = zarr.open_array(path / "checkpoints.zarr" / "actor_w2", mode="r+")
    values = w[:]
    values[2] = np.nan  # checkpoint row 2: update 4 of the checkpoints 0, 2, 4, 6, 8, 9
    w[:] = values
    run = vol.open_run(path)
    maps = vol.policy_maps(run, chunk=chunk)
    assert clean.attrs["pairs"] == 5 and maps.attrs["pairs"] == 3
    assert maps.attrs["non_finite_updates"].tolist() == [4]
    grid = vol.StateGrid.for_run(run)
    states = torch.from_numpy(grid.states().reshape(-1, 3).astype(np.float32))
    with torch.no_grad():
        actions = np.stack([actor_reference(weights_at(run, int(u)))(states).numpy()
                            for u in run.weight_updates])
    change = np.linalg.norm(np.diff(actions, axis=0), axis=-1)
    kept = [0, 3, 4]  # the pairs (0, 2), (6, 8), (8, 9)
    moves = (change[kept] > vb.default_tolerance(LOW, HIGH)).sum(0).reshape(grid.shape)
    np.testing.assert_array_equal(maps["moves"].values, moves)
    np.testing.assert_allclose(maps["move_fraction"].values, moves / 3)
    np.testing.assert_allclose(maps["mean_action_change"].values,
                               change[kept].mean(0).reshape(grid.shape), rtol=1e-4, atol=1e-5)
    ds = vol.analyze(run, progress=False, chunk=chunk)
    notes = json.loads(ds.attrs["notes"])
    assert any("at 1 of the window's 6 updates (update 4;" in n and "over the 3 pairs left of 5"
               in n for n in notes), notes
    assert ds["run_map_pairs"].values.tolist() == [3]


def test_analyze_continuous_averages_reruns_and_leaves_one_critic_undefined(tmp_path):
    runs = [write_ddpg_run(tmp_path, members=m, seed=s, updates=6 + s, checkpoint_every=2)
            for m in (1, 3) for s in (0, 1)]
    opened = vol.open_runs(tmp_path)
    ds = vol.analyze(opened, progress=False, tolerance=0.2)
    assert ds["ensemble_size"].values.tolist() == [1, 3]
    assert ds["update"].values.tolist() == list(range(7))  # the union; seed 0 lacks update 6
    sizes = ds["run_ensemble_size"].values
    for name in vb.CURVES:
        per_run = ds[f"run_mean_{name}"].values
        for k, size in enumerate((1, 3)):
            np.testing.assert_allclose(ds[f"mean_{name}"].values[k], per_run[sizes == size].mean(),
                                       rtol=1e-6)
    assert np.isnan(ds["mean_critic_std"].sel(ensemble_size=1)).all()
    assert np.isnan(ds["map_mean_critic_std"].sel(ensemble_size=1)).all()
    assert (ds["mean_critic_std"].sel(ensemble_size=3) > 0).all()
    assert np.isnan(ds["run_action_change"].values[sizes == 1][0, 6])  # past seed 0's updates
    np.testing.assert_allclose(ds["map_moves"].sel(ensemble_size=3).values,
                               ds["run_map_moves"].values[sizes == 3].mean(0))
    assert ds.attrs["tolerance"] == 0.2 and len(runs) == 4
    path = tmp_path.parent / f"{tmp_path.name}.nc"
    ds.to_netcdf(path)
    with xr.open_dataset(path) as back:
        assert back["action_dim"].values.tolist() == ACTION_NAMES
        np.testing.assert_allclose(back["final_action"].values, ds["final_action"].values)
