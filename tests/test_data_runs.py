"""data/runs.py: open_run and open_runs on runs written by hand, reruns grouped, bad runs as one-
line errors."""

import json
from pathlib import Path

import pytest
from handmade_runs import write_run

import volatility as vol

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


def test_update_at_picks_the_last_update_made_by_a_step(trained):
    run = vol.open_run(trained / "swingup-crowdq-e2-s0")
    steps = run.steps  # 0, then two updates at 200, two at 400, two at 600
    assert list(steps) == [0, 200, 200, 400, 400, 600, 600]
    assert run.update_at(0) == 0
    assert run.update_at(399) == 2 and run.update_at(400) == 4
    assert run.update_at(10**9) == run.complete_updates - 1
    with pytest.raises(ValueError, match="no update at or before step -1"):
        run.update_at(-1)
