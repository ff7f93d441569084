"""The run store and `volatility train`: layout, determinism, kill -9 and resume, torn flushes."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from agents.algorithms.crowdq import CrowdQConfig
from agents.core.driver import train_swingup
from agents.core.store import RunGroupWriter, RunStoreError, read_run_json
from volatility.cli.main import main

CONFIG = CrowdQConfig(ensemble_size=2, total_steps=1200, steps_per_episode=200,
                      replays_per_episode=2, batch_size=64, scg_iterations=3, evaluation_steps=60)
SEEDS = [0, 1]
UPDATES = 1 + CONFIG.episodes * CONFIG.replays_per_episode


def open_checkpoints(run: Path) -> xr.Dataset:
    return xr.open_zarr(run / "checkpoints.zarr")


def assert_same_checkpoints(a: Path, b: Path) -> None:
    da, db = open_checkpoints(a).load(), open_checkpoints(b).load()
    assert set(da.data_vars) == set(db.data_vars)
    for name in da.variables:
        np.testing.assert_array_equal(da[name].values, db[name].values, err_msg=name)
    for name in ("state", "action", "reward", "next_state"):
        ra = xr.open_zarr(a / "replay.zarr")[name].values
        rb = xr.open_zarr(b / "replay.zarr")[name].values
        np.testing.assert_array_equal(ra, rb, err_msg=name)
    for file in ("evaluation.jsonl",):
        assert (a / file).read_text() == (b / file).read_text()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[Path]:
    """An uninterrupted run of two seeds."""
    return train_swingup(CONFIG, SEEDS, tmp_path_factory.mktemp("reference"), flush_every=2)


def test_runs_open_with_xarray_with_every_update(reference):
    for seed, run in zip(SEEDS, reference):
        assert run.name == f"swingup-crowdq-e2-s{seed}"
        ds = open_checkpoints(run)
        assert ds.sizes["update"] == UPDATES
        assert ds["w0"].dims == ("update", "member", "input", "hidden0")
        assert ds["w1"].dims == ("update", "member", "hidden0", "output")
        assert ds.sizes["member"] == 2 and ds.sizes["input"] == 5 and ds.sizes["hidden0"] == 20
        assert ds["update"].values.tolist() == list(range(UPDATES))
        assert ds["step"].values[0] == 0 and ds["step"].values[-1] == CONFIG.total_steps
        assert ds["replay"].values[:3].tolist() == [0, 1, 2]
        assert np.isfinite(ds["w0"].values).all()
        meta = read_run_json(run)
        assert meta["status"] == "complete" and meta["complete_updates"] == UPDATES
        assert meta["seed"] == seed and meta["config"]["ensemble_size"] == 2
        assert meta["format_version"] == 2 and meta["checkpoint_every"] == 1
        assert meta["decision_model"]["layers"] == [[5, 20], [20, 1]]
        assert meta["counts"]["checkpoints"] == meta["counts"]["updates"] == UPDATES
        evaluations = [json.loads(x) for x in (run / "evaluation.jsonl").read_text().splitlines()]
        assert len(evaluations) == CONFIG.episodes
        assert {"step", "return", "first_up_step", "update"} <= set(evaluations[0])
        training = [json.loads(x) for x in (run / "training.jsonl").read_text().splitlines()]
        assert len(training) == CONFIG.episodes and len(training[0]["scg_loss"]) == 2
        replay = xr.open_zarr(run / "replay.zarr")
        assert replay.sizes["transition"] == CONFIG.total_steps
        # The stored trajectory is continuous: each next state is the following state.
        np.testing.assert_array_equal(replay["next_state"].values[:-1], replay["state"].values[1:])


def test_initial_checkpoint_differs_between_seeds_and_members(reference):
    w_a = open_checkpoints(reference[0])["w0"].values[0]
    w_b = open_checkpoints(reference[1])["w0"].values[0]
    assert not np.array_equal(w_a, w_b)
    assert not np.array_equal(w_a[0], w_a[1])


def test_same_command_twice_gives_bit_identical_checkpoints(reference, tmp_path):
    again = train_swingup(CONFIG, SEEDS, tmp_path, flush_every=3)
    for a, b in zip(reference, again):
        assert_same_checkpoints(a, b)


def test_stop_and_resume_is_bit_identical(reference, tmp_path):
    train_swingup(CONFIG, SEEDS, tmp_path, flush_every=1, stop_after_episodes=2)
    assert read_run_json(tmp_path / "swingup-crowdq-e2-s0")["status"] == "running"
    resumed = train_swingup(CONFIG, SEEDS, tmp_path, resume=True, flush_every=1)
    for a, b in zip(reference, resumed):
        assert_same_checkpoints(a, b)


def test_existing_runs_are_not_overwritten_without_force(reference, tmp_path):
    train_swingup(CONFIG, SEEDS, tmp_path, flush_every=1, stop_after_episodes=1)
    with pytest.raises(RunStoreError, match="--resume"):
        train_swingup(CONFIG, SEEDS, tmp_path)
    paths = train_swingup(CONFIG, SEEDS, tmp_path, force=True)
    assert read_run_json(paths[0])["status"] == "complete"
    with pytest.raises(RunStoreError, match="--force"):
        train_swingup(CONFIG, SEEDS, tmp_path)


def test_interrupted_flush_leaves_earlier_updates_readable(tmp_path, monkeypatch):
    train_swingup(CONFIG, SEEDS, tmp_path, flush_every=1, stop_after_episodes=2)
    run = tmp_path / "swingup-crowdq-e2-s0"
    before = read_run_json(run)["complete_updates"]
    saved = open_checkpoints(run).load()

    # Kill the next flush half-way: after the first parameter array is appended.
    import agents.core.groupwriter as runs

    calls = {"n": 0}
    real_append = runs._append

    def dying_append(array, data):
        calls["n"] += 1
        if calls["n"] == 2:
            raise SystemExit("simulated crash in the middle of a flush")
        real_append(array, data)

    monkeypatch.setattr(runs, "_append", dying_append)
    with pytest.raises(SystemExit):
        train_swingup(CONFIG, SEEDS, tmp_path, resume=True, flush_every=1)
    monkeypatch.setattr(runs, "_append", real_append)

    meta = read_run_json(run)
    assert meta["complete_updates"] == before
    ds = open_checkpoints(run)
    assert ds.sizes["update"] == before
    np.testing.assert_array_equal(ds["w0"].values, saved["w0"].values)
    # And the torn flush resumes to the same result as an uninterrupted run.
    resumed = train_swingup(CONFIG, SEEDS, tmp_path, resume=True, flush_every=1)
    reference = train_swingup(CONFIG, SEEDS, tmp_path / "ref", flush_every=5)
    for a, b in zip(reference, resumed):
        assert_same_checkpoints(a, b)


def test_group_killed_between_run_json_writes_rolls_back_to_a_common_flush(tmp_path):
    train_swingup(CONFIG, SEEDS, tmp_path, flush_every=1, stop_after_episodes=3)
    ahead = tmp_path / "swingup-crowdq-e2-s0"
    behind = tmp_path / "swingup-crowdq-e2-s1"
    # Make seed 1 look as if the last commit never reached its run.json.
    meta = read_run_json(behind)
    meta["counts"], meta["resume"] = meta["previous"]["counts"], meta["previous"]["resume"]
    meta["complete_updates"] = meta["counts"]["updates"]
    (behind / "run.json").write_text(json.dumps(meta))
    writer = RunGroupWriter.open_for_resume([ahead, behind])
    assert [r.meta["counts"]["flushes"] for r in writer.runs] == [2, 2]
    assert open_checkpoints(ahead).sizes["update"] == meta["complete_updates"]
    resumed = train_swingup(CONFIG, SEEDS, tmp_path, resume=True, flush_every=1)
    reference = train_swingup(CONFIG, SEEDS, tmp_path / "ref", flush_every=5)
    for a, b in zip(reference, resumed):
        assert_same_checkpoints(a, b)


CLI_ARGS = ["train", "swingup", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "1200",
            "--steps-per-episode", "200", "--scg-iterations", "3", "--flush-every", "1",
            "--no-progress"]


def test_kill_9_mid_run_then_resume_is_bit_identical(tmp_path):
    """A real SIGKILL of a training subprocess, then `volatility train --resume`."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    code = ("import sys; from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))")
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", code, *CLI_ARGS, "--out", str(out)], env=env)
    run = out / "swingup-crowdq-e2-s0"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if read_run_json(run)["counts"]["flushes"] >= 2:
                break
        except (RunStoreError, json.JSONDecodeError, KeyError):
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    meta = read_run_json(run)
    assert meta["status"] == "running" and 0 < meta["complete_updates"]
    assert open_checkpoints(run).sizes["update"] >= meta["complete_updates"]
    assert main([*CLI_ARGS, "--out", str(out), "--resume"]) == 0
    assert main([*CLI_ARGS, "--out", str(tmp_path / "straight")]) == 0
    for seed in SEEDS:
        name = f"swingup-crowdq-e2-s{seed}"
        assert_same_checkpoints(out / name, tmp_path / "straight" / name)
        assert read_run_json(out / name)["status"] == "complete"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seeds", "3-1"], "malformed seed"),
        (["--seeds", "a"], "malformed seed"),
        (["--ensemble-size", "0"], "ensemble-size"),
        (["--restitution", "2"], "restitution"),
        (["--resume", "--force"], "contradict"),
        (["--device", "cuda"], "device"),
    ],
)
def test_train_rejects_bad_options_in_one_line(tmp_path, capsys, args, message):
    status = main(["train", "swingup", "--steps", "200", "--out", str(tmp_path), "--no-progress",
                   *args])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not any(tmp_path.iterdir()), "nothing is written for a bad command"


def test_cli_refuses_to_overwrite_a_complete_run(tmp_path, capsys):
    args = ["train", "swingup", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "200",
            "--steps-per-episode", "200", "--scg-iterations", "1", "--no-progress",
            "--out", str(tmp_path)]
    assert main(args) == 0
    before = (tmp_path / "swingup-crowdq-e2-s0" / "run.json").read_text()
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "swingup-crowdq-e2-s0" / "run.json").read_text() == before
