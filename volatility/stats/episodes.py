"""The numbers of the paper's Figures 4 and 5 (returns, solving and rewards per training episode).

Runs whose evaluation records hold each step's reward (DDPG runs, and the SB3 TD3/SAC/DDPG
recordings, evaluate their deterministic actor for a whole episode every few training
episodes) get these figures: the choice is made by what the records hold
(:func:`record_fields`; the table :data:`volatility.report.figures.FIGURE_SETS`), never by the
algorithm's name. Each record of ``evaluation.jsonl`` holds the ``episode``, ``return``,
``solved`` (return >= the threshold, 300 for BipedalWalker), ``length``, ``distance`` and
``rewards``, the reward of every step (``docs/run-format.md``). Everything here reads those
records (never the checkpoints), once per run, into the Dataset of :func:`episode_curves`::

    from volatility.stats import episodes as te

    curves = te.episode_curves("runs/biped")      # (run, episode) returns; the solutions
    te.episode_learning_curves(curves)            # Figure 4a: mean and bootstrap band per N_e
    te.episode_solved_fraction(curves)            # Figure 4b: fraction of runs solved
    te.reward_histograms(curves)                  # Figure 5: reward per step of 10 solutions

:mod:`volatility.plots.episodes` draws them.

Definitions:

* Figure 4a is :func:`volatility.stats.curves.learning_curves` (the mean over a size's runs
  with an evaluation at the episode, and the percentile bootstrap band over runs) on the
  training-episode axis in place of the step axis;
* a run *has solved by episode E* when one of its evaluations at a training episode <= E is
  ``solved`` (the record's flag; where a record lacks it, its return >= the threshold);
  Figure 4b is the fraction of a size's runs solved by each episode;
* a *solution* is a solved evaluation made after more than ``solutions_after`` training
  episodes (default :data:`SOLUTIONS_AFTER`, 1000, as in the paper: "only solutions found
  after 1000 training episodes"); Figure 5 draws, per ensemble size, :data:`SOLUTIONS_DRAWN`
  (10) of the size's solutions without replacement, ``numpy.random.default_rng(seed)``
  ``.choice`` (seed :data:`CHOICE_SEED`, 2019, as Figure 2) over the solutions ordered by
  seed, run and episode, each size drawn afresh from the seed; fewer solutions: all of them.
  Its histogram is over every step of the solutions drawn (their ``rewards``, ``length``
  steps each: up to 2000), one set of bins for every size.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.records import (
    RunError,
    find_runs,
    first_record,
    printable,
    read_meta,
    read_records,
)
from volatility.stats.curves import ensemble_sizes, learning_curves, record_curves, solved_by

__all__ = [
    "run_sources",
    "record_fields",
    "episode_curves",
    "episode_learning_curves",
    "episode_solved_fraction",
    "choose_solutions",
    "reward_histograms",
    "env_title",
    "SOLUTIONS_AFTER",
    "SOLUTIONS_DRAWN",
    "CHOICE_SEED",
    "BINS",
]

SOLUTIONS_AFTER = 1000
"""Figure 5 takes solutions found after this many training episodes (the paper's 1000)."""
SOLUTIONS_DRAWN = 10
"""Figure 5's solutions per ensemble size (the paper's ten)."""
CHOICE_SEED = 2019
"""The seed of ``numpy.random.default_rng`` that draws Figure 5's solutions (Figure 2's)."""
BINS = 50
"""Figure 5's histogram bins, shared by every ensemble size."""


def run_sources(runs: Any, skipped: list | None = None) -> list[tuple[Path, dict[str, Any]]]:
    """(run directory, run.json) of every run: from a folder (the folders it holds that could
    not be read go to ``skipped``), or from Run objects."""
    if isinstance(runs, (str, Path)):
        found = find_runs(runs, [] if skipped is None else skipped)
        return [(path, read_meta(path)) for path in found]
    try:
        given = list(runs)
    except TypeError:
        raise TypeError(f"runs must be a folder, a RunCollection or Runs, not "
                        f"{type(runs).__name__}") from None
    for run in given:
        if not (hasattr(run, "path") and hasattr(run, "meta")):
            raise TypeError(f"runs must be a folder, a RunCollection or Runs; got a "
                            f"{type(run).__name__} among them")
    return [(run.path, run.meta) for run in given]


def record_fields(runs: Any) -> list[tuple[str, frozenset[str] | None]]:
    """(run name, the fields of its first evaluation record) of every run (a folder, a
    RunCollection or Runs); ``None`` for a run without an evaluation record yet."""
    out = []
    for path, meta in run_sources(runs):
        record = first_record(path, "evaluation", meta)
        out.append((path.name, None if record is None else frozenset(record)))
    return out


def _threshold(meta: dict[str, Any]) -> float:
    """``config.solved_threshold``, else ``task.evaluation.solved_threshold``, else inf."""
    value = meta.get("config", {}).get("solved_threshold")
    if value is None:
        task = meta.get("task")
        evaluation = task.get("evaluation") if isinstance(task, dict) else None
        value = evaluation.get("solved_threshold") if isinstance(evaluation, dict) else None
    return math.inf if value is None else float(value)


def _env_id(meta: dict[str, Any]) -> str:
    task = meta.get("task")
    if isinstance(task, dict):
        return str(task.get("env_id") or task.get("id") or "")
    return str(task or "")


def _read(path: Path, meta: dict[str, Any], after: int) -> dict[str, Any]:
    """One run's evaluation records, the rewards of its solutions only."""
    records = read_records(path, "evaluation", meta)
    count = meta.get("counts", {}).get("evaluations")
    if count is not None:
        records = records[: int(count)]
    threshold = _threshold(meta)
    where = printable(path / "evaluation.jsonl")
    episodes, returns, solved, solutions, unrewarded = [], [], [], [], 0
    try:
        for record in records:
            episode = int(record.get("episode", -1))
            ret = math.nan if record.get("return") is None else float(record["return"])
            flag = bool(record["solved"]) if "solved" in record else ret >= threshold
            if episode < 0:  # a record without an episode cannot be placed
                continue
            episodes.append(episode)
            returns.append(ret)
            solved.append(flag)
            if flag and episode > after:
                rewards = record.get("rewards")
                if not rewards:
                    unrewarded += 1
                    continue
                solutions.append({
                    "episode": episode, "return": ret, "step": int(record.get("step", -1)),
                    "update": int(record.get("update", -1)),
                    "length": int(record.get("length", len(rewards))),
                    "distance": (math.nan if record.get("distance") is None
                                 else float(record["distance"])),
                    "rewards": np.asarray(rewards, dtype=np.float64)})
    except (TypeError, ValueError, OverflowError) as error:
        raise RunError(f"{where} has a record with a value of the wrong type ({error}); see "
                       "docs/run-format.md") from None
    episodes_a = np.asarray(episodes, dtype=np.int64)
    solved_a = np.asarray(solved, dtype=bool)
    first = int(episodes_a[np.argmax(solved_a)]) if solved_a.any() else -1
    return {"path": path, "name": path.name, "status": str(meta.get("status", "")),
            "ensemble_size": int(meta["ensemble_size"]), "seed": int(meta["seed"]),
            "threshold": threshold, "env_id": _env_id(meta), "episode": episodes_a,
            "return": np.asarray(returns, dtype=np.float64), "first": first,
            "solutions": solutions, "unrewarded": unrewarded}


def episode_curves(runs: Any, solutions_after: int = SOLUTIONS_AFTER,
                   progress: bool = False) -> xr.Dataset:
    """Every run's evaluation returns on one training-episode axis, and its solutions.

    ``runs``: a folder of runs (or one run directory), a RunCollection or Runs; the Dataset of
    this function is returned as it is. Dims ``(run, episode)``: ``return`` (NaN where a run
    has no evaluation at the episode); per run ``first_solve_episode`` (-1: never solved),
    ``solved_threshold``, ``evaluations``, ``last_episode`` and ``solutions``; ``run`` coords
    ``ensemble_size``, ``seed``, ``status``, ``env_id``.

    Dim ``solution``: every solved evaluation after episode ``solutions_after`` (ordered by
    ensemble size, seed, run, episode) with coords ``solution_run``,
    ``solution_ensemble_size``, ``solution_seed``, ``solution_episode`` and the variables
    ``solution_return``, ``solution_length``, ``solution_distance``, ``solution_update`` and
    ``rewards`` (solution, time): the reward of every step, NaN after the episode's end. A
    solved record without ``rewards`` is left out (counted in attrs ``unrewarded``).
    Attrs: ``solutions_after``; ``solved_threshold`` and ``env_id`` where every run agrees;
    ``skipped`` (a JSON list of notes) where folders below ``runs`` could not be read.
    Raises :class:`RunError` when no run has an evaluation, ``ValueError`` for bad options.
    """
    if isinstance(runs, xr.Dataset) and "solution" in runs.dims:
        return runs
    if solutions_after < 0:
        raise ValueError(f"solutions_after must be 0 or more episodes, got {solutions_after}")
    skipped: list = []
    sources = run_sources(runs, skipped)
    if progress:
        from volatility.progress import progress_bar

        sources = progress_bar(sources, desc="reading evaluations", unit="run", leave=False)
    rows = [_read(path, meta, solutions_after) for path, meta in sources]
    if not rows:
        raise RunError("no runs given: pass a folder of runs, a RunCollection or a list of Runs")
    names = [r["name"] for r in rows]
    if len(set(names)) != len(names):  # runs gathered from several folders share names
        for r in rows:
            r["name"] = str(r["path"])
    data, coords, per_run = record_curves(rows, "episode", "first")
    solutions = [(r, s) for r in rows for s in r["solutions"]]
    longest = max((s["rewards"].size for _, s in solutions), default=0)
    rewards = np.full((len(solutions), longest), np.nan, dtype=np.float32)
    for k, (_, s) in enumerate(solutions):
        rewards[k, : s["rewards"].size] = s["rewards"]

    def per_solution(key: str, dtype: Any, of_run: bool = False) -> tuple[str, np.ndarray]:
        values = [(r if of_run else s)[key] for r, s in solutions]
        return ("solution", np.array(values, dtype=dtype))

    ds = xr.Dataset(
        {**data, "last_episode": ("run", np.array([r["episode"].max() if r["episode"].size else -1
                                           for r in rows], dtype=np.int64)),
         "solutions": ("run", np.array([len(r["solutions"]) for r in rows], dtype=np.int64)),
         "solution_return": per_solution("return", np.float64),
         "solution_length": per_solution("length", np.int64),
         "solution_distance": per_solution("distance", np.float64),
         "solution_update": per_solution("update", np.int64),
         "rewards": (("solution", "time"), rewards)},
        coords={**coords, "env_id": ("run", np.array([r["env_id"] for r in rows], dtype=str)),
                "solution_run": ("solution", np.array([r["name"] for r, _ in solutions],
                                                      dtype=object).astype(str)
                                 if solutions else np.array([], dtype=str)),
                "solution_ensemble_size": per_solution("ensemble_size", np.int64, True),
                "solution_seed": per_solution("seed", np.int64, True),
                "solution_episode": per_solution("episode", np.int64)},
        attrs={"solutions_after": int(solutions_after),
               "unrewarded": int(sum(r["unrewarded"] for r in rows))},
    )
    thresholds = data["solved_threshold"][1]
    if np.unique(thresholds).size == 1:
        ds.attrs["solved_threshold"] = float(thresholds[0])
    if skipped:  # folders below the root that could not be read (JSON list of notes)
        ds.attrs["skipped"] = json.dumps([f"not read: {s}" for s in skipped])
    envs = {r["env_id"] for r in rows}
    if len(envs) == 1:
        ds.attrs["env_id"] = envs.pop()
    ds["return"].attrs["long_name"] = "evaluation return"
    ds["episode"].attrs["long_name"] = "training episodes"
    ds["rewards"].attrs["long_name"] = "reward per step"
    return ds


def env_title(curves: xr.Dataset) -> str:
    """What the figures call the runs' environment: ``bipedal walker (BipedalWalker-v3)`` for
    BipedalWalker, else the environment id (empty where the runs' environments differ)."""
    env = str(curves.attrs.get("env_id", ""))
    return f"bipedal walker ({env})" if env.lower().startswith("bipedalwalker") else env


def episode_learning_curves(runs: Any, ci: float = 0.95, n_boot: int = 1000, seed: int = 0,
                            smooth: int = 1) -> xr.Dataset:
    """Figure 4a's numbers: per ensemble size and training episode, the mean evaluation return
    over runs and its percentile bootstrap band: :func:`volatility.stats.curves.learning_curves`
    (same arguments and variables) with ``episode`` in place of ``step``."""
    curves = episode_curves(runs)
    as_steps = xr.Dataset({"return": curves["return"].rename(episode="step")},
                          coords={"ensemble_size": curves["ensemble_size"]},
                          attrs={k: v for k, v in curves.attrs.items()
                                 if k == "solved_threshold"})
    return learning_curves(as_steps, ci, n_boot, seed, smooth).rename(step="episode")


def episode_solved_fraction(runs: Any) -> xr.DataArray:
    """Figure 4b's numbers: (ensemble_size, episode) the fraction of a size's runs solved by the
    episode (first-solve episode not -1 and <= the episode)."""
    return solved_by(episode_curves(runs), "episode")


def choose_solutions(runs: Any, ensemble_size: int, n: int = SOLUTIONS_DRAWN,
                     seed: int = CHOICE_SEED) -> np.ndarray:
    """Figure 5's solutions of one ensemble size: indices into ``solution`` (ascending).

    The size's solutions, in the Dataset's order (seed, run, episode), are drawn by
    ``default_rng(seed).choice(count, n, replace=False)``; ``n`` or fewer: all of them (an
    empty array when there are none).
    """
    if n < 1:
        raise ValueError(f"n (solutions to draw) must be at least 1, got {n}")
    curves = episode_curves(runs)
    mine = np.flatnonzero(curves["solution_ensemble_size"].values == int(ensemble_size))
    if mine.size <= n:
        return mine
    return mine[np.sort(np.random.default_rng(seed).choice(mine.size, n, replace=False))]


def reward_histograms(runs: Any, n: int = SOLUTIONS_DRAWN, seed: int = CHOICE_SEED,
                      bins: int = BINS, sizes: Iterable[int] | None = None) -> xr.Dataset:
    """Figure 5's numbers: per ensemble size, the histogram of the reward per step over every
    step of the solutions :func:`choose_solutions` draws.

    Dims ``(ensemble_size, bin)``: ``count`` (steps in the bin) and ``fraction`` (of the size's
    steps; NaN for a size without solutions); coord ``edge`` (bin + 1 edges, one set for every
    size: the lowest to the highest reward drawn). Per size: ``available`` (solutions after
    ``solutions_after`` episodes), ``drawn``, ``steps``, ``mean_reward`` (per step),
    ``reward_per_distance`` (the drawn solutions' summed rewards over their summed distance;
    the paper's efficiency) and, over ``(ensemble_size, pick)``, ``chosen_run``,
    ``chosen_episode`` and ``chosen_index`` (into ``solution``; ``""``/-1 past ``drawn``).
    ``sizes``: the ensemble sizes (default every size of the runs). Attrs: ``seed``, ``n``,
    ``solutions_after``.
    """
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    curves = episode_curves(runs)
    sizes = ensemble_sizes(curves) if sizes is None else sorted({int(s) for s in sizes})
    chosen = {s: choose_solutions(curves, s, n, seed) for s in sizes}
    rewards = curves["rewards"].values
    drawn = {s: rewards[idx][np.isfinite(rewards[idx])].astype(np.float64)
             for s, idx in chosen.items()}
    every = np.concatenate([d for d in drawn.values()] + [np.zeros(0)])
    low, high = (float(every.min()), float(every.max())) if every.size else (0.0, 1.0)
    if high <= low:
        low, high = low - 0.5, high + 0.5
    edges = np.linspace(low, high, bins + 1)
    counts = np.zeros((len(sizes), bins), dtype=np.int64)
    picks = max([n, 1])
    names = np.full((len(sizes), picks), "", dtype=object)
    episodes = np.full((len(sizes), picks), -1, dtype=np.int64)
    indices = np.full((len(sizes), picks), -1, dtype=np.int64)
    per_size: dict[str, list] = {k: [] for k in ("available", "drawn", "steps", "mean_reward",
                                                 "reward_per_distance")}
    for k, size in enumerate(sizes):
        idx, values = chosen[size], drawn[size]
        counts[k] = np.histogram(values, edges)[0]
        names[k, : idx.size] = curves["solution_run"].values[idx]
        episodes[k, : idx.size] = curves["solution_episode"].values[idx]
        indices[k, : idx.size] = idx
        distance = float(np.nansum(curves["solution_distance"].values[idx]))
        per_size["available"].append(int((curves["solution_ensemble_size"].values
                                          == size).sum()))
        per_size["drawn"].append(int(idx.size))
        per_size["steps"].append(int(values.size))
        per_size["mean_reward"].append(float(values.mean()) if values.size else math.nan)
        per_size["reward_per_distance"].append(float(values.sum()) / distance
                                               if idx.size and distance > 0 else math.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        steps = np.array(per_size["steps"], dtype=np.float64)
        fraction = np.where(steps[:, None] > 0, counts / np.maximum(steps, 1)[:, None], np.nan)
    ints = {"available", "drawn", "steps"}
    return xr.Dataset(
        {"count": (("ensemble_size", "bin"), counts),
         "fraction": (("ensemble_size", "bin"), fraction),
         **{k: ("ensemble_size", np.array(v, dtype=np.int64 if k in ints else np.float64))
            for k, v in per_size.items()},
         "chosen_run": (("ensemble_size", "pick"), names.astype(str)),
         "chosen_episode": (("ensemble_size", "pick"), episodes),
         "chosen_index": (("ensemble_size", "pick"), indices)},
        coords={"ensemble_size": sizes, "edge": edges,
                "bin": np.arange(bins)},
        attrs={"seed": int(seed), "n": int(n),
               "solutions_after": int(curves.attrs.get("solutions_after", SOLUTIONS_AFTER)),
               **{k: curves.attrs[k] for k in ("env_id", "solved_threshold")
                  if k in curves.attrs}},
    )

