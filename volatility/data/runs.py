"""Opening runs through the documented run format (``docs/run-format.md``), nothing else.

:func:`open_run` gives a :class:`Run`: its metadata, lazy xarray views of its checkpoints and
replay memory, its training and evaluation records, and :meth:`Run.network` to evaluate a
checkpoint's Q-networks. :func:`open_runs` finds every run below a folder and groups the reruns
of each configuration (everything but the seed). Every array and record is sliced to the counts
in ``run.json``, so a run still being written reads up to its last complete flush.

Both take a local path or a URL (``s3://bucket/runs``, anything fsspec reaches; credentials
and endpoint from the environment or fsspec's configuration, ``docs/object-storage.md``): a
run at a URL is read in place through zarr's ``FsspecStore`` (nothing is downloaded whole),
with the same checks and the same one-line errors. :attr:`Run.location` says where a run is.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
import xarray as xr
import zarr

from agents.core.format import upgrade_meta
from agents.core.integrity import stored_arrays
from agents.core.remote import UrlPath
from volatility.data.models import DecisionModel, model_from_meta
from volatility.data.models.mlp import MemberNetworks, NetworkSpec
from volatility.data.records import (
    RunError,
    Skipped,
    cannot_read,
    check_command,
    check_damage,
    check_declared,
    damaged_message,
    evaluation_dataset,
    find_runs,
    guarded,
    location,
    one_line,
    printable,
    read_meta,
    record_columns,
    solved_threshold,
    store_exists,
    zarr_source,
)
from volatility.data.spaces import DecisionSpace, space_of
from volatility.data.taskview import StateVariables, TaskView

__all__ = ["Run", "RunCollection", "NetworkSpec", "MemberNetworks", "TaskView", "StateVariables",
           "open_run", "open_runs", "RunError", "stored_shapes", "check_declarations"]


def _as_ints(values: Sequence[Any] | np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.int64)


def _meta_field(key: str, kind: type, doc: str | None = None) -> property:
    """A read-only :class:`Run` property: ``kind(run.json[key])``."""
    return property(lambda run: kind(run.meta[key]), doc=doc or f"``run.json`` ``{key}``.")


class Run:
    """One run (one configuration, one seed), read through the documented format.

    Open it with :func:`open_run`. Arrays are lazy: nothing big is read until asked for.
    """

    def __init__(self, path: Path | UrlPath, meta: dict[str, Any]):
        self.path = path if isinstance(path, UrlPath) else Path(path)
        """The run directory: a :class:`~pathlib.Path`, or a
        :class:`~agents.core.remote.UrlPath` (printing as its URL) for a run read from a URL."""
        self.location = str(self.path)
        """Where the run is, as a string :func:`open_run` opens again (in another process): the
        URL of a run read from one, else the local path."""
        self.format_version = int(meta["format_version"])
        """The format version of ``run.json`` on disk (:attr:`meta` is always version 2)."""
        self.meta = upgrade_meta(meta)
        """``run.json`` in the version-2 shape (:func:`agents.core.format.upgrade_meta`)."""
        self.decision_model: DecisionModel = model_from_meta(self.meta, self.path)
        """The run's decision model (:mod:`volatility.data.models`, by ``decision_model.kind``)."""
        self.task_spec = TaskView.from_meta(self.meta)
        """The run's task: state variables, units, wrap, default grid and fixed values."""
        self.checkpoints  # noqa: B018 -- open now, so a damaged store fails at open_run

    @property
    def network_spec(self) -> DecisionModel:
        """The decision model (its former name; an :class:`NetworkSpec` for ``mlp`` runs)."""
        return self.decision_model

    # -- identity ------------------------------------------------------------------------------

    @property
    def config(self) -> dict[str, Any]:
        """The learner's hyper-parameters (``run.json`` ``config``; from format version 2 the
        task's settings, such as the swing-up's physics, are :attr:`task_spec` ``.settings``)."""
        return dict(self.meta["config"])

    algorithm = _meta_field("algorithm", str)

    @property
    def task(self) -> str:
        """The task's id, e.g. ``swingup`` (``run.json`` ``task.id``)."""
        return self.task_spec.id

    @property
    def action_space(self) -> dict[str, Any]:
        """``run.json`` ``action_space`` (a copy), e.g. ``{"kind": "discrete", "values":
        [-1.0, 0.0, 1.0], ...}``."""
        return json.loads(json.dumps(self.meta["action_space"]))

    checkpoint_every = _meta_field("checkpoint_every", int, "Full weights are kept for updates "
                                   "0, k, 2k, ... (and the last of each flush).")
    ensemble_size = _meta_field("ensemble_size", int)
    seed = _meta_field("seed", int)
    status = _meta_field("status", str, "``running``, ``complete``, ``failed`` or ``diverged``.")
    complete_updates = _meta_field("complete_updates", int, "Checkpoints that are complete "
                                   "(update 0, the initial weights, included).")

    @property
    def is_complete(self) -> bool:
        return self.status == "complete"

    @property
    def note(self) -> str | None:
        """A one-line note when the run is not complete (what is read of it), else ``None``."""
        if self.is_complete:
            return None
        last = self.complete_updates - 1
        if self.status == "diverged":  # stopped at a non-finite update (nothing after is kept)
            info = self.meta.get("diverged") if isinstance(self.meta.get("diverged"), dict) \
                else {}
            at = f" at update {info['update']}" if "update" in info else ""
            what = f" ({info['what']} not finite)" if "what" in info else ""
            return (f"{self.name} diverged{at}{what}: read up to its last update before the "
                    f"divergence, {last}; nothing after it is shown")
        if self.status == "failed":
            why = self.meta.get("error") or "no reason recorded"
            return f"{self.name} failed ({why}): read up to its last complete update, {last}"
        return (f"{self.name} is {self.status} (still being written?): read up to its last "
                f"complete update, {last}")

    @property
    def name(self) -> str:
        """The run directory's name."""
        return self.path.name

    @property
    def label(self) -> str:
        """The configuration's readable name, e.g. ``swingup-crowdq-e20``."""
        return f"{self.task}-{self.algorithm}-e{self.ensemble_size}"

    @property
    def group_key(self) -> tuple[str, str, int, str]:
        """What reruns share: algorithm, task, ensemble size and the configuration minus seed."""
        config = {k: v for k, v in self.config.items() if k != "seed"}
        if self.task_spec.settings:  # the task's own settings (the swing-up's physics) count too
            config.setdefault("physics", dict(self.task_spec.settings))
        return (self.algorithm, self.task, self.ensemble_size,
                json.dumps(config, sort_keys=True, default=str))

    @property
    def state_variables(self) -> StateVariables:
        """The state variables in state order (``task.state``), carrying the task's defaults."""
        return StateVariables(self.task_spec.state_variables, self.task_spec)

    @cached_property
    def decision_space(self) -> DecisionSpace:
        """What a decision is for this run (:mod:`volatility.data.spaces`), from its
        ``action_space``: :class:`~volatility.data.spaces.Discrete` or
        :class:`~volatility.data.spaces.Box`."""
        return space_of(self.meta["action_space"])

    @property
    def actions(self) -> tuple[float, ...]:
        """The discrete action values (``action_space.values``; empty for box actions)."""
        return tuple(float(a) for a in self.meta["action_space"].get("values", ()))

    @property
    def solved_threshold(self) -> float:
        return solved_threshold(self.meta)

    def __repr__(self) -> str:
        return (f"Run({self.name!r}, ensemble_size={self.ensemble_size}, seed={self.seed}, "
                f"status={self.status!r}, complete_updates={self.complete_updates})")

    # -- data ----------------------------------------------------------------------------------

    def _open_zarr(self, name: str, missing: str) -> xr.Dataset:
        """The run's store ``name``, opened lazily; a RunError if it is not there (``missing``
        ends the message: why that matters, and the fix) or does not open."""
        store = self.path / name
        if not store_exists(store):
            raise RunError(f"{self.path} has no {name}{missing}")
        try:
            return xr.open_zarr(zarr_source(store), consolidated=None)
        except RunError:
            raise
        except Exception as error:  # zarr raises many kinds; all mean the same to a reader
            raise RunError(f"{printable(store)} cannot be opened ({type(error).__name__}: "
                           f"{one_line(error)}); the store is damaged: run "
                           f"`{check_command(self.path)}`, then retrain the run or restore "
                           "the store from a copy") from None

    def _open_store(self, name: str, rows: int, missing: str) -> xr.Dataset:
        """A store of the run sliced to ``rows`` along ``update``, its reads guarded."""
        store = self.path / name
        ds = self._open_zarr(name, missing)
        held = ds.sizes.get("update", 0)
        if held < rows:
            raise RunError(f"{store} holds {held} rows but run.json counts {rows}: the store "
                           "is damaged; retrain the run")
        # Readers follow the counts: anything past them is an uncommitted flush.
        ds = guarded(ds.isel(update=slice(0, rows)), store, self.path)
        ds = ds.set_coords([c for c in ("step", "episode", "replay") if c in ds.data_vars])
        if "update" not in ds.coords:
            ds = ds.assign_coords(update=np.arange(rows))
        if "step" not in ds.coords:
            raise RunError(f"{store} has no 'step' array (see docs/run-format.md)")
        return ds

    @cached_property
    def checkpoints(self) -> xr.Dataset:
        """Every complete checkpoint, lazily: ``w<i>``/``b<i>`` over ``(update, member, ...)``.

        With ``checkpoint_every`` k > 1 the rows are updates 0, k, 2k, ... (and the last of
        each flush): the ``update`` coordinate gives each row's optimiser-update index.
        """
        ds = self._open_store("checkpoints.zarr", int(self.meta["counts"]["checkpoints"]),
                              ", so its networks cannot be read; retrain the run or copy the "
                              "store back")
        missing = [n for n in self.decision_model.parameters if n not in ds]
        if missing:
            raise RunError(f"{self.path / 'checkpoints.zarr'} lacks the arrays "
                           f"{', '.join(missing)} named in run.json; the store does not belong "
                           "to this run.json")
        return ds

    @cached_property
    def weight_updates(self) -> np.ndarray:
        """The updates whose full weights are kept (int64, ascending): every complete update
        when ``checkpoint_every`` is 1."""
        if self.checkpoint_every == 1:
            return np.arange(self.complete_updates, dtype=np.int64)
        return _as_ints(self.checkpoints["update"].values)

    @cached_property
    def decision_records(self) -> xr.Dataset | None:
        """The decision records (``decisions.zarr``), lazily, or ``None`` when the run keeps
        none: ``greedy (update, member, probe)`` int8 (each member's greedy action index),
        ``q (update, member, action, probe)`` float16 where recorded, and ``probe_state
        (probe, variable)``; coordinates ``update`` and ``step``. A box-action run
        (:attr:`decision_space` a :class:`~volatility.data.spaces.Box`, DDPG) records ``action
        (update, action_dim, probe)`` and ``critic_q (update, member, probe)`` float32 instead
        of ``greedy`` (:meth:`~volatility.data.spaces.DecisionSpace.required_records`)."""
        spec = self.meta.get("decision_records")
        if not spec:
            return None
        name = spec.get("store", "decisions.zarr")
        ds = self._open_store(name, int(self.meta["counts"]["decisions"]), " but run.json "
                              "declares decision records; restore the store from a copy, or "
                              "retrain the run")
        probe = spec.get("probe", "probe_state")
        wanted = self.decision_space.required_records(spec.get("records"))
        for array in (*wanted, probe):
            if array not in ds:
                raise RunError(f"{printable(self.path / name)} lacks {array!r} (see "
                               "docs/run-format.md, decision records)")
        if probe != "probe_state":
            ds = ds.rename({probe: "probe_state"})
        return ds

    @cached_property
    def steps(self) -> np.ndarray:
        """The training step of each complete update (int64)."""
        if self.checkpoint_every == 1:
            return _as_ints(self.checkpoints["step"].values)
        records = self.decision_records
        n = self.complete_updates
        if records is not None and records.sizes.get("update", 0) >= n and np.array_equal(
                _as_ints(records["update"].values[:n]), np.arange(n)):
            return _as_ints(records["step"].values[:n])
        raise RunError(f"{self.name} keeps weights every {self.checkpoint_every} updates and no "
                       "decision record of every update, so the training steps of the other "
                       "updates are unknown; analyse its checkpoints by update index")

    @cached_property
    def replay(self) -> xr.Dataset:
        """The replay memory, lazily: ``state``, ``action``, ``reward``, ``next_state``."""
        ds = self._open_zarr("replay.zarr", ", so visited states are unknown; analyse the grid "
                             "only, or retrain the run")
        n = self.meta["counts"].get("transitions", ds.sizes.get("transition", 0))
        return guarded(ds.isel(transition=slice(0, int(n))), self.path / "replay.zarr", self.path)

    @cached_property
    def evaluations(self) -> xr.Dataset:
        """Evaluation records along ``evaluation``: ``return``, ``first_up_step``, ``solved``
        (:func:`volatility.data.records.evaluation_dataset`)."""
        ds = evaluation_dataset(self.path, self.meta)
        ds.attrs["run"] = self.name
        return ds

    @cached_property
    def training(self) -> xr.Dataset:
        """Training records along ``episode``: ``step``, ``return``, ``td_error``."""
        records, columns = record_columns(self.path, "training", self.meta,
                                          ("return", "td_error"), ("step", "episode"))
        numbered = np.array(["episode" in r for r in records], dtype=bool)
        episodes = np.where(numbered, columns.pop("episode"), np.arange(1, len(records) + 1))
        data = {k: ("episode", columns[k]) for k in ("step", "return", "td_error")}
        return xr.Dataset(data, coords={"episode": episodes}, attrs={"run": self.name})

    def update_at(self, step: int) -> int:
        """The last complete update made at or before training step ``step``.

        Several updates share a step (every replay of an episode is made at its end), so
        ``checkpoints.sel(step=...)`` is ambiguous; this picks the latest of them.
        """
        index = int(np.searchsorted(self.steps, step, side="right")) - 1
        if index < 0:
            raise ValueError(f"{self.name} has no update at or before step {step} (its first "
                             f"is at step {int(self.steps[0])})")
        return index

    def has_weights(self, updates: Sequence[int] | np.ndarray) -> bool:
        """Whether every one of ``updates`` has its full weights in ``checkpoints.zarr``."""
        index = _as_ints(updates)
        if self.checkpoint_every == 1:
            return bool(index.size == 0 or (index.min() >= 0
                                            and index.max() < self.complete_updates))
        return bool(np.isin(index, self.weight_updates).all())

    def parameters(self, updates: Sequence[int] | np.ndarray, *,
                   broadcast: bool = True) -> list[torch.Tensor]:
        """The weights of ``updates`` as float32 tensors ``[len(updates), member, ...]``.

        An array shared by the members (no ``member`` dimension, such as a cnn's convolutions:
        the decision model's ``shared``) is ``[len(updates), ...]`` as stored when
        ``broadcast`` is false, else repeated along a ``member`` dimension (a view, no copy).
        """
        index = _as_ints(updates)
        if index.size and (index.min() < 0 or index.max() >= self.complete_updates):
            raise IndexError(f"updates must lie in 0..{self.complete_updates - 1}")
        rows = index
        if self.checkpoint_every != 1:
            kept = self.weight_updates
            rows = np.searchsorted(kept, index)
            absent = (rows >= len(kept)) | (kept[np.minimum(rows, len(kept) - 1)] != index)
            if absent.any():
                first = int(index[absent][0])
                raise RunError(f"{self.name} keeps weights every {self.checkpoint_every} "
                               f"updates; update {first} has none (its greedy actions are in "
                               "the decision records): choose updates from run.weight_updates")
        selection: slice | np.ndarray = rows
        if rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
            selection = slice(int(rows[0]), int(rows[0]) + rows.size)  # a plain zarr slice
        names = list(self.decision_model.parameters)
        part = self.checkpoints[names].isel(update=selection)
        out = []
        for name in names:
            array = part[name]
            tensor = torch.from_numpy(np.ascontiguousarray(array.values, dtype=np.float32))
            if broadcast and "member" not in array.dims:
                tensor = tensor.unsqueeze(1).expand(tensor.shape[0], self.ensemble_size,
                                                    *tensor.shape[1:])
            out.append(tensor)
        return out

    @cached_property
    def update_bytes(self) -> int:
        """Bytes of one update's weights as float32 (every array of the decision model, the
        shared ones once): what a chunk of updates costs to read."""
        total = 0
        for name in self.decision_model.parameters:
            shape = self.checkpoints[name].shape[1:]
            total += 4 * int(np.prod(shape, dtype=np.int64))
        return int(total)

    def network(self, update: int = -1) -> Any:
        """The networks of every member at checkpoint ``update`` (negative counts from the end):
        a :class:`MemberNetworks` for ``mlp`` runs, ``net(states) -> Q [member, ..., action]``;
        for ``cnn`` runs a :class:`volatility.data.models.cnn.ConvNetworks`, which also takes
        the frames a pixel task's policy gets; for ``actor-critics`` runs an
        :class:`volatility.data.models.actor_critics.ActorCriticsNetworks` (``net.act(states)``,
        ``net(states) -> Q_i(s, pi(s))``). The run's last update, when its weights are not
        kept, is the last kept one."""
        n = self.complete_updates
        if not -n <= update < n:
            raise IndexError(f"update {update} is outside 0..{n - 1}")
        update = update % n
        if update == n - 1 and not self.has_weights([update]):
            update = int(self.weight_updates[-1])
        if self.checkpoint_every == 1:
            step = int(self.steps[update])
        else:
            row = int(np.searchsorted(self.weight_updates, update))
            step = int(self.checkpoints["step"].values[row])
        params = [p[0] for p in self.parameters([update], broadcast=False)]
        try:
            return self.decision_model.networks(params, update, step)
        except NotImplementedError:
            raise RunError(f"{self.name}'s decision model is {self.decision_model.kind!r}, "
                           "which has no networks to call: evaluate it with "
                           "volatility.q_values_at_states") from None


def stored_shapes(run_dir: Path | UrlPath, meta: dict[str, Any]) -> dict[str, dict]:
    """The shapes of the arrays ``run.json`` declares, as stored (a row array's after its row
    dim, a fixed array's whole: :data:`agents.core.declaration.Shapes`). An array or store
    whose metadata cannot be read is left out: the integrity check names it as damage."""
    return _stored(run_dir, meta)[0]


def _stored(run_dir: Path | UrlPath, meta: dict[str, Any]) -> tuple[dict, dict]:
    """:func:`stored_shapes`, and the arrays' dtypes as stored (``store -> array -> dtype``)."""

    def open_store(store: str) -> Any:
        if not store_exists(run_dir / store):
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return zarr.open_group(zarr_source(run_dir / store), mode="r",
                                   use_consolidated=False)

    return stored_arrays(meta, open_store)


def check_declarations(path: Path | UrlPath, meta: dict[str, Any]) -> None:
    """A checked run.json's declarations (:func:`agents.core.declaration.check_declaration`),
    the decision model's own first (its kind's ``from_meta``), then against the arrays as
    stored (their shapes and dtypes): one :class:`RunError` line, the same from
    :func:`open_run`, ``volatility check`` and the writer (never called damage: run.json
    disagrees with itself)."""
    model_from_meta(upgrade_meta(meta), path)
    check_declared(upgrade_meta(meta), path, *_stored(path, meta))


def open_run(path: str | Path) -> Run:
    """Open one run directory; raise :class:`RunError` with a one-line message if it is not one.

    ``path`` is a local folder or a URL (``s3://bucket/runs/swingup-crowdq-e20-s3``; anything
    fsspec reaches), read in place, with the same checks.

    ``run.json`` is checked against the format, and the run against its counts (the quick
    :func:`agents.core.integrity.check_run`: every chunk and record the counts imply is on disk, the
    arrays are long enough and hold ``ensemble_size`` members), so a damaged run is refused
    here rather than read as zeros. A chunk that is on disk but does not decode raises a
    RunError when it is read.
    """
    path = location(path)
    if not isinstance(path, UrlPath):
        try:
            exists = path.exists()
        except OSError as error:
            raise RunError(cannot_read(path, error)) from None
        if not exists:
            raise RunError(f"{printable(path)} does not exist: give the path of a run directory "
                           "(a folder holding run.json)")
    meta = read_meta(path)
    check_declarations(path, meta)  # as `volatility check` and the writer check them
    if meta["complete_updates"] < 1:
        raise RunError(f"{printable(path)} has zero complete updates (nothing flushed yet): wait "
                       "for its first flush, or resume/retrain it")
    if not store_exists(path / "checkpoints.zarr"):
        raise RunError(f"{printable(path)} has no checkpoints.zarr, so its networks cannot be "
                       "read; retrain the run or copy the store back")
    try:
        damage = check_damage(path, meta, decode=False)
    except OSError as error:
        raise RunError(cannot_read(Path(error.filename or path), error)) from None
    if damage:
        raise RunError(damaged_message(path, damage))
    return Run(path, meta)


class RunCollection:
    """The runs below a folder, grouped into reruns of one configuration.

    Iterating gives every run; :attr:`groups` maps a readable configuration label (such as
    ``swingup-crowdq-e20``) to its runs sorted by seed; :attr:`by_ensemble_size` maps the
    ensemble size to its runs.
    """

    def __init__(self, runs: Sequence[Run], skipped: Sequence[Skipped] = ()):
        self.skipped: list[Skipped] = list(skipped)
        """Folders below the root that were not read (:func:`volatility.data.records.find_runs`)."""
        self.runs = sorted(runs, key=lambda r: (r.group_key[:3], r.group_key, r.seed))
        keyed: dict[tuple, list[Run]] = {}
        for run in self.runs:
            keyed.setdefault(run.group_key, []).append(run)
        self.groups: dict[str, list[Run]] = {}
        for key, members in keyed.items():
            self.groups[_group_label(key, keyed)] = members

    @property
    def by_ensemble_size(self) -> dict[int, list[Run]]:
        out: dict[int, list[Run]] = {}
        for run in self.runs:
            out.setdefault(run.ensemble_size, []).append(run)
        return dict(sorted(out.items()))

    @property
    def notes(self) -> list[str]:
        """The notes of runs that are not complete, then of the folders that were not read."""
        return [r.note for r in self.runs if r.note] + self.skipped_notes

    @property
    def skipped_notes(self) -> list[str]:
        """One note per folder that was not read (unreadable, or a link not followed)."""
        return [f"not read: {s}" for s in self.skipped]

    def __iter__(self) -> Iterator[Run]:
        return iter(self.runs)

    def __len__(self) -> int:
        return len(self.runs)

    def __getitem__(self, label: str) -> list[Run]:
        return self.groups[label]

    def __repr__(self) -> str:
        parts = ", ".join(f"{label}: {len(runs)}" for label, runs in self.groups.items())
        return f"RunCollection({len(self.runs)} runs; {parts})"


def _group_label(key: tuple, keyed: dict[tuple, list[Run]]) -> str:
    """``task-algorithm-e<N>``, plus the differing settings when configurations share that."""
    algorithm, task, size, config = key
    base = f"{task}-{algorithm}-e{size}"
    rivals = [k for k in keyed if k[:3] == key[:3] and k != key]
    if not rivals:
        return base
    mine = json.loads(config)
    others = [json.loads(k[3]) for k in rivals]
    differing = sorted(k for k in set(mine).union(*others)
                       if any(o.get(k) != mine.get(k) for o in others))
    return f"{base} [{', '.join(f'{k}={mine.get(k)!r}' for k in differing)}]"


def open_runs(root: str | Path) -> RunCollection:
    """Every run at or below ``root``, grouped by configuration except the seed.

    Folders that cannot be read, or that hold a run's stores without a ``run.json``, are listed
    in :attr:`RunCollection.skipped` (and its :attr:`~RunCollection.notes`); a RunError is
    raised when no run can be read, or when a run found is damaged. ``root`` may be a URL
    (``s3://bucket/runs``): its runs are read in place.
    """
    skipped: list[Skipped] = []
    paths = find_runs(location(root), skipped)
    return RunCollection([open_run(p) for p in paths], skipped)
