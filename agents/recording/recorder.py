"""The recorder of :func:`agents.record`: one run of the user's own torch agent, written
crash-safely by the run store (:class:`agents.core.store.RunGroupWriter`, what
:class:`~agents.core.store.RunWriter` writes with)."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.core.recorders import Closing, Flusher, write_batch
from agents.recording.modules import ActorCriticModules, QModules
from agents.recording.rows import WeightRows
from agents.recording.task import GRID_POINTS, choose_grid, derive_task

__all__ = ["Recorder", "WEIGHTS", "AUTO_MAX_PARAMETERS", "CHECKPOINT_EVERY", "FLUSH_EVERY",
           "PROBE_POINTS", "MOVE_FRACTION"]

WEIGHTS = ("auto", "every", "records")
AUTO_MAX_PARAMETERS = 20_000
"""``weights="auto"`` keeps the weights of plain MLPs up to this many parameters every update
(80 kB a row); larger ones, and every other module, are recorded as decision records."""
CHECKPOINT_EVERY = 100
"""Updates between full ``state_dict`` copies where decision records are kept."""
FLUSH_EVERY = 1000
"""Updates between crash-safe flushes."""
PROBE_POINTS = 32
"""Points per axis of the probe grid (32 x 32 = 1024 states)."""
MOVE_FRACTION = 0.05
"""A box action moved when it changed by more than this fraction of the action range (the
analysis's default tolerance), for the live view."""
TRANSITION_CHUNK = 10_000


def _integer(label: str, value: Any, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise ValueError(f"{label} must be an integer >= {least}, got {value!r}")
    return int(value)


def _modules(label: str, value: Any) -> list[nn.Module]:
    members = list(value) if isinstance(value, (list, tuple, nn.ModuleList)) else [value]
    if not members or not all(isinstance(m, nn.Module) for m in members):
        kinds = sorted({type(m).__name__ for m in members}) or ["nothing"]
        raise ValueError(f"{label} must be a torch nn.Module or a list of them, got "
                         f"{', '.join(kinds)}")
    return members


def _module_meta(modules: Sequence[nn.Module]) -> dict[str, Any]:
    names = sorted({f"{type(m).__module__}.{type(m).__qualname__}" for m in modules})
    return {"class": names[0] if len(names) == 1 else names, "members": len(modules),
            "parameters": int(sum(p.numel() for m in modules for p in m.parameters()))}


class Recorder(Closing):
    """One run of a torch agent (made by :func:`agents.record`; see it for the arguments).

    Call :meth:`update` after every optimiser step, :meth:`transition` for every environment
    step (optional), :meth:`evaluation` after an evaluation episode, and :meth:`close` at the
    end (or use it as a context manager). The run directory is created at the first
    :meth:`update` (the grid can then come from the states visited by then) and flushed every
    ``flush_every`` updates; a process killed at any moment leaves it readable up to its last
    flush. It is locked from :func:`agents.record` to :meth:`close`.
    """

    def __init__(self, out: str | Path, env: Any, q: Any = None, *, actor: Any = None,
                 critics: Any = None, name: str | None = None, algorithm: str = "own",
                 seed: int = 0, config: Mapping[str, Any] | None = None,
                 weights: str = "auto", checkpoint_every: int = CHECKPOINT_EVERY,
                 probe_points: int = PROBE_POINTS, grid: Mapping[str, Any] | None = None,
                 flush_every: int = FLUSH_EVERY, combine: str = "mean",
                 tensorboard: Any = None, force: bool = False):
        if weights not in WEIGHTS:
            raise ValueError(f"weights={weights!r}: give 'auto', 'every' (a plain MLP's weights "
                             "every update) or 'records' (decisions at the probe states)")
        self.checkpoint_every = _integer("checkpoint_every", checkpoint_every, 1)
        self.probe_points = _integer("probe_points", probe_points, 2)
        self.flush_every = _integer("flush_every", flush_every, 1)
        self.seed = _integer("seed", seed, 0)
        if not isinstance(algorithm, str) or not algorithm.strip():
            raise ValueError(f"algorithm must be a name (a string), got {algorithm!r}")
        if combine not in ("mean", "median"):
            raise ValueError(f"combine={combine!r}: the critics' crowd value is 'mean' or "
                             "'median'")
        if tensorboard is not None and not callable(getattr(tensorboard, "add_scalar", None)):
            raise ValueError("tensorboard must be a torch.utils.tensorboard.SummaryWriter (an "
                             "object with add_scalar), or None")
        self.config = dict(config or {})
        self.task, shape = derive_task(env)
        self.image = len(shape) > 1
        space = self.task.action_space
        if space["kind"] == "discrete":
            if q is None or actor is not None or critics is not None:
                raise ValueError("a discrete-action env takes q= (the Q-network, or a list: an "
                                 "ensemble), not actor=/critics=")
            members = _modules("q", q)
            self.nets: Any = QModules(members, len(space["values"]), self.task.state_dim, shape,
                                      weights == "records")
        else:
            if q is not None or actor is None or critics is None:
                raise ValueError("a box-action env takes actor= and critics= (a module or a "
                                 "list), not q=")
            members = [*_modules("actor", actor)[:1], *_modules("critics", critics)]
            if isinstance(actor, (list, tuple)) and len(actor) != 1:
                raise ValueError("actor must be one nn.Module (the critics are the crowd)")
            self.nets = ActorCriticModules(members[0], members[1:], space["low"], space["high"],
                                           self.task.state_dim, shape, weights == "records",
                                           combine)
        if weights == "every" and not self.nets.plain:
            raise ValueError("weights='every' needs plain MLPs (Linear layers with one ReLU or "
                             "Tanh between them) the reader evaluates; these modules are "
                             "recorded with weights='records' (or 'auto')")
        if weights == "auto" and self.nets.weights and self.nets.parameters > AUTO_MAX_PARAMETERS:
            self.nets.weights = False
        self.box = space["kind"] == "box"
        self.records = self.box or not self.nets.weights
        self.every = 1 if self.nets.weights else self.checkpoint_every
        self.grid = None if grid is None else self._grid(grid)
        self.tensorboard = tensorboard
        self.module_meta = _module_meta(members)
        self.algorithm = algorithm
        members_n = self.nets.members
        slug = getattr(self.task, "slug", None) or self.task.id
        self.path = Path(out) / (name or f"{slug}-{algorithm}-e{members_n}-s{self.seed}")
        self._group = None
        self._writer: Any = None
        self._flusher = Flusher("agents.record flush")
        # an ensemble's weights every update: one row copy each (the flush transposes them)
        self._weight_rows = (WeightRows(self.nets.linears)
                             if self.nets.weights and not self.box else None)
        self._warning: str | None = None
        self._dims: dict[str, Any] = {}
        self._closed = False
        self.updates = 0  # updates buffered or written (update 0 included once created)
        self._rows: list[list] = []
        self._transitions: list[tuple] = []
        self._visited: list[np.ndarray] = []
        self._training: list[dict] = []
        self._evaluations: list[dict] = []
        self._initial_state = self.nets.initial_state()
        self._initial_arrays = (self.nets.arrays() if self.nets.weights
                                and self._weight_rows is None else None)
        self._previous: Any = None
        self.probe_tensor: torch.Tensor | None = None
        self._lock = self._take(force)  # last: a refused argument leaves no lock behind

    # -- setting up ----------------------------------------------------------------------------

    def _grid(self, grid: Mapping[str, Any]) -> dict[str, tuple[float, float, int]]:
        names = self.task.state_names
        try:
            out = {str(k): (float(a), float(b), int(n)) for k, (a, b, n) in grid.items()}
        except (TypeError, ValueError, AttributeError):
            raise ValueError("grid must be {name: (low, high, points), ...} for two state "
                             f"variables of {', '.join(names[:6])}...") from None
        if len(out) != 2 or not set(out) <= set(names) or any(
                not (math.isfinite(a) and math.isfinite(b) and a < b and n >= 2)
                for a, b, n in out.values()):
            raise ValueError(f"grid must span two of the state variables ({', '.join(names[:6])}"
                             f"{', ...' if len(names) > 6 else ''}) with finite low < high and "
                             f"at least 2 points, got {dict(grid)}")
        return out

    def _take(self, force: bool) -> contextlib.ExitStack:
        """The run directory's lock, after checking that nothing is written over."""
        from agents.core.rundir import orphan_error
        from agents.core.store import RunStoreError, lock_runs, run_contents

        try:
            held = run_contents(self.path)
            if held and "run.json" in held and not force:
                raise ValueError(f"{self.path} already holds a run; give force=True to replace "
                                 "it, or another out or name")
            orphan = None if force or not held else orphan_error(self.path, held)
            if orphan is not None:
                raise orphan
            lock = contextlib.ExitStack()
            lock.enter_context(lock_runs([self.path]))
            return lock
        except RunStoreError as error:
            raise ValueError(str(error).replace("--out", "out").replace(
                "--force", "force=True")) from None

    def _create(self) -> None:
        """Create the run: the grid (from the visited states where needed), the probe states,
        run.json and the stores; then update 0 (the modules' weights when recording began)."""
        from agents.core.store import (
            RunGroupWriter,
            RunWriter,
            StoreSpec,
            environment_versions,
            now,
        )

        task = self.task
        visited = (np.stack(self._visited) if self._visited
                   else np.zeros((0, task.state_dim), np.float32))
        if self.grid is not None:  # the user's grid over state variables, not an angle grid
            task.use_grid(self.grid)
        points = self.probe_points if self.records else GRID_POINTS
        choose_grid(task, visited, points, self.image)
        if self.records or self.tensorboard is not None:
            probe, grid_meta = task.probe_grid(self.probe_points)  # on an angle grid if any
            if self.records:  # the default analysis grid is the records' grid
                task.set_grid_points(self.probe_points)
            self.probe_tensor = torch.as_tensor(probe)
        specs = self.nets.specs()
        if not self.nets.weights:
            specs.update(self.nets.table_specs(len(probe)))
        stores = {"checkpoints.zarr": StoreSpec("checkpoints", specs, self._chunk(specs)),
                  "replay.zarr": self._replay_spec()}
        meta: dict[str, Any] = {
            "format": "crowd-volatility-run", "format_version": 2, "algorithm": self.algorithm,
            "task": task.to_meta(), "seed": self.seed, "ensemble_size": self.nets.members,
            "config": {**self.config, "recorder": self._settings()},
            "action_space": dict(task.action_space),
            "decision_model": self.nets.decision_model(task.state_names, self.module_meta),
            "group": {"seeds": [self.seed], "threads": torch.get_num_threads()},
            "versions": environment_versions(), "created": now()}
        if self.records:
            records = self._record_specs(len(probe))
            stores["decisions.zarr"] = StoreSpec("decisions", records, self._chunk(records),
                                                 fixed={"probe_state": probe})
            meta["decision_records"] = {"store": "decisions.zarr", "probe": "probe_state",
                                        "every": 1, "records": list(records), "grid": grid_meta}
        self._check(meta, stores)
        self._group = RunGroupWriter.create(self.path.parent, [self.path.name], [meta], stores,
                                            force=True, checkpoint_every=self.every)
        self._writer = RunWriter(self._group, self._lock, before_close=self._settle)
        arrays = self._group.runs[0].meta["stores"]["checkpoints.zarr"]["arrays"]
        self._dims = {n: arrays[n]["dims"][1:] for n in arrays}
        with self.nets.with_state(self._initial_state):
            self._buffer_update(step=0, episode=0, initial=self._initial_arrays)
        self._initial_state = self._initial_arrays = None

    def _check(self, meta: dict[str, Any], stores: Mapping[str, Any]) -> None:
        """Check what the run declares as :class:`~agents.core.store.RunWriter` checks it
        (run.json's format, then :func:`agents.core.declaration.check_declaration` with the
        declared shapes), so a recorded run is never one that ``open_run`` refuses; a refusal
        is one :class:`~agents.core.declaration.DeclarationError` line, and the lock is let
        go (the recorder is closed)."""
        from agents.core.declaration import DeclarationError, check_declaration
        from agents.core.format import MetaError, check_meta
        from agents.core.layout import empty_counts, stores_meta

        written = {**meta, "stores": stores_meta(stores), "checkpoint_every": self.every,
                   "status": "running", "complete_updates": 0, "counts": empty_counts(stores)}
        shapes = {name: {**{a: spec.shape for a, spec in store.arrays.items()},
                         **{a: np.shape(v) for a, v in store.fixed.items()}}
                  for name, store in stores.items()}
        try:
            try:
                check_meta(written, "run.json")
            except MetaError as error:
                raise DeclarationError(f"agents.record: {error}") from None
            check_declaration(written, shapes)
        except DeclarationError:
            self._closed = True
            self._lock.close()
            raise

    @staticmethod
    def _chunk(specs: Mapping[str, Any]) -> int:
        """Rows per chunk: about 4 MiB of the largest array (1 to 1000 rows)."""
        largest = max(int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize for s in specs.values())
        return int(max(1, min(1000, (4 << 20) // max(largest, 1))))

    def _replay_spec(self) -> Any:
        from agents.core.store import ArraySpec, StoreSpec

        s = self.task.state_dim
        action = (ArraySpec(("transition", "action_dim"), (self.nets.action_dim,), "float32",
                            "the action taken, environment units") if self.box else
                  ArraySpec(("transition",), (), "float32", "the action value"))
        return StoreSpec("transitions", {
            "state": ArraySpec(("transition", "variable"), (s,)), "action": action,
            "reward": ArraySpec(("transition",), ()),
            "next_state": ArraySpec(("transition", "variable"), (s,)),
            "terminated": ArraySpec(("transition",), (), "uint8",
                                    "1 where the environment ended the episode (no bootstrap)"),
        }, TRANSITION_CHUNK)

    def _record_specs(self, p: int) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        m = self.nets.members
        if self.box:
            return {"action": ArraySpec(("update", "action_dim", "probe"),
                                        (self.nets.action_dim, p), "float32",
                                        "the actor's action at each probe state"),
                    "critic_q": ArraySpec(("update", "member", "probe"), (m, p), "float32",
                                          "each critic's Q_i(s, pi(s))")}
        a = self.nets.n_actions
        return {"greedy": ArraySpec(("update", "member", "probe"), (m, p), "int8",
                                    "each member's greedy action index (ties to the lowest)"),
                "q": ArraySpec(("update", "member", "action", "probe"), (m, a, p), "float32",
                               "each member's Q of every action, by its own module")}

    def _settings(self) -> dict[str, Any]:
        return {"weights": "every" if self.nets.weights else "records",
                "checkpoint_every": self.every, "probe_points": self.probe_points,
                "flush_every": self.flush_every, "parameters": int(self.nets.parameters)}

    # -- training ------------------------------------------------------------------------------

    def transition(self, state: Any, action: Any, reward: float, next_state: Any,
                   terminated: bool = False) -> None:
        """One environment step: ``state``, the ``action`` taken (a discrete env: its index;
        a box env: the action vector as the env got it), ``reward``, ``next_state`` and whether
        the env ended the episode there (no bootstrap)."""
        self._check_open()
        s = np.asarray(state, np.float32).reshape(-1)
        s2 = np.asarray(next_state, np.float32).reshape(-1)
        n = self.task.state_dim
        if s.size != n or s2.size != n:
            raise ValueError(f"state and next_state must hold {n} numbers (the observation), "
                             f"got {s.size} and {s2.size}")
        if self.box:
            a = np.asarray(action, np.float32).reshape(-1)
            if a.size != self.nets.action_dim:
                raise ValueError(f"action must hold {self.nets.action_dim} numbers, got {a.size}")
        else:
            values = self.task.action_space["values"]
            index = int(np.asarray(action).reshape(-1)[0]) if np.size(action) == 1 else -1
            if not 0 <= index < len(values) or float(np.asarray(action).reshape(-1)[0]) != index:
                raise ValueError(f"action must be the action index 0..{len(values) - 1} the env "
                                 f"took, got {action!r}")
            a = np.float32(values[index])
        reward = float(reward)
        if not math.isfinite(reward):
            raise ValueError(f"reward must be a finite number, got {reward!r}")
        self._transitions.append((s, a, np.float32(reward), s2, np.uint8(bool(terminated))))
        if self._group is None:
            self._visited.append(s)

    def update(self, *, step: int, episode: int = 0) -> None:
        """One optimiser step made: the modules' current weights (or their decisions at the
        probe states) are update ``k`` of the run. ``step``: training steps so far;
        ``episode``: episodes completed."""
        self._check_open()
        step = _integer("step", step, 0)
        episode = _integer("episode", episode, 0)
        if self._group is None:
            self._create()
        self._buffer_update(step=step, episode=episode)
        if len(self._rows) >= self.flush_every:
            self.flush(background=True)

    def _buffer_update(self, *, step: int, episode: int, initial: Any = None) -> None:
        index = self.updates
        decisions, values = None, None
        if self.probe_tensor is not None:
            decisions, values = self.nets.record(self.probe_tensor)
        arrays = None
        if self._weight_rows is not None:
            arrays = self._weight_rows.add()  # the row's index among the buffered weights
        elif self.nets.weights:
            arrays = initial if initial is not None else self.nets.arrays()
        else:
            self.nets.state.copy_now()  # the last update's state_dict, for the next flush
            if index % self.every == 0:
                arrays = self._table(decisions)
        self._rows.append([arrays, step, episode, 0,
                           decisions if self.records else None])
        if self.tensorboard is not None and values is not None:
            self._live(values, step)
        self.updates += 1

    def _table(self, decisions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A kept update's arrays of the records path: its values at the probe states (the
        ``recorded`` model's table) and the full state_dict."""
        table = ({"probe_action": decisions["action"], "probe_critic_q": decisions["critic_q"]}
                 if self.box else {"probe_q": decisions["q"]})
        return {**{k: v.copy() for k, v in table.items()}, **self.nets.state.snapshot()}

    def _live(self, values: Any, step: int) -> None:
        """The live view: the decisions' churn on the probe states since the last update."""
        from agents.core.voting import vote

        board = self.tensorboard
        if self.box:
            action = values[0].numpy().astype(np.float64)
            if self._previous is not None:
                moved = np.sqrt(((action - self._previous) ** 2).sum(0))
                width = float(np.mean(np.asarray(self.nets.high) - np.asarray(self.nets.low)))
                low, high = getattr(self.nets, "actor_bounds", (None, None))
                if low is not None:
                    width = float(np.mean(np.asarray(high) - np.asarray(low)))
                board.add_scalar("volatility/moved_fraction",
                                 float((moved > MOVE_FRACTION * width).mean()), step)
                board.add_scalar("volatility/action_change", float(moved.mean()), step)
            self._previous = action
            return
        q = values  # [M, A, P]
        greedy = q.argmax(1)
        decision = vote(q.permute(2, 0, 1))
        if self._previous is not None:
            before_greedy, before = self._previous
            board.add_scalar("volatility/churn", float((decision != before).float().mean()),
                             step)
            board.add_scalar("volatility/member_change_fraction",
                             float((greedy != before_greedy).float().mean()), step)
        self._previous = (greedy, decision)

    def evaluation(self, *, step: int, ret: float, env_seed: int | None = None,
                   length: int | None = None, episode: int = 0,
                   solved: bool | None = None) -> None:
        """One evaluation episode of the newest update: its return ``ret``, the seed its env
        was reset with (``env_seed``, so a reader can re-simulate it where the weights are
        kept) and its ``length`` in steps; ``solved`` defaults to ``ret`` reaching the task's
        ``solved_threshold``."""
        self._check_open()
        ret = float(ret)
        if not math.isfinite(ret):
            raise ValueError(f"ret must be a finite number, got {ret!r}")
        if env_seed is not None and (isinstance(env_seed, bool)
                                     or not isinstance(env_seed, (int, np.integer))):
            raise ValueError(f"env_seed must be the integer the env was reset with, or None, "
                             f"got {env_seed!r}")
        if length is not None:
            length = _integer("length", length, 1)
        threshold = float(self.task.solved_threshold)
        record = {"episode": _integer("episode", episode, 0), "step": _integer("step", step, 0),
                  "update": max(self.updates - 1, 0), "return": ret,
                  "length": length, "env_seed": None if env_seed is None else int(env_seed),
                  "solved": bool(ret >= threshold) if solved is None else bool(solved)}
        if self.box:
            record.update({"distance": None, "traversed": None})
        self._evaluations.append(record)
        if self._group is not None and (self.updates - 1) % self.every:
            self.flush()  # the last update before a flush keeps its state_dict: the evaluated one

    def training(self, *, step: int, ret: float, length: int, episode: int | None = None,
                 **more: Any) -> None:
        """One training episode's record (``training.jsonl``): its return, length and any
        other JSON numbers (a loss)."""
        self._check_open()
        record = {"episode": len(self._training) + 1 if episode is None else int(episode),
                  "step": _integer("step", step, 0), "return": float(ret),
                  "length": _integer("length", length, 1)}
        record.update(more)
        self._training.append(record)

    # -- writing -------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"the recorder of {self.path} is closed; record another run with "
                             "a new agents.record(...)")

    def flush(self, background: bool = False) -> None:
        """Write everything buffered (crash-safe: the data, then run.json); ``background``:
        in a thread of its own while training goes on (the next flush waits for it)."""
        if self._group is None:
            return
        self._join()
        rows = self._rows
        if rows and rows[-1][0] is None:  # the format keeps the last update before a flush
            rows[-1][0] = (self.nets.arrays() if self.nets.weights else
                           self._table(rows[-1][4]))
        weights = None if self._weight_rows is None else self._weight_rows.take()
        batch = (rows, weights, self._transitions, self._training, self._evaluations)
        self._rows, self._transitions, self._training, self._evaluations = [], [], [], []
        self._flusher.run(self._write, batch, background)
        if not background:
            self._join()

    def _write(self, batch: tuple) -> None:
        """Hand ``batch`` to the run's writer and flush it (in the flush's thread where in
        the background; an error is raised by :meth:`_join`)."""
        rows, weights, transitions, training, evaluations = batch
        write_batch(self._group, self._updates(rows, weights), transitions, training,
                    evaluations)

    def _updates(self, rows: list[list], weights: Any):
        """The buffered updates as the group writer takes them (a run axis first), each
        update's weights checked for NaN and infinity just before it is handed over."""
        named = finite = None
        if weights is not None:
            finite = WeightRows.finite_rows(weights)
            named = self._weight_rows.arrays(weights)  # last: it hands the blocks back
        for arrays, step, episode, replay, decisions in rows:
            if isinstance(arrays, int):  # a row of the buffered weights
                j = arrays
                if not finite[j]:
                    self._note_non_finite({k: v[j] for k, v in named.items()})
                arrays = {k: v[j:j + 1] for k, v in named.items()}
            elif arrays is not None:
                self._note_non_finite(arrays)
                arrays = {k: v[None] for k, v in arrays.items()}
            yield (arrays, step, episode, replay,
                   None if decisions is None else {k: v[None] for k, v in decisions.items()})

    def _note_non_finite(self, arrays: Mapping[str, np.ndarray]) -> None:
        """As :class:`~agents.core.store.RunWriter` does: members whose weights hold a NaN or an
        infinity are noted in run.json ``non_finite`` (the first such update, every such
        member; the analysis gives them no vote) and warned about once (at the next join)."""
        from agents.core.declaration import non_finite_members

        bad = non_finite_members(arrays, self._dims, self.nets.members)
        if not bad:
            return
        run = self._group.runs[0]
        update = int(run.meta["counts"]["updates"] + self._group.pending_updates)
        note = run.meta.get("non_finite") or {"update": update, "members": []}
        run.meta["non_finite"] = {"update": int(note["update"]),
                                  "members": sorted({*note["members"], *bad})}
        if not note["members"]:
            self._warning = (f"{self.path}: update {update}: the weights of member(s) "
                             f"{', '.join(map(str, bad))} are not finite (NaN or inf); they "
                             "are kept as given and noted in run.json non_finite, and the "
                             "analysis gives a member without finite Q no vote")

    def _join(self) -> None:
        """Wait for the flush in progress; raise its error, if it had one (one line)."""
        error = self._flusher.join()
        if self._warning is not None:
            warning, self._warning = self._warning, None
            warnings.warn(warning, RuntimeWarning, stacklevel=3)
        if error is not None:
            raise ValueError(f"writing {self.path} failed: {type(error).__name__}: "
                             f"{' '.join(str(error).split())}") from error

    def close(self, status: str = "complete", error: str | None = None) -> None:
        """Flush (unless ``status`` is ``failed``), set the run's status and release its lock.
        A run without any update gets update 0 alone."""
        if self._closed:
            return
        self._closed = True
        if self._writer is None and status != "failed":
            try:
                self._create()
            except BaseException:
                self._lock.close()
                raise
        if self._writer is None:
            self._lock.close()
            return
        self._writer.close(status, error=error)  # _settle, the status, then the lock

    def _settle(self, status: str) -> None:
        """Before the status is set: the flush in progress waited for (its error raised
        unless the run failed anyway), then the last buffered updates flushed."""
        try:
            self._join()
        except ValueError:
            if status != "failed":
                raise
        if status != "failed":
            self.flush()

    @property
    def meta(self) -> dict[str, Any] | None:
        """The run's run.json as last committed (``None`` before the run exists)."""
        return None if self._group is None else self._group.runs[0].meta

    def __repr__(self) -> str:
        kind = "weights" if self.nets.weights else "records"
        return f"Recorder({str(self.path)!r}, {kind}, updates={self.updates})"
