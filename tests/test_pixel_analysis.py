"""Analysis of pixel runs: the ``cnn`` decision model, decisions from records on the probe grid,
rollouts on frames and ``volatility analyze`` end to end.

The runs are written here through the run store with the learner's own network
(:class:`agents.core.convnets.ConvCrowd`) and a small stand-in pixel task (a blob at the pole's
tip on a 12 x 16 screen), so these tests do not depend on the renderer; the last test trains a
real ``swingup-pixels`` run where the task is there.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import agents.tasks
import volatility as vol
from agents.algorithms.crowdq import vote
from agents.core.convnets import PIXEL_SCALE, ConvCrowd
from agents.core.format import MetaError, check_meta
from agents.core.layout import ArraySpec, StoreSpec, replay_spec
from agents.core.store import RunGroupWriter, lock_runs
from agents.tasks.swingup import SwingUpTask
from volatility.data.grid import StateGrid
from volatility.data.models.cnn import ConvNetworks, conv_features
from volatility.stats.analysis import analyze_run

HEIGHT, WIDTH = 12, 16
STANDIN = "standin-pixels"


class StandInPixels(SwingUpTask):
    """The swing-up seen as two 12 x 16 grey frames of a blob at the pole's tip (the contract's
    pixel-task interface: observe, previous_states, evaluate(policy on frames))."""

    id = STANDIN
    grid = {"theta": (-math.pi, math.pi, 8), "theta_dot": (-10.0, 10.0, 6)}

    @classmethod
    def from_settings(cls, settings=None, **options):
        settings = {k: v for k, v in (settings or {}).items() if k != "screen"}
        return super().from_settings(settings or None, **options)

    def settings(self):
        return {**super().settings(), "screen": {"width": WIDTH, "height": HEIGHT}}

    @property
    def observation_shape(self):
        return (2, HEIGHT, WIDTH)

    def previous_states(self, states):
        dt = self.control_dt
        out = states.clone()
        out[:, 0] = states[:, 0] - dt * states[:, 1]
        theta = states[:, 2] - dt * states[:, 3]
        out[:, 2] = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
        return out

    def _frame(self, states):
        s = states.to(torch.float64)
        tip_x = s[:, 0] + 0.6 * torch.sin(s[:, 2])
        tip_y = 0.6 * torch.cos(s[:, 2])
        cols = torch.linspace(-2.4, 2.4, WIDTH, dtype=torch.float64)
        rows = torch.linspace(0.8, -0.8, HEIGHT, dtype=torch.float64)
        d2 = (cols[None, None, :] - tip_x[:, None, None]) ** 2 + \
            (rows[None, :, None] - tip_y[:, None, None]) ** 2
        return torch.round(255 * torch.exp(-d2 / 0.2)).to(torch.uint8)

    def observe(self, previous, current):
        return torch.stack([self._frame(previous), self._frame(current)], dim=1)

    def render_observation(self, states, previous=None):
        s = torch.as_tensor(np.asarray(states), dtype=torch.float64).reshape(-1, 4)
        p = self.previous_states(s) if previous is None else torch.as_tensor(previous)
        return self.observe(p, s).numpy()

    def evaluate(self, policy, n, steps=None, *, record_states=False, dtype=torch.float64):
        last = [None]

        def on_states(states):
            previous = states if last[0] is None else last[0]
            last[0] = states.clone()
            return policy(self.observe(previous, states))

        return super().evaluate(on_states, n, steps, record_states=record_states, dtype=dtype)


@pytest.fixture(autouse=True)
def standin_task(monkeypatch):
    real = agents.tasks.get

    def get(task_id, settings=None):
        return StandInPixels.from_settings(settings) if task_id == STANDIN else real(task_id,
                                                                                    settings)

    monkeypatch.setattr(agents.tasks, "get", get)
    return StandInPixels()


def probe_grid(task):
    (first, (lo1, hi1, n1)), (second, (lo2, hi2, n2)) = task.grid.items()
    grid = StateGrid({first: (lo1, hi1, n1), second: (lo2, hi2, n2)}, dict(task.fixed))
    meta = {"axes": {first: [lo1, hi1, n1], second: [lo2, hi2, n2]},
            "fixed": dict(task.fixed)}
    return grid.states().reshape(-1, 4).astype(np.float32), meta


def write_cnn_run(root, *, members=3, updates=12, every=1, seed=0, records=True,
                  overwrite_decision=None, evaluations=()):
    """A cnn run of ``updates`` + 1 updates: random-walk weights of a ConvCrowd, the weights
    every ``every`` updates, the learner's records (greedy, decision) on the probe grid."""
    task = StandInPixels()
    torch.manual_seed(seed)
    net = ConvCrowd(members, 3, task.observation_shape,
                    generator=torch.Generator().manual_seed(seed))
    probe, grid_meta = probe_grid(task)
    probe64 = torch.from_numpy(probe).to(torch.float64)
    frames = task.observe(task.previous_states(probe64), probe64)
    dims = net.array_dims()
    arrays = {n: ArraySpec((("update",) if n in net.shared else ("update", "member")) + dims[n],
                           tuple(p.shape)) for n, p in zip(net.names, net.params)}
    stores = {"checkpoints.zarr": StoreSpec("checkpoints", arrays, 4),
              "replay.zarr": replay_spec(4)}
    meta = {"format": "crowd-volatility-run", "algorithm": "crowddqn", "task": task.to_meta(),
            "seed": seed, "ensemble_size": members, "config": {"lr": 1e-3, "batch_size": 8},
            "action_space": dict(task.action_space),
            "decision_model": net.describe({"frames": 2, "scale": PIXEL_SCALE,
                                            "previous": "linear",
                                            "screen": {"width": WIDTH, "height": HEIGHT}})}
    if records:
        p = len(probe)
        stores["decisions.zarr"] = StoreSpec("decisions", {
            "greedy": ArraySpec(("update", "member", "probe"), (members, p), "int8"),
            "decision": ArraySpec(("update", "probe"), (p,), "int8")}, 5,
            fixed={"probe_state": probe})
        meta["decision_records"] = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": ["greedy", "decision"],
                                    "grid": grid_meta}
    path = root / f"{STANDIN}-crowddqn-ne{members}-s{seed}"
    with lock_runs([path]):
        writer = RunGroupWriter.create(root, [path.name], [meta], stores, checkpoint_every=every)
        rng = np.random.default_rng(seed)
        for u in range(updates + 1):
            if u:
                with torch.no_grad():
                    for p in net.params:
                        p.add_(0.3 * p.abs().mean() * torch.randn_like(p))
            decisions = None
            if records:
                with torch.no_grad():
                    q = net.q_all(frames)  # [M, P, A]
                decision = vote(q.transpose(0, 1))
                if overwrite_decision is not None:
                    decision = overwrite_decision(u, decision)
                decisions = {"greedy": q.argmax(-1).to(torch.int8)[None],
                             "decision": decision.to(torch.int8)[None]}
            weights = {n: p.detach().clone()[None] for n, p in zip(net.names, net.params)}
            writer.add_update(weights, step=10 * u, episode=u // 4, replay=u % 4 + (u > 0),
                              decisions=decisions)
            if u % 4 == 0:
                state = rng.normal(size=(1, 4, 4)).astype(np.float32)
                writer.add_transitions({"state": state, "action": np.zeros((1, 4)),
                                        "reward": np.zeros((1, 4)), "next_state": state})
            for at, ret in evaluations:
                if at == u:
                    writer.add_evaluation([{"episode": u // 4, "step": 10 * u, "update": u,
                                            "return": ret, "first_up_step": -1,
                                            "solved": ret >= 1800}])
            if u % 5 == 4 or u == updates:
                writer.flush(None)
        writer.finish("complete")
    return path


def test_cnn_model_is_the_learners_network_with_the_trunk_once_per_update(tmp_path,
                                                                            monkeypatch):
    path = write_cnn_run(tmp_path, members=4, updates=3)
    run = vol.open_run(path)
    model = run.decision_model
    assert model.kind == "cnn" and model.shared == ("conv0_w", "conv0_b", "conv1_w", "conv1_b")
    task = StandInPixels()
    states = torch.tensor([[0.1, -0.3, 2.0, 1.5], [0.0, 0.0, math.pi, 0.0],
                           [-0.5, 1.0, -0.2, -4.0]], dtype=torch.float32)
    frames = task.observe(task.previous_states(states.double()), states.double())
    params = run.parameters([1, 3], broadcast=False)
    assert params[0].shape == (2, 20, 2, 6, 6) and params[4].shape[:2] == (2, 4)
    calls = []
    conv2d = torch.nn.functional.conv2d
    monkeypatch.setattr(torch.nn.functional, "conv2d",
                        lambda *a, **k: calls.append(1) or conv2d(*a, **k))
    q = model.update_values(params, states)  # [U, M, A, P]
    assert len(calls) == 2  # two layers, once for both updates and all four members
    for k, update in enumerate((1, 3)):
        net = ConvCrowd(4, 3, (2, HEIGHT, WIDTH))
        net.load({n: p[k] for n, p in zip(net.names, params)})
        expected = net.q_all(frames).detach()  # [M, P, A]
        torch.testing.assert_close(q[k].permute(0, 2, 1), expected, rtol=1e-5, atol=1e-6)
        # The checkpoint's networks take frames (a pixel task's policy) or states alike.
        networks = run.network(update)
        assert isinstance(networks, ConvNetworks) and networks.members == 4
        torch.testing.assert_close(networks(frames), expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(networks(frames.float()), expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(torch.as_tensor(networks(states.numpy())), expected,
                                   rtol=1e-5, atol=1e-6)
    # The general path (every array per network, as slices and movies pass them) agrees.
    flat = [p.reshape(8, *p.shape[2:]) for p in run.parameters([1, 3])]
    torch.testing.assert_close(model.values(flat, states).view(2, 4, 3, 3), q)
    # q_values over a grid goes the same way.
    grid = StateGrid.for_run(run)
    qv = vol.q_values(run, grid, updates=[3])
    at = torch.tensor(grid.states().reshape(-1, 4), dtype=torch.float32)
    torch.testing.assert_close(torch.from_numpy(qv.values[0]).reshape(4, 3, -1),
                               model.update_values(run.parameters([3], broadcast=False), at)[0])


def test_conv_features_are_the_trunks_activations(tmp_path):
    run = vol.open_run(write_cnn_run(tmp_path, members=2, updates=1))
    params = [p[0] for p in run.parameters([1], broadcast=False)]
    task = StandInPixels()
    s = torch.tensor([[0.0, 0.0, 0.5, 2.0], [0.3, 0.0, -2.5, 0.0]], dtype=torch.float64)
    frames = task.observe(task.previous_states(s), s)
    layers = conv_features(run.decision_model, params, frames.numpy())
    assert [tuple(t.shape) for t in layers] == [(2, 20, 4, 6), (2, 40, 1, 2)]
    assert all((t >= 0).all() for t in layers)  # after the ReLU
    net = ConvCrowd(2, 3, (2, HEIGHT, WIDTH))
    net.load(dict(zip(net.names, params)))
    torch.testing.assert_close(layers[-1].flatten(1), net.trunk(frames).detach())
    by_name = dict(zip(run.decision_model.parameters, params))
    torch.testing.assert_close(conv_features(run.decision_model, by_name, frames)[0], layers[0])
    torch.testing.assert_close(run.network(1).features(frames)[1], layers[1])


def _maps(measured):
    return {name: getattr(measured, name).transpose("theta_dot", "theta").values
            for name in ("decision_changes", "change_fraction", "majority_size")}


def test_records_on_the_grid_give_the_maps_the_weights_give(tmp_path):
    run = vol.open_run(write_cnn_run(tmp_path, members=3, updates=12))
    by_records = analyze_run(run, window="all")  # default grid = the records' grid
    by_weights = analyze_run(run, window="all", source="weights")
    assert by_records.source == "records" and by_weights.source == "weights"
    a, b = _maps(by_records), _maps(by_weights)
    assert a["decision_changes"].sum() > 0  # the decisions do move
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    np.testing.assert_array_equal(by_records.churn, by_weights.churn)
    # Q from one update alone or among a chunk of updates: equal to float32 rounding
    np.testing.assert_allclose(by_records.q_final.values, by_weights.q_final.values,
                               rtol=1e-5, atol=1e-6)
    assert by_records.pairs == by_weights.pairs == 12
    assert any("decision records on its probe grid" in n for n in by_records.notes)
    assert not by_weights.notes


def test_records_path_counts_every_update_and_the_recorded_vote(tmp_path):
    # The recorded decision is the learner's: overwrite it at odd updates (a tie-break the
    # votes alone would not give) and keep weights only every 4 updates.
    def overwrite(u, decision):
        return torch.zeros_like(decision) if u % 2 else decision

    run = vol.open_run(write_cnn_run(tmp_path, members=3, updates=12, every=4,
                                     overwrite_decision=overwrite))
    records = run.decision_records
    decision = records["decision"].values.astype(int)
    greedy = records["greedy"].values.astype(int)
    measured = analyze_run(run, window="all")
    assert measured.source == "records" and len(measured.updates) == 13
    changes = (decision[1:] != decision[:-1]).sum(0).reshape(6, 8)
    np.testing.assert_array_equal(measured.decision_changes.values, changes)
    np.testing.assert_array_equal(measured.churn, (decision[1:] != decision[:-1]).mean(1))
    agree = (greedy == decision[:, None, :]).sum(1).mean(0).reshape(6, 8)
    np.testing.assert_allclose(measured.majority_size.values, agree)
    # The final Q surface is the last update's (kept: the last before a flush).
    last = vol.q_values(run, updates=[12]).isel(update=0).mean("member")
    np.testing.assert_array_equal(measured.q_final.values, last.values)
    # Another grid: the weights path on the kept updates (every 4th, the last of each flush).
    other = StateGrid.for_run(run, {"theta": (-3.0, 3.0, 5), "theta_dot": (-8.0, 8.0, 4)})
    sparse = analyze_run(run, other, window="all")
    assert sparse.source == "weights" and list(sparse.updates) == [0, 4, 8, 9, 12]
    assert any("keeps weights every 4 updates" in n for n in sparse.notes)
    with pytest.raises(ValueError, match="not .*records' grid"):
        analyze_run(run, other, window="all", source="records")


def test_analyze_pixel_runs_end_to_end(tmp_path, capsys):
    from volatility.cli.main import main

    root = tmp_path / "runs" / "pixels"
    for members in (1, 3):
        write_cnn_run(root, members=members, updates=8, every=3,
                      evaluations=[(4, 100.0), (8, 1900.0)])
    assert main(["analyze", str(root), "--window", "all", "--no-progress"]) == 0
    out = root / "analysis"
    for name in ("volatility.nc", "fig6d.png", "fig7a.png", "churn.png", "index.html",
                 "fig1a.png"):
        assert (out / name).is_file(), name
    import xarray as xr

    ds = xr.open_dataset(out / "volatility.nc")
    assert list(ds["ensemble_size"].values) == [1, 3]
    assert ds.sizes["theta"] == 8 and ds.sizes["theta_dot"] == 6
    assert (ds["run_window_updates"].values == 9).all()  # every update, from the records
    assert np.isfinite(ds["q_surface"].values).all()
    notes = json.loads(ds.attrs["notes"])
    assert sum("decision records on its probe grid" in n for n in notes) == 2
    page = (out / "index.html").read_text()
    assert f"task {STANDIN}), not by volatility train" in page  # no train command for it
    assert "Traceback" not in capsys.readouterr().err


def test_trajectory_of_a_cnn_run_votes_on_the_frames(tmp_path):
    run = vol.open_run(write_cnn_run(tmp_path, members=3, updates=2))
    path = vol.trajectory(run, update="last", steps=15)
    task = StandInPixels()
    net = ConvCrowd(3, 3, (2, HEIGHT, WIDTH))
    net.load({n: p[0] for n, p in zip(net.names, run.parameters([2], broadcast=False))})
    values = torch.tensor(run.actions, dtype=torch.float64)
    taken = []

    def policy(frames):
        chosen = values[vote(net.q_all(frames).detach().transpose(0, 1))]
        taken.append(float(chosen[0]))
        return chosen

    result = task.evaluate(policy, 1, 15, record_states=True)
    np.testing.assert_array_equal(path["action"].values[:-1], taken)
    assert path.attrs["return"] == pytest.approx(float(result.returns[0]))


def test_check_meta_takes_the_decision_record_and_its_grid(tmp_path):
    path = write_cnn_run(tmp_path, members=1, updates=1)
    meta = json.loads((path / "run.json").read_text())
    check_meta(meta, "run.json")
    assert meta["decision_records"]["records"] == ["greedy", "decision"]
    meta["decision_records"]["grid"] = {"axes": {"theta": [0, 1]}}
    with pytest.raises(MetaError, match="decision_records.grid"):
        check_meta(meta, "run.json")


def test_a_real_pixel_run_records_what_its_weights_decide(tmp_path):
    try:
        agents.tasks.get("swingup-pixels")
        from agents.algorithms.crowddqn import CrowdDQNConfig
        from agents.core.driver import train_pixels
    except (ValueError, ImportError) as error:
        pytest.skip(f"the swingup-pixels task or learner is not there yet ({error})")
    config = CrowdDQNConfig(ensemble_size=3, total_steps=80, steps_per_episode=40,
                            replays_per_episode=2, adam_steps=2, batch_size=8,
                            evaluation_every=1, evaluation_steps=20, checkpoint_every=1)
    path = train_pixels(config, [0], tmp_path, threads=1)[0]
    run = vol.open_run(path)
    assert run.decision_model.kind == "cnn" and run.task == "swingup-pixels"
    weights = vol.probe_decisions(run, source="weights")
    records = vol.probe_decisions(run, source="records")
    same = (weights["greedy_action"].values == records["greedy_action"].values).mean()
    assert same >= 0.999, same  # float rounding may only flip near-ties
    by_records = analyze_run(run, window="all")
    by_weights = analyze_run(run, window="all", source="weights")
    assert by_records.source == "records"
    assert (by_records.decision_changes.values == by_weights.decision_changes.values).mean() \
        >= 0.99
    # The report rebuilds the pixel learner's command, its own settings as flags.
    from volatility.report.provenance import train_commands

    command, comment = train_commands(vol.open_runs(tmp_path))
    assert command.startswith("volatility train swingup-pixels --ensemble-size 3 --seeds 0 "
                              "--steps 80 --steps-per-episode 40 ")
    for flag in ("--batch-size 8", "--adam-steps 2", "--replays-per-episode 2",
                 "--evaluation-every 1", "--checkpoint-every 1"):
        assert flag in command
    assert "evaluation_steps=20" in comment and "train_pixels" in comment


def test_a_screen_the_task_cannot_read_is_unreadable_for_check_and_every_reader(
        tmp_path, capsys):
    """(issue 22, found by the fuzz harness) A pixel run.json whose task.settings.screen width
    is a string: check calls the run unreadable (it used to say complete), and analyze refuses
    it in one line (it refused what check passed); a screen without its width (the task's
    default then) is analysed, its command rebuilt (it used to raise KeyError)."""
    import shutil

    from agents.algorithms.crowddqn import CrowdDQNConfig
    from agents.core.driver import train_pixels
    from volatility.cli.main import main

    config = CrowdDQNConfig(ensemble_size=2, total_steps=40, steps_per_episode=40,
                            replays_per_episode=1, adam_steps=1, batch_size=4,
                            evaluation_every=1, evaluation_steps=10, checkpoint_every=1)
    path = train_pixels(config, [0], tmp_path / "runs", threads=1)[0]
    meta = json.loads((path / "run.json").read_text())
    del meta["task"]["settings"]["screen"]["width"]
    (path / "run.json").write_text(json.dumps(meta))
    assert main(["analyze", str(tmp_path / "runs"), "--out", str(tmp_path / "an"),
                 "--window", "all", "--no-progress"]) == 0
    meta["task"]["settings"]["screen"]["width"] = "4\u00b5LA"
    (path / "run.json").write_text(json.dumps(meta))
    before = sorted((p, p.read_bytes()) for p in path.rglob("*") if p.is_file())
    capsys.readouterr()
    assert main(["check", str(tmp_path / "runs"), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "unreadable" in out and "task.settings cannot be read by the task" in out, out
    code = main(["analyze", str(tmp_path / "runs"), "--out", str(tmp_path / "an2"),
                 "--window", "all", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "task.settings" in err, err
    assert sorted((p, p.read_bytes()) for p in path.rglob("*") if p.is_file()) == before
    shutil.rmtree(tmp_path / "runs")
