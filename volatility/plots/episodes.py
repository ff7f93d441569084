"""The paper's Figures 4 and 5 (returns, solving and rewards per training episode: DDPG with a
crowd of critics on the bipedal walker, or any run whose evaluations hold episodes' rewards).

The numbers come from :mod:`volatility.stats.episodes`; ``runs`` is what its functions take (a
folder of runs, a RunCollection, Runs, or the Dataset of
:func:`~volatility.stats.episodes.episode_curves`: read once, plot many times)::

    from volatility.plots import episodes as pe
    from volatility.stats import episodes as te

    curves = te.episode_curves("runs/biped")       # solutions after episode 1000
    pe.plot_episode_returns(curves)                # Figure 4a
    pe.plot_episode_solved(curves)                 # Figure 4b
    pe.plot_reward_histograms(curves)              # Figure 5: one panel per ensemble size

Each ensemble size has the colour :func:`volatility.plots.training.size_colors` gives it in
every figure. Plot functions take optional axes and return them; with axes given no pyplot
state is touched.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import xarray as xr
from matplotlib.axes import Axes

from volatility.plots.training import draw_learning_curves, draw_solved, paper_task, size_colors
from volatility.stats.episodes import (
    BINS,
    CHOICE_SEED,
    SOLUTIONS_DRAWN,
    env_title,
    episode_curves,
    episode_learning_curves,
    episode_solved_fraction,
    reward_histograms,
)

__all__ = ["plot_episode_returns", "plot_episode_solved", "plot_reward_histograms",
           "reward_panel_title"]


def _heading(curves: xr.Dataset, number: str, numbered: bool | None = None) -> str:
    """``Fig. 4a: bipedal walker (BipedalWalker-v3)\n``; without the number where
    ``numbered`` is false (default: on the paper's walker only, :func:`paper_task`)."""
    title = env_title(curves)
    if numbered is None:
        numbered = paper_task("gym", curves.attrs.get("env_id"))
    if not numbered:
        return f"{title}\n" if title else ""
    return f"Fig. {number}: {title}\n" if title else f"Fig. {number}: "


def plot_episode_returns(runs: Any, ax: Axes | None = None, ci: float = 0.95,
                         n_boot: int = 1000, seed: int = 0, smooth: int = 1, *,
                         numbered: bool | None = None) -> Axes:
    """Figure 4a: the mean evaluation return over runs against training episodes, per
    ensemble size, with the percentile bootstrap band of
    :func:`~volatility.stats.episodes.episode_learning_curves` and the solved threshold dashed.
    ``numbered``: the paper's figure number in the title (default: on its walker only)."""
    curves = episode_curves(runs)
    stats = episode_learning_curves(curves, ci, n_boot, seed, smooth)
    return draw_learning_curves(ax, curves, stats, "episode",
                                _heading(curves, "4a", numbered), ci, smooth)


def plot_episode_solved(runs: Any, ax: Axes | None = None, *,
                        numbered: bool | None = None) -> Axes:
    """Figure 4b: the fraction of runs that have solved (an evaluation ``solved``: return >=
    the threshold) by each training episode, per ensemble size (``numbered`` as
    :func:`plot_episode_returns`')."""
    curves = episode_curves(runs)
    return draw_solved(ax, episode_solved_fraction(curves), curves, "episode",
                       _heading(curves, "4b", numbered))


def reward_panel_title(histograms: xr.Dataset, size: int) -> str:
    """Figure 5's panel title of ensemble size ``size``: how many solutions it shows (of how
    many after the episode threshold), or that there are none."""
    row = histograms.sel(ensemble_size=size)
    after = int(histograms.attrs["solutions_after"])
    available, drawn = int(row["available"]), int(row["drawn"])
    n = int(histograms.attrs["n"])
    head = f"N_e = {size}"
    if drawn == 0:
        return f"{head}: no solution after episode {after}"
    if available > n:
        what = f"{drawn} of {available} solutions after episode {after}"
    elif available == n:
        what = f"all {available} solutions after episode {after}"
    else:
        plural = "s" if available != 1 else ""
        what = f"only {available} solution{plural} after episode {after} (fewer than {n})"
    return (f"{head}: {what}\n{int(row['steps'])} steps, mean reward per step "
            f"{float(row['mean_reward']):.3f}")


def plot_reward_histograms(runs: Any, axes: Sequence[Axes] | None = None,
                           n: int = SOLUTIONS_DRAWN, seed: int = CHOICE_SEED,
                           bins: int = BINS) -> list[Axes]:
    """Figure 5: per ensemble size (one panel each, sizes ascending), the histogram of the
    reward per step over every step of ``n`` solutions drawn with ``default_rng(seed)``
    (:func:`~volatility.stats.episodes.reward_histograms`): the share of the steps in each bin,
    on one set of bins; the mean reward per step dashed. A size without solutions says so.
    ``runs`` may also be the Dataset of ``reward_histograms``. ``axes``: one per size (default:
    a new row). The first axes get ``histograms`` (that Dataset).
    """
    hist = runs if isinstance(runs, xr.Dataset) and "chosen_run" in runs else \
        reward_histograms(runs, n, seed, bins)
    sizes = [int(s) for s in hist["ensemble_size"].values]
    if axes is None:
        import matplotlib.pyplot as plt

        _, grid = plt.subplots(1, len(sizes), figsize=(3.6 * len(sizes) + 0.8, 3.8),
                               sharex=True, sharey=True, squeeze=False, layout="constrained")
        axes = list(grid[0])
    axes = list(axes)
    if len(axes) != len(sizes):
        raise ValueError(f"Figure 5 has {len(sizes)} panels (N_e = "
                         f"{', '.join(map(str, sizes))}); {len(axes)} axes were given")
    colors = size_colors(sizes)
    edges = hist["edge"].values
    for ax, size in zip(axes, sizes):
        row = hist.sel(ensemble_size=size)
        if int(row["drawn"]):
            ax.stairs(row["fraction"].values, edges, fill=True, color=colors[size], alpha=0.85)
            ax.axvline(float(row["mean_reward"]), color="0.2", ls="--", lw=1,
                       label="mean per step")
            ax.legend(fontsize="x-small", loc="upper left")
        else:
            ax.text(0.5, 0.5, f"no solution after\nepisode {hist.attrs['solutions_after']}",
                    transform=ax.transAxes, ha="center", va="center", color="0.35")
        ax.set_title(reward_panel_title(hist, size), fontsize="small")
        ax.set_xlabel("reward per step")
        ax.set_xlim(edges[0], edges[-1])
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("share of the steps")
    axes[0].histograms = hist
    return axes
