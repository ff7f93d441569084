"""The numbers of the paper's Figures 1 and 2 (and of a forgetting table), from evaluations.

Everything here reads ``evaluation.jsonl`` through
:func:`volatility.data.records.evaluation_dataset` (or ``Run.evaluations``), never the
checkpoints, so runs whose ``checkpoints.zarr`` was deleted still count. ``runs`` may be a
folder of runs (or one run directory), a :class:`volatility.data.runs.RunCollection`, an
iterable of :class:`volatility.data.runs.Run`, or the Dataset of :func:`evaluation_curves`
(read once, use many times)::

    from volatility.stats import curves as tc

    curves = tc.evaluation_curves("runs/repro")   # (run, step): every evaluation return
    tc.learning_curves(curves)                    # Figure 1a's mean and bootstrap band
    tc.solved_fraction(curves)                    # Figure 1b
    tc.choose_runs(curves, ensemble_size=1)       # Figure 2's runs, drawn with default_rng(2019)
    print(tc.format_forgetting(tc.forgetting_summary(curves)))

:mod:`volatility.plots.training` draws them.

Definitions (the same as :mod:`volatility.stats.summary`, whose
:func:`~volatility.stats.summary.summarize_run` computes them):

* a run *has solved by step S* when one of its evaluations at a training step <= S returned at
  least the run's threshold (``config.solved_threshold``); its *first-solve step* is the step of
  the first such evaluation (-1 here when it never solved);
* the *post-solve evaluations* are the evaluations after the first solving one;
* a *forgetting event* is a post-solve evaluation below half the threshold; the *forgetting
  fraction* of an ensemble size is its forgetting events over its post-solve evaluations.

Figure 1a is, per ensemble size, the mean over runs of the evaluation return at each training
step (over the runs with an evaluation at that step), with a percentile bootstrap band: runs
are resampled with replacement ``n_boot`` times (seeded), and the band spans the central
``ci`` of the resampled means. Figure 1b is the fraction of a size's runs that have solved by
each step. Figure 2 shows the evaluation returns of ``n`` runs of one size, drawn without
replacement by ``numpy.random.default_rng(seed).choice``.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.records import (
    RunError,
    evaluation_dataset,
    find_runs,
    location,
    read_meta,
)
from volatility.stats.summary import summarize_run

__all__ = [
    "evaluation_curves",
    "learning_curves",
    "solved_fraction",
    "choose_runs",
    "forgetting_summary",
    "format_forgetting",
    "figure2_sizes",
    "ensemble_sizes",
    "record_curves",
    "solved_by",
    "checked_size",
    "rolling_mean",
    "task_title",
    "curves_task",
    "TASK_TITLES",
]

TASK_TITLES = {"swingup": "cart-pole swing-up",
               "swingup-pixels": "cart-pole swing-up from pixels"}
"""What the figures call a task (by ``run.json`` task id); other ids are shown as they are."""


# --- reading ------------------------------------------------------------------------------------


def _is_curves(runs: Any) -> bool:
    return (isinstance(runs, xr.Dataset) and "return" in runs
            and tuple(runs["return"].dims) == ("run", "step"))


def _task_id(meta: dict) -> str:
    """``run.json``'s task id: format 1's string, format 2's ``task.id``."""
    task = meta.get("task")
    return str(task.get("id", "")) if isinstance(task, dict) else str(task or "")


def _evaluations(runs: Any, progress: bool,
                 skipped: list | None = None) -> list[tuple[xr.Dataset, str, str, str]]:
    """(evaluations, identifier, status, task id) per run, from a path or from Run objects;
    folders a path holds that could not be read go to ``skipped``."""
    if isinstance(runs, (str, Path)):
        root = location(runs)
        items = []
        paths = find_runs(root, skipped)
        for path in _progress(paths, progress):
            meta = read_meta(path)
            ident = str(path.relative_to(root)) if path != root else path.name
            items.append((evaluation_dataset(path, meta), ident, str(meta["status"]),
                          _task_id(meta)))
        return items
    if isinstance(runs, xr.Dataset):
        raise TypeError("a Dataset given as runs must be evaluation_curves' result (a 'return' "
                        "variable over (run, step))")
    try:
        given = list(runs)
    except TypeError:
        raise TypeError(f"runs must be a folder, a RunCollection or Runs, not "
                        f"{type(runs).__name__}") from None
    items = []
    for run in _progress(given, progress):
        if not hasattr(run, "evaluations"):
            raise TypeError(f"runs must be a folder, a RunCollection or Runs; got a "
                            f"{type(run).__name__} among them")
        status = str(getattr(run, "status", "complete"))
        items.append((run.evaluations, str(getattr(run, "path", run.name)), status,
                      str(getattr(run, "task", ""))))
    return items


def _progress(items: list, progress: bool):
    if not progress:
        return items
    from volatility.progress import progress_bar

    return progress_bar(items, desc="reading evaluations", unit="run", leave=False)


def evaluation_curves(runs: Any, progress: bool = False) -> xr.Dataset:
    """Every run's evaluation returns on one step axis, plus each run's solving and forgetting.

    Dims ``(run, step)``; ``step`` is the union of every run's evaluation steps, sorted.

    * ``return`` (run, step): the evaluation return; NaN where a run has no evaluation then;
    * per run: ``first_solve_step`` (-1 if never), ``solved_threshold``, ``evaluations``,
      ``post_solve_evaluations``, ``forgetting_events``, ``lowest_post_solve_return`` (NaN if
      it never solved or has no evaluation after solving) and ``last_step``;
    * ``run`` coordinates: ``run`` (the run directory's name; the path below the folder where
      names repeat), ``ensemble_size``, ``seed``, ``status`` and ``task`` (the task id);
    * attributes ``solved_threshold`` and ``task`` when every run has the same one.

    Runs are sorted by ensemble size, seed and name. A Dataset from this function given back
    as ``runs`` is returned as it is. ``progress``: a tqdm bar over the runs read.
    Raises :class:`RunError` when no run is found or no run has an evaluation yet.
    """
    if _is_curves(runs):
        return runs
    skipped: list = []  # a RunCollection reports its own (RunCollection.notes)
    items = _evaluations(runs, progress, skipped)
    if not items:
        raise RunError("no runs given: pass a folder of runs, a RunCollection or a list of Runs")
    names = [str(ev.attrs.get("run", ident)) for ev, ident, _, _ in items]
    if len(set(names)) != len(names):  # runs gathered from several folders may share names
        names = [ident for _, ident, _, _ in items]
    rows = []
    for (ev, _, status, task), name in zip(items, names):
        step = np.asarray(ev["step"].values, dtype=np.int64)
        ret = np.asarray(ev["return"].values, dtype=np.float64)
        keep = step >= 0  # a record without a step cannot be placed
        ev = ev.isel(evaluation=keep)
        step, ret = step[keep], ret[keep]
        summary = summarize_run(ev)
        threshold = float(ev.attrs["solved_threshold"])
        first_index = int(np.argmax(ret >= threshold)) if summary.first_solve_step is not None \
            else None
        after = ret[first_index + 1:] if first_index is not None else ret[:0]
        rows.append({
            "name": name, "status": status, "task": task, "step": step, "return": ret,
            "ensemble_size": int(ev.attrs["ensemble_size"]), "seed": int(ev.attrs["seed"]),
            "threshold": threshold,
            "first_solve_step": (-1 if summary.first_solve_step is None
                                 else summary.first_solve_step),
            "post_solve_evaluations": int(after.size),
            "forgetting_events": summary.forgetting_events,
            "lowest_post_solve_return": float(np.nanmin(after)) if after.size else math.nan,
            "last_step": int(step.max()) if step.size else -1,
        })
    data, coords, per_run = record_curves(rows, "step", "first_solve_step")
    ds = xr.Dataset(
        {**data, "post_solve_evaluations": per_run("post_solve_evaluations", np.int64),
         "forgetting_events": per_run("forgetting_events", np.int64),
         "lowest_post_solve_return": per_run("lowest_post_solve_return", np.float64),
         "last_step": per_run("last_step", np.int64)},
        coords={**coords, "task": ("run", np.array([r["task"] for r in rows], dtype=str))},
    )
    thresholds = data["solved_threshold"][1]
    if np.unique(thresholds).size == 1:
        ds.attrs["solved_threshold"] = float(thresholds[0])
    tasks = {r["task"] for r in rows}
    if len(tasks) == 1:
        ds.attrs["task"] = tasks.pop()
    if skipped:  # folders below the root that could not be read (JSON list of notes)
        ds.attrs["skipped"] = json.dumps([f"not read: {s}" for s in skipped])
    ds["return"].attrs["long_name"] = "evaluation return"
    ds["step"].attrs["long_name"] = "training steps"
    return ds


def record_curves(rows: list[dict], dim: str, first: str
                  ) -> tuple[dict, dict, Callable[[str, Any], tuple[str, np.ndarray]]]:
    """What every Dataset of evaluation curves shares, from ``rows`` (one dict per run: its
    ``name``, ``status``, ``ensemble_size``, ``seed``, ``threshold``, ``first`` (its first
    solve, -1: none) and the ``dim`` values of its evaluations with their ``return``), which
    are sorted by ensemble size, seed and name (in place): the variables ``return`` (run,
    ``dim``; NaN where a run has none, the last record winning where a value repeats),
    ``first_solve_<dim>``, ``solved_threshold`` and ``evaluations``; the coords ``run``,
    ``dim``, ``ensemble_size``, ``seed`` and ``status``; and ``per_run(key, dtype)``, a row
    key as a variable along ``run``. A RunError where no run has an evaluation yet."""
    rows.sort(key=lambda r: (r["ensemble_size"], r["seed"], r["name"]))
    axis = np.unique(np.concatenate([r[dim] for r in rows]))
    if axis.size == 0:
        raise RunError(f"none of the {len(rows)} runs has an evaluation record yet: wait for "
                       "their first flush, or point at runs that have trained")
    returns = np.full((len(rows), axis.size), np.nan)
    for i, r in enumerate(rows):  # the last record wins where a value repeats
        returns[i, np.searchsorted(axis, r[dim])] = r["return"]

    def per_run(key: str, dtype: Any) -> tuple[str, np.ndarray]:
        return ("run", np.array([r[key] for r in rows], dtype=dtype))

    data = {"return": (("run", dim), returns), f"first_solve_{dim}": per_run(first, np.int64),
            "solved_threshold": ("run", np.array([r["threshold"] for r in rows])),
            "evaluations": ("run", np.array([r[dim].size for r in rows], dtype=np.int64))}
    coords = {"run": [r["name"] for r in rows], dim: axis,
              "ensemble_size": per_run("ensemble_size", np.int64),
              "seed": per_run("seed", np.int64),
              "status": ("run", np.array([r["status"] for r in rows], dtype=str))}
    return data, coords, per_run


def task_title(task: str) -> str:
    """A task id as the figures name it (:data:`TASK_TITLES`; an unknown id as it is)."""
    return TASK_TITLES.get(task, task)


def curves_task(runs: Any) -> str:
    """The one task id of the runs (``""`` where run.json names none); ``ValueError`` when the
    runs belong to several tasks, whose returns share no curve."""
    curves = evaluation_curves(runs)
    if "task" not in curves.coords:  # a Dataset from an older version
        return ""
    tasks = sorted({str(t) for t in curves["task"].values})
    if len(tasks) > 1:
        raise ValueError(f"the runs belong to several tasks ({', '.join(tasks)}), whose returns "
                         "share no curve: plot each task's runs on their own (one folder each)")
    return tasks[0] if tasks else ""


# --- statistics ---------------------------------------------------------------------------------


def ensemble_sizes(curves: xr.Dataset) -> list[int]:
    """The ensemble sizes of the runs in ``curves``, sorted."""
    return sorted({int(s) for s in curves["ensemble_size"].values})


def _of_size(curves: xr.Dataset, size: int) -> xr.Dataset:
    return curves.isel(run=np.flatnonzero(curves["ensemble_size"].values == size))


def checked_size(curves: xr.Dataset, size: int) -> int:
    """``size`` as an int, if ``curves`` has runs of that ensemble size (else ValueError)."""
    sizes = ensemble_sizes(curves)
    if int(size) not in sizes:
        raise ValueError(f"no runs of ensemble size {size}: the runs have N_e = "
                         f"{', '.join(map(str, sizes))}; choose one of those")
    return int(size)


def figure2_sizes(runs: Any) -> list[int]:
    """Figure 2's ensemble sizes: 1 (else the smallest) and the largest (one if they agree)."""
    sizes = ensemble_sizes(evaluation_curves(runs))
    small = 1 if 1 in sizes else sizes[0]
    return [small] if sizes[-1] == small else [small, sizes[-1]]


def _bootstrap_means(values: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``[n_boot, step]``: means over resampled runs (rows of ``values``; NaN-aware).

    Each resample draws ``runs`` rows with replacement; it is applied to every step (a whole
    curve is resampled at once), through the counts of each run in it: a matrix product, so
    memory is ``n_boot x steps``, whatever the number of runs.
    """
    n = values.shape[0]
    picks = rng.integers(0, n, size=(n_boot, n))
    counts = np.bincount((picks + n * np.arange(n_boot)[:, None]).ravel(),
                         minlength=n_boot * n).reshape(n_boot, n).astype(np.float64)
    present = np.isfinite(values)
    sums = counts @ np.where(present, values, 0.0)
    weights = counts @ present.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(weights > 0, sums / np.maximum(weights, 1), np.nan)


def learning_curves(runs: Any, ci: float = 0.95, n_boot: int = 1000, seed: int = 0,
                    smooth: int = 1) -> xr.Dataset:
    """Figure 1a's numbers: per ensemble size and step, the mean return and its bootstrap band.

    Dims ``(ensemble_size, step)``: ``mean`` (over the runs with an evaluation at that step),
    ``low`` and ``high`` (the ``(1 - ci) / 2`` and ``(1 + ci) / 2`` percentiles of the means
    of ``n_boot`` resamples of the runs with replacement, from ``default_rng(seed)``),
    ``runs_at_step`` (runs with an evaluation there); ``runs`` (ensemble_size): runs of the size.
    One run gives a zero-width band; NaN where a size has no evaluation at the step.
    ``smooth``: first replace each run's returns by their trailing rolling mean over that many
    entries of the step axis (evaluations); 1, the default, is no smoothing.
    """
    if not 0 < ci < 1:
        raise ValueError(f"ci must lie strictly between 0 and 1 (e.g. 0.95), got {ci}")
    if n_boot < 1:
        raise ValueError(f"n_boot must be at least 1, got {n_boot}")
    if smooth < 1:
        raise ValueError(f"smooth must be at least 1 (1: no smoothing), got {smooth}")
    curves = evaluation_curves(runs)
    sizes = ensemble_sizes(curves)
    rng = np.random.default_rng(seed)
    shape = (len(sizes), curves.sizes["step"])
    mean, low, high = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
    at_step = np.zeros(shape, dtype=np.int64)
    n_runs = np.zeros(len(sizes), dtype=np.int64)
    quantiles = [100 * (1 - ci) / 2, 100 * (1 + ci) / 2]
    for k, size in enumerate(sizes):
        values = rolling_mean(_of_size(curves, size)["return"].values, smooth,
                              blank_missing=True)
        n_runs[k] = values.shape[0]
        present = np.isfinite(values)
        at_step[k] = present.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean[k] = np.where(at_step[k] > 0,
                               np.where(present, values, 0.0).sum(axis=0)
                               / np.maximum(at_step[k], 1), np.nan)
        boot = _bootstrap_means(values, n_boot, rng)
        with warnings.catch_warnings():  # steps no resample covers are all NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            percentile = np.nanpercentile if np.isnan(boot).any() else np.percentile
            low[k], high[k] = percentile(boot, quantiles, axis=0)
        low[k][at_step[k] == 0] = np.nan
        high[k][at_step[k] == 0] = np.nan
    dims = ("ensemble_size", "step")
    return xr.Dataset(
        {"mean": (dims, mean), "low": (dims, low), "high": (dims, high),
         "runs_at_step": (dims, at_step), "runs": ("ensemble_size", n_runs)},
        coords={"ensemble_size": sizes, "step": curves["step"].values},
        attrs={"ci": ci, "n_boot": n_boot, "seed": seed, "smooth": smooth,
               **({"solved_threshold": curves.attrs["solved_threshold"]}
                  if "solved_threshold" in curves.attrs else {})},
    )


def solved_fraction(runs: Any) -> xr.DataArray:
    """Figure 1b's numbers: (ensemble_size, step) fraction of a size's runs solved by the step.

    A run has solved by step S when its first-solve step is not -1 and is <= S.
    """
    return solved_by(evaluation_curves(runs), "step")


def solved_by(curves: xr.Dataset, dim: str) -> xr.DataArray:
    """(ensemble_size, ``dim``) the fraction of a size's runs of ``curves`` solved by each
    ``dim`` value: their ``first_solve_<dim>`` not -1 and <= it (Figures 1b and 4b)."""
    sizes = ensemble_sizes(curves)
    x = curves[dim].values
    out = np.zeros((len(sizes), x.size))
    for k, size in enumerate(sizes):
        first = _of_size(curves, size)[f"first_solve_{dim}"].values
        out[k] = ((first[:, None] >= 0) & (first[:, None] <= x[None, :])).mean(axis=0)
    return xr.DataArray(out, dims=("ensemble_size", dim), coords={"ensemble_size": sizes, dim: x},
                        name="solved_fraction", attrs={"long_name": "fraction of runs solved"})


def choose_runs(runs: Any, ensemble_size: int, n: int = 4, seed: int = 2019) -> list[str]:
    """Figure 2's runs: ``n`` runs of one size drawn without replacement, sorted by seed.

    The size's runs are sorted by seed (then name) and ``default_rng(seed).choice(len, n,
    replace=False)`` picks among them: the same folder and seed always give the same runs, and
    each size is drawn afresh from ``seed``. Fewer than ``n`` runs: all of them. Returns the
    runs' ``run`` names in :func:`evaluation_curves` (``curves.sel(run=names)`` selects them).
    """
    if n < 1:
        raise ValueError(f"n (runs to draw) must be at least 1, got {n}")
    curves = evaluation_curves(runs)
    mine = _of_size(curves, checked_size(curves, ensemble_size))
    order = sorted(range(mine.sizes["run"]),
                   key=lambda i: (int(mine["seed"].values[i]), str(mine["run"].values[i])))
    if len(order) <= n:
        picked = order
    else:
        picked = [order[i] for i in sorted(np.random.default_rng(seed).choice(len(order), n,
                                                                              replace=False))]
    return [str(mine["run"].values[i]) for i in picked]


def forgetting_summary(runs: Any) -> xr.Dataset:
    """Per ensemble size (dim ``ensemble_size``): solving and catastrophic forgetting.

    ``runs``; ``runs_solved``; ``median_first_solve_step`` (over the runs that solved; NaN if
    none did); ``runs_forgot`` (runs with a forgetting event); ``forgetting_evaluations`` (the
    forgetting events, every one counted); ``post_solve_evaluations``; ``forgetting_fraction``
    (their ratio; NaN without post-solve evaluations) and ``lowest_post_solve_return`` (over
    the size's runs). See the module docstring for the definitions.
    """
    curves = evaluation_curves(runs)
    sizes = ensemble_sizes(curves)
    cols: dict[str, list] = {k: [] for k in (
        "runs", "runs_solved", "median_first_solve_step", "runs_forgot",
        "forgetting_evaluations", "post_solve_evaluations", "forgetting_fraction",
        "lowest_post_solve_return")}
    for size in sizes:
        mine = _of_size(curves, size)
        first = mine["first_solve_step"].values
        events = mine["forgetting_events"].values
        post = int(mine["post_solve_evaluations"].values.sum())
        lowest = mine["lowest_post_solve_return"].values
        cols["runs"].append(mine.sizes["run"])
        cols["runs_solved"].append(int((first >= 0).sum()))
        cols["median_first_solve_step"].append(
            float(np.median(first[first >= 0])) if (first >= 0).any() else math.nan)
        cols["runs_forgot"].append(int((events > 0).sum()))
        cols["forgetting_evaluations"].append(int(events.sum()))
        cols["post_solve_evaluations"].append(post)
        cols["forgetting_fraction"].append(events.sum() / post if post else math.nan)
        cols["lowest_post_solve_return"].append(
            float(np.nanmin(lowest)) if np.isfinite(lowest).any() else math.nan)
    ints = {"runs", "runs_solved", "runs_forgot", "forgetting_evaluations",
            "post_solve_evaluations"}
    return xr.Dataset(
        {k: ("ensemble_size", np.array(v, dtype=np.int64 if k in ints else np.float64))
         for k, v in cols.items()},
        coords={"ensemble_size": sizes}, attrs=dict(curves.attrs),
    )


def format_forgetting(summary: xr.Dataset) -> str:
    """A Markdown table of :func:`forgetting_summary`'s result, one row per ensemble size."""
    head = ["N_e", "runs", "solved", "median first solve", "runs that forgot",
            "forgetting evals", "post-solve evals", "forgetting fraction",
            "lowest post-solve return"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    def number(x: float, text: str) -> str:
        return "-" if math.isnan(x) else text.format(x)

    for size in summary["ensemble_size"].values:
        row = summary.sel(ensemble_size=size)
        runs = int(row["runs"])
        cells = [str(int(size)), str(runs), f"{int(row['runs_solved'])}/{runs}",
                 number(float(row["median_first_solve_step"]), "{:.0f}"),
                 f"{int(row['runs_forgot'])}/{runs}", str(int(row["forgetting_evaluations"])),
                 str(int(row["post_solve_evaluations"])),
                 number(100 * float(row["forgetting_fraction"]), "{:.1f}%"),
                 number(float(row["lowest_post_solve_return"]), "{:.0f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rolling_mean(values: np.ndarray, width: int, blank_missing: bool = False) -> np.ndarray:
    """Trailing rolling mean along the last axis over ``width`` entries, ignoring NaN.

    The first entries average what there is; NaN where a window holds no value, and with
    ``blank_missing`` also where the entry itself is NaN (a run is not extended past its last
    evaluation). Vectorised with cumulative sums.
    """
    if width <= 1:
        return values
    present = np.isfinite(values)
    pad = np.zeros(values.shape[:-1] + (1,))
    sums = np.concatenate([pad, np.cumsum(np.where(present, values, 0.0), axis=-1)], axis=-1)
    counts = np.concatenate([pad, np.cumsum(present, axis=-1)], axis=-1)
    ends = np.arange(1, values.shape[-1] + 1)
    starts = np.maximum(ends - width, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (sums[..., ends] - sums[..., starts]) / (counts[..., ends] - counts[..., starts])
    if blank_missing:
        out[~present] = np.nan
    return out
