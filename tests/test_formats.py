"""Run format versions 1 and 2: the check, the upgrade of v1 to v2, reading both, migrating.

Runs are written by hand with zarr and json (``write_run``), as another program would, from
``docs/run-format.md`` alone; ``tests/test_decision_models.py`` uses the same writer.
"""

import copy
import hashlib
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import zarr

import volatility as vol
from agents.core.format import KNOWN_VERSIONS, MetaError, check_meta, upgrade_meta

SCALES = (2.2, 6.0, math.pi, 14.0, 1.0)
NAMES = ("x", "x_dot", "theta", "theta_dot")
PHYSICS = {"gravity": 10.0, "restitution": 0.5}


def q_numpy(params, states, actions):
    """Q ``[U, M, A, P]`` (float64) of one-hidden-layer action-input tanh nets, by hand."""
    w0, b0, w1, b1 = (np.asarray(p, dtype=np.float64) for p in params)
    scaled = np.asarray(states, dtype=np.float64) / np.array(SCALES[:4])
    out = []
    for a in actions:
        x = np.concatenate([scaled, np.full((len(scaled), 1), a / SCALES[4])], axis=1)
        h = np.tanh(np.einsum("pi,umih->umph", x, w0) + b0[:, :, None, :])
        out.append(np.einsum("umph,umho->ump", h, w1) + b1[:, :, None, 0])
    return np.stack(out, axis=2)


def _array(group, name, data, dims, chunk):
    group.create_array(name, data=data, chunks=(chunk, *data.shape[1:]),
                       config={"write_empty_chunks": True}, dimension_names=list(dims),
                       attributes={"coordinates": "step episode replay"}
                       if dims[0] == "update" and name not in ("update", "step") else {})


def _consolidate(store):
    with warnings.catch_warnings():  # zarr 3: consolidated metadata is not in its v3 spec yet
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(store)


def write_run(path: Path, *, version=2, updates=12, members=3, hidden=6, actions=(-1.0, 0.0, 1.0),
              seed=0, checkpoint_every=1, probe=None, records=("greedy",), kind="mlp",
              task=None, drift=0.3) -> Path:
    """A run directory written with zarr and json only (format ``version``).

    ``probe`` (``[P, 4]`` states) adds decision records (``records``: greedy, and q) computed
    here in float64; ``checkpoint_every`` k keeps the weights of updates 0, k, 2k, ... and the
    last. Weights drift by a random walk of scale ``drift`` so decisions change.
    """
    path.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    shapes = [(5, hidden), (hidden,), (hidden, 1), (1,)]
    dims = [["input", "hidden0"], ["hidden0"], ["hidden0", "output"], ["output"]]
    params = [(rng.normal(0, 0.7, size=(1, members, *s))
               + np.cumsum(rng.normal(0, drift, size=(updates, members, *s)), axis=0)
               ).astype(np.float32) for s in shapes]
    kept = np.arange(0, updates, checkpoint_every)
    if kept[-1] != updates - 1:
        kept = np.append(kept, updates - 1)
    steps = np.arange(updates, dtype=np.int64) * 100
    ckpt = zarr.open_group(path / "checkpoints.zarr", mode="w", zarr_format=3)
    names = ["w0", "b0", "w1", "b1"]
    for name, p, d in zip(names, params, dims):
        _array(ckpt, name, p[kept], ["update", "member", *d], 50)
    for name, values in (("update", kept), ("step", steps[kept]), ("episode", steps[kept] // 200),
                         ("replay", kept % 2)):
        _array(ckpt, name, values.astype(np.int64), ["update"], 1000)
    _consolidate(path / "checkpoints.zarr")
    replay = zarr.open_group(path / "replay.zarr", mode="w", zarr_format=3)
    states = rng.normal(size=(40, 4)).astype(np.float32)
    for name, data in (("state", states), ("action", np.zeros(40, np.float32)),
                       ("reward", np.zeros(40, np.float32)), ("next_state", states)):
        _array(replay, name, data, ["transition", "variable"][:data.ndim], 10_000)
    _consolidate(path / "replay.zarr")
    (path / "evaluation.jsonl").write_text("")
    counts = {"updates": updates, "transitions": 40, "episodes": 0, "evaluations": 0,
              "training_bytes": 0, "evaluation_bytes": 0, "flushes": 1}
    inputs = [{"name": n, "scale": s} for n, s in zip((*NAMES, "action"), SCALES)]
    config = {"solved_threshold": 1800.0, "ensemble_size": members, "evaluation_steps": 2000}
    meta = {"format": "crowd-volatility-run", "format_version": version, "algorithm": "handmade",
            "seed": seed, "ensemble_size": members, "status": "complete",
            "complete_updates": updates, "counts": counts}
    if version == 1:
        meta.update(task="swingup", config={**config, "physics": dict(PHYSICS)},
                    environment={"id": "CartPoleSwingUp-v0", "physics": dict(PHYSICS),
                                 "state_variables": list(NAMES),
                                 "state_units": ["m", "m/s", "rad", "rad/s"]},
                    network={"kind": kind, "layers": [[5, hidden], [hidden, 1]],
                             "activation": "tanh", "parameter_names": names, "inputs": inputs,
                             "action_input": True, "actions": list(actions), "output": "q"})
        (path / "run.json").write_text(json.dumps(meta))
        return path
    arrays = {n: {"dims": ["update", "member", *d], "dtype": "float32"}
              for n, d in zip(names, dims)}
    arrays.update({n: {"dims": ["update"], "dtype": "int64"}
                   for n in ("update", "step", "episode", "replay")})
    stores = {"checkpoints.zarr": {"rows": "checkpoints", "arrays": arrays},
              "replay.zarr": {"rows": "transitions", "arrays": {
                  n: {"dims": ["transition", "variable"][:1 + (n.endswith("state"))],
                      "dtype": "float32"} for n in ("state", "action", "reward", "next_state")}}}
    counts["checkpoints"] = len(kept)
    default_task = upgrade_meta(json.loads(write_v1_meta()))["task"]
    meta.update(task={**default_task, **(task or {})},
                action_space={"kind": "discrete", "values": list(actions)},
                decision_model={"kind": kind, "layers": [[5, hidden], [hidden, 1]],
                                "activation": "tanh", "parameters": names, "inputs": inputs,
                                "action_input": True, "output": "q"},
                stores=stores, checkpoint_every=checkpoint_every, config=config)
    if probe is not None:
        probe = np.asarray(probe, dtype=np.float32)
        q = q_numpy(params, probe, actions)  # [U, M, A, P]
        group = zarr.open_group(path / "decisions.zarr", mode="w", zarr_format=3)
        _array(group, "update", np.arange(updates, dtype=np.int64), ["update"], 1000)
        _array(group, "step", steps, ["update"], 1000)
        _array(group, "greedy", q.argmax(2).astype(np.int8), ["update", "member", "probe"], 50)
        entry = {"update": {"dims": ["update"], "dtype": "int64"},
                 "step": {"dims": ["update"], "dtype": "int64"},
                 "greedy": {"dims": ["update", "member", "probe"], "dtype": "int8"}}
        if "q" in records:
            _array(group, "q", q.astype(np.float16), ["update", "member", "action", "probe"], 50)
            entry["q"] = {"dims": ["update", "member", "action", "probe"], "dtype": "float16"}
        _array(group, "probe_state", probe, ["probe", "variable"], len(probe))
        entry["probe_state"] = {"dims": ["probe", "variable"], "dtype": "float32"}
        _consolidate(path / "decisions.zarr")
        stores["decisions.zarr"] = {"rows": "decisions", "arrays": entry}
        counts["decisions"] = updates
        meta["decision_records"] = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": list(records)}
    (path / "run.json").write_text(json.dumps(meta))
    return path


def write_v1_meta() -> str:
    """A version-1 run.json of the swing-up, as the v1 writer wrote it (text)."""
    inputs = [{"name": n, "scale": s} for n, s in zip((*NAMES, "action"), SCALES)]
    return json.dumps({
        "format": "crowd-volatility-run", "format_version": 1, "algorithm": "crowdq",
        "task": "swingup", "seed": 3, "ensemble_size": 2, "status": "complete",
        "complete_updates": 5,
        "counts": {"updates": 5, "transitions": 400, "episodes": 2, "evaluations": 2,
                   "training_bytes": 10, "evaluation_bytes": 10, "flushes": 1},
        "config": {"ensemble_size": 2, "evaluation_steps": 50, "solved_threshold": 1800.0,
                   "physics": dict(PHYSICS)},
        "environment": {"id": "CartPoleSwingUp-v0", "physics": dict(PHYSICS),
                        "state_variables": list(NAMES),
                        "state_units": ["m", "m/s", "rad", "rad/s"]},
        "network": {"kind": "mlp", "layers": [[5, 20], [20, 1]], "activation": "tanh",
                    "parameter_names": ["w0", "b0", "w1", "b1"], "inputs": inputs,
                    "action_input": True, "actions": [-1.0, 0.0, 1.0], "output": "q"},
        "previous": {"counts": {"updates": 3, "transitions": 200}, "resume": None},
    })


# --- check_meta and upgrade_meta --------------------------------------------------------------


def test_upgrade_meta_gives_the_v2_shape_of_a_v1_run_json():
    v1 = json.loads(write_v1_meta())
    before = copy.deepcopy(v1)
    v2 = upgrade_meta(check_meta(v1, "run.json"))
    assert v1 == before  # the input is not changed
    assert check_meta(v2, "run.json") is v2 and v2["format_version"] == 2
    assert "environment" not in v2 and "network" not in v2 and "physics" not in v2["config"]
    task = v2["task"]
    assert task["id"] == "swingup" and task["settings"] == {**PHYSICS, "version": 1}
    assert [v["name"] for v in task["state"]] == list(NAMES)
    assert task["state"][2]["wrap"] == [-math.pi, math.pi] and task["state"][1]["units"] == "m/s"
    assert task["grid"] == {"theta": [-math.pi, math.pi, 64], "theta_dot": [-10.0, 10.0, 64]}
    assert task["fixed"] == {"x": 0.0, "x_dot": 0.0} and task["start_state"][2] == math.pi
    assert task["evaluation"] == {"steps": 50, "solved_threshold": 1800.0}
    assert v2["action_space"]["kind"] == "discrete"
    assert v2["action_space"]["values"] == [-1.0, 0.0, 1.0]
    model = v2["decision_model"]
    assert model["kind"] == "mlp" and model["parameters"] == ["w0", "b0", "w1", "b1"]
    assert "actions" not in model and "parameter_names" not in model
    ckpt = v2["stores"]["checkpoints.zarr"]
    assert ckpt["rows"] == "checkpoints"
    assert ckpt["arrays"]["w0"]["dims"] == ["update", "member", "input", "hidden0"]
    assert ckpt["arrays"]["w1"]["dims"] == ["update", "member", "hidden0", "output"]
    assert v2["stores"]["replay.zarr"]["rows"] == "transitions"
    assert v2["checkpoint_every"] == 1 and v2["decision_records"] is None
    assert v2["counts"]["checkpoints"] == v2["counts"]["updates"] == 5
    assert v2["previous"]["counts"]["checkpoints"] == 3
    assert upgrade_meta(v2) is v2  # a v2 run.json is returned unchanged


def test_upgrade_meta_keeps_a_physics_version_the_v1_file_names():
    v1 = json.loads(write_v1_meta())
    v1["config"]["physics"]["version"] = 2
    assert upgrade_meta(v1)["task"]["settings"]["version"] == 2


def test_upgraded_task_is_what_the_swingup_task_writes():
    tasks = pytest.importorskip("agents.tasks.swingup.task")
    from agents.tasks.swingup.physics import SwingUpPhysics

    v2 = upgrade_meta(json.loads(write_v1_meta()))
    task = tasks.SwingUpTask(SwingUpPhysics.from_dict(dict(PHYSICS)), evaluation_steps=50,
                             solved_threshold=1800.0)
    expected = task.to_meta()
    assert {k: v for k, v in v2["task"].items() if k != "settings"} == \
        {k: v for k, v in expected.items() if k != "settings"}
    assert v2["action_space"] == tasks.SWINGUP_ACTION_SPACE


def test_an_unknown_format_version_names_it_and_the_known_ones():
    meta = json.loads(write_v1_meta())
    meta["format_version"] = 3
    with pytest.raises(MetaError) as error:
        check_meta(meta, "runs/a/run.json")
    message = str(error.value)
    assert "\n" not in message and "format version 3" in message
    assert ", ".join(map(str, KNOWN_VERSIONS)) in message
    assert "upgrade crowd-volatility" in message


V2_FAULTS = [
    (("task",), "swingup", "task must be an object"),
    (("decision_model",), {"layers": []}, "decision_model must be an object with a kind"),
    (("checkpoint_every",), 0, "checkpoint_every must be an integer >= 1"),
    (("counts", "checkpoints"), 4, "checkpoint_every is 1 but counts.checkpoints is 4"),
    (("task", "grid"), {"phi": [0, 1, 4]}, "task.grid names 'phi', not a state variable"),
    (("task", "fixed"), "reference", "task.fixed is \"reference\" but"),
    (("action_space", "values"), [], "action_space.values must be a non-empty list"),
    (("stores",), {}, "stores must be an object that declares checkpoints.zarr"),
    (("decision_records",), {"store": "decisions.zarr"}, "whose store is declared in stores"),
]


@pytest.mark.parametrize("keys, value, expected", V2_FAULTS)
def test_check_meta_checks_version_2_field_by_field(keys, value, expected):
    meta = upgrade_meta(json.loads(write_v1_meta()))
    target = meta
    for key in keys[:-1]:
        target = target[key]
    target[keys[-1]] = value
    with pytest.raises(MetaError, match=expected.replace("(", r"\(")) as error:
        check_meta(meta, "run.json")
    assert "\n" not in str(error.value)


def test_decision_records_need_their_count():
    meta = upgrade_meta(json.loads(write_v1_meta()))
    meta["stores"]["decisions.zarr"] = {"rows": "decisions", "arrays": {
        "greedy": {"dims": ["update", "member", "probe"], "dtype": "int8"}}}
    meta["decision_records"] = {"store": "decisions.zarr", "probe": "probe_state", "every": 1,
                                "records": ["greedy"]}
    with pytest.raises(MetaError, match="counts.decisions, which is absent"):
        check_meta(meta, "run.json")
    meta["counts"]["decisions"] = 5
    assert check_meta(meta, "run.json") is meta


# --- reading both versions --------------------------------------------------------------------


def test_v1_and_v2_runs_of_the_same_weights_read_the_same(tmp_path):
    one = vol.open_run(write_run(tmp_path / "v1", version=1))
    two = vol.open_run(write_run(tmp_path / "v2", version=2))
    assert one.format_version == 1 and two.format_version == 2
    assert one.meta["format_version"] == two.meta["format_version"] == 2
    assert one.task == two.task == "swingup" and one.label == "swingup-handmade-e3"
    assert one.action_space["values"] == [-1.0, 0.0, 1.0] == list(two.actions)
    assert one.task_spec.units["theta_dot"] == "rad/s"
    assert one.task_spec.wrap["theta"] == (-math.pi, math.pi)
    assert one.task_spec.settings["version"] == 1
    assert one.decision_model.kind == two.decision_model.kind == "mlp"
    assert one.network_spec is one.decision_model  # the old name still works
    grid = vol.StateGrid({"theta": (-3, 3, 5), "theta_dot": (-8, 8, 4)},
                         state_variables=one.state_variables)
    np.testing.assert_array_equal(vol.q_values(one, grid).values, vol.q_values(two, grid).values)
    np.testing.assert_array_equal(one.network(4)(grid.states()), two.network(4)(grid.states()))


def test_grid_defaults_come_from_the_runs_task(tmp_path):
    task = {"grid": {"x": [-2.0, 2.0, 5], "theta": [-1.0, 1.0, 3]},
            "fixed": "reference", "reference_state": [0.5, 0.25, 0.0, -1.5]}
    run = vol.open_run(write_run(tmp_path / "run", task=task))
    grid = vol.StateGrid(state_variables=run.state_variables)
    assert grid.axes == {"x": (-2.0, 2.0, 5), "theta": (-1.0, 1.0, 3)}
    assert grid.fixed == {"x_dot": 0.25, "theta_dot": -1.5}  # the reference state's values
    assert vol.q_values(run).shape == (12, 3, 3, 3, 5)  # the default grid of q_values
    parsed = vol.StateGrid.parse("theta=-1:1:4,theta_dot=-2:2:3", "x=1", run.state_variables)
    assert parsed.fixed == {"x": 1.0, "x_dot": 0.25}
    with pytest.raises(ValueError, match="unknown state variable 'omega'; the state variables "
                                         "are x, x_dot, theta, theta_dot"):
        vol.StateGrid.parse("theta=-1:1:4,omega=-2:2:3", None, run.state_variables)
    swingup = vol.open_run(write_run(tmp_path / "swingup", version=1))
    assert vol.StateGrid(state_variables=swingup.state_variables) == vol.StateGrid()


def test_an_unknown_decision_model_kind_is_one_line(tmp_path):
    for version in (1, 2):
        path = write_run(tmp_path / f"v{version}", version=version, kind="transformer")
        with pytest.raises(vol.RunError) as error:
            vol.open_run(path)
        message = str(error.value)
        assert "\n" not in message
        assert "decision_model kind 'transformer' is unknown; this reader knows " in message
        assert "'mlp'" in message.partition("this reader knows")[2]


def test_analyze_and_movie_refuse_an_unknown_kind_in_one_line_exit_2_writing_nothing(tmp_path):
    import subprocess
    import sys

    path = write_run(tmp_path / "runs" / "run", kind="transformer")
    for args in (["analyze", str(path.parent), "--window", "all", "--out", str(tmp_path / "a")],
                 ["movie", str(path), "--window", "all", "--out", str(tmp_path / "m.mp4")]):
        done = subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                              text=True)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "decision_model kind 'transformer' is unknown" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]


def test_an_unknown_format_version_on_disk_is_a_run_error_and_exit_status_2(tmp_path, capsys):
    from volatility.cli.main import main

    path = write_run(tmp_path / "run")
    meta = json.loads((path / "run.json").read_text())
    meta["format_version"] = 7
    (path / "run.json").write_text(json.dumps(meta))
    with pytest.raises(vol.RunError, match="format version 7.*reads versions 1, 2"):
        vol.open_run(path)
    assert main(["summary", str(tmp_path)]) == 2
    assert "format version 7" in capsys.readouterr().err


# --- volatility migrate -----------------------------------------------------------------------


def _digests(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*")) if p.is_file() and p.name != "run.json"}


def test_migrate_rewrites_v1_as_v2_leaving_the_arrays_and_is_idempotent(tmp_path, capsys):
    from volatility.cli.migrate import migrate_run

    path = write_run(tmp_path / "run", version=1)
    arrays = _digests(path)
    grid = vol.StateGrid({"theta": (-3, 3, 5), "theta_dot": (-8, 8, 4)})
    before = vol.q_values(vol.open_run(path), grid)
    assert migrate_run(path) is True
    meta = json.loads((path / "run.json").read_text())
    assert meta["format_version"] == 2 and check_meta(meta, "run.json")
    after = _digests(path)
    after.pop(".lock", None)  # the lock taken while migrating
    assert after == arrays
    run = vol.open_run(path)
    assert run.format_version == 2
    np.testing.assert_array_equal(vol.q_values(run, grid).values, before.values)
    text = (path / "run.json").read_text()
    assert migrate_run(path) is False and (path / "run.json").read_text() == text


def test_migrate_refuses_a_run_being_written(tmp_path):
    from agents.core.locking import exclusive_lock
    from volatility.cli.migrate import migrate_run

    path = write_run(tmp_path / "run", version=1)
    with exclusive_lock(path / ".lock", "test writer"):
        with pytest.raises(Exception, match="lock|being written|another"):
            migrate_run(path)
    assert json.loads((path / "run.json").read_text())["format_version"] == 1


def test_task_settings_are_checked_where_the_task_registry_says_it_reads_them_offline(
        tmp_path, monkeypatch):
    """records.check_meta asks the task registry (TaskSpec.settings_offline), not a list of
    task ids: settings the swing-up cannot read are a format fault; a task that reads its
    settings only when it makes its environment is not checked here."""
    from agents.tasks import task_class
    from agents.tasks.swingup.task import SwingUpTask
    from volatility.data.records import RunError, read_meta

    path = write_run(tmp_path / "run")
    meta = json.loads((path / "run.json").read_text())
    meta["task"]["settings"]["gravity"] = "strong"  # not a number: the physics cannot read it
    (path / "run.json").write_text(json.dumps(meta))
    assert task_class("swingup") is SwingUpTask and SwingUpTask.settings_offline
    assert not task_class("gym").settings_offline
    with pytest.raises(RunError, match="task.settings cannot be read by the task 'swingup'"):
        read_meta(path)
    monkeypatch.setattr(SwingUpTask, "settings_offline", False)
    assert read_meta(path)["task"]["settings"]["gravity"] == "strong"
