"""One checker of a run's declarations: ``run.json``'s ``task``, ``action_space`` and
``decision_model`` against each other and against the arrays the run declares.

A *declaration mistake* is a ``run.json`` (or what :class:`agents.core.store.RunWriter` is
given) that disagrees with itself: an activation no reader knows, ``layers`` that do not chain
or disagree with the stored arrays, weights stored torch-style ``[out, in]``, an input scale of
0, more outputs than actions, a member count that is not ``ensemble_size``, probe states of the
wrong width. It is not *damage* (bytes on disk that disagree with what run.json promises,
:mod:`agents.core.integrity`): the fix is in the writer, never a copy of the run.

:func:`check_declaration` is the one check: the writer runs it before it creates a run (with the
shapes the learner declares), and the readers (``volatility``: ``open_run``, ``volatility
check``, each decision model's ``from_meta``) run it on every run they open (with the shapes of
the arrays on disk), so they agree on every run, in the same words. :func:`check_update` and
:func:`non_finite_members` check one update's arrays as the writer buffers them.

Every refusal is one :class:`DeclarationError` line naming the field, its value and the fix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from agents.core.layout import row_dim
from agents.core.nets import ACTIVATIONS

__all__ = ["DeclarationError", "MODEL_KINDS", "KIND_ALIASES", "ACTOR_OUTPUTS", "COMBINES",
           "check_declaration", "check_stored_arrays", "check_update", "non_finite_members",
           "default_inputs", "Shapes", "Dtypes", "INDEX_RECORDS"]

MODEL_KINDS = ("mlp", "cnn", "actor-critics")
"""The decision-model kinds the format defines (``docs/run-format.md``); others are checked by
the reader that registers them."""
KIND_ALIASES = {"ddpg": "actor-critics"}
"""Old names of kinds, read as the kind they name."""
ACTOR_OUTPUTS = ("tanh", "identity")
"""An actor's output layers (``decision_model.actor.output``)."""
COMBINES = ("mean", "median")
"""How the crowd combines its critics (``decision_model.combine``)."""
Shapes = Mapping[str, Mapping[str, Sequence[int]]]
"""``store -> array -> shape``: a row array's shape after its row dim (as
:class:`agents.core.layout.ArraySpec` declares it), a fixed array's whole shape."""
Dtypes = Mapping[str, Mapping[str, str]]
"""``store -> array -> dtype`` of the arrays as stored."""
INDEX_RECORDS = ("greedy", "decision")
"""The decision-record arrays that hold action indices."""
TRANSPOSE_FIX = "transpose Linear.weight: the format keeps [fan_in, fan_out]"


class DeclarationError(ValueError):
    """A run's declarations disagree with each other (one line: the field, the value, the
    fix). Never damage: the run's files hold what the writer was told to write."""


def _pairs(value: Any, field: str) -> tuple[tuple[int, int], ...]:
    """``[[fan_in, fan_out], ...]`` as integer pairs, each at least 1."""
    try:
        layers = tuple((int(a), int(b)) for a, b in value)
        if not layers or any(a < 1 or b < 1 or isinstance(a, bool) for a, b in layers):
            raise ValueError
    except (TypeError, ValueError):
        raise DeclarationError(f"{field} is {value!r}: it must be a non-empty list of [fan_in, "
                               "fan_out] pairs of positive integers, one per layer") from None
    return layers


def _chain(layers: Sequence[tuple[int, int]], field: str) -> None:
    for k in range(len(layers) - 1):
        if layers[k][1] != layers[k + 1][0]:
            raise DeclarationError(
                f"{field} {[list(x) for x in layers]} do not chain: layer {k} gives "
                f"{layers[k][1]} units but layer {k + 1} takes {layers[k + 1][0]}; each layer's "
                "fan_in is the fan_out of the layer before")


def _activation(value: Any, field: str, known: Sequence[str], kind: str) -> str:
    if isinstance(value, str) and value in known:
        return value
    hint = ""
    if isinstance(value, str) and value.lower() in known:
        hint = f" (names are lower case: {value.lower()!r})"
    raise DeclarationError(
        f"{field} is {value!r}, which the {kind} kind does not know{hint}: it knows "
        f"{', '.join(known)}; declare one of them (or record the network's decisions instead "
        "of its weights)")


def _names(value: Any, field: str) -> list[str]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(n, str) and n for n in value):
        raise DeclarationError(f"{field} is {value!r}: it must be a list of array names")
    return list(value)


def _space(meta: Mapping[str, Any], kind: str, want: str) -> dict[str, Any]:
    space = meta.get("action_space") if isinstance(meta.get("action_space"), dict) else {}
    if space.get("kind") != want:
        raise DeclarationError(
            f"the {kind} decision model needs a {want} action_space, got kind "
            f"{space.get('kind')!r}: declare action_space kind {want!r}, or the decision model "
            "of the actions the agent takes")
    return space


def _state_names(meta: Mapping[str, Any]) -> list[str]:
    task = meta.get("task") if isinstance(meta.get("task"), dict) else {}
    state = task.get("state") if isinstance(task.get("state"), list) else []
    return [str(v.get("name")) if isinstance(v, dict) else str(v) for v in state]


def _arrays(meta: Mapping[str, Any], store: str) -> dict[str, Any]:
    stores = meta.get("stores") if isinstance(meta.get("stores"), dict) else {}
    entry = stores.get(store) if isinstance(stores.get(store), dict) else {}
    arrays = entry.get("arrays")
    return arrays if isinstance(arrays, dict) else {}


def _dims(meta: Mapping[str, Any], store: str, name: str) -> list[str] | None:
    entry = _arrays(meta, store).get(name)
    dims = entry.get("dims") if isinstance(entry, dict) else None
    return list(dims) if isinstance(dims, list) else None


def _after_row(meta: Mapping[str, Any], store: str, name: str) -> list[str] | None:
    """The dims of ``store/name`` that its shape in :data:`Shapes` covers: after the row dim
    for a row array, all of them for a fixed one."""
    dims = _dims(meta, store, name)
    stores = meta.get("stores") if isinstance(meta.get("stores"), dict) else {}
    if dims and dims[0] == row_dim(stores.get(store) or {}):
        return dims[1:]
    return dims


def default_inputs(meta: Mapping[str, Any], action_input: bool) -> list[dict[str, Any]]:
    """``decision_model.inputs`` of an ``mlp`` whose inputs are the raw state variables (and
    the raw action value when ``action_input``): ``{"name": ..., "scale": 1.0}`` each."""
    names = _state_names(meta) + (["action"] if action_input else [])
    return [{"name": n, "scale": 1.0} for n in names]


# --- each kind's declarations (run.json alone) ------------------------------------------------


def _mlp(meta: Mapping[str, Any], net: dict[str, Any]) -> dict[str, tuple]:
    """The ``mlp`` kind; returns each parameter's shape per member."""
    space = _space(meta, "mlp", "discrete")
    layers = _pairs(net.get("layers"), "decision_model.layers")
    _chain(layers, "decision_model.layers")
    _activation(net.get("activation", "tanh"), "decision_model.activation", tuple(ACTIVATIONS),
                "mlp")
    names = _names(net.get("parameters") or [f"{k}{i}" for i in range(len(layers))
                                             for k in "wb"], "decision_model.parameters")
    if len(names) != 2 * len(layers):
        raise DeclarationError(
            f"decision_model.parameters lists {len(names)} arrays ({', '.join(names)}) for "
            f"{len(layers)} layers: it names two per layer, in order (w0, b0, w1, b1, ...)")
    action_input = net.get("action_input", True)
    if isinstance(action_input, int) and action_input in (0, 1):  # true, false (or 1, 0)
        action_input = bool(action_input)
    else:
        raise DeclarationError(f"decision_model.action_input is {action_input!r}: true (the "
                               "action is the last input, one Q out) or false (one Q per action)")
    actions = list(space.get("values") or [])
    n_state, n_in, n_out = len(_state_names(meta)), layers[0][0], layers[-1][1]
    inputs = net.get("inputs")
    if not isinstance(inputs, list):
        raise DeclarationError(f"decision_model.inputs is {inputs!r}: it must list one "
                               "{name, scale} per network input, in order")
    if len(inputs) != n_in:
        raise DeclarationError(
            f"decision_model.inputs lists {len(inputs)} inputs for a first layer of {n_in} "
            f"(layers[0] is {list(layers[0])}): one {{name, scale}} per network input")
    if n_in != n_state + int(action_input):
        raise DeclarationError(
            f"decision_model.layers[0] takes {n_in} inputs for {n_state} state variables "
            f"(task.state){' and the action (action_input true)' if action_input else ''}: "
            f"declare a first layer of {n_state + int(action_input)} inputs, or the task's "
            "state variables")
    for k, item in enumerate(inputs):
        if not isinstance(item, dict):
            raise DeclarationError(f"decision_model.inputs[{k}] is {item!r}: each input is a "
                                   "{name, scale} object")
        scale = item.get("scale", 1.0)
        try:
            value = float(scale)
        except (TypeError, ValueError):
            value = math.nan
        if scale is None or isinstance(scale, bool) or value == 0 or not math.isfinite(value):
            name = item.get("name")
            raise DeclarationError(
                f"decision_model.inputs[{k}] ({name!r}) has scale {scale!r}: the network sees "
                "value / scale, so a scale is a finite number other than 0 (1.0 for the raw "
                "value)")
    expected = 1 if action_input else len(actions)
    if n_out != expected:
        raise DeclarationError(
            f"decision_model.layers ends in {n_out} outputs for {len(actions)} actions "
            f"(action_space.values) with action_input {str(action_input).lower()}: the last "
            f"layer gives {expected} ({'Q(s, a)' if action_input else 'one Q per action'})")
    shapes = {}
    for i, (fan_in, fan_out) in enumerate(layers):
        shapes[names[2 * i]] = ((fan_in, fan_out), f"decision_model.layers[{i}]")
        shapes[names[2 * i + 1]] = ((fan_out,), f"decision_model.layers[{i}]")
    return shapes


def _cnn(meta: Mapping[str, Any], net: dict[str, Any]) -> dict[str, tuple]:
    """The ``cnn`` kind: the convolutions' and the dense layers' declarations."""
    space = _space(meta, "cnn", "discrete")
    try:
        conv = [(c["weights"], c["bias"], c.get("stride", 1)) for c in net["conv"]]
        dense = [(w, b) for w, b in net["dense"]]
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise DeclarationError(f"decision_model lacks or mangles {error} (conv: [{{weights, "
                               "bias, stride}}, ...], dense: [[w, b], ...])") from None
    if not conv or not dense:
        raise DeclarationError("decision_model needs at least one conv and one dense layer, "
                               f"got {len(conv)} conv and {len(dense)} dense")
    for k, (_, _, stride) in enumerate(conv):
        if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
            raise DeclarationError(f"decision_model.conv[{k}].stride is {stride!r}: an "
                                   "integer of 1 or more")
    for key, default in (("conv_activation", "relu"), ("dense_activation", "tanh")):
        _activation(net.get(key, default), f"decision_model.{key}", tuple(ACTIVATIONS), "cnn")
    trunk = [n for c in conv for n in c[:2]]
    used = trunk + [n for pair in dense for n in pair]
    names = _names(net.get("parameters") or used, "decision_model.parameters")
    shared = _names(net.get("shared", trunk), "decision_model.shared")
    _names(used, "decision_model conv and dense")
    missing = [n for n in used if n not in names]
    if missing:
        raise DeclarationError(f"decision_model uses {', '.join(missing)}, which are not among "
                               f"its parameters ({', '.join(names)}): list every array it uses")
    if set(shared) != set(trunk):
        raise DeclarationError(
            f"decision_model.shared is {sorted(shared)}: the cnn kind shares exactly the "
            f"convolutions' arrays ({sorted(trunk)}) and keeps one head per member")
    observation = net.get("observation") or {}
    scale = observation.get("scale", 1.0 / 255.0) if isinstance(observation, dict) else None
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or \
            not math.isfinite(scale) or scale == 0:
        raise DeclarationError(f"decision_model.observation.scale is {scale!r}: the network "
                               "sees grey level * scale, a finite number other than 0 (1/255)")
    for name in used:
        dims = _dims(meta, "checkpoints.zarr", name)
        if dims is not None and ("member" in dims) == (name in trunk):
            raise DeclarationError(
                f"stores checkpoints.zarr/{name} has dims {dims}, "
                f"{'with' if name in trunk else 'without'} a member dimension: the "
                "convolutions are shared (no member), the dense layers one per member")
    if not space.get("values"):
        raise DeclarationError("action_space.values is empty: list the action values")
    return {}


def _actor_critics(meta: Mapping[str, Any], net: dict[str, Any]) -> dict[str, tuple]:
    """The ``actor-critics`` kind (one actor, a crowd of critics; box actions)."""
    space = _space(meta, "actor-critics", "box")
    try:
        actor, critic = dict(net["actor"]), dict(net["critic"])
        low = [float(v) for v in actor.get("action_low", space["low"])]
        high = [float(v) for v in actor.get("action_high", space["high"])]
        action_layer = int(critic.get("action_layer", 1))
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise DeclarationError(f"decision_model lacks or mangles {error} (actor and critic: "
                               "{layers, activation, parameters, ...})") from None
    parts = {}
    for what, part in (("actor", actor), ("critic", critic)):
        layers = _pairs(part.get("layers"), f"decision_model.{what}.layers")
        names = [str(n) for n in _names(part.get("parameters"),
                                        f"decision_model.{what}.parameters")]
        if len(names) != 2 * len(layers):
            raise DeclarationError(f"decision_model.{what}.parameters lists {len(names)} "
                                   f"arrays for {len(layers)} {what} layers: two per layer")
        _activation(part.get("activation", "relu"), f"decision_model.{what}.activation",
                    tuple(ACTIVATIONS), "actor-critics")
        parts[what] = (layers, names)
    _activation(actor.get("output", "tanh"), "decision_model.actor.output", ACTOR_OUTPUTS,
                "actor-critics")
    (actor_layers, actor_names), (critic_layers, critic_names) = parts["actor"], parts["critic"]
    n_state, n_action = len(_state_names(meta)), len(low)
    if len(high) != n_action or not all(math.isfinite(v) for v in low + high) or \
            any(a > b for a, b in zip(low, high)):
        raise DeclarationError(f"decision_model.actor.action_low/action_high are {low} .. "
                               f"{high}: declare finite bounds of one length, low <= high")
    if actor_layers[0][0] != n_state or actor_layers[-1][1] != n_action:
        raise DeclarationError(
            f"decision_model.actor.layers is {[list(x) for x in actor_layers]} for {n_state} "
            f"state variables and {n_action} action components: the actor takes the state "
            "and gives the action")
    _chain(actor_layers, "decision_model.actor.layers")
    if not 0 <= action_layer < len(critic_layers):
        raise DeclarationError(f"decision_model.critic.action_layer is {action_layer}, outside "
                               f"its {len(critic_layers)} critic layers: declare the layer "
                               "the action joins the input of (0 for the first)")
    fan_in = [n_state] + [b for _, b in critic_layers[:-1]]
    fan_in[action_layer] += n_action
    if [a for a, _ in critic_layers] != fan_in or critic_layers[-1][1] != 1:
        raise DeclarationError(
            f"decision_model.critic.layers is {[list(x) for x in critic_layers]}: declare "
            f"inputs {fan_in} ({n_state} state variables, the {n_action} action components "
            f"joining layer {action_layer}) and one output (Q)")
    combine = net.get("combine", "mean")
    if combine not in COMBINES:
        raise DeclarationError(f"decision_model.combine is {combine!r}, which the "
                               f"actor-critics kind does not know: declare one of "
                               f"{', '.join(COMBINES)}")
    shared = net.get("shared", actor_names)
    if not isinstance(shared, list) or sorted(map(str, shared)) != sorted(actor_names):
        raise DeclarationError(f"decision_model.shared is {shared!r}: the actor-critics kind "
                               f"shares exactly the actor's arrays ({sorted(actor_names)})")
    listed = net.get("parameters")
    if listed is not None and (not isinstance(listed, list) or
                               sorted(map(str, listed)) != sorted(actor_names + critic_names)):
        raise DeclarationError("decision_model.parameters lists arrays other than its actor's "
                               "and critics'")
    shapes = {}
    for what, (layers, names) in parts.items():
        for i, (a, b) in enumerate(layers):
            field = f"decision_model.{what}.layers[{i}]"
            shapes[names[2 * i]], shapes[names[2 * i + 1]] = ((a, b), field), ((b,), field)
    return shapes


KIND_CHECKS = {"mlp": _mlp, "cnn": _cnn, "actor-critics": _actor_critics}


# --- against the arrays --------------------------------------------------------------------


def _members(meta: Mapping[str, Any], shapes: Shapes) -> None:
    """Every ``member`` dimension of a declared array holds ``ensemble_size`` entries."""
    members = meta.get("ensemble_size")
    for store, arrays in shapes.items():
        for name, shape in arrays.items():
            dims = _after_row(meta, store, name)
            if not dims or "member" not in dims or len(dims) != len(shape):
                continue  # no member, or an array that disagrees with its own dims (damage)
            held = int(shape[dims.index("member")])
            if held != members:
                raise DeclarationError(
                    f"{store}/{name} has {held} members but run.json says ensemble_size "
                    f"{members}: declare ensemble_size {held}, or give every member's arrays")


def _parameter_shapes(meta: Mapping[str, Any], expected: dict[str, tuple],
                      shapes: Shapes) -> None:
    """The decision model's parameters as its layers say (per member; torch's ``[out, in]``
    weights named with the fix)."""
    for name, (want, field) in expected.items():
        shape = _per_member(meta, name, shapes)
        if shape is None or tuple(shape) == tuple(want):
            continue
        if len(want) == 2 and tuple(shape) == tuple(want)[::-1]:
            raise DeclarationError(
                f"checkpoints.zarr/{name} is {shape} per member, but {field} is {list(want)}: "
                f"it is stored [out, in]; {TRANSPOSE_FIX}")
        raise DeclarationError(
            f"checkpoints.zarr/{name} is {shape} per member, but {field} makes it "
            f"{list(want)}: declare the layers the arrays hold")


def _per_member(meta: Mapping[str, Any], name: str, shapes: Shapes) -> list[int] | None:
    """``checkpoints.zarr/name``'s shape per member (the ``member`` dim taken out), if known."""
    shape = shapes.get("checkpoints.zarr", {}).get(name)
    if shape is None:
        return None
    dims, shape = _after_row(meta, "checkpoints.zarr", name) or [], list(shape)
    if "member" in dims and len(dims) == len(shape):
        del shape[dims.index("member")]
    return shape


def _cnn_shapes(meta: Mapping[str, Any], net: dict[str, Any], shapes: Shapes) -> None:
    """The ``cnn`` arrays chain: convolutions ``[out, in, kh, kw]`` (the first's ``in`` the
    frames), dense layers ``[fan_in, fan_out]`` per member, the last one Q per action."""
    frames = (net.get("observation") or {}).get("frames")
    channels = frames if isinstance(frames, int) and not isinstance(frames, bool) else None
    for k, c in enumerate(net["conv"]):
        w, b = _per_member(meta, c["weights"], shapes), _per_member(meta, c["bias"], shapes)
        if w is None:
            continue
        if len(w) != 4 or (channels is not None and w[1] != channels):
            raise DeclarationError(
                f"checkpoints.zarr/{c['weights']} is {w}: decision_model.conv[{k}] weights are "
                f"[out, in, kh, kw]{f' with in {channels}' if channels is not None else ''} "
                "(the frames, then the channels of the convolution before)")
        if b is not None and b != [w[0]]:
            raise DeclarationError(f"checkpoints.zarr/{c['bias']} is {b}: the bias of "
                                   f"decision_model.conv[{k}] is [{w[0]}], one per channel")
        channels = w[0]
    fan_in, before = None, None
    n_actions = len((meta.get("action_space") or {}).get("values") or [])
    for k, (wn, bn) in enumerate(net["dense"]):
        w, b = _per_member(meta, wn, shapes), _per_member(meta, bn, shapes)
        if w is None:
            fan_in = None
            continue
        last = k == len(net["dense"]) - 1
        if before is not None and len(w) == 2 and w[0] != fan_in and w[0] == before[1][0]:
            raise DeclarationError(f"checkpoints.zarr/{before[0]} is {before[1]} per member, "
                                   f"but {wn} takes {w[0]}: it is stored [out, in]; "
                                   f"{TRANSPOSE_FIX}")
        before = (wn, w)
        if len(w) != 2 or (fan_in is not None and w[0] != fan_in) or (last and
                                                                    w[1] != n_actions):
            want = f"[{fan_in if fan_in is not None else 'fan_in'}, " \
                   f"{n_actions if last else 'fan_out'}]"
            hint = f"; {TRANSPOSE_FIX}" if len(w) == 2 and last and w[0] == n_actions else ""
            raise DeclarationError(
                f"checkpoints.zarr/{wn} is {w} per member: decision_model.dense[{k}] weights "
                f"are {want}{' (one Q per action)' if last else ''}{hint}")
        if b is not None and b != [w[1]]:
            hint = f" ({wn} is {w}: stored [out, in]; {TRANSPOSE_FIX})" if b == [w[0]] else ""
            raise DeclarationError(f"checkpoints.zarr/{bn} is {b} per member: the bias of "
                                   f"decision_model.dense[{k}] is [{w[1]}]{hint}")
        fan_in = w[1]


def _replay(meta: Mapping[str, Any], shapes: Shapes) -> None:
    """The replay's states hold one value per ``task.state`` variable (the ``state_dim`` the
    writer was given)."""
    names = _state_names(meta)
    for name in ("state", "next_state"):
        shape = shapes.get("replay.zarr", {}).get(name)
        if shape is None or not names or _after_row(meta, "replay.zarr", name) != ["variable"] \
                or len(shape) != 1 or shape[0] == len(names):
            continue
        raise DeclarationError(
            f"replay.zarr/{name} holds {shape[0]} values per transition but task.state lists "
            f"{len(names)} variables ({', '.join(names)}): state_dim is the number of "
            "task.state variables; store one value per variable")


def _integer(dtype: Any) -> bool:
    try:
        return np.dtype(dtype).kind in "iu"
    except TypeError:
        return False


def _records(meta: Mapping[str, Any], shapes: Shapes, dtypes: Dtypes | None = None) -> None:
    """The decision records' probe states are ``[P, state variables]``, every record
    array's ``probe``, ``action`` and ``action_dim`` dimensions agree with them and the
    actions, and the recorded action indices (:data:`INDEX_RECORDS`) are integers, declared
    and (``dtypes``) stored."""
    records = meta.get("decision_records")
    if not isinstance(records, dict) or not isinstance(records.get("store"), str):
        return
    store = records["store"]
    declared = _arrays(meta, store)
    for name in INDEX_RECORDS:
        entry = declared.get(name) if isinstance(declared.get(name), dict) else {}
        for how, dtype in (("declared", entry.get("dtype")),
                           ("stored as", (dtypes or {}).get(store, {}).get(name))):
            if dtype is not None and not _integer(dtype):
                raise DeclarationError(
                    f"{store}/{name} is {how} {dtype}: action indices are integers (int8, "
                    "each an index of action_space.values); write argmax(q) as an integer "
                    "array")
    arrays = shapes.get(store, {})
    probe = records.get("probe") or "probe_state"
    n_state = len(_state_names(meta))
    probes = None
    if probe in arrays:
        shape = list(arrays[probe])
        if len(shape) != 2 or shape[1] != n_state:
            raise DeclarationError(
                f"{store}/{probe} (the probe states) is {shape}: probe states are "
                f"[P, {n_state}], one value per task.state variable")
        probes = shape[0]
    space = meta.get("action_space") if isinstance(meta.get("action_space"), dict) else {}
    sizes = {"probe": probes, "action": len(space.get("values") or []) or None,
             "action_dim": len(space.get("low") or []) or None}
    for name, shape in arrays.items():
        dims = _after_row(meta, store, name)
        if name == probe or not dims or len(dims) != len(shape):
            continue
        for dim, held in zip(dims, shape):
            want = sizes.get(dim)
            if want is not None and held != want:
                what = {"probe": f"the {want} probe states of {probe}",
                        "action": f"the {want} actions of action_space.values",
                        "action_dim": f"the {want} action components"}[dim]
                raise DeclarationError(f"{store}/{name} has {held} along {dim}, not {what}")


def check_declaration(meta: Mapping[str, Any], shapes: Shapes | None = None,
                      dtypes: Dtypes | None = None) -> None:
    """Raise :class:`DeclarationError` (one line) unless ``meta``'s declarations agree.

    ``meta`` is a version-2 ``run.json`` that passed :func:`agents.core.format.check_meta`. Its
    ``decision_model`` is checked against ``task`` and ``action_space`` (kinds of
    :data:`MODEL_KINDS`; another kind is left to the reader that registers it), every
    parameter is declared in ``stores``; with ``shapes`` (:data:`Shapes`: what the learner
    declares, or the arrays on disk) every ``member`` dimension holds ``ensemble_size``, each
    parameter has the shape its layers give (torch-style ``[out, in]`` weights named), the
    replay's states and the decision records' probe states are one value per state variable;
    the recorded action indices are integers (as declared, and with ``dtypes``, as stored).
    """
    net = meta.get("decision_model")
    kind = net.get("kind") if isinstance(net, dict) else None
    if not isinstance(kind, str) or not kind:
        raise DeclarationError(f"decision_model is {net!r}: it must be an object with a kind "
                               f"({', '.join(MODEL_KINDS)})")
    check = KIND_CHECKS.get(KIND_ALIASES.get(kind, kind))
    expected = check(meta, net) if check is not None else {}
    if check is not None:
        declared = _arrays(meta, "checkpoints.zarr")
        listed = net.get("parameters") or list(expected)
        absent = [n for n in listed if isinstance(n, str) and n not in declared]
        if declared and absent:
            raise DeclarationError(
                f"decision_model.parameters names {', '.join(absent)}, which stores "
                f"checkpoints.zarr does not declare ({', '.join(declared)}): declare every "
                "array the model reads")
    if shapes is None:
        return
    _members(meta, shapes)
    _parameter_shapes(meta, expected, shapes)
    if check is _cnn:
        _cnn_shapes(meta, net, shapes)
    _replay(meta, shapes)
    _records(meta, shapes, dtypes)


def check_stored_arrays(meta: Mapping[str, Any], shapes: Shapes,
                        dtypes: Dtypes | None = None) -> None:
    """The part of :func:`check_declaration` that holds for any run whatever its decision
    model says (and however old its ``run.json``): every ``member`` dimension holds
    ``ensemble_size``, the replay's states and the probe states one value per ``task.state``
    variable, the recorded action indices are integers. ``train --resume`` checks this much
    (:func:`agents.core.integrity.check_run`): the readers check the rest."""
    _members(meta, shapes)
    _replay(meta, shapes)
    _records(meta, shapes, dtypes)


# --- one update --------------------------------------------------------------------------------


def check_update(store: str, name: str, value: np.ndarray, shape: Sequence[int], dtype: str,
                 actions: int | None = None) -> None:
    """One array of an update as the learner declared it: its ``shape`` (after the row dim),
    a number type (integers where ``dtype`` is an integer type), and, for the action indices
    of decision records (``greedy``, ``decision``; ``actions`` of them), every value an index
    of an action."""
    where = f"add_update: {'decisions' if store == 'decisions.zarr' else 'arrays'}[{name!r}]"
    if tuple(value.shape) != tuple(shape):
        hint = ""
        if len(shape) >= 2 and tuple(value.shape) == (*shape[:-2], shape[-1], shape[-2]):
            hint = f"; {TRANSPOSE_FIX}"
        raise DeclarationError(f"{where} is {list(value.shape)}, declared {list(shape)}{hint}")
    want = np.dtype(dtype)
    if value.dtype.kind not in "biuf":
        raise DeclarationError(f"{where} has dtype {value.dtype}: it holds numbers ({want})")
    if want.kind in "iu" and value.dtype.kind not in "biu":
        raise DeclarationError(
            f"{where} has dtype {value.dtype}, declared {want}: "
            f"{'action indices are' if actions else 'it holds'} integers; pass "
            f"{'argmax(q) as an integer array' if actions else f'an {want} array'}")
    if actions is not None and value.size:
        bad = (value < 0) | (value >= actions)
        if bad.any():
            at = tuple(int(i) for i in np.argwhere(bad)[0])
            raise DeclarationError(
                f"{where} holds {int(value[at])} at {list(at)}: action indices lie in "
                f"0..{actions - 1} (action_space.values has {actions})")
    if want.kind in "iu" and value.size:
        info = np.iinfo(want)
        if value.min() < info.min or value.max() > info.max:
            raise DeclarationError(f"{where} holds values outside {want} "
                                   f"({info.min}..{info.max})")


def non_finite_members(arrays: Mapping[str, np.ndarray], dims: Mapping[str, Sequence[str]],
                       members: int) -> list[int]:
    """The members (indices) whose weights in ``arrays`` (``name -> value``, the dims after the
    row dim in ``dims``) hold a NaN or an infinity; an array shared by the members (no
    ``member`` dim) that is not finite makes every member so."""
    bad = np.zeros(members, dtype=bool)
    for name, value in arrays.items():
        if value.dtype.kind != "f" or np.isfinite(value).all():
            continue
        names = list(dims[name])
        if "member" not in names:
            bad[:] = True
            continue
        per = np.moveaxis(np.isfinite(value), names.index("member"), 0).reshape(members, -1)
        bad |= ~per.all(1)
    return [int(m) for m in np.flatnonzero(bad)]
