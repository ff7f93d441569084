"""Checked when written (issue 24, item 2): one checker of a run's declarations
(agents.core.declaration) refuses every bad declaration at write time in one line naming the
field, and open_run, `volatility check` and the writer agree on hand-made bad run.json files in
the same words; bad decision records reach `volatility analyze` as one line; a member whose Q
is not finite casts no vote."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

import agents.tasks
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


# --- refused at write time: the cnn (pixels) and actor-critics kinds -------------------------

PIXELS = agents.tasks.get("swingup-pixels")
PENDULUM = agents.tasks.get("gym", {"env_id": "Pendulum-v1"})
PENDULUM_TASK = {**PENDULUM.to_meta(), "reference_state": [1.0, 0.0, 0.0]}
CNN_ARRAYS = {"conv0_w": ((4, 2, 4, 4), ("conv0_out", "frame", "conv0_kh", "conv0_kw")),
              "conv0_b": ((4,), ("conv0_out",)),
              "fc0_w": ((2, 1364, 8), ("member", "feature", "fc0")),
              "fc0_b": ((2, 8), ("member", "fc0")),
              "out_w": ((2, 8, 3), ("member", "fc0", "action")),
              "out_b": ((2, 3), ("member", "action"))}
"""A 2-member crowd on the pixel swing-up's (2, 24, 64) frames: one shared 4-channel 4x4
convolution of stride 2 (4 x 11 x 31 = 1364 features), heads 1364-8-3."""
AC_ARRAYS = {"actor_w0": ((3, 8), ("observation", "actor_hidden0")),
             "actor_b0": ((8,), ("actor_hidden0",)),
             "actor_w1": ((8, 1), ("actor_hidden0", "action_dim")),
             "actor_b1": ((1,), ("action_dim",)),
             "critic_w0": ((2, 3, 8), ("member", "observation", "critic_hidden0")),
             "critic_b0": ((2, 8), ("member", "critic_hidden0")),
             "critic_w1": ((2, 9, 1), ("member", "critic_input1", "critic_output")),
             "critic_b1": ((2, 1), ("member", "critic_output"))}
"""One 3-8-1 actor and 2 critics (3-8, then 8 + 1 action component -> 1) on Pendulum-v1."""


def specs_of(table: dict, **changed) -> dict[str, ArraySpec]:
    """``table``'s arrays as ArraySpecs, ``changed`` arrays given as ``name=(shape, dims)``
    (``dims`` None: as in ``table``)."""
    out = dict(table)
    for name, (shape, dims) in changed.items():
        out[name] = (shape, dims or table[name][1])
    return {n: ArraySpec(("update", *dims), shape) for n, (shape, dims) in out.items()}


def cnn_model(**changes) -> dict:
    base = {"kind": "cnn", "observation": {"frames": 2, "scale": 1 / 255, "previous": "linear",
                                           "screen": PIXELS.settings().get("screen")},
            "conv": [{"weights": "conv0_w", "bias": "conv0_b", "stride": 2}],
            "conv_activation": "relu", "dense": [["fc0_w", "fc0_b"], ["out_w", "out_b"]],
            "dense_activation": "tanh", "shared": ["conv0_w", "conv0_b"], "output": "q"}
    return {**base, **changes}


def ac_model(actor=None, critic=None, **changes) -> dict:
    base_actor = {"layers": [[3, 8], [8, 1]], "activation": "relu", "output": "tanh",
                  "parameters": ["actor_w0", "actor_b0", "actor_w1", "actor_b1"],
                  "action_low": [-2.0], "action_high": [2.0]}
    base_critic = {"layers": [[3, 8], [9, 1]], "activation": "relu", "action_layer": 1,
                   "parameters": ["critic_w0", "critic_b0", "critic_w1", "critic_b1"]}
    return {"kind": "actor-critics", "actor": {**base_actor, **(actor or {})},
            "critic": {**base_critic, **(critic or {})}, "combine": "mean",
            "shared": base_actor["parameters"], "output": "q", **changes}


def create_kind(kind: str, path: Path, *, decision_model=None, specs=None, ensemble_size=2,
                state_dim=None, probe_states=None) -> RunWriter:
    """RunWriter.create of a cnn run on the pixel swing-up or an actor-critics run on
    Pendulum-v1 (the declaration the cases below change one thing of)."""
    pixels = kind == "cnn"
    task = PIXELS.to_meta() if pixels else PENDULUM_TASK
    return RunWriter.create(
        path, task=task, action_space=dict((PIXELS if pixels else PENDULUM).action_space),
        decision_model=decision_model or (cnn_model() if pixels else ac_model()),
        arrays=specs or specs_of(CNN_ARRAYS if pixels else AC_ARRAYS), algorithm="mine",
        seed=0, ensemble_size=ensemble_size, config={}, probe_states=probe_states,
        state_dim=state_dim if state_dim is not None else 4 if pixels else 3)


CNN_REFUSED = {
    "activation": (dict(decision_model=cnn_model(conv_activation="gelu")),
                   r"^decision_model\.conv_activation is 'gelu', which the cnn kind does not "
                   r"know: it knows tanh, relu, identity"),
    "activation case": (dict(decision_model=cnn_model(dense_activation="ReLU")),
                        r"^decision_model\.dense_activation is 'ReLU'.*lower case: 'relu'"),
    "scale 0": (dict(decision_model=cnn_model(observation={"frames": 2, "scale": 0})),
                r"^decision_model\.observation\.scale is 0: .*a finite number other than 0"),
    "stride": (dict(decision_model=cnn_model(conv=[{"weights": "conv0_w", "bias": "conv0_b",
                                                    "stride": 0}])),
               r"^decision_model\.conv\[0\]\.stride is 0"),
    "shared": (dict(decision_model=cnn_model(shared=["conv0_w"])),
               r"^decision_model\.shared is \['conv0_w'\]: the cnn kind shares exactly"),
    "5 outputs": (dict(specs=specs_of(CNN_ARRAYS, out_w=((2, 8, 5), None),
                                      out_b=((2, 5), None))),
                  r"^checkpoints\.zarr/out_w is \[8, 5\] per member: decision_model\.dense"
                  r"\[1\] weights are \[8, 3\] \(one Q per action\)$"),
    "torch out": (dict(specs=specs_of(CNN_ARRAYS, out_w=((2, 3, 8), None))),
                  r"^checkpoints\.zarr/out_w is \[3, 8\] per member: .*; transpose "
                  r"Linear\.weight: the format keeps \[fan_in, fan_out\]$"),
    "torch hidden": (dict(specs=specs_of(CNN_ARRAYS, fc0_w=((2, 8, 1364), None),
                                         fc0_b=((2, 8), None))),
                     r"^checkpoints\.zarr/fc0_b is \[8\] per member: the bias of "
                     r"decision_model\.dense\[0\] is \[1364\] \(fc0_w is \[8, 1364\]: stored "
                     r"\[out, in\]; transpose Linear\.weight"),
    "torch hidden, its bias as fan_in": (dict(specs=specs_of(
        CNN_ARRAYS, fc0_w=((2, 8, 1364), None), fc0_b=((2, 1364), None))),
        r"^checkpoints\.zarr/fc0_w is \[8, 1364\] per member, but out_w takes 8: it is "
        r"stored \[out, in\]; transpose Linear\.weight"),
    "dense chain": (dict(specs=specs_of(CNN_ARRAYS, out_w=((2, 6, 3), None))),
                    r"^checkpoints\.zarr/out_w is \[6, 3\] per member: decision_model\."
                    r"dense\[1\] weights are \[8, 3\]"),
    "frames": (dict(specs=specs_of(CNN_ARRAYS, conv0_w=((4, 3, 4, 4), None))),
               r"^checkpoints\.zarr/conv0_w is \[4, 3, 4, 4\]: decision_model\.conv\[0\] "
               r"weights are \[out, in, kh, kw\] with in 2"),
    "members": (dict(ensemble_size=3),
                r"^checkpoints\.zarr/fc0_w has 2 members but run\.json says ensemble_size 3: "
                r"declare ensemble_size 2"),
    "shared members": (dict(specs=specs_of(CNN_ARRAYS, conv0_b=(
        (2, 4), ("member", "conv0_out")))),
        r"^stores checkpoints\.zarr/conv0_b has dims \['update', 'member', 'conv0_out'\], "
        r"with a member dimension: the convolutions are shared"),
    "state_dim": (dict(state_dim=2), r"^state_dim is 2 but task\.state lists 4 variables"),
}
AC_REFUSED = {
    "activation": (dict(decision_model=ac_model(actor={"activation": "gelu"})),
                   r"^decision_model\.actor\.activation is 'gelu', which the actor-critics "
                   r"kind does not know"),
    "activation case": (dict(decision_model=ac_model(critic={"activation": "ReLU"})),
                        r"^decision_model\.critic\.activation is 'ReLU'.*'relu'"),
    "leaky_relu": (dict(decision_model=ac_model(critic={"activation": "leaky_relu"})),
                   r"^decision_model\.critic\.activation is 'leaky_relu'"),
    "actor output": (dict(decision_model=ac_model(actor={"output": "sigmoid"})),
                     r"^decision_model\.actor\.output is 'sigmoid', which the actor-critics "
                     r"kind does not know: it knows tanh, identity"),
    "2 outputs": (dict(decision_model=ac_model(actor={"layers": [[3, 8], [8, 2]]}),
                       specs=specs_of(AC_ARRAYS, actor_w1=((8, 2), None),
                                      actor_b1=((2,), None))),
                  r"^decision_model\.actor\.layers is \[\[3, 8\], \[8, 2\]\] for 3 state "
                  r"variables and 1 action components"),
    "critic inputs": (dict(decision_model=ac_model(critic={"layers": [[3, 8], [8, 1]]})),
                      r"^decision_model\.critic\.layers is \[\[3, 8\], \[8, 1\]\]: declare "
                      r"inputs \[3, 9\]"),
    "action layer": (dict(decision_model=ac_model(critic={"action_layer": 5})),
                     r"^decision_model\.critic\.action_layer is 5, outside its 2 critic layers"),
    "combine": (dict(decision_model=ac_model(combine="max")),
                r"^decision_model\.combine is 'max', which the actor-critics kind does not "
                r"know: declare one of mean, median"),
    "bounds": (dict(decision_model=ac_model(actor={"action_low": [2.0],
                                                   "action_high": [-2.0]})),
               r"^decision_model\.actor\.action_low/action_high are \[2\.0\] \.\. "
               r"\[-2\.0\]"),
    "layers vs arrays": (dict(specs=specs_of(AC_ARRAYS, critic_w1=((2, 10, 1), None))),
                         r"^checkpoints\.zarr/critic_w1 is \[10, 1\] per member, but "
                         r"decision_model\.critic\.layers\[1\] makes it \[9, 1\]"),
    "torch": (dict(specs=specs_of(AC_ARRAYS, critic_w0=((2, 8, 3), None))),
              r"^checkpoints\.zarr/critic_w0 is \[8, 3\] per member, but decision_model\."
              r"critic\.layers\[0\] is \[3, 8\]: it is stored \[out, in\]; transpose "
              r"Linear\.weight"),
    "members": (dict(ensemble_size=3),
                r"^checkpoints\.zarr/critic_w0 has 2 members but run\.json says "
                r"ensemble_size 3: declare ensemble_size 2"),
    "state_dim": (dict(state_dim=4), r"^state_dim is 4 but task\.state lists 3 variables "
                                     r"\(cos_theta, sin_theta, theta_dot\)"),
}


@pytest.mark.parametrize("kind, case", [*(("cnn", c) for c in CNN_REFUSED),
                                        *(("actor-critics", c) for c in AC_REFUSED)])
def test_cnn_and_actor_critics_declarations_are_refused_at_create(tmp_path, kind, case):
    options, match = (CNN_REFUSED if kind == "cnn" else AC_REFUSED)[case]
    with pytest.raises(DeclarationError, match=match) as error:
        create_kind(kind, tmp_path / "r", **options)
    message = str(error.value)
    assert "\n" not in message and "damage" not in message and "copy" not in message
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("kind", ["cnn", "actor-critics"])
def test_the_declarations_the_cases_change_are_written_and_read(tmp_path, kind):
    table = CNN_ARRAYS if kind == "cnn" else AC_ARRAYS
    rng = np.random.default_rng(0)
    with create_kind(kind, tmp_path / "r") as run:
        for update in range(2):
            run.add_update({n: 0.01 * rng.normal(size=s).astype(np.float32)
                            for n, (s, _) in table.items()}, step=update)
        with pytest.raises(DeclarationError, match=r"^add_update: arrays\['out_w'\] is "
                                                   r"\[2, 3, 8\], declared \[2, 8, 3\]; "
                                                   r"transpose Linear\.weight") if \
                kind == "cnn" else pytest.raises(
                    DeclarationError, match=r"^add_update: arrays\['critic_w0'\] is \[2, 8, "
                                            r"3\], declared \[2, 3, 8\]; transpose"):
            name = "out_w" if kind == "cnn" else "critic_w0"
            bad = {n: np.zeros(s, np.float32) for n, (s, _) in table.items()}
            bad[name] = np.swapaxes(bad[name], 1, 2)
            run.add_update(bad, step=2)
    opened = vol.open_run(tmp_path / "r")
    assert opened.complete_updates == 2 and opened.decision_model.kind == kind
    assert check_run_folder(tmp_path / "r").state == "complete"


def test_cnn_decision_records_are_checked_at_add_update(tmp_path):
    probes = np.zeros((5, 4), np.float32)
    good = {n: np.zeros(s, np.float32) for n, (s, _) in CNN_ARRAYS.items()}
    with create_kind("cnn", tmp_path / "r", probe_states=probes) as run:
        for greedy, match in [(np.full((2, 5), 3, np.int8), r"holds 3 at \[0, 0\]: action "
                                                           r"indices lie in 0\.\.2"),
                              (np.zeros((2, 5), np.float64), r"has dtype float64, declared "
                                                             r"int8: action indices are "
                                                             r"integers")]:
            with pytest.raises(DeclarationError, match=r"^add_update: decisions\['greedy'\] "
                                                       + match):
                run.add_update(good, step=0, decisions={"greedy": greedy})
        run.add_update(good, step=0, decisions={"greedy": np.zeros((2, 5), np.int8)})
    assert check_run_folder(tmp_path / "r").state == "complete"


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


def rewrite(path: Path, store: str, name: str, values: np.ndarray) -> None:
    """``store/name`` of the run at ``path`` replaced by ``values`` (their dtype and shape),
    as a tool writing zarr straight would (consolidated metadata rewritten too)."""
    old = zarr.open_array(path / store / name, mode="r")
    chunks, dims = old.chunks, old.metadata.dimension_names
    group = zarr.open_group(path / store, mode="a")
    del group[name]
    group.create_array(name, shape=values.shape, dtype=values.dtype, dimension_names=dims,
                       chunks=(chunks[0], *values.shape[1:]))[:] = values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # consolidated metadata: as RunWriter writes it
        zarr.consolidate_metadata(path / store)


def wider_replay(path: Path) -> None:
    for name in ("state", "next_state"):
        values = zarr.open_array(path / "replay.zarr" / name, mode="r")[:]
        rewrite(path, "replay.zarr", name, np.concatenate([values, values[:, :1]], 1))


def float_greedy(path: Path) -> None:
    values = zarr.open_array(path / "decisions.zarr" / "greedy", mode="r")[:]
    rewrite(path, "decisions.zarr", "greedy", values.astype(np.float32) + 0.5)


def greedy_at(value: int, update: int):
    def change(path: Path) -> None:
        zarr.open_array(path / "decisions.zarr" / "greedy", mode="r+")[update, 0, 1] = value
    return change


def nan_weights(path: Path) -> None:
    zarr.open_array(path / "checkpoints.zarr" / "w1", mode="r+")[2:, 1] = np.nan


STORED = {  # arrays a tool other than RunWriter wrote straight into zarr
    "replay": (wider_replay, "replay.zarr/state holds 5 values per transition but task.state "
                             "lists 4 variables (x, x_dot, theta, theta_dot): state_dim is the "
                             "number of task.state variables"),
    "float-greedy": (float_greedy, "decisions.zarr/greedy is stored as float32: action indices "
                                   "are integers (int8, each an index of action_space.values)"),
    "float-declared": (lambda path: edit(path, lambda m: m["stores"]["decisions.zarr"]["arrays"]
                                         ["greedy"].update(dtype="float32")),
                       "decisions.zarr/greedy is declared float32: action indices are integers"),
}
KINDS_ON_DISK = {  # the cnn and actor-critics declarations, edited after a good write
    "cnn-gelu": ("cnn", set_model(conv_activation="gelu"),
                 "decision_model.conv_activation is 'gelu', which the cnn kind does not know"),
    "cnn-outputs": ("cnn", lambda m: m["action_space"].update(values=[-1.0, 1.0]),
                    "checkpoints.zarr/out_w is [8, 3] per member: decision_model.dense[1] "
                    "weights are [8, 2] (one Q per action)"),
    "ac-members": ("actor-critics", lambda m: m.update(ensemble_size=3),
                   "checkpoints.zarr/critic_w0 has 2 members but run.json says ensemble_size 3"),
    "ac-combine": ("actor-critics", set_model(combine="max"),
                   "decision_model.combine is 'max', which the actor-critics kind does not know"),
}
READ_TIME = {  # the records' values: refused where they are read (analyze, check's full form)
    "greedy-7": (greedy_at(7, 3), "decisions.zarr/greedy holds action index 7 at update 3, "
                                  "outside 0..2 (the 3 actions of action_space.values): fix the "
                                  "writer and record the run again"),
    "greedy-negative": (greedy_at(-1, 1), "decisions.zarr/greedy holds action index -1 at "
                                          "update 1, outside 0..2 (the 3 actions of "
                                          "action_space.values): fix the writer and record "
                                          "the run again"),
}
NOTED = ("nan-noted", "nan-unnoted")
"""Runs whose member 1 has NaN weights from update 2: kept, not refused (the analysis gives a
member without finite Q no vote); ``nan-noted`` written by RunWriter (run.json non_finite),
``nan-unnoted`` by another tool."""
REFUSED = {**{n: e for n, (_, e) in BAD_RUNS.items()},
           "torch": "transpose Linear.weight: the format keeps [fan_in, fan_out]",
           **{n: e for n, (_, e) in STORED.items()},
           **{n: e for n, (_, _, e) in KINDS_ON_DISK.items()}}
"""Every bad run on disk open_run refuses, with (part of) its one line."""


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
    for name, (change, _) in {**STORED, **READ_TIME}.items():
        change(write_run(root / name, updates=5, probes=PROBES, checkpoint_every=2))
    rng = np.random.default_rng(0)
    for name, (kind, change, _) in KINDS_ON_DISK.items():
        table = CNN_ARRAYS if kind == "cnn" else AC_ARRAYS
        with create_kind(kind, root / name) as run:
            for update in range(2):
                run.add_update({n: 0.01 * rng.normal(size=s).astype(np.float32)
                                for n, (s, _) in table.items()}, step=update)
                run.add_transition(np.zeros(len(_state(kind))), 0.0, 0.0,
                                   np.zeros(len(_state(kind))))
        edit(root / name, change)
    with pytest.warns(RuntimeWarning, match="not finite"):
        write_run(root / "nan-noted", members=3, specs=arrays(3), nan_member=1)
    nan_weights(write_run(root / "nan-unnoted", members=3, specs=arrays(3)))
    return root


def _state(kind: str) -> list:
    return (PIXELS if kind == "cnn" else PENDULUM).to_meta()["state"]


def after_run(message: str) -> str:
    """A one-line refusal without the run it names (a path, or analyze's run name)."""
    return message.split(": ", 1)[1]


@pytest.mark.parametrize("name", REFUSED)
def test_open_run_and_check_give_the_writers_refusal(bad_runs, name):
    path = bad_runs / name
    with pytest.raises(vol.RunError) as error:
        vol.open_run(path)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and "\n" not in message and "damage" not in message
    assert REFUSED[name] in message and "copy" not in message
    result = check_run_folder(path, name)
    assert result.state == "unreadable" and result.detail == message


@pytest.mark.parametrize("name", READ_TIME)
def test_bad_record_values_are_refused_where_they_are_read_in_the_same_words(bad_runs, name):
    path = bad_runs / name
    run = vol.open_run(path)  # the quick check reads no record (as no chunk is decoded)
    with pytest.raises(vol.RunError) as error:
        vol.probe_decisions(run, source="records")
    result = check_run_folder(path, name)  # the full check reads every one
    assert result.state == "unreadable" and result.detail == f"{path}: {READ_TIME[name][1]}"
    assert after_run(str(error.value)) == after_run(result.detail)


@pytest.mark.parametrize("name", NOTED)
def test_non_finite_members_are_noted_not_refused(bad_runs, name):
    meta = json.loads((bad_runs / name / "run.json").read_text())
    assert meta.get("non_finite") == ({"update": 2, "members": [1]} if name == "nan-noted"
                                      else None)
    assert check_run_folder(bad_runs / name).state == "complete"
    q = vol.q_values_at_states(vol.open_run(bad_runs / name), PROBES, updates=[3])
    assert np.isnan(vol.greedy_actions(q).isel(member=1).values).all()
    assert int(vol.majority_size(q).max()) <= 2


@pytest.mark.parametrize("name", [*REFUSED, *READ_TIME, *NOTED])
def test_analyze_gives_each_bad_run_one_line_as_check_and_open_run_do(bad_runs, name, capsys,
                                                                      tmp_path):
    from volatility.cli.main import main

    path = bad_runs / name
    code = main(["analyze", str(path), "--window", "all", "--out", str(tmp_path / "out"),
                 "--no-progress"])  # a bug would raise here: a traceback
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    result = check_run_folder(path, name)
    if name in NOTED:
        assert code == 0 and not errors and result.state == "complete"
        return
    assert code == 2 and len(errors) == 1, err
    assert errors[0].startswith("volatility analyze: error: ")
    line = errors[0].removeprefix("volatility analyze: error: ")
    assert "damage" not in line and "copy" not in line
    assert result.state == "unreadable" and after_run(line) == after_run(result.detail)
    if name in REFUSED:
        with pytest.raises(vol.RunError) as error:
            vol.open_run(path)
        assert line == str(error.value)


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
    assert set(lines) == {*REFUSED, *READ_TIME}
    for name, detail in lines.items():
        if name in READ_TIME:
            assert detail == f"{bad_runs / name}: {READ_TIME[name][1]}"
            continue
        with pytest.raises(vol.RunError) as error:
            vol.open_run(bad_runs / name)
        assert detail == str(error.value)
    for name in NOTED:
        assert f"{name}: complete" in done.stdout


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
