"""The reduction of :func:`volatility.stats.analysis.analyze`: measured runs
(:class:`~volatility.stats.analysis.RunVolatility`) into the per-ensemble-size Dataset
(``volatility.nc``), the same code for the serial and the cluster path."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import xarray as xr

from volatility import __version__
from volatility.data.grid import StateGrid
from volatility.data.records import printable
from volatility.data.runs import Run
from volatility.data.windows import Window, first_solved_update, window_spec

__all__ = ["assemble", "per_run_variables", "mean_churn", "grid_coords"]


def mean_churn(churn: np.ndarray) -> float:
    """The mean over the window's pairs with a churn (NaN pairs: a non-finite update)."""
    finite = churn[~np.isnan(churn)]
    return float(finite.mean()) if finite.size else float("nan")


def grid_coords(grid: StateGrid) -> dict:
    return {name: (name, values, {"units": grid.units(name), "long_name": name})
            for name, values in grid.coords.items()}


def assemble(all_runs: list[Run], measured: list[Any], left_out: list[dict],
              grid: StateGrid, window: Window, min_step: int,
              skipped: list[str] = ()) -> xr.Dataset:
    sizes = sorted({r.ensemble_size for r in all_runs})
    cells = grid.dims
    coords = {"ensemble_size": ("ensemble_size", np.array(sizes, dtype=np.int64)),
              "action": ("action", measured[0].q_final["action"].values),
              **grid_coords(grid)}
    n_actions = coords["action"][1].size
    shape = grid.shape

    def per_size(stack: list[np.ndarray], fill_shape: tuple[int, ...]) -> np.ndarray:
        return np.mean(stack, axis=0) if stack else np.full(fill_shape, np.nan)

    q_final, q_surface, changes, fraction, agree, churn = [], [], [], [], [], []
    for size in sizes:
        group = [m for m in measured if m.run.ensemble_size == size]
        finals = [m.q_final.transpose("action", *cells).values.astype(np.float64) for m in group]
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
                             {"long_name": "decision changes in the window (mean over reruns)"}),
        "change_fraction": (("ensemble_size", *cells), np.array(fraction),
                            {"long_name": "fraction of the window's update pairs changing the "
                                          "decision (mean over reruns)"}),
        "majority_size": (("ensemble_size", *cells), np.array(agree),
                          {"long_name": "members agreeing with the ensemble decision (mean over "
                                        "the window's updates, then reruns)"}),
        "churn_mean": (("ensemble_size",), np.array(churn),
                       {"long_name": "policy churn on the grid (mean over the window's updates, "
                                     "then reruns)"}),
        "runs_total": (("ensemble_size",),
                       np.array([sum(r.ensemble_size == s for r in all_runs) for s in sizes],
                                dtype=np.int64), {"long_name": "runs found"}),
        "runs_analyzed": (("ensemble_size",),
                          np.array([sum(m.run.ensemble_size == s for m in measured)
                                    for s in sizes], dtype=np.int64),
                          {"long_name": "runs with the window, averaged here"}),
        "runs_solved": (("ensemble_size",),
                        np.array([sum(r.ensemble_size == s and first_solved_update(r) is not None
                                      for r in all_runs) for s in sizes], dtype=np.int64),
                        {"long_name": "runs with a solving evaluation"}),
    }
    data.update(per_run_variables(measured, cells))
    run_coords = {
        "run": ("run", np.arange(len(measured), dtype=np.int64)),
        "run_name": ("run", np.array([printable(m.run.name) for m in measured], dtype=object)),
        "seed": ("run", np.array([m.run.seed for m in measured], dtype=np.int64)),
        "run_ensemble_size": ("run", np.array([m.run.ensemble_size for m in measured],
                                              dtype=np.int64)),
        "window_update": ("window_update",
                          np.arange(1, max(len(m.churn) for m in measured) + 1, dtype=np.int64)),
    }
    notes = ([printable(r.note) for r in all_runs if r.note]
             + [note for m in measured for note in m.notes] + list(skipped))
    attrs = {
        "title": "decision-space volatility (Elliott & Anderson, Figures 6 and 7)",
        "window": window_spec(window),
        "min_step": int(min_step),
        "grid": grid.spec,
        "fixed": grid.fixed_spec,
        "state_variables": ",".join(grid.state_variables),
        "left_out": json.dumps(left_out),
        "notes": json.dumps(notes),
        "crowd_volatility_version": __version__,
    }
    return xr.Dataset(data, coords={**coords, **run_coords}, attrs=attrs)


def per_run_variables(measured: list[Any], cells: tuple[str, ...]) -> dict:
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
