"""Faults on the reading side (issue 9): damaged stores, bad run.json, unreadable folders, links,
odd names, NaN weights and bad summary options give one line (or a note), never a traceback or
silently wrong numbers; `volatility check` reports every run's state.

The command-line checks run real subprocesses; folders the test cannot make unreadable (tests may
run as root) are made so by patching ``os.scandir``/``Path.read_bytes`` in the child process.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import train_tiny_runs

import volatility as vol
from volatility.data.records import RunError, Skipped, find_runs, read_meta

RUN = "swingup-crowdq-e1-s0"
GRID = "theta=-3:3:6,theta_dot=-5:5:4"
CHUNK = Path("checkpoints.zarr/w0/c/0/0/0/0")
DENY = """
import errno, os, pathlib, sys
_scandir, _read_bytes = os.scandir, pathlib.Path.read_bytes
def scandir(path="."):
    if os.path.basename(os.fspath(path)) == os.environ.get("DENY_FOLDER"):
        raise PermissionError(errno.EACCES, "Permission denied", os.fspath(path))
    return _scandir(path)
def read_bytes(self):
    if self.name == "run.json" and self.parent.name == os.environ.get("DENY_RUN_JSON"):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))
    return _read_bytes(self)
os.scandir, pathlib.Path.read_bytes = scandir, read_bytes
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return train_tiny_runs(tmp_path_factory.mktemp("tiny"), sizes=(1,), seeds=(0,))


@pytest.fixture
def runs(tiny, tmp_path) -> Path:
    """A fresh copy of the tiny runs folder (one run, 7 updates), to damage."""
    return Path(shutil.copytree(tiny, tmp_path / "runs", symlinks=True))


def cli(*args, patch: str = "", env: dict | None = None) -> subprocess.CompletedProcess:
    """``volatility ARGS`` in a child process (``patch``: Python run first, e.g. :data:`DENY`)."""
    command = [sys.executable, "-m", "volatility", *map(str, args)]
    if patch:
        code = patch + "\nfrom volatility.cli.main import main\nsys.exit(main(sys.argv[1:]))"
        command = [sys.executable, "-c", code, *map(str, args)]
    full_env = {**os.environ, "MPLBACKEND": "Agg", **(env or {})}
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env=full_env)


def one_line_error(out: subprocess.CompletedProcess, *expected: str) -> str:
    assert "Traceback" not in out.stderr, out.stderr
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    for text in expected:
        assert text in lines[0], (text, lines[0])
    return lines[0]


def analyze(root: Path, *extra) -> subprocess.CompletedProcess:
    return cli("analyze", root, "--window", "all", "--grid", GRID, "--no-progress",
               "--out", root.parent / "analysis", *extra)


def edit_meta(run: Path, **changes) -> None:
    meta = json.loads((run / "run.json").read_text())
    for key, value in changes.items():
        if "." in key:
            outer, inner = key.split(".")
            meta[outer][inner] = value
        else:
            meta[key] = value
    (run / "run.json").write_text(json.dumps(meta))


# --- item 2: damaged stores are refused when opened, or when a chunk fails to decode -----------


def test_a_missing_chunk_is_refused_by_analyze_naming_the_path(runs):
    (runs / RUN / CHUNK).unlink()
    line = one_line_error(analyze(runs), str(CHUNK), "is damaged", f"volatility check {runs}")
    assert "retrain the run or restore" in line
    assert not (runs.parent / "analysis").exists()


def test_a_garbage_chunk_is_one_line_naming_the_store(runs):
    (runs / RUN / CHUNK).write_bytes(os.urandom(120))
    one_line_error(analyze(runs), "checkpoints.zarr: a chunk cannot be decoded",
                   "volatility check")


def test_a_deleted_step_array_is_refused(runs):
    shutil.rmtree(runs / RUN / "checkpoints.zarr" / "step")
    one_line_error(analyze(runs), "checkpoints.zarr/step", "is missing")


def test_a_deleted_array_metadata_is_one_line_without_zarrs_warning(runs):
    """(issue 22, found by the fuzz harness) zarr warns on its own thread about a folder without
    zarr.json; the refusal must stay the only line, in check and analyze."""
    (runs / RUN / "checkpoints.zarr" / "b0" / "zarr.json").unlink()
    one_line_error(analyze(runs), "checkpoints.zarr/b0", "is missing")
    checked = cli("check", runs)
    assert checked.returncode == 1 and checked.stderr == "", checked.stderr
    assert "checkpoints.zarr/b0: is missing" in checked.stdout


def test_open_run_names_the_first_damage_and_how_many_more(runs):
    run = runs / RUN
    (run / CHUNK).unlink()
    shutil.rmtree(run / "checkpoints.zarr" / "b1")
    (run / "training.jsonl").write_bytes((run / "training.jsonl").read_bytes()[:10])
    with pytest.raises(RunError, match=r"is damaged: .* \(and 2 more\); run `volatility check"):
        vol.open_run(run)
    with pytest.raises(RunError, match="is damaged"):
        vol.open_runs(runs)


def test_decode_errors_while_reading_become_run_errors(runs):
    run = runs / RUN
    (run / CHUNK).write_bytes(b"\x00" * 7)  # a truncated chunk: the quick check sees a file
    (run / "replay.zarr/state/c/0/0").write_bytes(os.urandom(64))
    opened = vol.open_run(run)
    with pytest.raises(RunError, match="checkpoints.zarr: a chunk cannot be decoded") as error:
        opened.parameters([0, 1])
    assert "\n" not in str(error.value)
    with pytest.raises(RunError, match="replay.zarr: a chunk cannot be decoded"):
        opened.replay["state"].values  # noqa: B018
    with pytest.raises(RunError, match="a chunk cannot be decoded"):
        vol.analyze(opened, window="all", progress=False)
    assert opened.steps.tolist() == [0, 200, 200, 400, 400, 600, 600]  # intact arrays still read


def test_members_disagreeing_with_ensemble_size_are_refused_before_any_reshape(runs):
    edit_meta(runs / RUN, ensemble_size=3)
    with pytest.raises(RunError, match="has 1 members but run.json says ensemble_size 3"):
        vol.open_run(runs / RUN)
    one_line_error(analyze(runs), "ensemble_size 3")


# --- item 2: volatility check ---------------------------------------------------------------


def test_check_reports_every_state_and_exits_1_on_damage(runs):
    good = runs / RUN
    for name in ("running", "failed", "damaged", "bad-json"):
        shutil.copytree(good, runs / name)
    edit_meta(runs / "running", status="running")
    edit_meta(runs / "failed", status="failed", error="out of patience")
    (runs / "damaged" / CHUNK).write_bytes(os.urandom(99))  # only the full check sees this
    shutil.rmtree(runs / "damaged" / "checkpoints.zarr" / "b1")
    (runs / "bad-json" / "run.json").write_text("{oops")
    (runs / "half" / "checkpoints.zarr").mkdir(parents=True)  # stores without run.json

    results = {r.name: r for r in vol.check_runs(runs)}
    assert {n: r.state for n, r in results.items()} == {
        RUN: "complete", "running": "resumable", "failed": "resumable", "damaged": "damaged",
        "bad-json": "unreadable", "half": "unreadable"}
    assert "7 updates" in results["running"].detail and "out of patience" in str(results["failed"])
    assert len(results["damaged"].damage) == 2

    out = cli("check", runs)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    lines = out.stdout.splitlines()
    assert f"{RUN}: complete (7 updates, 600 transitions, 3 episodes, 3 evaluations)" in lines
    assert "running: resumable (running; 7 updates, 600 transitions, 3 episodes, " \
           "3 evaluations)" in lines
    damaged = next(line for line in lines if line.startswith("damaged:"))
    assert "checkpoints.zarr/b1: is missing" in damaged or "cannot be decoded" in damaged
    assert any(line.startswith("    also checkpoints.zarr/") for line in lines)
    assert any(line.startswith("bad-json: unreadable:") and "is corrupt" in line for line in lines)
    assert any(line.startswith("half: unreadable: ") for line in lines)
    assert lines[-1] == "6 runs: 1 complete, 2 resumable, 1 damaged, 2 unreadable"


def test_check_exits_0_for_whole_runs_and_documents_its_exit_status(runs):
    out = cli("check", runs / RUN)
    assert out.returncode == 0 and out.stdout.startswith(f"{RUN}: complete"), out
    assert "Exit status: 0" in cli("check", "--help").stdout
    one_line_error(cli("check", runs / "nowhere"), "does not exist")


# --- item 3: run.json is checked (one line, never a traceback) ---------------------------------


@pytest.mark.parametrize("changes, message", [
    ({"format_version": "1"}, "format_version must be an integer, got '1'"),
    ({"format_version": 3}, "format version 3; this version of crowd-volatility reads "
                            "versions 1, 2: upgrade crowd-volatility"),
    ({"counts": "x"}, "counts must be an object"),
    ({"config": None}, "config must be an object, got None"),
    ({"seed": "0"}, "seed must be an integer >= 0, got '0'"),
    ({"ensemble_size": "1"}, "ensemble_size must be an integer >= 1"),
    ({"ensemble_size": 0}, "ensemble_size must be an integer >= 1"),
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"complete_updates": 5}, "complete_updates is 5 and counts.updates 7"),
    ({"counts.transitions": -3}, "counts.transitions must be an integer >= 0"),
    ({"status": "paused"}, "status 'paused' is unknown; this reader knows running"),
    ({"decision_model.kind": "transformer"},
     "decision_model kind 'transformer' is unknown; this reader knows"),
])
def test_malformed_run_json_is_one_line(runs, changes, message):
    edit_meta(runs / RUN, **changes)
    with pytest.raises(RunError, match=message.replace("(", r"\(")) as error:
        vol.open_run(runs / RUN)
    assert "\n" not in str(error.value)


def test_malformed_run_json_on_the_command_line(runs):
    edit_meta(runs / RUN, counts="x")
    one_line_error(analyze(runs), "counts must be an object")
    edit_meta(runs / RUN, counts={}, format_version="1")
    one_line_error(cli("summary", runs), "format_version must be an integer")


def test_an_unreadable_run_json_is_not_called_corrupt(runs):
    out = cli("analyze", runs, "--window", "all", "--no-progress", patch=DENY,
              env={"DENY_RUN_JSON": RUN})
    line = one_line_error(out, f"cannot read {runs / RUN / 'run.json'} (Permission denied): "
                               "fix its permissions")
    assert "corrupt" not in line and "remove" not in line


def test_a_run_json_that_is_not_json_is_to_be_restored_not_removed(runs):
    (runs / RUN / "run.json").write_text('{"format": "crowd-volatility-run", ')
    with pytest.raises(RunError, match="restore it from a copy") as error:
        read_meta(runs / RUN)
    assert "remove" not in str(error.value)


# --- item 4: unreadable folders, links, odd names -------------------------------------------


def test_an_unreadable_folder_is_reported_not_dropped(runs, monkeypatch, capsys):
    shutil.copytree(runs / RUN, runs / "locked" / "inner")
    real = os.scandir

    def scandir(path="."):
        if os.path.basename(os.fspath(path)) == "locked":
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    skipped: list[Skipped] = []
    assert [p.name for p in find_runs(runs, skipped)] == [RUN]
    assert [s.path.name for s in skipped] == ["locked"] and skipped[0].unreadable
    collection = vol.open_runs(runs)
    assert any("locked cannot be read (Permission denied)" in n for n in collection.notes)
    ds = vol.analyze(collection, vol.StateGrid({"theta": (-3, 3, 4), "theta_dot": (-5, 5, 3)}),
                     window="all", progress=False)
    assert any("locked cannot be read" in n for n in json.loads(ds.attrs["notes"]))
    only = runs.parent / "only"
    shutil.copytree(runs / RUN, only / "locked" / RUN)
    with pytest.raises(RunError, match="no readable runs below .*locked cannot be read"):
        vol.open_runs(only)


def test_unreadable_folders_on_the_command_line(runs):
    shutil.copytree(runs / RUN, runs / "locked" / "inner")
    out = cli("summary", runs, patch=DENY, env={"DENY_FOLDER": "locked"})
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert "not read: " in out.stdout and "locked cannot be read (Permission denied)" in out.stdout
    out = cli("check", runs, patch=DENY, env={"DENY_FOLDER": "locked"})
    assert out.returncode == 1 and "locked: unreadable: cannot be read" in out.stdout, out
    one_line_error(cli("summary", runs, patch=DENY, env={"DENY_FOLDER": "runs"}),
                   f"cannot read {runs} (Permission denied)")
    one_line_error(cli("analyze", runs / RUN / "run.json"), "is a file, not a folder")


def test_links_are_followed_only_to_runs(runs, tmp_path):
    outside = tmp_path / "outside"
    deep = outside.joinpath(*[f"d{i}" for i in range(30)])
    shutil.copytree(runs / RUN, deep / "hidden-run")
    elsewhere = shutil.copytree(runs / RUN, tmp_path / "elsewhere" / "linked-run")
    (runs / "tree").symlink_to(outside, target_is_directory=True)
    (runs / "a-run").symlink_to(elsewhere, target_is_directory=True)
    (runs / "same").symlink_to(runs / RUN, target_is_directory=True)  # found once, not twice
    skipped: list[Skipped] = []
    assert [p.name for p in find_runs(runs, skipped)] == ["a-run", RUN]
    assert [s.path.name for s in skipped] == ["tree"] and not skipped[0].unreadable
    assert "not followed" in str(skipped[0])


def test_a_folder_name_that_is_not_utf8_does_not_crash(runs):
    odd = runs / os.fsdecode(b"run-\xff")
    shutil.move(runs / RUN, odd)
    strict = {"LC_ALL": "C.UTF-8", "LANG": "C.UTF-8", "PYTHONIOENCODING": "utf-8"}
    out = cli("summary", runs, env=strict)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    out = cli("check", runs, env=strict)
    assert out.returncode == 0 and "run-\\xff: complete" in out.stdout, out
    out = analyze(runs)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr


# --- item 5: NaN or inf in the weights ---------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_q_is_reported_and_left_out(tiny, runs, bad):
    group = zarr.open_group(runs / RUN / "checkpoints.zarr", mode="r+", use_consolidated=False)
    w0 = group["w0"]
    w0[3] = np.full(w0.shape[1:], bad, dtype=np.float32)
    grid = vol.StateGrid({"theta": (-3, 3, 6), "theta_dot": (-5, 5, 4)})
    clean = vol.analyze(tiny, grid, window="all", progress=False)
    ds = vol.analyze(runs, grid, window="all", progress=False)
    notes = json.loads(ds.attrs["notes"])
    assert len(notes) == 1
    note = notes[0]
    assert note.startswith(f"{RUN}: Q is not finite (NaN or inf)") and "update 3;" in note
    assert "1 of the window's 7 updates" in note and "4 pairs left of 6" in note
    churn = ds["run_churn"].values[0]
    assert np.isnan(churn[2]) and np.isnan(churn[3])  # pairs (2, 3) and (3, 4)
    assert np.all(np.isfinite(ds["change_fraction"].values))
    assert np.isfinite(float(ds["churn_mean"][0]))
    # the pairs between finite updates count exactly as in the clean run
    kept = clean["run_churn"].values[0][[0, 1, 4, 5]]
    assert churn[[0, 1, 4, 5]] == pytest.approx(kept)
    assert float(ds["churn_mean"][0]) == pytest.approx(kept.mean())
    assert np.all(ds["majority_size"].values == 1)  # one member always agrees with itself


# --- item 6: summary options ---------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["--final-window", "0"], "--final-window must be at least 1"),
    (["--final-window", "-1"], "--final-window must be at least 1"),
    (["--until", "-1"], "--until must be a training step >= 0"),
    (["--by", "-5"], "--by takes training steps >= 0"),
    (["--seeds", "99"], "no run below"),
])
def test_bad_summary_options_are_one_line(runs, args, message):
    line = one_line_error(cli("summary", runs, *args), message)
    if "--seeds" in args:
        assert "seed(s) 99; the runs there have the seeds 0" in line


def test_the_summary_header_names_the_final_window(runs):
    out = cli("summary", runs, "--final-window", "20000")
    assert out.returncode == 0 and "mean return, last 2e4 |" in out.stdout, out
    assert "mean return, last 5e4 |" in cli("summary", runs).stdout


# --- item 7: the safety net of main() --------------------------------------------------------


SAFETY = """
import errno, sys
import volatility.cli.main as cli
kind = sys.argv.pop()
def fail(args):
    if kind == "enospc":
        raise OSError(errno.ENOSPC, "No space left on device", "out/volatility.nc")
    if kind == "denied":
        raise PermissionError(errno.EACCES, "Permission denied", "runs/x")
    if kind == "notadir":
        raise NotADirectoryError(errno.ENOTDIR, "Not a directory", "a-file/x")
    if kind == "memory":
        raise MemoryError()
    if kind == "locked":
        from agents.core.locking import LockedError
        raise LockedError("runs/x is being written by process 1; wait for it")
    if kind == "store":
        from agents.core.store import RunStoreError
        raise RunStoreError("cannot write runs/x: disk full")
    if kind == "interrupt":
        raise KeyboardInterrupt
    raise ValueError("a bug")
cli._summary = fail
"""


@pytest.mark.parametrize("kind, expected", [
    ("enospc", "volatility summary: error: No space left on device (out/volatility.nc): free "
               "some space"),
    ("denied", "volatility summary: error: Permission denied (runs/x): check the permissions"),
    ("notadir", "volatility summary: error: Not a directory (a-file/x)"),
    ("memory", "volatility summary: error: out of memory"),
    ("locked", "volatility summary: error: runs/x is being written by process 1"),
    ("store", "volatility summary: error: cannot write runs/x: disk full"),
])
def test_faults_escape_main_as_one_line(kind, expected):
    code = SAFETY + "\nfrom volatility.cli.main import main\nsys.exit(main(['summary', 'r']))"
    out = subprocess.run([sys.executable, "-c", code, kind], capture_output=True, text=True,
                         timeout=120)
    one_line_error(out, expected)


def test_interrupts_and_bugs_keep_their_behaviour():
    code = SAFETY + "\nfrom volatility.cli.main import main\nsys.exit(main(['summary', 'r']))"
    out = subprocess.run([sys.executable, "-c", code, "interrupt"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 130 and out.stderr.strip() == "interrupted"
    out = subprocess.run([sys.executable, "-c", code, "bug"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and "Traceback" in out.stderr  # a bug is not hidden


def test_plot_notes_the_folders_it_could_not_read(runs):
    (runs / "junk" / "checkpoints.zarr").mkdir(parents=True)  # a run's store, no run.json
    out = cli("plot", runs, "--out", runs.parent / "plots")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert "Warning" not in out.stderr, out.stderr
    assert "not read: " in out.stdout and "junk" in out.stdout, out.stdout


def test_analyze_of_runs_with_one_update_says_train_longer_not_another_window(tmp_path):
    root = train_tiny_runs(tmp_path / "short", sizes=(1,), seeds=(0,), total_steps=200,
                           replays_per_episode=0)
    error = one_line_error(analyze(root), "train them longer")
    assert "e.g. all" not in error
