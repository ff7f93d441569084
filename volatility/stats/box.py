"""The box decision space (:class:`volatility.data.spaces.Box`): how an actor's actions and its
critics' values move, and the measures of the analysis of box-action runs.

The box analogues of :mod:`volatility.stats.metrics` (``docs/analysis.md``, "DDPG runs"), pure
functions on DataArrays with named dimensions:

* action change: per update and state, ``||a_k - a_{k-1}||_2`` over ``action_dim`` (NaN for
  the first update of the sequence: it has no predecessor), :func:`action_change`;
* moved fraction: per update, the fraction of states whose action moved by more than a
  tolerance (the analogue of policy churn; per state, counted over the updates, the analogue of
  decision changes), :func:`moved_fraction`, :func:`moves`;
* critic disagreement: per update and state, the spread over the critics of Q_i(s, pi(s)) --
  the population standard deviation and max - min (the analogue of the majority size), NaN for
  a single critic (N_e = 1: no crowd to disagree), :func:`critic_disagreement`;
* saturated fraction: per update and action component, the fraction of the probe states whose
  action is within 1% of a bound (:mod:`volatility.stats.saturation`).

Reading them from a run: :func:`probe_policy` (the decision records on the probe states, or
the weights there), :func:`iter_policy_values` (the actor and critics over a grid, a chunk of
checkpoints at a time), :func:`run_curves` (per recorded update on the probe states) and
:func:`policy_maps` (the per-cell maps over the checkpoints); :class:`BoxMeasures` and
:class:`BoxRecordMeasures` are the measuring engine's parts of this space.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import RunError, printable
from volatility.data.runs import Run, open_run
from volatility.data.spaces import TOLERANCE_FRACTION, default_tolerance
from volatility.data.windows import select_window
from volatility.stats.cluster_analysis import (
    location_of,
    on_worker,
    submit_window,
    window_from_pieces,
)
from volatility.stats.measure import Measures, RunVolatility, SpaceAnalysis, check_configs
from volatility.stats.metrics import check_dims, read_records
from volatility.stats.qvalues import (
    Updates,
    chunk_updates,
    grid_coords,
    model_chunks,
    resolve_updates,
    torch_threads,
)

__all__ = ["TOLERANCE_FRACTION", "default_tolerance", "action_change", "moves",
           "moved_fraction", "critic_std", "critic_range", "critic_disagreement",
           "probe_policy", "iter_policy_values", "policy_chunk", "policy_attrs", "BoxMeasures",
           "BoxRecordMeasures", "NO_MEAN", "ACTION_DIM", "CURVES", "COMPONENT_CURVES",
           "run_curves", "policy_maps", "maps_dataset", "record_updates", "map_updates",
           "check_box_runs", "BoxRun", "BoxAnalysis"]

ACTION_DIM = "action_dim"
"""The dimension of the action components (``decisions.zarr`` ``action``)."""


def action_change(actions: xr.DataArray, dim: str = "update") -> xr.DataArray:
    """Per entry of ``dim`` and state: ``||a_k - a_{k-1}||`` (Euclidean over ``action_dim``).

    ``actions`` has dims ``dim`` and ``action_dim`` (and any states: ``probe``, or a grid's
    two axes). The first entry along ``dim`` has no predecessor: NaN. Float64; coordinates
    kept; attrs ``tolerance`` carried over (the default of :func:`moved_fraction`)."""
    check_dims(actions, dim, ACTION_DIM)
    ordered = actions.transpose(dim, ACTION_DIM, ...)
    values = ordered.values.astype(np.float64)
    out = np.full((values.shape[0], *values.shape[2:]), np.nan)
    if values.shape[0] > 1:
        out[1:] = np.sqrt(np.sum((values[1:] - values[:-1]) ** 2, axis=1))
    template = ordered.isel({ACTION_DIM: 0}, drop=True)
    attrs = {"long_name": f"||a_k - a_(k-1)|| (Euclidean over the action components) along "
                          f"{dim}", "units": "action units"}
    if "tolerance" in actions.attrs:
        attrs["tolerance"] = actions.attrs["tolerance"]
    return xr.DataArray(out, dims=template.dims, coords=template.coords, name="action_change",
                        attrs=attrs)


def _tolerance(changes: xr.DataArray, tolerance: float | None) -> float:
    if tolerance is None:
        tolerance = changes.attrs.get("tolerance")
        if tolerance is None:
            raise ValueError("give the tolerance (in action units): these changes carry no "
                             "default (volatility.stats.box.default_tolerance(low, high))")
    tolerance = float(tolerance)
    if not np.isfinite(tolerance) or tolerance < 0:
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance}")
    return tolerance


def moves(changes: xr.DataArray, tolerance: float | None = None,
          dim: str = "update") -> xr.DataArray:
    """Per state: how many entries along ``dim`` moved the action by more than ``tolerance``
    (the analogue of :func:`volatility.stats.metrics.decision_changes`). ``changes`` from
    :func:`action_change`; ``tolerance`` in action units (default its ``tolerance`` attr). NaN
    changes (the first entry, non-finite actions) never count. Int64."""
    check_dims(changes, dim)
    tol = _tolerance(changes, tolerance)
    out = (changes > tol).sum(dim).astype(np.int64)
    out.attrs = {"long_name": f"moves larger than {tol:g} along {dim}", "tolerance": tol}
    return out.rename("moves")


def moved_fraction(changes: xr.DataArray, tolerance: float | None = None,
                   dim: str = "update") -> xr.DataArray:
    """Per entry of ``dim``: the fraction of states whose action moved by more than
    ``tolerance`` since the previous entry (the analogue of
    :func:`volatility.stats.metrics.policy_churn`).

    ``changes`` from :func:`action_change`; ``tolerance`` in action units, default the
    ``tolerance`` attr (:func:`probe_policy` sets :func:`default_tolerance` of the run's box).
    The fraction is over the states with a finite change: NaN for the first entry and where no
    change is finite."""
    check_dims(changes, dim)
    tol = _tolerance(changes, tolerance)
    others = [d for d in changes.dims if d != dim]
    finite = np.isfinite(changes)
    moved = (changes > tol).sum(others) if others else (changes > tol).astype(np.int64)
    counted = finite.sum(others) if others else finite.astype(np.int64)
    out = (moved / counted.where(counted > 0)).astype(np.float64)
    out.attrs = {"long_name": f"fraction of states whose action moved by more than {tol:g} "
                              f"since the previous {dim}", "tolerance": tol}
    return out.rename("moved_fraction")


def _spread(q: xr.DataArray, dim: str, how: str) -> xr.DataArray:
    check_dims(q, dim)
    if q.sizes[dim] < 2:  # one critic: no crowd to disagree; NaN, not a perfect agreement
        out = xr.full_like(q.isel({dim: 0}, drop=True), np.nan, dtype=np.float64)
    elif how == "std":
        out = q.astype(np.float64).std(dim, ddof=0)
    else:
        out = (q.max(dim) - q.min(dim)).astype(np.float64)
    return out


def critic_std(q: xr.DataArray, dim: str = "member") -> xr.DataArray:
    """The population standard deviation (ddof 0: the crowd is the whole population) of
    Q_i(s, pi(s)) over the critics ``dim``; NaN for one critic."""
    out = _spread(q, dim, "std")
    out.attrs = {"long_name": "std over critics of Q_i(s, pi(s))"}
    return out.rename("critic_std")


def critic_range(q: xr.DataArray, dim: str = "member") -> xr.DataArray:
    """max_i - min_i of Q_i(s, pi(s)) over the critics ``dim``; NaN for one critic."""
    out = _spread(q, dim, "range")
    out.attrs = {"long_name": "max - min over critics of Q_i(s, pi(s))"}
    return out.rename("critic_range")


def critic_disagreement(q: xr.DataArray, dim: str = "member") -> xr.Dataset:
    """Critic disagreement (the analogue of the majority size): ``critic_std`` and
    ``critic_range`` of Q_i(s, pi(s)) over ``dim``, per every other coordinate (update and
    state). Undefined for one critic (N_e = 1, plain DDPG): both NaN."""
    return xr.Dataset({"critic_std": critic_std(q, dim), "critic_range": critic_range(q, dim)})


# --- reading them from a run --------------------------------------------------------------------


def _model(run: Run):
    model = run.decision_model
    if not hasattr(model, "policy_values"):
        raise ValueError(f"{run.name}'s decision model is {model.kind!r}; the continuous-action "
                         "analysis needs an actor and critics (kind actor-critics)")
    return model


def policy_attrs(run: Run) -> dict:
    """The attrs of a run's policy values: its name, ensemble size, seed, default tolerance
    and action bounds."""
    model = _model(run)
    return {"run": run.name, "ensemble_size": run.ensemble_size, "seed": run.seed,
            "tolerance": default_tolerance(model.action_low, model.action_high),
            "action_low": list(model.action_low), "action_high": list(model.action_high)}


def _policy_dataset(run: Run, index, steps, action, q, dims: tuple[str, ...],
                    state_dims: dict, extra: dict) -> xr.Dataset:
    model = _model(run)
    coords = {"update": ("update", np.asarray(index, dtype=np.int64)),
              "step": ("update", np.asarray(steps, dtype=np.int64)),
              ACTION_DIM: (ACTION_DIM, list(model.action_names)),
              "member": ("member", np.arange(q.shape[1])), **state_dims, **extra}
    return xr.Dataset(
        {"action": (("update", ACTION_DIM, *dims), action,
                    {"long_name": "the actor's action", "tolerance": policy_attrs(run)["tolerance"],
                     "action_low": list(model.action_low),
                     "action_high": list(model.action_high)}),
         "critic_q": (("update", "member", *dims), q,
                      {"long_name": "each critic's Q(s, pi(s))"})},
        coords=coords, attrs=policy_attrs(run))


def probe_policy(run: Run, updates: Updates = None, *, source: str = "auto",
                 device: str | None = None) -> xr.Dataset:
    """The actor's action and every critic's Q(s, pi(s)) on the run's probe states.

    ``source``: ``records`` (``decisions.zarr``: every recorded update), ``weights`` (the
    ``ddpg`` decision model evaluated at the probe states; only updates with kept weights), or
    ``auto`` (the records where the run keeps them). ``updates``: default every recorded
    update (``weights``: every kept checkpoint). Returns a Dataset: ``action (update,
    action_dim, probe)`` and ``critic_q (update, member, probe)`` float32, coordinates
    ``update``, ``step``, ``action_dim`` (the components' names) and the probe states'
    variables along ``probe``; attrs ``tolerance`` (:func:`default_tolerance` of the run's
    box), ``action_low``, ``action_high``."""
    _model(run)
    records = run.decision_records
    if source not in ("auto", "weights", "records"):
        raise ValueError(f"source {source!r}: use auto, weights or records")
    if source == "auto":
        source = "records" if records is not None else "weights"
    if records is None:
        raise ValueError(f"{run.name} keeps no decision records, so it has no probe states")
    probe = np.asarray(records["probe_state"].values, dtype=np.float32)
    extra = {name: ("probe", probe[:, k].astype(np.float64))
             for k, name in enumerate(run.state_variables)}
    if source == "records":
        index = (np.asarray(records["update"].values, dtype=np.int64) if updates is None
                 else resolve_updates(run, updates))
        part = read_records(run, index)
        action = np.asarray(part["action"].transpose("update", ACTION_DIM, "probe").values,
                            dtype=np.float32)
        if "critic_q" in part:
            q = np.asarray(part["critic_q"].transpose("update", "member", "probe").values,
                           dtype=np.float32)
        else:
            q = np.full((len(index), run.ensemble_size, probe.shape[0]), np.nan, np.float32)
        steps = part["step"].values
    else:
        index = resolve_updates(run, updates if updates is not None else run.weight_updates)
        _, _, (action, q) = next(model_chunks(run, index, len(index), probe, 1, device,
                                              "policy_values"))
        action, q = action.numpy(), q.numpy()
        steps = _steps(run, index)
    ds = _policy_dataset(run, index, steps, action, q, ("probe",),
                         {"probe": np.arange(probe.shape[0])}, extra)
    ds.attrs["source"] = source
    return ds


def _steps(run: Run, index: np.ndarray) -> np.ndarray:
    """The training step of each update of ``index`` (from the records when the run keeps
    weights sparsely, else the checkpoints)."""
    try:
        return np.asarray(run.steps[index], dtype=np.int64)
    except RunError:  # sparse weights and no record of every update: the checkpoints' steps
        rows = np.searchsorted(run.weight_updates, index)
        return np.asarray(run.checkpoints["step"].values[rows], dtype=np.int64)


def policy_chunk(run: Run, grid: StateGrid, chunk: int | None = None) -> int:
    """The checkpoints :func:`iter_policy_values` evaluates at once: ``chunk``, else about 256
    MiB of weights and at most 128 MiB of values
    (:func:`~volatility.stats.qvalues.chunk_updates`)."""
    per_update = 4 * (_model(run).action_dim + run.ensemble_size) * int(np.prod(grid.shape))
    return chunk_updates(per_update, chunk, run)


def iter_policy_values(run: Run, grid: StateGrid | None = None, updates: Updates = None,
                       chunk: int | None = None, device: str | None = None
                       ) -> Iterator[xr.Dataset]:
    """The actor's action and every critic's Q(s, pi(s)) over ``grid`` (default: the task's
    grid through its reference state), a chunk of checkpoints at a time: Datasets as
    :func:`probe_policy`'s with the grid's two dims instead of ``probe``. ``updates``: default
    every kept checkpoint; ``chunk``: updates per piece (default about 256 MiB of weights and at
    most 128 MiB of values). The streaming is Q's
    (:func:`~volatility.stats.qvalues.model_chunks`)."""
    model = _model(run)
    grid = grid or StateGrid.for_run(run)
    index = resolve_updates(run, updates if updates is not None else run.weight_updates)
    n2, n1 = grid.shape
    coords = grid_coords(grid)
    for start, stop, (action, q) in model_chunks(run, index, policy_chunk(run, grid, chunk), None,
                                                 1, device, "policy_values", grid):
        part, c = index[start:stop], stop - start
        yield _policy_dataset(run, part, _steps(run, part),
                              action.numpy().reshape(c, model.action_dim, n2, n1),
                              q.numpy().reshape(c, q.shape[1], n2, n1), grid.dims, coords, {})


CURVES = ("action_change", "moved_fraction", "critic_std", "critic_range")
"""The per-update curves (each a mean over the probe states, or a fraction of them)."""
COMPONENT_CURVES = ("saturated_fraction",)
"""The per-update curves per action component (``update, action_dim``)."""
RECORD_CHUNK_BYTES = 32 << 20
"""Decision records read at once (float32 actions and critic values)."""


def _window_updates(run: Run, window) -> np.ndarray | None:
    """The updates of ``window`` (``None`` for all); raises Never/EmptyWindowError."""
    return None if window in (None, "all") else select_window(run, window, min_step=0)


def record_updates(run: Run, window="all") -> np.ndarray:
    """The recorded updates of the window (``all``, ``solved``: from the first solving
    evaluation on, or training steps ``A:B``)."""
    records = run.decision_records
    if records is None:
        raise ValueError(f"{printable(run.name)} keeps no decision records (decisions.zarr), "
                         "which the continuous analysis reads its per-update curves from: "
                         "retrain it with decision records")
    index = np.asarray(records["update"].values, dtype=np.int64)
    chosen = _window_updates(run, window)
    return index if chosen is None else index[np.isin(index, chosen)]


def map_updates(run: Run, window="all") -> np.ndarray:
    """The kept checkpoints (weights) of the window."""
    index = np.asarray(run.weight_updates, dtype=np.int64)
    chosen = _window_updates(run, window)
    return index if chosen is None else index[np.isin(index, chosen)]


def policy_maps(run: Run, grid: StateGrid | None = None, updates: Updates = None,
                tolerance: float | None = None, chunk: int | None = None,
                device: str | None = None, progress=None) -> xr.Dataset:
    """The per-cell maps of a run over ``grid``, from its checkpoints (default every kept row):
    the measuring engine's (:class:`~volatility.stats.measure.RunVolatility` with
    :class:`BoxMeasures`) as a Dataset.

    Over the grid's two dims: ``moves`` (checkpoint-to-checkpoint moves of the action larger
    than ``tolerance``, int64; default the box's default tolerance), ``move_fraction`` (moves /
    checkpoint pairs counted), ``mean_action_change`` (mean ``||a_k - a_(k-1)||`` over the
    pairs), ``mean_critic_std`` (mean of the critics' std over the checkpoints; NaN for one
    critic), and at the last checkpoint ``final_action (action_dim, ...)``,
    ``final_critic_std`` and ``final_value`` (the crowd's combined Q(s, pi(s)),
    ``decision_model.combine``). A checkpoint whose action or critic values are not finite
    somewhere is left out, and so are the pairs touching it (out of the moves and of the
    pairs they are over; attrs ``non_finite_updates``). Attrs ``pairs``, ``tolerance``,
    ``final_update``. ``progress``: a tqdm bar advanced by each chunk's updates.
    """
    grid = grid or StateGrid.for_run(run)
    index = resolve_updates(run, updates if updates is not None else run.weight_updates)
    if len(index) < 2:
        raise ValueError(f"{run.name} has {len(index)} checkpoint(s) to map, and a move needs "
                         "two: train it longer")
    measures = BoxMeasures(run, tolerance)
    return maps_dataset(run, grid, index, RunVolatility(
        run, index, grid, chunk, None, device, tolerance=measures.tolerance, progress=progress),
        measures)


def maps_dataset(run: Run, grid: StateGrid, index: np.ndarray, measured: RunVolatility,
                 measures: BoxMeasures) -> xr.Dataset:
    """:func:`policy_maps`'s Dataset of the checkpoints ``index`` measured by the engine."""
    tol = measures.tolerance
    template = xr.DataArray(np.zeros(grid.shape), dims=grid.dims, coords=grid_coords(grid))
    final = measured.final

    def cells(values) -> xr.DataArray:
        return template.copy(data=np.asarray(values))

    data = {
        "moves": cells(measured.decision_changes.transpose(*grid.dims).values).assign_attrs(
            long_name=f"checkpoint-to-checkpoint moves larger than {tol:g}"),
        "move_fraction": cells(measured.change_fraction.transpose(*grid.dims).values
                               ).assign_attrs(long_name="fraction of checkpoint pairs moving "
                                                        "the action beyond the tolerance"),
        "mean_action_change": cells(measured.pair_means.get(
            "action_change", np.full(grid.shape, np.nan))).assign_attrs(
            long_name="mean ||a_k - a_(k-1)|| between consecutive checkpoints"),
        "mean_critic_std": cells(measured.agreement).assign_attrs(
            long_name="mean over checkpoints of the std over critics of Q_i(s, pi(s))"),
        "final_action": final["action"].transpose(ACTION_DIM, *grid.dims).drop_vars(
            ["update", "step"]).astype(np.float64).assign_attrs(
            long_name="the actor's action at the last checkpoint"),
        "final_critic_std": final["critic_std"].transpose(*grid.dims).drop_vars(
            ["update", "step"]),
        "final_value": cells(final["value"]).assign_attrs(
            long_name=f"{measures.model.combine} over critics of Q_i(s, pi(s)) at the last "
                      "checkpoint"),
    }
    return xr.Dataset(data, attrs={**policy_attrs(run), "tolerance": tol,
                                   "pairs": measured.pairs, "final_update": int(index[-1]),
                                   "grid": grid.spec, "fixed": grid.fixed_spec,
                                   "non_finite_updates": measured.non_finite,
                                   "notes": measured.notes})


def run_curves(run: Run, updates: np.ndarray | None = None, tolerance: float | None = None,
               chunk: int | None = None, progress=None) -> xr.Dataset:
    """Per recorded update (default all) of ``run``, on its probe states: the mean action
    change, the moved fraction (beyond ``tolerance``, default the run's
    :func:`default_tolerance`), the mean critic std and range, and per action component the
    saturated fraction (:func:`~volatility.stats.saturation.saturated_fraction` of the run's
    box; over the finite actions, so kept at non-finite updates too).

    The records are read ``chunk`` updates at a time (default about 32 MiB), the last action of
    a chunk paired with the next chunk's first. Returns a Dataset along ``update`` (coordinate
    ``step``) of :data:`CURVES` and :data:`COMPONENT_CURVES` (``update, action_dim``), float64;
    the first update's changes are NaN."""
    index = record_updates(run) if updates is None else np.asarray(updates, dtype=np.int64)
    records = run.decision_records
    per_update = 4 * records.sizes["probe"] * (run.ensemble_size + records.sizes[ACTION_DIM])
    size = int(chunk) if chunk else max(1, RECORD_CHUNK_BYTES // per_update)
    measures = BoxRecordMeasures(run, tolerance)
    measured = RunVolatility(run, index, None, size, progress=progress, measures=measures)
    out = {"action_change": np.concatenate([[NO_MEAN], measured.curves["action_change"]]),
           "moved_fraction": np.concatenate([[np.nan], measured.churn]),
           **{n: measured.curves[n].astype(np.float64) for n in ("critic_std", "critic_range")}}
    steps, tol = measured.curves["step"].astype(np.int64), measures.tolerance
    long = {"action_change": "mean over probe states of ||a_k - a_(k-1)||",
            "moved_fraction": "fraction of probe states whose action moved beyond the tolerance",
            "critic_std": "mean over probe states of the std over critics of Q_i(s, pi(s))",
            "critic_range": "mean over probe states of max - min over critics of Q_i(s, pi(s))"}
    data = {name: ("update", out[name], {"long_name": long[name]}) for name in CURVES}
    data["saturated_fraction"] = (("update", ACTION_DIM), measured.curves["saturated_fraction"], {
        "long_name": "fraction of probe actions within 1% of a bound"})
    return xr.Dataset(data, coords={"update": index, "step": ("update", steps),
                                    ACTION_DIM: list(measures.model.action_names)},
                      attrs={"run": run.name, "tolerance": tol,
                             "non_finite_updates": measured.non_finite})


def check_box_runs(runs: list[Run]) -> None:
    """One action box and one set of state variables for all the runs, and one configuration
    per ensemble size (the budget is not the learner: runs being extended to more steps still
    compare); else a one-line ValueError."""
    boxes = {(r.decision_model.action_low, r.decision_model.action_high) for r in runs}
    if len(boxes) > 1 or len({tuple(r.state_variables) for r in runs}) > 1:
        raise ValueError("the runs have different action boxes or state variables; analyse "
                         "them separately")
    check_configs(runs, lambda run, config: (run.algorithm, run.task_spec.env_id, config),
                  ("seed", "ensemble_size", "total_steps"))


def _curves_task(location: str, updates: np.ndarray, tolerance: float) -> xr.Dataset:
    """A cluster task: :func:`run_curves` of the run at ``location`` (opened on the worker)."""
    with on_worker():
        return run_curves(open_run(location), updates, tolerance)


class BoxMeasures(Measures):
    """Box actions (:class:`volatility.data.spaces.Box`) for the measuring engine
    (:func:`volatility.stats.measure.measure_piece`): the values are the actor's action and each
    critic's Q(s, pi(s)) (:func:`iter_policy_values`); the decision is the action, a change a
    move ``||a_k - a_(k-1)||`` beyond the tolerance (its mean over the pairs is
    ``action_change``), the agreement the critics' std (:func:`critic_std`, per cell over the
    updates where it is defined); the last update leaves ``final_action``,
    ``final_critic_std`` and ``final_value`` (``decision_model.combine`` over the critics)."""

    values_name = ("the actor's action or a critic's Q(s, pi(s)) is", "critic std",
                   "final action")
    exact_pieces = False  # the mean action change and critic std are float sums

    def values_per_update(self, run, grid):
        return (self.model.action_dim + run.ensemble_size) * int(np.prod(grid.shape))

    def chunk_updates(self, run, grid, chunk):
        return policy_chunk(run, grid, chunk)

    def __init__(self, run: Run, tolerance: float | None = None):
        self.model, self.space = _model(run), run.decision_space
        self.tolerance = _tolerance(xr.DataArray(0.0, attrs=policy_attrs(run)), tolerance)

    def chunks(self, run, grid, index, chunk, threads, device):
        return iter_policy_values(run, grid, index, chunk, device)

    def finite(self, values):
        ok = np.ones(values.sizes["update"], dtype=bool)
        for name in ("action", "critic_q"):
            ordered = values[name].transpose("update", ...).values
            ok &= np.isfinite(ordered.reshape(len(ordered), -1)).all(1)
        return ok

    def decide(self, values):
        return values["action"]

    def compare(self, decisions):
        ordered = decisions.transpose("update", ACTION_DIM, ...)
        values = ordered.values.astype(np.float64)
        change = np.sqrt(np.sum((values[1:] - values[:-1]) ** 2, axis=1))
        return (change > self.tolerance, ordered.isel({"update": 0, ACTION_DIM: 0}, drop=True),
                {"action_change": change})

    def agreement(self, values, decisions, ok):
        spread = critic_std(values["critic_q"]).transpose("update", ...).values
        if not ok.all():
            spread = spread[ok]
        return np.nansum(spread, 0), np.isfinite(spread).sum(0)

    def mean_agreement(self, total, count):
        return total / np.where(count > 0, count, np.nan)

    def final(self, values):
        last = values.isel(update=-1)
        q_last = torch.from_numpy(np.asarray(last["critic_q"].values))
        return {"action": last["action"], "critic_std": critic_std(last["critic_q"]),
                "value": self.model.combined(q_last, 0).numpy().astype(np.float64)}


class BoxRecordMeasures(BoxMeasures):
    """:class:`BoxMeasures` over a run's decision records on its probe states
    (:func:`probe_policy`, ``records``; ``chunk``: updates read at once), keeping the
    per-update curves of :data:`CURVES`: the mean action
    change over the probe states (pair curve ``action_change``), the critics' std and range
    (``critic_std``, ``critic_range``) and the training ``step``; the moved fraction is the
    engine's churn. A non-finite update is NaN in them, and so are the pairs touching it. Per
    component, ``saturated_fraction [update, action_dim]`` over the finite actions."""

    def chunks(self, run, grid, index, chunk, threads, device):
        for start in range(0, len(index), chunk):
            yield probe_policy(run, index[start:start + chunk], source="records")

    def update_curves(self, values, ok):
        with warnings.catch_warnings():  # all-NaN slices: one critic
            warnings.simplefilter("ignore", RuntimeWarning)
            spread = critic_disagreement(values["critic_q"]).mean("probe")
        curves = {name: spread[name].values for name in ("critic_std", "critic_range")}
        for name in curves:
            curves[name][~ok] = NO_MEAN
        action = values["action"].transpose("update", ACTION_DIM, "probe").values
        curves["saturated_fraction"] = self.space.saturated_fraction(action, axis=1)
        return {**curves, "step": values["step"].values}

    def pair_curves(self, per_pair, valid):
        change = xr.DataArray(per_pair["action_change"], dims=("update", "probe"))
        mean = change.mean("probe").values
        mean[~valid] = NO_MEAN
        return {"action_change": mean}


with np.errstate(invalid="ignore"):
    NO_MEAN = np.divide(np.float64(0.0), np.float64(0.0))
    """A mean over no values, as a NaN-skipping mean gives it (0 / 0, this machine's NaN): a
    curve's value where nothing is defined, the same bits as the means over all-NaN values."""


@dataclass
class BoxRun:
    """One box run's window, measured: its per-update curves (:func:`run_curves`) and its maps
    (:func:`policy_maps`)."""

    run: Run
    curves: xr.Dataset
    maps: xr.Dataset


class BoxAnalysis(SpaceAnalysis):
    """The analysis of box-action runs (the :class:`~volatility.stats.measure.SpaceAnalysis` of
    :class:`~volatility.data.spaces.Box`): per run, the per-update curves on its probe states
    from its decision records (:func:`run_curves`, every recorded update of the window) and the
    maps over the grid (default the task's) from every kept checkpoint of the window
    (:func:`policy_maps`), averaged over the reruns of each ensemble size; ``tolerance``: a
    move's, in action units (default the box's
    :meth:`~volatility.data.spaces.Box.default_tolerance`). On a cluster each run's curves and
    its maps are two tasks. Its variables: ``docs/analysis.md`` ("DDPG runs")."""

    kind = "box"
    title = "continuous-action volatility (DDPG runs)"
    unit = "update"

    def __init__(self, runs, grid, tolerance, min_step, source):
        check_box_runs(runs)
        self.grid = grid or StateGrid.for_run(runs[0])
        for run in runs:
            self.grid.check(run.state_variables)
        self.tolerance = BoxMeasures(runs[0], tolerance).tolerance

    def plan(self, run, window):
        records, kept = record_updates(run, window), map_updates(run, window)
        if len(kept) < 2:
            raise ValueError(f"{printable(run.name)} has {len(kept)} checkpoint(s) in the "
                             f"window, and a map of moves needs two: train it longer (weights "
                             f"are kept every {run.checkpoint_every} updates) or widen --window")
        return records, kept

    def work(self, plan):
        return len(plan[0]) + len(plan[1])

    def measure(self, run, plan, chunk, threads, device, bar):
        with torch_threads(threads):
            return BoxRun(run, run_curves(run, plan[0], self.tolerance, progress=bar),
                          policy_maps(run, self.grid, plan[1], self.tolerance, chunk, device,
                                      progress=bar))

    def submit(self, client, tasks, i, run, plan, chunk, threads, device, task_updates):
        submit_window(client, tasks, i, run, plan[1], self.grid, chunk, threads, device,
                      tolerance=self.tolerance)
        tasks.append((client.submit(_curves_task, location_of(run), plan[0], self.tolerance,
                                    pure=False), i, "curves", 0))

    def from_tasks(self, run, plan, mine):
        kept = plan[1]
        measured = window_from_pieces(run, kept, mine, self.tolerance)
        return BoxRun(run, mine["curves"][0], maps_dataset(
            run, self.grid, kept, measured, BoxMeasures(run, self.tolerance)))
