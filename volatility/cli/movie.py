"""``volatility movie RUN``: the agent's path through its decision space (Figures 8 and 9).

A thin layer over :func:`volatility.movie`: options are checked, the runs opened and their
windows found before anything is computed; the movie is written beside its destination and
renamed into place, while this process holds the writer lock of the destination's folder (the
one ``analyze`` and ``plot`` hold), so a second writer of that folder is refused in one line.

The run's canvas (:func:`volatility.plots.movies.canvas_of`: from how its task is driven and its
decision space) says which options apply: a gymnasium run with box actions (DDPG, SB3 SAC/TD3)
gets one evaluation episode re-simulated from its checkpoint, the walker beside its action and
critic-spread traces; one with discrete actions (SB3 DQN) one greedy episode, the environment's
frame beside the decision map with the agent's path; other options are refused in one line.
A run of one's own whose task names a gymnasium environment (``task.env_id``) is drawn the same
way, its environment made only from an id already registered (``--allow-env-module`` for a
``module:`` id): an environment registered in one's own process is drawn from Python
(:func:`volatility.movie`). ``--decisions`` draws any run's decision map during training
(a discrete run's crowd decision, a box run's actor's first action component), beside
``--compare`` runs.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
from pathlib import Path
from typing import Any

from volatility.cli.allow import add_allow_flag, env_modules
from volatility.data.records import printable
from volatility.errors import UsageError

__all__ = ["add_parser", "run_movie"]

MAX_FRAMES = 2000
""":data:`volatility.plots.movies.MAX_FRAMES` (here too, so ``--help`` does not import torch)."""
STEPS, FPS = 120, 15.0
"""The default frames and frame rate of a swing-up movie (a DDPG run's: the whole evaluation
episode, at the environment's rate)."""
FLAGS = {"compare": ("compare", "--compare"), "window": ("window", "--window"),
         "grid": ("grid", "--grid"), "fixed": ("grid", "--fixed"), "vmax": ("vmax", "--vmax"),
         "decisions": ("decisions", "--decisions"), "slice": ("slice", "--slice fixed"),
         "evaluation": ("evaluation", "--evaluation")}
"""Flags given (not at their defaults) -> the option of :func:`volatility.movie` they set and
how they are named; a canvas without that option refuses them."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``movie`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    from volatility.cli.flags import output_path

    movie = subparsers.add_parser(
        "movie",
        help="a movie of the agent's rollout over its decision-change map (Figures 8 and 9)",
        description="Roll out the greedy ensemble of one checkpoint from the start state and "
        "draw one frame per time step: the slice of state space through the agent's current "
        "state (theta x theta_dot; x and x_dot at the agent's values) coloured by the fraction "
        "of the window's updates at which the ensemble's decision there changed, a red dot at "
        "the agent and a drawing of the cart-pole; for a pixel run (swingup-pixels), also the "
        "two grey frames the agent saw at that step, enlarged. With --compare, runs side by "
        "side on one colour scale. With --decisions, the decision map over a fixed slice "
        "during training instead, one frame per update.",
    )
    movie.add_argument("run", help="a run directory")
    movie.add_argument("--compare", nargs="+", default=None, metavar="RUN",
                       help="run directories drawn beside RUN, on the same colour scale "
                       "(swing-up movies, and --decisions of any run)")
    movie.add_argument("--steps", type=int, default=None,
                       help="frames: time steps of the rollout, the start state first "
                       f"(default {STEPS}, as in the paper; at most {MAX_FRAMES}, one evaluation "
                       "episode). Each frame of a following slice is a slice analysis of the "
                       "window: 120 frames of a 20-member run take about a minute on two "
                       "cores, and the time grows with the frames. DDPG runs: the first "
                       "STEPS time steps of the episode (default all)")
    movie.add_argument("--update", default="last", metavar="last|N",
                       help="the checkpoint that acts: last (default) or an update index "
                       "(negative counts from the end); DDPG runs: the last evaluation of "
                       "update N")
    movie.add_argument("--evaluation", type=int, default=None, metavar="INDEX",
                       help="DDPG runs: the evaluation record re-simulated, by its index in "
                       "evaluation.jsonl (negative counts from the end; default: the last "
                       "one whose weights are kept)")
    movie.add_argument("--window", default=None, metavar="solved|all|A:B",
                       help="updates whose decision changes colour the map (default solved: "
                       "from the first solve and step 1e5 to the end); with --decisions, the "
                       "updates animated (default all)")
    movie.add_argument("--slice", choices=["follow", "fixed"], default="follow",
                       help="follow: each frame's slice passes through the agent's state "
                       "(default); fixed: one slice at --fixed values (cheaper)")
    movie.add_argument("--grid", default=None, metavar="SPEC",
                       help="the slice's axes, NAME=LOW:HIGH:POINTS,NAME=... (default "
                       "theta=-pi:pi:32,theta_dot=-10:10:32 when following, 64 x 64 otherwise); "
                       "a grid whose working set exceeds the analysis memory budget "
                       "(VOLATILITY_MEMORY_GIB, default 4) is refused before computing")
    movie.add_argument("--fixed", default=None, metavar="SPEC",
                       help="with --slice fixed or --decisions: the other variables, "
                       "NAME=VALUE,... (default x=0,x_dot=0)")
    movie.add_argument("--decisions", action="store_true",
                       help="animate the decision map over the training updates (any run: a "
                       "discrete run's crowd decision, a box run's actor's first action)")
    movie.add_argument("--every", type=int, default=1, metavar="K",
                       help="with --decisions: one frame every K updates (default 1; at most "
                       f"{MAX_FRAMES} frames); DDPG runs: one frame every K time steps")
    movie.add_argument("--vmax", type=float, default=None,
                       help="top of the colour scale (default: the highest change fraction "
                       "shown)")
    movie.add_argument("--fps", type=float, default=None,
                       help=f"frames per second (default {FPS:g}; DDPG runs: the environment's, "
                       "50 for the walker, over --every: real time)")
    movie.add_argument("--format", choices=["mp4", "gif"], default=None,
                       help="mp4 (H.264, yuv420p; default) or gif; default from --out's suffix")
    movie.add_argument("--width", type=int, default=None, metavar="PX",
                       help="frame width in pixels, rounded to a multiple of 16 (default 560 "
                       "per run shown + 112; DDPG runs 1216)")
    movie.add_argument("--out", default=None, type=output_path,
                       help="the file, or an existing folder to write the default name into "
                       "(default: analysis/ beside RUN, e.g. "
                       "runs/analysis/movie-<run>[-vs-<run>].mp4)")
    movie.add_argument("--threads", type=int, default=None, metavar="N",
                       help="compute threads (default: torch's thread count)")
    movie.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_allow_flag(movie)
    movie.set_defaults(handler=run_movie)
    return movie


def _check(args: argparse.Namespace) -> None:
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be at least 1, got {args.steps}")
    if args.steps is not None and args.steps > MAX_FRAMES and not args.decisions:
        raise UsageError(f"--steps {args.steps}: a movie has at most {MAX_FRAMES} frames (one "
                         "evaluation episode); each frame of a following slice is a slice "
                         "analysis of the window, so give fewer --steps")
    if args.every < 1:
        raise UsageError(f"--every must be at least 1, got {args.every}")
    if args.fps is not None:
        from volatility.plots.video import check_fps

        try:
            check_fps(args.fps, "--fps")
        except ValueError as error:
            raise UsageError(str(error)) from None
    if args.vmax is not None and not (math.isfinite(args.vmax) and args.vmax > 0):
        raise UsageError(f"--vmax must be a positive number, got {args.vmax}")
    if args.width is not None and not 320 <= args.width <= 7680:
        raise UsageError(f"--width must lie in 320..7680 pixels, got {args.width}")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    if args.fixed and args.slice == "follow" and not args.decisions:
        raise UsageError("--fixed sets the slice of --slice fixed or --decisions; a following "
                         "slice takes the agent's values: add --slice fixed")
    if args.update != "last":
        try:
            int(args.update)
        except ValueError:
            raise UsageError(f"--update {args.update!r}: give last or an update index such "
                             "as 1500 or -1") from None


def _destination(args: argparse.Namespace, runs: list) -> tuple[Path, str]:
    """The movie file and its format; an existing folder as --out takes the default name."""
    from volatility.plots.movies import default_output

    given = Path(args.out) if args.out else None
    if given is not None and given.is_dir():
        fmt = args.format or "mp4"
        return given / default_output(runs[0], runs[1:], args.decisions, fmt).name, fmt
    if given is not None and given.exists() and not given.is_file():
        raise UsageError(f"--out {given} exists and is not a file or a folder: choose another "
                         "--out")
    fmt = args.format or (given.suffix.lstrip(".").lower() if given else "mp4")
    if fmt not in ("mp4", "gif"):
        raise UsageError(f"--out {args.out!r}: the file must end in .mp4 or .gif (or give "
                         "--format, or give an existing folder)")
    out = given if given is not None else default_output(runs[0], runs[1:], args.decisions,
                                                         fmt)
    blocker = next((p for p in [out.parent, *out.parent.parents] if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise UsageError(f"--out {out}: {blocker} is not a folder, so the movie cannot go there: "
                         "choose another --out")
    return out, fmt


def _write_failure(out: Path, error: OSError) -> str:
    where = error.filename or out
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        return (f"cannot write {where}: no space left on device; nothing was written: free some "
                "space or choose another --out")
    return (f"cannot write {where}: {error.strerror or error}; nothing was written: choose "
            "another --out")


def _empty_window(error: Exception, runs: list, window) -> str:
    """The window error, with advice that can be followed."""
    short = [r for r in runs if r.complete_updates < 2]
    if short:
        run = short[0]
        fix = "train it longer" if run.status == "complete" else \
            "wait for its next flush, or train it longer"
        return (f"{run.name} has {run.complete_updates} complete update and a decision change "
                f"needs two, so no --window can show one: {fix}")
    return str(error)


def run_movie(args: argparse.Namespace) -> int:
    """Run ``volatility movie`` (``args`` from :func:`volatility.cli.main.build_parser`): the
    run's environment is made only from a registered id, importing no module but those of
    ``--allow-env-module``."""
    with env_modules(args):
        return _run_movie(args)


def _run_movie(args: argparse.Namespace) -> int:
    import sys
    import warnings

    from volatility.data.outputs import clean_stale, output_lock
    from volatility.data.records import RunError
    from volatility.data.runs import open_run
    from volatility.data.windows import parse_window
    from volatility.plots.movies import canvas_of, movie
    from volatility.stats.rollout import ResimulationWarning

    _check(args)
    window = None
    if args.window is not None:
        try:
            window = parse_window(args.window)
        except ValueError as error:
            raise UsageError(f"--window: {error}") from None
    try:
        first = open_run(args.run)
        canvas = canvas_of(first, args.decisions,
                           bool(args.grid or args.fixed or args.slice == "fixed"))
    except (RunError, ValueError) as error:
        raise UsageError(str(error)) from None
    given = [flag for key, (option, flag) in FLAGS.items()
             if option not in canvas.OPTIONS and getattr(args, key) not in (None, False, "follow")]
    if given:
        raise UsageError(f"{', '.join(given)} {'does' if len(given) == 1 else 'do'} not apply "
                         f"to the movie of {first.name} ({canvas.DESCRIPTION}): {canvas.CHOOSE}")
    if args.evaluation is not None and args.update != "last":
        raise UsageError("give --evaluation or --update, not both: each chooses the episode")
    try:
        runs = [first, *(open_run(p) for p in args.compare or [])]
    except RunError as error:
        raise UsageError(str(error)) from None
    out, fmt = _destination(args, runs)
    try:
        flags = getattr(canvas, "grid_from_flags", None)  # a canvas that draws a slice
        grid = flags and flags(runs[0], args.grid, args.fixed, args.slice, args.decisions)
    except ValueError as error:
        raise UsageError(f"--grid/--fixed: {error}") from None
    info: dict = {}
    with output_lock(out.parent), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResimulationWarning)
        clean_stale(out.parent)  # what killed writers left there (a movie's temporary file)
        with _movie_faults(runs, out, window):
            path = movie(runs[0], out, runs[1:] or None, steps=args.steps,
                         update=args.update if args.update == "last" else int(args.update),
                         evaluation=args.evaluation, window=window, slice=args.slice,
                         grid=grid, vmax=args.vmax, decisions=args.decisions, every=args.every,
                         fps=args.fps, format=fmt, width=args.width, threads=args.threads,
                         progress=not args.no_progress, info=info)
    for line in LINES[canvas.__name__](runs, args, info, path, fmt):
        print(printable(line))
    for warning in caught:
        if issubclass(warning.category, ResimulationWarning):
            print(printable(f"warning: {warning.message}"), file=sys.stderr)
    return 0


def _map_lines(runs: list, args: argparse.Namespace, info: dict, path: Path, fmt: str) -> list:
    """What a swing-up movie drew."""
    lines = [f"wrote {path}: {info['frames']} frames, {fmt}"]
    if args.decisions:
        spans = ", ".join(f"{r.name} updates {a}-{b}" for r, (a, b) in zip(runs, info["updates"]))
        return [*lines, f"decision maps of {spans} (every {args.every})"]
    steps = STEPS if args.steps is None else args.steps
    for run, ret, top in zip(runs, info["returns"], info["max_change_fraction"]):
        lines.append(f"  {run.name}: return over the {steps} steps {ret:+.0f}, highest change "
                     f"fraction {top:.3f}")
    return [*lines, f"colour scale 0..{info['vmax']:.4g} (window {info['window']})"]


def _gym_lines(runs: list, args: argparse.Namespace, info: dict, path: Path, fmt: str) -> list:
    """What the movie of a gymnasium run with discrete actions drew."""
    (run,), episode = runs, info["episode"]
    recorded = episode.attrs["recorded_return"]
    versus = "" if recorded != recorded else f", recorded {recorded:+.2f}"
    return [f"wrote {path}: {info['frames']} frames at {info['fps']:g} fps, {fmt}",
            f"  {run.name}: update {episode.attrs['update']}, env seed "
            f"{episode.attrs['env_seed']}: return {episode.attrs['return']:+.2f} over "
            f"{episode.sizes['time'] - 1} steps{versus}"]


def _walker_lines(runs: list, args: argparse.Namespace, info: dict, path: Path, fmt: str
                  ) -> list:
    """What the movie of a gymnasium run with box actions drew."""
    (run,), episode = runs, info["episode"]
    if episode.attrs["evaluation"] < 0:
        return [f"wrote {path}: {info['frames']} frames at {info['fps']:g} fps, {fmt}",
                f"  {run.name}: update {episode.attrs['update']}, env seed "
                f"{episode.attrs['env_seed']} (no evaluation record): return "
                f"{info['return']:+.2f} over {episode.sizes['time'] - 1} steps"]
    return [f"wrote {path}: {info['frames']} frames at {info['fps']:g} fps, {fmt}",
            f"  {run.name}: evaluation {episode.attrs['evaluation']} (episode "
            f"{episode.attrs['episode']}, update {episode.attrs['update']}, env seed "
            f"{episode.attrs['env_seed']}): re-simulated return {info['return']:+.2f} over "
            f"{episode.sizes['time'] - 1} steps, recorded {info['recorded_return']:+.2f}"]


LINES = {"volatility.plots.canvases.swingup": _map_lines,
         "volatility.plots.canvases.gym_env": _gym_lines,
         "volatility.plots.canvases.walker": _walker_lines}
"""What ``volatility movie`` prints, by the canvas that drew the movie."""


@contextlib.contextmanager
def _movie_faults(runs: list, out: Path, window: Any):
    """A movie's faults as one-line UsageErrors: writing the file says "cannot write", a run or
    an option its message, any other OSError is a read error of the runs."""
    from volatility.data.records import RunError
    from volatility.data.windows import EmptyWindowError, NeverSolvedError
    from volatility.plots.video import MovieWriteError

    try:
        yield
    except NeverSolvedError as error:
        raise UsageError(f"{error}: choose --window all or --window A:B") from None
    except EmptyWindowError as error:
        raise UsageError(_empty_window(error, runs, window)) from None
    except MovieWriteError as error:  # only writing the file says "cannot write"
        raise UsageError(_write_failure(out, error)) from None
    except (RunError, ValueError) as error:
        raise UsageError(str(error)) from None
    except OSError as error:  # anything else is reading: a run's store
        names = ", ".join(str(r.path) for r in runs)
        raise UsageError(f"cannot read {names} ({error.strerror or error}): a read error; "
                         "nothing was written") from None
