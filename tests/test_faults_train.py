"""Faults and bad input while training: one writer at a time, damaged runs refused on resume,
changed settings named, complete runs extended exactly, disk faults in one line.

The concurrency, kill and disk-full tests use real subprocesses and real signals/limits.
"""

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from agents.algorithms.crowdq import CrowdQConfig
from agents.core.driver import train_swingup
from agents.core.integrity import check_run
from agents.core.store import RunStoreError, read_run_json

TINY = ["--steps-per-episode", "200", "--scg-iterations", "1", "--flush-every", "1",
        "--threads", "1", "--no-progress"]
RUN0 = "swingup-crowdq-e1-s0"
RUN1 = "swingup-crowdq-e1-s1"


def train_args(out: Path, steps: int = 800, *extra: str) -> list[str]:
    return ["train", "swingup", "--ensemble-size", "1", "--seeds", "0-1", "--steps", str(steps),
            *TINY, "--out", str(out), *extra]


def volatility(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True, timeout=300, **kwargs)


def assert_one_line_error(result: subprocess.CompletedProcess, *words: str) -> str:
    err = result.stderr.strip()
    assert result.returncode == 2, (result.returncode, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in err, err
    return err


def stores_equal(a: Path, b: Path) -> None:
    """Every array of both zarr stores and every record (bar wall times) is identical."""
    meta_a, meta_b = read_run_json(a), read_run_json(b)
    assert meta_a["stores"] == meta_b["stores"]
    assert {"checkpoints.zarr", "replay.zarr"} <= set(meta_a["stores"])
    for store, declared in meta_a["stores"].items():
        ga, gb = zarr.open_group(a / store, mode="r"), zarr.open_group(b / store, mode="r")
        na, nb = meta_a["counts"], meta_b["counts"]
        key = declared["rows"]
        assert na[key] == nb[key], (store, na[key], nb[key])
        assert sorted(ga.array_keys()) == sorted(gb.array_keys())
        for name in ga.array_keys():
            np.testing.assert_array_equal(ga[name][: na[key]], gb[name][: nb[key]],
                                          err_msg=f"{store}/{name}")
    for file in ("training.jsonl", "evaluation.jsonl"):
        ra = [json.loads(x) for x in (a / file).read_text().splitlines()]
        rb = [json.loads(x) for x in (b / file).read_text().splitlines()]
        for r in ra + rb:
            r.pop("wall_time", None)
        assert ra == rb, file


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    """Two seeds trained 800 steps in one go: the reference every other way must match."""
    out = tmp_path_factory.mktemp("straight")
    assert volatility(*train_args(out)).returncode == 0
    return out


def wait_for_flushes(run: Path, n: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if read_run_json(run)["counts"]["flushes"] >= n:
                return
        except (RunStoreError, KeyError, ValueError):
            pass
        time.sleep(0.02)
    raise AssertionError(f"{run} never reached {n} flushes")


# --- 1. one writer at a time --------------------------------------------------------------------


@pytest.mark.parametrize("second", [["--force"], ["--resume"]])
def test_a_second_writer_is_refused_and_the_first_finishes_cleanly(tmp_path, straight, second):
    out = tmp_path / "runs"
    # The first writer pauses after each flush (same bits), so it is surely still writing when
    # the second starts, however fast the machine.
    slow = ("import sys, time; import agents.core.store as r; flush = r.RunGroupWriter.flush\n"
            "def slow(self, *a): flush(self, *a); time.sleep(0.5)\n"
            "r.RunGroupWriter.flush = slow\n"
            "from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))")
    first = subprocess.Popen([sys.executable, "-c", slow,
                              *train_args(out, 800, "--steps-per-episode", "100")],
                             stderr=subprocess.PIPE, text=True)
    try:
        wait_for_flushes(out / RUN0, 2, first)
        # the second writer: same settings, the first still running
        result = volatility(*train_args(out, 800, "--steps-per-episode", "100", *second))
        assert_one_line_error(result, "being written by process", str(first.pid))
    finally:
        first.wait(timeout=300)
    assert first.returncode == 0, first.stderr.read()
    reference = tmp_path / "reference"
    assert volatility(*train_args(reference, 800, "--steps-per-episode", "100")).returncode == 0
    for name in (RUN0, RUN1):
        assert read_run_json(out / name)["status"] == "complete"
        stores_equal(out / name, reference / name)


def test_two_commands_started_together_give_one_clean_refusal(tmp_path, straight):
    out = tmp_path / "runs"
    procs = [subprocess.Popen([sys.executable, "-m", "volatility", *train_args(out)],
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    err = next(e for code, e in results if code == 2).strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "being written by" in err or "already exists" in err, err
    for name in (RUN0, RUN1):
        stores_equal(out / name, straight / name)


def test_the_lock_dies_with_a_killed_writer(tmp_path, straight):
    out = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "volatility", *train_args(out)],
                            stderr=subprocess.DEVNULL)
    wait_for_flushes(out / RUN0, 1, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert volatility(*train_args(out, 800, "--resume")).returncode == 0
    for name in (RUN0, RUN1):
        stores_equal(out / name, straight / name)


# --- 2. damaged runs are refused on resume, nothing changed --------------------------------------


def unfinished(tmp_path: Path) -> Path:
    out = tmp_path / "runs"
    train_swingup(CrowdQConfig(ensemble_size=1, total_steps=800, steps_per_episode=200,
                               scg_iterations=1), [0, 1], out, flush_every=1, threads=1,
                  stop_after_episodes=2)
    assert read_run_json(out / RUN0)["status"] == "running"
    return out


@pytest.mark.parametrize(("damage", "named"), [
    ("checkpoints.zarr/w0/c/0/0/0/0", "w0/c/0/0/0/0"),
    ("checkpoints.zarr/step", "step"),
    ("replay.zarr", "replay.zarr"),
    ("training.jsonl", "training.jsonl"),
    ("evaluation.jsonl", "evaluation.jsonl"),
])
def test_resume_refuses_a_damaged_run_and_changes_nothing(tmp_path, damage, named):
    out = unfinished(tmp_path)
    target = out / RUN0 / damage
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    before = {p: p.read_bytes() for p in (out / RUN0).rglob("*") if p.is_file()}
    err = assert_one_line_error(volatility(*train_args(out, 800, "--resume")), named,
                                "cannot be resumed")
    assert "--force" in err
    after = {p: p.read_bytes() for p in (out / RUN0).rglob("*") if p.is_file()}
    assert {k: v for k, v in after.items() if k.name != ".lock"} == \
        {k: v for k, v in before.items() if k.name != ".lock"}
    assert not (out / RUN0 / "training.jsonl").exists() or b"\0" not in (
        out / RUN0 / "training.jsonl").read_bytes()


def test_a_garbage_chunk_is_found_by_the_full_check(tmp_path):
    out = unfinished(tmp_path)
    chunk = out / RUN0 / "checkpoints.zarr" / "w1" / "c" / "0" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: the chunk checksum catches it
    chunk.write_bytes(bytes(data))
    damage = check_run(out / RUN0, read_run_json(out / RUN0))
    assert damage and "w1" in str(damage[0]) and "decoded" in damage[0].problem
    assert check_run(out / RUN0, read_run_json(out / RUN0), decode=False) == []
    assert_one_line_error(volatility(*train_args(out, 800, "--resume")), "w1", "decoded")


@pytest.mark.parametrize(("edit", "words"), [
    (lambda m: m["config"].update(mystery=1), ["mystery", "--force"]),
    (lambda m: m.pop("group"), ["group", "--force"]),
    (lambda m: m.update(format_version="1"), ["format_version"]),
    (lambda m: m.update(counts="x"), ["counts"]),
    (lambda m: m.update(config=None), ["config"]),
])
def test_resume_refuses_a_run_json_it_cannot_trust(tmp_path, edit, words):
    out = unfinished(tmp_path)
    path = out / RUN0 / "run.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    assert_one_line_error(volatility(*train_args(out, 800, "--resume")), *words)


def test_an_unreadable_run_json_is_not_called_corrupt(tmp_path):
    out = unfinished(tmp_path)
    (out / RUN0 / "run.json").unlink()
    (out / RUN0 / "run.json").mkdir()  # reading it fails with an OSError, even for root
    err = assert_one_line_error(volatility(*train_args(out, 800, "--resume")), "cannot read")
    assert "corrupt" not in err and "remove" not in err


# --- 5. changed settings on resume ----------------------------------------------------------------


def test_complete_runs_extend_to_more_steps_bit_identically(tmp_path, straight):
    out = tmp_path / "runs"
    assert volatility(*train_args(out, 400)).returncode == 0
    assert read_run_json(out / RUN0)["status"] == "complete"
    assert volatility(*train_args(out, 800, "--resume")).returncode == 0
    for name in (RUN0, RUN1):
        meta = read_run_json(out / name)
        assert meta["status"] == "complete" and meta["config"]["total_steps"] == 800
        stores_equal(out / name, straight / name)


@pytest.mark.parametrize(("flag", "value", "words"), [
    ("--scg-iterations", "3", ["scg_iterations = 1", "not 3"]),
    ("--restitution", "1.0", ["task.restitution = 0.5", "not 1.0"]),
    ("--epsilon", "0.2", ["epsilon = 0.1"]),
])
def test_resume_with_another_setting_names_it_and_its_stored_value(tmp_path, flag, value, words):
    out = unfinished(tmp_path)
    assert_one_line_error(volatility(*train_args(out, 800, "--resume", flag, value)), *words)
    assert volatility(*train_args(out, 400)).returncode == 2  # complete or not: no silent pass


def test_resume_refuses_to_shorten_a_run(tmp_path):
    out = unfinished(tmp_path)  # 400 of 800 steps done
    assert_one_line_error(volatility(*train_args(out, 200, "--resume")), "shorten", "400")


# --- 6. kill edge cases ---------------------------------------------------------------------


def test_a_creation_killed_before_run_json_starts_again(tmp_path, straight):
    out = tmp_path / "runs"
    (out / RUN0 / "checkpoints.zarr").mkdir(parents=True)  # what a kill mid-creation leaves
    (out / RUN0 / "training.jsonl").touch()
    assert volatility(*train_args(out)).returncode == 0
    stores_equal(out / RUN0, straight / RUN0)


def test_runs_killed_before_their_first_flush_resume_from_scratch(tmp_path, straight):
    out = tmp_path / "runs"
    train_swingup(CrowdQConfig(ensemble_size=1, total_steps=800, steps_per_episode=200,
                               scg_iterations=1), [0, 1], out, flush_every=1, threads=1,
                  stop_after_episodes=1)
    for name in (RUN0, RUN1):  # as if killed before the first flush committed
        meta = read_run_json(out / name)
        meta["counts"] = {k: 0 for k in meta["counts"]}
        meta["complete_updates"], meta["resume"], meta["previous"] = 0, None, None
        (out / name / "run.json").write_text(json.dumps(meta))
    assert volatility(*train_args(out, 800, "--resume")).returncode == 0
    stores_equal(out / RUN0, straight / RUN0)


def test_a_folder_that_is_not_a_run_is_never_replaced(tmp_path):
    out = tmp_path / "runs"
    (out / RUN0).mkdir(parents=True)
    (out / RUN0 / "my-notes.txt").write_text("precious")
    assert_one_line_error(volatility(*train_args(out, 800, "--force")), "not part of a run")
    assert (out / RUN0 / "my-notes.txt").read_text() == "precious"


# --- 11. Ctrl-C during the last episode -----------------------------------------------------------


def test_a_stop_request_in_the_last_episode_leaves_the_run_complete(tmp_path):
    config = CrowdQConfig(ensemble_size=1, total_steps=400, steps_per_episode=200,
                          scg_iterations=1)

    def press_ctrl_c(progress):
        if progress.step == config.total_steps:  # while the last episode is being finished
            os.kill(os.getpid(), signal.SIGINT)

    paths = train_swingup(config, [0], tmp_path, threads=1, on_episode=press_ctrl_c)
    assert read_run_json(paths[0])["status"] == "complete"


# --- 4, 8. bad options and faults: one line, exit 2, nothing trained or lost ----------------


def test_out_that_is_a_file_or_inside_a_run_is_refused(tmp_path, straight):
    file = tmp_path / "file"
    file.write_text("x")
    assert_one_line_error(volatility(*train_args(file)), "not a folder")
    assert_one_line_error(volatility(*train_args(straight / RUN0)), "inside the run directory")
    assert_one_line_error(volatility(*train_args(straight / RUN0 / "checkpoints.zarr")),
                          "inside the run directory")


def test_threads_beyond_the_bound_are_refused(tmp_path):
    assert_one_line_error(volatility(*train_args(tmp_path / "r", 800, "--threads", "100000")),
                          "--threads")
    assert not (tmp_path / "r").exists()


def test_sizes_are_all_checked_before_any_trains(tmp_path):
    out = tmp_path / "runs"
    args = ["train", "swingup", "--seeds", "0", "--steps", "200", *TINY, "--out", str(out)]
    assert_one_line_error(volatility(*args, "--ensemble-size", "1", "1"), "repeated")
    assert volatility(*args, "--ensemble-size", "3").returncode == 0
    assert_one_line_error(volatility(*args, "--ensemble-size", "1", "3"), "e3", "exists")
    assert not (out / "swingup-crowdq-e1-s0").exists(), "N_e = 1 must not train first"


def test_sequence_sampling_needs_no_batch_size_flag(tmp_path):
    result = volatility("train", "swingup", "--seeds", "0", "--steps", "400", "--ensemble-size",
                        "1", "--sampling", "sequences", *TINY, "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert read_run_json(tmp_path / RUN0)["config"]["batch_size"] == 200


def test_a_full_disk_is_one_line_and_the_runs_resume_exactly(tmp_path):
    out, reference = tmp_path / "runs", tmp_path / "reference"

    def small_files():  # EFBIG (errno 27) past 12 kB, as a full disk would refuse a write
        resource.setrlimit(resource.RLIMIT_FSIZE, (12_000, 12_000))

    result = volatility(*train_args(out, 1600), preexec_fn=small_files)
    err = assert_one_line_error(result, "--resume")
    assert "File too large" in err or "space" in err
    for name in (RUN0, RUN1):
        meta = read_run_json(out / name)
        assert meta["counts"]["flushes"] >= 1
        assert check_run(out / name, meta) == []
        assert meta["counts"]["transitions"] < 1600
    assert volatility(*train_args(out, 1600, "--resume")).returncode == 0
    assert volatility(*train_args(reference, 1600)).returncode == 0
    for name in (RUN0, RUN1):
        stores_equal(out / name, reference / name)


def test_a_read_only_out_is_one_line(tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(target)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        assert_one_line_error(volatility(*train_args(target / "runs")), "cannot write")
    finally:
        subprocess.run(["umount", str(target)], check=True)
