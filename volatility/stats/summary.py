"""The Figure 1 / Figure 2 numbers from training records: solving, returns, forgetting.

The steps they are reported at follow the runs (:func:`run_steps`): the paper's (solved by
1.7e5 and 3e5 steps, the mean return over the last 5e4) for the paper's tasks
(:func:`paper_task`), the runs' own length for any other run (a user's, an SB3 recording).

Definitions (``docs/reproduction.md``):

* solved by step S: some evaluation at a training step <= S returned >= the run's threshold;
* first-solve step: the step of the first such evaluation;
* final return: the mean evaluation return over the last ``final_window`` training steps;
* a forgetting event: an evaluation below half the threshold after the run first solved;
* final saturated fraction (box-action runs with decision records only): at the run's last
  recorded update (up to ``until``), the fraction of its probe actions within 1% of a bound,
  the highest over the action components (:mod:`volatility.stats.saturation`).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from volatility.data.records import (
    RunError,
    Skipped,
    evaluation_dataset,
    find_runs,
    printable,
    read_meta,
)
from volatility.data.spaces import UnknownSpaceError, space_of

__all__ = ["RunSummary", "GroupSummary", "summarize_run", "summarize", "format_table",
           "check_options", "NoMatchingSeeds", "diverged_note", "paper_task", "run_steps",
           "PAPER_TASKS", "PAPER_ENVS", "PAPER_BY", "PAPER_FINAL_WINDOW", "FINAL_SHARE"]

PAPER_TASKS = ("", "swingup", "swingup-pixels")
"""The task ids of the paper's experiments, whose figures carry its numbers and whose summary
its steps (``""``: a run that names no task, as the oldest swing-up runs); task ``gym`` is the
paper's on the environments of :data:`PAPER_ENVS`."""
PAPER_ENVS = ("BipedalWalker",)
"""The environments (id prefixes) of task ``gym`` that are the paper's (its Figures 4 and 5)."""
PAPER_BY = (170_000, 300_000)
"""The paper's steps to report solving by (Figure 1b's)."""
PAPER_FINAL_WINDOW = 50_000
"""The paper's steps at the end over which the final return is taken."""
FINAL_SHARE = 5
"""Another run's final return is over its last 1/FINAL_SHARE of steps."""


def paper_task(task: str, env_id: str | None = None) -> bool:
    """Whether runs of task id ``task`` (on environment ``env_id``) are one of the paper's
    experiments (:data:`PAPER_TASKS`, :data:`PAPER_ENVS`): their figures carry the paper's
    figure numbers, their summary its steps."""
    return str(task) in PAPER_TASKS or (str(task) == "gym"
                                        and str(env_id or "").startswith(PAPER_ENVS))


def _task_of(meta: dict) -> tuple[str, str | None]:
    task = meta.get("task")
    if isinstance(task, dict):
        return str(task.get("id", "")), task.get("env_id")
    return str(task or ""), None


def run_steps(metas: list[dict], last_steps: list[int]) -> tuple[tuple[int, ...], int]:
    """The steps a summary reports at, following the runs: :data:`PAPER_BY` and
    :data:`PAPER_FINAL_WINDOW` where every run (``run.json`` ``metas``) is one of the paper's
    tasks, else half and all of the shortest run's training (its last evaluation step, of
    ``last_steps``) and its last 1/:data:`FINAL_SHARE`."""
    if all(paper_task(*_task_of(meta)) for meta in metas):
        return PAPER_BY, PAPER_FINAL_WINDOW
    last = max(1, min(last_steps, default=1))
    return tuple(sorted({last // 2, last})), max(1, last // FINAL_SHARE)


class NoMatchingSeeds(ValueError):
    """``summarize(seeds=...)`` found runs, but none with those seeds."""


@dataclass
class RunSummary:
    """One run's solving and forgetting."""

    seed: int
    ensemble_size: int
    first_solve_step: int | None
    final_return: float
    forgetting_events: int
    last_step: int
    saturated: float | None = None
    """The final saturated fraction (:func:`final_saturated`; ``None``: not defined)."""


def final_saturated(path: Path, meta: dict, until: int | None = None) -> float | None:
    """The final saturated fraction of the run at ``path`` (``run.json`` ``meta``): the highest
    over the action components of :func:`volatility.stats.saturation.final_saturation`;
    ``None`` for a run whose actions have no bounds (discrete), that keeps no decision records,
    whose records cannot be read, or where no probe action is finite."""
    try:
        if space_of(meta.get("action_space", {})).saturation_record is None or not meta.get(
                "decision_records"):
            return None
    except UnknownSpaceError:
        return None
    from volatility.data.runs import open_run
    from volatility.stats.saturation import final_saturation

    try:
        fraction = final_saturation(open_run(path), until)
    except (RunError, OSError, ValueError, KeyError):
        return None
    if fraction is None or not np.isfinite(fraction).any():
        return None
    return float(np.nanmax(fraction))


def summarize_run(evaluation: xr.Dataset, final_window: int = 50_000,
                  until: int | None = None) -> RunSummary:
    """Solving, final return and forgetting of one run's evaluations (up to step ``until``);
    ``evaluation`` as :func:`volatility.data.records.evaluation_dataset` returns it (or
    ``Run.evaluations``)."""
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
    final_window: int = 50_000
    """The training steps at the end over which ``final_return`` is taken."""
    final_saturated: float | None = None
    """The mean over the runs where it is defined of their final saturated fraction
    (:func:`final_saturated`); ``None`` where no run has one."""


def check_options(checkpoints: tuple[int, ...] | None = PAPER_BY,
                  final_window: int | None = PAPER_FINAL_WINDOW,
                  until: int | None = None) -> None:
    """Refuse settings that would give NaN or an empty table (``ValueError``, one line);
    ``None``: the runs' own (:func:`run_steps`)."""
    if final_window is not None and final_window < 1:
        raise ValueError(f"the final window must be at least 1 training step, got {final_window}")
    if until is not None and until < 0:
        raise ValueError(f"until must be a training step >= 0, got {until}")
    bad = [c for c in checkpoints or () if c < 0]
    if bad:
        raise ValueError(f"the steps to report solving by must be >= 0, got {bad[0]}")


def summarize(root: Path, checkpoints: tuple[int, ...] | None = PAPER_BY,
              final_window: int | None = PAPER_FINAL_WINDOW, seeds: list[int] | None = None,
              until: int | None = None, skipped: list[Skipped] | None = None,
              notes: list[str] | None = None) -> list[GroupSummary]:
    """Per ensemble size, over every run below ``root`` (or only ``seeds``), up to ``until``.

    ``checkpoints`` (the steps to report solving by) and ``final_window`` (the steps at the end
    of the final return): ``None`` follows the runs (:func:`run_steps`: the paper's for its
    tasks, else the runs' own length). ``notes`` gets one line per diverged run (its returns
    end before the divergence).

    Raises ``ValueError`` for a negative or zero ``final_window``, a negative ``until`` or
    checkpoint, and ``seeds`` that match no run (naming the seeds there are). Folders that
    could not be read are appended to ``skipped`` (see :func:`volatility.data.records.find_runs`).
    """
    check_options(checkpoints, final_window, until)
    groups: dict[int, list[RunSummary]] = defaultdict(list)
    found: set[int] = set()
    chosen = []
    for path in find_runs(root, skipped):
        meta = read_meta(path)
        evaluation = evaluation_dataset(path, meta)
        found.add(int(evaluation.attrs["seed"]))
        if seeds is None or evaluation.attrs["seed"] in seeds:
            chosen.append((path, meta, evaluation))
    if checkpoints is None or final_window is None:
        steps = [evaluation["step"].values for _, _, evaluation in chosen]
        last = [int(s[s <= until].max() if until is not None and (s <= until).any()
                    else s.max()) for s in steps if s.size]
        by, window = run_steps([meta for _, meta, _ in chosen], last)
        checkpoints = by if checkpoints is None else checkpoints
        final_window = window if final_window is None else final_window
    for path, meta, evaluation in chosen:
        summary = summarize_run(evaluation, final_window, until)
        summary.saturated = final_saturated(path, meta, until)
        groups[summary.ensemble_size].append(summary)
        if notes is not None and meta.get("status") == "diverged":
            notes.append(diverged_note(path.name, meta, summary.last_step))
    if seeds is not None and not groups:
        raise NoMatchingSeeds(f"no run below {printable(root)} has the seed(s) "
                              f"{_seed_list(seeds)}; the runs there have the seeds "
                              f"{_seed_list(sorted(found))}")
    out = []
    for size in sorted(groups):
        runs = groups[size]
        firsts = [r.first_solve_step for r in runs if r.first_solve_step is not None]
        saturated = [r.saturated for r in runs if r.saturated is not None]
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
            final_window=final_window,
            final_saturated=float(np.mean(saturated)) if saturated else None,
        ))
    return out


def diverged_note(name: str, meta: dict, last_step: int) -> str:
    """The note on a diverged run: where it diverged, and that nothing after is shown."""
    info = meta.get("diverged") if isinstance(meta.get("diverged"), dict) else {}
    at = f" at update {info['update']}" if "update" in info else ""
    what = f" ({printable(str(info['what']))} not finite)" if "what" in info else ""
    return (f"{printable(name)} diverged{at}{what}: its returns end at step {last_step}, "
            "before the divergence; returns after it are not shown")


def _seed_list(seeds: list[int]) -> str:
    """``0-3, 7`` for ``[0, 1, 2, 3, 7]``."""
    seeds = sorted(set(seeds))
    parts, start = [], None
    for i, seed in enumerate(seeds):
        if start is None:
            start = seed
        if i + 1 == len(seeds) or seeds[i + 1] != seed + 1:
            parts.append(str(seed) if seed == start else f"{start}-{seed}")
            start = None
    return ", ".join(parts)


def _steps(value: int) -> str:
    """A step count as written in the paper: ``5e4`` for 50000, else the plain number."""
    text = f"{value:.0e}".replace("e+0", "e").replace("e+", "e")
    return text if value >= 1000 and float(text) == value else str(value)


def format_table(groups: list[GroupSummary]) -> str:
    """A Markdown table of :func:`summarize`'s result; the column *final saturated* (the mean
    final saturated fraction, ``-`` where no run of the size has one) where some group has it
    (box-action runs)."""
    checkpoints = list(groups[0].solved_by) if groups else []
    window = _steps(groups[0].final_window) if groups else _steps(50_000)
    saturation = any(g.final_saturated is not None for g in groups)
    head = ["N_e", "runs"] + [f"solved by {c:.2g}" for c in checkpoints] + [
        "median first solve", f"mean return, last {window}", "runs that forgot",
        "forgetting evals"] + ["final saturated"] * saturation
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for g in groups:
        median = f"{g.median_first_solve:.0f}" if g.median_first_solve is not None else "-"
        cells = [str(g.ensemble_size), str(g.runs)]
        cells += [f"{round(g.solved_by[c] * g.runs)}/{g.runs}" for c in checkpoints]
        cells += [median, f"{g.final_return:.0f}", f"{g.forgetting_runs}/{g.runs}",
                  str(g.forgetting_events)]
        if saturation:
            cells.append("-" if g.final_saturated is None else f"{g.final_saturated:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
