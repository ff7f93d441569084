"""The resume promise for every run kind (swing-up, pixels, DDPG): a folder with recorded work
but no run.json is never trained over without --force; ``--resume`` of any run, complete or
not, runs the full integrity check before it writes anything and refuses a damaged run in one
line, changing nothing (run.json included); ``volatility check`` cross-checks the counts.

Each kind is trained once per module (tiny settings, through the CLI) and copied per case.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from agents.algorithms.crowddqn import CrowdDQNConfig
from agents.algorithms.crowdq import CrowdQConfig
from agents.core.driver import train_pixels, train_swingup
from agents.core.store import RunStoreError
from volatility.cli.main import main

torch.set_num_threads(1)

SWINGUP = CrowdQConfig(ensemble_size=2, total_steps=400, steps_per_episode=200,
                      replays_per_episode=1, batch_size=32, scg_iterations=1,
                      evaluation_steps=50)
PIXELS = CrowdDQNConfig(ensemble_size=2, total_steps=40, steps_per_episode=40,
                        replays_per_episode=1, adam_steps=1, batch_size=4, evaluation_every=1,
                        evaluation_steps=20, checkpoint_every=2)
DDPG = ["train", "ddpg", "--preset", "paper", "--env", "Pendulum-v1", "--ensemble-size", "2",
        "--seeds", "0", "--warmup-steps", "100", "--probe-size", "8", "--updates-per-episode", "3",
        "--batch-size", "8", "--checkpoint-every", "3", "--evaluation-every", "2",
        "--evaluation-steps", "30", "--exploration-cap", "50", "--flush-every", "1", "--threads",
        "1", "--no-progress"]
"""The DDPG run is trained and resumed through the command line (``volatility train``), the
others through the driver (the command line has no option for their evaluation length)."""
KINDS = {"swingup": "swingup-crowdq-e2-s0", "pixels": "swingup-pixels-crowddqn-e2-s0",
         "ddpg": "pendulum-v1-ddpg-e2-s0"}
"""Each kind's run folder name."""
STEPS = {"swingup": 400, "pixels": 40, "ddpg": 200}


def attempt(kind: str, out: Path, capsys, *, steps: int | None = None, **options) -> str | None:
    """Train ``kind`` into ``out`` (``resume=``, ``force=``); ``None`` when it succeeds, else
    its one-line refusal (asserted: exit status 2 and no traceback on the command line)."""
    steps = STEPS[kind] if steps is None else steps
    if kind == "ddpg":
        flags = [f"--{k}" for k, v in options.items() if v]
        capsys.readouterr()
        code = main([*DDPG, "--steps", str(steps), "--out", str(out), *flags])
        err = capsys.readouterr().err.strip()
        if code == 0:
            return None
        assert code == 2 and "Traceback" not in err, (code, err)
    else:
        trainer, config = ((train_swingup, SWINGUP) if kind == "swingup" else
                           (train_pixels, PIXELS))
        try:
            trainer(dataclasses.replace(config, total_steps=steps), [0], out, threads=1,
                    flush_every=1, **options)
            return None
        except RunStoreError as error:
            err = str(error)
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    """One complete tiny run of each kind: ``kind -> its folder of runs``."""
    root = tmp_path_factory.mktemp("promise")
    out = {}
    for kind in KINDS:
        out[kind] = root / kind
        if kind == "ddpg":
            assert main([*DDPG, "--steps", str(STEPS[kind]), "--out", str(out[kind])]) == 0
        else:
            trainer, config = ((train_swingup, SWINGUP) if kind == "swingup" else
                               (train_pixels, PIXELS))
            trainer(config, [0], out[kind], threads=1, flush_every=1)
    return out


def copy_of(trained: dict[str, Path], kind: str, tmp_path: Path) -> tuple[Path, Path]:
    """``(folder of runs, the run)``: a fresh copy of ``kind``'s trained run."""
    out = tmp_path / kind
    shutil.copytree(trained[kind], out)
    return out, out / KINDS[kind]


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path below ``root`` with its bytes (folders: ``None``)."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def refused(kind: str, out: Path, capsys, *words: str, **options) -> str:
    """Assert that training ``kind`` into ``out`` is refused in one line holding ``words``."""
    err = attempt(kind, out, capsys, **options)
    assert err is not None, "trained"
    for word in words:
        assert word in err, err
    return err


def edit_meta(run: Path, change) -> None:
    meta = json.loads((run / "run.json").read_text())
    change(meta)
    (run / "run.json").write_text(json.dumps(meta))


def first_chunk(run: Path, store: str, array: str) -> Path:
    return sorted(p for p in (run / store / array / "c").rglob("*") if p.is_file())[0]


# --- 2. nothing overwritten that could be someone's work -------------------------------------


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("mode", ["--resume", "plain"])
def test_arrays_without_run_json_are_never_trained_over(trained, tmp_path, capsys, kind, mode):
    out, run = copy_of(trained, kind, tmp_path)
    (run / "run.json").unlink()
    before = snapshot(out)
    err = refused(kind, out, capsys, "but no run.json", "checkpoints.zarr", "training.jsonl",
                  "restore its run.json", "--force", resume=mode == "--resume")
    assert str(run) in err
    assert snapshot(out) == before


def test_force_replaces_arrays_without_run_json(trained, tmp_path, capsys):
    out, run = copy_of(trained, "swingup", tmp_path)
    (run / "run.json").unlink()
    assert attempt("swingup", out, capsys, force=True) is None
    assert json.loads((run / "run.json").read_text())["status"] == "complete"


def test_a_creation_killed_before_its_run_json_holds_no_work_and_starts_again(trained,
                                                                             tmp_path, capsys):
    """Empty stores (their fixed probe_state written), empty records, a stale lock file and
    run.json's temporary file: what a kill mid-creation leaves; nobody's work."""
    from agents.core.rundir import kept_parts, orphan_error

    _, folder = copy_of(trained, "ddpg", tmp_path)
    (folder / "run.json").rename(folder / ".run.json.tmp")
    for store in ("checkpoints.zarr", "replay.zarr", "decisions.zarr"):
        for chunks in list((folder / store).rglob("c")):
            if chunks.parent.name != "probe_state":
                shutil.rmtree(chunks)
        for meta in (folder / store).rglob("zarr.json"):
            text = json.loads(meta.read_text())
            if text.get("node_type") == "array" and meta.parent.name != "probe_state":
                text["shape"][0] = 0
                meta.write_text(json.dumps(text))
    for records in ("training.jsonl", "evaluation.jsonl"):
        (folder / records).write_bytes(b"")
    (folder / ".lock").write_text("12345 a writer killed long ago")
    assert kept_parts(folder) == [] and orphan_error(folder) is None
    (folder / "evaluation.jsonl").write_bytes(b"{}\n")  # one record is somebody's work
    assert kept_parts(folder) == ["evaluation.jsonl"]
    fresh = tmp_path / "fresh" / KINDS["swingup"]  # and a bare start trains
    (fresh / "replay.zarr").mkdir(parents=True)
    (fresh / "training.jsonl").touch()
    assert attempt("swingup", fresh.parent, capsys) is None


def test_the_python_writer_refuses_arrays_without_run_json_too(trained, tmp_path):
    from agents.core.store import ArraySpec, RunWriter

    _, run = copy_of(trained, "swingup", tmp_path)
    (run / "run.json").unlink()
    before = snapshot(run)
    with pytest.raises(RunStoreError, match="holds checkpoints.zarr, evaluation.jsonl, "
                                            "replay.zarr and training.jsonl but no run.json"):
        RunWriter.create(run, task={"id": "swingup"}, action_space={}, decision_model={},
                         arrays={"w": ArraySpec(("update", "x"), (3,))}, algorithm="mine",
                         seed=0, ensemble_size=1, config={}, state_dim=4)
    assert snapshot(run) == before


# --- 3. the full check before any resume, complete or not ------------------------------------


def _delete_chunk(run):
    first_chunk(run, "replay.zarr", "state").unlink()


def _truncate_chunk(run):
    chunk = first_chunk(run, "checkpoints.zarr", "step")
    chunk.write_bytes(chunk.read_bytes()[:-3])


def _garble_chunk(run):
    chunk = first_chunk(run, "replay.zarr", "reward")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))


def _delete_array_metadata(run):
    (run / "replay.zarr" / "reward" / "zarr.json").unlink()


def _truncate_records(run):
    path = run / "training.jsonl"
    path.write_bytes(path.read_bytes()[:-10])


def _records_beyond_file(run):
    def change(meta):
        meta["counts"]["episodes"] += 3
    edit_meta(run, change)


def _ensemble_size(run):
    edit_meta(run, lambda meta: meta.update(ensemble_size=3))


def _decision_model_kind(run):
    edit_meta(run, lambda meta: meta["decision_model"].update(kind="linear"))


def _decision_model_layers(run):
    """(found by the fuzz harness) one layer of the decision model's description deleted:
    check calls the run unreadable, and a resume must not go on writing it."""
    def drop_a_layer(meta):
        model = meta["decision_model"]
        for part in (model.get("critic"), model.get("network"), model):
            for name in ("layers", "dense"):
                if isinstance(part, dict) and part.get(name):
                    del part[name][0]
                    return
        raise AssertionError(f"no layers in {model}")
    edit_meta(run, drop_a_layer)


DAMAGE = {"deleted chunk": (_delete_chunk, "chunk file is missing"),
          "truncated chunk": (_truncate_chunk, "cannot be decoded"),
          "garbled chunk": (_garble_chunk, "cannot be decoded"),
          "deleted array metadata": (_delete_array_metadata, "reward"),
          "truncated records": (_truncate_records, "training.jsonl"),
          "records beyond the file": (_records_beyond_file, "records but run.json counts"),
          "ensemble size": (_ensemble_size, "ensemble_size 3"),
          "decision-model kind": (_decision_model_kind, "decision_model.kind 'linear'"),
          "decision-model layers": (_decision_model_layers, "decision_model")}


@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("kind", list(KINDS))
def test_resume_of_a_damaged_complete_run_is_refused_changing_nothing(trained, tmp_path,
                                                                     capsys, kind, damage):
    out, run = copy_of(trained, kind, tmp_path)
    spoil, word = DAMAGE[damage]
    spoil(run)
    before = snapshot(out)
    refused(kind, out, capsys, word, resume=True)
    assert snapshot(out) == before


def _inflate_updates(meta, by=10**15):
    meta["counts"]["updates"] += by
    meta["complete_updates"] += by


@pytest.mark.parametrize("kind", list(KINDS))
def test_a_refused_extension_leaves_run_json_byte_identical(trained, tmp_path, capsys, kind):
    out, run = copy_of(trained, kind, tmp_path)
    edit_meta(run, lambda meta: _inflate_updates(meta, 1))
    before = snapshot(out)
    refused(kind, out, capsys, "counts.updates", resume=True, steps=2 * STEPS[kind])
    assert snapshot(out) == before
    capsys.readouterr()
    assert main(["check", str(out), "--no-progress"]) == 1
    assert "1 run: 0 complete, 0 resumable" in capsys.readouterr().out


@pytest.mark.parametrize("kind", ["swingup", "ddpg"])
def test_an_extension_the_learner_cannot_restore_writes_nothing(trained, tmp_path, capsys,
                                                               kind):
    """A resume state that passes the format but not the learner: refused before any write."""
    out, run = copy_of(trained, kind, tmp_path)
    edit_meta(run, lambda meta: meta["resume"].pop("step"))
    before = snapshot(out)
    refused(kind, out, capsys, "cannot be resumed exactly", resume=True, steps=2 * STEPS[kind])
    assert snapshot(out) == before


# --- 5. check cross-checks the counts of every kind ------------------------------------------


@pytest.mark.parametrize("kind", list(KINDS))
def test_check_finds_counts_beyond_the_stores_of_every_kind(trained, tmp_path, capsys, kind):
    from volatility.data.check import check_run_folder

    out, run = copy_of(trained, kind, tmp_path)
    edit_meta(run, _inflate_updates)
    result = check_run_folder(run)  # run.json's counts contradict each other: one wording
    assert result.state == "unreadable" and "and counts.updates 10000000000000" in \
        result.detail, str(result)
    before = snapshot(out)
    refused(kind, out, capsys, "and counts.updates 10000000000000", resume=True)
    assert snapshot(out) == before


@pytest.mark.parametrize("kind", ["pixels", "ddpg"])
def test_check_finds_updates_beyond_the_decision_records(trained, tmp_path, capsys, kind):
    from volatility.data.check import check_run_folder

    out, run = copy_of(trained, kind, tmp_path)
    edit_meta(run, lambda meta: _inflate_updates(meta, 1))  # the checkpoints still fit
    result = check_run_folder(run)
    assert not result.ok and "decision_records.every is 1 but counts.decisions is" in \
        result.detail and "they must agree" in result.detail, str(result)


def _consistent_counts(meta, updates=10**15):
    """Counts of ``updates`` updates that agree with each other (only the stores lack them)."""
    counts = meta["counts"]
    counts["updates"] = meta["complete_updates"] = updates
    counts["checkpoints"] = -(-updates // meta["checkpoint_every"])
    if "decisions" in counts:
        counts["decisions"] = updates


@pytest.mark.parametrize("kind", list(KINDS))
def test_check_names_counts_beyond_each_store_alike_for_every_kind(trained, tmp_path, capsys,
                                                                   kind):
    from volatility.data.check import check_run_folder

    out, run = copy_of(trained, kind, tmp_path)
    edit_meta(run, _consistent_counts)
    result = check_run_folder(run)
    assert result.state == "damaged", str(result)
    stores = {"checkpoints.zarr"} | ({"decisions.zarr"} if kind != "swingup" else set())
    found = {str(d.path.relative_to(run)).split("/")[0] for d in result.damage}
    assert stores <= found, result.lines()
    for damage in result.damage:
        assert "updates but run.json counts " in damage.problem, result.lines()
    before = snapshot(out)
    refused(kind, out, capsys, "updates but run.json counts ", resume=True)
    assert snapshot(out) == before
    edit_meta(run, lambda meta: meta["counts"].update(transitions=10**15))
    assert "transitions but run.json counts 1000000000000000" in \
        "".join(check_run_folder(run).lines())


@pytest.mark.parametrize("key", ["training_bytes", "evaluation_bytes"])
def test_check_finds_record_bytes_beyond_the_file(trained, tmp_path, key):
    from volatility.data.check import check_run_folder

    _, run = copy_of(trained, "pixels", tmp_path)
    edit_meta(run, lambda meta: meta["counts"].update({key: 10**15}))
    result = check_run_folder(run)
    assert result.state == "damaged" and "but run.json counts 1000000000000000" in result.detail


def test_an_sb3_recording_keeps_the_promise_too(tmp_path):
    """RecordRun never writes over a recording whose run.json is gone (force=True does), and
    check refuses a recording whose counts.updates exceeds its checkpoints."""
    sb3 = pytest.importorskip("stable_baselines3")
    from agents.sb3 import RecordRun, SB3RecordError
    from volatility.data.check import check_run_folder

    model = sb3.DQN("MlpPolicy", "CartPole-v1", learning_starts=10, seed=0)
    first = RecordRun(tmp_path, evaluation_every=0)
    model.learn(30, callback=first)
    meta = json.loads((first.path / "run.json").read_text())
    assert meta["counts"]["updates"] > 1 and check_run_folder(first.path).state == "complete"
    edit_meta(first.path, _inflate_updates)
    result = check_run_folder(first.path)
    assert result.state == "unreadable" and "and counts.updates 10000000000000" in \
        result.detail, str(result)
    (first.path / "run.json").unlink()
    before = snapshot(tmp_path)
    with pytest.raises(SB3RecordError, match="holds checkpoints.zarr.* but no run.json.*"
                                             "force=True") as error:
        model.learn(20, callback=RecordRun(tmp_path, evaluation_every=0))
    assert "\n" not in str(error.value) and snapshot(tmp_path) == before
    model.learn(20, callback=RecordRun(tmp_path, evaluation_every=0, force=True))
    assert check_run_folder(first.path).state == "complete"
