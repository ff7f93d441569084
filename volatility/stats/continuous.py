"""Continuous-action volatility: how a DDPG actor's actions and its critics' values move.

The continuous analogues of :mod:`volatility.stats.metrics` (``docs/analysis.md``, "DDPG runs"),
pure functions on DataArrays with named dimensions:

* action change: per update and state, ``||a_k - a_{k-1}||_2`` over ``action_dim`` (NaN for
  the first update of the sequence: it has no predecessor), :func:`action_change`;
* moved fraction: per update, the fraction of states whose action moved by more than a
  tolerance (the analogue of policy churn; per state, counted over the updates, the analogue of
  decision changes), :func:`moved_fraction`, :func:`moves`;
* critic disagreement: per update and state, the spread over the critics of Q_i(s, pi(s)) --
  the population standard deviation and max - min (the analogue of the majority size), NaN for
  a single critic (N_e = 1: no crowd to disagree), :func:`critic_disagreement`.

Reading them from a run: :func:`probe_policy` (the decision records on the probe states, or
the weights there), :func:`iter_policy_values` (the actor and critics over a grid, a chunk of
checkpoints at a time) and :func:`policy_maps` (the per-cell maps over the checkpoints).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import RunError
from volatility.data.runs import Run
from volatility.data.spaces import TOLERANCE_FRACTION, default_tolerance
from volatility.stats.decide import Measures
from volatility.stats.qvalues import Updates, analysis_device, resolve_updates

__all__ = ["TOLERANCE_FRACTION", "default_tolerance", "action_change", "moves",
           "moved_fraction", "critic_std", "critic_range", "critic_disagreement",
           "probe_policy", "iter_policy_values", "policy_chunk", "policy_attrs", "BoxMeasures",
           "BoxRecordMeasures", "NO_MEAN",
           "ACTION_DIM"]

ACTION_DIM = "action_dim"
"""The dimension of the action components (``decisions.zarr`` ``action``)."""


def _check_dims(x: xr.DataArray, *dims: str) -> None:
    missing = [d for d in dims if d not in x.dims]
    if missing:
        raise ValueError(f"expected a DataArray with dimensions {', '.join(dims)}; it lacks "
                         f"{', '.join(missing)} (it has {', '.join(map(str, x.dims))})")


def action_change(actions: xr.DataArray, dim: str = "update") -> xr.DataArray:
    """Per entry of ``dim`` and state: ``||a_k - a_{k-1}||`` (Euclidean over ``action_dim``).

    ``actions`` has dims ``dim`` and ``action_dim`` (and any states: ``probe``, or a grid's
    two axes). The first entry along ``dim`` has no predecessor: NaN. Float64; coordinates
    kept; attrs ``tolerance`` carried over (the default of :func:`moved_fraction`)."""
    _check_dims(actions, dim, ACTION_DIM)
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
                             "default (volatility.stats.continuous.default_tolerance(low, high))")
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
    _check_dims(changes, dim)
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
    _check_dims(changes, dim)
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
    _check_dims(q, dim)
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
                         "analysis needs an actor and critics (kind ddpg)")
    return model


def policy_attrs(run: Run) -> dict:
    """The attrs of a run's policy values: its name, ensemble size, seed, default tolerance
    and action bounds."""
    model = _model(run)
    return {"run": run.name, "ensemble_size": run.ensemble_size, "seed": run.seed,
            "tolerance": default_tolerance(model.action_low, model.action_high),
            "action_low": list(model.action_low), "action_high": list(model.action_high)}


def _record_rows(records: xr.Dataset, index: np.ndarray) -> np.ndarray:
    kept = np.asarray(records["update"].values, dtype=np.int64)
    rows = np.searchsorted(kept, index)
    absent = (rows >= len(kept)) | (kept[np.minimum(rows, len(kept) - 1)] != index)
    if absent.any():
        raise ValueError(f"update {int(index[absent][0])} has no decision record")
    return rows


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
    model = _model(run)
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
        rows = _record_rows(records, index)
        contiguous = rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size))
        part = records.isel(update=slice(int(rows[0]), int(rows[0]) + rows.size)
                            if contiguous else rows)  # a plain zarr slice where it can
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
        dev = analysis_device(device)
        params = [p.to(dev) for p in run.parameters(index, broadcast=False)]
        action_t, q_t = model.policy_values(params, torch.from_numpy(probe).to(dev))
        action, q = action_t.cpu().numpy(), q_t.cpu().numpy()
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


def _grid_coords(grid: StateGrid) -> dict:
    return {name: (name, values, {"units": grid.units(name), "long_name": name})
            for name, values in grid.coords.items()}


def policy_chunk(run: Run, grid: StateGrid, chunk: int | None = None) -> int:
    """The checkpoints :func:`iter_policy_values` evaluates at once: ``chunk``, else about 256
    MiB of weights and at most 128 MiB of values."""
    from volatility.stats.qvalues import CHUNK_BYTES, WEIGHT_CHUNK_BYTES

    n2, n1 = grid.shape
    per_update = 4 * (_model(run).action_dim + run.ensemble_size) * n2 * n1
    size = int(chunk) if chunk else max(1, min(WEIGHT_CHUNK_BYTES // max(1, run.update_bytes),
                                               CHUNK_BYTES // per_update))
    if size < 1:
        raise ValueError("chunk must be >= 1 update")
    return size


def iter_policy_values(run: Run, grid: StateGrid | None = None, updates: Updates = None,
                       chunk: int | None = None, device: str | None = None
                       ) -> Iterator[xr.Dataset]:
    """The actor's action and every critic's Q(s, pi(s)) over ``grid`` (default: the task's
    grid through its reference state), a chunk of checkpoints at a time: Datasets as
    :func:`probe_policy`'s with the grid's two dims instead of ``probe``. ``updates``: default
    every kept checkpoint; ``chunk``: updates per piece (default about 256 MiB of weights and at
    most 128 MiB of values)."""
    model = _model(run)
    grid = grid or StateGrid.for_run(run)
    grid.check(run.state_variables)
    index = resolve_updates(run, updates if updates is not None else run.weight_updates)
    dev = analysis_device(device)
    n2, n1 = grid.shape
    states = torch.tensor(grid.states().reshape(-1, len(run.state_variables)),
                          dtype=torch.float32, device=dev)
    size = policy_chunk(run, grid, chunk)
    coords = _grid_coords(grid)
    for start in range(0, len(index), size):
        part = index[start:start + size]
        params = [p.to(dev) for p in run.parameters(part, broadcast=False)]
        action, q = model.policy_values(params, states)
        c = len(part)
        yield _policy_dataset(run, part, _steps(run, part),
                              action.cpu().numpy().reshape(c, model.action_dim, n2, n1),
                              q.cpu().numpy().reshape(c, q.shape[1], n2, n1), grid.dims,
                              coords, {})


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
        self.model = _model(run)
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
    per-update curves of :data:`volatility.stats.continuous_analysis.CURVES`: the mean action
    change over the probe states (pair curve ``action_change``), the critics' std and range
    (``critic_std``, ``critic_range``) and the training ``step``; the moved fraction is the
    engine's churn. A non-finite update is NaN in them, and so are the pairs touching it."""

    def chunks(self, run, grid, index, chunk, threads, device):
        for start in range(0, len(index), chunk):
            yield probe_policy(run, index[start:start + chunk], source="records")

    def update_curves(self, values, ok):
        import warnings

        with warnings.catch_warnings():  # all-NaN slices: one critic
            warnings.simplefilter("ignore", RuntimeWarning)
            spread = critic_disagreement(values["critic_q"]).mean("probe")
        curves = {name: spread[name].values for name in ("critic_std", "critic_range")}
        for name in curves:
            curves[name][~ok] = NO_MEAN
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
