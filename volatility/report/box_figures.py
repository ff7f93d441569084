"""The figures of a box-action (actor-critics) analysis, drawn from the analysis Dataset
(matplotlib Figures, no pyplot): the curves per ensemble size against updates and the maps,
from the tables :data:`BOX_CURVES`, :data:`BOX_COMPONENT_CURVES` and :data:`BOX_MAPS` (which
variables, labels and colour maps), and the final action per component.
:mod:`volatility.report.figures` re-exports them."""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import xarray as xr

__all__ = ["box_figures", "BOX_CURVES", "BOX_COMPONENT_CURVES", "BOX_MAPS", "PLOT_POINTS"]


# --- the box-action analysis figures (from the analysis Dataset) ------------------------------

PLOT_POINTS = 400
"""The curves are drawn as means over at most this many equal bins of updates (a 1e6-update
run drawn point by point is a solid band)."""
BOX_CURVES = (
    ("action_change.png", 7.5, "Action change per update (mean over reruns)", False,
     (("action_change", "mean ||a_k - a_(k-1)|| over probe states", True),)),
    ("moved_fraction.png", 7.5,
     "Moved fraction per update (tolerance {tolerance:g}; mean over reruns)", False,
     (("moved_fraction", "fraction of probe states moved > {tolerance:g}", False),)),
    ("critic_spread.png", 11,
     "Critic disagreement per update (mean over probe states, then reruns)", True,
     (("critic_std", "std over critics of Q_i(s, pi(s))", True),
      ("critic_range", "max - min over critics of Q_i(s, pi(s))", True))))
"""The curve figures: file, width, title, whether only sizes of several critics are drawn, and
the panels: ``run_<variable>``, y label, log scale."""
BOX_COMPONENT_CURVES = (
    ("saturation.png", "Saturated fraction per update (mean over reruns)", "saturated_fraction",
     "fraction of probe actions within 1% of a bound"),)
"""The curve figures with a panel per action component: file, title, ``run_<variable>``
``(run, update, action_dim)``, y label (linear, 0..1)."""
BOX_MAPS = (("map_moves.png", "map_moves", "checkpoint moves > {tolerance:g}", "viridis"),
            ("map_action_change.png", "map_mean_action_change",
             "mean ||a_k - a_(k-1)|| between checkpoints", "magma"),
            ("map_critic_spread.png", "map_mean_critic_std",
             "std over critics of Q_i(s, pi(s))", "cividis"))
"""The map figures: file, variable, colour-bar label, colour map."""


def box_figures(ds: xr.Dataset, small: int = 1, large: int = 1, numbered: bool = True) -> dict:
    """The figures of a box-action analysis (file name -> matplotlib Figure; ``small``,
    ``large`` and ``numbered`` are unused: every analysed size is drawn, and no title names a
    paper figure): :data:`BOX_CURVES`, :data:`BOX_COMPONENT_CURVES`, :data:`BOX_MAPS` and the
    final action per component."""
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    sizes = [int(s) for s in ds["ensemble_size"].values
             if int(ds["runs_analyzed"].sel(ensemble_size=s)) > 0]
    tolerance = float(ds.attrs["tolerance"])
    out = {}
    for file, width, title, crowds, panels in BOX_CURVES:
        figure = Figure(figsize=(width, 4.4), layout="constrained")
        axes = [figure.add_subplot()] if len(panels) == 1 else figure.subplots(1, len(panels))
        for ax, (name, ylabel, log) in zip(axes, panels):
            _curve(ds, name, ax, ylabel.format(tolerance=tolerance), log,
                   [s for s in sizes if s > 1] if crowds else sizes)
        if len(panels) == 1:
            axes[0].set_title(title.format(tolerance=tolerance), fontsize="medium")
        else:
            figure.suptitle(title, fontsize="medium")
        out[file] = figure
    for file, title, name, ylabel in BOX_COMPONENT_CURVES:
        n_action = ds.sizes["action_dim"]
        figure = Figure(figsize=(min(4.2 * n_action, 16) + 1, 4.4), layout="constrained")
        for k, ax in enumerate(figure.subplots(1, n_action, squeeze=False)[0]):
            part = ds.assign({f"run_{name}": ds[f"run_{name}"].isel(action_dim=k)})
            _curve(part, name, ax, ylabel if k == 0 else "", False, sizes)
            ax.set_title(str(ds["action_dim"].values[k]), fontsize="medium")
            ax.set_ylim(-0.02, 1.02)
        figure.suptitle(title, fontsize="medium")
        out[file] = figure
    for file, name, label, cmap in BOX_MAPS:
        figure = Figure(figsize=(3.2 * len(sizes) + 1.4, 3.6), layout="constrained")
        _maps(ds, name, label.format(tolerance=tolerance), cmap, figure, sizes)
        out[file] = figure
    n_action = ds.sizes["action_dim"]
    figure = Figure(figsize=(2.9 * n_action + 1.2, 2.6 * len(sizes) + 0.4),
                    layout="constrained")
    axes = figure.subplots(len(sizes), n_action, squeeze=False)
    low = np.atleast_1d(ds.attrs["action_low"]).astype(float)
    high = np.atleast_1d(ds.attrs["action_high"]).astype(float)
    vertical, horizontal = ds["final_action"].dims[-2:]
    for row, size in zip(axes, sizes):
        for k, ax in enumerate(row):
            mesh = ax.pcolormesh(ds[horizontal].values, ds[vertical].values,
                                 ds["final_action"].sel(ensemble_size=size).isel(
                                     action_dim=k).values, shading="nearest", cmap="coolwarm",
                                 norm=Normalize(low[k], high[k]))
            ax.set_title(f"N_e = {size}: {ds['action_dim'].values[k]}", fontsize="medium")
            ax.set_xlabel(_axis_label(ds, horizontal))
            ax.set_ylabel(_axis_label(ds, vertical))
            figure.colorbar(mesh, ax=ax)
    out["final_action.png"] = figure
    return out


def _binned(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``y [runs, n]`` (over runs, NaN-aware) in at most :data:`PLOT_POINTS` bins of
    ``x``: the bin centres and means."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(y, axis=0)
        if x.size <= PLOT_POINTS:
            return x.astype(np.float64), mean
        edges = np.linspace(0, x.size, PLOT_POINTS + 1).astype(int)
        centres = np.array([x[a:b].mean() for a, b in zip(edges[:-1], edges[1:])])
        means = np.array([np.nanmean(mean[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    return centres, means


def _curve(ds: xr.Dataset, name: str, ax, ylabel: str, log: bool, sizes) -> None:
    x = ds["update"].values
    run_sizes = ds["run_ensemble_size"].values
    drawn = False
    for size in sizes:
        values = ds[f"run_{name}"].values[run_sizes == size].astype(np.float64)
        if values.size == 0 or not np.isfinite(values).any():
            continue
        cx, cy = _binned(x, values)
        runs = values.shape[0]
        ax.plot(cx, cy, lw=1.2, label=f"N_e = {int(size)} ({runs} run{'s' * (runs != 1)})")
        drawn = True
    if log and drawn:
        ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel("optimiser update")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "undefined: every ensemble size here has one critic"
                if name.startswith("critic") else "no values", ha="center", va="center",
                transform=ax.transAxes)


def _maps(ds: xr.Dataset, name: str, label: str, cmap: str, figure, sizes) -> None:
    from matplotlib.colors import Normalize

    vertical, horizontal = ds[name].dims[-2:]
    values = np.stack([ds[name].sel(ensemble_size=s).values for s in sizes])
    finite = values[np.isfinite(values)]
    norm = Normalize(float(finite.min()) if finite.size else 0.0,
                     float(finite.max()) if finite.size and finite.max() > finite.min()
                     else (float(finite.min()) + 1 if finite.size else 1.0))
    axes = figure.subplots(1, len(sizes), squeeze=False)[0]
    mesh = None
    for ax, size, panel in zip(axes, sizes, values):
        mesh = ax.pcolormesh(ds[horizontal].values, ds[vertical].values, panel,
                             shading="nearest", cmap=cmap, norm=norm)
        ax.set_title(f"N_e = {int(size)}", fontsize="medium")
        ax.set_xlabel(_axis_label(ds, horizontal))
        if not np.isfinite(panel).any():
            ax.text(0.5, 0.5, "undefined\n(one critic)", ha="center", va="center",
                    transform=ax.transAxes)
    axes[0].set_ylabel(_axis_label(ds, vertical))
    figure.colorbar(mesh, ax=list(axes), label=label)


def _axis_label(ds: xr.Dataset, name: str) -> str:
    units = ds[name].attrs.get("units", "")
    return f"{name} ({units})" if units else name
