"""Write one run of your own agent in the run format (:class:`RunWriter`), so ``volatility``
can analyse it. Import it from :mod:`agents.core.store`."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.core.format import FORMAT
from agents.core.groupwriter import WRITTEN_VERSION, RunGroupWriter, now
from agents.core.layout import (
    CHECKPOINT_CHUNK,
    CHECKPOINTS,
    DECISIONS,
    REPLAY,
    ArraySpec,
    StoreSpec,
    replay_spec,
)
from agents.core.rundir import environment_versions, lock_runs

__all__ = ["RunWriter"]


def _one(value: Any) -> np.ndarray:
    """``value`` with a leading run axis of length 1."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value)[None]


class RunWriter:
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

    def __init__(self, group: RunGroupWriter, lock: contextlib.ExitStack):
        self._group = group
        self._lock = lock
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
        {"greedy": [M, P] int8}`` in :meth:`add_update`).
        """
        path = Path(path)
        if not isinstance(task, dict) or not isinstance(task.get("id"), str):
            raise ValueError("task must be run.json's task object, with an \"id\"")
        stores = {CHECKPOINTS: StoreSpec("checkpoints", dict(arrays), CHECKPOINT_CHUNK),
                  REPLAY: replay_spec(state_dim)}
        model = {**decision_model, "parameters": decision_model.get("parameters", list(arrays))}
        meta = {"format": FORMAT, "format_version": WRITTEN_VERSION, "algorithm": algorithm,
                "task": task, "seed": seed, "ensemble_size": ensemble_size, "config": config,
                "action_space": action_space, "decision_model": model,
                "group": {"seeds": [seed], "threads": torch.get_num_threads()},
                "versions": environment_versions(), "created": now()}
        if probe_states is not None:
            probe = np.asarray(probe_states, dtype=np.float32)
            if probe.ndim != 2 or probe.shape[1] != state_dim:
                raise ValueError(f"probe_states must be [P, {state_dim}], got "
                                 f"{list(probe.shape)}")
            greedy = ArraySpec(("update", "member", "probe"), (ensemble_size, len(probe)), "int8")
            stores[DECISIONS] = StoreSpec("decisions", {"greedy": greedy}, CHECKPOINT_CHUNK,
                                          fixed={"probe_state": probe})
            meta["decision_records"] = {"store": DECISIONS, "probe": "probe_state", "every": 1,
                                        "records": ["greedy"]}
        lock = contextlib.ExitStack()
        lock.enter_context(lock_runs([path]))
        try:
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
        it is the last before a flush.
        """
        rows = None if arrays is None else {k: _one(v) for k, v in arrays.items()}
        record = None if decisions is None else {k: _one(v) for k, v in decisions.items()}
        self._group.add_update(rows, step=step, episode=episode, replay=replay, decisions=record)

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
                       episode: int = 0) -> None:
        """Buffer one evaluation of the newest update (``ret``: its return)."""
        update = self.meta["counts"]["updates"] + self._group.pending_updates - 1
        self._group.add_evaluation([{"episode": int(episode), "step": int(step),
                                     "update": max(update, 0), "return": float(ret),
                                     "first_up_step": int(first_up_step),
                                     "solved": bool(solved)}])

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
            if status != "failed":
                self.flush()
            self._group.finish(status, error=error)
        finally:
            self._lock.close()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        if error is None:
            self.close("complete")
        else:
            self.close("failed", error=f"{kind.__name__}: {error}")
        return False
