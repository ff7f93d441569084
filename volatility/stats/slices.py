"""Ensemble-decision changes over many 2-D slices of state space at once (a movie's frames).

A movie that follows the agent needs, for every frame, the change fraction over the slice of
state space through the agent's current state. :func:`slice_change_fraction` computes the maps
of all frames together, a chunk of updates at a time, through the run's decision model: the
fused compiled kernel where the model offers it (the swing-up MLP,
:meth:`volatility.data.models.mlp.NetworkSpec.slice_changes`), else the model's evaluation and
the training vote: for a model whose members share arrays (a pixel run's ``cnn``, its
convolutional trunk) per update, :meth:`~volatility.data.models.DecisionModel.update_values` on
the weights as stored (:func:`update_decisions_at`), the states of all frames' slices in one
batch whose frames are rendered once (:meth:`volatility.data.models.cnn.ConvNetSpec.keep_frames`,
up to :data:`RENDER_BYTES`); else per network (:func:`ensemble_decisions_at`). Both give the same
decisions (``tests/test_pixel_slices.py``). A member whose Q at a cell is not finite (a diverged
member) casts no vote there, as in :func:`volatility.stats.metrics.ensemble_decision`; a cell
where no member is finite has no decision (:data:`NO_DECISION`), which differs from every
decision, itself included, as metrics' NaN decision does in its change counts::

    maps = vol.slice_change_fraction(run, states)    # (frame, theta_dot, theta)
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext

import numpy as np
import torch
import xarray as xr

from agents.algorithms.crowdq import vote
from volatility.data.grid import StateGrid
from volatility.data.records import RunError
from volatility.data.runs import Run, open_run
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    Window,
    select_window,
    window_spec,
    with_weights,
)
from volatility.stats.metrics import ensemble_decision

__all__ = ["slice_change_fraction", "slice_change_counts", "ensemble_decisions_at",
           "update_decisions_at", "slice_grid", "reading", "read_steps", "numba_threads",
           "crowd_decisions", "count_changes", "SLICE_GRID", "READ_FAILURES", "RENDER_BYTES",
           "NO_DECISION", "NO_PREVIOUS"]

SLICE_GRID = "theta=-pi:pi:32,theta_dot=-10:10:32"
"""The default slice of a movie that follows the agent: every frame is a new slice, so every
frame costs a whole analysis of the window; 32 x 32 keeps a 120-frame movie of a 20-member run
near a minute on two cores (``benchmarks/bench_movie.py``)."""
CHUNK_BYTES = 64 << 20
"""About how much one chunk of updates may take (the kernel's pieces, or the general path's Q)."""
RENDER_BYTES = 512 << 20
"""The most rendered frames (a pixel model's input, uint8) kept for all the frames' slices: up
to this they are rendered once for the whole window (a 120-frame movie of 32 x 32 slices of
two 64 x 24 frames: 377 MiB); beyond it the slices go in groups of frames, each rendered again
for every chunk of updates (rendering costs a few percent of the evaluation)."""

NO_DECISION = -2
"""The decision index of a cell where no member's Q is finite (no member votes): it differs
from every decision, itself included (metrics' NaN decision, compared in
:func:`volatility.stats.metrics.decision_changes`)."""
NO_PREVIOUS = -1
"""The ``previous`` decision index before the first update (nothing to compare with)."""

RunLike = Run | str | os.PathLike

READ_FAILURES = (OSError, RuntimeError, ValueError, KeyError, EOFError)
"""What zarr and its codecs raise on a damaged or unreadable chunk (a zstd frame that does not
decode is a RuntimeError, a chunk of the wrong size a ValueError, an unreadable file an
OSError)."""


@contextmanager
def reading(run: Run, what: str = "checkpoints.zarr") -> Iterator[None]:
    """Report a failure to read ``run``'s store as a read error naming the run (RunError)."""
    try:
        yield
    except RunError:
        raise
    except READ_FAILURES as error:
        lines = str(error).strip().splitlines()
        detail = f": {lines[-1].strip()}" if lines else ""
        raise RunError(f"cannot read {run.path / what} ({type(error).__name__}{detail}): a "
                       "read error, the run's store is damaged or unreadable") from None


def read_steps(run: Run) -> None:
    """Read the run's update steps now (cached), so a damaged store is a read error."""
    with reading(run):
        run.steps  # noqa: B018


def slice_grid(run: Run, grid: StateGrid | str | None, default: str) -> StateGrid:
    """``grid`` (a :class:`StateGrid`, checked against the run, or a spec string) or, when it is
    empty, the grid of the spec ``default`` (``""``: the run's task's default grid)."""
    if isinstance(grid, StateGrid):
        grid.check(run.state_variables)
        return grid
    coarse = StateGrid.parse(SLICE_GRID)
    if not (grid and grid.strip()) and default == SLICE_GRID and not set(
            coarse.names) <= set(run.state_variables):
        base = StateGrid.for_run(run)  # another task: its own grid, as coarse as SLICE_GRID
        n = coarse.shape[0]
        return StateGrid.for_run(run, {k: (lo, hi, n) for k, (lo, hi, _) in base.axes.items()},
                                 base.fixed)
    return StateGrid.parse(grid or default, None, run.state_variables, task=run.task_spec)


def ensemble_decisions_at(run: Run, params: Sequence[torch.Tensor], states: torch.Tensor
                          ) -> np.ndarray:
    """Ensemble decision indices ``[c, P]`` of a chunk of updates (``params [c, M, ...]``, as
    :meth:`~volatility.data.runs.Run.parameters` gives them by default) at states ``[P, S]``:
    the decision model's general values (every array per network) and the training vote."""
    c, members = params[0].shape[:2]
    flat = [p.reshape(c * members, *p.shape[2:]) for p in params]
    q = run.decision_model.values(flat, states)  # [c*M, A, P]
    q = q.view(c, members, q.shape[-2], q.shape[-1]).permute(0, 3, 1, 2)  # [c, P, M, A]
    return crowd_decisions(q)


def update_decisions_at(run: Run, params: Sequence[torch.Tensor], states: torch.Tensor
                        ) -> np.ndarray:
    """:func:`ensemble_decisions_at` from the weights as stored (``run.parameters(updates,
    broadcast=False)``: the arrays the members share ``[c, ...]``, once per update) through the
    model's :meth:`~volatility.data.models.DecisionModel.update_values`: a ``cnn`` runs its
    trunk once per update. The same decisions."""
    q = run.decision_model.update_values(params, states)  # [c, M, A, P]
    return crowd_decisions(q.permute(0, 3, 1, 2))


def crowd_decisions(q: torch.Tensor) -> np.ndarray:
    """The ensemble decision indices of Q-values ``[..., member, action]``: the training vote
    (:func:`agents.algorithms.crowdq.vote`, the same bits where every member is finite); at a
    cell where a member's Q is not finite, :func:`volatility.stats.metrics.ensemble_decision`'s
    rule (that member casts no vote; :data:`NO_DECISION` where no member is finite)."""
    decisions = vote(q).numpy()
    if bool(torch.isfinite(q.sum())):  # a NaN or inf anywhere makes the sum so (40x cheaper
        return decisions               # than isfinite(q).all(); an overflow: the test below)
    finite = torch.isfinite(q).all(-1)  # [..., member]: the members that vote
    cells = ~finite.all(-1)
    if bool(cells.any()):
        where = cells.numpy()
        chosen = ensemble_decision(xr.DataArray(q[cells].numpy(),
                                                dims=("cell", "member", "action"))).values
        decisions[where] = np.where(np.isnan(chosen), NO_DECISION,
                                    np.nan_to_num(chosen)).astype(decisions.dtype)
    return decisions


def count_changes(previous: np.ndarray, decisions: np.ndarray, counts: np.ndarray) -> None:
    """Add the cells whose decision ``decisions`` differs from ``previous`` to ``counts`` and
    keep ``decisions`` in ``previous`` (in place): no count against :data:`NO_PREVIOUS`; a
    :data:`NO_DECISION` on either side is a change (NaN differs from everything)."""
    counts += (previous != NO_PREVIOUS) & ((previous != decisions)
                                           | (decisions == NO_DECISION))
    previous[:] = decisions


def slice_change_fraction(run: RunLike, states: np.ndarray | xr.Dataset,
                          grid: StateGrid | str | None = None, window: Window = "solved", *,
                          min_step: int = SOLVED_MIN_STEP, threads: int | None = None,
                          progress: bool = False, fast: bool | None = None) -> xr.DataArray:
    """Per state: the change fraction over the slice of state space through that state.

    Args:
        run: a run (or its path).
        states: ``[frames, S]`` states (or a trajectory Dataset with one variable per state
            variable); the grid's two axes vary over the slice, every other variable takes
            the state's value.
        grid: the slice's two axes, a :class:`StateGrid` or a spec such as
            ``theta=-pi:pi:32,theta_dot=-10:10:32`` (its fixed values are ignored; an axis
            may be an angle of the task's ``coordinates``); default :data:`SLICE_GRID`, or for
            a run without its variables its task's own grid at as many points per axis.
        window: the updates whose consecutive decisions are compared
            (:func:`volatility.select_window`).
        min_step: the ``solved`` window starts no earlier than this training step (the
            paper's 1e5; lower it for short runs).
        threads: compute threads (default: torch's thread count).
        progress: show a progress bar over the window's updates.
        fast: take the decision model's fused kernel (``True``), its general evaluation
            (``False``), or the kernel where the model offers it (``None``, the default).

    Returns:
        float DataArray ``(frame, <axis 2>, <axis 1>)``: the fraction of the window's
        consecutive update pairs at which the ensemble decision differed, the same quantity as
        :func:`volatility.change_fraction` per slice. Attributes name the run, window and grid;
        ``frame`` has the states as coordinates.
    """
    run = run if isinstance(run, Run) else open_run(run)
    grid = slice_grid(run, grid, SLICE_GRID)
    if isinstance(states, xr.Dataset):
        states = np.stack([states[v].values for v in run.state_variables], axis=-1)
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    if states.ndim != 2 or states.shape[1] != len(run.state_variables):
        raise ValueError(f"states must be [frames, {len(run.state_variables)}] "
                         f"({', '.join(run.state_variables)}), got {states.shape}")
    read_steps(run)
    index = with_weights(run, select_window(run, window, min_step), window)
    counts = slice_change_counts(run, grid, states, index, threads=threads, progress=progress,
                                 fast=fast)
    fraction = counts / (len(index) - 1)
    first, second = grid.names
    coords: dict = {"frame": np.arange(len(states))}
    for k, name in enumerate(run.state_variables):
        coords[f"state_{name}"] = ("frame", states[:, k])
    for name, values in grid.coords.items():
        coords[name] = (name, values, {"units": grid.units(name)})
    return xr.DataArray(
        fraction, dims=("frame", second, first), coords=coords, name="change_fraction",
        attrs={"long_name": "fraction of updates at which the decision changed",
               "run": run.name, "ensemble_size": run.ensemble_size, "seed": run.seed,
               "window": window_spec(window) if not isinstance(window, str) else window,
               "window_updates": len(index), "first_update": int(index[0]),
               "last_update": int(index[-1]), "grid": grid.spec})


def slice_change_counts(run: Run, grid: StateGrid, states: np.ndarray, index: np.ndarray, *,
                        threads: int | None = None, progress: bool = False,
                        fast: bool | None = None) -> np.ndarray:
    """Decision changes ``[frames, n2, n1]`` (int32) between consecutive ``index`` updates over
    the slices of ``grid`` through each of ``states [frames, S]``."""
    model = run.decision_model
    n2, n1 = grid.shape
    frames = len(states)
    members, n_actions = run.ensemble_size, len(run.actions)
    fixed_names = [v for v in run.state_variables if v not in grid.varied]
    fixed_cols = [run.state_variables.index(v) for v in fixed_names]
    if fast is None:
        fast = bool(model.fast_slices) and grid.linear
    elif fast and not (model.fast_slices and grid.linear):
        raise ValueError(f"{run.name}'s decision model has no fused slice kernel"
                         + ("" if model.fast_slices else " for a grid with an angle axis")
                         + "; use fast=None or False")
    layers = getattr(model, "layers", None)
    hidden = layers[0][1] if layers else max(1, model.hidden_width())
    per_update = 4 * members * max(frames * hidden, n_actions * frames * n2 * n1 * (not fast))
    chunk = max(1, min(50, CHUNK_BYTES // max(1, per_update)))
    counts = np.zeros((frames, n2, n1), dtype=np.int32)
    previous = np.full((frames, n2, n1), NO_PREVIOUS, dtype=np.int8)
    flat_states = torch.empty(0)
    if not fast:  # every frame's slice: the grid's states with the frame's fixed values
        slices = np.repeat(grid.states()[None], frames, axis=0)
        slices[..., fixed_cols] = states[:, None, None, fixed_cols]
        flat_states = torch.tensor(slices.reshape(-1, states.shape[1]), dtype=torch.float32)
    # Members sharing arrays (a cnn's trunk): the weights as stored, evaluated once per update.
    stored = not fast and bool(model.shared)
    decide = update_decisions_at if stored else ensemble_decisions_at
    groups, kept = _frame_groups(model, flat_states, frames, n2 * n1)
    bar = _bar(len(index), progress, f"{run.name}: decision changes")
    workers = torch.get_num_threads() if threads is None else int(threads)
    if workers < 1:
        raise ValueError("threads must be >= 1")
    with numba_threads(workers), kept:
        for start in range(0, len(index), chunk):
            with reading(run):
                params = run.parameters(index[start:start + chunk], broadcast=not stored)
            if fast:
                model.slice_changes(params, grid, states[:, fixed_cols], fixed_names, previous,
                                    counts)
            else:
                parts = [decide(run, params, flat_states[a:b]) for a, b in groups]
                decisions = (parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
                             ).reshape(-1, frames, n2, n1).astype(np.int8)
                for d in decisions:
                    count_changes(previous, d, counts)
            bar.update(len(params[0]))
    bar.close()
    return counts


def _frame_groups(model, flat_states: torch.Tensor, frames: int, cells: int):
    """The ranges of ``flat_states`` (``frames`` slices of ``cells`` states) evaluated together,
    and a context keeping their rendered frames: all at once, rendered once, where the model
    renders (``keep_frames``) and they fit :data:`RENDER_BYTES`; else groups of frames that
    fit, each rendered when evaluated."""
    keep = getattr(model, "keep_frames", None)
    per_frame = cells * int(getattr(model, "frame_bytes", 0) or 0)
    if keep is None or not per_frame or not len(flat_states):
        return [(0, len(flat_states))], nullcontext()
    if frames * per_frame <= RENDER_BYTES:
        return [(0, len(flat_states))], keep(flat_states)
    step = max(1, RENDER_BYTES // per_frame) * cells
    return [(a, min(a + step, len(flat_states))) for a in range(0, len(flat_states), step)], \
        nullcontext()


@contextmanager
def numba_threads(n: int) -> Iterator[None]:
    """Run numba's parallel loops on ``n`` threads (at most numba's pool) for a while."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _bar(total: int, enabled: bool, description: str):
    from volatility.progress import progress_bar

    return progress_bar(total=total, enabled=enabled, desc=description, unit="update",
                        leave=False, dynamic_ncols=True)
