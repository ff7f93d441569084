"""The paper's Figures 6 and 7 (and a churn plot) from the Dataset of :func:`volatility.analyze`.

One function per figure. Each takes the Dataset (also as read back with ``xr.open_dataset``), an
ensemble size where one is plotted, and an optional ``ax``, and returns the matplotlib axes::

    ds = vol.analyze(runs, grid, window="solved")
    plot_q_surface(ds)                                     # Figure 6a, N_e = 1
    vmax = decision_changes_limit(ds, 1, 20)
    plot_decision_changes(ds, 1, vmax=vmax)                # Figure 6d
    plot_decision_changes(ds, 20, vmax=vmax)               # Figure 7b, on 6d's colour scale

Nothing here calls ``pyplot.show``; with ``ax`` given, no pyplot state is touched at all.
``numbered=False`` leaves the paper's figure number out of a title (``volatility analyze`` does
for runs that are not the paper's tasks: :func:`volatility.plots.training.paper_task`); the
actions are named by their values in the analysis (``a = -1``, ``a = 2``: :func:`action_name`).
The horizontal axis is the grid's first axis, the vertical one its second (``docs/analysis.md``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import xarray as xr
from matplotlib.axes import Axes
from matplotlib.colors import Normalize

from volatility.plots.axes import axes_or_new
from volatility.stats.curves import rolling_mean

__all__ = [
    "plot_q_surface",
    "plot_q_per_action",
    "plot_q_difference",
    "plot_decision_changes",
    "plot_majority_size",
    "plot_churn",
    "decision_changes_limit",
    "default_ensemble_size",
    "action_name",
    "q_difference_name",
]


# --- helpers ----------------------------------------------------------------------------------


def _analysed_sizes(ds: xr.Dataset) -> list[int]:
    sizes = [int(s) for s in ds["ensemble_size"].values]
    if "runs_analyzed" in ds:
        sizes = [s for s, n in zip(sizes, ds["runs_analyzed"].values) if int(n) > 0]
    return sizes


def default_ensemble_size(ds: xr.Dataset, largest: bool = False) -> int:
    """The size Figure 6 plots (1, else the smallest analysed) or, ``largest``, Figure 7's."""
    sizes = _analysed_sizes(ds)
    if not sizes:
        raise ValueError("the Dataset has no ensemble size with analysed runs")
    if largest:
        return max(sizes)
    return 1 if 1 in sizes else min(sizes)


def _size(ds: xr.Dataset, ensemble_size: int | None, largest: bool = False) -> int:
    if ensemble_size is None:
        return default_ensemble_size(ds, largest)
    sizes = [int(s) for s in ds["ensemble_size"].values]
    if int(ensemble_size) not in sizes:
        raise ValueError(f"no ensemble size {ensemble_size} in the Dataset; it has "
                         f"{', '.join(map(str, sizes))}")
    if int(ensemble_size) not in _analysed_sizes(ds):
        raise ValueError(f"no run of ensemble size {ensemble_size} was analysed (all were left "
                         "out); choose another size or window")
    return int(ensemble_size)


def _cells(ds: xr.Dataset) -> tuple[str, str]:
    """The grid's dimensions (vertical, horizontal), from ``q_surface``."""
    vertical, horizontal = (d for d in ds["q_surface"].dims if d != "ensemble_size")
    return str(vertical), str(horizontal)


def _label(ds: xr.Dataset, name: str) -> str:
    units = ds[name].attrs.get("units", "")
    return f"{name} ({units})" if units else name


def _runs_of(ds: xr.Dataset, size: int) -> int:
    return int(ds["runs_analyzed"].sel(ensemble_size=size)) if "runs_analyzed" in ds else 0


def _context(ds: xr.Dataset, size: int) -> str:
    """``N_e = 3, mean of 2 runs, window all``: what a title says about the data."""
    runs = _runs_of(ds, size)
    window = ds.attrs.get("window", "?")
    return f"N_e = {size}, mean of {runs} run{'s' if runs != 1 else ''}, window {window}"


def action_name(value: float) -> str:
    """An action as the figures name it, by its value: ``-1``, ``0``, ``+1``, ``+0.5``."""
    value = float(value)
    text = f"{int(value):+d}" if value.is_integer() else f"{value:+g}"
    return "0" if text in ("+0", "-0") else text


def q_difference_name(ds: xr.Dataset) -> str:
    """``Q(a=-1) - Q(a=+1)``: the analysis's first minus its last action (``q_difference``)."""
    actions = ds["action"].values
    return f"Q(a={action_name(actions[0])}) - Q(a={action_name(actions[-1])})"


def _title(number: str, text: str, numbered: bool) -> str:
    """``Fig. 6a: text`` with the paper's number, else ``Text``."""
    return f"Fig. {number}: {text}" if numbered else text[:1].upper() + text[1:]


def _heatmap(ds: xr.Dataset, values: xr.DataArray, ax: Axes, *, cmap: str,
             norm: Normalize | None = None, colorbar: bool = True, cbar_label: str = "",
             title: str = "", **kwargs):
    vertical, horizontal = _cells(ds)
    values = values.transpose(vertical, horizontal)
    mesh = ax.pcolormesh(ds[horizontal].values, ds[vertical].values, values.values,
                         shading="nearest", cmap=cmap, norm=norm, **kwargs)
    ax.set_xlabel(_label(ds, horizontal))
    ax.set_ylabel(_label(ds, vertical))
    if title:
        ax.set_title(title, fontsize="medium")
    if colorbar:
        ax.figure.colorbar(mesh, ax=ax, label=cbar_label)
    return mesh


def _finite_max(values: np.ndarray, default: float) -> float:
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    return float(finite.max()) if finite.size else default


# --- Figure 6 ---------------------------------------------------------------------------------


def plot_q_surface(ds: xr.Dataset, ensemble_size: int | None = None, ax: Axes | None = None,
                   cmap: str = "viridis", colorbar: bool = True, *,
                   numbered: bool = True) -> Axes:
    """Figure 6a: the Q surface max_a Q(s, a) over the grid at the window's last update.

    ``q_surface``: per run the max over actions of the member-mean Q, then the mean over reruns.
    ``ensemble_size`` defaults to 1 (else the smallest analysed size).
    """
    size = _size(ds, ensemble_size)
    ax = axes_or_new(ax)
    _heatmap(ds, ds["q_surface"].sel(ensemble_size=size), ax, cmap=cmap, colorbar=colorbar,
             cbar_label="max_a Q(s, a)",
             title=_title("6a", "Q surface max_a Q, final update\n"
                          f"{_context(ds, size)}", numbered))
    return ax


def plot_q_per_action(ds: xr.Dataset, ensemble_size: int | None = None,
                      axes: Sequence[Axes] | None = None, cmap: str = "viridis",
                      colorbar: bool = True, contours: int = 8, *,
                      numbered: bool = True) -> np.ndarray:
    """Figure 6b: Q(s, a) per action at the window's last update, one panel per action.

    The panels share one colour scale (the paper's point: the actions' surfaces are only
    slightly shifted), with ``contours`` contour lines of that scale. Returns the axes array.
    ``axes``: one Axes per action, or ``None`` for a new row of panels.
    """
    size = _size(ds, ensemble_size)
    q = ds["q_final"].sel(ensemble_size=size)
    actions = q["action"].values
    if axes is None:
        import matplotlib.pyplot as plt

        _, axes = plt.subplots(1, len(actions), figsize=(4.2 * len(actions) + 1.2, 4.2),
                               sharex=True, sharey=True, layout="constrained", squeeze=False)
        axes = axes[0]
    axes = np.asarray(axes, dtype=object).ravel()
    if axes.size != len(actions):
        raise ValueError(f"give one Axes per action ({len(actions)}), got {axes.size}")
    finite = q.values[np.isfinite(q.values)]
    norm = Normalize(float(finite.min()), float(finite.max())) if finite.size else None
    vertical, horizontal = _cells(ds)
    mesh = None
    for ax, action in zip(axes, actions):
        surface = q.sel(action=action)
        mesh = _heatmap(ds, surface, ax, cmap=cmap, norm=norm, colorbar=False,
                        title=f"a = {action_name(action)}")
        if contours and norm is not None and norm.vmax > norm.vmin:
            ax.contour(ds[horizontal].values, ds[vertical].values,
                       surface.transpose(vertical, horizontal).values,
                       levels=np.linspace(norm.vmin, norm.vmax, contours + 2)[1:-1],
                       colors="white", linewidths=0.6, linestyles="solid", alpha=0.7)
    figure = axes[0].figure
    figure.suptitle(_title("6b", "Q(s, a) per action, final update; "
                           f"{_context(ds, size)}", numbered),
                    fontsize="medium")
    if colorbar and mesh is not None:
        figure.colorbar(mesh, ax=list(axes), label="Q(s, a)")
    return axes


def plot_q_difference(ds: xr.Dataset, ensemble_size: int | None = None, ax: Axes | None = None,
                      cmap: str = "RdBu_r", colorbar: bool = True, *,
                      numbered: bool = True) -> Axes:
    """Figure 6c: Q(s, a=-1) - Q(s, a=+1) at the window's last update (first minus last action,
    named by the run's action values: :func:`q_difference_name`).

    A diverging colour map centred at 0 (symmetric limits): red where the first action is
    valued more (the swing-up's push left), blue where the last one is.
    """
    size = _size(ds, ensemble_size)
    ax = axes_or_new(ax)
    values = ds["q_difference"].sel(ensemble_size=size)
    limit = _finite_max(np.abs(values.values), 1.0) or 1.0
    name = q_difference_name(ds)
    _heatmap(ds, values, ax, cmap=cmap, norm=Normalize(-limit, limit), colorbar=colorbar,
             cbar_label=name,
             title=_title("6c", f"{name}, final update\n{_context(ds, size)}", numbered))
    return ax


def decision_changes_limit(ds: xr.Dataset, *ensemble_sizes: int) -> float:
    """One upper colour limit for the decision changes of several sizes (Figures 6d and 7b)."""
    sizes = ensemble_sizes or tuple(_analysed_sizes(ds))
    values = ds["decision_changes"].sel(ensemble_size=list(sizes)).values
    return max(_finite_max(values, 1.0), 1.0)


def plot_decision_changes(ds: xr.Dataset, ensemble_size: int | None = None,
                          ax: Axes | None = None, vmax: float | None = None,
                          cmap: str = "inferno", colorbar: bool = True,
                          figure: str | None = None, *, numbered: bool = True) -> Axes:
    """Figure 6d (N_e = 1) and Figure 7b (N_e = 20): mean decision-change count per cell.

    How many consecutive update pairs of each run's window changed the ensemble decision
    argmax at the cell, averaged over reruns. Give both figures one ``vmax`` (for instance
    :func:`decision_changes_limit`) so that their colours compare, as in the paper.
    ``ensemble_size`` defaults to 1 (else the smallest analysed size). ``figure``: the title's
    figure name (default ``6d`` for N_e = 1, else ``7b``).
    """
    size = _size(ds, ensemble_size)
    ax = axes_or_new(ax)
    values = ds["decision_changes"].sel(ensemble_size=size)
    top = vmax if vmax is not None else max(_finite_max(values.values, 1.0), 1.0)
    figure = figure or ("6d" if size == 1 else "7b")
    updates = _window_updates(ds, size)
    _heatmap(ds, values, ax, cmap=cmap, norm=Normalize(0.0, top), colorbar=colorbar,
             cbar_label=f"decision changes (mean over runs; {updates})",
             title=_title(figure, "decision changes per cell\n"
                          f"{_context(ds, size)}", numbered))
    return ax


def _window_updates(ds: xr.Dataset, size: int) -> str:
    """``of 6 update pairs`` (or a range) for the runs of one size."""
    if "run_window_updates" not in ds:
        return "update pairs in the window"
    mine = ds["run_window_updates"].values[ds["run_ensemble_size"].values == size] - 1
    if mine.size == 0:
        return "update pairs in the window"
    low, high = int(mine.min()), int(mine.max())
    return f"of {low} update pairs" if low == high else f"of {low}-{high} update pairs"


# --- Figure 7 ---------------------------------------------------------------------------------


def plot_majority_size(ds: xr.Dataset, ensemble_size: int | None = None,
                       ax: Axes | None = None, fraction: bool = False, cmap: str = "viridis",
                       colorbar: bool = True, *, numbered: bool = True) -> Axes:
    """Figure 7a: mean majority size (members agreeing with the ensemble's decision).

    Mean over the window's updates, then over reruns, on a colour scale 0..N_e (``fraction``:
    divided by N_e, 0..1). ``ensemble_size`` defaults to the largest analysed size.
    """
    size = _size(ds, ensemble_size, largest=True)
    ax = axes_or_new(ax)
    values = ds["majority_size"].sel(ensemble_size=size)
    if fraction:
        values = values / size
    top = 1.0 if fraction else float(size)
    label = (f"fraction of the {size} members agreeing" if fraction
             else f"members agreeing with the decision (of {size})")
    _heatmap(ds, values, ax, cmap=cmap, norm=Normalize(0.0, top), colorbar=colorbar,
             cbar_label=label,
             title=_title("7a", f"majority size\n{_context(ds, size)}", numbered))
    return ax


# --- churn ------------------------------------------------------------------------------------


def plot_churn(ds: xr.Dataset, ax: Axes | None = None, log: bool | str = False,
               smooth: int = 1, band: tuple[float, float] = (25, 75)) -> Axes:
    """Policy churn on the grid per window update, for every ensemble size (Schaul et al. 2022).

    Not a figure of the paper: the per-update view of its Figures 6d/7b. For each size, the mean
    over runs of ``run_churn`` (the fraction of cells whose decision changed since the previous
    update) against the update pair's index in the window, with a band between the ``band``
    percentiles over runs. ``smooth``: a rolling mean over that many updates first. ``log``:
    a logarithmic y axis (``"auto"``: when no mean is 0 and they span over a decade).
    """
    ax = axes_or_new(ax, (7.0, 4.2))
    churn = ds["run_churn"]
    x = ds["window_update"].values
    run_sizes = ds["run_ensemble_size"].values
    means: list[np.ndarray] = []
    for size in _analysed_sizes(ds):
        values = rolling_mean(churn.values[run_sizes == size], smooth)
        with warnings.catch_warnings():  # updates past every run's window are all NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(values, axis=0)
            low, high = np.nanpercentile(values, band, axis=0)
        runs = values.shape[0]
        line, = ax.plot(x, mean, lw=1.2,
                        label=f"N_e = {size} ({runs} run{'s' if runs != 1 else ''})")
        if runs > 1:
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, lw=0)
        means.append(mean[np.isfinite(mean)])
    if log == "auto":  # a log axis would hide the updates that changed nothing
        pooled = np.concatenate(means) if means else np.array([])
        log = bool(pooled.size and pooled.min() > 0 and pooled.max() > 10 * pooled.min())
    if log:
        ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel("update in the window (index of the update pair)")
    ax.set_ylabel("policy churn (fraction of grid cells changed)")
    spread = f"band: {band[0]:g}-{band[1]:g}th percentiles over runs"
    smoothing = f", rolling mean over {smooth} updates" if smooth > 1 else ""
    ax.set_title(f"Policy churn per update, window {ds.attrs.get('window', '?')}\n"
                 f"mean over runs; {spread}{smoothing}", fontsize="medium")
    ax.legend(fontsize="small")
    ax.grid(True, alpha=0.3)
    return ax
