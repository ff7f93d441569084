"""Write one run of your own agent in the run format (:class:`RunWriter`), so ``volatility``
can analyse it. Import it from :mod:`agents.core.store`."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.core.declaration import (
    KIND_ALIASES,
    MODEL_KINDS,
    DeclarationError,
    check_declaration,
    check_update,
    default_inputs,
    non_finite_members,
)
from agents.core.format import FORMAT, MetaError, check_meta
from agents.core.groupwriter import WRITTEN_VERSION, RunGroupWriter, now
from agents.core.layout import (
    CHECKPOINT_CHUNK,
    CHECKPOINTS,
    DECISIONS,
    REPLAY,
    ArraySpec,
    StoreSpec,
    empty_counts,
    replay_spec,
    stores_meta,
)
from agents.core.recorders import Closing
from agents.core.rundir import (
    RunStoreError,
    environment_versions,
    exists_error,
    lock_runs,
    orphan_error,
    read_run_json,
    run_contents,
)

__all__ = ["RunWriter"]


def _one(value: Any) -> np.ndarray:
    """``value`` with a leading run axis of length 1."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value)[None]


META_FIX = "; fix the writer, or restore the file from a copy of the run"
"""How :func:`agents.core.format.check_meta` ends a refusal of a file on disk; the writer's
refusal of what it is given ends with :data:`WRITER_FIX` instead."""
WRITER_FIX = "; fix what RunWriter.create is given"


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _refuse_occupied(path: Path, force: bool) -> None:
    """Refuse, as the group writer would, a folder holding somebody's work or a run (unless
    ``force``), before the declarations are looked at."""
    names = run_contents(path)
    if force or not names:
        return
    orphan = orphan_error(path, names)
    if orphan is not None:
        raise orphan
    if "run.json" in names:
        status = "unknown"
        with contextlib.suppress(RunStoreError):
            status = read_run_json(path).get("status", "unknown")
        raise exists_error(path, status)


def _declared(*, task: dict[str, Any], action_space: Any, decision_model: Any,
              arrays: Mapping[str, ArraySpec], algorithm: str, seed: int, ensemble_size: int,
              config: dict[str, Any], state_dim: int, checkpoint_every: int,
              probe_states: Any) -> tuple[dict[str, Any], dict[str, StoreSpec]]:
    """``run.json`` (before the group writer adds its counts) and the stores of a run, every
    declaration checked as the readers check it (:func:`agents.core.format.check_meta`,
    :func:`agents.core.declaration.check_declaration`); a :class:`DeclarationError` (one line:
    the field, the value, the fix) otherwise."""
    if not isinstance(decision_model, Mapping):
        raise DeclarationError(f"decision_model is {decision_model!r}: it must be run.json's "
                               "decision_model object, with a kind")
    state = task.get("state")
    n_state = len(state) if isinstance(state, list) else None
    if isinstance(state_dim, bool) or not isinstance(state_dim, int) or \
            (n_state is not None and state_dim != n_state):
        names = ", ".join(str(v.get("name")) if isinstance(v, dict) else str(v)
                          for v in state or [])
        raise DeclarationError(f"state_dim is {state_dim!r} but task.state lists {n_state} "
                               f"variables ({names}): state_dim is the number of task.state "
                               "variables")
    stores = {CHECKPOINTS: StoreSpec("checkpoints", dict(arrays), CHECKPOINT_CHUNK),
              REPLAY: replay_spec(state_dim)}
    model = {**decision_model, "parameters": decision_model.get("parameters", list(arrays))}
    kind = KIND_ALIASES.get(model.get("kind"), model.get("kind"))
    if kind == "mlp" and "inputs" not in model:  # the raw state (and action) values
        model["inputs"] = default_inputs({"task": task}, model.get("action_input", True) is True)
    meta = {"format": FORMAT, "format_version": WRITTEN_VERSION, "algorithm": algorithm,
            "task": task, "seed": seed, "ensemble_size": ensemble_size, "config": config,
            "action_space": action_space, "decision_model": model,
            "group": {"seeds": [seed], "threads": torch.get_num_threads()},
            "versions": environment_versions(), "created": now()}
    if probe_states is not None:
        probe = _numpy(probe_states).astype(np.float32)
        if probe.ndim != 2 or probe.shape[1] != state_dim:
            raise DeclarationError(f"probe_states is {list(probe.shape)}: probe states are "
                                   f"[P, {state_dim}], one value per task.state variable")
        greedy = ArraySpec(("update", "member", "probe"), (ensemble_size, len(probe)), "int8")
        stores[DECISIONS] = StoreSpec("decisions", {"greedy": greedy}, CHECKPOINT_CHUNK,
                                      fixed={"probe_state": probe})
        meta["decision_records"] = {"store": DECISIONS, "probe": "probe_state", "every": 1,
                                    "records": ["greedy"]}
    written = {**meta, "stores": stores_meta(stores), "checkpoint_every": checkpoint_every,
               "status": "running", "complete_updates": 0, "counts": empty_counts(stores)}
    try:
        check_meta(written, "run.json")
    except MetaError as error:
        raise DeclarationError(str(error).replace(META_FIX, WRITER_FIX)) from None
    shapes = {name: {a: spec.shape for a, spec in store.arrays.items()}
              for name, store in stores.items()}
    for name, store in stores.items():
        shapes[name].update({a: np.shape(v) for a, v in store.fixed.items()})
    check_declaration(written, shapes)
    if kind not in MODEL_KINDS:
        warnings.warn(f"decision_model kind {kind!r} is not one the format defines "
                      f"({', '.join(MODEL_KINDS)}): it is written as given, and volatility "
                      "reads the run only where a model of that kind is registered",
                      UserWarning, stacklevel=3)
    return meta, stores


class RunWriter(Closing):
    """One run, written crash-safely: the lockstep group writer with a single run.

    A context manager: leaving the block flushes and marks the run ``complete``; an exception
    marks it ``failed`` and keeps what was flushed (the unflushed buffer is dropped, as a kill
    would). The run directory is locked (``RUN/.lock``) while the writer is open. Nothing is on
    disk until :meth:`flush` (or the end of the block): flush every few episodes. Example::

        from agents.core.store import ArraySpec, RunWriter
        spec = {"w0": ArraySpec(("update", "member", "input", "hidden0"), (1, 5, 8)),
                "b0": ArraySpec(("update", "member", "hidden0"), (1, 8))}
        with RunWriter.create("runs/mine-s0", task=task_meta, action_space=actions,
                              decision_model={"kind": "mlp", "layers": [[5, 8]], ...},
                              arrays=spec, algorithm="mine", seed=0, ensemble_size=1,
                              config={"lr": 1e-3}, state_dim=4) as run:
            for update, (w, b, batch) in enumerate(my_training()):  # update 0: initial
                run.add_update({"w0": w, "b0": b}, step=update)
                run.add_transitions(*batch)  # states, actions, rewards, next states
    """

    def __init__(self, group: RunGroupWriter, lock: contextlib.ExitStack,
                 before_close: Any = None):
        """``group`` and its held ``lock`` (:meth:`create` makes both); ``before_close(status)``
        is called first by :meth:`close` (a recorder's last flush of its own buffers)."""
        self._group = group
        self._lock = lock
        self._before_close = before_close
        self._closed = False

    @classmethod
    def create(cls, path: Path | str, *, task: dict[str, Any], action_space: dict[str, Any],
               decision_model: dict[str, Any], arrays: Mapping[str, ArraySpec], algorithm: str,
               seed: int, ensemble_size: int, config: dict[str, Any], state_dim: int,
               checkpoint_every: int = 1, probe_states: Any = None,
               force: bool = False) -> RunWriter:
        """Start the run directory ``path`` (``force`` replaces a run there).

        ``arrays`` declares the checkpoint arrays (dims start with ``update``; the writer adds
        the coordinates update, step, episode, replay); ``task``, ``action_space`` and
        ``decision_model`` are ``run.json``'s (format 2; ``decision_model.parameters`` defaults
        to the names of ``arrays``). ``probe_states`` ``[P, state_dim]`` keeps decision records:
        each update's greedy action index of every member at those states (``decisions=
        {"greedy": [M, P] int8}`` in :meth:`add_update`). An ``mlp`` without ``inputs`` sees
        the raw state variables (and the raw action value, with ``action_input``), scale 1.

        Every declaration is checked before anything of the run is written, as the readers
        check it (``docs/run-format.md``, What is checked when): run.json's format, the
        decision model against the task, the actions and the declared arrays (activation,
        layers, inputs and scales, outputs, members, orientation), ``state_dim`` against
        ``task.state``, the probe states' shape; a mistake is one
        :class:`~agents.core.declaration.DeclarationError` line naming the field, the value
        and the fix. A folder holding somebody's work is refused first, as always.
        """
        path = Path(path)
        if not isinstance(task, dict) or not isinstance(task.get("id"), str):
            raise ValueError("task must be run.json's task object, with an \"id\"")
        lock = contextlib.ExitStack()
        lock.enter_context(lock_runs([path]))
        try:
            _refuse_occupied(path, force)  # somebody's work there comes first: it is not ours
            meta, stores = _declared(task=task, action_space=action_space,
                                     decision_model=decision_model, arrays=arrays,
                                     algorithm=algorithm, seed=seed, ensemble_size=ensemble_size,
                                     config=config, state_dim=state_dim,
                                     checkpoint_every=checkpoint_every, probe_states=probe_states)
            group = RunGroupWriter.create(path.parent, [path.name], [meta], stores, force=force,
                                          checkpoint_every=checkpoint_every)
        except BaseException as error:
            lock.__exit__(type(error), error, error.__traceback__)
            raise
        return cls(group, lock)

    @property
    def path(self) -> Path:
        """The run directory."""
        return self._group.runs[0].path

    @property
    def meta(self) -> dict[str, Any]:
        """The run's ``run.json`` as last committed."""
        return self._group.runs[0].meta

    def add_update(self, arrays: Mapping[str, Any] | None, *, step: int, episode: int = 0,
                   replay: int = 0, decisions: Mapping[str, Any] | None = None) -> None:
        """Buffer one optimiser update (the first call is update 0, the initial arrays).

        ``arrays`` maps each declared name to its value (``[...]``, the declared shape); it may
        be ``None`` for an update whose index is not a multiple of ``checkpoint_every``, unless
        it is the last before a flush. Each array is checked as declared (shape, a number type;
        decision records: integer action indices within the action set), in one
        :class:`~agents.core.declaration.DeclarationError` line otherwise. A member whose
        weights are not finite (NaN, inf: a diverging learner) is kept as given, noted in
        ``run.json`` ``non_finite`` and warned about once; the analysis gives it no vote.
        """
        update = self.meta["counts"]["updates"] + self._group.pending_updates
        values = None if arrays is None else self._checked(CHECKPOINTS, arrays)
        record = None if decisions is None else self._checked(DECISIONS, decisions)
        if values is not None:
            self._note_non_finite(values, update)
        rows = None if values is None else {k: v[None] for k, v in values.items()}
        record = None if record is None else {k: v[None] for k, v in record.items()}
        self._group.add_update(rows, step=step, episode=episode, replay=replay, decisions=record)

    def _checked(self, store: str, given: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """``given`` as NumPy arrays, each checked against the run's declaration of it."""
        what = "decisions" if store == DECISIONS else "arrays"
        if store not in self.meta["stores"]:
            raise DeclarationError("add_update: decisions were given, but the run keeps no "
                                   "decision records: create it with probe_states=[P, "
                                   "state_dim]")
        declared = self._group.names[store]
        if not isinstance(given, Mapping) or set(given) != set(declared):
            names = ", ".join(map(str, given)) if isinstance(given, Mapping) else repr(given)
            raise DeclarationError(f"add_update: {what} holds {names}; the run declares "
                                   f"{', '.join(declared)}: pass exactly those")
        space = self.meta["action_space"]
        n_actions = len(space.get("values") or []) if space.get("kind") == "discrete" else None
        out = {}
        for name in declared:
            value = _numpy(given[name])
            dtype = self.meta["stores"][store]["arrays"][name]["dtype"]
            shape = self._group.runs[0].stores[store][name].shape[1:]
            indices = store == DECISIONS and name in ("greedy", "decision")
            check_update(store, name, value, shape, dtype, n_actions if indices else None)
            out[name] = value
        return out

    def _note_non_finite(self, values: Mapping[str, np.ndarray], update: int) -> None:
        """Note members whose weights hold a NaN or an infinity in ``run.json`` ``non_finite``
        (the first such update, every such member) and warn the first time."""
        arrays = self.meta["stores"][CHECKPOINTS]["arrays"]
        dims = {n: arrays[n]["dims"][1:] for n in values}
        bad = non_finite_members(values, dims, int(self.meta["ensemble_size"]))
        if not bad:
            return
        run = self._group.runs[0]
        note = run.meta.get("non_finite") or {"update": update, "members": []}
        run.meta["non_finite"] = {"update": int(note["update"]),
                                  "members": sorted({*note["members"], *bad})}
        if not note["members"]:
            warnings.warn(f"{self.path}: update {update}: the weights of member(s) "
                          f"{', '.join(map(str, bad))} are not finite (NaN or inf); they are "
                          "kept as given and noted in run.json non_finite, and the analysis "
                          "gives a member without finite Q no vote", RuntimeWarning,
                          stacklevel=3)

    def add_transitions(self, state: Any, action: Any, reward: Any, next_state: Any) -> None:
        """Buffer a batch of transitions in order: ``state, next_state [T, S]``, ``action,
        reward [T]`` (the action *value*)."""
        self._group.add_transitions({"state": _one(state), "action": _one(action),
                                     "reward": _one(reward), "next_state": _one(next_state)})

    def add_transition(self, state: Any, action: Any, reward: Any, next_state: Any) -> None:
        """Buffer one transition (``state, next_state [S]``, scalar ``action`` and ``reward``)."""
        self.add_transitions(np.asarray(state)[None], np.reshape(action, 1),
                             np.reshape(reward, 1), np.asarray(next_state)[None])

    def add_evaluation(self, *, step: int, ret: float, solved: bool, first_up_step: int = -1,
                       episode: int = 0, env_seed: int | None = None,
                       length: int | None = None, rewards: Any = None) -> None:
        """Buffer one evaluation of the newest update (``ret``: its return).

        ``env_seed`` (the seed the evaluation's fresh environment was reset with) and
        ``length`` (its steps) let ``volatility movie`` re-simulate the episode from the
        update's weights; ``rewards`` (every step's reward) let it check the re-simulation
        step by step (``docs/run-format.md``, evaluation records).
        """
        if not math.isfinite(float(ret)):
            raise ValueError(f"add_evaluation: ret is {ret!r}: a return is a finite number "
                             "(run files are standard JSON)")
        update = self.meta["counts"]["updates"] + self._group.pending_updates - 1
        record = {"episode": int(episode), "step": int(step), "update": max(update, 0),
                  "return": float(ret), "first_up_step": int(first_up_step),
                  "solved": bool(solved)}
        if length is not None:
            record["length"] = int(length)
        if env_seed is not None:
            record["env_seed"] = int(env_seed)
        if rewards is not None:
            values = [float(r) for r in np.asarray(rewards, dtype=np.float64).ravel()]
            if not all(math.isfinite(r) for r in values):
                raise ValueError("add_evaluation: rewards hold a NaN or an infinity: rewards "
                                 "are finite numbers (run files are standard JSON)")
            record["rewards"] = [round(r, 6) for r in values]
        self._group.add_evaluation([record])

    def add_training(self, record: dict[str, Any]) -> None:
        """Buffer one training record (a JSON object; one per episode by convention)."""
        self._group.add_training([dict(record)])

    def flush(self) -> None:
        """Write everything buffered and commit ``run.json`` (crash-safe)."""
        self._group.flush(None)

    def close(self, status: str = "complete", error: str | None = None) -> None:
        """Flush (unless ``status`` is ``failed``), set the status and release the lock."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._before_close is not None:
                self._before_close(status)
            if status != "failed":
                self.flush()
            self._group.finish(status, error=error)
        finally:
            self._lock.close()
