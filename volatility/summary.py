"""The Figure 1 / Figure 2 numbers from training records: solving, returns, forgetting.

Definitions (``docs/reproduction.md``):

* solved by step S: some evaluation at a training step <= S returned >= the run's threshold;
* first-solve step: the step of the first such evaluation;
* final return: the mean evaluation return over the last ``final_window`` training steps;
* a forgetting event: an evaluation below half the threshold after the run first solved.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from volatility.records import evaluation_dataset, find_runs

__all__ = ["RunSummary", "GroupSummary", "summarize_run", "summarize", "format_table"]


@dataclass
class RunSummary:
    """One run's solving and forgetting."""

    seed: int
    ensemble_size: int
    first_solve_step: int | None
    final_return: float
    forgetting_events: int
    last_step: int


def summarize_run(evaluation: xr.Dataset, final_window: int = 50_000,
                  until: int | None = None) -> RunSummary:
    """Solving, final return and forgetting of one run's evaluations (up to step ``until``);
    ``evaluation`` as :func:`volatility.records.evaluation_dataset` (or ``Run.evaluations``)."""
    ret = evaluation["return"].values
    step = evaluation["step"].values
    if until is not None:
        keep = step <= until
        ret, step = ret[keep], step[keep]
    threshold = float(evaluation.attrs["solved_threshold"])
    solved = np.flatnonzero(ret >= threshold)
    first = int(step[solved[0]]) if solved.size else None
    forgetting = int((ret[solved[0] + 1:] < threshold / 2).sum()) if solved.size else 0
    last = int(step[-1]) if step.size else 0
    window = step > last - final_window
    final = float(ret[window].mean()) if window.any() else float("nan")
    return RunSummary(int(evaluation.attrs["seed"]), int(evaluation.attrs["ensemble_size"]),
                      first, final, forgetting, last)


@dataclass
class GroupSummary:
    """The Figure 1 numbers of one ensemble size."""

    ensemble_size: int
    runs: int
    solved_by: dict[int, float]
    """Fraction of runs solved by each step in ``checkpoints``."""
    median_first_solve: float | None
    """Median first-solve step over the runs that solved."""
    final_return: float
    forgetting_runs: int
    forgetting_events: int
    last_step: int


def summarize(root: Path, checkpoints: tuple[int, ...] = (170_000, 300_000),
              final_window: int = 50_000, seeds: list[int] | None = None,
              until: int | None = None) -> list[GroupSummary]:
    """Per ensemble size, over every run below ``root`` (or only ``seeds``), up to ``until``."""
    groups: dict[int, list[RunSummary]] = defaultdict(list)
    for path in find_runs(root):
        evaluation = evaluation_dataset(path)
        if seeds is not None and evaluation.attrs["seed"] not in seeds:
            continue
        summary = summarize_run(evaluation, final_window, until)
        groups[summary.ensemble_size].append(summary)
    out = []
    for size in sorted(groups):
        runs = groups[size]
        firsts = [r.first_solve_step for r in runs if r.first_solve_step is not None]
        out.append(GroupSummary(
            ensemble_size=size,
            runs=len(runs),
            solved_by={c: float(np.mean([r.first_solve_step is not None
                                         and r.first_solve_step <= c for r in runs]))
                       for c in checkpoints},
            median_first_solve=float(np.median(firsts)) if firsts else None,
            final_return=float(np.mean([r.final_return for r in runs])),
            forgetting_runs=sum(r.forgetting_events > 0 for r in runs),
            forgetting_events=sum(r.forgetting_events for r in runs),
            last_step=min(r.last_step for r in runs),
        ))
    return out


def format_table(groups: list[GroupSummary]) -> str:
    """A Markdown table of :func:`summarize`'s result."""
    checkpoints = list(groups[0].solved_by) if groups else []
    head = ["N_e", "runs"] + [f"solved by {c:.2g}" for c in checkpoints] + [
        "median first solve", "mean return, last 5e4", "runs that forgot", "forgetting evals"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for g in groups:
        median = f"{g.median_first_solve:.0f}" if g.median_first_solve is not None else "-"
        cells = [str(g.ensemble_size), str(g.runs)]
        cells += [f"{round(g.solved_by[c] * g.runs)}/{g.runs}" for c in checkpoints]
        cells += [median, f"{g.final_return:.0f}", f"{g.forgetting_runs}/{g.runs}",
                  str(g.forgetting_events)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
