"""Issue 22, part 6: requests that used to end in a traceback or a misleading message are one
line on stderr (exit 2) naming the flag, with nothing written; and what can work, works (a run
folder whose path is not UTF-8 is analysed)."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import train_tiny_runs, tree

from volatility.cli.main import main

torch.set_num_threads(1)

GRID = "theta=-1:1:4,theta_dot=-1:1:4"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    return train_tiny_runs(tmp_path_factory.mktemp("messages") / "runs", sizes=(1,), seeds=(0,))


@pytest.fixture(scope="module")
def ddpg_run(tmp_path_factory) -> Path:
    from agents.algorithms.ddpg import DDPGConfig
    from agents.core.driver import train_ddpg

    root = tmp_path_factory.mktemp("walker")
    config = DDPGConfig.preset("paper", ensemble_size=2, total_steps=400, warmup_steps=150,
                               probe_size=16, updates_per_episode=5, batch_size=8,
                               evaluation_every=1, checkpoint_every=5, hidden=(16, 12))
    train_ddpg(config, [0], root, settings={"evaluation_steps": 60, "exploration_cap": 100},
               flush_every=2, threads=1)
    return root / "bipedalwalker-v3-ddpg-e2-s0"


def refused(capsys, argv) -> str:
    """Run the command line in-process; assert exit 2 with one line on stderr and no
    traceback; return that line."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as stop:  # argparse's refusals
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def copy_run(run: Path, to: Path, change) -> Path:
    shutil.copytree(run, to)
    meta = json.loads((to / "run.json").read_text())
    change(meta)
    (to / "run.json").write_text(json.dumps(meta))
    return to


# -- tracebacks ------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, flag", [
    (["swingup", "--ensemble-size", 10**10], "--ensemble-size"),
    (["swingup-pixels", "--screen", "100000x100000"], "--screen"),
])
def test_a_learner_too_big_for_memory_is_refused_before_allocating(capsys, tmp_path, argv, flag):
    out = tmp_path / "out"
    err = refused(capsys, ["train", *argv, "--steps", 400, "--out", out, "--threads", 1,
                           "--no-progress"])
    assert flag in err and "memory" in err
    assert not out.exists()


def test_a_ddpg_batch_too_big_for_memory_is_refused_before_a_run_is_written(capsys, tmp_path):
    out = tmp_path / "out"
    err = refused(capsys, ["train", "ddpg", "--preset", "paper", "--batch-size", 10**12, "--steps",
                           3000, "--ensemble-size", 2, "--out", out, "--threads", 1,
                           "--no-progress"])
    assert "--batch-size" in err and "memory" in err
    assert not out.exists()  # it used to fail at the first update, a run folder half written


def test_an_allocation_that_fails_anyway_is_one_line(capsys, tmp_path, monkeypatch):
    import volatility.cli.train as train

    def fail(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: "
                           "can't allocate memory: you tried to allocate 80000000000 bytes.")

    monkeypatch.setattr(train, "train_group", fail)
    err = refused(capsys, ["train", "swingup", "--steps", 400, "--out", tmp_path / "out",
                           "--threads", 1, "--no-progress"])
    assert "out of memory" in err and "--ensemble-size" in err


def test_the_memory_check_lets_the_papers_settings_through():
    from agents.algorithms.crowddqn import CrowdDQNConfig
    from agents.algorithms.crowdq import CrowdQConfig
    from volatility.cli.train_memory import check_training_memory

    screen = {"screen": {"width": 84, "height": 84}}
    check_training_memory("swingup", [CrowdQConfig(ensemble_size=20)], 30, memory=1 << 30)
    check_training_memory("swingup-pixels", [CrowdDQNConfig(ensemble_size=20)], 30, screen,
                          memory=16 << 30)  # 30 x 20 heads of 1.4e6 weights, Adam's state
    check_training_memory("swingup-pixels", [CrowdDQNConfig(ensemble_size=10)], 1,
                          memory=1 << 30)


def test_a_grid_whose_span_overflows_is_refused_naming_grid(capsys, runs, tmp_path):
    out = tmp_path / "analysis"
    err = refused(capsys, ["analyze", runs, "--grid", "theta=-1e308:1e308:8,theta_dot=-10:10:8",
                           "--window", "all", "--out", out, "--threads", 1, "--no-progress"])
    assert "--grid" in err and "theta" in err
    assert not out.exists()


@pytest.mark.parametrize("axis", ["theta=-1e308:1e308:8", "theta=0:1.7e308:8",
                                  "theta=-8e307:8e307:8", "theta=0:1:100000000000000000000000"])
def test_grid_axes_the_plots_cannot_draw_are_refused(axis):
    from volatility.data.grid import StateGrid

    with pytest.raises(ValueError, match="axis 'theta'"):
        StateGrid.parse(f"{axis},theta_dot=-10:10:8")


def test_a_folder_whose_path_is_not_utf8_is_analysed(capsys, runs, tmp_path):
    folder = tmp_path / os.fsdecode(b"runs-\xff")
    try:
        shutil.copytree(runs, folder)
    except (OSError, UnicodeError):
        pytest.skip("this file system takes only UTF-8 names")
    code = main(["analyze", str(folder), "--window", "all", "--grid", GRID, "--threads", "1",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 0, err
    written = folder / "analysis" / "volatility.nc"
    assert written.read_bytes()[:4] == b"\x89HDF"  # netCDF4 (HDF5), as anywhere else
    assert (folder / "analysis" / "index.html").is_file()


def test_the_temporary_name_of_a_non_utf8_path_writes_the_file(tmp_path):
    from volatility.data.outputs import encodable_path

    path = tmp_path / os.fsdecode(b"a-\xff") / "x.nc"
    try:
        path.parent.mkdir()
    except (OSError, UnicodeError):
        pytest.skip("this file system takes only UTF-8 names")
    with encodable_path(path) as name:
        name.encode("utf-8")
        Path(name).write_bytes(b"data")
    assert path.read_bytes() == b"data"


@pytest.mark.parametrize("kwargs", [[1, 2], "abc", 3])
def test_env_kwargs_of_the_wrong_type_are_one_line(capsys, ddpg_run, tmp_path, kwargs):
    def change(meta):
        meta["task"]["settings"]["kwargs"] = kwargs

    run = copy_run(ddpg_run, tmp_path / ddpg_run.name, change)
    before = tree(tmp_path)
    err = refused(capsys, ["movie", run, "--out", tmp_path / "m.mp4", "--no-progress"])
    assert "task.settings.kwargs" in err
    assert tree(tmp_path) == before


def test_env_kwargs_the_environment_does_not_take_are_one_line(capsys, ddpg_run, tmp_path):
    def change(meta):
        meta["task"]["settings"]["kwargs"] = {"no_such_argument": 1}

    run = copy_run(ddpg_run, tmp_path / ddpg_run.name, change)
    err = refused(capsys, ["movie", run, "--out", tmp_path / "m.mp4", "--no-progress"])
    assert "no_such_argument" in err and "kwargs" in err
    assert not (tmp_path / "m.mp4").exists()


@pytest.mark.parametrize("workers", ["--workers"])
def test_analyze_refuses_more_workers_than_a_cluster_can_start(capsys, runs, workers):
    err = refused(capsys, ["analyze", runs, workers, 10**9, "--no-progress"])
    assert "--workers" in err


# -- misleading messages ---------------------------------------------------------------------


@pytest.mark.parametrize("command", [
    ["train", "swingup", "--steps", 400, "--ensemble-size", 1, "--threads", 1, "--no-progress"],
    ["analyze", "RUNS", "--window", "all", "--grid", GRID, "--no-progress"],
    ["plot", "RUNS", "--no-progress"],
    ["movie", "RUN", "--window", "all", "--steps", 2, "--no-progress"],
    ["features", "RUN"],
    ["demo", "--steps", 1000, "--seeds", 0, "--no-progress"],
])
def test_an_empty_out_is_refused(capsys, runs, tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    argv = [{"RUNS": runs, "RUN": runs / "swingup-crowdq-e1-s0"}.get(a, a) for a in command]
    before = tree(runs)
    err = refused(capsys, [*argv, "--out", ""])
    assert "--out" in err
    assert tree(tmp_path) == [] and tree(runs) == before  # nothing trained or written here


def test_json_errors_read_as_json_says_them(capsys, runs, tmp_path):
    from agents.core.rundir import read_run_json
    from agents.core.store import RunStoreError

    run = tmp_path / "runs" / "swingup-crowdq-e1-s0"
    shutil.copytree(runs / run.name, run)
    (run / "run.json").write_text('{"a": "abc')
    err = refused(capsys, ["analyze", run.parent, "--no-progress"])
    assert "not valid JSON: Unterminated string starting at: line 1 column 7)" in err
    assert "at at" not in err
    with pytest.raises(RunStoreError) as caught:
        read_run_json(run)
    assert "not valid JSON: Unterminated string starting at: line 1 column 7)" in str(caught.value)


@pytest.mark.parametrize("command", ["analyze", "movie"])
def test_a_non_finite_window_has_its_own_message(capsys, runs, command):
    target = runs if command == "analyze" else runs / "swingup-crowdq-e1-s0"
    err = refused(capsys, [command, target, "--window", "nan:inf", "--no-progress"])
    assert "nan is not a training step" in err and "smaller step first" not in err
    err = refused(capsys, [command, target, "--window", "inf:", "--no-progress"])
    assert "finite training steps" in err and "smaller step first" not in err
    err = refused(capsys, [command, target, "--window", "5:3", "--no-progress"])
    assert err.count("give the smaller step first") == 1


def test_a_huge_window_bound_is_shown_as_given():
    from volatility.data.windows import parse_window, window_spec

    assert window_spec(parse_window("1e41:")) == "1e+41:"
    assert parse_window(window_spec((1e41, 2e41))) == (1e41, 2e41)


@pytest.mark.parametrize("fps, name", [(1e-9, "m.mp4"), (1e-3, "m.gif"), (1e9, "m.mp4")])
def test_movie_fps_out_of_range_is_refused_naming_fps(capsys, runs, tmp_path, fps, name):
    err = refused(capsys, ["movie", runs / "swingup-crowdq-e1-s0", "--window", "all", "--steps",
                           2, "--fps", fps, "--out", tmp_path / name, "--no-progress"])
    assert "--fps" in err and "ffmpeg" not in err and "--out" not in err
    assert tree(tmp_path) == []


def test_write_movie_checks_the_rate_first(tmp_path):
    from volatility.plots.video import write_movie

    frames = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="fps"):
        write_movie(frames, tmp_path / "m.gif", fps=1e-3)  # pillow: OverflowError
    assert tree(tmp_path) == []


@pytest.mark.parametrize("seeds", ["0-100000000000", "0,5-100000000005"])
def test_a_huge_seed_range_names_seeds(capsys, runs, seeds):
    err = refused(capsys, ["summary", runs, "--seeds", seeds])
    assert "--seeds" in err and "--grid" not in err
