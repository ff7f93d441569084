"""The swing-up's movies (the paper's Figures 8 and 9): the agent's path over its
decision-change map, beside a drawing of the cart-pole; or the decision map during training.

A rollout (:func:`volatility.stats.rollout.trajectory`) of the greedy ensemble of one checkpoint
from the start state gives one frame per time step: the 2-D slice of state space through the
agent's current state (``theta x theta_dot`` by default, the other variables at the agent's
values), coloured by the fraction of updates in the window at which the ensemble's decision
there changed (:func:`volatility.stats.slices.slice_change_fraction`, all frames together), a
red dot at the agent and the cart-pole beneath; a pixel run (task ``swingup-pixels``) also
shows the two grey frames the agent saw, enlarged by whole pixels
(:mod:`volatility.plots.features`). With ``decisions``, the ensemble's decision map over a
fixed slice, one frame per update, beside the evaluation curve. Runs to compare are drawn side
by side on one colour scale. :func:`volatility.plots.movies.movie` writes them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.runs import Run
from volatility.data.spaces import Box, Discrete
from volatility.data.windows import (
    SOLVED_MIN_STEP,
    Window,
    select_window,
    window_spec,
    with_weights,
)
from volatility.plots.canvas import (
    MAX_FRAMES,
    Blitter,
    MapPanel,
    action_colours,
    action_labels,
    fit_text,
    frame_size,
    slice_words,
)
from volatility.plots.features import enlarge, is_pixel_task, seen_frames, seen_scale
from volatility.stats.qvalues import iter_q_values
from volatility.stats.rollout import resolve_update, task_of, trajectory
from volatility.stats.slices import SLICE_GRID, read_steps, reading, slice_change_fraction
from volatility.stats.slices import slice_grid as _slice_grid

__all__ = ["frames", "wrapped", "STEPS", "FPS", "OPTIONS", "DESCRIPTION", "CHOOSE",
           "grid_from_flags"]

STEPS, FPS = 120, 15.0
"""The default frames (time steps, as in the paper) and frame rate."""
OPTIONS = frozenset({"compare", "steps", "update", "window", "slice", "grid", "vmax",
                     "decisions", "every", "width", "threads", "progress", "min_step"})
"""The options of :func:`volatility.plots.movies.movie` this movie takes."""
DESCRIPTION = "the agent's path over its decision-change map, beside the cart-pole"
CHOOSE = "choose the checkpoint with --update"
"""What to give instead of the options this movie does not take."""


def grid_from_flags(run: Run, grid: str | None, fixed: str | None, slice: str,
                    decisions: bool) -> StateGrid | None:
    """The slice of ``--grid``/``--fixed`` (``None``: the movie's default): a following slice
    defaults to :data:`SLICE_GRID`, a fixed one or ``decisions`` to the analysis grid."""
    if not (grid or fixed or decisions or slice == "fixed"):
        return None
    following = slice == "follow" and not decisions
    return StateGrid.parse(grid or (SLICE_GRID if following else None), fixed,
                           run.state_variables)


_END = object()


def _read_stream(run: Run, items) -> Iterator:
    """``items``, each one produced inside :func:`~volatility.stats.slices.reading` (lazy reads
    of the run's store)."""
    iterator = iter(items)
    while True:
        with reading(run):
            item = next(iterator, _END)
        if item is _END:
            return
        yield item


# --- drawing ----------------------------------------------------------------------------------


_SEEN_MARGIN = 34
"""Base pixels above and below the row of the frames a pixel agent saw (for their titles)."""


_SYMBOLS = {"x": "x", "x_dot": "ẋ", "theta": "θ", "theta_dot": "θ̇"}


def _state_text(run: Run, state: np.ndarray) -> str:
    parts = []
    for name, value in zip(run.state_variables, state):
        unit = run.task_spec.units.get(name, "")
        parts.append(f"{_SYMBOLS.get(name, name)} = {value:+.2f} {unit}".rstrip())
    return ", ".join(parts)


def wrapped(run: Run, name: str, value: float) -> float:
    """``value`` of state variable ``name`` wrapped into its range, where the task wraps it
    (the swing-up's theta into [-pi, pi))."""
    bounds = run.task_spec.wrap.get(name)
    if not bounds:
        return value
    low, high = bounds
    return (value - low) % (high - low) + low


class _Canvas(Blitter):
    """One figure, redrawn in place for every frame (much faster than a figure per frame).

    Per run shown, a map (top) and a small axes beneath it (the cart-pole, or the evaluation
    curve); with ``colourbar``, one colour bar right of the maps, shared by all of them. With
    ``seen`` (per panel, the ``(H, W)`` of a pixel agent's input frames, or ``None``), a row
    beneath holds the two frames it saw (:attr:`seen_axes`), each enlarged by a whole factor
    (:attr:`seen_scales`) that fits the panel.
    """

    def __init__(self, panels: int, width: int | None, colourbar: bool, below: str = "cart",
                 seen: Sequence[tuple[int, int] | None] | None = None):
        # Lay out at the default size in "base pixels", then scale the dpi: text and lines
        # keep their proportions at any width.
        w = 560 * panels + 112
        left, gap = 85, 95
        right = 110 if colourbar else 30
        panel = (w - left - right - gap * (panels - 1)) / panels
        fitted = [None if s is None else seen_scale(s, panel) for s in (seen or [None] * panels)]
        self.seen_scales = [f[0] if f else 1 for f in fitted]
        sizes = [f[1] for f in fitted if f]
        extra = -(-(max(s[0] for s in sizes) + _SEEN_MARGIN) // 16) * 16 if sizes else 0
        h = 640 + extra
        super().__init__(*frame_size(width, (w, h), min_height=224), w)
        curve = below == "curve"
        top = h - (115 if curve else 95)
        map_bottom = (255 if curve else 215) + extra
        low, low_height = (55, 125) if curve else (4, 120)
        low += extra
        self.maps, self.carts, self.seen_axes = [], [], []
        for p in range(panels):
            x0 = (left + p * (panel + gap)) / w
            self.maps.append(self.figure.add_axes(
                (x0, map_bottom / h, panel / w, (top - map_bottom) / h)))
            self.carts.append(self.figure.add_axes((x0, low / h, panel / w, low_height / h)))
            if fitted[p] is not None:
                fh, fw = fitted[p][1]
                space = (panel - 2 * fw) // 3  # whole pixels: a frame pixel is scale pixels
                self.seen_axes.append([self.figure.add_axes(
                    ((left + p * (panel + gap) + space + c * (fw + space)) / w, 6 / h,
                     fw / w, fh / h)) for c in range(2)])
            else:
                self.seen_axes.append(None)
        self.colourbar_axes = self.figure.add_axes(
            ((w - right + 20) / w, map_bottom / h, 16 / w, (top - map_bottom) / h)
        ) if colourbar else None
        self.title = self.figure.suptitle("", fontsize=12, y=1 - 12 / h, va="top")

    def animate(self, artists: list) -> None:
        """Draw everything but ``artists`` (and the title) once; frames redraw only those."""
        super().animate([*artists, self.title])


class _FollowMovie:
    """Frames of runs rolled out side by side over their (moving or fixed) change maps."""

    def __init__(self, runs: list[Run], paths: list[xr.Dataset], maps: list[xr.DataArray],
                 grid: StateGrid, vmax: float, width: int | None, follow: bool):
        self.runs, self.paths, self.maps, self.grid = runs, paths, maps, grid
        self.tasks = [task_of(run) for run in runs]
        # A pixel run's input frames at every time step (none for low-dimensional runs).
        self.seen = [seen_frames(task, np.stack([p[v].values for v in r.state_variables],
                                                axis=-1)) if is_pixel_task(task) else None
                     for task, r, p in zip(self.tasks, runs, paths)]
        self.canvas = _Canvas(len(runs), width, colourbar=True,
                              seen=[None if f is None else f.shape[-2:] for f in self.seen])
        self.scales = self.canvas.seen_scales
        self.panels, self.cart_images, self.labels = [], [], []
        self.seen_images: list = []
        for k, (run, ax, change) in enumerate(zip(runs, self.canvas.maps, maps)):
            panel = MapPanel.over(ax, grid, change.values[0], dot_size=70, cmap="viridis",
                                  vmin=0.0, vmax=vmax)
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
            self.panels.append(panel)
            self.cart_images.append(cart)
            self.labels.append(label)
            self._seen_images(k)
        bar = self.canvas.figure.colorbar(self.panels[0].image,
                                          cax=self.canvas.colourbar_axes)
        bar.set_label("fraction of updates in the window at which the decision changed",
                      fontsize=8)
        self.where = slice_words(grid, follow, _SYMBOLS)
        self.canvas.animate([*(p.image for p in self.panels), *(p.dot for p in self.panels),
                             *self.labels, *self.cart_images, *self.seen_images])

    def _seen_images(self, k: int) -> None:
        """The two input frames of a pixel run ``k`` (previous, current), enlarged."""
        axes = self.canvas.seen_axes[k]
        if axes is None:
            return
        h, w = self.seen[k].shape[-2:]
        for c, ax in enumerate(axes):
            ax.set_axis_off()  # no spine over the frame's edge pixels
            what = "previous state" if c == 0 else "state"
            ax.set_title(f"input frame {c + 1}: {what} ({w} x {h} px, x{self.scales[k]})",
                         fontsize=7, pad=3)
            self.seen_images.append(ax.imshow(self._seen(k, 0, c), interpolation="nearest",
                                              aspect="auto"))

    def _seen(self, k: int, t: int, c: int) -> np.ndarray:
        """Frame ``c`` of time ``t``, enlarged, as RGB: its grey levels exactly, no colour map."""
        return np.repeat(enlarge(self.seen[k][t, c], self.scales[k])[..., None], 3, axis=-1)

    def _cart(self, k: int, t: int) -> np.ndarray:
        state = [float(self.paths[k][v].values[t]) for v in self.runs[k].state_variables]
        return self.tasks[k].render(np.asarray(state), width=320, height=128)[0]

    def __len__(self) -> int:
        return min(p.sizes["time"] for p in self.paths)

    def draw(self, t: int) -> np.ndarray:
        first, second = self.grid.names
        for k, run in enumerate(self.runs):
            path = self.paths[k]
            change = self.maps[k]
            self.panels[k].show(change.values[min(t, change.sizes["frame"] - 1)],
                                wrapped(run, first, float(path[first].values[t])),
                                wrapped(run, second, float(path[second].values[t])))
            state = np.array([path[v].values[t] for v in run.state_variables])
            rewards = path["reward"].values[1:t + 1]
            self.labels[k].set_text(f"{_state_text(run, state)};  return so far "
                                    f"{np.nansum(rewards):+.0f}")
            self.cart_images[k].set_data(self._cart(k, t))
        images = iter(self.seen_images)
        for k in range(len(self.runs)):
            if self.seen[k] is not None:
                for c in range(2):
                    next(images).set_data(self._seen(k, t, c))
        seconds = t * self.tasks[0].control_dt
        self.canvas.title.set_text(f"time step {t} ({seconds:.2f} s) — {self.where}")
        return self.canvas.frame()


NO_DECISION_RGBA = (0.83, 0.83, 0.83, 1.0)
"""The colour of a state where no member's Q is finite (a NaN member casts no vote)."""


class _VotePaint:
    """A :class:`Discrete` run's decision map: the crowd's decision coloured by action, lighter
    where its majority is smaller (grey where no member is finite)."""

    def __init__(self, runs: list[Run], grid: StateGrid, threads: int | None):
        from matplotlib.colors import ListedColormap

        self.grid, self.threads = grid, threads
        self.actions = [float(a) for a in runs[0].actions]
        self.colours = action_colours(self.actions, other="#777777")
        self.cmap = ListedColormap(self.colours)
        self.labels = _action_labels(runs[0], self.actions)
        single = all(run.ensemble_size == 1 for run in runs)
        self.whose = "decisions" if single else "ensemble decisions"
        self.heading = ("greedy decision" if single
                        else "ensemble decision (lighter: smaller majority)")

    def stream(self, run: Run, updates: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        from volatility.stats.metrics import ensemble_decision, majority_size

        for q in _read_stream(run, iter_q_values(run, self.grid, updates,
                                                 threads=self.threads)):
            decision = ensemble_decision(q)
            majority = majority_size(q, decision).values / run.ensemble_size
            action_index = np.searchsorted(np.asarray(self.actions), decision.values)
            for u, d, m, v in zip(q["update"].values, action_index, majority, decision.values):
                none = np.isnan(v)  # every member non-finite: no decision, drawn grey
                rgba = self.cmap(np.where(none, 0, d))
                light = 1.0 - (np.clip(np.nan_to_num(m), 0.0, 1.0) - 1.0 / len(self.actions)) / (
                    1.0 - 1.0 / len(self.actions))
                rgba[..., :3] += (1.0 - rgba[..., :3]) * 0.7 * light[..., None]
                rgba[none] = NO_DECISION_RGBA
                yield int(u), rgba


class _ActionPaint:
    """A :class:`Box` run's decision map: its actor's first action component, on a diverging
    scale over the component's bounds (grey where it is not finite)."""

    def __init__(self, runs: list[Run], grid: StateGrid, threads: int | None):
        from matplotlib import colormaps
        from matplotlib.colors import Normalize

        self.grid = grid
        space = runs[0].action_space
        name = (space.get("names") or ["a0"])[0]
        low, high = float(space["low"][0]), float(space["high"][0])
        self.cmap, self.norm = colormaps["coolwarm"], Normalize(low, high)
        marks = (low, (low + high) / 2, high)
        self.colours = [self.cmap(self.norm(v)) for v in marks]
        self.labels = [f"{name} = {v:+.3g}" for v in marks]
        self.whose = "actor's actions"
        self.heading = f"the actor's {name}"

    def stream(self, run: Run, updates: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        from volatility.stats.box import iter_policy_values

        for part in _read_stream(run, iter_policy_values(run, self.grid, updates)):
            for u, action in zip(part["update"].values, part["action"].values[:, 0]):
                rgba = self.cmap(self.norm(action))
                rgba[~np.isfinite(action)] = NO_DECISION_RGBA
                yield int(u), rgba


PAINTS = {Discrete: _VotePaint, Box: _ActionPaint}
"""How a decisions movie colours a run's map, by its decision space."""


class _DecisionMovie:
    """Frames of the ensemble decision map over a fixed slice, one per chosen update."""

    def __init__(self, runs: list[Run], grid: StateGrid, updates: list[np.ndarray],
                 width: int | None, threads: int | None, progress: bool):
        self.runs, self.grid, self.updates = runs, grid, updates
        self.threads, self.progress = threads, progress
        self.canvas = _Canvas(len(runs), width, colourbar=False, below="curve")
        self.paint = PAINTS[type(runs[0].decision_space)](runs, grid, threads)
        self.images, self.labels, self.markers = [], [], []
        for k, (run, ax) in enumerate(zip(runs, self.canvas.maps)):
            image = MapPanel.over(ax, grid, np.zeros((*grid.shape, 4)), dot_size=None).image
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
            if np.isfinite(run.solved_threshold):  # a gymnasium run may have none
                curve.axhline(run.solved_threshold, ls="--", lw=0.6, color="0.5")
            curve.set_xlabel("training steps", fontsize=8)
            curve.set_ylabel("eval. return", fontsize=8)
            curve.tick_params(labelsize=7)
            self.markers.append(curve.axvline(0, color="red", lw=1))
        from matplotlib.patches import Patch

        handles = [Patch(color=c, label=label)
                   for label, c in zip(self.paint.labels, self.paint.colours)]
        self.canvas.figure.legend(handles=handles, ncol=min(len(handles), 6),
                                  loc="upper center", bbox_to_anchor=(0.5, 1 - 40 / 640),
                                  fontsize=8, frameon=False, title=self.paint.heading,
                                  title_fontsize=8)
        fixed = ", ".join(f"{_SYMBOLS.get(v, v)} = {x:g}" for v, x in grid.fixed.items())
        self.where = f"slice at {fixed}" if fixed else "slice"
        self._stream = [self.paint.stream(run, u) for run, u in zip(runs, updates)]
        self.canvas.title.set_text(f"{self.paint.whose} during training — {self.where}")
        fit_text(self.canvas.title)  # a long slice (many fixed variables) is never clipped
        self.canvas.animate([*self.images, *self.labels, *self.markers])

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
        return self.canvas.frame()


def _action_labels(run: Run, actions: Sequence[float]) -> list[str]:
    """The legend's name of each action: the swing-up's pushes, else the run's action name
    (run.json ``action_space.name``) with the value."""
    if run.task in ("swingup", "swingup-pixels"):
        return [f"push {a:+g}" if a else "no push" for a in actions]
    return action_labels(run.action_space, actions)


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
    if not all(r.decision_model.fast_slices for r in runs):  # every frame's slice states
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


def frames(runs: list[Run], *, steps: int | None = None, update: int | str = "last",
           window: Window | None = None, slice: str = "follow", grid=None,
           vmax: float | None = None, decisions: bool = False, every: int = 1,
           width: int | None = None, threads: int | None = None, progress: bool = False,
           min_step: int = SOLVED_MIN_STEP) -> tuple[Iterator[np.ndarray], int, dict]:
    """The frames of a swing-up movie of ``runs`` (side by side), their count and what was
    drawn (the arguments are :func:`volatility.plots.movies.movie`'s; ``steps`` default
    :data:`STEPS`)."""
    steps = STEPS if steps is None else steps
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
        read_steps(r)
    if decisions:
        window = "all" if window is None else window
        chosen = [with_weights(r, select_window(r, window, min_step), window)[::every]
                  for r in runs]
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
            resolve_update(r, update)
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
    return (movie.draw(t) for t in range(len(movie))), len(movie), info
