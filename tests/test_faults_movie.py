"""Faults and bad input of `movie`, `plot` and `demo` (issue 9): one writer per output folder,
bounded movies, read errors called read errors, disk full in one line, and the demo's checks.

Exit codes and messages come from real subprocesses (`python -m volatility ...`): exit status 2,
exactly one line on stderr, no traceback.
"""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
import xarray as xr  # noqa: E402
from conftest import train_tiny_runs  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.data.outputs import output_lock  # noqa: E402
from volatility.plots.canvases import swingup as movie_module  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"
RUN = "swingup-crowdq-e1-s0"
WRITE_FULL = ("no space left on device; nothing was written: free some space or choose "
              "another --out")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Tiny real runs, N_e = 1 and 3, seed 0; every evaluation 'solves' (9 updates)."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"), sizes=(1, 3), seeds=(0,),
                           total_steps=800, batch_size=64, scg_iterations=3,
                           evaluation_steps=60)


def volatility(*args, code: str = "", timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m volatility ARGS`` (or, with ``code``, that Python run first in the process)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    if code:
        script = (f"import sys\n{code}\nfrom volatility.cli.main import main\n"
                  "sys.exit(main(sys.argv[1:]))")
        command = [sys.executable, "-c", script, *map(str, args)]
    else:
        command = [sys.executable, "-m", "volatility", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)


def one_line_error(result: subprocess.CompletedProcess) -> str:
    """The single stderr line of a refused command (asserting exit 2 and no traceback)."""
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def movie_args(runs: Path, out, *extra) -> list:
    return ["movie", runs / RUN, "--window", "all", "--grid", GRID, "--threads", "1",
            "--no-progress", "--out", out, *extra]


# --- item 1: one writer per output folder ----------------------------------------------------


def test_movie_refuses_a_second_writer_of_its_output_folder(runs, tmp_path):
    folder = tmp_path / "movies"
    with output_lock(folder):  # this process writes the folder
        result = volatility(*movie_args(runs, folder / "m.mp4", "--steps", "2"))
    line = one_line_error(result)
    assert f"process {os.getpid()}" in line and "being written" in line
    assert not (folder / "m.mp4").exists()
    # Once the other writer is gone, the same command writes the movie.
    assert volatility(*movie_args(runs, folder / "m.mp4", "--steps", "2")).returncode == 0
    assert (folder / "m.mp4").is_file()


def test_plot_refuses_a_second_writer_of_its_output_folder(runs, tmp_path):
    folder = tmp_path / "figures"
    with output_lock(folder):
        result = volatility("plot", runs, "--out", folder, "--no-progress")
    line = one_line_error(result)
    assert f"process {os.getpid()}" in line
    assert not (folder / "fig1a.png").exists()


def test_demo_refuses_a_second_writer_before_training(tmp_path):
    out = tmp_path / "demo"
    started = time.perf_counter()
    with output_lock(out):
        result = volatility("demo", "--out", out, "--steps", "1000", "--no-progress",
                            timeout=60)
    line = one_line_error(result)
    assert f"process {os.getpid()}" in line
    assert time.perf_counter() - started < 60 and not (out / "runs").exists()


def test_a_killed_movie_leaves_a_temporary_that_the_next_movie_removes(runs, tmp_path):
    folder = tmp_path / "movies"
    folder.mkdir()
    target = folder / "m.mp4"
    target.write_bytes(b"the previous movie")
    command = [sys.executable, "-m", "volatility", *map(str, movie_args(runs, target,
                                                                         "--steps", "2000"))]
    writer = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=dict(os.environ, MPLBACKEND="Agg"))
    try:
        deadline = time.monotonic() + 100
        while not [p for p in folder.iterdir() if p.name.startswith(".m.mp4.")]:
            assert writer.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        writer.kill()  # SIGKILL: no cleanup of its own
        writer.wait()
    assert len(list(folder.iterdir())) == 2  # the movie and the killed writer's temporary
    assert target.read_bytes() == b"the previous movie"
    assert volatility(*movie_args(runs, folder / "other.mp4", "--steps", "2")).returncode == 0
    assert sorted(p.name for p in folder.iterdir()) == ["m.mp4", "other.mp4"]


# --- item 8: bounded movies; the demo's window --------------------------------------------------


def test_a_huge_steps_is_refused_at_once_naming_the_bound(runs, tmp_path):
    started = time.perf_counter()
    result = volatility(*movie_args(runs, tmp_path / "m.mp4", "--steps", "100000000"),
                        timeout=60)
    line = one_line_error(result)
    assert f"at most {movie_module.MAX_FRAMES} frames" in line and "--steps" in line
    assert time.perf_counter() - started < 60
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="at most 2000 frames"):
        vol.movie_frames(runs / RUN, steps=2001, window="all", grid=GRID, threads=1)


def test_a_decisions_movie_with_too_many_frames_names_the_every_that_fits(runs, monkeypatch):
    monkeypatch.setattr(movie_module, "MAX_FRAMES", 4)
    with pytest.raises(ValueError, match=r"9 frames .* more than the 4 .* --every 3 or more"):
        vol.movie_frames(runs / RUN, decisions=True, grid=GRID, threads=1)
    frames = vol.movie_frames(runs / RUN, decisions=True, every=3, grid=GRID, threads=1)
    assert len(frames) == 3


@pytest.mark.parametrize("extra", [["--steps", "3"], ["--decisions"],
                                   ["--slice", "fixed", "--steps", "3"]])
def test_a_grid_over_the_memory_budget_is_refused_up_front(runs, tmp_path, extra):
    huge = "theta=-3:3:20000,theta_dot=-10:10:20000"
    args = movie_args(runs, tmp_path / "m.mp4", *extra)
    args[args.index("--grid") + 1] = huge
    line = one_line_error(volatility(*args, timeout=60))
    assert "20000 x 20000 points" in line and "over the budget of 4 GiB" in line
    assert "--grid" in line and "VOLATILITY_MEMORY_GIB" in line
    assert list(tmp_path.iterdir()) == []


def test_a_demo_of_short_runs_analyses_all_updates_and_says_so(tmp_path, capsys):
    from volatility.cli.demo import run_demo

    run_demo(tmp_path, carts=2, steps=60, train_steps=2000, seeds=(0,), sizes=(1, 3),
             movie_steps=2, grid="theta=-pi:pi:16,theta_dot=-10:10:12", progress=False)
    printed = capsys.readouterr().out
    assert "window all" in printed and "no run has a 'solved' window" in printed
    with xr.open_dataset(tmp_path / "analysis" / "volatility.nc") as ds:
        assert ds.attrs["window"] == "all"
    assert (tmp_path / "analysis" / "index.html").is_file()
    assert list(tmp_path.glob("analysis/movie-*.mp4"))


def test_demo_into_an_existing_file_is_refused_before_training(tmp_path):
    target = tmp_path / "taken"
    target.write_text("not a folder")
    line = one_line_error(volatility("demo", "--out", target, "--no-progress", timeout=60))
    assert "not a folder" in line and str(target) in line
    assert target.read_text() == "not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


# --- item 9: messages that say what happened ----------------------------------------------------


@pytest.mark.parametrize("raised", ["OSError(5, 'Input/output error')",
                                    "RuntimeError('Zstd decompression error: invalid input')"])
def test_a_failed_read_is_a_read_error_naming_the_run(runs, tmp_path, raised):
    # The chunk read fails after the run was opened and checked (a disk error, a chunk damaged
    # meanwhile): reading the weights raises what zarr or the OS raises.
    code = ("import volatility.data.runs as r\n"
            "def fail(self, updates, **options):\n"
            f"    raise {raised}\n"
            "r.Run.parameters = fail")
    for extra in (["--steps", "3"], ["--decisions"]):
        line = one_line_error(volatility(*movie_args(runs, tmp_path / "m.mp4", *extra),
                                         code=code))
        assert "cannot read" in line and str(runs / RUN) in line and "read error" in line
        assert "cannot write" not in line and "free some space" not in line
    assert list(tmp_path.iterdir()) == []


def test_plot_of_a_file_says_it_is_not_a_folder(tmp_path):
    target = tmp_path / "runs.txt"
    target.write_text("")
    line = one_line_error(volatility("plot", target, "--no-progress"))
    assert f"{target} is not a folder" in line and "cannot write" not in line


def test_movie_into_an_existing_folder_takes_the_default_name(runs, tmp_path):
    result = volatility(*movie_args(runs, tmp_path, "--steps", "2"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / f"movie-{RUN}.mp4").is_file()
    decisions = volatility(*movie_args(runs, tmp_path, "--decisions", "--format", "gif"))
    assert decisions.returncode == 0, decisions.stderr
    assert (tmp_path / f"decisions-{RUN}.gif").is_file()


def test_a_one_update_run_is_told_to_train_longer_not_to_choose_all(runs, tmp_path):
    run = tmp_path / RUN
    shutil.copytree(runs / RUN, run)
    meta = json.loads((run / "run.json").read_text())
    meta["complete_updates"] = 1  # as after the first flush: the start weights only
    meta["counts"]["updates"] = meta["counts"]["checkpoints"] = 1
    (run / "run.json").write_text(json.dumps(meta))
    for extra in (["--steps", "2"], ["--decisions"]):
        args = ["movie", run, "--window", "all", "--grid", GRID, "--threads", "1",
                "--no-progress", "--out", tmp_path / "m.mp4", *extra]
        line = one_line_error(volatility(*args))
        assert "has 1 complete update" in line and "train it longer" in line
        assert "--window all" not in line and "e.g. all" not in line
        assert "choose another --window" not in line
    assert not (tmp_path / "m.mp4").exists()


# --- item 9 and the disk-full test: one line, nothing written, the old movie intact ---------------


@pytest.fixture
def tiny_disk(tmp_path):
    """Mount a tmpfs of a given size (KiB) at tmp_path/disk; skip where mounting is refused."""
    mounted = []

    def mount(kib: int) -> Path:
        where = tmp_path / "disk"
        where.mkdir()
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs",
                                 str(where)], capture_output=True, text=True)
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", str(where)], check=False)


@pytest.mark.parametrize("suffix", ["mp4", "gif"])
def test_a_full_disk_is_one_line_and_keeps_the_previous_movie(runs, tmp_path, tiny_disk,
                                                               suffix):
    small, big = tmp_path / f"small.{suffix}", tmp_path / f"big.{suffix}"
    assert volatility(*movie_args(runs, small, "--steps", "4")).returncode == 0
    assert volatility(*movie_args(runs, big, "--steps", "40")).returncode == 0
    small_size, big_size = small.stat().st_size, big.stat().st_size
    assert big_size > small_size + (32 << 10)
    # Room for the previous movie and half of the new one.
    disk = tiny_disk((small_size + big_size // 2) // 1024 + 8)
    target = disk / f"m.{suffix}"
    shutil.copyfile(small, target)
    before = target.read_bytes()
    result = volatility(*movie_args(runs, target, "--steps", "40"))
    assert one_line_error(result) == f"volatility movie: error: cannot write {target}: {WRITE_FULL}"
    assert target.read_bytes() == before  # the previous movie, intact
    assert sorted(p.name for p in disk.iterdir()) == [target.name]  # no temporary file left
