"""Movies of a run: one composer, a canvas per task (the paper's Figures 8 and 9 for the
swing-up).

:func:`movie` opens the runs, picks the canvas of the first one from how its task is driven and
its decision space (:data:`MOVIES`: :func:`volatility.stats.rollout.driver` x
``run.decision_space.kind``), lets the canvas compute and draw its frames, and writes them
(:mod:`volatility.plots.video`)::

    import volatility as vol

    path = vol.movie("runs/swingup-crowdq-e1-s3", compare="runs/swingup-crowdq-e20-s3",
                     out="fig8-9.mp4")            # side by side, one colour scale
    frames = vol.movie_frames("runs/swingup-crowdq-e20-s3", steps=30)   # [30, H, W, 3] uint8
    vol.movie("runs/sb3/cartpole-v1-sb3-dqn-e1-s0")       # CartPole beside its decision map
    vol.movie("runs/biped/bipedalwalker-v3-ddpg-e10-s0")  # the walker beside its traces
    traj = vol.trajectory(run, steps=120)                 # the rollout alone, as xarray

The canvases (:mod:`volatility.plots.canvases`): ``swingup`` (a simulator task with discrete
actions: the agent's path over its decision-change map beside the cart-pole, the frames a
pixel agent saw; or, ``decisions=True``, the decision map during training), ``gym_env`` (a
gymnasium environment with discrete actions: its picture beside the greedy decision map) and
``walker`` (a gymnasium environment with box actions: its picture beside the action and
critic-spread traces; with ``grid`` or ``slice="fixed"``, the ``gym_env`` canvas's map of the
actor's action instead, :data:`MAPPED`). A ``decisions`` movie of any discrete run (the
swing-up's, a gymnasium run's) is the ``swingup`` canvas's decision map over training
(:data:`DECISIONS`), with ``compare`` side by side. A run of one's own whose task names a
gymnasium environment (``task.env_id``) is drawn as the gymnasium runs are
(:func:`volatility.stats.rollout.task_of`).
Each takes the options in its ``OPTIONS``; another option given is a one-line ``ValueError``.
Frames are drawn off-screen (Agg) and written as H.264 MP4 (yuv420p) or GIF; both sides of a
frame are multiples of 16.

A movie has at most :data:`MAX_FRAMES` frames. Failures say which side failed: reading a run
(a damaged or unreadable store) raises :class:`~volatility.data.records.RunError` naming it;
writing the file (no space left, an unwritable folder, ffmpeg failing) raises
:class:`~volatility.plots.video.MovieWriteError`, an ``OSError``, and leaves any earlier file
at the destination as it was.
"""

from __future__ import annotations

import contextlib
import importlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from volatility.data.grid import StateGrid
from volatility.data.runs import Run, open_run
from volatility.data.windows import SOLVED_MIN_STEP, Window
from volatility.plots.canvas import MAX_FRAMES
from volatility.plots.video import movie_destination, write_atomically

__all__ = ["movie_frames", "movie", "default_output", "canvas_of", "MOVIES", "MAX_FRAMES"]

MOVIES: dict[tuple[str, str], str] = {
    ("simulator", "discrete"): "volatility.plots.canvases.swingup",
    ("environment", "discrete"): "volatility.plots.canvases.gym_env",
    ("environment", "box"): "volatility.plots.canvases.walker",
}
"""The canvas module of a run, by (how its task is driven, its decision space's kind)."""
DECISIONS: dict[str, str] = {"discrete": "volatility.plots.canvases.swingup",
                             "box": "volatility.plots.canvases.swingup"}
"""The canvas module of a ``decisions`` movie (the decision map over training updates: a
discrete run's crowd decision, a box run's actor's first action component), by the decision
space's kind, whatever drives its task (the swing-up, a gymnasium environment), side by side
with ``compare``."""
MAPPED: dict[str, str] = {"box": "volatility.plots.canvases.gym_env"}
"""The canvas module of a gymnasium episode movie asked for a map (``grid`` given, or
``slice="fixed"``), by the decision space's kind: a box run's actor's action over the slice
beside the environment (by default a box run's movie is the walker canvas's traces)."""
DEFAULTS: dict[str, Any] = {"compare": None, "steps": None, "update": "last",
                            "evaluation": None, "window": None, "slice": "follow",
                            "grid": None, "vmax": None, "decisions": False, "every": 1,
                            "width": None, "min_step": SOLVED_MIN_STEP}
"""The options of :func:`movie` a canvas may take, at their defaults (a default is "not
given")."""

RunLike = Run | str | os.PathLike


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


def _runs(run: RunLike, compare: RunLike | Sequence[RunLike] | None) -> list[Run]:
    others = [] if compare is None else compare if isinstance(compare, (list, tuple)) \
        else [compare]
    return [_open(r) for r in [run, *others]]


def canvas_of(run: RunLike, decisions: bool = False, mapped: bool = False) -> ModuleType:
    """The canvas module that draws ``run``'s movie (:data:`MOVIES`; with ``decisions``,
    :data:`DECISIONS`; a gymnasium episode with ``mapped``, a map asked for, :data:`MAPPED`); a
    ValueError where no canvas draws its kind of task and actions."""
    from volatility.stats.rollout import driver

    run = _open(run)
    kind = run.decision_space.kind
    if decisions and kind in DECISIONS:
        return importlib.import_module(DECISIONS[kind])
    key = (driver(run), kind)
    if mapped and not decisions and key[0] == "environment" and kind in MAPPED:
        return importlib.import_module(MAPPED[kind])
    if key not in MOVIES:
        raise ValueError(f"{run.name}: no movie draws a {key[0]} task with {key[1]} actions")
    return importlib.import_module(MOVIES[key])


def _mapped(options: dict[str, Any]) -> bool:
    """Whether a map is asked for: a grid given, or a fixed slice (:data:`MAPPED`)."""
    return options["grid"] is not None or options["slice"] == "fixed"


@contextlib.contextmanager
def torch_threads(threads: int | None):
    """torch on ``threads`` threads for the block (``None``: unchanged), restored after."""
    if threads is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def _frames(runs: list[Run], threads: int | None, progress: bool, options: dict[str, Any]
            ) -> Iterator[tuple[Iterator[np.ndarray], int, dict]]:
    """The frames of the canvas of ``runs[0]`` (behind a progress bar), their count and what it
    drew, computed on ``threads`` torch threads (where the canvas takes none itself)."""
    from volatility.progress import progress_bar

    canvas = canvas_of(runs[0], options["decisions"], _mapped(options))

    if options["slice"] not in ("follow", "fixed"):
        raise ValueError(f"slice {options['slice']!r}: use 'follow' (through the agent's state) "
                         "or 'fixed'")
    if options["every"] < 1:
        raise ValueError(f"every must be at least 1, got {options['every']}")
    compare = runs[1:] or None
    given = {k: v for k, v in {**options, "compare": compare}.items() if v != DEFAULTS[k]}
    unused = sorted(set(given) - canvas.OPTIONS)
    if unused:
        raise ValueError(f"{', '.join(unused)} {'does' if len(unused) == 1 else 'do'} not apply "
                         f"to the movie of {runs[0].name} ({canvas.DESCRIPTION})")
    taken = {k: v for k, v in options.items() if k in canvas.OPTIONS}
    if "threads" in canvas.OPTIONS:
        taken.update(threads=threads, progress=progress)
    with torch_threads(None if "threads" in canvas.OPTIONS else threads):
        stream, count, info = canvas.frames(runs, **taken)
        yield iter(progress_bar(stream, enabled=progress, total=count, desc="drawing frames",
                                unit="frame", leave=False, dynamic_ncols=True)), count, info


def movie_frames(run: RunLike, compare: RunLike | Sequence[RunLike] | None = None, *,
                 steps: int | None = None, update: int | str = "last",
                 evaluation: int | None = None, window: Window | None = None,
                 slice: str = "follow", grid: StateGrid | str | None = None,
                 vmax: float | None = None, decisions: bool = False, every: int = 1,
                 width: int | None = None, min_step: int = SOLVED_MIN_STEP,
                 threads: int | None = None, progress: bool = False) -> np.ndarray:
    """The frames of :func:`movie` as one uint8 array ``[frames, height, width, 3]``.

    Height and width are multiples of 16. For a notebook: ``plt.imshow(frames[40])``, or
    ``IPython.display.Video(vol.movie(...))`` for the whole movie; :func:`write_movie` writes
    frames you have to a file. The arguments are :func:`movie`'s.
    """
    options = dict(steps=steps, update=update, evaluation=evaluation, window=window,
                   slice=slice, grid=grid, vmax=vmax, decisions=decisions, every=every,
                   width=width, min_step=min_step)
    with _frames(_runs(run, compare), threads, progress, options) as (stream, count, _):
        return np.stack(list(stream)) if count else np.zeros((0, 16, 16, 3), dtype=np.uint8)


def movie(run: RunLike, out: str | os.PathLike | None = None,
          compare: RunLike | Sequence[RunLike] | None = None, *, steps: int | None = None,
          update: int | str = "last", evaluation: int | None = None,
          window: Window | None = None, slice: str = "follow",
          grid: StateGrid | str | None = None, vmax: float | None = None,
          decisions: bool = False, every: int = 1, fps: float | None = None,
          format: str | None = None, width: int | None = None,
          min_step: int = SOLVED_MIN_STEP, threads: int | None = None, progress: bool = False,
          info: dict | None = None) -> Path:
    """Write a movie of a run (and runs to compare, side by side) and return its path.

    Args:
        run: a run or its directory.
        out: the file; default :func:`default_output`: ``analysis/`` beside the run,
            ``movie-<run>[-vs-<other>].mp4`` (``decisions-...`` with ``decisions``).
        compare: another run (or a list), drawn beside ``run`` on the same colour scale.
        steps: frames: time steps of the rollout from the start state (the first is the start
            state; default 120); a gymnasium run's: at most this many steps of its episode
            (default all).
        update: the checkpoint whose greedy ensemble acts: ``"last"`` or an index; a box-action
            run's: the last evaluation of that update.
        evaluation: a gymnasium run's evaluation record re-simulated (its index in
            ``evaluation.jsonl``; default the last one whose weights are kept).
        window: the updates whose decision changes colour the map: ``"solved"`` (default),
            ``"all"`` or ``(step_a, step_b)``; with ``decisions``, the updates animated
            (default ``"all"``).
        slice: ``"follow"``: every frame's slice passes through the agent's current state;
            ``"fixed"``: one slice at the grid's fixed values (cheaper).
        grid: the slice's axes (a :class:`StateGrid` or a spec string); default
            :data:`SLICE_GRID` when following, the analysis grid (64 x 64, x = x_dot = 0) for
            a fixed slice or ``decisions``; a gymnasium run's: its task's grid. A box run's
            episode with ``grid`` (or ``slice="fixed"``) shows the actor's action over the
            slice instead of its traces.
        vmax: the top of the colour scale (default: the highest change fraction of any frame
            of any run shown).
        decisions: animate the decision map over training updates instead of a rollout.
        every: with ``decisions``, draw every ``every``-th update; a gymnasium run's movie,
            every ``every``-th time step.
        fps: frames per second of the file (default 15; a gymnasium run's: the
            environment's over ``every``, real time).
        format: ``"mp4"`` (H.264, yuv420p) or ``"gif"``; default from ``out``'s suffix.
        width: frame width in pixels (rounded to a multiple of 16); the height follows.
        min_step: the ``solved`` window starts no earlier than this training step (1e5).
        threads: compute threads (default torch's).
        progress: progress bars for the computation and the drawing.
        info: a dict that, if given, receives what was drawn (``frames``, ``fps``; colour
            scale, returns, window; a gymnasium run's ``episode``, its rollout).

    Returns:
        The path written. The file is written beside its destination and renamed into place,
        so an interrupted call leaves no partial movie.
    """
    first, *others = _runs(run, compare)
    canvas_of(first, decisions, grid is not None or slice == "fixed")  # refused before the
    # file's name is checked: a run no canvas draws
    path, fmt = movie_destination(out, lambda f: default_output(first, others, decisions, f),
                                  format, fps)
    options = dict(steps=steps, update=update, evaluation=evaluation, window=window,
                   slice=slice, grid=grid, vmax=vmax, decisions=decisions, every=every,
                   width=width, min_step=min_step)
    with _frames([first, *others], threads, progress, options) as (stream, count, details):
        rate = fps if fps is not None else details.get("fps", FPS)
        write_atomically(path, fmt, stream, rate)
    if info is not None:
        info.update(details, frames=count, fps=rate)
    return path


FPS = 15.0
"""The frame rate of a movie whose canvas has none of its own (the swing-up's)."""


def default_output(run: Run, compare: Sequence[Run] = (), decisions: bool = False,
                   fmt: str = "mp4") -> Path:
    """``<folder of the run>/analysis/<movie|decisions>-<run>[-vs-<other>...].<fmt>``."""
    name = "-vs-".join(r.name for r in [run, *compare])
    kind = "decisions" if decisions else "movie"
    return run.path.absolute().parent / "analysis" / f"{kind}-{name}.{fmt}"
