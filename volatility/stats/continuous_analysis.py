"""The continuous-action analysis of a folder of DDPG runs: what ``volatility analyze`` computes
for box-action runs (``docs/analysis.md``, "DDPG runs: continuous-action volatility").

Per run, :func:`run_curves` streams the decision records (every recorded update on the probe
states) a chunk at a time through the pure functions of :mod:`volatility.stats.continuous`, and
:func:`~volatility.stats.continuous.policy_maps` evaluates every kept checkpoint over the grid;
:func:`analyze_box` averages them over the reruns of each ensemble size (the box path of
:func:`volatility.stats.analysis.analyze`).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import xarray as xr

from volatility import __version__
from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run
from volatility.data.windows import (
    EmptyWindowError,
    NeverSolvedError,
    select_window,
    window_spec,
)
from volatility.progress import progress_bar
from volatility.stats.assemble import grid_coords
from volatility.stats.continuous import (
    ACTION_DIM,
    NO_MEAN,
    BoxMeasures,
    BoxRecordMeasures,
    default_tolerance,
    policy_attrs,
)
from volatility.stats.measure import RunVolatility
from volatility.stats.qvalues import Updates, resolve_updates

__all__ = ["run_curves", "analyze_box", "policy_maps", "maps_dataset", "CURVES", "record_updates",
           "map_updates"]

CURVES = ("action_change", "moved_fraction", "critic_std", "critic_range")
"""The per-update curves (each a mean over the probe states, or a fraction of them)."""
RECORD_CHUNK_BYTES = 32 << 20
"""Decision records read at once (float32 actions and critic values)."""


def _window_updates(run: Run, window) -> np.ndarray | None:
    """The updates of ``window`` (``None`` for all); raises Never/EmptyWindowError."""
    if window in (None, "all"):
        return None
    return select_window(run, window, min_step=0)


def _spec(window) -> str:
    return "all" if window in (None, "all") else window_spec(window)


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
    :class:`~volatility.stats.continuous.BoxMeasures`) as a Dataset.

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
    :func:`~volatility.stats.continuous.default_tolerance`), and the mean critic std and range.

    The records are read ``chunk`` updates at a time (default about 32 MiB), the last action of
    a chunk paired with the next chunk's first. Returns a Dataset along ``update`` (coordinate
    ``step``) of :data:`CURVES`, float64; the first update's changes are NaN."""
    index = record_updates(run) if updates is None else np.asarray(updates, dtype=np.int64)
    records = run.decision_records
    per_update = 4 * records.sizes["probe"] * (run.ensemble_size + records.sizes[ACTION_DIM])
    size = int(chunk) if chunk else max(1, RECORD_CHUNK_BYTES // per_update)
    measures = BoxRecordMeasures(run, tolerance)
    measured = RunVolatility(run, index, None, size, progress=progress, measures=measures)
    out = {"action_change": np.concatenate([[NO_MEAN], measured.curves["action_change"]]),
           "moved_fraction": np.concatenate([[np.nan], measured.churn]),
           "critic_std": measured.curves["critic_std"].astype(np.float64),
           "critic_range": measured.curves["critic_range"].astype(np.float64)}
    steps = measured.curves["step"].astype(np.int64)
    tol = measures.tolerance
    long = {"action_change": "mean over probe states of ||a_k - a_(k-1)||",
            "moved_fraction": "fraction of probe states whose action moved beyond the tolerance",
            "critic_std": "mean over probe states of the std over critics of Q_i(s, pi(s))",
            "critic_range": "mean over probe states of max - min over critics of Q_i(s, pi(s))"}
    return xr.Dataset({name: ("update", out[name], {"long_name": long[name]}) for name in CURVES},
                      coords={"update": index, "step": ("update", steps)},
                      attrs={"run": run.name, "tolerance": tol,
                             "non_finite_updates": measured.non_finite})


def _non_finite_note(name: str, curves: xr.Dataset) -> str | None:
    """The note naming a run's updates whose decision records are not finite."""
    bad = np.asarray(curves.attrs.get("non_finite_updates", []), dtype=np.int64)
    if not bad.size:
        return None
    shown = ", ".join(str(int(u)) for u in bad[:5]) + (", ..." if bad.size > 5 else "")
    return (f"{printable(name)}: the decision records are not finite (NaN or inf) at "
            f"{bad.size} of its {curves.sizes['update']} analysed updates (update {shown}; "
            "diverged or damaged weights): they are left out of the per-update curves and their "
            "means (action change, moved fraction, critic spread), and so are the action "
            "changes into and out of them")


def _check(runs: list[Run]) -> None:
    boxes = {(r.decision_model.action_low, r.decision_model.action_high) for r in runs}
    if len(boxes) > 1 or len({tuple(r.state_variables) for r in runs}) > 1:
        raise ValueError("the runs have different action boxes or state variables; analyse "
                         "them separately")
    configs: dict[int, set] = {}
    for run in runs:  # one configuration per ensemble size, else the means would mix them
        # (the budget is not the learner: runs being extended to more steps still compare)
        config = {k: v for k, v in run.config.items()
                  if k not in ("seed", "ensemble_size", "total_steps")}
        configs.setdefault(run.ensemble_size, set()).add(json.dumps(
            [run.algorithm, run.task_spec.env_id, config], sort_keys=True, default=str))
    mixed = [size for size, keys in configs.items() if len(keys) > 1]
    if mixed:
        raise ValueError(f"the runs with ensemble size {mixed[0]} come from more than one "
                         "configuration; analyse each configuration's folder separately")


def analyze_box(all_runs: list[Run], skipped: list[str], grid: StateGrid | None = None,
                window="all", tolerance: float | None = None, progress: bool = True,
                chunk: int | None = None, device: str | None = None, *, client=None,
                workers: int | None = None, scheduler: str | None = None,
                threads: int | None = None) -> xr.Dataset:
    """:func:`volatility.stats.analysis.analyze` of box-action runs (``all_runs``, every one
    of them :class:`~volatility.data.spaces.Box`; ``skipped``: the notes of the folders not
    read): per-update curves on each run's probe states from its decision records
    (:func:`run_curves`) and maps over ``grid`` from every kept checkpoint of the window
    (:func:`policy_maps`), averaged over the reruns of each ensemble size.

    ``window``: ``all``, ``solved`` (from each run's first solving evaluation) or training
    steps ``A:B``; ``tolerance``: a move's, in action units (default the box's
    :meth:`~volatility.data.spaces.Box.default_tolerance`); ``chunk``: checkpoints evaluated
    at once; on a cluster (``client``, ``workers`` or ``scheduler``) each run's curves and its
    maps are two tasks, ``threads`` torch threads each (default 1), and the Dataset is the
    serial one, array for array. Its variables are described in ``docs/analysis.md`` ("DDPG
    runs")."""
    _check(all_runs)
    first = all_runs[0]
    grid = grid or StateGrid.for_run(first)
    for run in all_runs:
        grid.check(run.state_variables)
    tol = float(tolerance) if tolerance is not None else default_tolerance(
        first.decision_model.action_low, first.decision_model.action_high)
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"the tolerance must be a finite number >= 0, got {tol}")
    chosen, left_out = [], []
    for run in all_runs:
        try:
            chosen.append((run, record_updates(run, window), map_updates(run, window)))
        except (NeverSolvedError, EmptyWindowError) as error:
            left_out.append({"run": printable(run.name), "ensemble_size": run.ensemble_size,
                             "seed": run.seed, "message": str(error)})
    if not chosen:
        raise EmptyWindowError(f"none of the {len(all_runs)} runs has the window "
                               f"{_spec(window)!r}: choose another --window, e.g. all")
    for run, _, kept in chosen:
        if len(kept) < 2:
            raise ValueError(f"{printable(run.name)} has {len(kept)} checkpoint(s) in the "
                             f"window, and a map of moves needs two: train it longer (weights "
                             f"are kept every {run.checkpoint_every} updates) or widen --window")
    if client is not None or workers is not None or scheduler is not None:
        curves, maps = _on_cluster(client, workers, scheduler, chosen, grid, tol, chunk, device,
                                   threads, progress)
    else:
        total = sum(len(r) + len(k) for _, r, k in chosen)
        bar = progress_bar(None, enabled=progress, total=total, desc="analyze", unit="update")
        try:
            curves = [run_curves(run, records, tol, progress=bar) for run, records, _ in chosen]
            maps = [policy_maps(run, grid, kept, tol, chunk, device, progress=bar)
                    for run, _, kept in chosen]
        finally:
            bar.close()
    return _assemble(all_runs, [c[0] for c in chosen], curves, maps, grid, window, tol,
                     left_out, skipped)


def _curves_task(location: str, updates: np.ndarray, tolerance: float) -> xr.Dataset:
    """A cluster task: :func:`run_curves` of the run at ``location`` (opened on the worker)."""
    from volatility.data.runs import open_run
    from volatility.stats.cluster_analysis import on_worker

    with on_worker():
        return run_curves(open_run(location), updates, tolerance)


def _on_cluster(client, workers, scheduler, chosen, grid: StateGrid, tol: float, chunk, device,
                threads, progress: bool) -> tuple[list[xr.Dataset], list[xr.Dataset]]:
    """The runs' curves and maps as two tasks per run on a cluster (``client``, else one of
    :func:`agents.core.cluster.cluster_client`), in the order of ``chosen``."""
    import contextlib

    from volatility.stats.cluster_analysis import (
        gather,
        location_of,
        on_client,
        submit_window,
        window_from_pieces,
    )

    threads = 1 if threads is None else threads
    with contextlib.ExitStack() as stack:
        if client is None:
            from agents.core.cluster import cluster_client

            client = stack.enter_context(cluster_client(workers, scheduler))
        stack.enter_context(on_client())
        tasks = []
        for i, (run, records, kept) in enumerate(chosen):
            submit_window(client, tasks, i, run, kept, grid, chunk, threads, device,
                          tolerance=tol)
            tasks.append((client.submit(_curves_task, location_of(run), records, tol,
                                        pure=False), i, "curves", 0))
        results = gather(client, tasks, [run for run, _, _ in chosen], progress)
    maps = [maps_dataset(run, grid, kept, window_from_pieces(run, kept, results[i], tol),
                         BoxMeasures(run, tol)) for i, (run, _, kept) in enumerate(chosen)]
    return [results[i]["curves"][0] for i in range(len(chosen))], maps


def _mean(stack: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    if not stack:
        return np.full(shape, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.stack(stack), axis=0)


def _assemble(all_runs, measured, curves, maps, grid, window, tol, left_out, skipped):
    sizes = sorted({r.ensemble_size for r in all_runs})
    cells = grid.dims
    updates = np.unique(np.concatenate([c["update"].values for c in curves]))
    n_runs = len(measured)
    per_run = {name: np.full((n_runs, len(updates)), np.nan, dtype=np.float32)
               for name in CURVES}
    run_step = np.full((n_runs, len(updates)), -1, dtype=np.int64)
    for i, c in enumerate(curves):
        at = np.searchsorted(updates, c["update"].values)
        for name in CURVES:
            per_run[name][i, at] = c[name].values
        run_step[i, at] = c["step"].values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run_means = {name: np.nanmean(per_run[name], axis=1) for name in CURVES}
    model = measured[0].decision_model
    map_names = ("moves", "move_fraction", "mean_action_change", "mean_critic_std",
                 "final_critic_std", "final_value")
    data: dict = {}
    for name in CURVES:
        data[f"run_{name}"] = (("run", "update"), per_run[name],
                               dict(curves[0][name].attrs))
        data[f"run_mean_{name}"] = (("run",), run_means[name],
                                    {"long_name": f"{name} (mean over the run's updates)"})
    data["run_step"] = (("run", "update"), run_step,
                        {"long_name": "training step of each update (-1: not analysed)"})
    for name in map_names:
        data[f"run_map_{name}"] = (("run", *cells),
                                   np.stack([m[name].transpose(*cells).values for m in maps]),
                                   dict(maps[0][name].attrs))
    data["run_final_action"] = (("run", ACTION_DIM, *cells),
                                np.stack([m["final_action"].transpose(ACTION_DIM, *cells).values
                                          for m in maps]),
                                {"long_name": "the actor's action at the last checkpoint"})
    data["run_map_pairs"] = (("run",), np.array([m.attrs["pairs"] for m in maps],
                                                dtype=np.int64),
                             {"long_name": "checkpoint pairs of the maps"})
    data["run_final_update"] = (("run",), np.array([m.attrs["final_update"] for m in maps],
                                                   dtype=np.int64),
                                {"long_name": "the maps' last checkpoint"})
    shape = grid.shape
    for name in CURVES:
        data[name] = (("ensemble_size", "update"),
                      np.stack([_mean([per_run[name][i] for i, r in enumerate(measured)
                                       if r.ensemble_size == s], (len(updates),))
                                for s in sizes]),
                      {"long_name": f"{curves[0][name].attrs['long_name']} (mean over reruns)"})
        data[f"mean_{name}"] = (("ensemble_size",),
                                np.array([_mean([run_means[name][i] for i, r in
                                                 enumerate(measured) if r.ensemble_size == s],
                                                ()) for s in sizes]),
                                {"long_name": f"{name}: mean over updates, then reruns"})
    for name in map_names:
        data[f"map_{name}"] = (("ensemble_size", *cells),
                               np.stack([_mean([maps[i][name].transpose(*cells).values
                                                for i, r in enumerate(measured)
                                                if r.ensemble_size == s], shape)
                                         for s in sizes]),
                               {"long_name": f"{maps[0][name].attrs.get('long_name', name)} "
                                             "(mean over reruns)"})
    data["final_action"] = (("ensemble_size", ACTION_DIM, *cells),
                            np.stack([_mean([maps[i]["final_action"].transpose(
                                ACTION_DIM, *cells).values for i, r in enumerate(measured)
                                if r.ensemble_size == s], (model.action_dim, *shape))
                                for s in sizes]),
                            {"long_name": "the actor's action at the last checkpoint (mean "
                                          "over reruns)"})
    data["runs_total"] = (("ensemble_size",), np.array(
        [sum(r.ensemble_size == s for r in all_runs) for s in sizes], dtype=np.int64),
        {"long_name": "runs found"})
    data["runs_analyzed"] = (("ensemble_size",), np.array(
        [sum(r.ensemble_size == s for r in measured) for s in sizes], dtype=np.int64),
        {"long_name": "runs with the window, averaged here"})
    coords = {
        "ensemble_size": ("ensemble_size", np.array(sizes, dtype=np.int64)),
        "update": ("update", updates.astype(np.int64)),
        ACTION_DIM: (ACTION_DIM, np.array(model.action_names, dtype=object)),
        **{name: (name, values, {"units": grid.units(name), "long_name": name})
           for name, values in grid.coords.items()},
        "run": ("run", np.arange(n_runs, dtype=np.int64)),
        "run_name": ("run", np.array([printable(r.name) for r in measured], dtype=object)),
        "seed": ("run", np.array([r.seed for r in measured], dtype=np.int64)),
        "run_ensemble_size": ("run", np.array([r.ensemble_size for r in measured],
                                              dtype=np.int64)),
    }
    notes = [printable(r.note) for r in all_runs if r.note] + list(skipped)
    notes += [n for n in (_non_finite_note(r.name, c) for r, c in zip(measured, curves)) if n]
    notes += [note for m in maps for note in m.attrs.get("notes", [])]
    if 1 in sizes:
        notes.append("N_e = 1 (plain DDPG) has one critic: its critic disagreement is "
                     "undefined (NaN)")
    attrs = {"title": "continuous-action volatility (DDPG runs)", "kind": "continuous",
             "window": _spec(window), "tolerance": tol,
             "grid": grid.spec, "fixed": grid.fixed_spec,
             "state_variables": ",".join(grid.state_variables),
             "action_low": list(model.action_low), "action_high": list(model.action_high),
             "combine": model.combine, "left_out": json.dumps(left_out),
             "notes": json.dumps(notes), "crowd_volatility_version": __version__}
    return xr.Dataset(data, coords=coords, attrs=attrs)
