"""Opening runs through the documented run format (``docs/run-format.md``), nothing else.

:func:`open_run` gives a :class:`Run`: its metadata, lazy xarray views of its checkpoints and
replay memory, its training and evaluation records, and :meth:`Run.network` to evaluate a
checkpoint's Q-networks. :func:`open_runs` finds every run below a folder and groups the reruns
of each configuration (everything but the seed). Every array and record is sliced to the counts
in ``run.json``, so a run still being written reads up to its last complete flush.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
import xarray as xr
from xarray.backends import BackendArray
from xarray.core import indexing

from agents.core.integrity import Damage, check_run
from volatility.data.grid import STATE_VARIABLES
from volatility.data.records import (
    RunError,
    Skipped,
    cannot_read,
    evaluation_dataset,
    find_runs,
    printable,
    read_meta,
    read_records,
    solved_threshold,
)

__all__ = ["Run", "RunCollection", "NetworkSpec", "MemberNetworks", "open_run", "open_runs",
           "RunError"]

ACTIVATIONS = ("tanh", "relu", "identity")
NETWORK_KINDS = ("mlp",)


def _check_command(path: Path) -> str:
    return f"volatility check {shlex.quote(printable(path))}"


def damaged_message(path: Path, damage: Sequence[Damage]) -> str:
    """The one-line refusal of a damaged run: the first damage, how many more, and the fix."""
    more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
    first = damage[0]
    return (f"{printable(path)} is damaged: {printable(first.path)}: {first.problem}{more}; run "
            f"`{_check_command(path)}` for the full list, then retrain the run or restore the "
            "damaged files from a copy")


def _one_line(text: str, limit: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _GuardedArray(BackendArray):
    """A lazily read variable of a run's store whose reads turn any decoding error (zarr and
    numcodecs raise many kinds for a garbage or truncated chunk) into a one-line RunError."""

    def __init__(self, variable: xr.Variable, store: Path, run: Path):
        self.variable = variable
        self.shape = variable.shape
        self.dtype = variable.dtype
        self.store = store
        self.run = run

    def __getitem__(self, key: indexing.ExplicitIndexer) -> np.ndarray:
        return indexing.explicit_indexing_adapter(key, self.shape, indexing.IndexingSupport.OUTER,
                                                  self._read)

    def _read(self, key: tuple) -> np.ndarray:
        try:
            return np.asarray(self.variable[key].values)
        except (MemoryError, RunError):
            raise
        except OSError as error:
            raise RunError(cannot_read(Path(error.filename or self.store), error)) from None
        except Exception as error:  # a chunk that does not decode: zarr/numcodecs errors
            raise RunError(f"{printable(self.store)}: a chunk cannot be decoded "
                           f"({type(error).__name__}: {_one_line(error)}): the store is damaged;"
                           f" run `{_check_command(self.run)}` for the full list, then retrain "
                           "the run or restore the store from a copy") from None


def _guarded(ds: xr.Dataset, store: Path, run: Path) -> xr.Dataset:
    """``ds`` with every lazily read variable behind :class:`_GuardedArray`."""

    def wrap(variable: xr.Variable) -> xr.Variable:
        if isinstance(variable, xr.IndexVariable):  # already in memory (a pandas index)
            return variable
        lazy = indexing.LazilyIndexedArray(_GuardedArray(variable, store, run))
        return xr.Variable(variable.dims, lazy, variable.attrs, variable.encoding)

    return xr.Dataset({n: wrap(ds[n].variable) for n in ds.data_vars},
                      coords={n: wrap(ds[n].variable) for n in ds.coords}, attrs=ds.attrs)


def _activate(h: torch.Tensor, activation: str) -> torch.Tensor:
    if activation == "tanh":
        return torch.tanh_(h)
    if activation == "relu":
        return torch.relu_(h)
    return h


@dataclass(frozen=True)
class NetworkSpec:
    """A run's network description (``run.json`` ``network``), checked and ready to evaluate."""

    layers: tuple[tuple[int, int], ...]
    activation: str
    parameter_names: tuple[str, ...]
    state_inputs: tuple[int, ...]
    """The input index of each state variable, in state order."""
    state_scales: tuple[float, ...]
    """The network sees ``state / scale``, per state variable in state order."""
    action_input: bool
    action_index: int | None
    action_scale: float
    actions: tuple[float, ...]

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer widths."""
        return tuple(fan_out for _, fan_out in self.layers[:-1])

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where: Path) -> NetworkSpec:
        """Parse and check ``meta["network"]``; raise :class:`RunError` naming the problem."""
        net = meta.get("network")
        state_variables = _state_variables(meta)

        def bad(problem: str) -> RunError:
            return RunError(f"{where}: run.json 'network' {problem} (see docs/run-format.md, "
                            "'network'); fix the writer or the file")

        if not isinstance(net, dict):
            raise bad("is not an object")
        if net.get("kind", "mlp") not in NETWORK_KINDS:
            raise RunError(f"{where}: run.json network kind {net.get('kind')!r} is unknown; this "
                           f"reader knows {', '.join(map(repr, NETWORK_KINDS))} (see "
                           "docs/run-format.md): upgrade crowd-volatility, or analyse the run "
                           "with the program that wrote it")
        try:
            layers = tuple((int(a), int(b)) for a, b in net["layers"])
            actions = tuple(float(a) for a in net["actions"])
            action_input = bool(net.get("action_input", True))
            inputs = list(net["inputs"])
        except (KeyError, TypeError, ValueError) as error:
            raise bad(f"lacks or mangles {error}") from None
        if not layers or any(a < 1 or b < 1 for a, b in layers):
            raise bad("has no layers or an empty one")
        if any(layers[i][1] != layers[i + 1][0] for i in range(len(layers) - 1)):
            raise bad(f"has layers that do not chain: {list(layers)}")
        activation = net.get("activation", "tanh")
        if activation not in ACTIVATIONS:
            raise bad(f"has activation {activation!r}; this reader knows {', '.join(ACTIVATIONS)}")
        names = tuple(net.get("parameter_names")
                      or [f"{k}{i}" for i in range(len(layers)) for k in "wb"])
        if len(names) != 2 * len(layers):
            raise bad("has parameter_names that do not match its layers")
        if not actions:
            raise bad("has no actions")
        n_in, n_out = layers[0][0], layers[-1][1]
        n_state = len(state_variables)
        if len(inputs) != n_in:
            raise bad(f"lists {len(inputs)} inputs for a first layer of {n_in}")
        if n_in != n_state + int(action_input):
            raise bad(f"has {n_in} inputs for {n_state} state variables"
                      f"{' and the action' if action_input else ''}")
        if n_out != (1 if action_input else len(actions)):
            raise bad(f"has {n_out} outputs; expected {1 if action_input else len(actions)}")
        try:
            scales = [float(i.get("scale", 1.0)) for i in inputs]
        except (AttributeError, TypeError, ValueError):
            raise bad("has inputs that are not {name, scale} objects") from None
        if any(s == 0 or not math.isfinite(s) for s in scales):
            raise bad("has an input scale of zero or not finite")
        # State inputs by name when the inputs are named after the state variables, else in
        # state order; the action, when an input, is the last one (the format says so).
        input_names = [i.get("name") for i in inputs[:n_state]]
        if sorted(input_names) == sorted(state_variables):
            state_inputs = tuple(input_names.index(v) for v in state_variables)
        else:
            state_inputs = tuple(range(n_state))
        return cls(
            layers=layers, activation=activation, parameter_names=names,
            state_inputs=state_inputs,
            state_scales=tuple(scales[i] for i in state_inputs),
            action_input=action_input,
            action_index=n_in - 1 if action_input else None,
            action_scale=scales[-1] if action_input else 1.0,
            actions=actions,
        )


class MemberNetworks:
    """One checkpoint's networks (all members): ``net(states [..., S]) -> Q [member, ..., action]``.

    ``params`` are ``[w0, b0, w1, b1, ...]`` with a leading ``member`` dimension (float32).
    NumPy states give a NumPy result, tensors a tensor. This is the plain, general evaluation;
    :func:`volatility.q_values` is the fast one over grids.
    """

    def __init__(self, spec: NetworkSpec, params: Sequence[torch.Tensor], update: int = -1,
                 step: int = -1):
        self.spec = spec
        self.params = [torch.as_tensor(p, dtype=torch.float32) for p in params]
        self.update = update
        self.step = step

    @property
    def members(self) -> int:
        return int(self.params[0].shape[0])

    def __call__(self, states: Any) -> Any:
        as_numpy = not isinstance(states, torch.Tensor)
        s = torch.as_tensor(np.asarray(states) if as_numpy else states, dtype=torch.float32)
        if s.ndim < 1 or s.shape[-1] != len(self.spec.state_scales):
            raise ValueError(f"states must be [..., {len(self.spec.state_scales)}] (one value per "
                             f"state variable), got {tuple(s.shape)}")
        batch = s.shape[:-1]
        q = evaluate_networks(self.spec, self.params, s.reshape(-1, s.shape[-1]))
        q = q.movedim(-2, -1).reshape(*q.shape[:-2], *batch, q.shape[-2])  # [member, ..., A]
        return q.numpy() if as_numpy else q

    def __repr__(self) -> str:
        return (f"MemberNetworks(update={self.update}, step={self.step}, members={self.members}, "
                f"layers={list(self.spec.layers)})")


def network_inputs(spec: NetworkSpec, states: torch.Tensor) -> torch.Tensor:
    """Scaled network inputs ``[A, P, n_in]`` (``[P, n_in]`` without an action input)."""
    n_in = spec.layers[0][0]
    scaled = torch.zeros(*states.shape[:-1], n_in, dtype=states.dtype)
    scales = torch.tensor(spec.state_scales, dtype=states.dtype)
    scaled[..., list(spec.state_inputs)] = states / scales
    if not spec.action_input:
        return scaled
    out = scaled.expand(len(spec.actions), *scaled.shape).clone()
    out[..., spec.action_index] = (torch.tensor(spec.actions, dtype=states.dtype)
                                   / spec.action_scale).view(-1, *[1] * (states.ndim - 1))
    return out


def evaluate_networks(spec: NetworkSpec, params: Sequence[torch.Tensor],
                      states: torch.Tensor) -> torch.Tensor:
    """Q of stacked networks (any leading batch dims ``B``) at states ``[P, S]`` -> ``[*B, A, P]``.

    The general path: any depth, activation and either network kind, by batched matmuls.
    """
    h = network_inputs(spec, states.to(torch.float32))
    n_layers = len(params) // 2
    for i in range(n_layers):
        w, b = params[2 * i], params[2 * i + 1]
        if spec.action_input:  # inputs carry an action dimension: [A, P, n] against [*B, n, m]
            w, b = w.unsqueeze(-3), b[..., None, None, :]
        else:
            b = b[..., None, :]
        h = torch.matmul(h, w) + b
        if i < n_layers - 1:
            h = _activate(h, spec.activation)
    if spec.action_input:
        return h[..., 0]  # [*B, A, P]
    return h.movedim(-1, -2)  # [*B, P, A] -> [*B, A, P]


def _state_variables(meta: dict[str, Any]) -> tuple[str, ...]:
    env = meta.get("environment") or {}
    names = env.get("state_variables") if isinstance(env, dict) else None
    return tuple(names) if names else STATE_VARIABLES


def _as_ints(values: Sequence[Any] | np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.int64)


class Run:
    """One run (one configuration, one seed), read through the documented format.

    Open it with :func:`open_run`. Arrays are lazy: nothing big is read until asked for.
    """

    def __init__(self, path: Path, meta: dict[str, Any]):
        self.path = Path(path)
        self.meta = meta
        self.network_spec = NetworkSpec.from_meta(meta, self.path)
        self.checkpoints  # noqa: B018 -- open now, so a damaged store fails at open_run

    # -- identity ------------------------------------------------------------------------------

    @property
    def config(self) -> dict[str, Any]:
        """Every hyper-parameter of the run (``run.json`` ``config``)."""
        return dict(self.meta["config"])

    @property
    def algorithm(self) -> str:
        return str(self.meta["algorithm"])

    @property
    def task(self) -> str:
        return str(self.meta["task"])

    @property
    def ensemble_size(self) -> int:
        return int(self.meta["ensemble_size"])

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def status(self) -> str:
        """``running``, ``complete`` or ``failed``."""
        return str(self.meta["status"])

    @property
    def complete_updates(self) -> int:
        """Checkpoints that are complete (update 0, the initial weights, included)."""
        return int(self.meta["complete_updates"])

    @property
    def is_complete(self) -> bool:
        return self.status == "complete"

    @property
    def note(self) -> str | None:
        """A one-line note when the run is not complete (what is read of it), else ``None``."""
        if self.is_complete:
            return None
        last = self.complete_updates - 1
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
        return (self.algorithm, self.task, self.ensemble_size,
                json.dumps(config, sort_keys=True, default=str))

    @property
    def state_variables(self) -> tuple[str, ...]:
        """The state variables in state order (``environment.state_variables``)."""
        return _state_variables(self.meta)

    @property
    def actions(self) -> tuple[float, ...]:
        """The action values (``network.actions``)."""
        return self.network_spec.actions

    @property
    def solved_threshold(self) -> float:
        return solved_threshold(self.meta)

    def __repr__(self) -> str:
        return (f"Run({self.name!r}, ensemble_size={self.ensemble_size}, seed={self.seed}, "
                f"status={self.status!r}, complete_updates={self.complete_updates})")

    # -- data ----------------------------------------------------------------------------------

    @cached_property
    def checkpoints(self) -> xr.Dataset:
        """Every complete checkpoint, lazily: ``w<i>``/``b<i>`` over ``(update, member, ...)``."""
        store = self.path / "checkpoints.zarr"
        if not store.is_dir():
            raise RunError(f"{self.path} has no checkpoints.zarr, so its networks cannot be "
                           "read; retrain the run or copy the store back")
        try:
            ds = xr.open_zarr(store, consolidated=None)
        except Exception as error:  # zarr raises many kinds; all mean the same to a reader
            raise RunError(f"{printable(store)} cannot be opened ({type(error).__name__}: "
                           f"{_one_line(error)}); the store is damaged: run "
                           f"`{_check_command(self.path)}`, then retrain the run or restore "
                           "the store from a copy") from None
        missing = [n for n in self.network_spec.parameter_names if n not in ds]
        if missing:
            raise RunError(f"{store} lacks the arrays {', '.join(missing)} named in run.json; "
                           "the store does not belong to this run.json")
        n = self.complete_updates
        held = ds.sizes.get("update", 0)
        if held < n:
            raise RunError(f"{store} holds {held} updates but run.json counts {n}: the store "
                           "is damaged; retrain the run")
        # Readers follow the counts: anything past them is an uncommitted flush.
        ds = _guarded(ds.isel(update=slice(0, n)), store, self.path)
        ds = ds.set_coords([c for c in ("step", "episode", "replay") if c in ds.data_vars])
        if "update" not in ds.coords:
            ds = ds.assign_coords(update=np.arange(n))
        if "step" not in ds.coords:
            raise RunError(f"{store} has no 'step' array (see docs/run-format.md)")
        return ds

    @cached_property
    def steps(self) -> np.ndarray:
        """The training step of each complete update (int64)."""
        return _as_ints(self.checkpoints["step"].values)

    @cached_property
    def replay(self) -> xr.Dataset:
        """The replay memory, lazily: ``state``, ``action``, ``reward``, ``next_state``."""
        store = self.path / "replay.zarr"
        if not store.is_dir():
            raise RunError(f"{self.path} has no replay.zarr, so visited states are unknown; "
                           "analyse the grid only, or retrain the run")
        try:
            ds = xr.open_zarr(store, consolidated=None)
        except Exception as error:
            raise RunError(f"{printable(store)} cannot be opened ({type(error).__name__}); the "
                           f"store is damaged: run `{_check_command(self.path)}`") from None
        n = self.meta["counts"].get("transitions", ds.sizes.get("transition", 0))
        return _guarded(ds.isel(transition=slice(0, int(n))), store, self.path)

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
        records = read_records(self.path, "training", self.meta)
        count = self.meta["counts"].get("episodes")
        if count is not None:
            records = records[: int(count)]

        def floats(key: str) -> np.ndarray:
            return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records],
                            dtype=np.float64)

        try:
            episodes = _as_ints([r.get("episode", i + 1) for i, r in enumerate(records)])
            data = {"step": ("episode", _as_ints([r.get("step", -1) for r in records])),
                    "return": ("episode", floats("return")),
                    "td_error": ("episode", floats("td_error"))}
        except (TypeError, ValueError, OverflowError) as error:
            raise RunError(f"{printable(self.path / 'training.jsonl')} has a record with a "
                           f"value of the wrong type ({error}); see docs/run-format.md") from None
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

    def parameters(self, updates: Sequence[int] | np.ndarray) -> list[torch.Tensor]:
        """The weights of ``updates`` as float32 tensors ``[len(updates), member, ...]``."""
        index = _as_ints(updates)
        if index.size and (index.min() < 0 or index.max() >= self.complete_updates):
            raise IndexError(f"updates must lie in 0..{self.complete_updates - 1}")
        selection: slice | np.ndarray = index
        if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
            selection = slice(int(index[0]), int(index[0]) + index.size)  # a plain zarr slice
        part = self.checkpoints[list(self.network_spec.parameter_names)].isel(update=selection)
        return [torch.from_numpy(np.ascontiguousarray(part[n].values, dtype=np.float32))
                for n in self.network_spec.parameter_names]

    def network(self, update: int = -1) -> MemberNetworks:
        """The networks of every member at checkpoint ``update`` (negative counts from the end)."""
        n = self.complete_updates
        if not -n <= update < n:
            raise IndexError(f"update {update} is outside 0..{n - 1}")
        update = update % n
        params = [p[0] for p in self.parameters([update])]
        return MemberNetworks(self.network_spec, params, update, int(self.steps[update]))


def open_run(path: str | Path) -> Run:
    """Open one run directory; raise :class:`RunError` with a one-line message if it is not one.

    ``run.json`` is checked against the format, and the run against its counts (the quick
    :func:`agents.core.integrity.check_run`: every chunk and record the counts imply is on disk, the
    arrays are long enough and hold ``ensemble_size`` members), so a damaged run is refused
    here rather than read as zeros. A chunk that is on disk but does not decode raises a
    RunError when it is read.
    """
    path = Path(path)
    try:
        exists = path.exists()
    except OSError as error:
        raise RunError(cannot_read(path, error)) from None
    if not exists:
        raise RunError(f"{printable(path)} does not exist: give the path of a run directory (a "
                       "folder holding run.json)")
    meta = read_meta(path)
    if meta["complete_updates"] < 1:
        raise RunError(f"{printable(path)} has zero complete updates (nothing flushed yet): wait "
                       "for its first flush, or resume/retrain it")
    if not (path / "checkpoints.zarr").is_dir():
        raise RunError(f"{printable(path)} has no checkpoints.zarr, so its networks cannot be "
                       "read; retrain the run or copy the store back")
    try:
        damage = check_run(path, meta, decode=False)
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
    raised when no run can be read, or when a run found is damaged.
    """
    skipped: list[Skipped] = []
    paths = find_runs(Path(root), skipped)
    return RunCollection([open_run(p) for p in paths], skipped)
