"""Run stores on object storage, against a real S3-compatible server (moto's, started here on
127.0.0.1): runs trained into a :class:`agents.core.remote.RemoteRuns` staging copy and pushed
after every flush read back from ``s3://`` exactly as the local copy; a push cut short leaves the
remote copy at its previous flush; a pull and a resume give the bits of a straight run; the lock
keeps a second writer out; the analysis of the s3 runs is the local runs' analysis."""

import json
import os
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")

from fuzz_s3 import s3_server  # noqa: E402

from agents.algorithms.crowdq import CrowdQConfig  # noqa: E402
from agents.core.driver import train_swingup  # noqa: E402
from agents.core.remote import RemoteRuns, UrlPath, _local_files, is_url  # noqa: E402
from agents.core.store import RunStoreError  # noqa: E402
from volatility.data.check import check_runs  # noqa: E402
from volatility.data.records import RunError  # noqa: E402
from volatility.data.runs import open_run, open_runs  # noqa: E402

BUCKET = "crowd-runs"
TINY = dict(total_steps=600, steps_per_episode=200, replays_per_episode=2, batch_size=32,
            scg_iterations=2, evaluation_steps=50, solved_threshold=-1e9)
"""Three 200-step episodes, a flush after each (conftest's tiny runs)."""
SEEDS = [0, 1]
NAMES = [f"swingup-crowdq-e2-s{s}" for s in SEEDS]
@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A moto S3 server on a free loopback port, found through ``AWS_ENDPOINT_URL`` (as a
    user points at any S3-compatible server), with one bucket; yields ``s3://bucket``."""
    with s3_server(tmp_path_factory.mktemp("aws"), BUCKET) as url:
        yield url


def _fs():
    import s3fs

    return s3fs.S3FileSystem(use_listings_cache=False)


def _train(out, *, on_flush=None, resume=False, force=False, stop=None, probe_states=None,
           **config):
    return train_swingup(CrowdQConfig(ensemble_size=2, **(TINY | config)), SEEDS, out,
                         threads=1, flush_every=1, on_flush=on_flush, resume=resume,
                         force=force, stop_after_episodes=stop, probe_states=probe_states,
                         record_q=probe_states is not None)


def _objects(url: str) -> dict[str, bytes]:
    """Every object below ``url`` but the locks: relative key -> bytes."""
    fs = _fs()
    root = url.removeprefix("s3://")
    keys = [k for k in fs.find(root) if not k.endswith("/.lock")]
    return {k[len(root) + 1:]: v for k, v in fs.cat(keys).items()} if keys else {}


def _copy(url: str, prefix: str) -> None:
    """Copy every object below ``url`` to below the key ``prefix`` (bucket/...)."""
    _fs().pipe({f"{prefix}/{k}": v for k, v in _objects(url).items()})


def _files(folder) -> dict[str, bytes]:
    """Every file below a local run store but the locks and temporary files."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock" and not p.name.endswith(".partial")}


def _same_runs(a, b, *, wall_time=True) -> None:
    """Two RunCollections hold the same runs: every array and record, read through the
    format (``wall_time``: the training records' wall times too)."""
    assert [r.name for r in a] == [r.name for r in b]
    for x, y in zip(a, b):
        assert x.complete_updates == y.complete_updates and x.status == y.status
        timeless = {"training_bytes"} if not wall_time else set()  # wall times' digits vary
        assert {k: v for k, v in x.meta["counts"].items() if k not in timeless} == \
            {k: v for k, v in y.meta["counts"].items() if k not in timeless}
        for store in ("checkpoints", "replay", "decision_records"):
            dx, dy = getattr(x, store), getattr(y, store)
            if dx is None and dy is None:
                continue
            assert sorted(dx.variables) == sorted(dy.variables)
            for name in dx.variables:
                np.testing.assert_array_equal(dx[name].values, dy[name].values, err_msg=name)
        ex, ey = x.evaluations, y.evaluations
        for name in ex.variables:
            np.testing.assert_array_equal(ex[name].values, ey[name].values, err_msg=name)
        tx, ty = x.training, y.training
        for name in tx.variables:
            np.testing.assert_array_equal(tx[name].values, ty[name].values, err_msg=name)
        from volatility.data.records import read_records

        rx = read_records(x.path, "training", x.meta)
        ry = read_records(y.path, "training", y.meta)
        if not wall_time:
            rx, ry = ([{k: v for k, v in r.items() if k != "wall_time"} for r in rs]
                      for rs in (rx, ry))
        assert rx == ry


@pytest.fixture(scope="module")
def pushed(s3, tmp_path_factory):
    """Runs trained into a staging copy, pushed after every flush: (url, staging)."""
    url = f"{s3}/pushed"
    staging = tmp_path_factory.mktemp("staging")
    with RemoteRuns(url, staging=staging) as remote:
        assert remote.local == staging
        assert remote.pull(NAMES) == dict.fromkeys(NAMES, "absent")
        probes = np.random.default_rng(0).uniform(-1, 1, (6, 4)).astype(np.float32)
        _train(remote.local, on_flush=remote.push, probe_states=probes)  # with decisions.zarr
        assert remote.conditional is True  # moto honours If-None-Match / If-Match
    return url, staging


def test_runs_pushed_to_s3_read_back_exactly(pushed):
    url, staging = pushed
    remote, local = open_runs(url), open_runs(staging)
    assert remote.runs[0].decision_records["greedy"].shape[1:] == (2, 6)
    _same_runs(remote, local)
    for run in remote:
        assert run.location == f"{url}/{run.name}" and isinstance(run.path, UrlPath)
        assert str(run.path) == run.location and run.is_complete
    assert [r.location for r in local] == [str(staging / n) for n in NAMES]
    # every object is the staged file, byte for byte, and nothing else is there (no lock left)
    assert _objects(url) == {f"{n}/{k}": v for n in NAMES for k, v in _files(staging / n).items()}
    one = open_run(f"{url}/{NAMES[1]}/")
    assert one.location == f"{url}/{NAMES[1]}"
    np.testing.assert_array_equal(one.parameters([0, 3])[0].numpy(),
                                  local.runs[1].parameters([0, 3])[0].numpy())
    assert [c.state for c in check_runs(url)] == ["complete", "complete"]


def test_analysis_of_s3_runs_is_the_local_analysis(pushed):
    from volatility.stats.analysis import analyze

    url, staging = pushed
    a = analyze(url, window="all", progress=False, threads=1)
    b = analyze(staging, window="all", progress=False, threads=1)
    assert a.data_vars and sorted(a.variables) == sorted(b.variables)
    for name in a.variables:
        np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)


def test_a_push_cut_short_leaves_the_previous_flush(s3, tmp_path, monkeypatch):
    url = f"{s3}/cut"
    staging = tmp_path / "staging"
    with RemoteRuns(url, staging=staging) as remote:
        _train(remote.local, on_flush=remote.push, stop=1)
    before = tmp_path / "flush1"
    shutil.copytree(staging, before, ignore=shutil.ignore_patterns(".lock"))
    _train(staging, resume=True, stop=1)  # a flush that is not pushed: the pusher was killed
    with RemoteRuns(url, staging=staging) as remote:  # a new process
        changed = sum(len(remote._changes(staging / n, remote._inventory(n),
                                          _local_files(staging / n))) for n in NAMES)
        assert changed > 4
        put_many = RemoteRuns._put_many
        flush1 = open_runs(before)
        for k in (0, changed // 2, changed):
            budget = [k]

            def failing(self, objects, budget=budget):
                keep = dict(list(objects.items())[: budget[0]])
                budget[0] -= len(keep)
                put_many(self, keep)
                if len(keep) < len(objects):
                    raise ConnectionError("the network went away")

            def no_commit(*args, **kwargs):
                raise ConnectionError("the network went away")

            monkeypatch.setattr(RemoteRuns, "_put_many", failing)
            if k == changed:  # every data object is up, but run.json's PUT fails
                monkeypatch.setattr(remote.fs, "pipe_file", no_commit)
            with pytest.raises(RunStoreError, match="intact at its last pushed flush|cannot "
                                                    "upload to .*run.json"):
                remote.push([staging / n for n in NAMES])
            _same_runs(open_runs(url), flush1)  # readers still see flush 1, whole
            monkeypatch.undo()
    # the next attempt (a new process, a pull first: the staging copy is ahead, and kept)
    with RemoteRuns(url, staging=staging) as again:
        assert again.pull(NAMES) == dict.fromkeys(NAMES, "ahead")
        again.push([staging / n for n in NAMES])
    _same_runs(open_runs(url), open_runs(staging))
    assert _objects(url) == {f"{n}/{k}": v for n in NAMES for k, v in _files(staging / n).items()}
    found = RemoteRuns(url, staging=tmp_path / "elsewhere").existing([*NAMES, "other-run"])
    assert sorted(found) == NAMES and found[NAMES[0]]["counts"]["flushes"] == 2


def test_pull_and_resume_is_the_straight_run(s3, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    _train(straight)
    url = f"{s3}/resumed"
    first = tmp_path / "machine1"
    with RemoteRuns(url, staging=first) as remote:
        _train(remote.local, on_flush=remote.push, stop=1)
        # the second flush's push is cut between the two run.json PUTs: s0 is one flush ahead
        pipe_file = remote.fs.pipe_file

        def cut(path, *args, **kwargs):
            if path.endswith(f"{NAMES[1]}/run.json"):
                raise ConnectionError("the network went away")
            return pipe_file(path, *args, **kwargs)

        monkeypatch.setattr(remote.fs, "pipe_file", cut)
        with pytest.raises(RunStoreError, match="cannot upload to .*s1/run.json"):
            _train(remote.local, on_flush=remote.push, resume=True, stop=1)
        monkeypatch.undo()
    assert [r.meta["counts"]["flushes"] for r in open_runs(url)] == [2, 1]
    shutil.rmtree(first)  # that machine is gone; another one resumes from the bucket
    second = tmp_path / "machine2"
    hidden = []
    hide = RemoteRuns._hide

    def spy(self, plan):
        hidden.extend([plan.name] if plan.hide else [])
        hide(self, plan)

    monkeypatch.setattr(RemoteRuns, "_hide", spy)
    with RemoteRuns(url, staging=second) as remote:
        assert remote.pull(NAMES) == dict.fromkeys(NAMES, "pulled")
        assert [r.meta["counts"] for r in open_runs(second)] == \
            [r.meta["counts"] for r in open_runs(url)]
        # the resume brings s0 back to the group's flush and trains it again: its new records
        # do not begin with the remote ones (wall times), so it is hidden while it is pushed
        _train(remote.local, on_flush=remote.push, resume=True)
        assert remote.pull(NAMES) == dict.fromkeys(NAMES, "current")
    assert hidden == [NAMES[0]]
    _same_runs(open_runs(url), open_runs(straight), wall_time=False)


def test_the_lock_keeps_a_second_writer_out(s3, tmp_path):
    url = f"{s3}/locked"
    name = NAMES[0]
    first = RemoteRuns(url, staging=tmp_path / "a")
    with first.lock([name]):
        lock = json.loads(_fs().cat_file(f"{BUCKET}/locked/{name}/.lock"))
        assert lock["pid"] == os.getpid() and lock["host"] == socket.gethostname()
        other = RemoteRuns(url, staging=tmp_path / "b")
        with pytest.raises(RunStoreError, match=rf"{name} is being written by process "
                                                rf"{os.getpid()} .* on "):
            other.lock([NAMES[1], name])
        assert not other._held  # all or none: NAMES[1]'s lock was let go again
        assert not _fs().exists(f"{BUCKET}/locked/{NAMES[1]}/.lock")
        with pytest.raises(RunStoreError, match="being written by"):
            other.pull([name])
    assert not _fs().exists(f"{BUCKET}/locked/{name}/.lock")  # released
    with other.lock([name]):
        pass
    # a lock left by a writer killed on this machine (its process is gone) is taken over
    dead = {"host": socket.gethostname(), "boot": lock["boot"], "pid": 2 ** 22 + 12345,
            "command": "volatility train", "started": "then", "token": "x"}
    _fs().pipe_file(f"{BUCKET}/locked/{name}/.lock", json.dumps(dead).encode())
    with other.lock([name]):
        assert json.loads(_fs().cat_file(f"{BUCKET}/locked/{name}/.lock"))["pid"] == os.getpid()
    # one left on another machine: refused until its lease runs out
    far = {**dead, "host": "elsewhere", "pid": 7}
    _fs().pipe_file(f"{BUCKET}/locked/{name}/.lock", json.dumps(far).encode())
    with pytest.raises(RunStoreError, match="process 7 .*on elsewhere"):
        other.lock([name])
    patient = RemoteRuns(url, staging=tmp_path / "c", lease=0.0, heartbeat=False)
    patient.lock([name])
    # a holder whose lock was broken notices at its next push, and pushes nothing
    thief = RemoteRuns(url, staging=tmp_path / "d", lease=0.0, heartbeat=False)
    thief.lock([name])
    (tmp_path / "c" / name).mkdir()
    (tmp_path / "c" / name / "run.json").write_text("{}")
    with pytest.raises(RunStoreError, match="lost the lock"):
        patient.push([tmp_path / "c" / name])
    assert not _fs().exists(f"{BUCKET}/locked/{name}/run.json")
    patient.close()
    thief.close()
    assert not _fs().exists(f"{BUCKET}/locked/{name}/.lock")


def test_force_replaces_and_a_run_not_pulled_is_not_overwritten(s3, pushed, tmp_path):
    url, staging = pushed
    copy = f"{s3}/replaced"
    fs = _fs()
    _copy(url, f"{BUCKET}/replaced")
    # a stray chunk beyond the counts (a push killed long ago) is removed by the next push
    stray = f"{BUCKET}/replaced/{NAMES[0]}/checkpoints.zarr/w0/c/9/0/0/0"
    fs.pipe_file(stray, b"old")
    with RemoteRuns(copy, staging=tmp_path / "fresh") as remote:
        _train(remote.local, stop=1)  # trained fresh without pulling: must not overwrite
        with pytest.raises(RunStoreError, match="does not continue .*pull it before"):
            remote.push([remote.local / NAMES[0]])
        assert remote.pull(NAMES, replace=True) == dict.fromkeys(NAMES, "replace")
        remote.push([remote.local / n for n in NAMES])
    _same_runs(open_runs(copy), open_runs(tmp_path / "fresh"))
    assert _objects(copy) == {f"{n}/{k}": v for n in NAMES
                              for k, v in _files(tmp_path / "fresh" / n).items()}
    assert not fs.exists(stray)


def test_damaged_and_missing_remote_runs_get_one_line_errors(s3, pushed, tmp_path):
    url, _ = pushed
    fs = _fs()
    bad = f"{BUCKET}/damaged"

    original = _objects(f"{url}/{NAMES[0]}")
    variants = ("corrupt", "chunk", "short", "flipped")
    fs.pipe({f"{bad}/{v}/{k}": data for v in variants for k, data in original.items()})

    def fresh(name: str) -> str:
        return f"s3://{bad}/{name}"

    cases = {}
    cases["nothing"] = (f"{s3}/no-such-folder", "does not exist")
    cases["bucket"] = ("s3://no-such-bucket-crowd/runs", "does not exist|cannot")
    corrupt = fresh("corrupt")
    fs.pipe_file(f"{corrupt.removeprefix('s3://')}/run.json", b"{not json")
    cases["corrupt"] = (corrupt, "run.json is corrupt")
    chunk = fresh("chunk")
    fs.rm_file(f"{chunk.removeprefix('s3://')}/checkpoints.zarr/w0/c/0/0/0/0")
    cases["chunk"] = (chunk, r"is damaged: .*checkpoints.zarr/w0/c/0/0/0/0: chunk file is "
                             r"missing .*volatility check")
    short = fresh("short")
    path = f"{short.removeprefix('s3://')}/training.jsonl"
    fs.pipe_file(path, fs.cat_file(path)[:-10])
    cases["short"] = (short, r"training.jsonl: holds \d+ bytes but run.json counts")
    for name, (where, message) in cases.items():
        with pytest.raises(RunError, match=message) as caught:
            open_run(where)
        assert "\n" not in str(caught.value), name
        assert "Traceback" not in str(caught.value)
    with pytest.raises(RunError, match="no-such-folder does not exist"):
        open_runs(f"{s3}/no-such-folder")
    _fs().pipe_file(f"{BUCKET}/empty/notes/readme.txt", b"not a run")
    with pytest.raises(RunError, match="no runs below s3://.*/empty .*no run.json found"):
        open_runs(f"{s3}/empty")
    flipped = fresh("flipped")
    key = f"{flipped.removeprefix('s3://')}/checkpoints.zarr/w0/c/0/0/0/0"
    data = bytearray(fs.cat_file(key))
    data[len(data) // 2] ^= 0xFF
    fs.pipe_file(key, bytes(data))
    results = {c.name: c for c in check_runs(f"s3://{bad}")}
    assert results["flipped"].state == "damaged"
    assert "cannot be decoded" in results["flipped"].detail
    assert results["chunk"].state == "damaged" and results["corrupt"].state == "unreadable"
    assert results["short"].state == "damaged"
    with RemoteRuns(f"s3://{bad}", staging=tmp_path) as remote:  # nor resumed from
        with pytest.raises(RunStoreError, match=r"damaged/chunk is damaged: checkpoints.zarr/w0/"
                                                r"c/0/0/0/0: chunk file is missing"):
            remote.pull(["chunk"])
    assert is_url("s3://b/x") and is_url("gs://b") and not is_url("runs/x")
    assert not is_url("file:///tmp/x") and not is_url("C:\\runs")
    with pytest.raises(RunStoreError, match="is not a URL"):
        RemoteRuns("runs/local")


def test_volatility_train_out_s3_serially_and_on_workers(s3, tmp_path):
    """``volatility train --out s3://...`` (serial, and on a LocalCluster of 2 workers, each task
    its own staging copy and pushes) gives the runs a local serial training gives; a second
    command without --resume is refused in one line, naming the remote run."""
    import subprocess
    import sys

    args = ["train", "swingup", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "600",
            "--steps-per-episode", "200", "--scg-iterations", "2", "--threads", "1",
            "--flush-every", "1", "--no-progress", "--seeds-per-group", "1"]  # 3 episodes

    def run(*extra, **env):
        return subprocess.run([sys.executable, "-m", "volatility", *args, *extra],
                              capture_output=True, text=True, timeout=300,
                              env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")})

    local = tmp_path / "local"
    assert run("--out", str(local)).returncode == 0
    serial, cluster = f"{s3}/cli-serial", f"{s3}/cli-workers"
    result = run("--out", serial)
    assert result.returncode == 0, result.stderr
    result = run("--out", cluster, "--workers", "2")
    assert result.returncode == 0, result.stderr
    _same_runs(open_runs(serial), open_runs(local), wall_time=False)
    _same_runs(open_runs(cluster), open_runs(local), wall_time=False)
    again = run("--out", serial)
    err = again.stderr.strip()
    assert again.returncode == 2 and len(err.splitlines()) == 1, err
    assert f"{serial}/swingup-crowdq-e2-s0 already exists" in err and "--force" in err, err


def test_the_resume_promise_holds_for_runs_on_s3(s3, pushed, tmp_path):
    """(issue 22) On s3 as in a folder: counts beyond the stores are named in the local check's
    words, counts that contradict each other make run.json unreadable, and a run whose
    run.json is gone is never written over (the pull refuses, changing nothing)."""
    url, _ = pushed
    from volatility.data.check import check_run_folder

    copy = f"{s3}/promise"
    _copy(f"{url}/{NAMES[0]}", f"{BUCKET}/promise/{NAMES[0]}")  # one run is enough
    fs, key = _fs(), f"{BUCKET}/promise/{NAMES[0]}/run.json"
    meta = json.loads(fs.cat_file(key))
    big = 10**15
    fs.pipe(key, json.dumps({**meta, "complete_updates": big, "counts": {
        **meta["counts"], "updates": big, "checkpoints": big, "decisions": big}}).encode())
    result = check_run_folder(f"{copy}/{NAMES[0]}")
    assert result.state == "damaged" and f"updates but run.json counts {big}" in result.detail
    fs.pipe(key, json.dumps({**meta, "complete_updates": big, "counts": {
        **meta["counts"], "updates": big}}).encode())
    result = check_run_folder(f"{copy}/{NAMES[0]}")
    assert result.state == "unreadable" and f"and counts.updates {big}" in result.detail
    fs.rm(key)
    before = _objects(copy)
    with RemoteRuns(copy, staging=tmp_path / "staging") as remote:
        with pytest.raises(RunStoreError, match="holds checkpoints.zarr, decisions.zarr, "
                                                "evaluation.jsonl, replay.zarr and "
                                                "training.jsonl but no run.json"):
            remote.pull(NAMES[:1])
    assert _objects(copy) == before


def test_a_complete_staging_copy_not_yet_pushed_is_pushed_on_resume(s3, tmp_path, monkeypatch):
    """(issue 22, found by the soak) A run killed after its last flush but before that flush's
    push: the remote copy says 'running', the staging copy 'complete'. ``--resume`` has nothing
    to train, and must still push, so the remote run ends complete, equal to the staging one."""
    from agents.core.sweep import Group, run_group

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    url = f"{s3}/ahead"
    config = CrowdQConfig(ensemble_size=2, **TINY)
    group = Group("swingup", config, tuple(SEEDS), url)
    with RemoteRuns(url) as remote:  # the default staging copy, as the CLI uses
        staging = remote.local
        remote.lock(NAMES)
        remote.pull(NAMES)
        flushes = []

        def push_all_but_last(paths):
            flushes.append(paths)
            if json.loads((Path(paths[0]) / "run.json").read_text())["status"] != "complete":
                remote.push(paths)

        _train(staging, on_flush=push_all_but_last)
    assert [r.status for r in open_runs(url)] == ["running", "running"]
    assert [r.status for r in open_runs(staging)] == ["complete", "complete"]
    run_group(group, resume=True)
    assert [r.status for r in open_runs(url)] == ["complete", "complete"]
    _same_runs(open_runs(url), open_runs(staging))
