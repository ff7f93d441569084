"""Movies of the agent's path through its decision space (the paper's Figures 8 and 9).

A movie rolls the greedy ensemble of one checkpoint out from the start state (the evaluation
protocol) and draws one frame per time step: the 2-D slice of state space through the agent's
current state (``theta x theta_dot`` by default, the other variables at the agent's values),
coloured by the fraction of updates in the window at which the ensemble's decision there
changed, with a red dot at the agent and a drawing of the cart-pole beneath::

    import volatility as vol

    path = vol.movie("runs/swingup-crowdq-e1-s3", compare="runs/swingup-crowdq-e20-s3",
                     out="fig8-9.mp4")            # side by side, one colour scale
    frames = vol.movie_frames("runs/swingup-crowdq-e20-s3", steps=30)   # [30, H, W, 3] uint8
    traj = vol.trajectory(run, steps=120)                               # the states, as xarray
    maps = vol.slice_change_fraction(run, traj_states)                  # (frame, theta_dot, theta)

``decisions=True`` animates instead how the decision map over a fixed slice evolves during
training (one frame per update, or every ``every``-th). The change maps of all frames are
computed together, a chunk of updates at a time, by a compiled kernel
(:mod:`volatility.data.models.mlp_kernel`) for the swing-up's network shape and by batched torch code for
any other network. Frames are drawn off-screen (Agg) and written as H.264 MP4 (yuv420p) or GIF;
every frame size is a multiple of 16.

A movie has at most :data:`MAX_FRAMES` frames. Failures say which side failed: reading a run
(a damaged or unreadable store) raises :class:`~volatility.data.records.RunError` naming it; writing
the file (no space left, an unwritable folder, ffmpeg failing) raises :class:`MovieWriteError`,
an ``OSError``, and leaves any earlier file at the destination as it was.
"""

from __future__ import annotations

import errno
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from agents.algorithms.crowdq import vote
from volatility.data.grid import UNITS, StateGrid
from volatility.stats.metrics import SOLVED_MIN_STEP, Window, select_window, window_spec
from volatility.stats.qvalues import _uses_fast_path, iter_q_values
from volatility.data.records import RunError
from volatility.data.runs import Run, evaluate_networks, open_run

__all__ = ["trajectory", "slice_change_fraction", "movie_frames", "movie", "write_movie",
           "default_output", "MovieWriteError",
           "SLICE_GRID", "FORMATS", "MAX_FRAMES"]

SLICE_GRID = "theta=-pi:pi:32,theta_dot=-10:10:32"
"""The default slice of a movie that follows the agent: every frame is a new slice, so every
frame costs a whole analysis of the window; 32 x 32 keeps a 120-frame movie of a 20-member run
near a minute on two cores (``benchmarks/bench_movie.py``). ``--slice fixed`` defaults to the
analysis grid (64 x 64), computed once."""
FORMATS = ("mp4", "gif")
MAX_FRAMES = 2000
"""The most frames a movie may have: a rollout of one whole evaluation episode (2000 steps), or
2000 updates of a decisions movie. Every frame of a slice that follows the agent costs a whole
slice analysis of the window (120 frames of a 20-member run: about a minute on two cores), so
more would run for hours; a decisions movie of a longer run takes ``every``."""
DPI = 100
_CHUNK_BYTES = 64 << 20

RunLike = Run | str | os.PathLike


class MovieWriteError(OSError):
    """The movie file could not be written (no space left, an unwritable folder, ffmpeg
    failing): ``errno``, ``strerror`` (one line) and ``filename`` (the destination) say what;
    nothing was written and an earlier file at the destination is unchanged."""


_READ_FAILURES = (OSError, RuntimeError, ValueError, KeyError, EOFError)
"""What zarr and its codecs raise on a damaged or unreadable chunk (a zstd frame that does not
decode is a RuntimeError, a chunk of the wrong size a ValueError, an unreadable file an
OSError)."""


@contextmanager
def _reading(run: Run, what: str = "checkpoints.zarr") -> Iterator[None]:
    """Report a failure to read ``run``'s store as a read error naming the run (RunError)."""
    try:
        yield
    except RunError:
        raise
    except _READ_FAILURES as error:
        lines = str(error).strip().splitlines()
        detail = f": {lines[-1].strip()}" if lines else ""
        raise RunError(f"cannot read {run.path / what} ({type(error).__name__}{detail}): a "
                       "read error, the run's store is damaged or unreadable") from None


_END = object()


def _read_stream(run: Run, items) -> Iterator:
    """``items``, each one produced inside :func:`_reading` (lazy reads of the run's store)."""
    iterator = iter(items)
    while True:
        with _reading(run):
            item = next(iterator, _END)
        if item is _END:
            return
        yield item


def _read_steps(run: Run) -> None:
    """Read the run's update steps now (cached), so a damaged store is a read error."""
    with _reading(run):
        run.steps  # noqa: B018


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


def _physics(run: Run):
    from agents.tasks.swingup.physics import SwingUpPhysics

    if run.task != "swingup" or tuple(run.state_variables) != ("x", "x_dot", "theta",
                                                               "theta_dot"):
        raise RunError(f"{run.name} is a {run.task!r} run: movies roll the agent out in the "
                       "cart-pole swing-up simulator, so they need a swingup run")
    env = run.meta.get("environment") or {}
    values = env.get("physics") or run.config.get("physics") or {}
    try:
        return SwingUpPhysics(**values)
    except TypeError as error:
        raise RunError(f"{run.path / 'run.json'}: physics {values} is not understood "
                       f"({error}); the file is corrupt or from a newer version") from None


def _resolve_update(run: Run, update: int | str) -> int:
    n = run.complete_updates
    if update in ("last", None):
        return n - 1
    try:
        value = int(update)
    except (TypeError, ValueError):
        raise ValueError(f"update {update!r}: give 'last' or an update index "
                         f"(0..{n - 1}, negative counts from the end)") from None
    if not -n <= value < n:
        raise ValueError(f"update {value} is outside 0..{n - 1} ({run.name} has {n} complete "
                         "updates)")
    return value % n


# --- the rollout ------------------------------------------------------------------------------


def trajectory(run: RunLike, update: int | str = "last", steps: int = 120) -> xr.Dataset:
    """The greedy ensemble of checkpoint ``update`` driven from the start state for ``steps``.

    The evaluation protocol of training (:func:`agents.tasks.swingup.evaluation.evaluate`, the run's
    physics, the training vote over members). Returns a Dataset along ``time`` (0 = the start
    state, ``steps + 1`` entries) with one variable per state variable, ``action`` (the action
    taken at that time; NaN at the last) and ``reward`` (received on arriving; NaN at 0);
    attrs ``run``, ``update``, ``step`` and ``return`` (the sum of the rewards).
    """
    from agents.tasks.swingup.evaluation import evaluate

    run = _open(run)
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    physics = _physics(run)
    _read_steps(run)
    index = _resolve_update(run, update)
    with _reading(run):
        net = run.network(index)
    actions_taken: list[float] = []
    values = torch.tensor(run.actions, dtype=torch.float64)

    def policy(states: torch.Tensor) -> torch.Tensor:
        q = net(states.to(torch.float32))  # [member, n, action]
        chosen = values[vote(q.movedim(0, -2))]
        actions_taken.append(float(chosen[0]))
        return chosen

    result = evaluate(policy, 1, steps, physics, record_states=True)
    states = result.states[:, 0].numpy()
    rewards = _rewards(states[1:, run.state_variables.index("theta")])
    data = {name: ("time", states[:, k]) for k, name in enumerate(run.state_variables)}
    data["action"] = ("time", np.append(actions_taken, np.nan))
    data["reward"] = ("time", np.concatenate([[np.nan], rewards]))
    return xr.Dataset(data, coords={"time": np.arange(steps + 1)},
                      attrs={"run": run.name, "update": index, "step": int(run.steps[index]),
                             "return": float(result.returns[0]), "ensemble_size":
                             run.ensemble_size, "seed": run.seed})


def _rewards(theta: np.ndarray) -> np.ndarray:
    from agents.tasks.swingup.batch import reward

    return np.asarray(reward(np.asarray(theta)), dtype=np.float64)


# --- change maps over many slices -------------------------------------------------------------


def _slice_grid(run: Run, grid: StateGrid | str | None, default: str) -> StateGrid:
    if isinstance(grid, StateGrid):
        grid.check(run.state_variables)
        return grid
    return StateGrid.parse(grid or default, None, run.state_variables)


def _fast_parts(run: Run, params: list[torch.Tensor], grid: StateGrid, fixed: np.ndarray,
                fixed_names: Sequence[str]) -> list[np.ndarray]:
    """The kernel's outer-sum pieces (:func:`volatility.data.models.mlp_kernel.slice_decision_changes`)."""
    spec = run.network_spec
    w0, b0, w1, b1 = (p.numpy() for p in params)  # [c, M, in, H], [c, M, H], [c, M, H, 1], ...
    index = dict(zip(run.state_variables, spec.state_inputs))
    scale = dict(zip(run.state_variables, spec.state_scales))
    first, second = grid.names
    frame_part = np.broadcast_to(b0[:, :, None, :], (*b0.shape[:2], len(fixed), b0.shape[2]))
    frame_part = frame_part.copy()
    for k, name in enumerate(fixed_names):
        frame_part += (fixed[:, k] / scale[name])[None, None, :, None] * w0[:, :, None,
                                                                             index[name], :]
    rows = grid.coords[second] / scale[second]
    row_part = rows[None, None, :, None] * w0[:, :, None, index[second], :]
    actions = np.asarray(spec.actions) / spec.action_scale
    action_part = actions[None, None, :, None] * w0[:, :, None, spec.action_index, :]
    columns = grid.coords[first] / scale[first]
    column_part = w0[:, :, index[first], :, None] * columns[None, None, None, :]
    return [frame_part, row_part, action_part, column_part, w1[..., 0], b1[..., 0]]


def _generic_decisions(run: Run, params: list[torch.Tensor], states: torch.Tensor
                       ) -> np.ndarray:
    """Ensemble decision indices ``[c, P]`` of a chunk of updates at states ``[P, S]``."""
    c, members = params[0].shape[:2]
    flat = [p.reshape(c * members, *p.shape[2:]) for p in params]
    q = evaluate_networks(run.network_spec, flat, states)  # [c*M, A, P]
    q = q.view(c, members, q.shape[-2], q.shape[-1]).permute(0, 3, 1, 2)  # [c, P, M, A]
    return vote(q).numpy()


def slice_change_fraction(run: RunLike, states: np.ndarray | xr.Dataset,
                          grid: StateGrid | str | None = None, window: Window = "solved", *,
                          min_step: int = SOLVED_MIN_STEP, threads: int | None = None,
                          progress: bool = False) -> xr.DataArray:
    """Per state: the change fraction over the slice of state space through that state.

    Args:
        run: a run (or its path).
        states: ``[frames, S]`` states (or a :func:`trajectory` Dataset); the grid's two axes
            vary over the slice, every other variable takes the state's value.
        grid: the slice's two axes, a :class:`StateGrid` or a spec such as
            ``theta=-pi:pi:32,theta_dot=-10:10:32`` (its fixed values are ignored);
            default :data:`SLICE_GRID`.
        window: the updates whose consecutive decisions are compared
            (:func:`volatility.select_window`).
        min_step: the ``solved`` window starts no earlier than this training step (the
            paper's 1e5; lower it for short runs).
        threads: compute threads (default: torch's thread count).
        progress: show a progress bar over the window's updates.

    Returns:
        float DataArray ``(frame, <axis 2>, <axis 1>)``: the fraction of the window's
        consecutive update pairs at which the ensemble decision differed, the same quantity as
        :func:`volatility.change_fraction` per slice. Attributes name the run, window and grid;
        ``frame`` has the states as coordinates.
    """
    run = _open(run)
    grid = _slice_grid(run, grid, SLICE_GRID)
    if isinstance(states, xr.Dataset):
        states = np.stack([states[v].values for v in run.state_variables], axis=-1)
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    if states.ndim != 2 or states.shape[1] != len(run.state_variables):
        raise ValueError(f"states must be [frames, {len(run.state_variables)}] "
                         f"({', '.join(run.state_variables)}), got {states.shape}")
    _read_steps(run)
    index = select_window(run, window, min_step)
    counts = _change_counts(run, grid, states, index, threads, progress)
    fraction = counts / (len(index) - 1)
    first, second = grid.names
    coords: dict = {"frame": np.arange(len(states))}
    for k, name in enumerate(run.state_variables):
        coords[f"state_{name}"] = ("frame", states[:, k])
    for name, values in grid.coords.items():
        coords[name] = (name, values, {"units": grid.units(name)})
    return xr.DataArray(
        fraction, dims=("frame", second, first), coords=coords, name="change_fraction",
        attrs={"long_name": "fraction of updates at which the decision changed",
               "run": run.name, "ensemble_size": run.ensemble_size, "seed": run.seed,
               "window": window_spec(window) if not isinstance(window, str) else window,
               "window_updates": len(index), "first_update": int(index[0]),
               "last_update": int(index[-1]), "grid": grid.spec})


def _change_counts(run: Run, grid: StateGrid, states: np.ndarray, index: np.ndarray,
                   threads: int | None, progress: bool) -> np.ndarray:
    from volatility.data.models.mlp_kernel import slice_decision_changes

    n2, n1 = grid.shape
    frames = len(states)
    members, n_actions = run.ensemble_size, len(run.actions)
    fixed_names = [v for v in run.state_variables if v not in grid.names]
    fixed_cols = [run.state_variables.index(v) for v in fixed_names]
    fast = _uses_fast_path(run.network_spec)
    hidden = run.network_spec.layers[0][1]
    per_update = 4 * members * max(frames * hidden, n_actions * frames * n2 * n1 * (not fast))
    chunk = max(1, min(50, _CHUNK_BYTES // max(1, per_update)))
    counts = np.zeros((frames, n2, n1), dtype=np.int32)
    previous = np.full((frames, n2, n1), -1, dtype=np.int8)
    flat_states = None
    if not fast:  # every frame's slice: the grid's states with the frame's fixed values
        slices = np.repeat(grid.states()[None], frames, axis=0)
        slices[..., fixed_cols] = states[:, None, None, fixed_cols]
        flat_states = torch.tensor(slices.reshape(-1, states.shape[1]), dtype=torch.float32)
    bar = _bar(len(index), progress, f"{run.name}: decision changes")
    workers = torch.get_num_threads() if threads is None else int(threads)
    if workers < 1:
        raise ValueError("threads must be >= 1")
    with _numba_threads(workers):
        for start in range(0, len(index), chunk):
            with _reading(run):
                params = run.parameters(index[start:start + chunk])
            if fast:
                parts = _fast_parts(run, params, grid, states[:, fixed_cols], fixed_names)
                slice_decision_changes(*parts, run.network_spec.activation, previous, counts)
            else:
                decisions = _generic_decisions(run, params, flat_states).reshape(
                    -1, frames, n2, n1).astype(np.int8)
                for d in decisions:
                    counts += (previous >= 0) & (previous != d)
                    previous[:] = d
            bar.update(len(params[0]))
    bar.close()
    return counts


@contextmanager
def _numba_threads(n: int) -> Iterator[None]:
    """Run numba's parallel loops on ``n`` threads (at most numba's pool) for a while."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _bar(total: int, enabled: bool, description: str):
    from volatility.progress import progress_bar

    return progress_bar(total=total, enabled=enabled, desc=description, unit="update",
                        leave=False, dynamic_ncols=True)


# --- drawing ----------------------------------------------------------------------------------


def _size(width: int | None, panels: int) -> tuple[int, int]:
    """Frame width and height in pixels, both multiples of 16."""
    if width is None:
        width = 560 * panels + 112
    width = max(320, int(round(width / 16)) * 16)
    height = int(round(width / (560 * panels + 112) * 640 / 16)) * 16
    return width, max(224, height)


_ACTION_COLOURS = {-1.0: "#3b6fb6", 0.0: "#bdbdbd", 1.0: "#e08a2c"}
_SYMBOLS = {"x": "x", "x_dot": "ẋ", "theta": "θ", "theta_dot": "θ̇"}


def _state_text(run: Run, state: np.ndarray) -> str:
    parts = []
    for name, value in zip(run.state_variables, state):
        unit = UNITS.get(name, "")
        parts.append(f"{_SYMBOLS.get(name, name)} = {value:+.2f} {unit}".rstrip())
    return ", ".join(parts)


def _wrap(name: str, value: float) -> float:
    if name == "theta":
        return (value + math.pi) % (2 * math.pi) - math.pi
    return value


class _Canvas:
    """One figure, redrawn in place for every frame (much faster than a figure per frame).

    Per run shown, a map (top) and a small axes beneath it (the cart-pole, or the evaluation
    curve); with ``colourbar``, one colour bar right of the maps, shared by all of them.
    """

    def __init__(self, panels: int, width: int | None, colourbar: bool, below: str = "cart"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.width, self.height = _size(width, panels)
        # Lay out at the default size in "base pixels", then scale the dpi: text and lines
        # keep their proportions at any width.
        w, h = 560 * panels + 112, 640
        dpi = DPI * self.width / w
        self.figure = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.figure)
        left, gap = 85, 95
        right = 110 if colourbar else 30
        panel = (w - left - right - gap * (panels - 1)) / panels
        curve = below == "curve"
        top = h - (115 if curve else 95)
        map_bottom = 255 if curve else 215
        low, low_height = (55, 125) if curve else (4, 120)
        self.maps, self.carts = [], []
        for p in range(panels):
            x0 = (left + p * (panel + gap)) / w
            self.maps.append(self.figure.add_axes(
                (x0, map_bottom / h, panel / w, (top - map_bottom) / h)))
            self.carts.append(self.figure.add_axes((x0, low / h, panel / w, low_height / h)))
        self.colourbar_axes = self.figure.add_axes(
            ((w - right + 20) / w, map_bottom / h, 16 / w, (top - map_bottom) / h)
        ) if colourbar else None
        self.title = self.figure.suptitle("", fontsize=12, y=1 - 12 / h, va="top")

    def animate(self, artists: list) -> None:
        """Draw everything but ``artists`` once; frames then redraw only those (blitting)."""
        self.artists = [*artists, self.title]
        for artist in self.artists:
            artist.set_animated(True)
        canvas = self.figure.canvas
        canvas.draw()
        self.background = canvas.copy_from_bbox(self.figure.bbox)

    def frame(self) -> np.ndarray:
        canvas = self.figure.canvas
        canvas.restore_region(self.background)
        for artist in self.artists:
            self.figure.draw_artist(artist)
        image = np.asarray(canvas.buffer_rgba())[..., :3]
        return np.ascontiguousarray(image[: self.height, : self.width])


class _FollowMovie:
    """Frames of runs rolled out side by side over their (moving or fixed) change maps."""

    def __init__(self, runs: list[Run], paths: list[xr.Dataset], maps: list[xr.DataArray],
                 grid: StateGrid, vmax: float, width: int | None, follow: bool):
        from agents.tasks.swingup.gym_env import render_state

        self.render_state = render_state
        self.runs, self.paths, self.maps, self.grid = runs, paths, maps, grid
        self.physics = [_physics(run) for run in runs]
        self.canvas = _Canvas(len(runs), width, colourbar=True)
        first, second = grid.names
        lo1, hi1 = grid.coords[first][[0, -1]]
        lo2, hi2 = grid.coords[second][[0, -1]]
        self.images, self.dots, self.cart_images, self.labels = [], [], [], []
        for k, (run, ax, change) in enumerate(zip(runs, self.canvas.maps, maps)):
            image = ax.imshow(change.values[0], origin="lower", extent=(lo1, hi1, lo2, hi2),
                              aspect="auto", cmap="viridis", vmin=0.0, vmax=vmax,
                              interpolation="nearest")
            dot = ax.scatter([0], [0], s=70, c="red", edgecolors="white", linewidths=1.2,
                             zorder=3)
            ax.set_xlabel(grid.label(first))
            ax.set_ylabel(grid.label(second))
            size = "single Q-learner" if run.ensemble_size == 1 else "ensemble"
            ax.set_title(f"N_e = {run.ensemble_size} ({size}), seed {run.seed}\nupdate "
                         f"{paths[k].attrs['update']}, window {change.attrs['window']} "
                         f"({change.attrs['window_updates']} updates)", fontsize=9)
            cart_ax = self.canvas.carts[k]
            cart_ax.set_axis_off()
            # The state goes above the drawing, not over the map (where it hid the dot).
            # (1 + 20/120: a gap, so an upright pole does not touch it)
            label = cart_ax.text(0.5, 1 + 20 / 120, "", transform=cart_ax.transAxes,
                                 va="bottom", ha="center", fontsize=8)
            cart = cart_ax.imshow(self._cart(k, 0))
            self.images.append(image)
            self.dots.append(dot)
            self.cart_images.append(cart)
            self.labels.append(label)
        bar = self.canvas.figure.colorbar(self.images[0], cax=self.canvas.colourbar_axes)
        bar.set_label("fraction of updates in the window at which the decision changed",
                      fontsize=8)
        fixed = ", ".join(f"{_SYMBOLS.get(v, v)} = {x:g}" for v, x in grid.fixed.items())
        self.where = ("slice through the agent's state" if follow
                      else f"fixed slice ({fixed or 'defaults'})")
        self.canvas.animate([*self.images, *self.dots, *self.labels, *self.cart_images])

    def _cart(self, k: int, t: int) -> np.ndarray:
        state = [float(self.paths[k][v].values[t]) for v in self.runs[k].state_variables]
        return self.render_state(state, self.physics[k], width=320, height=128)

    def __len__(self) -> int:
        return min(p.sizes["time"] for p in self.paths)

    def draw(self, t: int) -> np.ndarray:
        first, second = self.grid.names
        for k, run in enumerate(self.runs):
            path = self.paths[k]
            change = self.maps[k]
            self.images[k].set_data(change.values[min(t, change.sizes["frame"] - 1)])
            x = _wrap(first, float(path[first].values[t]))
            y = _wrap(second, float(path[second].values[t]))
            lo1, hi1 = self.grid.coords[first][[0, -1]]
            lo2, hi2 = self.grid.coords[second][[0, -1]]
            self.dots[k].set_offsets([[min(max(x, lo1), hi1), min(max(y, lo2), hi2)]])
            state = np.array([path[v].values[t] for v in run.state_variables])
            rewards = path["reward"].values[1:t + 1]
            self.labels[k].set_text(f"{_state_text(run, state)};  return so far "
                                    f"{np.nansum(rewards):+.0f}")
            self.cart_images[k].set_data(self._cart(k, t))
        seconds = t * self.physics[0].substeps * self.physics[0].substep_duration
        self.canvas.title.set_text(f"time step {t} ({seconds:.2f} s) — {self.where}")
        return self.canvas.frame()


class _DecisionMovie:
    """Frames of the ensemble decision map over a fixed slice, one per chosen update."""

    def __init__(self, runs: list[Run], grid: StateGrid, updates: list[np.ndarray],
                 width: int | None, threads: int | None, progress: bool):
        from matplotlib.colors import ListedColormap

        self.runs, self.grid, self.updates = runs, grid, updates
        self.threads, self.progress = threads, progress
        self.canvas = _Canvas(len(runs), width, colourbar=False, below="curve")
        self.actions = [float(a) for a in runs[0].actions]
        colours = [_ACTION_COLOURS.get(a, "#777777") for a in self.actions]
        self.cmap = ListedColormap(colours)
        first, second = grid.names
        lo1, hi1 = grid.coords[first][[0, -1]]
        lo2, hi2 = grid.coords[second][[0, -1]]
        self.images, self.labels, self.markers = [], [], []
        n2, n1 = grid.shape
        for k, (run, ax) in enumerate(zip(runs, self.canvas.maps)):
            image = ax.imshow(np.zeros((n2, n1, 4)), origin="lower",
                              extent=(lo1, hi1, lo2, hi2), aspect="auto",
                              interpolation="nearest")
            ax.set_xlabel(grid.label(first))
            ax.set_ylabel(grid.label(second))
            ax.set_title(f"N_e = {run.ensemble_size}, seed {run.seed}", fontsize=9)
            self.images.append(image)
            self.labels.append(ax.text(0.01, 0.99, "", transform=ax.transAxes, va="top",
                                       fontsize=8, color="black",
                                       bbox={"facecolor": "white", "alpha": 0.7, "pad": 2,
                                             "edgecolor": "none"}))
            curve = self.canvas.carts[k]
            evaluations = run.evaluations
            curve.plot(evaluations["step"].values, evaluations["return"].values, lw=0.8,
                       color="0.3")
            curve.axhline(run.solved_threshold, ls="--", lw=0.6, color="0.5")
            curve.set_xlabel("training steps", fontsize=8)
            curve.set_ylabel("eval. return", fontsize=8)
            curve.tick_params(labelsize=7)
            self.markers.append(curve.axvline(0, color="red", lw=1))
        from matplotlib.patches import Patch

        handles = [Patch(color=c, label=f"push {a:+g}" if a else "no push")
                   for a, c in zip(self.actions, colours)]
        self.canvas.figure.legend(handles=handles, ncol=len(handles), loc="upper center",
                                  bbox_to_anchor=(0.5, 1 - 40 / 640),
                                  fontsize=8, frameon=False,
                                  title="ensemble decision (lighter: smaller majority)",
                                  title_fontsize=8)
        fixed = ", ".join(f"{_SYMBOLS.get(v, v)} = {x:g}" for v, x in grid.fixed.items())
        self.where = f"slice at {fixed}" if fixed else "slice"
        self._stream = [self._decisions(run, u) for run, u in zip(runs, updates)]
        self.canvas.animate([*self.images, *self.labels, *self.markers])

    def _decisions(self, run: Run, updates: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        from volatility.stats.metrics import ensemble_decision, majority_size

        for q in _read_stream(run, iter_q_values(run, self.grid, updates,
                                                 threads=self.threads)):
            decision = ensemble_decision(q)
            majority = majority_size(q, decision).values / run.ensemble_size
            action_index = np.searchsorted(np.asarray(self.actions), decision.values)
            for u, d, m in zip(q["update"].values, action_index, majority):
                rgba = self.cmap(d)
                light = 1.0 - (np.clip(m, 0.0, 1.0) - 1.0 / len(self.actions)) / (
                    1.0 - 1.0 / len(self.actions))
                rgba[..., :3] += (1.0 - rgba[..., :3]) * 0.7 * light[..., None]
                yield int(u), rgba

    def __len__(self) -> int:
        return min(len(u) for u in self.updates)

    def draw(self, t: int) -> np.ndarray:
        for k, run in enumerate(self.runs):
            update, rgba = next(self._stream[k])
            self.images[k].set_data(rgba)
            step = int(run.steps[update])
            evaluations = run.evaluations
            at = evaluations["update"].values <= update
            text = f"update {update}, step {step}"
            if at.any():
                text += f"\nlast evaluation return {evaluations['return'].values[at][-1]:+.0f}"
            self.labels[k].set_text(text)
            self.markers[k].set_xdata([step, step])
        self.canvas.title.set_text(f"ensemble decisions during training — {self.where}")
        return self.canvas.frame()


# --- the public functions ---------------------------------------------------------------------


def _memory_bytes(runs: list[Run], grid: StateGrid, frames: int, decisions: bool) -> int:
    """An upper estimate of a movie's memory: the maps of the frames computed (``frames``
    slices of ``grid``) or, for a decisions movie, one chunk of Q per run as in an analysis."""
    from volatility.stats.qvalues import grid_working_set_bytes

    cells = int(np.prod(grid.shape))
    if decisions:
        return sum(grid_working_set_bytes(cells, r.ensemble_size, len(r.actions),
                                          state_variables=len(r.state_variables),
                                          figures=False) for r in runs)
    per_cell = 4 + 1 + 8 + 8 * len(runs)  # counts, previous decisions, a fraction; maps kept
    if not all(_uses_fast_path(r.network_spec) for r in runs):  # every frame's slice states
        per_cell += 12 * len(runs[0].state_variables) + 4 * max(r.ensemble_size for r in runs)
    return frames * cells * per_cell + cells * 40  # and the drawing's image per panel


def _check_memory(runs: list[Run], grid: StateGrid, frames: int, decisions: bool) -> None:
    """ValueError (one line) if the movie's working set exceeds the memory budget of the
    analysis (:func:`volatility.stats.qvalues.memory_budget_bytes`)."""
    from volatility.stats.qvalues import MEMORY_ENV, memory_budget_bytes

    need, budget = _memory_bytes(runs, grid, frames, decisions), memory_budget_bytes()
    if need > budget:
        n2, n1 = grid.shape
        what = f"{n1} x {n2} points" + (f" over {frames} frames" if frames > 1 else "")
        fewer = ", or fewer --steps" if frames > 1 else ""
        raise ValueError(f"a movie slice of {what} needs about {need / 2**30:.1f} GiB of "
                         f"memory, over the budget of {budget / 2**30:g} GiB: give a coarser "
                         f"--grid{fewer} (or set {MEMORY_ENV} to the GiB this machine can "
                         "spare)")


def _frames(run: RunLike, compare: RunLike | Sequence[RunLike] | None, *, steps: int,
            update: int | str, window: Window | None, slice: str, grid, vmax: float | None,
            decisions: bool, every: int, width: int | None, threads: int | None,
            progress: bool, min_step: int = SOLVED_MIN_STEP
            ) -> tuple[Iterator[np.ndarray], int, dict]:
    runs = [_open(run)]
    if compare is not None:
        others = compare if isinstance(compare, (list, tuple)) else [compare]
        runs += [_open(r) for r in others]
    if slice not in ("follow", "fixed"):
        raise ValueError(f"slice {slice!r}: use 'follow' (through the agent's state) or 'fixed'")
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    for other in runs[1:]:
        if tuple(other.state_variables) != tuple(runs[0].state_variables) or \
                tuple(other.actions) != tuple(runs[0].actions):
            raise ValueError(f"{other.name} and {runs[0].name} differ in their state variables "
                             "or actions, so their maps cannot share axes")
    if not decisions and steps > MAX_FRAMES:
        raise ValueError(f"steps {steps}: a movie has at most {MAX_FRAMES} frames (one "
                         "evaluation episode); every frame of a following slice costs a slice "
                         "analysis, so give fewer --steps")
    # A following slice defaults to the coarse SLICE_GRID; the others to the analysis grid.
    grid = _slice_grid(runs[0], grid, SLICE_GRID if slice == "follow" and not decisions else "")
    _check_memory(runs, grid, 1 if decisions or slice == "fixed" else steps, decisions)
    for r in runs:
        _read_steps(r)
    if decisions:
        window = "all" if window is None else window
        chosen = [select_window(r, window, min_step)[::every] for r in runs]
        if len(runs) > 1:  # compare the same stage of training
            n = min(len(c) for c in chosen)
            chosen = [c[:n] for c in chosen]
        if len(chosen[0]) > MAX_FRAMES:
            a, b = int(chosen[0][0]), int(chosen[0][-1])
            fewer = -(-len(chosen[0]) * every // MAX_FRAMES)
            raise ValueError(f"the decisions movie would have {len(chosen[0])} frames (updates "
                             f"{a}-{b}, every {every}), more than the {MAX_FRAMES} a movie may "
                             f"have: give --every {fewer} or more, or a shorter --window")
        movie = _DecisionMovie(runs, grid, chosen, width, threads, progress)
        info = {"window": window if isinstance(window, str) else window_spec(window),
                "updates": [[int(c[0]), int(c[-1])] for c in chosen]}
    else:
        if steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")
        window = "solved" if window is None else window
        # Index the windows first: a run without one fails before any rollout or kernel.
        for r in runs:
            _resolve_update(r, update)
            select_window(r, window, min_step)
        # ``steps`` frames, the start state first (a rollout has at least one step).
        paths = [trajectory(r, update, max(1, steps - 1)).isel(time=np.arange(steps))
                 for r in runs]
        maps = []
        for r, p in zip(runs, paths):
            if slice == "follow":
                states = np.stack([p[v].values for v in r.state_variables], axis=-1)
            else:
                states = np.array([[grid.fixed.get(v, 0.0) for v in r.state_variables]])
            maps.append(slice_change_fraction(r, states, grid, window, min_step=min_step,
                                              threads=threads, progress=progress))
        limit = vmax if vmax is not None else max(float(m.max()) for m in maps)
        limit = limit if limit > 0 else 1.0
        movie = _FollowMovie(runs, paths, maps, grid, limit, width, slice == "follow")
        info = {"vmax": limit, "returns": [p.attrs["return"] for p in paths],
                "window": maps[0].attrs["window"],
                "max_change_fraction": [float(m.max()) for m in maps]}

    def frames() -> Iterator[np.ndarray]:
        from volatility.progress import progress_bar

        for t in progress_bar(range(len(movie)), enabled=progress, desc="drawing frames",
                              unit="frame", leave=False, dynamic_ncols=True):
            yield movie.draw(t)

    return frames(), len(movie), info


def movie_frames(run: RunLike, compare: RunLike | Sequence[RunLike] | None = None, *,
                 steps: int = 120, update: int | str = "last", window: Window | None = None,
                 slice: str = "follow", grid: StateGrid | str | None = None,
                 vmax: float | None = None, decisions: bool = False, every: int = 1,
                 width: int | None = None, min_step: int = SOLVED_MIN_STEP,
                 threads: int | None = None, progress: bool = False) -> np.ndarray:
    """The frames of :func:`movie` as one uint8 array ``[frames, height, width, 3]``.

    Height and width are multiples of 16. For a notebook: ``plt.imshow(frames[40])``, or
    ``IPython.display.Video(vol.movie(...))`` for the whole movie; :func:`write_movie` writes
    frames you have to a file. The arguments are :func:`movie`'s.
    """
    stream, count, _ = _frames(run, compare, steps=steps, update=update, window=window,
                               slice=slice, grid=grid, vmax=vmax, decisions=decisions,
                               every=every, width=width, threads=threads, progress=progress,
                               min_step=min_step)
    return np.stack(list(stream)) if count else np.zeros((0, 16, 16, 3), dtype=np.uint8)


def movie(run: RunLike, out: str | os.PathLike | None = None,
          compare: RunLike | Sequence[RunLike] | None = None, *, steps: int = 120,
          update: int | str = "last", window: Window | None = None, slice: str = "follow",
          grid: StateGrid | str | None = None, vmax: float | None = None,
          decisions: bool = False, every: int = 1, fps: float = 15.0,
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
            state).
        update: the checkpoint whose greedy ensemble acts: ``"last"`` or an index.
        window: the updates whose decision changes colour the map: ``"solved"`` (default),
            ``"all"`` or ``(step_a, step_b)``; with ``decisions``, the updates animated
            (default ``"all"``).
        slice: ``"follow"``: every frame's slice passes through the agent's current state;
            ``"fixed"``: one slice at the grid's fixed values (cheaper).
        grid: the slice's axes (a :class:`StateGrid` or a spec string); default
            :data:`SLICE_GRID` when following, the analysis grid (64 x 64, x = x_dot = 0) for
            a fixed slice or ``decisions``.
        vmax: the top of the colour scale (default: the highest change fraction of any frame
            of any run shown).
        decisions: animate the decision map over training updates instead of a rollout.
        every: with ``decisions``, draw every ``every``-th update.
        fps: frames per second of the file.
        format: ``"mp4"`` (H.264, yuv420p) or ``"gif"``; default from ``out``'s suffix.
        width: frame width in pixels (rounded to a multiple of 16); the height follows.
        min_step: the ``solved`` window starts no earlier than this training step (1e5).
        threads: compute threads (default torch's).
        progress: progress bars for the computation and the drawing.
        info: a dict that, if given, receives what was drawn (colour scale, returns, window).

    Returns:
        The path written. The file is written beside its destination and renamed into place,
        so an interrupted call leaves no partial movie.
    """
    first = _open(run)
    fmt = (format or (Path(out).suffix.lstrip(".").lower() if out else "mp4")) or "mp4"
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    others = [] if compare is None else [_open(r) for r in (
        compare if isinstance(compare, (list, tuple)) else [compare])]
    path = Path(out) if out is not None else default_output(first, others, decisions, fmt)
    if path.suffix.lower() != f".{fmt}":
        path = path.with_name(path.name + f".{fmt}")
    stream, count, details = _frames(first, others or None, steps=steps, update=update,
                                     window=window, slice=slice, grid=grid, vmax=vmax,
                                     decisions=decisions, every=every, width=width,
                                     threads=threads, progress=progress, min_step=min_step)
    if info is not None:
        info.update(details, frames=count)
    _write_atomically(path, fmt, stream, fps)
    return path


def write_movie(frames: np.ndarray | Sequence[np.ndarray], path: str | os.PathLike,
                fps: float = 15.0, format: str | None = None) -> Path:
    """Write frames (uint8 ``[n, height, width, 3]``, e.g. from :func:`movie_frames`) to a file.

    MP4 (H.264, yuv420p; both sides must be multiples of 16) or GIF, from ``format`` or the
    suffix of ``path``; written beside the destination and renamed into place.
    """
    path = Path(path)
    fmt = (format or path.suffix.lstrip(".").lower()) or "mp4"
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    shape = frames[0].shape
    if any(f.shape != shape or f.dtype != np.uint8 for f in frames) or len(shape) != 3 or \
            shape[2] != 3:
        raise ValueError("frames must all be uint8 arrays of one shape [height, width, 3]")
    if fmt == "mp4" and (shape[0] % 16 or shape[1] % 16):
        raise ValueError(f"an MP4's frame sides must be multiples of 16, got {shape[1]} x "
                         f"{shape[0]}")
    _write_atomically(path, fmt, iter(frames), fps)
    return path


def _write_atomically(path: Path, fmt: str, frames: Iterator[np.ndarray], fps: float) -> None:
    """Write beside ``path`` and rename into place; a failure to write is a MovieWriteError."""
    from volatility.data.outputs import staged_file

    try:
        with staged_file(path, suffix=f".{fmt}") as temporary:  # ffmpeg needs the suffix
            (_write_mp4 if fmt == "mp4" else _write_gif)(temporary, _produced(frames), fps)
    except MovieWriteError as error:
        raise MovieWriteError(error.errno, error.strerror, str(path)) from None
    except OSError as error:  # making the folder, the temporary file, the rename, PIL
        raise MovieWriteError(error.errno, _one_line(error.strerror or str(error)),
                              str(path)) from None


def _produced(frames: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """The frames; an OSError while producing one is a read error, not a failure to write."""
    iterator = iter(frames)
    while True:
        try:
            frame = next(iterator)
        except StopIteration:
            return
        except OSError as error:
            raise RunError(f"cannot read the runs while drawing the movie ({type(error).__name__}"
                           f": {_one_line(str(error))}): a read error") from None
        yield frame


def _one_line(text: str) -> str:
    lines = [line.strip() for line in str(text).strip().splitlines() if line.strip()]
    return lines[-1] if lines else "unknown error"


def default_output(run: Run, compare: Sequence[Run] = (), decisions: bool = False,
                   fmt: str = "mp4") -> Path:
    """``<folder of the run>/analysis/<movie|decisions>-<run>[-vs-<other>...].<fmt>``."""
    name = "-vs-".join(r.name for r in [run, *compare])
    kind = "decisions" if decisions else "movie"
    return run.path.absolute().parent / "analysis" / f"{kind}-{name}.{fmt}"


def _write_mp4(path: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    """H.264 (yuv420p, crf 10) through ffmpeg, whose messages are collected, not shown: a
    failure (ffmpeg's exit status, a closed pipe) is one MovieWriteError."""
    import itertools
    import subprocess
    import threading
    from fractions import Fraction

    import imageio_ffmpeg

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("no frames to write")
    height, width = first.shape[:2]
    command = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-f", "rawvideo", "-vcodec", "rawvideo",
               "-s", f"{width}x{height}", "-pix_fmt", "rgb24",
               "-r", str(Fraction(fps).limit_denominator()), "-i", "-", "-an",
               "-vcodec", "libx264", "-pix_fmt", "yuv420p", "-crf", "10", "-v", "error",
               str(path)]
    try:
        process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE)
    except OSError as error:
        raise MovieWriteError(error.errno, f"cannot start ffmpeg ({error.strerror or error})",
                              str(path)) from None
    messages = bytearray()

    def collect() -> None:
        for line in process.stderr:
            if len(messages) < 1 << 16:
                messages.extend(line)

    collector = threading.Thread(target=collect, daemon=True)
    collector.start()
    closed = False
    try:
        for frame in itertools.chain([first], frames):  # reading errors propagate as they are
            try:
                process.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).data)
            except OSError:  # ffmpeg quit (its messages say why)
                closed = True
                break
        try:
            process.stdin.close()
        except OSError:
            closed = True
        status = process.wait()
    except BaseException:
        process.kill()
        process.wait()
        raise
    finally:
        collector.join(timeout=10)
    if status != 0 or closed:
        raise _ffmpeg_failure(messages.decode(errors="replace"), status, path)


def _ffmpeg_failure(messages: str, status: int, path: Path) -> MovieWriteError:
    for number in (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EIO):
        if os.strerror(number) in messages:
            return MovieWriteError(number, os.strerror(number), str(path))
    return MovieWriteError(errno.EIO, f"ffmpeg failed (exit status {status}: "
                           f"{_one_line(messages) if messages.strip() else 'no message'})",
                           str(path))


def _write_gif(path: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
              for f in frames]
    if not images:
        raise ValueError("no frames to write")
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000 / fps))), loop=0, disposal=1)
