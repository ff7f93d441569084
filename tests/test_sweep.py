"""Sweeps on dask.distributed: a cluster trains the same bits as the serial path, resumes runs in
the groups they were started in, survives a worker killed mid-training, and refuses bad options
in one line.

Real clusters (LocalCluster worker processes) and real ``kill -9`` of a worker.
"""

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from agents.algorithms.crowdq import CrowdQConfig
from agents.core.store import read_run_json
from agents.core.sweep import Group, default_group_size, run_sweep, sweep_groups
from tests.test_faults_train import TINY, assert_one_line_error, stores_equal, volatility

pytest.importorskip("distributed")

SWEEP = ["train", "swingup", "--ensemble-size", "1", "2", "--seeds", "0-1", "--steps", "800",
         *TINY]
NAMES = [f"swingup-crowdq-e{n}-s{s}" for n in (1, 2) for s in (0, 1)]


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    """The sweep trained in this process's way: one seed per group (the cluster's default chunk
    for two seeds on two workers), one group after another."""
    out = tmp_path_factory.mktemp("serial")
    result = volatility(*SWEEP, "--seeds-per-group", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def test_a_local_cluster_trains_the_serial_bits(tmp_path, serial):
    out = tmp_path / "cluster"
    result = volatility(*SWEEP, "--workers", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "4 groups on 2 workers" in result.stdout, result.stdout
    for name in NAMES:
        stores_equal(serial / name, out / name)
        assert read_run_json(out / name)["group"] == {"seeds": [int(name[-1])], "threads": 1}


def test_a_resume_keeps_the_groups_runs_were_started_in(tmp_path, serial):
    """Started serially as one group of two seeds and stopped; resumed on a cluster of two
    workers, whose default chunk would be one seed: the runs keep their group and end as a
    straight run's."""
    out = tmp_path / "resumed"
    first = ["train", "swingup", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "800",
             *TINY, "--out", str(out)]
    import subprocess
    import sys

    # Stop after the first flush: SIGTERM once run.json has a flush (a graceful stop).
    proc = subprocess.Popen([sys.executable, "-m", "volatility", *first],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    run = out / "swingup-crowdq-e2-s0"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if read_run_json(run)["counts"]["flushes"] >= 1:
                break
        except Exception:
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)
    assert read_run_json(run)["status"] != "complete"
    groups = sweep_groups("swingup", [CrowdQConfig(ensemble_size=2, total_steps=800)], [0, 1],
                          out, group_size=1, resume=True)
    assert [g.seeds for g in groups] == [(0, 1)]
    result = volatility(*first, "--workers", "2", "--resume")
    assert result.returncode == 0, result.stderr
    straight = tmp_path / "straight"
    assert volatility(*first[:-2], "--out", str(straight)).returncode == 0
    for seed in (0, 1):
        name = f"swingup-crowdq-e2-s{seed}"
        stores_equal(straight / name, out / name)
        assert read_run_json(out / name)["group"]["seeds"] == [0, 1]


def test_a_worker_killed_mid_training_leaves_runs_the_sweep_resumes(tmp_path, serial):
    """kill -9 of the worker process training a group, just after its first flush: dask
    restarts the worker and retries the task, which resumes the runs; the sweep finishes with
    the straight runs' bits."""
    from agents.core.cluster import cluster_client

    config = dict(steps_per_episode=200, scg_iterations=1, total_steps=800)
    configs = [CrowdQConfig(ensemble_size=n, **config) for n in (1, 2)]
    out = tmp_path / "killed"
    groups = sweep_groups("swingup", configs, [0, 1], out, group_size=1)
    killed = []
    with cluster_client(workers=2) as client:
        pids = client.run(os.getpid)  # worker address -> process id
        outcome = {}

        def sweep():
            try:
                outcome["results"] = run_sweep(client, groups, flush_every=1, threads=1)
            except BaseException as error:  # reported below
                outcome["error"] = error

        thread = threading.Thread(target=sweep)
        thread.start()
        target = out / "swingup-crowdq-e2-s0"  # the costliest group: submitted first
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            try:
                meta = read_run_json(target)
            except Exception:
                meta = None
            if meta and meta["counts"]["flushes"] >= 2 and meta["status"] == "running":
                lock = target / ".lock"
                holder = (lock.read_text().split() or [""])[0] if lock.exists() else ""
                for pid in pids.values():
                    if str(pid) == holder:
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                if not killed:  # the lock's text names no pid: kill both (both retry)
                    for pid in pids.values():
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
            time.sleep(0.02)
        thread.join(timeout=300)
    assert killed, "the group finished before it could be killed: make it longer"
    assert "error" not in outcome, outcome.get("error")
    assert len(outcome["results"]) == 4
    for name in NAMES:
        stores_equal(serial / name, out / name)
        assert read_run_json(out / name)["status"] == "complete"


def test_a_retried_task_under_force_resumes_what_its_first_attempt_began(tmp_path):
    """``force`` replaces runs from before the sweep, not the ones this sweep's killed first
    attempt wrote (they are younger than the sweep)."""
    from agents.core.sweep import _created_by_sweep

    out = tmp_path / "runs"
    assert volatility(*SWEEP[:3], "1", "--seeds", "0", "--steps", "400", *TINY,
                      "--out", str(out)).returncode == 0
    path = out / "swingup-crowdq-e1-s0"
    created = read_run_json(path)["created"]
    assert _created_by_sweep([path], created)
    assert not _created_by_sweep([path], "9999-01-01T00:00:00+00:00")
    assert not _created_by_sweep([out / "missing"], created)


def test_groups_cut_seeds_evenly_and_ddpg_one_seed_each():
    assert default_group_size(30, 2) == 15
    assert default_group_size(30, 4) == 8
    assert default_group_size(3, 8) == 1
    configs = [CrowdQConfig(ensemble_size=n) for n in (1, 50)]
    groups = sweep_groups("swingup", configs, range(5), "/tmp/none", group_size=2)
    assert [g.seeds for g in groups] == [(0, 1), (2, 3), (4,)] * 2
    biggest = max(groups, key=lambda g: g.cost)
    assert biggest.config.ensemble_size == 50 and len(biggest.seeds) == 2
    assert isinstance(groups[0], Group) and groups[0].label == "N_e=1 seeds 0-1"


@pytest.mark.parametrize("options, words", [
    (["--workers", "0"], ["--workers must lie in 1.."]),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], ["contradict"]),
    (["--seeds-per-group", "0"], ["--seeds-per-group must be >= 1"]),
])
def test_bad_cluster_options_are_one_line_errors(tmp_path, options, words):
    result = volatility(*SWEEP, *options, "--out", str(tmp_path / "x"))
    assert_one_line_error(result, *words)
    assert not (tmp_path / "x").exists()


def test_an_unreachable_scheduler_is_a_one_line_error():
    from agents.core.cluster import ClusterError, cluster_client

    with pytest.raises(ClusterError, match="cannot reach the dask scheduler"):
        with cluster_client(scheduler="tcp://127.0.0.1:9", timeout=2):
            pass


@pytest.mark.parametrize("command", ["train", "analyze"])
def test_an_unreachable_scheduler_stops_the_command_in_one_line(tmp_path, monkeypatch, command):
    """Through the CLI, with dask's connect timeout from the environment (as a user sets it)."""
    monkeypatch.setenv("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT", "2s")
    out = tmp_path / "x"
    if command == "train":
        result = volatility(*SWEEP, "--scheduler", "tcp://127.0.0.1:9", "--out", str(out))
        assert not out.exists()
    else:
        runs = tmp_path / "runs"
        assert volatility(*SWEEP, "--out", str(runs)).returncode == 0
        before = sorted(p.relative_to(runs) for p in runs.rglob("*"))
        result = volatility("analyze", str(runs), "--window", "all", "--scheduler",
                            "tcp://127.0.0.1:9")
        assert sorted(p.relative_to(runs) for p in runs.rglob("*")) == before
    assert_one_line_error(result, "cannot reach the dask scheduler at 'tcp://127.0.0.1:9'",
                          "--workers N")
