"""A member whose Q at a cell is not finite casts no vote there, wherever the crowd votes: the
change maps over moving slices (the compiled kernel and the general torch path) follow the rule
of volatility.stats.metrics (ensemble_decision, decision_changes), by hand on a tiny grid and on
a real run whose members' weights are NaN at some updates."""

import shutil

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import xarray as xr  # noqa: E402
import zarr  # noqa: E402
from conftest import exact_change_fraction  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.data.models import mlp_kernel  # noqa: E402
from volatility.stats import slices  # noqa: E402
from volatility.stats.metrics import decision_changes, ensemble_decision  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"
NAN = np.nan


def tiny_pieces():
    """A hand-made chunk for the kernel: 3 updates, 3 members, 2 actions, one frame, a 1 x 2
    slice, one hidden unit and the identity: Q[u, m, a, i] = action[u, m, a] + column[u, m, i].

    Members' Q (both cells alike but where a column is NaN): m0 (0.5, 0) votes 0, m1 (0, 1)
    and m2 (0, 2) vote 1. Update 0, cell 1: m2 is NaN, so m0 and m1 tie; the mean over those
    two (0.25 against 0.5) gives 1 (counted as a 0 vote, m2 would make it 0). Updates 1 and 2,
    cell 1: every member is NaN, no decision. Cell 0 is 1 throughout.
    """
    u, m, a, h, n1 = 3, 3, 2, 1, 2
    action = np.zeros((u, m, a, h), np.float32)
    action[:, 0, :, 0] = [0.5, 0.0]
    action[:, 1, :, 0] = [0.0, 1.0]
    action[:, 2, :, 0] = [0.0, 2.0]
    column = np.zeros((u, m, h, n1), np.float32)
    column[0, 2, 0, 1] = NAN
    column[1:, :, 0, 1] = NAN
    frame = np.zeros((u, m, 1, h), np.float32)
    row = np.zeros((u, m, 1, h), np.float32)
    w_out = np.ones((u, m, h), np.float32)
    b_out = np.zeros((u, m), np.float32)
    q = action[..., 0][..., None] + column[:, :, 0][:, :, None, :]  # [u, m, a, i]
    return [frame, row, action, column, w_out, b_out], q


def test_one_rule_for_no_decision():
    assert slices.NO_DECISION == mlp_kernel.NO_DECISION
    assert slices.NO_PREVIOUS == mlp_kernel.NO_PREVIOUS
    assert "nnan" not in mlp_kernel.FASTMATH and "ninf" not in mlp_kernel.FASTMATH


def test_the_kernel_and_the_torch_vote_follow_metrics_by_hand():
    pieces, q = tiny_pieces()
    # By hand (the docstring): decisions per update [cell 0, cell 1], no decision as NaN.
    by_hand = np.array([[1, 1], [1, NAN], [1, NAN]])
    metrics = ensemble_decision(xr.DataArray(q, dims=("update", "member", "action", "cell")))
    np.testing.assert_array_equal(metrics.transpose("update", "cell").values, by_hand)
    # Changes: cell 0 never; cell 1 at both pairs (1 -> none, none -> none: NaN differs).
    np.testing.assert_array_equal(decision_changes(metrics).values, [0, 2])

    voted = slices.crowd_decisions(torch.from_numpy(q).permute(0, 3, 1, 2))  # [u, cell]
    np.testing.assert_array_equal(voted, [[1, 1], [1, slices.NO_DECISION],
                                          [1, slices.NO_DECISION]])
    previous = np.full((1, 2), slices.NO_PREVIOUS, np.int8)
    counts = np.zeros((1, 2), np.int32)
    for d in voted:
        slices.count_changes(previous, d.astype(np.int8), counts)
    np.testing.assert_array_equal(counts, [[0, 2]])

    previous = np.full((1, 1, 2), mlp_kernel.NO_PREVIOUS, np.int8)
    counts = np.zeros((1, 1, 2), np.int32)
    mlp_kernel.slice_decision_changes(*pieces, "identity", previous, counts)
    np.testing.assert_array_equal(counts, [[[0, 2]]])
    np.testing.assert_array_equal(previous, [[[1, mlp_kernel.NO_DECISION]]])
    # The same chunk split in two (the previous decision carried across chunks).
    previous = np.full((1, 1, 2), mlp_kernel.NO_PREVIOUS, np.int8)
    counts = np.zeros((1, 1, 2), np.int32)
    for part in (slice(0, 2), slice(2, 3)):
        mlp_kernel.slice_decision_changes(*[p[part] for p in pieces], "identity", previous,
                                          counts)
    np.testing.assert_array_equal(counts, [[[0, 2]]])


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_a_nan_pre_activation_stays_nan_in_the_kernel(activation):
    """A NaN first-layer weight makes Q NaN (torch's tanh and relu keep NaN), so the member does
    not vote: the kernel's clipped tanh and its max must not turn NaN into a number."""
    pieces, _ = tiny_pieces()
    frame, row, action, column, w_out, b_out = (p.copy() for p in pieces)
    column[:] = 0
    frame[0, 2, 0, 0] = NAN  # member 2 at update 0, every cell
    w_out[:] = 1
    previous = np.full((1, 1, 2), -1, np.int8)
    counts = np.zeros((1, 1, 2), np.int32)
    mlp_kernel.slice_decision_changes(frame[:1], row[:1], action[:1], column[:1], w_out[:1],
                                      b_out[:1], activation, previous, counts)
    pre = action[0, :, :, 0]  # [m, a]
    q = torch.tanh(torch.from_numpy(pre)) if activation == "tanh" else torch.relu(
        torch.from_numpy(pre))
    q = q.clone()
    q[2] = float("nan")
    expected = int(ensemble_decision(xr.DataArray(q.numpy(), dims=("member", "action"))))
    np.testing.assert_array_equal(previous, [[[expected, expected]]])


def _poison(run_dir, name, rows, member, where=(...,)):
    """Set ``checkpoints.zarr/name`` NaN for ``member`` at the checkpoint ``rows``."""
    array = zarr.open_array(run_dir / "checkpoints.zarr" / name, mode="r+")
    values = array[:]
    for r in rows:
        values[(r, member, *where)] = NAN
    array[:] = values


@pytest.fixture(scope="module")
def nan_runs(movie_runs, tmp_path_factory):
    """Copies of the movie runs with NaN weights: the crowd's member 2 (w1: Q NaN everywhere)
    at checkpoints 3 and 4, its member 4 (one w0 input row: NaN through the tanh) at 6; the
    single member (b1) at 4, so that no member votes there at all."""
    root = tmp_path_factory.mktemp("nan")
    crowd = shutil.copytree(movie_runs / "swingup-crowdq-e5-s0", root / "crowd")
    single = shutil.copytree(movie_runs / "swingup-crowdq-e1-s0", root / "single")
    _poison(crowd, "w1", [3, 4], 2)
    _poison(crowd, "w0", [6], 4, (0,))
    _poison(single, "b1", [4], 0)
    return vol.open_run(crowd), vol.open_run(single)


def test_slice_maps_kernel_and_general_path_follow_metrics_with_nan_members(nan_runs,
                                                                            movie_runs):
    states = np.array([[0.3, -0.5, 2.0, 1.0], [-1.0, 1.0, 0.0, 0.0], [0.0, 0.0, np.pi, 0.0]])
    for run in nan_runs:
        fast = vol.slice_change_fraction(run, states, GRID, "all", threads=1)
        general = vol.slice_change_fraction(run, states, GRID, "all", threads=1, fast=False)
        np.testing.assert_array_equal(fast.values, general.values)
        for k, state in enumerate(states):
            np.testing.assert_array_equal(fast.values[k], exact_change_fraction(run, state, GRID))
    # The NaN members change the maps (the rule is exercised, not bypassed) ...
    crowd, single = nan_runs
    clean = vol.open_run(movie_runs / "swingup-crowdq-e1-s0")
    before = vol.slice_change_fraction(clean, states, GRID, "all", threads=1).values
    after = vol.slice_change_fraction(single, states, GRID, "all", threads=1).values
    # ... and the single member's NaN update has no decision anywhere: both of its pairs change.
    pairs = single.complete_updates - 1
    assert (np.round(after * pairs) >= 2).all() and not np.array_equal(before, after)


# --- the final Q surface of a run measured from its records: where it comes from -----------


def _recorded_run(out, weights):
    """A small CartPole run of two GELU networks through ``agents.record`` (``weights``:
    "records": the ``recorded`` decision model; "every": plain MLPs as ``mlp`` weights)."""
    import gymnasium as gym
    from torch import nn

    import agents

    env = gym.make("CartPole-v1")
    torch.manual_seed(3)
    activation = nn.GELU if weights == "records" else nn.ReLU
    nets = [nn.Sequential(nn.Linear(4, 8), activation(), nn.Linear(8, 2)) for _ in range(2)]
    opt = torch.optim.SGD([p for n in nets for p in n.parameters()], lr=0.1)
    rng = np.random.default_rng(0)
    with agents.record(out, env, q=nets, weights=weights, probe_points=5,
                       checkpoint_every=2) as rec:
        s, _ = env.reset(seed=0)
        for update in range(1, 5):
            for _ in range(4):
                a = int(rng.integers(2))
                s2, r, terminated, truncated, _ = env.step(a)
                rec.transition(s, a, r, s2, terminated)
                s = env.reset(seed=update)[0] if terminated or truncated else s2
            x = torch.as_tensor(np.asarray(s, np.float32))[None]
            loss = sum(n(x).square().sum() for n in nets)
            opt.zero_grad()
            loss.backward()
            opt.step()
            rec.update(step=4 * update, episode=update)
    return vol.open_run(rec.path)


def test_the_final_q_note_of_a_recorded_model_says_it_comes_from_its_table(tmp_path):
    from volatility.stats.discrete import analyze_run, final_source

    run = _recorded_run(tmp_path / "records", "records")
    assert run.decision_model.kind == "recorded"
    measured = analyze_run(run, window="all", min_step=0, threads=1)
    note = next(n for n in measured.notes if "final Q surface" in n)
    assert "evaluated from its weights" not in note
    assert "own module recorded" in note and "'recorded' decision model's table" in note
    # A run of weights (the mlp kind) still says its final Q is evaluated from them.
    run = _recorded_run(tmp_path / "weights", "every")
    assert run.decision_model.kind == "mlp"
    assert final_source(run) == "evaluated from its weights"


# --- train --resume: a member count run.json does not declare is a declaration mistake -------


def test_resume_words_a_member_count_mismatch_as_a_declaration_mistake(tmp_path, capsys):
    import json

    from volatility.cli.main import main

    train = ["train", "swingup", "--ensemble-size", "2", "--seeds", "0", "--steps", "400",
             "--steps-per-episode", "200", "--scg-iterations", "1", "--out", str(tmp_path),
             "--threads", "1", "--no-progress"]
    assert main(train) == 0, capsys.readouterr()
    run = tmp_path / "swingup-crowdq-e2-s0"
    meta = json.loads((run / "run.json").read_text())
    meta["ensemble_size"] = 3
    (run / "run.json").write_text(json.dumps(meta))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main([*train, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    # The declaration checker's words (agents.core.declaration), as open_run says them ...
    assert "has 2 members but run.json says ensemble_size 3: declare ensemble_size 2" in err
    assert "damage" not in err and "copy" not in err and "restore" not in err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    with pytest.raises(vol.RunError) as opened:
        vol.open_run(run)
    assert "has 2 members but run.json says ensemble_size 3: declare ensemble_size 2" in \
        str(opened.value)
