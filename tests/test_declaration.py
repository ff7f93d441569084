"""Checked when written (issue 24, item 2): one checker of a run's declarations
(agents.core.declaration) refuses every bad declaration at write time in one line naming the
field, and open_run, `volatility check` and the writer agree on hand-made bad run.json files in
the same words; bad decision records reach `volatility analyze` as one line; a member whose Q
is not finite casts no vote."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

import volatility as vol
from agents.core.declaration import DeclarationError
from agents.core.nets import ACTIVATIONS
from agents.core.store import ArraySpec, RunWriter
from agents.tasks.swingup import SwingUpTask
from volatility.data.check import check_run_folder

ROOT = Path(__file__).resolve().parent.parent
SWINGUP = SwingUpTask()
TASK, SPACE = SWINGUP.to_meta(), dict(SWINGUP.action_space)
NAMES = [v["name"] for v in TASK["state"]]
DIMS = {"w0": ("input", "hidden0"), "b0": ("hidden0",), "w1": ("hidden0", "output"),
        "b1": ("output",)}
PROBES = np.linspace(-1.0, 1.0, 5 * 4, dtype=np.float32).reshape(5, 4)


def arrays(members: int = 1, hidden: int = 8, n_in: int = 4, n_out: int = 3,
           torch_style: bool = False) -> dict[str, ArraySpec]:
    """The checkpoint arrays of a 4-8-3 Q-network (one Q per action), ``[fan_in, fan_out]``
    (``torch_style``: as torch's ``Linear.weight``, ``[out, in]``)."""
    shapes = {"w0": (n_in, hidden), "b0": (hidden,), "w1": (hidden, n_out), "b1": (n_out,)}
    if torch_style:
        shapes.update(w0=(hidden, n_in), w1=(n_out, hidden))
    return {n: ArraySpec(("update", "member", *DIMS[n]), (members, *shapes[n])) for n in DIMS}


def model(**changes) -> dict:
    base = {"kind": "mlp", "layers": [[4, 8], [8, 3]], "activation": "tanh", "output": "q",
            "action_input": False, "inputs": [{"name": n, "scale": 1.0} for n in NAMES]}
    return {**base, **changes}


def create(path: Path, *, decision_model=None, specs=None, ensemble_size: int = 1,
           state_dim: int = 4, probe_states=None, checkpoint_every: int = 1) -> RunWriter:
    return RunWriter.create(path, task=TASK, action_space=SPACE,
                            decision_model=decision_model or model(),
                            arrays=specs or arrays(ensemble_size), algorithm="mine", seed=0,
                            ensemble_size=ensemble_size, config={"lr": 1e-3},
                            state_dim=state_dim, probe_states=probe_states,
                            checkpoint_every=checkpoint_every)


def weights(specs: dict[str, ArraySpec], rng) -> dict[str, np.ndarray]:
    return {n: rng.normal(size=s.shape).astype(np.float32) for n, s in specs.items()}


def write_run(path: Path, *, updates: int = 4, members: int = 1, specs=None,
              decision_model=None, probes=None, checkpoint_every: int = 1,
              nan_member: int | None = None) -> Path:
    """A small run written through RunWriter: a transition and an update per step."""
    rng = np.random.default_rng(0)
    specs = specs or arrays(members)
    with create(path, decision_model=decision_model, specs=specs, ensemble_size=members,
                probe_states=probes, checkpoint_every=checkpoint_every) as run:
        for update in range(updates):
            values = weights(specs, rng)
            if nan_member is not None and update >= 2:
                values["w1"][nan_member] = np.nan
            record = None if probes is None else {
                "greedy": rng.integers(3, size=(members, len(probes))).astype(np.int8)}
            run.add_update(values, step=10 * update, decisions=record)
            run.add_transition(rng.normal(size=4), 0.0, 1.0, rng.normal(size=4))
    return path


def refused(path: Path, match: str, **options) -> str:
    """The one-line refusal of RunWriter.create, which leaves nothing of the run behind."""
    with pytest.raises(DeclarationError, match=match) as error:
        create(path, **options)
    message = str(error.value)
    assert "\n" not in message and "damaged" not in message and "copy" not in message
    assert not path.exists()
    return message


# --- refused at write time: RunWriter.create ------------------------------------------------


@pytest.mark.parametrize("activation", ["ReLU", "gelu", "leaky_relu"])
def test_an_unknown_activation_is_refused_naming_the_known_ones(tmp_path, activation):
    message = refused(tmp_path / "r", r"^decision_model\.activation is",
                      decision_model=model(activation=activation))
    assert repr(activation) in message and ", ".join(ACTIVATIONS) in message
    if activation == "ReLU":
        assert "'relu'" in message.partition("lower case")[2]


def test_layers_that_do_not_chain_are_refused(tmp_path):
    message = refused(tmp_path / "r", r"^decision_model\.layers \[\[4, 8\], \[6, 3\]\] do not "
                                      r"chain: layer 0 gives 8 units but layer 1 takes 6",
                      decision_model=model(layers=[[4, 8], [6, 3]]))
    assert "fan_in" in message


def test_layers_that_disagree_with_the_declared_arrays_are_refused(tmp_path):
    refused(tmp_path / "r", r"^checkpoints\.zarr/w0 is \[4, 16\] per member, but "
                            r"decision_model\.layers\[0\] makes it \[4, 8\]",
            specs=arrays(hidden=16))


def test_torch_style_weights_are_named_with_the_fix(tmp_path):
    message = refused(tmp_path / "r", r"^checkpoints\.zarr/w0 is \[8, 4\] per member",
                      specs=arrays(torch_style=True))
    assert message.endswith("stored [out, in]; transpose Linear.weight: the format keeps "
                            "[fan_in, fan_out]")


def test_an_input_count_that_is_not_the_first_layers_is_refused(tmp_path):
    inputs = [{"name": n, "scale": 1.0} for n in NAMES[:3]]
    refused(tmp_path / "r", r"^decision_model\.inputs lists 3 inputs for a first layer of 4",
            decision_model=model(inputs=inputs))
    refused(tmp_path / "r", r"^decision_model\.layers\[0\] takes 4 inputs for 4 state "
                            r"variables \(task\.state\) and the action",
            decision_model=model(action_input=True, layers=[[4, 8], [8, 1]]),
            specs=arrays(n_out=1))


@pytest.mark.parametrize("scale", [0, 0.0, float("inf"), float("nan"), None])
def test_an_input_scale_that_is_zero_or_not_finite_is_refused(tmp_path, scale):
    inputs = [{"name": n, "scale": 1.0} for n in NAMES]
    inputs[2]["scale"] = scale
    message = refused(tmp_path / "r", r"^decision_model\.inputs\[2\] \('theta'\) has scale",
                      decision_model=model(inputs=inputs))
    assert "a finite number other than 0" in message


def test_outputs_that_are_not_one_per_action_are_refused(tmp_path):
    refused(tmp_path / "r", r"^decision_model\.layers ends in 5 outputs for 3 actions "
                            r"\(action_space\.values\) with action_input false",
            decision_model=model(layers=[[4, 8], [8, 5]]), specs=arrays(n_out=5))


def test_a_member_count_that_is_not_ensemble_size_is_refused(tmp_path):
    refused(tmp_path / "r", r"^checkpoints\.zarr/w0 has 1 members but run\.json says "
                            r"ensemble_size 3: declare ensemble_size 1",
            ensemble_size=3, specs=arrays(members=1))


def test_a_state_dim_that_is_not_the_tasks_is_refused(tmp_path):
    message = refused(tmp_path / "r", r"^state_dim is 5 but task\.state lists 4 variables",
                      state_dim=5)
    assert "x, x_dot, theta, theta_dot" in message


def test_probe_states_of_the_wrong_width_are_refused(tmp_path):
    refused(tmp_path / "r", r"^probe_states is \[5, 3\]: probe states are \[P, 4\]",
            probe_states=PROBES[:, :3])


def test_a_format_mistake_is_refused_as_the_writers_not_as_a_copy_to_restore(tmp_path):
    create(tmp_path / "ok").close()  # the declaration every case above changes one thing of
    with pytest.raises(DeclarationError, match=r"action_space\.values must be a non-empty "
                                               r"list.*fix what RunWriter\.create is given$"):
        RunWriter.create(tmp_path / "r", task=TASK, action_space={"kind": "discrete",
                                                                  "values": []},
                         decision_model=model(), arrays=arrays(), algorithm="mine", seed=0,
                         ensemble_size=1, config={}, state_dim=4)
    assert not (tmp_path / "r").exists()


# --- refused at write time: RunWriter.add_update --------------------------------------------


def test_every_update_is_checked_as_declared(tmp_path):
    rng = np.random.default_rng(1)
    specs = arrays()
    with create(tmp_path / "r", specs=specs, probe_states=PROBES) as run:
        good = weights(specs, rng)
        greedy = np.zeros((1, 5), np.int8)
        cases = [
            ({**good, "w0": good["w0"][:, :3]}, greedy,
             r"^add_update: arrays\['w0'\] is \[1, 3, 8\], declared \[1, 4, 8\]$"),
            ({**good, "w0": np.swapaxes(good["w0"], 1, 2)}, greedy,
             r"^add_update: arrays\['w0'\] is \[1, 8, 4\], declared \[1, 4, 8\]; transpose "
             r"Linear\.weight"),
            (good, greedy.astype(np.float32),
             r"^add_update: decisions\['greedy'\] has dtype float32, declared int8: action "
             "indices are integers"),
            (good, np.array([[0, 1, 3, 0, 0]], np.int8),
             r"^add_update: decisions\['greedy'\] holds 3 at \[0, 2\]: action indices lie in "
             r"0\.\.2 \(action_space\.values has 3\)"),
            (good, np.array([[0, -1, 0, 0, 0]], np.int8),
             r"^add_update: decisions\['greedy'\] holds -1 at \[0, 1\]"),
            ({k: v for k, v in good.items() if k != "b1"}, greedy,
             r"^add_update: arrays holds w0, b0, w1; the run declares w0, b0, w1, b1"),
        ]
        for values, record, match in cases:
            with pytest.raises(DeclarationError, match=match) as error:
                run.add_update(values, step=0, decisions={"greedy": record})
            assert "\n" not in str(error.value)
        run.add_update(good, step=0, decisions={"greedy": greedy})  # the valid update goes in
    assert vol.open_run(tmp_path / "r").complete_updates == 1


def test_a_non_finite_member_is_kept_noted_once_and_gets_no_vote(tmp_path):
    path = tmp_path / "nan"
    with pytest.warns(RuntimeWarning, match=r"update 2: the weights of member\(s\) 1 are not "
                                            "finite") as warned:
        write_run(path, updates=4, members=3, specs=arrays(3), nan_member=1)
    assert len([w for w in warned if issubclass(w.category, RuntimeWarning)]) == 1
    meta = json.loads((path / "run.json").read_text())
    assert meta["status"] == "complete" and meta["non_finite"] == {"update": 2, "members": [1]}
    run = vol.open_run(path)  # the data is kept as given
    assert np.isnan(run.checkpoints["w1"].isel(update=3, member=1).values).all()
    assert vol.check_runs(path)[0].state == "complete"
    q = vol.q_values_at_states(run, PROBES, updates=[3])
    greedy = vol.greedy_actions(q)
    assert np.isnan(greedy.isel(member=1).values).all()
    assert not np.isnan(greedy.isel(member=[0, 2]).values).any()
    size = vol.majority_size(q)
    assert int(size.max()) <= 2  # the NaN member agrees with no decision
    decision = vol.ensemble_decision(q)
    finite = q.isel(member=[0, 2])
    np.testing.assert_array_equal(decision.values, vol.ensemble_decision(finite).values)


# --- a NaN member does not vote (from Python) -------------------------------------------------


def test_a_nan_member_does_not_vote_for_action_0():
    nan = [np.nan] * 3
    values = np.array([[nan, [1.0, 0.0, 0.0], [0.0, 0.0, 3.0]],  # cell 0: member 0 NaN
                       [nan, nan, nan]])  # cell 1: no finite member
    q = xr.DataArray(values, dims=("cell", "member", "action"),
                     coords={"action": [-1.0, 0.0, 1.0]})
    # Members 1 and 2 tie (action -1 and +1); the tie goes to the higher mean Q of the members
    # that vote, +1 (with member 0 voting for the first action, -1 would win 2 to 1).
    decision = vol.ensemble_decision(q)
    assert decision.values[0] == 1.0 and np.isnan(decision.values[1])
    greedy = vol.greedy_actions(q)
    assert np.isnan(greedy.values[0, 0]) and greedy.values[0, 1:].tolist() == [-1.0, 1.0]
    assert np.isnan(greedy.values[1]).all()
    assert vol.majority_size(q).values.tolist() == [1, 0]
    finite = q.isel(cell=[0], member=[1, 2])  # the vote of the finite members alone
    assert vol.ensemble_decision(finite).values.tolist() == [1.0]


def test_finite_q_is_voted_as_before():
    rng = np.random.default_rng(3)
    q = xr.DataArray(rng.normal(size=(50, 5, 3)).astype(np.float32),
                     dims=("cell", "member", "action"), coords={"action": [-1, 0, 1]})
    import torch

    from agents.algorithms.crowdq import vote

    expected = np.array([-1, 0, 1])[vote(torch.as_tensor(q.values)).numpy()]
    decision = vol.ensemble_decision(q)
    assert decision.dtype == expected.dtype
    np.testing.assert_array_equal(decision.values, expected)


# --- the readers agree with the writer, in its words ------------------------------------------


def edit(path: Path, change) -> None:
    meta = json.loads((path / "run.json").read_text())
    change(meta)
    (path / "run.json").write_text(json.dumps(meta))


def set_model(**changes):
    return lambda meta: meta["decision_model"].update(changes)


BAD_RUNS = {
    "gelu": (set_model(activation="gelu"), "decision_model.activation is 'gelu'"),
    "chain": (set_model(layers=[[4, 8], [6, 3]]), "decision_model.layers [[4, 8], [6, 3]] do "
                                                  "not chain"),
    "layers": (set_model(layers=[[4, 6], [6, 3]]), "checkpoints.zarr/w0 is [4, 8] per member, "
                                                   "but decision_model.layers[0] makes it"),
    "scale": (lambda m: m["decision_model"]["inputs"][0].update(scale=0.0),
              "decision_model.inputs[0] ('x') has scale 0.0"),
    "outputs": (set_model(layers=[[4, 8], [8, 5]]), "decision_model.layers ends in 5 outputs "
                                                    "for 3 actions"),
    "inputs": (set_model(layers=[[5, 8], [8, 3]],
                         inputs=[{"name": n, "scale": 1.0} for n in [*NAMES, "extra"]]),
               "decision_model.layers[0] takes 5 inputs for 4 state variables"),
    "members": (lambda m: m.update(ensemble_size=2),
                "checkpoints.zarr/w0 has 1 members but run.json says ensemble_size 2"),
    "undeclared": (set_model(parameters=["w0", "b0", "w1", "bias1"]),
                   "decision_model.parameters names bias1, which stores checkpoints.zarr does "
                   "not declare"),
    "space": (lambda m: m.update(action_space={"kind": "box", "low": [-1.0], "high": [1.0]}),
              "the mlp decision model needs a discrete action_space, got kind 'box'"),
}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bad")
    for name, (change, _) in BAD_RUNS.items():
        edit(write_run(root / name), change)
    # Torch-style weights on disk: written under a kind of the user's own, then declared mlp.
    torch_style = arrays(torch_style=True)
    with pytest.warns(UserWarning, match="kind 'mine' is not one the format defines"):
        write_run(root / "torch", specs=torch_style, decision_model={"kind": "mine"})
    edit(root / "torch", lambda m: m["decision_model"].update(
        {k: v for k, v in model().items()}, parameters=list(DIMS)))
    return root


@pytest.mark.parametrize("name", [*BAD_RUNS, "torch"])
def test_open_run_and_check_give_the_writers_refusal(bad_runs, name):
    path = bad_runs / name
    with pytest.raises(vol.RunError) as error:
        vol.open_run(path)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and "\n" not in message and "damaged" not in message
    expected = BAD_RUNS[name][1] if name != "torch" else "transpose Linear.weight: the format " \
                                                         "keeps [fan_in, fan_out]"
    assert expected in message
    result = check_run_folder(path, name)
    assert result.state == "unreadable" and result.detail == message


def test_the_writer_refuses_what_the_readers_refuse_in_the_same_words(bad_runs, tmp_path):
    meta = json.loads((bad_runs / "gelu" / "run.json").read_text())
    with pytest.raises(DeclarationError) as error:
        create(tmp_path / "w", decision_model=meta["decision_model"])
    with pytest.raises(vol.RunError) as read:
        vol.open_run(bad_runs / "gelu")
    assert str(read.value) == f"{bad_runs / 'gelu'}: {error.value}"


def test_volatility_check_lists_the_same_verdicts(bad_runs):
    done = subprocess.run([sys.executable, "-m", "volatility", "check", str(bad_runs)],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr  # not ok: 1
    lines = dict(line.split(": unreadable: ", 1) for line in done.stdout.splitlines()
                 if ": unreadable: " in line)
    assert set(lines) == {*BAD_RUNS, "torch"}
    for name, detail in lines.items():
        with pytest.raises(vol.RunError) as error:
            vol.open_run(bad_runs / name)
        assert detail == str(error.value)


def test_a_good_run_opens_checks_complete_and_reads_back(tmp_path):
    path = write_run(tmp_path / "good", probes=PROBES)
    run = vol.open_run(path)
    assert run.complete_updates == 4 and check_run_folder(path).state == "complete"
    assert vol.greedy_actions(run, source="records").sizes["state"] == 5


# --- bad decision records reach analyze as one line -------------------------------------------


def test_a_greedy_index_out_of_range_is_one_line_in_analyze(tmp_path):
    runs = tmp_path / "runs"
    path = write_run(runs / "swingup-mine-e1-s0", updates=5, probes=PROBES, checkpoint_every=2)
    greedy = zarr.open_array(path / "decisions.zarr" / "greedy", mode="r+")
    greedy[3, 0, 1] = 7  # a record no writer of this package lets through, written by hand
    with pytest.raises(vol.RunError, match=r"swingup-mine-e1-s0: decisions\.zarr/greedy holds "
                                           r"action index 7 at update 3, outside 0\.\.2"):
        vol.probe_decisions(vol.open_run(path), source="records")
    done = subprocess.run([sys.executable, "-m", "volatility", "analyze", str(runs),
                           "--window", "all", "--out", str(tmp_path / "out"), "--no-progress"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1
    assert "swingup-mine-e1-s0" in errors[0] and "decisions.zarr/greedy" in errors[0]
    assert "action index 7" in errors[0]


# --- the evaluation records a movie needs ------------------------------------------------------


def test_add_evaluation_writes_env_seed_length_and_rewards(tmp_path):
    rng = np.random.default_rng(0)
    specs = arrays()
    with create(tmp_path / "r", specs=specs) as run:
        run.add_update(weights(specs, rng), step=0)
        run.add_evaluation(step=0, ret=-1.5, solved=False, env_seed=12345, length=3,
                           rewards=[-0.5, -0.5, -0.5])
        run.add_evaluation(step=0, ret=2.0, solved=True)  # the keys as before
        with pytest.raises(ValueError, match="ret is nan"):
            run.add_evaluation(step=0, ret=float("nan"), solved=False)
    first, second = (json.loads(line) for line in
                     (tmp_path / "r" / "evaluation.jsonl").read_text().splitlines())
    assert first["env_seed"] == 12345 and first["length"] == 3
    assert first["rewards"] == [-0.5, -0.5, -0.5] and first["update"] == 0
    assert set(second) == {"episode", "step", "update", "return", "first_up_step", "solved"}
    ds = vol.open_run(tmp_path / "r").evaluations
    assert ds.sizes["evaluation"] == 2
