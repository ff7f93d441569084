"""What training a group does with the run directories it finds (:func:`plan_runs`), decided
before anything is written: create, replace, resume, extend, or nothing to do; or a one-line
refusal.

The promises kept here: a folder that holds recorded work but no ``run.json`` is never trained
over without ``force`` (:func:`agents.core.rundir.orphan_error`); every resume, extension and
"already complete" answer comes after the full integrity check of every run of the group
(:func:`agents.core.integrity.check_run`, every counted chunk decoded, every counted record
parsed), so a damaged run is refused, changing nothing. :mod:`agents.core.driver` re-exports
everything here.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.core.divergence import diverged_refusal
from agents.core.format import upgrade_meta
from agents.core.integrity import check_run
from agents.core.rundir import (
    RunStoreError,
    exists_error,
    orphan_error,
    read_run_json,
    run_contents,
)
from agents.tasks import TaskSpec
from agents.tasks import get as get_task

__all__ = ["Plan", "plan_runs", "flat_settings", "run_settings", "damage_error", "model_difference"]


def flat_settings(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"physics": {"restitution": 0.5}}`` -> ``{"physics.restitution": 0.5}`` (a saved
    config's settings by dotted name, as refusals and the report name them)."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(flat_settings(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def run_settings(config: dict[str, Any], task_settings: dict[str, Any]) -> dict[str, Any]:
    """Every setting of a run by dotted name: the learner's ``config`` keys, and the task's
    settings as ``task.<name>`` (``task.restitution``, ``task.version``)."""
    return {**flat_settings(config), **flat_settings(task_settings, "task.")}


@dataclass(frozen=True)
class Plan:
    """What training a group will do with the run directories it finds (:func:`plan_runs`)."""

    action: str
    """``create`` (no runs yet), ``replace`` (``--force``, or runs never flushed), ``resume``
    (continue unfinished runs; also to a changed ``total_steps``), ``extend`` (complete runs to a
    larger ``total_steps``) or ``complete`` (nothing to do)."""
    existing: int = 0
    """How many of the group's runs exist."""


def _stored(path: Path, meta: dict[str, Any], config_class: type) -> tuple[Any, dict[str, Any]]:
    """A stored run's learner config and its task (id and full settings, defaults filled in)."""
    try:
        meta = upgrade_meta(meta)
        stored = config_class.from_dict(meta["config"])
        task = meta["task"]
        settings = get_task(task["id"], task.get("settings") or {}).settings()
    except (TypeError, ValueError, KeyError) as error:
        raise RunStoreError(f"{path / 'run.json'} has a config this version cannot resume "
                            f"({error}); retrain with --force") from None
    return stored, {"id": task["id"], "settings": settings}


MODEL_ALIASES = {"ddpg": "actor-critics"}
"""Old names of decision-model kinds (run.json ``decision_model.kind``): a run written under the
old name resumes under the new one."""


def _as_json(model: Any) -> dict[str, Any]:
    """A decision model as JSON would give it back, its kind under its current name."""
    model = json.loads(json.dumps(model)) if isinstance(model, dict) else {}
    if model.get("kind") in MODEL_ALIASES:
        model["kind"] = MODEL_ALIASES[model["kind"]]
    return model


def _model_key(model: Any) -> tuple[Any, Any]:
    """``(kind, parameters)`` of a decision model, as JSON would give them back."""
    model = _as_json(model)
    return model.get("kind"), model.get("parameters")


def damage_error(damage: Sequence[Any]) -> RunStoreError:
    """The one-line refusal to resume a run with ``damage`` (from :func:`check_run`)."""
    more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
    return RunStoreError(f"{damage[0]}{more}: the run cannot be resumed exactly; restore the "
                         "file from a copy, or retrain with --force")


def _check_stored(path: Path, meta: dict[str, Any], seeds: list[int], task: TaskSpec,
                  config: Any, asked: dict[str, Any],
                  decision_model: dict[str, Any] | None) -> Any:
    """The stored config of one run to resume, or the one-line refusal of its differences."""
    group = meta.get("group")
    if not isinstance(group, dict) or not isinstance(group.get("seeds"), list):
        raise RunStoreError(f"{path / 'run.json'} has no 'group' with the seeds trained in "
                            "lockstep, so it cannot be resumed exactly; retrain with --force")
    if group["seeds"] != seeds:
        raise RunStoreError(
            f"{path} was trained in lockstep with seeds {group['seeds']}; resume with "
            "exactly those seeds so the checkpoints stay bit-identical")
    stored, stored_task = _stored(path, meta, type(config))
    if stored_task["id"] != task.id:
        raise RunStoreError(f"{path} was trained on the task {stored_task['id']!r}, not "
                            f"{task.id!r}; resume it on its task, or retrain with --force")
    kept = run_settings(stored.to_dict(), stored_task["settings"])
    for key in sorted(asked):
        if key != "total_steps" and kept.get(key) != asked[key]:
            raise RunStoreError(
                f"{path} was trained with {key} = {kept.get(key)!r}, not {asked[key]!r}; "
                "resume with the options it was started with, or retrain with --force")
    if decision_model is not None:
        stored_model = upgrade_meta(meta)["decision_model"]
        (kind, parameters), (want, names) = (_model_key(stored_model),
                                             _model_key(decision_model))
        if kind != want or parameters != names:
            what = (f"decision_model.kind {kind!r}, not {want!r}" if kind != want else
                    "decision_model.parameters that are not the learner's")
        else:
            key = model_difference(stored_model, decision_model)
            what = None if key is None else f"a decision_model.{key} that is not the learner's"
        if what is not None:
            raise RunStoreError(f"{path / 'run.json'} has {what}: it is not what this learner "
                                "trained; restore run.json from a copy, or retrain with --force")
    return stored


def model_difference(stored: Any, learner: dict[str, Any]) -> str | None:
    """The first key (dotted) of the learner's decision model whose value ``stored`` (a run's
    ``decision_model``) does not hold, as JSON gives both back; ``None`` where all agree (keys
    only the stored model has, which a reader may add, are not compared)."""
    stored, learner = _as_json(stored), _as_json(learner)

    def first(a: Any, b: Any, where: str) -> str | None:
        if isinstance(b, dict):
            if not isinstance(a, dict):
                return where
            for key in b:
                found = first(a.get(key), b[key], f"{where}.{key}" if where else str(key))
                if found is not None:
                    return found
            return None
        return None if a == b else where

    return first(stored, learner, "")


def plan_runs(config: Any, task: TaskSpec, seeds: Sequence[int], paths: Sequence[Path], *,
              resume: bool = False, force: bool = False,
              decision_model: dict[str, Any] | None = None, decode: bool = True) -> Plan:
    """Decide what :func:`agents.core.driver.train` would do with the run directories
    ``paths``, changing nothing.

    ``config`` is the learner's config (its class's ``from_dict`` reads the stored ones);
    ``decision_model`` the learner's (``run.json``'s ``decision_model``: a resumed run must have
    its kind and parameters). Raise :class:`RunStoreError` with a one-line message where it
    would refuse: a folder with recorded work but no ``run.json`` (without ``force``); runs that
    exist without ``resume`` or ``force``; a resume with other seeds, another task, other
    settings (the message names the setting by dotted name, task settings as ``task.<name>``,
    and its stored value), fewer steps than already trained, or a run.json this version cannot
    read; and any damage the integrity check finds (:func:`agents.core.integrity.check_run`,
    ``decode``: its full form) in a run it would resume, extend or call complete.
    """
    seeds, paths = list(seeds), [Path(p) for p in paths]
    contents = [run_contents(p) for p in paths]
    present = ["run.json" in (names or ()) for names in contents]
    if not force:
        for path, names in zip(paths, contents):
            orphan = orphan_error(path, names) if names else None
            if orphan is not None:
                raise orphan
    if not any(present):
        return Plan("create")
    if force:
        return Plan("replace", sum(present))
    metas = [read_run_json(p) if here else None for p, here in zip(paths, present)]
    if not resume:
        path, meta = next((p, m) for p, m in zip(paths, metas) if m is not None)
        raise exists_error(path, meta.get("status", "unknown"))
    for path, meta in zip(paths, metas):  # a resume would diverge again
        refusal = diverged_refusal(path, meta) if meta is not None else None
        if refusal is not None:
            raise refusal
    flushes = [m["counts"].get("flushes", 0) for m in metas if m is not None]
    # Never flushed, or killed between the run.json writes of the group's first flush: no
    # flush is common to the group, so nothing of it can be kept.
    never_flushed = min(flushes) == 0 and max(flushes) <= 1
    if never_flushed:
        return Plan("replace", sum(present))  # killed before its first flush: nothing to keep
    if not all(present):
        raise RunStoreError(f"only {sum(present)} of {len(paths)} runs of this group exist in "
                            f"{paths[0].parent}; resume them with the seeds they were started "
                            "with")
    asked = run_settings(config.to_dict(), task.settings())
    stored = [_check_stored(path, meta, seeds, task, config, asked, decision_model)
              for path, meta in zip(paths, metas)][0]
    done = min(int((m.get("resume") or {}).get("step", 0)) for m in metas)
    if config.total_steps < done:
        raise RunStoreError(f"{paths[0]} has trained {done} steps already; --steps "
                            f"{config.total_steps} would shorten it: give --steps >= {done}, or "
                            "retrain with --force")
    complete = all(m.get("status") == "complete" for m in metas)
    if complete and config.total_steps != stored.total_steps:
        if hasattr(stored, "extendable"):
            exact = stored.extendable()
        else:
            episodes = math.ceil(stored.total_steps / stored.steps_per_episode)
            exact = not (stored.total_steps % stored.steps_per_episode
                         or episodes % getattr(stored, "evaluation_every", 1))
        if not exact:
            raise RunStoreError(
                f"{paths[0]} ended with a short episode or an unscheduled evaluation "
                f"(total_steps {stored.total_steps}), so training on would not match a run "
                f"trained to {config.total_steps} from the start; retrain with --force")
    # The promise of every resume, complete or not: the full check first, nothing written.
    for path, meta in zip(paths, metas):
        damage = check_run(path, meta, decode=decode)
        if damage:
            raise damage_error(damage)
    if not complete:
        return Plan("resume", len(paths))
    if config.total_steps == stored.total_steps:
        return Plan("complete", len(paths))
    return Plan("extend", len(paths))
