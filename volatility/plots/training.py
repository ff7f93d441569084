"""The paper's Figures 1 and 2 (and a forgetting chart), drawn from evaluation records alone.

Runs of the pixel task (``swingup-pixels``) give the paper's Figures 3 (the learning curves)
and 4b (the solved fraction) with the same functions, titled with the task
(:data:`PAPER_FIGURES`, :func:`figure_numbers`); runs of several tasks are refused (their
returns share no curve). The paper's figure numbers are only on the paper's tasks
(:func:`paper_task`): a user's or an SB3 run on an environment of its own (task ``gym-discrete``,
``gym``, ...) gets the same figures titled by what they show alone (``numbered``).

The numbers come from :mod:`volatility.stats.curves`; ``runs`` is what its functions take (a
folder of runs, a :class:`volatility.data.runs.RunCollection`, Runs, or the Dataset of
:func:`~volatility.stats.curves.evaluation_curves`: read once, plot many times)::

    from volatility.plots import training as tp
    from volatility.stats import curves as tc

    curves = tc.evaluation_curves("runs/repro")   # (run, step): every evaluation return
    tp.plot_learning_curves(curves)               # Figure 1a
    tp.plot_solved_fraction(curves)               # Figure 1b
    tp.plot_runs(curves, ensemble_size=1)         # Figure 2, four runs drawn with default_rng(2019)
    tp.plot_forgetting(tc.forgetting_summary(curves))

Each ensemble size has one colour in every figure (:func:`size_colors`). Plot functions take an
optional ``ax`` and return the axes; nothing here calls ``pyplot.show``, and with ``ax`` given no
pyplot state is touched.
"""

from __future__ import annotations

import colorsys
from collections.abc import Iterable
from typing import Any

import numpy as np
import xarray as xr
from matplotlib.axes import Axes

from volatility.plots.axes import axes_or_new
from volatility.stats.curves import (
    checked_size,
    choose_runs,
    curves_task,
    evaluation_curves,
    figure2_sizes,
    forgetting_summary,
    learning_curves,
    solved_fraction,
    task_title,
)
from volatility.stats.summary import PAPER_ENVS, PAPER_TASKS, paper_task

__all__ = [
    "plot_learning_curves",
    "plot_solved_fraction",
    "plot_runs",
    "plot_forgetting",
    "size_colors",
    "draw_learning_curves",
    "draw_solved",
    "figure_numbers",
    "paper_task",
    "COLORMAP",
    "PAPER_FIGURES",
    "PAPER_TASKS",
    "PAPER_ENVS",
]

COLORMAP = "turbo"
"""The colour map of ensemble sizes: sizes are spread evenly over it in order (blue for the
smallest, red for the largest), light colours darkened to read on white."""
PAPER_FIGURES = {
    "": {"learning": "1a", "solved": "1b", "runs": "2"},
    "swingup-pixels": {"learning": "3", "solved": "4b", "runs": None},
}
"""The paper's figure numbers of the learning curves, the solved fraction and the runs drawn,
by task id (``""``: every task not listed, as the low-dimensional swing-up). ``None``: the
paper has no such figure for the task. A listed task is also named in the titles."""

_COLOR_RANGE = (0.05, 0.9)  # turbo's ends are near black and dark red
_MAX_LIGHTNESS = 0.42


def figure_numbers(task: str) -> dict[str, str | None]:
    """:data:`PAPER_FIGURES` of task id ``task``: ``{"learning", "solved", "runs"}`` -> the
    paper's figure number (``"1a"``, ``"3"``, ...), or ``None`` where the paper has none."""
    return dict(PAPER_FIGURES.get(task, PAPER_FIGURES[""]))


def _heading(curves: xr.Dataset, role: str, numbered: bool | None = None) -> str:
    """``"Fig. 1a: "`` for the low-dimensional swing-up (as before), ``"Fig. 3: cart-pole
    swing-up from pixels\n"`` for a task :data:`PAPER_FIGURES` lists (the task's name alone
    where the paper has no such figure); ``""`` where ``numbered`` is false (default: whether
    the runs' task is one of :data:`PAPER_TASKS`)."""
    task = curves_task(curves)
    if not (task in PAPER_TASKS if numbered is None else numbered):
        return ""
    number = figure_numbers(task)[role]
    if task in PAPER_FIGURES and task:
        return (f"Fig. {number}: " if number else "") + f"{task_title(task)}\n"
    return f"Fig. {number}: " if number else ""


# --- plots --------------------------------------------------------------------------------------


def size_colors(sizes: Iterable[int]) -> dict[int, tuple]:
    """One colour per ensemble size, spread evenly over :data:`COLORMAP` in size order."""
    from matplotlib import colormaps

    sizes = sorted({int(s) for s in sizes})
    cmap = colormaps[COLORMAP]
    low, high = _COLOR_RANGE
    spots = np.linspace(low, high, len(sizes)) if len(sizes) > 1 else [low]
    out = {}
    for size, x in zip(sizes, spots):
        r, g, b, _ = cmap(float(x))
        hue, light, sat = colorsys.rgb_to_hls(r, g, b)
        # turbo's greens and yellows are too light for thin lines on white: darken them
        out[size] = (*colorsys.hls_to_rgb(hue, min(light, _MAX_LIGHTNESS), sat), 1.0)
    return out


def _thresholds(curves: xr.Dataset, ax: Axes, half: bool = False) -> None:
    """Dashed lines at the solved thresholds (and, ``half``, dotted ones at half of them)."""
    values = np.unique(curves["solved_threshold"].values)
    for value in values[np.isfinite(values)]:
        ax.axhline(value, color="0.3", ls="--", lw=1, zorder=1,
                   label=f"solved threshold ({value:g})")
        if half:
            ax.axhline(value / 2, color="0.5", ls=":", lw=1, zorder=1,
                       label=f"forgetting below {value / 2:g}")


def _runs_text(n: int) -> str:
    return f"{n} run{'s' if n != 1 else ''}"


def draw_learning_curves(ax: Axes | None, curves: Any, stats: Any, dim: str, heading: str,
                         ci: float, smooth: int) -> Axes:
    """Figures 1a, 3 and 4a on ``ax`` (default new axes): per ensemble size of ``stats``
    (``mean``, ``low``, ``high``, ``runs`` over ``ensemble_size`` and ``dim``, ``step`` or
    ``episode``) the mean line and its band, where finite, labelled with the number of runs;
    the solved thresholds of ``curves`` dashed; ``heading`` begins the title."""
    ax = axes_or_new(ax, (7.0, 4.5))
    x = stats[dim].values
    colors = size_colors(stats["ensemble_size"].values)
    for size in stats["ensemble_size"].values:
        row = stats.sel(ensemble_size=size)
        has = np.isfinite(row["mean"].values)
        color = colors[int(size)]
        ax.fill_between(x[has], row["low"].values[has], row["high"].values[has],
                        color=color, alpha=0.18, lw=0)
        ax.plot(x[has], row["mean"].values[has], color=color, lw=1.1,
                label=f"N_e = {int(size)} ({_runs_text(int(row['runs']))})")
    _thresholds(curves, ax)
    ax.set_xlabel(f"training {dim}s")
    ax.set_ylabel("evaluation return")
    ax.set_xlim(0, max(x.max(), 1))
    smoothing = f"\nrolling mean over {smooth} evaluations per run" if smooth > 1 else ""
    ax.set_title(f"{heading}mean evaluation return over runs, {100 * ci:g}% bootstrap "
                 f"band{smoothing}", fontsize="medium")
    ax.legend(fontsize="small", loc="lower right")
    ax.grid(True, alpha=0.3)
    return ax


def plot_learning_curves(runs: Any, ax: Axes | None = None, ci: float = 0.95,
                         n_boot: int = 1000, seed: int = 0, smooth: int = 1, *,
                         numbered: bool | None = None) -> Axes:
    """Figure 1a: mean evaluation return against training steps per ensemble size.

    With the percentile bootstrap band of :func:`learning_curves` (``ci``, ``n_boot``,
    ``seed``, ``smooth``: a rolling mean over that many evaluations per run first) and the
    solved threshold dashed. ``numbered``: the paper's figure number in the title (default:
    on the paper's tasks, :func:`paper_task`).
    """
    curves = evaluation_curves(runs)
    stats = learning_curves(curves, ci, n_boot, seed, smooth)
    return draw_learning_curves(ax, curves, stats, "step",
                                _heading(curves, "learning", numbered), ci, smooth)


def draw_solved(ax: Axes | None, fraction: Any, curves: Any, dim: str, heading: str) -> Axes:
    """Figures 1b and 4b on ``ax`` (default new axes): per ensemble size, the fraction of runs
    solved by each ``dim`` value (``step`` or ``episode``) as a step line from 0, later sizes
    drawn thinner, so lines that coincide (at 1, say) all stay visible; ``heading`` begins the
    title."""
    ax = axes_or_new(ax, (7.0, 4.5))
    colors = size_colors(fraction["ensemble_size"].values)
    x = np.concatenate([[0], fraction[dim].values])
    n_sizes = fraction.sizes["ensemble_size"]
    for k, size in enumerate(fraction["ensemble_size"].values):
        n = int((curves["ensemble_size"].values == size).sum())
        values = np.concatenate([[0.0], fraction.sel(ensemble_size=size).values])
        ax.plot(x, values, drawstyle="steps-post", color=colors[int(size)],
                lw=1.2 + 1.6 * (n_sizes - 1 - k) / max(n_sizes - 1, 1),
                label=f"N_e = {int(size)} ({_runs_text(n)})")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(0, max(x.max(), 1))
    ax.set_xlabel(f"training {dim}s")
    ax.set_ylabel("fraction of runs solved")
    threshold = curves.attrs.get("solved_threshold")
    what = f"{threshold:g}" if threshold is not None else "the threshold"
    ax.set_title(f"{heading}fraction of runs solved (an evaluation return >= {what}) by each "
                 f"{dim}", fontsize="medium")
    ax.legend(fontsize="small", loc="lower right")
    ax.grid(True, alpha=0.3)
    return ax


def plot_solved_fraction(runs: Any, ax: Axes | None = None, *,
                         numbered: bool | None = None) -> Axes:
    """Figure 1b: the fraction of runs that have solved against training steps, per size
    (``numbered`` as :func:`plot_learning_curves`')."""
    curves = evaluation_curves(runs)
    return draw_solved(ax, solved_fraction(curves), curves, "step",
                       _heading(curves, "solved", numbered))


def plot_runs(runs: Any, ensemble_size: int | None = None, n: int = 4, seed: int = 2019,
              ax: Axes | None = None, *, numbered: bool | None = None) -> Axes:
    """Figure 2: the evaluation returns of ``n`` runs of one size drawn by :func:`choose_runs`.

    One line per run, labelled by seed; the threshold dashed, half of it dotted (below it, a
    post-solve evaluation is a forgetting event). ``ensemble_size`` defaults to 1, else the
    smallest size. The axes get ``chosen_runs`` (names) and ``chosen_seeds`` (ints).
    ``numbered`` as :func:`plot_learning_curves`'.
    """
    from matplotlib import colormaps

    curves = evaluation_curves(runs)
    size = figure2_sizes(curves)[0] if ensemble_size is None else checked_size(curves,
                                                                             ensemble_size)
    names = choose_runs(curves, size, n, seed)
    total = int((curves["ensemble_size"].values == size).sum())
    chosen = curves.sel(run=names)
    ax = axes_or_new(ax, (7.0, 4.5))
    steps = chosen["step"].values
    palette = colormaps["tab10"]
    for i, name in enumerate(names):
        values = chosen["return"].sel(run=name).values
        has = np.isfinite(values)
        ax.plot(steps[has], values[has], lw=0.9, color=palette(i % 10), alpha=0.9,
                label=f"seed {int(chosen['seed'].sel(run=name))}")
    _thresholds(curves, ax, half=True)
    ax.set_xlabel("training steps")
    ax.set_ylabel("evaluation return")
    ax.set_xlim(0, curves["step"].values.max())
    ax.set_title(f"{_heading(curves, 'runs', numbered)}N_e = {size}, {len(names)} of "
                 f"{_runs_text(total)} drawn with default_rng({seed})", fontsize="medium")
    # below the axes: inside, it would hide the dips that Figure 2 is about
    ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=3,
              frameon=False)
    ax.grid(True, alpha=0.3)
    ax.chosen_runs = names
    ax.chosen_seeds = [int(s) for s in chosen["seed"].values]
    return ax


def plot_forgetting(runs: Any, ax: Axes | None = None) -> Axes:
    """Bars: per ensemble size, the fraction of post-solve evaluations below half the threshold.

    Each bar is labelled with its counts (forgetting events / post-solve evaluations); a size
    none of whose runs solved has no bar and says so. ``runs`` may also be the Dataset of
    :func:`forgetting_summary`.
    """
    is_summary = isinstance(runs, xr.Dataset) and "forgetting_fraction" in runs
    summary = runs if is_summary else forgetting_summary(runs)
    sizes = [int(s) for s in summary["ensemble_size"].values]
    colors = size_colors(sizes)
    ax = axes_or_new(ax, (6.4, 4.2))
    x = np.arange(len(sizes))
    fractions = summary["forgetting_fraction"].values
    ax.bar(x, np.nan_to_num(fractions), color=[colors[s] for s in sizes], width=0.65)
    top = float(np.nanmax(fractions)) if np.isfinite(fractions).any() else 0.0
    top = top if top > 0 else 0.1
    for xi, size, fraction in zip(x, sizes, fractions):
        row = summary.sel(ensemble_size=size)
        if np.isfinite(fraction):
            text = (f"{100 * fraction:.1f}%\n{int(row['forgetting_evaluations'])}/"
                    f"{int(row['post_solve_evaluations'])}")
        else:
            text = "never solved" if int(row["runs_solved"]) == 0 else "no evals\nafter solving"
            fraction = 0.0
        ax.text(xi, fraction + 0.02 * top, text, ha="center", va="bottom", fontsize="small")
    ax.set_xticks(x, [str(s) for s in sizes])
    ax.set_ylim(0, top * 1.25)
    ax.set_xlabel("ensemble size N_e")
    threshold = summary.attrs.get("solved_threshold")
    below = f"below {threshold / 2:g}" if threshold is not None else "below half the threshold"
    ax.set_ylabel(f"post-solve evaluations {below} (share)")
    from matplotlib.ticker import PercentFormatter

    ax.yaxis.set_major_formatter(PercentFormatter(1.0, decimals=None))
    task = summary.attrs.get("task", "")
    named = f" ({task_title(task)})" if task in PAPER_FIGURES and task else ""
    ax.set_title(f"Catastrophic forgetting{named}: post-solve evaluations below half the "
                 "threshold\n(forgetting events / evaluations after the first solve, all runs)",
                 fontsize="medium")
    ax.grid(True, axis="y", alpha=0.3)
    return ax
