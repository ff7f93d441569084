"""Saturation of a box actor (issue 25, item 2): the fraction of probe actions within 1% of a
bound, per update and component, against hand counts on runs written by hand; the rule by
which ``volatility analyze`` says an actor saturated and stayed; the summary column; and a tiny
DDPG run that saturates, its progress line and its ``volatility.nc`` agreeing."""

from __future__ import annotations

import html
import json

import numpy as np
import pytest
import torch
import xarray as xr
import zarr
from test_box import HIGH, LOW, write_ddpg_run

import volatility as vol
from agents.core.saturation import episode_saturation, near_bound, saturated_fraction
from volatility.cli.main import main
from volatility.stats import box as vb
from volatility.stats.saturation import saturated_and_stayed, saturation_note

torch.set_num_threads(1)
NAN = np.nan


def set_actions(path, actions):
    """Overwrite a handmade run's recorded actions ``[update, action_dim, probe]``."""
    stored = zarr.open_array(path / "decisions.zarr" / "action", mode="r+")
    assert stored.shape == actions.shape
    stored[:] = np.asarray(actions, dtype=np.float32)


# The box of test_box: hip [-1, 1] (1% = 0.02), knee [-2, 2] (1% = 0.04). Four probe states.
KNOWN = np.array([
    # update 0: hip 0.985 (0.015 from 1: yes), -0.99 (yes), 0.97 (0.03: no), 0 (no) -> 2/4
    #           knee 1.97 (0.03: yes), -1.95 (0.05: no), 2.5 (beyond the bound: yes), 0 -> 2/4
    [[0.985, -0.99, 0.97, 0.0], [1.97, -1.95, 2.5, 0.0]],
    # update 1: hip NaN (not counted), 1, 1, -1 -> 3/3; knee -2, NaN, NaN, 1.9 -> 1/2
    [[NAN, 1.0, 1.0, -1.0], [-2.0, NAN, NAN, 1.9]],
    # update 2: no finite hip action -> undefined (NaN); knee 0.5, 0.1, -0.1, -1.99 -> 1/4
    [[NAN, NAN, NAN, NAN], [0.5, 0.1, -0.1, -1.99]],
])
HAND = np.array([[2 / 4, 2 / 4], [3 / 3, 1 / 2], [NAN, 1 / 4]])


def test_the_saturated_fraction_is_a_hand_count_over_the_finite_actions(tmp_path):
    np.testing.assert_allclose(saturated_fraction(KNOWN, LOW, HIGH, axis=1), HAND)
    assert near_bound(np.array([[NAN, np.inf, 0.99]]).T, [-1], [1]).tolist() == [
        [False], [False], [True]]
    path = write_ddpg_run(tmp_path, members=2, updates=3, probes=4, checkpoint_every=1)
    set_actions(path, KNOWN)
    run = vol.open_run(path)
    np.testing.assert_allclose(run.decision_space.saturated_fraction(KNOWN, axis=1), HAND)
    for chunk in (None, 1, 2):  # streamed a chunk of updates at a time, the same
        curves = vb.run_curves(run, chunk=chunk)
        assert curves["saturated_fraction"].dims == ("update", "action_dim")
        np.testing.assert_allclose(curves["saturated_fraction"].values, HAND)
    # the non-finite updates are out of the other curves, not out of this one
    assert curves.attrs["non_finite_updates"].tolist() == [1, 2]
    ds = vol.analyze(run, progress=False)
    assert ds["run_saturated_fraction"].dims == ("run", "update", "action_dim")
    np.testing.assert_allclose(ds["run_saturated_fraction"].values[0], HAND)
    np.testing.assert_allclose(ds["saturated_fraction"].sel(ensemble_size=2).values, HAND)
    # the last defined value of each component: hip's at update 1, knee's at update 2
    np.testing.assert_allclose(ds["run_final_saturated_fraction"].values[0], [1.0, 0.25])
    assert ds["run_saturated_from"].values.tolist() == [-1]  # hip 1.0 at one update only
    back = tmp_path / "volatility.nc"
    ds.to_netcdf(back)
    with xr.open_dataset(back) as read:
        np.testing.assert_allclose(read["final_saturated_fraction"].values, [[1.0, 0.25]])


@pytest.mark.parametrize("hip, knee, expected", [
    ([0.1, 0.95, 0.5, 0.92, 1.0, 0.97], [0.0] * 6, (3, 0.92, "hip")),
    ([0.1, 0.95, 0.9, 0.99, 0.95, 0.85], [0.0] * 6, None),  # below 0.9 at the last update
    ([0.2, 0.95, NAN, 0.99, NAN, NAN], [0.0] * 6, (1, 0.95, "hip")),  # undefined: skipped
    ([0.2] * 5 + [0.95], [0.0] * 6, None),  # one update is not "stayed"
    ([0.2, 0.2, 0.9, 0.9, 0.91, 0.9], [0.0, 0.95, 0.95, 1.0, 1.0, 1.0], (1, 0.95, "knee")),
    ([1.0] * 6, [1.0] * 6, (0, 1.0, "hip")),  # ties: the first component
    ([NAN] * 6, [0.0] * 6, None),
])
def test_saturated_and_stayed_is_the_documented_rule(hip, knee, expected):
    updates = np.arange(6) + 10
    found = saturated_and_stayed(np.array([hip, knee]).T, updates, ["hip", "knee"])
    if expected is None:
        assert found is None
    else:
        start, fraction, component = expected
        assert (found.update, found.component) == (updates[start], component)
        assert found.fraction == pytest.approx(fraction)
        assert found.last_update == updates[np.flatnonzero(np.isfinite(
            np.array([hip, knee]).T[:, found.index]))[-1]]


def saturating_actions(updates, probes, stays):
    """Actions that saturate the knee from update 2 on (every probe at the upper bound); where
    not ``stays``, the last update comes back to the middle."""
    actions = np.zeros((updates, 2, probes), np.float32)
    actions[2:, 1] = 2.0
    actions[3, 1, 0] = 1.0  # update 3: 5 of 6 probes (0.833 < 0.9) -> the stretch starts at 4
    if not stays:
        actions[-1, 1] = 0.0
    return actions


def test_analyze_prints_the_line_exactly_when_the_actor_saturated_and_stayed(tmp_path, capsys):
    line = ("toy-v0-ddpg-e2-s0: actor saturated from update 4 on (fraction 1.000 of probe "
            "actions within 1% of a bound, component knee), and stayed (>= 0.9 on every update "
            "to the last, 6)")
    for stays in (True, False):
        root = tmp_path / f"stays-{stays}"
        path = write_ddpg_run(root / "runs", members=2, updates=7, probes=6)
        set_actions(path, saturating_actions(7, 6, stays))
        code = main(["analyze", str(root / "runs"), "--out", str(root / "out"),
                     "--no-progress"])
        out = capsys.readouterr().out
        assert code == 0
        saturated = [t for t in out.splitlines() if "saturated from" in t]
        assert saturated == ([f"  - {line}"] if stays else []), out
        with xr.open_dataset(root / "out" / "volatility.nc") as ds:
            assert ds["run_saturated_from"].values.tolist() == [4 if stays else -1]
            assert ds["run_saturated_component"].values.tolist() == [1 if stays else -1]
            assert (line in json.loads(ds.attrs["notes"])) == stays
            np.testing.assert_allclose(ds["run_final_saturated_fraction"].values[0],
                                       [0.0, 1.0 if stays else 0.0])
        page = (root / "out" / "index.html").read_text(encoding="utf-8")
        assert "saturation.png" in page and (root / "out" / "saturation.png").exists()
        assert "final saturated fraction" in out.splitlines()[2]  # the table's header
        assert (html.escape(line, quote=False) in page) == stays


def test_summary_has_the_final_saturated_fraction_of_box_runs_only(tmp_path, capsys):
    from handmade_runs import evaluation, write_run

    evaluations = [{**evaluation(60, 1, -500.0, 300.0), "length": 20},
                   {**evaluation(110, 6, -200.0, 300.0), "length": 20}]
    for seed, stays in ((0, True), (1, False)):
        path = write_ddpg_run(tmp_path / "box", members=2, seed=seed, updates=7, probes=6,
                              evaluations=evaluations)
        set_actions(path, saturating_actions(7, 6, stays))
    assert main(["summary", str(tmp_path / "box")]) == 0
    header, _, row = capsys.readouterr().out.splitlines()[:3]
    assert header.split(" | ")[-1] == "final saturated |"
    # the highest component at the last update: 1.0 (seed 0), 0.0 (seed 1): mean 0.5
    assert row.split(" | ")[-1] == "0.50 |"
    # up to step 90 (update 4): both runs' knee at 1.0
    assert main(["summary", str(tmp_path / "box"), "--until", "90"]) == 0
    assert capsys.readouterr().out.splitlines()[2].split(" | ")[-1] == "1.00 |"
    write_run(tmp_path / "discrete", "swingup-e2-s0", steps=[0, 100, 200],
              evaluations=[evaluation(100, 1, 50.0)])
    assert main(["summary", str(tmp_path / "discrete")]) == 0
    assert "saturated" not in capsys.readouterr().out


def test_a_saturating_tiny_ddpg_shows_its_fraction_in_the_progress_and_volatility_nc(tmp_path):
    from agents.algorithms.ddpg import DDPGConfig
    from agents.core.driver import train_ddpg

    # an actor learning rate far too high: the tanh saturates within a few dozen updates
    config = DDPGConfig.preset("paper", ensemble_size=2, total_steps=800, warmup_steps=100,
                               probe_size=16, updates_per_episode=100, batch_size=16,
                               evaluation_every=3, checkpoint_every=20, hidden=(8, 8),
                               actor_learning_rate=0.3)
    shown = []
    train_ddpg(config, [0], tmp_path / "runs", settings={"env_id": "Pendulum-v1",
                                                          "evaluation_steps": 25},
               flush_every=1, threads=1, on_episode=lambda p: shown.append(p.saturated))
    run = vol.open_run(next((tmp_path / "runs").glob("pendulum-v1-*")))
    records = run.decision_records["action"].values  # [U, 1, P]
    assert shown[-1] == [pytest.approx(saturated_fraction(records[-1], [-2.0], [2.0])[0])]
    assert shown[-1][0] >= 0.9
    ds = vol.analyze(run, progress=False)
    fraction = ds["run_saturated_fraction"].values[0, :, 0]
    np.testing.assert_allclose(fraction, saturated_fraction(records, [-2.0], [2.0], axis=1)[:, 0])
    assert fraction[-1] == pytest.approx(shown[-1][0])
    assert ds["run_saturated_from"].values[0] >= 0
    notes = json.loads(ds.attrs["notes"])
    assert [n for n in notes if "actor saturated from update" in n] == [
        saturation_note(run.name, vb.run_curves(run))]


def test_an_episode_reports_the_highest_component_at_its_last_update():
    actions = torch.tensor([[[0.0, 0.995, 1.0], [-2.0, NAN, 0.0]]])  # [1, A, P]
    assert episode_saturation([], [-1, -2], [1, 2]) == {}
    assert episode_saturation([{"action": actions * 0}, {"action": actions}], [-1, -2],
                              [1, 2]) == {"saturated_fraction": [pytest.approx(2 / 3)]}


def check_against_the_records(run, ds, low, high):
    """The run's saturated fraction in ``ds`` is the hand count of its recorded actions."""
    actions = run.decision_records["action"].values  # [U, A, P]
    lo, hi = np.asarray(low, float)[None, :, None], np.asarray(high, float)[None, :, None]
    margin = 0.01 * (hi - lo)
    near = (np.abs(actions - lo) <= margin) | (np.abs(hi - actions) <= margin) | (
        actions < lo) | (actions > hi)
    hand = near.sum(2) / np.isfinite(actions).sum(2)
    np.testing.assert_allclose(ds["run_saturated_fraction"].values[0], hand, rtol=1e-6)
    return hand


def test_sb3_td3_and_an_agents_record_run_get_the_measure(tmp_path, capsys):
    import gymnasium as gym
    from torch import nn

    import agents

    sb3 = pytest.importorskip("stable_baselines3")
    from agents.sb3 import RecordRun

    model = sb3.TD3("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=100,
                    policy_kwargs={"net_arch": [16, 16]})
    record = RecordRun(tmp_path / "sb3", weights="probe", checkpoint_every=40,
                       probe_size=20, evaluation_every=150)
    model.learn(300, callback=record)
    run = vol.open_run(record.path)
    ds = vol.analyze(run, progress=False)
    hand = check_against_the_records(run, ds, [-2.0], [2.0])
    assert ds["run_saturated_fraction"].sizes["update"] == 201
    assert main(["summary", str(tmp_path / "sb3")]) == 0
    row = capsys.readouterr().out.splitlines()[2]
    assert row.split(" | ")[-1] == f"{hand[-1].max():.2f} |"
    # agents.record: an actor whose output is pushed beyond the upper bound from update 3 on
    env = gym.make("Pendulum-v1")
    actor = nn.Sequential(nn.Linear(3, 1))
    critics = [nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1)) for _ in range(2)]
    with torch.no_grad():
        actor[0].weight.zero_()
        actor[0].bias.fill_(0.5)
    rec = agents.record(tmp_path / "own", env, actor=actor, critics=critics, probe_points=8,
                        checkpoint_every=2)
    s, _ = env.reset(seed=0)
    for update in range(1, 7):
        a = np.zeros(1, np.float32)
        s2, r, terminated, _, _ = env.step(a)
        rec.transition(s, a, r, s2, terminated)
        s = s2
        if update == 3:
            with torch.no_grad():
                actor[0].bias.fill_(2.5)  # beyond the bound 2: saturated too
        rec.update(step=update, episode=0)
    rec.close()
    run = vol.open_run(rec.path)
    ds = vol.analyze(run, progress=False)
    hand = check_against_the_records(run, ds, [-2.0], [2.0])
    assert hand[:, 0].tolist() == [0.0] * 3 + [1.0] * 4
    assert ds["run_saturated_from"].values.tolist() == [3]
    assert any(n.endswith("actor saturated from update 3 on (fraction 1.000 of probe actions "
                          "within 1% of a bound, component torque), and stayed (>= 0.9 on every "
                          "update to the last, 6)") for n in json.loads(ds.attrs["notes"]))
