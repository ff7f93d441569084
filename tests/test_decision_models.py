"""Decision models and decision records: one registry, the mlp kind's paths agree, and a run's
probe-set decisions read the same from its weights and from its decision records."""

import json

import numpy as np
import pytest
import torch
import xarray as xr
from test_formats import q_numpy, write_run

import volatility as vol
from agents.core.nets import mlp_forward
from volatility.data.models import known_kinds, model_for, register
from volatility.data.models.mlp import NetworkSpec

GRID = {"theta": (-3.0, 3.0, 7), "theta_dot": (-8.0, 8.0, 5)}


def probe_grid() -> tuple[vol.StateGrid, np.ndarray]:
    grid = vol.StateGrid(GRID)
    return grid, grid.states().reshape(-1, 4).astype(np.float32)


def test_the_registry_gives_a_run_its_model(tmp_path):
    run = vol.open_run(write_run(tmp_path / "run"))
    assert "mlp" in known_kinds() and isinstance(model_for(run), NetworkSpec)
    assert model_for(run) is run.decision_model and run.decision_model.fast_grid

    @register("constant-test")
    class Constant(vol.Run.__mro__[-1]):  # any class with from_meta
        @classmethod
        def from_meta(cls, meta, where):
            return "built"

    meta = dict(run.meta, decision_model={"kind": "constant-test"})
    from volatility.data.models import model_from_meta

    assert model_from_meta(meta, "here") == "built" and "constant-test" in known_kinds()


def test_general_and_fast_grid_paths_agree_with_a_hand_computation(tmp_path):
    run = vol.open_run(write_run(tmp_path / "run"))
    grid, states = probe_grid()
    fast = vol.q_values(run, grid)  # the outer-sum path
    general = vol.q_values_at_states(run, states)  # mlp_forward
    params = [p.numpy() for p in run.parameters(np.arange(run.complete_updates))]
    expected = q_numpy(params, states, run.actions)
    np.testing.assert_allclose(general.values, expected, atol=2e-5)
    np.testing.assert_allclose(fast.values.reshape(expected.shape), expected, atol=2e-5)
    # The general path is agents.core.nets.mlp_forward itself.
    model = run.decision_model
    x = torch.cat([torch.tensor(states) / torch.tensor([2.2, 6.0, np.pi, 14.0]),
                   torch.full((len(states), 1), -1.0)], dim=1)
    flat = [torch.tensor(p[3]) for p in params]
    direct = mlp_forward(flat, x, "tanh")[..., 0]
    np.testing.assert_array_equal(model.values(flat, torch.tensor(states))[:, 0].numpy(),
                                  direct.numpy())


def test_weights_and_records_give_identical_maps(tmp_path):
    """Two actions and three members (no vote can tie): the records are the weights' decisions."""
    grid, probe = probe_grid()
    run = vol.open_run(write_run(tmp_path / "run", updates=30, members=3, actions=(-1.0, 1.0),
                                 probe=probe))
    assert run.has_weights(np.arange(30)) and run.decision_records is not None
    from_weights = vol.probe_decisions(run, source="weights")
    from_records = vol.probe_decisions(run, source="records")
    assert from_weights.attrs["source"] == "weights" and from_records.attrs["source"] == "records"
    assert vol.probe_decisions(run).attrs["source"] == "weights"  # weights kept: auto reads them
    for name in ("greedy_action", "decision", "majority_size"):
        np.testing.assert_array_equal(from_weights[name].values, from_records[name].values)
    changes = vol.decision_changes(from_records["decision"])
    assert int(changes.sum()) > 0  # the weights drift: decisions do change
    np.testing.assert_array_equal(vol.decision_changes(from_weights["decision"]).values,
                                  changes.values)
    np.testing.assert_array_equal(vol.policy_churn(from_weights["decision"]).values,
                                  vol.policy_churn(from_records["decision"]).values)
    # ... and the grid analysis (the fast path) gives the same maps.
    q = vol.q_values(run, grid)
    decision = vol.ensemble_decision(q)
    n2, n1 = grid.shape
    np.testing.assert_array_equal(vol.decision_changes(decision).values,
                                  changes.values.reshape(n2, n1))
    np.testing.assert_array_equal(vol.majority_size(q, decision).values,
                                  from_records["majority_size"].values.reshape(-1, n2, n1))
    greedy = vol.greedy_actions(run, updates=slice(0, 5))
    assert greedy.dims == ("update", "member", "state") and greedy.sizes["update"] == 5


def test_records_break_vote_ties_by_the_recorded_q(tmp_path):
    """Three actions, four members: votes tie; the records break ties by their (float16) mean
    Q, so they differ from the weights only where the tied actions' mean Q lie within float16
    rounding of each other."""
    grid, probe = probe_grid()
    path = write_run(tmp_path / "run", updates=30, members=4, probe=probe,
                     records=("greedy", "q"))
    run = vol.open_run(path)
    from_weights = vol.probe_decisions(run, source="weights")
    from_records = vol.probe_decisions(run, source="records")
    np.testing.assert_array_equal(from_weights["greedy_action"].values,
                                  from_records["greedy_action"].values)
    greedy = from_records["greedy_action"].values  # [U, M, P]
    votes = np.stack([(greedy == a).sum(1) for a in run.actions], axis=-1)  # [U, P, A]
    tied = (votes == votes.max(-1, keepdims=True)).sum(-1) > 1
    assert tied.sum() > 20  # ties happen, and are broken
    q = run.decision_records["q"].values.astype(np.float64).mean(1)  # [U, A, P]
    differ = from_weights["decision"].values != from_records["decision"].values
    for u, p in zip(*np.nonzero(differ)):
        assert tied[u, p]
        top = np.sort(q[u, :, p][votes[u, p] == votes[u, p].max()])[-2:]
        assert top[1] - top[0] < 2e-3 * (1 + abs(top[1]))
    assert differ.sum() <= max(1, tied.sum() // 20)


def test_a_run_keeping_weights_every_k_updates_reads_its_records(tmp_path):
    grid, probe = probe_grid()
    two = (-1.0, 1.0)  # and three members: no tie, so records and weights agree exactly
    full = vol.open_run(write_run(tmp_path / "full", updates=21, probe=probe, actions=two))
    sparse = vol.open_run(write_run(tmp_path / "sparse", updates=21, probe=probe, actions=two,
                                    checkpoint_every=5))
    assert list(sparse.weight_updates) == [0, 5, 10, 15, 20]
    assert sparse.meta["counts"]["checkpoints"] == 5
    decisions = vol.probe_decisions(sparse)
    assert decisions.attrs["source"] == "records" and decisions.sizes["update"] == 21
    xr.testing.assert_equal(decisions["decision"], vol.probe_decisions(full)["decision"])
    np.testing.assert_array_equal(sparse.steps, full.steps)
    # The kept weights read as in the full run; the others are refused in one line.
    np.testing.assert_array_equal(sparse.parameters([5, 20])[0], full.parameters([5, 20])[0])
    with pytest.raises(vol.RunError, match="update 3 has none"):
        sparse.parameters([3])
    xr.testing.assert_equal(vol.q_values(sparse, grid),
                            vol.q_values(full, grid, updates=[0, 5, 10, 15, 20]))


def test_probe_decisions_need_records_or_states(tmp_path):
    run = vol.open_run(write_run(tmp_path / "run"))
    with pytest.raises(ValueError, match="keeps no decision records"):
        vol.probe_decisions(run)
    states = np.zeros((3, 4), dtype=np.float32)
    greedy = vol.greedy_actions(run, states=states, updates=[0, 1])
    assert greedy.shape == (2, 3, 3)


def test_slices_come_from_the_decision_model(tmp_path):
    run = vol.open_run(write_run(tmp_path / "run", updates=20, members=3))
    states = np.array([[0.0, 0.0, 0.0, 0.0], [0.5, -1.0, 0.0, 0.0]])
    kwargs = dict(window="all", threads=1)
    grid = "theta=-3:3:9,theta_dot=-8:8:6"
    fast = vol.slice_change_fraction(run, states, grid, fast=True, **kwargs)
    general = vol.slice_change_fraction(run, states, grid, fast=False, **kwargs)
    assert fast.attrs["window_updates"] == 20 and float(general.max()) > 0
    # the kernel's tanh is an approximation: decisions may differ only at near ties
    assert float(np.abs(fast - general).max()) <= 1 / 19
    assert json.loads(json.dumps(fast.attrs["grid"])) == fast.attrs["grid"]


def test_analyze_measures_a_sparse_run_on_its_kept_weights_and_its_records(tmp_path):
    grid, probe = probe_grid()
    two = (-1.0, 1.0)  # three members, two actions: no vote ties
    full = vol.open_run(write_run(tmp_path / "full", updates=21, probe=probe, actions=two))
    sparse = vol.open_run(write_run(tmp_path / "sparse", updates=21, probe=probe, actions=two,
                                    checkpoint_every=5))
    measured = vol.analyze([sparse], grid, window="all", progress=False)
    kept_only = vol.stats.analysis.RunVolatility(full, np.array([0, 5, 10, 15, 20]), grid)
    np.testing.assert_array_equal(measured["change_fraction"].values[0],
                                  kept_only.change_fraction.values)
    assert int(measured["run_window_updates"].values[0]) == 5
    notes = json.loads(measured.attrs["notes"])
    records = vol.change_fraction(vol.probe_decisions(full)["decision"]).mean()
    assert any("keeps weights every 5 updates" in n and "5 of the window's 21 updates" in n
               and f"{float(records):.4f} over all 21 updates" in n for n in notes), notes
    # A movie's slice maps of the sparse run come from its kept weights too.
    state = np.array([[0.0, 0.0, 0.5, 1.0]])
    through = vol.StateGrid(GRID, fixed={"x": 0.0, "x_dot": 0.0})
    decisions = vol.ensemble_decision(vol.q_values(full, through, updates=[0, 5, 10, 15, 20]))
    np.testing.assert_allclose(
        vol.slice_change_fraction(sparse, state, through, "all", threads=1).values[0],
        vol.change_fraction(decisions).values)


@pytest.mark.parametrize("kind", ["actor-critics", "ddpg"])
def test_actor_critics_opens_under_its_name_and_its_old_name_ddpg(tmp_path, kind):
    from test_box import write_ddpg_run

    from volatility.data.models import ALIASES, canonical_kind
    from volatility.data.models.actor_critics import ActorCriticsModel

    root = write_ddpg_run(tmp_path / "run")
    meta = json.loads((root / "run.json").read_text())
    meta["decision_model"]["kind"] = kind  # "ddpg": what format-2 runs wrote before the rename
    (root / "run.json").write_text(json.dumps(meta))
    run = vol.open_run(root)
    assert isinstance(run.decision_model, ActorCriticsModel)
    assert run.decision_model.kind == "actor-critics" == canonical_kind(kind)
    assert ALIASES == {"ddpg": "actor-critics"} and "actor-critics" in known_kinds()
    assert run.network(-1).act(np.zeros((2, len(run.decision_model.state_variables)))).shape[0] == 2
