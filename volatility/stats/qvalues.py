"""Q(s, a) of every checkpoint, member and action over a grid of states, for any decision model.

The values come from the run's decision model (:attr:`volatility.data.runs.Run.decision_model`,
:mod:`volatility.data.models`): its general evaluation at states, or the fast grid path a model
may offer (the swing-up MLP's outer sum, :mod:`volatility.data.models.mlp`), split between
worker threads. Updates are read from zarr lazily, a chunk at a time, so memory stays at one
chunk; this module also estimates an analysis' memory and refuses grids over the budget.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.runs import Run

__all__ = ["q_values", "iter_q_values", "q_values_at_states", "resolve_updates", "Updates",
           "CHUNK_BYTES", "uses_fast_grid", "grid_working_set_bytes", "check_grid_budget",
           "memory_budget_bytes", "MEMORY_BUDGET_GIB", "MEMORY_ENV", "model_chunks", "grid_coords",
           "chunk_updates", "analysis_device", "torch_threads"]

Updates = int | slice | Sequence[int] | np.ndarray | None
CHUNK_BYTES = 128 << 20
"""Default size of one chunk of Q-values (float32): sets how many updates are evaluated at once."""
WEIGHT_CHUNK_BYTES = 256 << 20
"""The most weights (float32) one default chunk reads: a cnn's update holds megabytes."""
MEMORY_BUDGET_GIB = 4.0
"""The default memory budget of an analysis (GiB): grids whose working set
(:func:`grid_working_set_bytes`) exceeds it are refused up front (:func:`check_grid_budget`)."""
MEMORY_ENV = "VOLATILITY_MEMORY_GIB"
"""The environment variable that sets the memory budget in GiB instead (e.g. ``16``)."""


# --- memory -----------------------------------------------------------------------------------


def memory_budget_bytes() -> int:
    """The memory budget: ``$VOLATILITY_MEMORY_GIB`` GiB if set, else :data:`MEMORY_BUDGET_GIB`.

    Raises ValueError (one line) if the variable is not a positive number.
    """
    text = os.environ.get(MEMORY_ENV, "").strip()
    if not text:
        return int(MEMORY_BUDGET_GIB * 2**30)
    try:
        gib = float(text)
    except ValueError:
        gib = math.nan
    if not (math.isfinite(gib) and gib > 0):
        raise ValueError(f"{MEMORY_ENV}={text!r} is not a positive number of GiB (e.g. "
                         f"{MEMORY_ENV}=16)")
    return int(gib * 2**30)


def grid_working_set_bytes(cells: int, members: int, actions: int, runs: int = 1, *,
                           sizes: int = 1, updates: int | None = None, hidden: int = 0,
                           state_variables: int = 4, chunk: int | None = None,
                           figures: bool = True) -> int:
    """An upper estimate of the memory (bytes) an analysis over a grid of ``cells`` states needs.

    Args:
        cells: grid cells (``points of axis 1 * points of axis 2``).
        members: the largest ensemble size analysed.
        actions: the number of actions.
        runs: runs analysed (each keeps its per-cell maps until the Dataset is assembled).
        sizes: ensemble sizes analysed (the Dataset holds per-size maps).
        updates: the most updates evaluated from one run (a chunk holds no more); default
            unbounded.
        hidden: the widest hidden layer for networks on the general (matmul) path; 0 for the
            fast path of one-hidden-layer, action-input networks (the swing-up's).
        state_variables: the length of a state.
        chunk: updates evaluated at once (default: as :func:`iter_q_values` chooses, about
            :data:`CHUNK_BYTES` of Q-values, at least one update).
        figures: include the figures of ``volatility analyze`` (their meshes hold every cell).

    The parts, bytes per cell: one chunk of Q (float32, ``4 M A`` per update) and its vote
    (a contiguous copy, the greedy actions and their comparison: ``4 M A + 17 M + 32`` per
    update); the grid's states (``12 S``); on the general path its activations (``12 A H``
    per network); per run the maps kept, assembled and stacked into the Dataset
    (``16 A + 80``); per ensemble size the Dataset's maps (``8 A + 40``); the figures' meshes
    and renderings (``40 (6 + A) + 48``). Measured on the swing-up (N_e 1 and 3, 4 runs, up to
    1600 x 1600 cells), the peak memory stayed 30-50% under this estimate. The chunk is
    bounded by ``max(one update, CHUNK_BYTES)`` rather than rounded down to whole updates, so
    the estimate never falls as the grid grows.
    """
    cells, members, actions = int(cells), max(1, int(members)), max(1, int(actions))
    if chunk is not None:
        chunk_cells = chunk_updates(1, chunk) * cells
    else:
        chunk_cells = max(cells, CHUNK_BYTES // (4 * members * actions))
    if updates is not None:
        chunk_cells = min(chunk_cells, max(1, int(updates)) * cells)
    total = chunk_cells * (8 * members * actions + 17 * members + 32)
    total += 12 * state_variables * cells
    if hidden:
        total += 12 * actions * cells * int(hidden)
    total += max(1, int(runs)) * cells * (16 * actions + 80)
    total += max(1, int(sizes)) * cells * (8 * actions + 40)
    if figures:
        total += cells * (40 * (6 + actions) + 48)
    return int(total)


def check_grid_budget(grid: StateGrid, members: int, actions: int, runs: int = 1, *,
                      budget: int | None = None, **kwargs) -> int:
    """The estimate of :func:`grid_working_set_bytes` for ``grid`` (``kwargs`` go there), or
    ValueError with a one-line message: the estimate, the budget (``budget`` bytes, default
    :func:`memory_budget_bytes`) and the largest grid of the same proportions that fits."""
    budget = memory_budget_bytes() if budget is None else int(budget)
    n2, n1 = grid.shape

    def need(a: int, b: int) -> int:
        return grid_working_set_bytes(a * b, members, actions, runs, **kwargs)

    estimate = need(n1, n2)
    if estimate <= budget:
        return estimate
    low, high = 0.0, 1.0  # the largest scale of both axes that fits
    for _ in range(60):
        middle = (low + high) / 2
        if need(max(2, int(n1 * middle)), max(2, int(n2 * middle))) <= budget:
            low = middle
        else:
            high = middle
    fit1, fit2 = max(2, int(n1 * low)), max(2, int(n2 * low))
    if need(fit1, fit2) <= budget:
        first, second = grid.names
        (lo1, hi1, _), (lo2, hi2, _) = grid.axes[first], grid.axes[second]
        largest = (f"the largest grid of these proportions that fits is "
                   f"{first}={lo1:g}:{hi1:g}:{fit1},{second}={lo2:g}:{hi2:g}:{fit2}")
    else:
        largest = "no grid fits it"
    raise ValueError(f"{n1} x {n2} = {n1 * n2:,} cells need about {format_bytes(estimate)} "
                     f"of memory, over the budget of {format_bytes(budget)}; {largest} (or set "
                     f"{MEMORY_ENV} to the GiB this machine can spare)")


def format_bytes(n: float) -> str:
    """``4.0 GiB``, ``12.5 MiB``: memory sizes in messages."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def resolve_updates(run: Run, updates: Updates = None) -> np.ndarray:
    """Update indices (int64) from ``None`` (all complete updates; those with weights when the
    run keeps them every k > 1 updates), an int, a slice or a list."""
    n = run.complete_updates
    if updates is None:
        if run.checkpoint_every != 1:  # the updates whose weights are kept
            return np.array(run.weight_updates, dtype=np.int64)
        return np.arange(n, dtype=np.int64)
    if isinstance(updates, slice):
        index = np.arange(n, dtype=np.int64)[updates]
    else:
        index = np.atleast_1d(np.asarray(updates))
        if index.ndim != 1 or not np.issubdtype(index.dtype, np.integer):
            raise ValueError("updates must be None, an int, a slice or a 1-D list of ints")
        if index.size and (index.min() < -n or index.max() >= n):
            raise ValueError(f"updates must lie in 0..{n - 1} ({run.name} has {n} complete "
                             "updates)")
        index = index.astype(np.int64) % n
    if index.size == 0:
        raise ValueError(f"no updates selected from {run.name}'s {n} complete updates")
    return index


def _action_coord(actions: Sequence[float]) -> np.ndarray:
    values = np.asarray(actions, dtype=np.float64)
    return values.astype(np.int64) if np.all(values == np.round(values)) else values


def chunk_updates(per_update_bytes: int, chunk: int | None, run: Run | None = None) -> int:
    """``chunk`` if given, else the updates of about :data:`CHUNK_BYTES` of Q-values (and, for
    ``run``, at most :data:`WEIGHT_CHUNK_BYTES` of its weights)."""
    if chunk is not None:
        if chunk < 1:
            raise ValueError("chunk must be >= 1 update")
        return int(chunk)
    size = max(1, CHUNK_BYTES // max(1, per_update_bytes))
    if run is not None:
        size = min(size, max(1, WEIGHT_CHUNK_BYTES // max(1, run.update_bytes)))
    return size


# --- the kernels ------------------------------------------------------------------------------


def uses_fast_grid(run: Run, grid: StateGrid | None = None) -> bool:
    """Whether the run's decision model offers the fast path over grids (the swing-up MLP's
    outer sum, :meth:`volatility.data.models.mlp.NetworkSpec.grid_values`) and ``grid`` (when
    given) is one it takes: no angle axis (:attr:`StateGrid.linear`)."""
    return bool(run.decision_model.fast_grid) and (grid is None or grid.linear)


@contextmanager
def torch_threads(threads: int | None):
    """torch on ``threads`` threads for the block (``None``: as it is), restored after."""
    before = torch.get_num_threads()
    try:
        if threads is not None:
            torch.set_num_threads(int(threads))
        yield
    finally:
        torch.set_num_threads(before)


@contextmanager
def _worker_pool(workers: int) -> Iterator[ThreadPoolExecutor | None]:
    """``workers`` threads that each run torch on one intra-op thread (``None`` for one worker).

    Splitting the networks between independent workers, rather than every small operation
    between OpenMP threads, keeps a worker from waiting at each operation for another that the
    OS has descheduled: on a machine busy with training, intra-op threads ran 10x slower.
    """
    if workers <= 1:
        yield None
        return
    threads = torch.get_num_threads()
    pool = ThreadPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,))
    try:
        yield pool
    finally:
        pool.shutdown()
        torch.set_num_threads(threads)  # a worker's setting also becomes new threads' default


def analysis_device(device: str | torch.device | None) -> torch.device:
    """The torch device Q is evaluated on (default the CPU); ValueError naming the devices
    torch sees when ``device`` is not one of them."""
    if device is None:
        return torch.device("cpu")
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {device!r} is not a torch device (give cpu or cuda)") from None
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} is not available: torch sees no GPU "
                         "(available: cpu)")
    if chosen.type not in ("cpu", "cuda"):
        raise ValueError(f"device {str(device)!r} is not supported (give cpu or cuda)")
    return chosen


def model_chunks(run: Run, index: np.ndarray, size: int, states: np.ndarray | None = None,
                 threads: int | None = None, device: str | torch.device | None = None,
                 evaluate: str = "update_values", grid: StateGrid | None = None
                 ) -> Iterator[tuple[int, int, Any]]:
    """``(start, stop, values)`` for consecutive pieces of ``size`` updates of ``index``: the
    decision model's ``evaluate`` (``update_values``: Q; the actor and critics'
    ``policy_values``: a tuple) at ``states`` ``[P, S]`` (default the cells of ``grid``), on
    the CPU. The one streaming of a decision model's values: every space's
    (:func:`iter_q_values`, :func:`q_values_at_states`,
    :func:`volatility.stats.box.iter_policy_values`, ``probe_policy``). Q over a grid of a
    model with ``fast_grid``, on the CPU, takes the fast path, the networks split between
    ``threads`` workers (``[c * M, A, n2, n1]`` then)."""
    device = analysis_device(device)
    if grid is not None:
        grid.check(run.state_variables)
        states = grid.states().reshape(-1, len(run.state_variables))
    model = run.decision_model
    members = run.ensemble_size
    fast = (grid is not None and evaluate == "update_values" and uses_fast_grid(run, grid)
            and device.type == "cpu")
    # float32, as the probe states of decision records are stored (a cnn renders from these)
    states = torch.tensor(np.asarray(states), dtype=torch.float32, device=device)
    workers = torch.get_num_threads() if threads is None else int(threads)
    if workers < 1:
        raise ValueError("threads must be >= 1")
    with _worker_pool(workers if fast else 1) as pool:
        for start in range(0, len(index), size):
            stop = min(start + size, len(index))
            c = stop - start
            if not fast:  # the members' shared arrays (a cnn's trunk) once per update
                params = run.parameters(index[start:stop], broadcast=False)
                out = getattr(model, evaluate)([p.to(device) for p in params], states)
                yield start, stop, (tuple(v.cpu() for v in out) if isinstance(out, tuple)
                                    else out.cpu())
                continue
            params = run.parameters(index[start:stop])
            flat = [p.reshape(c * p.shape[1], *p.shape[2:]) for p in params]
            q = torch.empty(c * members, len(run.actions), *grid.shape, dtype=torch.float32)
            bounds = np.linspace(0, c * members, min(workers, c * members) + 1).astype(int)
            pieces = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

            def piece(ab: tuple[int, int], flat=flat, q=q) -> None:
                a, b = ab
                model.grid_values([p[a:b] for p in flat], grid, q[a:b])

            if pool is None:
                for ab in pieces:
                    piece(ab)
            else:
                list(pool.map(piece, pieces))
            yield start, stop, q


def _grid_chunks(run: Run, grid: StateGrid, index: np.ndarray, chunk: int | None,
                 threads: int | None, device: str | torch.device | None = None
                 ) -> Iterator[tuple[int, int, torch.Tensor]]:
    """Q's :func:`model_chunks`, ``chunk`` updates at a time (default about
    :data:`CHUNK_BYTES`)."""
    n2, n1 = grid.shape
    size = chunk_updates(4 * run.ensemble_size * len(run.actions) * n2 * n1, chunk, run)
    for start, stop, q in model_chunks(run, index, size, None, threads, device, grid=grid):
        yield start, stop, q.reshape(stop - start, run.ensemble_size, len(run.actions), n2, n1)


def grid_coords(grid: StateGrid) -> dict:
    """The coordinates of a grid's two axes (values, units, long names)."""
    return {name: (name, values, {"units": grid.units(name), "long_name": name})
            for name, values in grid.coords.items()}


# --- the public functions ---------------------------------------------------------------------


def _grid_coords(run: Run, grid: StateGrid, index: np.ndarray) -> dict:
    coords: dict = {
        "update": ("update", index),
        "step": ("update", run.steps[index]),
        "member": ("member", np.arange(run.ensemble_size)),
        "action": ("action", _action_coord(run.actions)),
        **grid_coords(grid),
    }
    return coords


def _grid_attrs(run: Run, grid: StateGrid) -> dict:
    return {"long_name": "Q(s, a)", "run": run.name, "ensemble_size": run.ensemble_size,
            "seed": run.seed, "grid": grid.spec, "fixed": grid.fixed_spec,
            **{f"fixed_{k}": v for k, v in grid.fixed.items()}}


def _dims(grid: StateGrid) -> tuple[str, ...]:
    return ("update", "member", "action", *grid.dims)


def iter_q_values(run: Run, grid: StateGrid | None = None, updates: Updates = None,
                  chunk: int | None = None, threads: int | None = None,
                  device: str | torch.device | None = None) -> Iterator[xr.DataArray]:
    """:func:`q_values` a chunk of updates at a time (memory stays at one chunk)."""
    grid = grid or StateGrid(state_variables=run.state_variables)
    index = resolve_updates(run, updates)
    coords = _grid_coords(run, grid, index)
    attrs = _grid_attrs(run, grid)
    for start, stop, q in _grid_chunks(run, grid, index, chunk, threads, device):
        part = {**coords, "update": ("update", index[start:stop]),
                "step": ("update", coords["step"][1][start:stop])}
        yield xr.DataArray(q.numpy(), dims=_dims(grid), coords=part, attrs=attrs, name="q")


def q_values(run: Run, grid: StateGrid | None = None, updates: Updates = None,
             chunk: int | None = None, threads: int | None = None,
             device: str | torch.device | None = None) -> xr.DataArray:
    """Q of every update, member and action over a grid of states.

    Args:
        run: an opened run (:func:`volatility.open_run`).
        grid: the states; default :class:`StateGrid()` (theta x theta_dot, cart at rest).
        updates: update indices: ``None`` (all complete updates), an int, a slice or a list.
        chunk: updates evaluated at once (default: about ``CHUNK_BYTES`` of Q-values).
        threads: worker threads splitting the networks (default ``torch.get_num_threads()``).
        device: the torch device Q is evaluated on (default the CPU; ``"cuda"`` where torch
            sees a GPU). The result is on the CPU either way.

    Returns:
        float32 DataArray ``(update, member, action, <axis 2>, <axis 1>)``, e.g. ``(update,
        member, action, theta_dot, theta)``, with coordinates ``update``, ``step`` (along
        update), ``member``, ``action`` (the action values) and the grid values. The whole
        result is in memory (``4 * updates * members * actions * cells`` bytes); stream with
        :func:`iter_q_values` for long runs.
    """
    grid = grid or StateGrid(state_variables=run.state_variables)
    index = resolve_updates(run, updates)
    n2, n1 = grid.shape
    out = np.empty((len(index), run.ensemble_size, len(run.actions), n2, n1), dtype=np.float32)
    for start, stop, q in _grid_chunks(run, grid, index, chunk, threads, device):
        out[start:stop] = q.numpy()
    return xr.DataArray(out, dims=_dims(grid), coords=_grid_coords(run, grid, index),
                        attrs=_grid_attrs(run, grid), name="q")


def q_values_at_states(run: Run, states: np.ndarray, updates: Updates = None,
                       chunk: int | None = None) -> xr.DataArray:
    """Q at arbitrary states ``[P, S]`` -> DataArray ``(update, member, action, state)``."""
    states_t = torch.as_tensor(np.asarray(states), dtype=torch.float32)
    if states_t.ndim != 2 or states_t.shape[1] != len(run.state_variables):
        raise ValueError(f"states must be [n, {len(run.state_variables)}] "
                         f"({', '.join(run.state_variables)}), got {tuple(states_t.shape)}")
    index = resolve_updates(run, updates)
    members, n_actions, n_states = run.ensemble_size, len(run.actions), states_t.shape[0]
    size = chunk_updates(4 * members * n_actions * n_states, chunk, run)
    out = np.empty((len(index), members, n_actions, n_states), dtype=np.float32)
    for start, stop, q in model_chunks(run, index, size, states_t.numpy()):
        out[start:stop] = q.reshape(stop - start, members, n_actions, n_states).numpy()
    coords = {"update": index, "step": ("update", run.steps[index]),
              "member": np.arange(members), "action": _action_coord(run.actions),
              "state": np.arange(n_states)}
    for k, name in enumerate(run.state_variables):
        coords[name] = ("state", states_t[:, k].numpy().astype(np.float64))
    return xr.DataArray(out, dims=("update", "member", "action", "state"), coords=coords,
                        attrs={"long_name": "Q(s, a)", "run": run.name}, name="q")
