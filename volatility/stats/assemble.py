"""The one reduction of :func:`volatility.stats.analysis.analyze`, for every decision space:
measured runs into the per-ensemble-size Dataset (``volatility.nc``), the same code for the
serial and the cluster path. What is shared is here (the ensemble sizes, the grid, the runs'
coordinates and counts, the attrs); each space's variables are a function of :data:`VARIABLES`."""

from __future__ import annotations

import json
import warnings
from typing import Any

import numpy as np
import xarray as xr

from volatility import __version__
from volatility.data.records import printable
from volatility.data.runs import Run
from volatility.data.windows import Window, first_solved_update, window_spec
from volatility.stats.box import ACTION_DIM, CURVES
from volatility.stats.measure import SpaceAnalysis
from volatility.stats.qvalues import grid_coords
from volatility.stats.saturation import SATURATED, saturated_and_stayed, saturation_note

__all__ = ["assemble", "over_reruns", "mean_churn", "grid_coords", "VARIABLES",
           "discrete_variables", "box_variables", "per_run_variables", "NOTES",
           "discrete_notes", "box_notes"]


def mean_churn(churn: np.ndarray) -> float:
    """The mean over the window's pairs with a churn (NaN pairs: a non-finite update)."""
    finite = churn[~np.isnan(churn)]
    return float(finite.mean()) if finite.size else float("nan")


def over_reruns(data: dict, name: str, dims: tuple[str, ...], values: list, runs: list[Run],
                sizes: list[int], mean, shape: tuple[int, ...], attrs: dict,
                run_name: str | None = None, run_attrs: dict | None = None) -> None:
    """Put into ``data`` one variable of every space: ``name`` over ``("ensemble_size",
    *dims)``, the ``mean(values of a size's reruns, shape)`` of each of ``sizes`` (``shape``:
    an empty size's), and, given ``run_name``, the ``values`` of the ``runs`` stacked over
    ``run``."""
    if run_name is not None:
        data[run_name] = (("run", *dims), np.stack(values), run_attrs)
    data[name] = (("ensemble_size", *dims), np.stack([mean(
        [v for v, r in zip(values, runs) if r.ensemble_size == s], shape) for s in sizes]), attrs)


def assemble(space: SpaceAnalysis, all_runs: list[Run], measured: list[Any],
             left_out: list[dict], window: Window, skipped: list[str] = ()) -> xr.Dataset:
    """The Dataset of the runs ``measured`` (each with its ``run``) out of ``all_runs``:
    ``space``'s variables over ``ensemble_size``, the grid's two dims and ``run``, the runs
    found and averaged per size, and the attrs ``window``, ``grid``, ``fixed``,
    ``state_variables``, ``left_out`` (``left_out``: the runs without the window), ``notes``
    and ``crowd_volatility_version``."""
    grid = space.grid
    sizes = sorted({r.ensemble_size for r in all_runs})
    runs = [m.run for m in measured]
    data, coords, attrs = VARIABLES[space.kind](space, all_runs, measured, sizes)
    notes = [printable(r.note) for r in all_runs if r.note]
    notes += NOTES[space.kind](all_runs, measured, list(skipped))
    data["runs_total"] = (("ensemble_size",), np.array(
        [sum(r.ensemble_size == s for r in all_runs) for s in sizes], dtype=np.int64),
        {"long_name": "runs found"})
    data["runs_analyzed"] = (("ensemble_size",), np.array(
        [sum(r.ensemble_size == s for r in runs) for s in sizes], dtype=np.int64),
        {"long_name": "runs with the window, averaged here"})
    coords = {
        "ensemble_size": ("ensemble_size", np.array(sizes, dtype=np.int64)),
        **coords, **grid_coords(grid),
        "run": ("run", np.arange(len(runs), dtype=np.int64)),
        "run_name": ("run", np.array([printable(r.name) for r in runs], dtype=object)),
        "seed": ("run", np.array([r.seed for r in runs], dtype=np.int64)),
        "run_ensemble_size": ("run", np.array([r.ensemble_size for r in runs], dtype=np.int64)),
    }
    attrs = {"title": space.title, **attrs, "window": window_spec(window),
             "grid": grid.spec, "fixed": grid.fixed_spec,
             "state_variables": ",".join(grid.state_variables),
             "left_out": json.dumps(left_out),
             "notes": json.dumps(notes),
             "crowd_volatility_version": __version__}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _mean(stack: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    if not stack:
        return np.full(shape, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.stack(stack), axis=0)


def discrete_variables(space, all_runs: list[Run], measured: list, sizes: list[int]
                       ) -> tuple[dict, dict, dict]:
    """The discrete runs' variables (:class:`~volatility.stats.discrete.DiscreteAnalysis`):
    Figures 6 and 7's maps and churn, per run and averaged over reruns."""
    grid = space.grid
    cells = grid.dims
    coords = {"action": ("action", measured[0].q_final["action"].values)}
    n_actions = coords["action"][1].size
    shape = grid.shape

    def per_size(stack: list[np.ndarray], fill_shape: tuple[int, ...]) -> np.ndarray:
        return np.mean(stack, axis=0) if stack else np.full(fill_shape, np.nan)

    q_final, q_surface, changes, fraction, agree, churn = [], [], [], [], [], []
    for size in sizes:
        group = [m for m in measured if m.run.ensemble_size == size]
        finals = [m.q_final.transpose("action", *cells).values.astype(np.float64)
                  for m in group]
        q_final.append(per_size(finals, (n_actions, *shape)))
        q_surface.append(per_size([f.max(0) for f in finals], shape))
        changes.append(per_size([m.decision_changes.transpose(*cells).values for m in group],
                                shape))
        fraction.append(per_size([m.change_fraction.transpose(*cells).values for m in group],
                                 shape))
        agree.append(per_size([m.majority_size.transpose(*cells).values for m in group], shape))
        churn.append(float(np.mean([mean_churn(m.churn) for m in group])) if group
                     else np.nan)

    q_final_arr = np.array(q_final)
    data = {
        "q_final": (("ensemble_size", "action", *cells), q_final_arr,
                    {"long_name": "final Q per action (mean over members, then reruns)"}),
        "q_surface": (("ensemble_size", *cells), np.array(q_surface),
                      {"long_name": "max over actions of the final member-mean Q (mean over "
                                    "reruns)"}),
        "q_difference": (("ensemble_size", *cells), q_final_arr[:, 0] - q_final_arr[:, -1],
                         {"long_name": f"Q(a={coords['action'][1][0]}) - "
                                       f"Q(a={coords['action'][1][-1]}) (final, mean over "
                                       "members, then reruns)"}),
        "decision_changes": (("ensemble_size", *cells), np.array(changes),
                             {"long_name": "decision changes in the window (mean over "
                                           "reruns)"}),
        "change_fraction": (("ensemble_size", *cells), np.array(fraction),
                            {"long_name": "fraction of the window's update pairs changing the "
                                          "decision (mean over reruns)"}),
        "majority_size": (("ensemble_size", *cells), np.array(agree),
                          {"long_name": "members agreeing with the ensemble decision "
                                        "(mean over the window's updates, then reruns)"}),
        "churn_mean": (("ensemble_size",), np.array(churn),
                       {"long_name": "policy churn on the grid (mean over the window's "
                                     "updates, then reruns)"}),
        "runs_solved": (("ensemble_size",),
                        np.array([sum(r.ensemble_size == s
                                          and first_solved_update(r) is not None
                                          for r in all_runs) for s in sizes],
                                 dtype=np.int64),
                        {"long_name": "runs with a solving evaluation"}),
    }
    data.update(per_run_variables(measured, cells))
    coords["window_update"] = ("window_update", np.arange(
        1, max(len(m.churn) for m in measured) + 1, dtype=np.int64))
    return data, coords, {"min_step": int(space.min_step)}


def per_run_variables(measured: list, cells: tuple[str, ...]) -> dict:
    """The ``run_*`` variables of the discrete runs ``measured``."""
    width = max(len(m.churn) for m in measured)
    churn = np.full((len(measured), width), np.nan)
    churn_step = np.full((len(measured), width), -1, dtype=np.int64)
    for i, m in enumerate(measured):
        churn[i, : len(m.churn)] = m.churn
        churn_step[i, : len(m.churn)] = m.steps[1:]

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(m, name).transpose(*cells).values for m in measured])

    return {
        "run_q_final": (("run", "action", *cells),
                        np.stack([m.q_final.transpose("action", *cells).values
                                  for m in measured]),
                        {"long_name": "final Q per action (mean over members)"}),
        "run_decision_changes": (("run", *cells), stack("decision_changes").astype(np.int64),
                                 {"long_name": "decision changes in the window"}),
        "run_change_fraction": (("run", *cells), stack("change_fraction"),
                                {"long_name": "fraction of the window's update pairs changing "
                                              "the decision"}),
        "run_majority_size": (("run", *cells), stack("majority_size"),
                              {"long_name": "members agreeing with the ensemble decision "
                                            "(mean over the window)"}),
        "run_churn": (("run", "window_update"), churn,
                      {"long_name": "policy churn on the grid at each window update after the "
                                    "first (NaN past the run's window, and for "
                                    "pairs with a non-finite update)"}),
        "run_churn_step": (("run", "window_update"), churn_step,
                           {"long_name": "training step of each churn value (-1 past the run's "
                                         "window)"}),
        "run_churn_mean": (("run",), np.array([mean_churn(m.churn) for m in measured]),
                           {"long_name": "policy churn on the grid (mean over the window)"}),
        "run_window_start_step": (("run",), np.array([m.steps[0] for m in measured],
                                                     dtype=np.int64),
                                  {"long_name": "training step of the window's first update"}),
        "run_window_updates": (("run",), np.array([len(m.updates) for m in measured],
                                                  dtype=np.int64),
                               {"long_name": "updates in the window"}),
        "run_first_solved_update": (("run",),
                                    np.array([first_solved_update(m.run)
                                              if first_solved_update(m.run) is not None else -1
                                              for m in measured], dtype=np.int64),
                                    {"long_name": "checkpoint of the first solving evaluation "
                                                  "(-1: never)"}),
    }


def box_variables(space, all_runs: list[Run], measured: list, sizes: list[int]
                  ) -> tuple[dict, dict, dict]:
    """The box runs' variables (:class:`~volatility.stats.box.BoxAnalysis`): per-update curves,
    per-run means, maps and final actions, each per run and averaged over reruns; the saturated
    fraction per update and component, at each run's last update, and where an actor saturated
    and stayed (:mod:`volatility.stats.saturation`)."""
    cells, shape = space.grid.dims, space.grid.shape
    curves, maps, runs = ([m.curves for m in measured], [m.maps for m in measured],
                          [m.run for m in measured])
    updates = np.unique(np.concatenate([c["update"].values for c in curves]))
    per_run = {name: np.full((len(runs), len(updates)), np.nan, dtype=np.float32)
               for name in CURVES}
    run_step = np.full((len(runs), len(updates)), -1, dtype=np.int64)
    model = runs[0].decision_model
    saturated = np.full((len(runs), len(updates), model.action_dim), np.nan, dtype=np.float32)
    for i, c in enumerate(curves):
        at = np.searchsorted(updates, c["update"].values)
        for name in CURVES:
            per_run[name][i, at] = c[name].values
        run_step[i, at] = c["step"].values
        saturated[i, at] = c["saturated_fraction"].transpose("update", ACTION_DIM).values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run_means = {name: np.nanmean(per_run[name], axis=1) for name in CURVES}
    data: dict = {"run_step": (("run", "update"), run_step, {
        "long_name": "training step of each update (-1: not analysed)"})}
    for name in CURVES:
        over_reruns(data, name, ("update",), list(per_run[name]), runs, sizes, _mean,
                    (len(updates),), {"long_name": f"{curves[0][name].attrs['long_name']} "
                                                   "(mean over reruns)"},
                    f"run_{name}", dict(curves[0][name].attrs))
        over_reruns(data, f"mean_{name}", (), list(run_means[name]), runs, sizes, _mean, (),
                    {"long_name": f"{name}: mean over updates, then reruns"},
                    f"run_mean_{name}", {"long_name": f"{name} (mean over the run's updates)"})
    for name in ("moves", "move_fraction", "mean_action_change", "mean_critic_std",
                 "final_critic_std", "final_value"):
        over_reruns(data, f"map_{name}", cells,
                    [m[name].transpose(*cells).values for m in maps], runs, sizes, _mean,
                    shape, {"long_name": f"{maps[0][name].attrs.get('long_name', name)} "
                                         "(mean over reruns)"},
                    f"run_map_{name}", dict(maps[0][name].attrs))
    data.update(_saturation_variables(saturated, updates, runs, sizes,
                                      dict(curves[0]["saturated_fraction"].attrs)))
    final = "the actor's action at the last checkpoint"
    over_reruns(data, "final_action", (ACTION_DIM, *cells),
                [m["final_action"].transpose(ACTION_DIM, *cells).values for m in maps], runs,
                sizes, _mean, (model.action_dim, *shape),
                {"long_name": f"{final} (mean over reruns)"}, "run_final_action",
                {"long_name": final})
    for name, key, long_name in (("run_map_pairs", "pairs", "checkpoint pairs of the maps"),
                                 ("run_final_update", "final_update",
                                  "the maps' last checkpoint")):
        data[name] = (("run",), np.array([m.attrs[key] for m in maps], dtype=np.int64),
                      {"long_name": long_name})
    coords = {"update": ("update", updates.astype(np.int64)),
              ACTION_DIM: (ACTION_DIM, np.array(model.action_names, dtype=object))}
    return data, coords, {
        "kind": "continuous", "tolerance": space.tolerance,
        "action_low": list(model.action_low), "action_high": list(model.action_high),
        "combine": model.combine}


def _last_defined(values: np.ndarray) -> np.ndarray:
    """Per component of ``values [update, action_dim]``: the last finite value (NaN: none)."""
    out = np.full(values.shape[1], np.nan, dtype=values.dtype)
    for k in range(values.shape[1]):
        defined = np.flatnonzero(np.isfinite(values[:, k]))
        if defined.size:
            out[k] = values[defined[-1], k]
    return out


def _saturation_variables(saturated: np.ndarray, updates: np.ndarray, runs: list[Run],
                          sizes: list[int], attrs: dict) -> dict:
    """The saturated fraction's variables of ``saturated [run, update, action_dim]``."""
    data: dict = {}
    dims = ("update", ACTION_DIM)
    over_reruns(data, "saturated_fraction", dims, list(saturated), runs, sizes, _mean,
                saturated.shape[1:], {"long_name": f"{attrs['long_name']} (mean over reruns)"},
                "run_saturated_fraction", attrs)
    over_reruns(data, "final_saturated_fraction", (ACTION_DIM,),
                [_last_defined(s) for s in saturated], runs, sizes, _mean, saturated.shape[2:],
                {"long_name": "fraction of probe actions within 1% of a bound at each run's "
                              "last analysed update (mean over reruns)"},
                "run_final_saturated_fraction",
                {"long_name": "fraction of probe actions within 1% of a bound at the run's last "
                              "analysed update"})
    found = [saturated_and_stayed(s, updates, range(s.shape[1])) for s in saturated]
    data["run_saturated_from"] = (("run",), np.array(
        [-1 if f is None else f.update for f in found], dtype=np.int64), {
        "long_name": f"first update from which the fraction of saturated probe actions stayed "
                     f">= {SATURATED:g} to the last update on some component (-1: never)"})
    data["run_saturated_component"] = (("run",), np.array(
        [-1 if f is None else f.index for f in found], dtype=np.int64), {
        "long_name": "the action component of run_saturated_from (index; -1: none)"})
    return data


VARIABLES = {"discrete": discrete_variables, "box": box_variables}
"""Each decision space's variables of ``volatility.nc`` (by ``action_space.kind``): a function
``(space, all_runs, measured, sizes) -> (data, coords, attrs)``."""


def discrete_notes(all_runs: list[Run], measured: list, skipped: list[str]) -> list[str]:
    """The discrete runs' notes after the runs' own: the measured runs', the folders skipped."""
    return [note for m in measured for note in m.notes] + skipped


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


def box_notes(all_runs: list[Run], measured: list, skipped: list[str]) -> list[str]:
    """The box runs' notes after the runs' own: the folders skipped, the non-finite decision
    records and maps, a line per run whose actor saturated and stayed
    (:func:`~volatility.stats.saturation.saturation_note`), and the one critic of N_e = 1."""
    notes = skipped + [n for n in (_non_finite_note(m.run.name, m.curves) for m in measured) if n]
    notes += [note for m in measured for note in m.maps.attrs.get("notes", [])]
    notes += [n for n in (saturation_note(m.run.name, m.curves) for m in measured) if n]
    if 1 in {r.ensemble_size for r in all_runs}:
        notes.append("N_e = 1 (plain DDPG) has one critic: its critic disagreement is "
                     "undefined (NaN)")
    return notes


NOTES = {"discrete": discrete_notes, "box": box_notes}
"""Each decision space's notes of ``volatility.nc`` after the runs' own notes."""
