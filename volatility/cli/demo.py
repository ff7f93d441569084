"""``volatility demo``: the whole pipeline, end to end, on small but real settings.

1. The simulator under three policies (no push, random, the reference swing-up controller),
   scored with the evaluation protocol, and a drawing of the controller's swing-up.
2. Training: a single Q-learner (N_e = 1) against a crowd (N_e = 10), four seeds each (0-3),
   2e5 steps, every update checkpointed into ``runs/demo/runs/``. Runs already there and
   complete are kept; unfinished ones are resumed exactly.
3. ``volatility analyze`` of those runs (Figures 1, 2, 6 and 7, churn, the summary table), over
   the paper's ``solved`` window (from the first solve and step 1e5 on); where no run has that
   window (runs shorter than about 1.01e5 steps, or none solved) over all updates instead, and
   the demo says so.
4. ``volatility movie``: the two sizes' agents side by side over their decision-change maps
   (Figures 8 and 9), on one colour scale.
5. The report, ``runs/demo/analysis/index.html``, with all of it and the commands behind it.

The whole demo takes about 5 minutes on two cores (274 s measured for 4 seeds x 2e5 steps x
N_e = 1 and 10), nearly all of it training. It holds the writer lock of its output folder, so a
second demo into the same folder is refused in one line.
"""

from __future__ import annotations

import shlex
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from agents.algorithms.crowdq import CrowdQConfig
from agents.tasks.swingup import EVALUATION_STEPS, SwingUpPhysics, evaluate, render_state
from agents.tasks.swingup.controllers import SwingUpController
from volatility.cli.train import train_with_progress
from volatility.data.records import printable
from volatility.data.windows import SOLVED_MIN_STEP
from volatility.errors import UsageError

SIZES = (1, 10)
SEEDS = (0, 1, 2, 3)
TRAIN_STEPS = 200_000


def _random_policy(seed: int):
    generator = torch.Generator().manual_seed(seed)

    def policy(states: torch.Tensor) -> torch.Tensor:
        return torch.randint(-1, 2, (states.shape[0],), generator=generator).to(states.dtype)

    return policy


def simulate(out: Path, carts: int, steps: int) -> dict[str, float]:
    """Score three policies on ``carts`` fresh simulations; draw the controller's swing-up."""
    physics = SwingUpPhysics()
    policies = {
        "no push": lambda s: torch.zeros(s.shape[0], dtype=s.dtype),
        "random": _random_policy(0),
        "reference controller": SwingUpController(physics),
    }
    scores = {}
    for name, policy in policies.items():
        result = evaluate(policy, carts, steps, physics, record_states=name != "random")
        scores[name] = float(result.returns.float().mean())
        if name == "reference controller":
            frames = [render_state(result.states[k, 0].numpy(), physics)
                      for k in (0, 10, 20, 30, 40, min(steps, 200))]
            import matplotlib.image

            matplotlib.image.imsave(out / "swingup.png", np.concatenate(frames, axis=0))
    return scores


def _train(out: Path, sizes: Sequence[int], seeds: Sequence[int], train_steps: int,
           evaluation_steps: int, fresh: bool, progress: bool) -> list[Path]:
    from agents.core.store import RunStoreError

    paths = []
    for size in sizes:
        config = CrowdQConfig(ensemble_size=size, total_steps=train_steps,
                              evaluation_steps=evaluation_steps)
        try:
            paths += train_with_progress(config, list(seeds), out, progress=progress,
                                         resume=not fresh, force=fresh)
        except RunStoreError as error:
            raise UsageError(f"{error} (runs of an earlier demo with other settings?): run "
                             "`volatility demo --fresh` to replace them") from None
    return paths


def _has_window(*runs, window: str) -> bool:
    from volatility.data.windows import EmptyWindowError, NeverSolvedError, select_window

    try:
        for run in runs:
            select_window(run, window)
    except (NeverSolvedError, EmptyWindowError):
        return False
    return True


def _choose_window(runs, window: str | None) -> tuple[str, str | None]:
    """The analysis window (``solved`` unless no run has it: then ``all``) and a note why."""
    if window is not None:
        return window, None
    if any(_has_window(run, window="solved") for run in runs):
        return "solved", None
    return "all", (f"no run has a 'solved' window, at least two updates from the first solve "
                   f"and training step {SOLVED_MIN_STEP:g} on: the analysis and the movie use "
                   "all updates, --window all")


def _movie_pair(runs, sizes: Sequence[int], window: str):
    """The N_e = small and N_e = large runs of one seed that both have the movie's window."""
    by_size = runs.by_ensemble_size
    small, large = by_size.get(min(sizes), []), by_size.get(max(sizes), [])
    return next(((a, b) for a in small for b in large
                 if a.seed == b.seed and _has_window(a, b, window=window)), None)


def run_demo(out: Path = Path("runs/demo"), carts: int = 30, steps: int = EVALUATION_STEPS,
             train_steps: int = TRAIN_STEPS, seeds: Sequence[int] = SEEDS,
             sizes: Sequence[int] = SIZES, *, movie_steps: int = 120, window: str | None = None,
             grid: str | None = None, fresh: bool = False, progress: bool = True) -> Path:
    """Run the demo into ``out``, print what it did and where everything is; return the report.

    ``steps``: evaluation length; ``train_steps``: training steps per run; ``window``: the
    analysis and movie window (default: ``solved`` if any run has one, else ``all``, said in
    the output; ``solved`` needs runs longer than 1e5 steps); ``grid``: the analysis grid
    (default 64 x 64); ``fresh``: retrain instead of reusing runs in ``out``.

    Raises :class:`~volatility.errors.UsageError` before anything is trained if ``out`` cannot
    be a folder (say, it is a file) or another process is writing it.
    """
    from volatility.data.outputs import output_lock, unwritable_folder

    out = Path(out)
    problem = unwritable_folder(out)
    if problem:
        raise UsageError(f"{problem}: choose another --out")
    with output_lock(out):
        return _run_demo(out, carts, steps, train_steps, seeds, sizes, movie_steps, window,
                         grid, fresh, progress)


def _run_demo(out: Path, carts: int, steps: int, train_steps: int, seeds: Sequence[int],
              sizes: Sequence[int], movie_steps: int, window: str | None, grid: str | None,
              fresh: bool, progress: bool) -> Path:
    from volatility.cli.analyze import print_analysis
    from volatility.data.outputs import output_lock
    from volatility.data.runs import open_runs
    from volatility.report.analysis import analyze_folder
    from volatility.report.provenance import quoted_command

    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    scores = simulate(out, carts, steps)
    print(f"1. Simulator: {carts} carts, {steps} steps each, mean evaluation return")
    for name, score in scores.items():
        print(f"     {name:<22}{score:>8.0f}   (at most {steps})")
    print(printable(f"   drawing of the controller's swing-up: {out / 'swingup.png'}"))

    runs_dir = out / "runs"
    print(f"\n2. Training N_e = {' and N_e = '.join(map(str, sizes))} on seeds {list(seeds)}, "
          f"{train_steps} steps each, into {runs_dir}")
    if window is None and train_steps < SOLVED_MIN_STEP + CrowdQConfig().steps_per_episode:
        print(f"   (runs of {train_steps} steps end too early for the 'solved' window, which "
              f"starts at step {SOLVED_MIN_STEP:g}: the analysis will use all updates)")
    _train(runs_dir, sizes, seeds, train_steps, steps, fresh, progress)
    runs = open_runs(runs_dir)
    from volatility.stats.summary import summarize_run

    for size, members in runs.by_ensemble_size.items():
        summaries = [summarize_run(r.evaluations) for r in members]
        solved = [s for s in summaries if s.first_solve_step is not None]
        after = sum(int((r.evaluations["step"].values > s.first_solve_step).sum())
                    for r, s in zip(members, summaries) if s.first_solve_step is not None)
        forgot = sum(s.forgetting_events for s in summaries)
        print(f"     N_e = {size}: {len(solved)}/{len(members)} solved (first at steps "
              f"{[s.first_solve_step for s in summaries]}); mean return over the last 5e4 "
              f"steps {np.mean([s.final_return for s in summaries]):.0f}; {forgot} of {after} "
              "evaluations after solving forgot (below half the threshold)")

    analysis = out / "analysis"
    window, note = _choose_window(runs, window)
    print(printable(f"\n3. Analysis (`volatility analyze`) into {analysis}, window {window}",
                    lines=True))
    if note:
        print(printable(f"   ({note})"))
    argv = ["analyze", str(runs_dir), "--out", str(analysis), "--window", window]
    if grid:
        argv += ["--grid", grid]
    if not progress:
        argv.append("--no-progress")
    # holds the analysis folder's lock while it writes; the page shows the command as above
    analysis_written = analyze_folder(runs_dir, out=analysis, grid=grid or None, window=window,
                                      progress=progress, command=quoted_command(argv))
    print_analysis(analysis_written)
    with output_lock(analysis):  # and the demo, while it adds the movie and the page
        return _movie_and_report(out, analysis, analysis_written, runs, sizes, movie_steps,
                                 window, fresh, progress, started)


def _movie_and_report(out: Path, analysis: Path, analysis_written, runs, sizes: Sequence[int],
                      movie_steps: int, window: str, fresh: bool, progress: bool,
                      started: float) -> Path:
    from volatility.plots.movies import movie

    movies: dict[str, str] = {}
    pair = _movie_pair(runs, sizes, window)
    movie_command = None
    if pair is None:
        print(f"\n4. No movie: no seed has both N_e = {min(sizes)} and N_e = {max(sizes)} runs "
              f"with a '{window}' window (did the runs solve?)")
    else:
        a, b = pair
        path = analysis / f"movie-{a.name}-vs-{b.name}.mp4"
        print(printable(f"\n4. Movie (Figures 8 and 9): {a.name} beside {b.name}, "
                        f"{movie_steps} steps", lines=True))
        info: dict = {}
        movie(a, path, compare=b, steps=movie_steps, window=window, progress=progress,
              info=info)
        movie_command = ["volatility", "movie", str(a.path), "--compare", str(b.path),
                         "--steps", str(movie_steps), "--window", window, "--out", str(path)]
        returns = ", ".join(f"N_e = {r.ensemble_size}: {ret:+.0f}"
                            for r, ret in zip(pair, info["returns"]))
        movies[path.name] = (f"N_e = {a.ensemble_size} (left) and N_e = {b.ensemble_size} "
                             f"(right), seed {a.seed}, last update; colour scale 0 to "
                             f"{info['vmax']:.2f}; return over the {movie_steps} steps: "
                             f"{returns}")
        print(printable(f"   {path}"))

    report = analysis_written.report(movies)  # analyze's page, now with the movie
    report.section("This demo")
    commands = ["volatility demo" + (" --fresh" if fresh else "")]
    if movie_command:
        commands.append(shlex.join(movie_command))
    report.commands(commands)
    page = report.write(analysis, "index.html")
    print(printable(f"\n5. Report: {page}  (open it in a browser; it needs no server)",
                    lines=True))
    print(f"\nDone in {time.perf_counter() - started:.0f} s. A full reproduction of the paper: "
          "docs/reproduction.md")
    return page
