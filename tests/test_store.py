"""The run store's writer on tiny real stores: learner-declared arrays, checkpoint_every,
decision records, torn flushes, exact resume (format 2 and format 1), the one-run RunWriter."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr
import zarr

import agents.core.groupwriter as groupwriter
from agents.core.format import FORMAT, check_meta
from agents.core.integrity import check_run
from agents.core.layout import CHECKPOINTS, REPLAY, ArraySpec, StoreSpec, replay_spec
from agents.core.store import RunGroupWriter, RunStoreError, RunWriter, lock_runs, read_run_json

R, M, S, P = 2, 3, 4, 5  # runs, members, state variables, probe states
TASK = {"id": "toy", "env_id": None, "settings": {"version": 1},
        "state": [{"name": f"s{i}", "units": "", "wrap": None} for i in range(S)],
        "grid": {"s0": [-1.0, 1.0, 8], "s1": [-1.0, 1.0, 8]}, "fixed": {"s2": 0.0, "s3": 0.0},
        "reference_state": None, "start_state": [0.0] * S,
        "evaluation": {"steps": 10, "solved_threshold": 1.0}}
ACTIONS = {"kind": "discrete", "values": [-1.0, 0.0, 1.0]}
PROBES = np.linspace(-1, 1, P * S, dtype=np.float32).reshape(P, S)


def trunk_and_heads() -> dict[str, ArraySpec]:
    """A shared trunk (no member dim) and one head per member."""
    return {"trunk": ArraySpec(("update", "input", "hidden"), (S, 6), long_name="shared trunk"),
            "head": ArraySpec(("update", "member", "hidden", "output"), (M, 6, 1))}


def stores(arrays: dict[str, ArraySpec], decisions: bool = False) -> dict[str, StoreSpec]:
    out = {"checkpoints.zarr": StoreSpec("checkpoints", arrays, 4), "replay.zarr": replay_spec(S)}
    if decisions:
        greedy = ArraySpec(("update", "member", "probe"), (M, P), "int8")
        out["decisions.zarr"] = StoreSpec("decisions", {"greedy": greedy}, 4,
                                          fixed={"probe_state": PROBES})
    return out


def metas(parameters: list[str]) -> list[dict]:
    return [{"format": FORMAT, "format_version": 2, "algorithm": "toy", "task": TASK,
             "action_space": ACTIONS, "seed": s, "ensemble_size": M, "config": {"lr": 0.1},
             "decision_model": {"kind": "mlp", "parameters": parameters},
             "group": {"seeds": list(range(R))}} for s in range(R)]


def arrays_at(update: int, specs: dict[str, ArraySpec]) -> dict[str, torch.Tensor]:
    """Deterministic arrays of one update (every run differs)."""
    g = torch.Generator().manual_seed(update)
    return {n: torch.randn(R, *s.shape, generator=g) for n, s in specs.items()}


def decisions_at(update: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1000 + update)
    return {"greedy": torch.randint(0, 3, (R, M, P), generator=g).to(torch.int8)}


def write(writer: RunGroupWriter, updates: range, specs, flush_after=(), decisions=False,
          every: int = 1, sparse: bool = False) -> None:
    """Updates ``updates`` (one transition each), flushing after those in ``flush_after``."""
    for u in updates:
        keep = u % every == 0 or u in flush_after
        writer.add_update(arrays_at(u, specs) if keep or not sparse else None, step=10 * u,
                          episode=u // 2, replay=u % 2, decisions=decisions_at(u) if decisions
                          else None)
        state = torch.full((R, 1, S), float(u))
        writer.add_transitions({"state": state, "action": state[..., 0], "reward": -state[..., 0],
                                "next_state": state + 1})
        writer.add_training([{"episode": u}] * R)
        if u in flush_after:
            writer.flush([{"step": 10 * u}] * R)


def create(root: Path, specs, decisions=False, every=1) -> tuple[RunGroupWriter, list[Path]]:
    paths = [root / f"toy-s{s}" for s in range(R)]
    writer = RunGroupWriter.create(root, [p.name for p in paths], metas(list(specs)),
                                   stores(specs, decisions), force=True, checkpoint_every=every)
    return writer, paths


def test_learner_declared_arrays_with_and_without_a_member_dim(tmp_path):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs)
        write(writer, range(5), specs, flush_after=(4,))
        writer.finish("complete")
    meta = read_run_json(paths[1])
    declared = meta["stores"]["checkpoints.zarr"]["arrays"]
    assert declared["trunk"] == {"dims": ["update", "input", "hidden"], "dtype": "float32"}
    assert declared["head"]["dims"] == ["update", "member", "hidden", "output"]
    assert set(declared) == {"trunk", "head", "update", "step", "episode", "replay"}
    ds = xr.open_zarr(paths[1] / "checkpoints.zarr")
    assert ds["trunk"].dims == ("update", "input", "hidden") and ds.sizes["member"] == M
    assert ds["trunk"].attrs["long_name"] == "shared trunk"
    for u in range(5):
        np.testing.assert_array_equal(ds["trunk"].values[u], arrays_at(u, specs)["trunk"][1])
        np.testing.assert_array_equal(ds["head"].values[u], arrays_at(u, specs)["head"][1])
    assert ds["step"].values.tolist() == [0, 10, 20, 30, 40]
    assert check_run(paths[1], meta) == []


def test_checkpoint_every_keeps_multiples_and_the_last_update_before_each_flush(tmp_path):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs, every=3)
        write(writer, range(11), specs, flush_after=(4, 10), every=3, sparse=True)
    meta = read_run_json(paths[0])
    assert meta["checkpoint_every"] == 3
    assert meta["counts"]["updates"] == meta["complete_updates"] == 11
    kept = [0, 3, 4, 6, 9, 10]
    assert meta["counts"]["checkpoints"] == len(kept)
    group = zarr.open_group(paths[0] / "checkpoints.zarr", mode="r")
    assert group["update"][:].tolist() == kept
    assert group["step"][:].tolist() == [10 * u for u in kept]
    for row, u in enumerate(kept):
        np.testing.assert_array_equal(group["head"][row], arrays_at(u, specs)["head"][0])
    assert check_run(paths[0], meta) == []


def test_the_last_update_before_a_flush_must_carry_its_arrays(tmp_path):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs, every=3)
        writer.add_update(arrays_at(0, specs), step=0, episode=0, replay=0)
        writer.add_update(None, step=1, episode=0, replay=1)
        with pytest.raises(RunStoreError, match="last before a flush"):
            writer.flush(None)
    assert read_run_json(paths[0])["counts"]["flushes"] == 0
    with pytest.raises(ValueError, match="shape"):
        writer.add_update({"trunk": torch.zeros(R, 1), "head": torch.zeros(R, M, 6, 1)},
                          step=0, episode=0, replay=0)


def test_decision_records_rows_and_probe_states(tmp_path):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs, decisions=True, every=2)
        write(writer, range(5), specs, flush_after=(2, 4), decisions=True, every=2)
    meta = read_run_json(paths[1])
    assert meta["counts"]["decisions"] == 5 and meta["counts"]["checkpoints"] == 3
    assert meta["decision_records"]["store"] == "decisions.zarr"
    assert meta["stores"]["decisions.zarr"]["arrays"]["probe_state"]["dims"] == ["probe",
                                                                                 "variable"]
    ds = xr.open_zarr(paths[1] / "decisions.zarr")
    assert ds["greedy"].dtype == np.int8 and ds["greedy"].dims == ("update", "member", "probe")
    assert ds["update"].values.tolist() == [0, 1, 2, 3, 4]
    assert ds["step"].values.tolist() == [0, 10, 20, 30, 40]
    for u in range(5):
        np.testing.assert_array_equal(ds["greedy"].values[u], decisions_at(u)["greedy"][1])
    np.testing.assert_array_equal(ds["probe_state"].values, PROBES)
    assert check_run(paths[1], meta) == []


def test_check_run_finds_a_deleted_chunk_of_decisions(tmp_path):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs, decisions=True)
        write(writer, range(6), specs, flush_after=(5,), decisions=True)
    meta = read_run_json(paths[0])
    (paths[0] / "decisions.zarr" / "greedy" / "c" / "1" / "0" / "0").unlink()
    damage = check_run(paths[0], meta, decode=False)
    assert len(damage) == 1 and "decisions.zarr/greedy/c/1/0/0" in str(damage[0])
    assert "missing" in damage[0].problem
    shutil.rmtree(paths[1] / "decisions.zarr" / "probe_state")
    assert "probe_state" in str(check_run(paths[1], read_run_json(paths[1]))[0])


def test_a_flush_killed_before_run_json_leaves_the_previous_flush(tmp_path, monkeypatch):
    specs = trunk_and_heads()
    with lock_runs([tmp_path / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(tmp_path, specs, decisions=True)
        write(writer, range(3), specs, flush_after=(2,), decisions=True)
        before = read_run_json(paths[0])

        def killed(path, obj):
            raise SystemExit("killed between the data and run.json")

        monkeypatch.setattr(groupwriter, "write_json_atomic", killed)
        with pytest.raises(SystemExit):
            write(writer, range(3, 6), specs, flush_after=(5,), decisions=True)
        monkeypatch.undo()
    meta = read_run_json(paths[0])
    assert meta["counts"] == before["counts"]
    assert zarr.open_group(paths[0] / "checkpoints.zarr", mode="r")["head"].shape[0] == 6
    ds = xr.open_zarr(paths[0] / "checkpoints.zarr").isel(update=slice(0, 3))  # as counted
    for u in range(3):
        np.testing.assert_array_equal(ds["head"].values[u], arrays_at(u, specs)["head"][0])
    assert check_run(paths[0], meta) == []
    with lock_runs(paths):
        resumed = RunGroupWriter.open_for_resume(paths)
    assert zarr.open_group(paths[0] / "decisions.zarr", mode="r")["greedy"].shape[0] == 3
    np.testing.assert_array_equal(resumed.last_checkpoint()["head"], arrays_at(2, specs)["head"])


def test_resume_of_a_format_2_group_is_bit_identical(tmp_path):
    specs = trunk_and_heads()
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    with lock_runs([straight / f"toy-s{s}" for s in range(R)]):
        writer, _ = create(straight, specs, decisions=True, every=2)
        write(writer, range(9), specs, flush_after=(3, 6, 8), decisions=True, every=2)
    with lock_runs([resumed / f"toy-s{s}" for s in range(R)]):
        writer, paths = create(resumed, specs, decisions=True, every=2)
        write(writer, range(5), specs, flush_after=(3,), decisions=True, every=2)  # 4 is lost
        writer = RunGroupWriter.open_for_resume(paths)
        last = writer.last_checkpoint()
        assert set(last) == {"trunk", "head"}
        np.testing.assert_array_equal(last["trunk"], arrays_at(3, specs)["trunk"])
        assert writer.transitions()["state"].shape == (R, 4, S)
        write(writer, range(4, 9), specs, flush_after=(6, 8), decisions=True, every=2)
    for s in range(R):
        a, b = straight / f"toy-s{s}", resumed / f"toy-s{s}"
        assert read_run_json(a)["counts"] | {"flushes": 0} == \
            read_run_json(b)["counts"] | {"flushes": 0}
        for name in ("checkpoints.zarr", "replay.zarr", "decisions.zarr"):
            ga, gb = zarr.open_group(a / name, mode="r"), zarr.open_group(b / name, mode="r")
            assert sorted(ga.array_keys()) == sorted(gb.array_keys())
            for array in ga.array_keys():
                np.testing.assert_array_equal(ga[array][:], gb[array][:], err_msg=array)
        assert (a / "training.jsonl").read_bytes() == (b / "training.jsonl").read_bytes()


def test_a_format_1_run_resumes_and_is_written_back_as_format_2(tmp_path):
    shapes = [(M, 5, 20), (M, 20), (M, 20, 1), (M, 1)]
    names = ["w0", "b0", "w1", "b1"]
    specs = {n: ArraySpec(("update", *(f"d{i}" for i in range(len(s)))), s)  # arrays_at's
             for n, s in zip(names, shapes)}
    paths = [tmp_path / f"swingup-crowdq-e{M}-s{s}" for s in range(R)]
    with lock_runs(paths):
        v1_dims = [("input", "hidden0"), ("hidden0",), ("hidden0", "output"), ("output",)]
        v1 = {CHECKPOINTS: StoreSpec("checkpoints", {
                  n: ArraySpec(("update", "member", *d), s)
                  for n, d, s in zip(names, v1_dims, shapes)}, 50),
              REPLAY: replay_spec(S)}  # the v1 layout
        writer = RunGroupWriter.create(tmp_path, [p.name for p in paths], metas(names), v1,
                                       force=True)
        write(writer, range(3), specs, flush_after=(2,))
    for path in paths:  # what version 1 wrote into run.json
        meta = json.loads((path / "run.json").read_text())
        for key in ("stores", "checkpoint_every", "decision_records", "action_space",
                    "decision_model"):
            meta.pop(key)
        meta.update(format_version=1, task="swingup",
                    network={"kind": "mlp", "layers": [[5, 20], [20, 1]], "activation": "tanh",
                             "parameter_names": names, "actions": [-1.0, 0.0, 1.0]})
        meta["config"]["physics"] = {"restitution": 0.5}
        for counts in (meta["counts"], meta["previous"]["counts"]):
            counts.pop("checkpoints")
        (path / "run.json").write_text(json.dumps(meta))
        assert check_run(path, read_run_json(path)) == []
    with lock_runs(paths):
        writer = RunGroupWriter.open_for_resume(paths)
        np.testing.assert_array_equal(writer.last_checkpoint()["w1"], arrays_at(2, specs)["w1"])
        write(writer, range(3, 5), specs, flush_after=(4,))
    meta = read_run_json(paths[0])
    assert meta["format_version"] == 2 and "network" not in meta
    assert meta["task"]["settings"]["restitution"] == 0.5
    assert meta["counts"]["checkpoints"] == meta["counts"]["updates"] == 5
    assert check_run(paths[0], meta) == []
    group = zarr.open_group(paths[0] / "checkpoints.zarr", mode="r")
    assert group["update"][:].tolist() == list(range(5))


def test_run_writer_round_trip_of_a_tiny_torch_mlp(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(S + 1, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    optimiser = torch.optim.SGD(net.parameters(), lr=0.1)
    names = ["w0", "b0", "w1", "b1"]
    arrays = {"w0": ArraySpec(("update", "member", "input", "hidden0"), (1, S + 1, 8)),
              "b0": ArraySpec(("update", "member", "hidden0"), (1, 8)),
              "w1": ArraySpec(("update", "member", "hidden0", "output"), (1, 8, 1)),
              "b1": ArraySpec(("update", "member", "output"), (1, 1))}

    def weights():  # [fan_in, fan_out] per the format, one member
        w0, b0, w1, b1 = (p.detach().clone() for p in net.parameters())
        return {"w0": w0.T[None], "b0": b0[None], "w1": w1.T[None], "b1": b1[None]}

    written = []
    path = tmp_path / "mine-s0"
    with RunWriter.create(path, task=TASK, action_space=ACTIONS,
                          decision_model={"kind": "mlp", "layers": [[S + 1, 8], [8, 1]],
                                          "activation": "tanh"},
                          arrays=arrays, algorithm="mine", seed=0, ensemble_size=1,
                          config={"lr": 0.1}, state_dim=S, probe_states=PROBES) as run:
        assert (path / ".lock").exists()
        for update in range(5):
            if update:
                loss = net(torch.randn(16, S + 1)).pow(2).mean()
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
            written.append(weights())
            run.add_update(written[-1], step=update,
                           decisions={"greedy": np.full((1, P), update % 3, np.int8)})
            run.add_transition(np.full(S, update, np.float32), 1.0, 0.5,
                               np.full(S, update + 1, np.float32))
        run.add_evaluation(step=4, ret=2.5, solved=True)
        run.add_training({"episode": 1, "step": 4})
    assert not (path / ".lock").exists()
    meta = read_run_json(path)
    assert meta["status"] == "complete" and meta["complete_updates"] == 5
    assert meta["decision_model"]["parameters"] == names
    assert check_meta(meta, "run.json") is meta and check_run(path, meta) == []
    group = zarr.open_group(path / "checkpoints.zarr", mode="r")
    for update, values in enumerate(written):
        for name in names:
            np.testing.assert_array_equal(group[name][update], values[name].numpy())
    assert group["update"][:].tolist() == list(range(5))
    replay = zarr.open_group(path / "replay.zarr", mode="r")
    assert replay["state"][:, 0].tolist() == [0, 1, 2, 3, 4] and replay["action"].shape == (5,)
    assert zarr.open_group(path / "decisions.zarr", mode="r")["greedy"][:, 0, 0].tolist() == \
        [0, 1, 2, 0, 1]
    evaluation = json.loads((path / "evaluation.jsonl").read_text())
    assert evaluation["update"] == 4 and evaluation["solved"] is True


def test_run_writer_marks_a_failed_run_and_keeps_what_was_flushed(tmp_path):
    arrays = {"w": ArraySpec(("update", "member", "input"), (1, 3))}
    path = tmp_path / "mine-s1"
    kwargs = dict(task=TASK, action_space=ACTIONS, decision_model={"kind": "linear"},
                  arrays=arrays, algorithm="mine", seed=1, ensemble_size=1, config={},
                  state_dim=S)
    with pytest.raises(RuntimeError, match="agent crashed"):
        with RunWriter.create(path, **kwargs) as run:
            run.add_update({"w": np.ones((1, 3))}, step=0)
            run.flush()
            run.add_update({"w": np.zeros((1, 3))}, step=1)
            raise RuntimeError("agent crashed")
    meta = read_run_json(path)
    assert meta["status"] == "failed" and "agent crashed" in meta["error"]
    assert meta["complete_updates"] == 1 and check_run(path, meta) == []
    with pytest.raises(RunStoreError, match="--force"):
        RunWriter.create(path, **kwargs)
    RunWriter.create(path, **kwargs, force=True).close()
    assert read_run_json(path)["complete_updates"] == 0
