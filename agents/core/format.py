"""What a run.json must hold, by format version, checked in one place; v1 read as v2.

:func:`check_meta` checks a run.json field by field, for every version this package knows
(:data:`KNOWN_VERSIONS`); both the reader (``volatility``) and a resuming writer use it.
:func:`upgrade_meta` gives the version-2 shape of a version-1 run.json (in memory: the arrays of
a v1 run are already what v2 describes), so everything past reading sees one shape. The format
is specified in ``docs/run-format.md``.
"""

from __future__ import annotations

import copy
import math
from typing import Any

__all__ = ["FORMAT", "FORMAT_VERSION", "KNOWN_VERSIONS", "MetaError", "check_meta",
           "upgrade_meta", "SWINGUP_V1_TASK"]

FORMAT = "crowd-volatility-run"
"""``run.json``'s ``format``."""
FORMAT_VERSION = 2
"""The format version this package writes (the newest it reads)."""
KNOWN_VERSIONS = (1, 2)
"""Every format version this package reads."""
COMMON = ("format", "format_version", "algorithm", "task", "seed", "ensemble_size", "status",
          "complete_updates", "counts", "config")
REQUIRED = {1: (*COMMON, "network"),
            2: (*COMMON, "action_space", "decision_model", "stores", "checkpoint_every")}
STATUSES = ("running", "complete", "failed", "diverged")
COUNT_KEYS = ("updates", "checkpoints", "decisions", "transitions", "episodes", "evaluations",
              "training_bytes", "evaluation_bytes", "flushes")

SWINGUP_V1_TASK: dict[str, Any] = {
    "id": "swingup",
    "env_id": "agents:CartPoleSwingUp-v0",
    "state": [{"name": "x", "units": "m", "wrap": None},
              {"name": "x_dot", "units": "m/s", "wrap": None},
              {"name": "theta", "units": "rad", "wrap": [-math.pi, math.pi]},
              {"name": "theta_dot", "units": "rad/s", "wrap": None}],
    "grid": {"theta": [-math.pi, math.pi, 64], "theta_dot": [-10.0, 10.0, 64]},
    "fixed": {"x": 0.0, "x_dot": 0.0},
    "reference_state": None,
    "start_state": [0.0, 0.0, math.pi, 0.0],
    "evaluation": {"steps": 2000, "solved_threshold": 1800.0},
}
"""The swing-up's task description as version 1 implied it (the defaults of
:func:`upgrade_meta`; ``settings`` comes from the run's ``config.physics``)."""
SWINGUP_V1_ACTION = {"kind": "discrete", "values": [-1.0, 0.0, 1.0], "name": "force",
                     "units": "N/unit"}


class MetaError(ValueError):
    """A ``run.json`` that breaks the format (a one-line message naming the file and the key)."""


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_names(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(n, str) and n for n in value)


def unknown_version(where: str, version: Any) -> MetaError:
    """The one-line refusal of a format version this package does not read."""
    known = ", ".join(map(str, KNOWN_VERSIONS))
    return MetaError(f"{where} has format version {version}; this version of crowd-volatility "
                     f"reads versions {known}: upgrade crowd-volatility "
                     "(pip install -U crowd-volatility)")


def check_meta(meta: Any, where: str) -> dict[str, Any]:
    """Check a parsed ``run.json`` (shown as ``where``) against its format version; raise
    :class:`MetaError` (one line).

    Every required key is present with the documented type (integers are integers, not strings
    or floats; counts are not negative; ``counts.updates`` equals ``complete_updates``), so
    readers and a resuming writer can use the values without further checks. A format version
    outside :data:`KNOWN_VERSIONS` is refused, naming the versions this reader knows. Returns
    ``meta`` as it is (version 1 stays version 1: see :func:`upgrade_meta`).
    """
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise MetaError(f"{where} is not a {FORMAT} file: it lacks \"format\": \"{FORMAT}\"")

    def bad(problem: str) -> MetaError:
        return MetaError(f"{where}: {problem} (see docs/run-format.md); fix the writer, or "
                         "restore the file from a copy of the run")

    version = meta.get("format_version")
    if version is None:
        raise MetaError(f"{where} lacks format_version (see docs/run-format.md)")
    if not _is_int(version):
        raise bad(f"format_version must be an integer, got {version!r}")
    if version not in KNOWN_VERSIONS:
        if version < 1:
            raise bad(f"format_version must be 1 or more, got {version}")
        raise unknown_version(where, version)
    missing = [k for k in REQUIRED[version] if k not in meta]
    if missing:
        raise MetaError(f"{where} lacks {', '.join(missing)} (format version {version}; see "
                        "docs/run-format.md)")
    for key in ("algorithm", "status", *(("task",) if version == 1 else ())):
        if not isinstance(meta[key], str) or not meta[key]:
            raise bad(f"{key} must be a non-empty string, got {meta[key]!r}")
    if meta["status"] not in STATUSES:
        raise bad(f"status {meta['status']!r} is unknown; this reader knows "
                  f"{', '.join(STATUSES)}")
    for key, low in (("seed", 0), ("ensemble_size", 1), ("complete_updates", 0)):
        if not _is_int(meta[key]) or meta[key] < low:
            raise bad(f"{key} must be an integer >= {low}, got {meta[key]!r}")
    counts = meta["counts"]
    if not isinstance(counts, dict):
        raise bad(f"counts must be an object, got {counts!r}")
    for key in COUNT_KEYS:
        if key in counts and (not _is_int(counts[key]) or counts[key] < 0):
            raise bad(f"counts.{key} must be an integer >= 0, got {counts[key]!r}")
    if "updates" in counts and counts["updates"] != meta["complete_updates"]:
        zero = "zero complete updates but " if meta["complete_updates"] == 0 else ""
        raise bad(f"{zero}complete_updates is {meta['complete_updates']} and counts.updates "
                  f"{counts['updates']}; they must agree")
    if not isinstance(meta["config"], dict):
        raise bad(f"config must be an object, got {meta['config']!r}")
    threshold = meta["config"].get("solved_threshold", math.inf)
    if not _is_number(threshold):
        raise bad(f"config.solved_threshold must be a number, got {threshold!r}")
    if version == 1:
        _check_v1(meta, bad)
    else:
        _check_v2(meta, bad)
    return meta


def _check_v1(meta: dict[str, Any], bad) -> None:
    if not isinstance(meta["network"], dict):
        raise bad(f"network must be an object, got {meta['network']!r}")
    env = meta.get("environment")
    if env is not None:
        if not isinstance(env, dict):
            raise bad(f"environment must be an object, got {env!r}")
        names = env.get("state_variables")
        if names is not None and (not _is_names(names) or not names):
            raise bad(f"environment.state_variables must be a list of names, got {names!r}")


def _check_state(task: dict[str, Any], bad) -> list[str]:
    state = task.get("state")
    if not isinstance(state, list) or not state:
        raise bad(f"task.state must be a non-empty list of {{name, units, wrap}}, got {state!r}")
    names = []
    for k, item in enumerate(state):
        if not isinstance(item, dict) or not isinstance(item.get("name"), str) or \
                not item["name"]:
            raise bad(f"task.state[{k}] must be an object with a non-empty name, got {item!r}")
        if not isinstance(item.get("units", ""), str):
            raise bad(f"task.state[{k}].units must be a string, got {item.get('units')!r}")
        wrap = item.get("wrap")
        if wrap is not None and not (isinstance(wrap, list) and len(wrap) == 2
                                     and all(_is_number(v) for v in wrap) and wrap[0] < wrap[1]):
            raise bad(f"task.state[{k}].wrap must be null or [low, high] with low < high, got "
                      f"{wrap!r}")
        names.append(item["name"])
    if len(set(names)) != len(names):
        raise bad(f"task.state names a variable twice: {names}")
    return names


def _check_task(task: Any, bad) -> None:
    if not isinstance(task, dict):
        raise bad(f"task must be an object (format version 2), got {task!r}")
    if not isinstance(task.get("id"), str) or not task["id"]:
        raise bad(f"task.id must be a non-empty string, got {task.get('id')!r}")
    if task.get("env_id") is not None and not isinstance(task["env_id"], str):
        raise bad(f"task.env_id must be a string or null, got {task['env_id']!r}")
    if not isinstance(task.get("settings", {}), dict):
        raise bad(f"task.settings must be an object, got {task.get('settings')!r}")
    kwargs = task.get("settings", {}).get("kwargs")
    if kwargs is not None and not (isinstance(kwargs, dict)
                                   and all(isinstance(k, str) for k in kwargs)):
        raise bad("task.settings.kwargs (the environment's keyword arguments) must be an "
                  f"object name -> value, got {kwargs!r}")
    names = _check_state(task, bad)
    grid = task.get("grid", {})
    if not isinstance(grid, dict):
        raise bad(f"task.grid must be an object name -> [low, high, points], got {grid!r}")
    for name, axis in grid.items():
        if name not in names:
            raise bad(f"task.grid names {name!r}, not a state variable ({', '.join(names)})")
        if not (isinstance(axis, list) and len(axis) == 3 and all(_is_number(v) for v in axis)
                and _is_int(axis[2]) and axis[2] >= 2 and axis[0] < axis[1]):
            raise bad(f"task.grid.{name} must be [low, high, points] with low < high and "
                      f"points >= 2, got {axis!r}")
    reference = task.get("reference_state")
    if reference is not None and not (isinstance(reference, list) and len(reference) == len(names)
                                      and all(_is_number(v) for v in reference)):
        raise bad(f"task.reference_state must be null or {len(names)} numbers, got "
                  f"{reference!r}")
    fixed = task.get("fixed", {})
    if fixed == "reference":
        if reference is None:
            raise bad("task.fixed is \"reference\" but task.reference_state is null")
    elif not isinstance(fixed, dict) or not all(k in names and _is_number(v)
                                                for k, v in fixed.items()):
        raise bad(f"task.fixed must be \"reference\" or an object state variable -> number, got "
                  f"{fixed!r}")
    start = task.get("start_state")
    if start is not None and not (isinstance(start, list) and len(start) == len(names)
                                  and all(_is_number(v) for v in start)):
        raise bad(f"task.start_state must be {len(names)} numbers, got {start!r}")
    if not isinstance(task.get("evaluation", {}), dict):
        raise bad(f"task.evaluation must be an object, got {task.get('evaluation')!r}")


def _check_action_space(space: Any, bad) -> None:
    if not isinstance(space, dict) or not isinstance(space.get("kind"), str) or \
            not space["kind"]:
        raise bad(f"action_space must be an object with a kind, got {space!r}")
    if space["kind"] == "discrete":
        values = space.get("values")
        if not isinstance(values, list) or not values or not all(_is_number(v) for v in values):
            raise bad(f"action_space.values must be a non-empty list of numbers, got {values!r}")
        if len(values) > 127:
            raise bad(f"action_space has {len(values)} values; at most 127 (int8 records)")
    elif space["kind"] == "box":
        low, high = space.get("low"), space.get("high")
        if not (isinstance(low, list) and isinstance(high, list) and low
                and len(low) == len(high) and all(map(_is_number, low + high))):
            raise bad(f"action_space low and high must be lists of numbers of one length, got "
                      f"{low!r} and {high!r}")


def _plain_name(name: Any) -> bool:
    """A name that is one path component: no separator, not ``.``/``..``, no control
    character (so that ``folder / name`` stays inside ``folder``)."""
    return isinstance(name, str) and name not in ("", ".", "..") and name.isprintable() and \
        not any(c in name for c in "/\\:") and not name.startswith("~")


def _check_stores(meta: dict[str, Any], bad) -> None:
    from agents.core.layout import STORE_NAMES

    stores, counts = meta["stores"], meta["counts"]
    if not isinstance(stores, dict) or "checkpoints.zarr" not in stores:
        raise bad("stores must be an object that declares checkpoints.zarr")
    for name in stores:  # each key is a folder of the run: only the format's own names
        if name not in STORE_NAMES:
            raise bad(f"stores names {name!r}, which is not a store of this format (a run "
                      f"holds only {', '.join(STORE_NAMES)}, inside its own folder)")
    for name, store in stores.items():
        arrays = store.get("arrays") if isinstance(store, dict) else None
        odd = [a for a in arrays if not _plain_name(a)] if isinstance(arrays, dict) else []
        if odd:
            raise bad(f"stores.{name}.arrays names {odd[0]!r}, which is not an array name "
                      "(one path component: no /, \\, .. or control character)")
        if not isinstance(store, dict) or not isinstance(store.get("rows"), str) or \
                not isinstance(store.get("arrays"), dict):
            raise bad(f"stores.{name} must be an object with rows (a counts key) and arrays")
        if store["rows"] not in counts:
            raise bad(f"stores.{name} counts its rows in counts.{store['rows']}, which is absent")
        for array, spec in store["arrays"].items():
            if not isinstance(spec, dict) or not _is_names(spec.get("dims")) or \
                    not spec["dims"] or not isinstance(spec.get("dtype"), str):
                raise bad(f"stores.{name}.arrays.{array} must be an object with dims (a "
                          f"non-empty list of names) and dtype, got {spec!r}")


def _check_v2(meta: dict[str, Any], bad) -> None:
    _check_task(meta["task"], bad)
    _check_action_space(meta["action_space"], bad)
    model = meta["decision_model"]
    if not isinstance(model, dict) or not isinstance(model.get("kind"), str) or \
            not model["kind"]:
        raise bad(f"decision_model must be an object with a kind (a string), got {model!r}")
    every = meta["checkpoint_every"]
    if not _is_int(every) or every < 1:
        raise bad(f"checkpoint_every must be an integer >= 1, got {every!r}")
    counts = meta["counts"]
    if "checkpoints" not in counts:
        raise bad("counts lacks checkpoints (the rows of checkpoints.zarr)")
    updates = counts.get("updates", meta["complete_updates"])
    # checkpoints.zarr keeps updates 0, k, 2k, ... and the last before each flush.
    _check_rows(bad, "checkpoint_every", every, "checkpoints", counts["checkpoints"], updates,
                -(-updates // every))
    _check_stores(meta, bad)
    records = meta.get("decision_records")
    if records is None:
        return
    if not isinstance(records, dict) or not isinstance(records.get("store"), str) or \
            records["store"] not in meta["stores"]:
        raise bad(f"decision_records must be null or an object whose store is declared in "
                  f"stores, got {records!r}")
    if not isinstance(records.get("probe", "probe_state"), str):
        raise bad(f"decision_records.probe must be an array name, got {records.get('probe')!r}")
    if not _is_int(records.get("every", 1)) or records.get("every", 1) < 1:
        raise bad(f"decision_records.every must be an integer >= 1, got {records.get('every')!r}")
    kinds = records.get("records", ["greedy"])
    box = (meta.get("action_space") or {}).get("kind") == "box"
    if box and not (_is_names(kinds) and "action" in kinds):
        raise bad(f"decision_records.records of continuous actions must list \"action\" (and "
                  f"optionally \"critic_q\"), got {kinds!r}")
    if not box and (not _is_names(kinds) or "greedy" not in kinds):
        raise bad(f"decision_records.records must list \"greedy\" (and optionally \"decision\", "
                  f"\"q\"), got {kinds!r}")
    grid = records.get("grid")
    axes = grid.get("axes") if isinstance(grid, dict) else None
    if grid is not None and not (
            isinstance(axes, dict) and len(axes) == 2
            and all(isinstance(v, list) and len(v) == 3 and all(map(_is_number, v))
                    for v in axes.values())
            and isinstance(grid.get("fixed", {}), dict)
            and all(map(_is_number, grid.get("fixed", {}).values()))):
        raise bad("decision_records.grid must be null or {\"axes\": {name: [low, high, points], "
                  f"name: [...]}}, \"fixed\": {{name: value, ...}}}}, got {grid!r}")
    if "decisions" not in counts:
        raise bad("decision_records are declared but counts lacks decisions")
    every = records.get("every", 1)  # a row per update (every 1), at most one in any case
    updates = counts.get("updates", meta["complete_updates"])
    _check_rows(bad, "decision_records.every", every, "decisions", counts["decisions"], updates,
                updates if every == 1 else 0)


def _check_rows(bad, setting: str, every: int, key: str, rows: int, updates: int,
                low: int) -> None:
    """Refuse ``counts[key]`` (``rows``) outside ``low..updates``: one wording for every store
    whose rows follow the updates (integers only: counts of any size cost nothing)."""
    if low <= rows <= updates:
        return
    need = "they must agree" if low == updates else (
        f"it must be at most {updates}" if low == 0 else f"it must lie in {low}..{updates}")
    raise bad(f"{setting} is {every} but counts.{key} is {rows} and counts.updates {updates}; "
              f"{need}")


# --- version 1 read as version 2 --------------------------------------------------------------


def _v1_layer_dims(n_layers: int, layer: int) -> tuple[str, str]:
    fan_in = "input" if layer == 0 else f"hidden{layer - 1}"
    fan_out = "output" if layer == n_layers - 1 else f"hidden{layer}"
    return fan_in, fan_out


def _v1_task(meta: dict[str, Any]) -> dict[str, Any]:
    env = meta.get("environment") if isinstance(meta.get("environment"), dict) else {}
    config = meta["config"]
    swingup = SWINGUP_V1_TASK
    default_names = [v["name"] for v in swingup["state"]]
    names = list(env.get("state_variables") or default_names)
    units = list(env.get("state_units") or [])
    by_name = {v["name"]: v for v in swingup["state"]}
    state = []
    for k, name in enumerate(names):
        known = by_name.get(name, {"units": "", "wrap": None})
        state.append({"name": name, "units": units[k] if k < len(units) else known["units"],
                      "wrap": copy.deepcopy(known["wrap"])})
    physics = config.get("physics") if isinstance(config.get("physics"), dict) else None
    if physics is None:
        physics = env.get("physics") if isinstance(env.get("physics"), dict) else {}
    settings = dict(physics)
    settings.setdefault("version", 1)  # v1 runs simulated physics version 1
    task_id = str(meta["task"])
    env_id = env.get("id")
    if isinstance(env_id, str) and ":" not in env_id and task_id == "swingup":
        env_id = f"agents:{env_id}"
    grid = {k: list(v) for k, v in swingup["grid"].items() if k in names}
    fixed = {k: v for k, v in swingup["fixed"].items() if k in names} if len(grid) == 2 else {}
    evaluation = dict(swingup["evaluation"])
    for key, source in (("steps", "evaluation_steps"), ("solved_threshold", "solved_threshold")):
        if _is_number(config.get(source)):
            evaluation[key] = config[source]
    return {
        "id": task_id,
        "env_id": env_id if isinstance(env_id, str) else None,
        "settings": settings,
        "state": state,
        "grid": grid if len(grid) == 2 else {},
        "fixed": fixed,
        "reference_state": None,
        "start_state": (list(swingup["start_state"]) if names == default_names
                        else [0.0] * len(names)),
        "evaluation": evaluation,
    }


def upgrade_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """The version-2 shape of a checked ``run.json`` (:func:`check_meta`); v2 is returned as is.

    A version-1 run.json becomes (a new dict; ``meta`` is not changed): ``task`` an object
    built from ``task``, ``environment`` and ``config.physics`` (as ``task.settings``, with
    ``"version": 1`` unless it names one), with the swing-up's default grid, fixed values,
    units and start state; ``action_space`` (discrete) from ``network.actions``;
    ``decision_model`` (kind ``mlp``) from ``network`` (``parameter_names`` as ``parameters``,
    without ``actions``); ``stores`` from the v1 layout; ``checkpoint_every`` 1;
    ``counts.checkpoints`` = ``counts.updates``; no decision records; ``config`` without
    ``physics``; ``environment`` and ``network`` dropped. Every array of a v1 run is what this
    v2 description says, so a v1 run is read (and resumed) as the v2 run it describes.
    """
    if meta.get("format_version") != 1:
        return meta
    out = {k: copy.deepcopy(v) for k, v in meta.items() if k not in ("environment", "network")}
    out["format_version"] = 2
    task = _v1_task(meta)
    out["task"] = task
    network = meta["network"]
    actions = network.get("actions")
    values = [float(a) for a in actions] if isinstance(actions, list) else \
        list(SWINGUP_V1_ACTION["values"])
    space = dict(SWINGUP_V1_ACTION, values=values)
    if task["id"] != "swingup":
        space = {"kind": "discrete", "values": values}
    out["action_space"] = space
    model = {"kind": network.get("kind", "mlp")}
    model.update({k: copy.deepcopy(v) for k, v in network.items()
                  if k not in ("kind", "actions", "parameter_names", "batch_shape")})
    layers = network.get("layers") if isinstance(network.get("layers"), list) else []
    names = network.get("parameter_names") or [f"{k}{i}" for i in range(len(layers))
                                               for k in "wb"]
    model["parameters"] = list(names)
    out["decision_model"] = model
    arrays: dict[str, Any] = {}
    for i, name in enumerate(names):
        layer = i // 2
        fan_in, fan_out = _v1_layer_dims(max(1, len(layers)), layer)
        dims = ["update", "member", fan_in, fan_out] if i % 2 == 0 else \
            ["update", "member", fan_out]
        arrays[name] = {"dims": dims, "dtype": "float32"}
    for name in ("update", "step", "episode", "replay"):
        arrays[name] = {"dims": ["update"], "dtype": "int64"}
    out["stores"] = {
        "checkpoints.zarr": {"rows": "checkpoints", "arrays": arrays},
        "replay.zarr": {"rows": "transitions", "arrays": {
            "state": {"dims": ["transition", "variable"], "dtype": "float32"},
            "action": {"dims": ["transition"], "dtype": "float32"},
            "reward": {"dims": ["transition"], "dtype": "float32"},
            "next_state": {"dims": ["transition", "variable"], "dtype": "float32"}}},
    }
    out["checkpoint_every"] = 1
    counts = dict(out["counts"])
    counts.setdefault("updates", out["complete_updates"])
    counts["checkpoints"] = counts["updates"]
    counts.setdefault("transitions", 0)
    out["counts"] = counts
    previous = out.get("previous")
    if isinstance(previous, dict) and isinstance(previous.get("counts"), dict):
        before = dict(previous["counts"])
        if "updates" in before:
            before["checkpoints"] = before["updates"]
        before.setdefault("transitions", 0)
        previous["counts"] = before
    out["decision_records"] = None
    out["config"] = {k: v for k, v in out["config"].items() if k != "physics"}
    return out
