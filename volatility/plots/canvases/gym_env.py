"""The movie of a discrete-action run on a gymnasium environment: the environment's own
picture beside the decision map, with the agent's path over it.

For runs of the task ``gym-discrete`` (Stable-Baselines3 DQN runs recorded by
:mod:`agents.sb3` on CartPole-v1 and the like). One episode is rolled out
(:func:`volatility.stats.rollout.rollout`: the greedy vote of a kept checkpoint, from an
evaluation record's ``env_seed``, so the episode is that evaluation re-simulated). Each frame
shows, left, the environment's frame at time step ``t`` and, right, the greedy decision over a
2-D slice of states (the run's default grid: CartPole's ``theta`` x ``theta_dot``), coloured by
action, with the path of the agent's states so far projected on the slice and a red dot at the
agent. ``slice="follow"`` (the default) passes every frame's slice through the agent's current
state (the variables off the grid at the agent's values; a 32 x 32 grid); ``"fixed"`` draws one
slice at the grid's fixed values (the task's: the cart at rest in the middle). An axis that is an
angle coordinate (Acrobot-v1's ``theta1``, from ``cos_theta1`` and ``sin_theta1``) places the
agent at ``atan2(sin, cos)`` (:meth:`~volatility.data.grid.StateGrid.project`).

A run of one's own whose task names a gymnasium environment (:func:`volatility.stats.rollout.
task_of`) is drawn the same way.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.runs import Run
from volatility.data.spaces import Box, Discrete
from volatility.plots.canvas import (
    GYM_SIZE,
    MAX_FRAMES,
    Blitter,
    MapPanel,
    action_colours,
    action_labels,
    broken_path,
    fit_text,
    frame_size,
    inside,
    slice_words,
)
from volatility.stats.rollout import decider, replay_frames, rollout

__all__ = ["frames", "FOLLOW_POINTS", "OPTIONS", "DESCRIPTION", "CHOOSE", "grid_from_flags"]

FOLLOW_POINTS = 32
"""Points per axis of a slice that follows the agent (every frame is a slice of its own)."""
STATES_PER_BLOCK = 1 << 16
"""States evaluated at once when the maps of many frames are computed."""
OPTIONS = frozenset({"steps", "update", "evaluation", "slice", "grid", "every", "width"})
"""The options of :func:`volatility.plots.movies.movie` this movie takes."""
DESCRIPTION = "the environment beside the greedy decision map (box actions: the actor's action)"
CHOOSE = ("choose the episode with --update or --evaluation, the slice with --slice, --grid and "
          "--fixed; runs side by side (--compare) and --vmax, --window are for the decision map "
          "over training: add --decisions")
"""What to give instead of the options this movie does not take."""


def grid_from_flags(run: Run, grid: str | None, fixed: str | None, slice: str,
                    decisions: bool) -> StateGrid | None:
    """The slice of ``--grid``/``--fixed`` (``None``: the run's grid)."""
    if not (grid or fixed):
        return None
    return StateGrid.parse(grid, fixed, run.state_variables, task=run.task_spec)


def _slice_grid(run: Run, grid: StateGrid | str | None, follow: bool) -> StateGrid:
    if isinstance(grid, StateGrid):
        grid.check(run.state_variables)
        return grid
    if isinstance(grid, str) and grid.strip():
        return StateGrid.parse(grid, None, run.state_variables, task=run.task_spec)
    base = StateGrid.for_run(run)
    if not follow:
        return base
    axes = {name: (lo, hi, FOLLOW_POINTS) for name, (lo, hi, _) in base.axes.items()}
    return StateGrid.for_run(run, axes, base.fixed)


def _decision_maps(run: Run, episode: xr.Dataset, grid: StateGrid, follow: bool,
                   times: np.ndarray) -> np.ndarray:
    """The ensemble's decision index over ``grid`` at each of ``times`` ``[T, n2, n1]`` (one
    map repeated for a fixed slice); a box run's: its actor's first action component."""
    rule = decider(run, run.network(int(episode.attrs["update"])))
    decide, dtype = rule.map, rule.map_dtype
    base = grid.states().astype(np.float32)  # [n2, n1, S]
    if not follow:
        one = decide(base)
        return np.broadcast_to(one, (len(times), *one.shape))
    keep = [k for k, v in enumerate(run.state_variables) if v not in grid.varied]
    states = episode["state"].values[times]  # [T, S]
    out = np.empty((len(times), *grid.shape), dtype=dtype)
    cells = int(np.prod(grid.shape))
    block = max(1, STATES_PER_BLOCK // cells)
    for t0 in range(0, len(times), block):
        chunk = np.repeat(base[None], min(block, len(times) - t0), axis=0)
        chunk[..., keep] = states[t0:t0 + block, None, None, keep]
        out[t0:t0 + block] = decide(chunk)
    return out


class _ActionMap:
    """A :class:`Discrete` run's map: the crowd's decision coloured by action (grey where no
    member is finite), a legend of the actions below; its text: the members' mean Q."""

    def __init__(self, canvas: _GymCanvas, run: Run, grid: StateGrid, follow: bool,
                 extent: tuple) -> None:
        from matplotlib.colors import ListedColormap
        from matplotlib.patches import Patch

        actions = tuple(float(a) for a in run.actions)
        # grey under the scale: NO_DECISION, where every member is non-finite
        cmap = ListedColormap(action_colours(actions)).with_extremes(under="lightgrey")
        self.panel = MapPanel(canvas.map_ax, extent, np.zeros(grid.shape), dot_size=60,
                              path=True, cmap=cmap, vmin=-0.5, vmax=len(actions) - 0.5)
        canvas.map_ax.set_title(f"greedy decision, {slice_words(grid, follow)}", fontsize=9)
        handles = [Patch(color=c, label=label) for label, c in
                   zip(action_labels(run.action_space, actions), action_colours(actions))]
        canvas.map_ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12),
                             ncol=min(len(handles), 5), fontsize=8, frameon=False)

    @staticmethod
    def shown(episode: xr.Dataset, t: int) -> str:
        q = episode["q"].values[t].mean(0)
        actions = episode["action_value"].values
        return "Q (" + ", ".join(f"{a:+g}: {v:.2f}" for a, v in zip(actions, q)) + ")"


class _ActorMap:
    """A :class:`Box` run's map: the actor's first action component over the slice, on a
    diverging scale over the action's bounds, its colour bar beside; its text: the action and
    the critics' combined value."""

    def __init__(self, canvas: _GymCanvas, run: Run, grid: StateGrid, follow: bool,
                 extent: tuple) -> None:
        base_w, base_h = GYM_SIZE
        space = run.action_space
        name = (space.get("names") or ["a0"])[0]
        low, high = float(space["low"][0]), float(space["high"][0])
        self.panel = MapPanel(canvas.map_ax, extent, np.zeros(grid.shape), dot_size=60,
                              path=True, cmap="coolwarm", vmin=low, vmax=high)
        bar_ax = canvas.figure.add_axes((1140 / base_w, 70 / base_h, 12 / base_w, 340 / base_h))
        bar = canvas.figure.colorbar(self.panel.image, cax=bar_ax)
        bar.set_label(f"actor's {name}", fontsize=8)
        bar.ax.tick_params(labelsize=7)
        canvas.map_ax.set_title(f"actor's {name}, {slice_words(grid, follow)}", fontsize=9)

    @staticmethod
    def shown(episode: xr.Dataset, t: int) -> str:
        action = episode["action"].values[t]
        names = episode["action_dim"].values
        return ("action (" + ", ".join(f"{n}: {a:+.2f}" for n, a in zip(names, action))
                + f"), value {float(episode['value'].values[t]):.2f}")


MAPS = {Discrete: _ActionMap, Box: _ActorMap}
"""The map beside the environment, by the run's decision space."""
SIZES = {Discrete: ("single Q-network", "ensemble"), Box: ("single critic", "crowd of critics")}
"""What one member and a crowd are called in the heading, by decision space."""


class _GymCanvas(Blitter):
    """One figure redrawn in place per frame (blitting): the environment left, the map right."""

    def __init__(self, run: Run, episode: xr.Dataset, grid: StateGrid, follow: bool,
                 width: int | None, frame: np.ndarray):
        base_w, base_h = GYM_SIZE
        super().__init__(*frame_size(width, GYM_SIZE), base_w)
        self.run, self.episode, self.grid = run, episode, grid
        space = type(run.decision_space)
        fh, fw = frame.shape[:2]
        scale = min(560 / fw, 380 / fh)
        w, h = fw * scale, fh * scale
        env_ax = self.figure.add_axes((24 / base_w, (30 + (380 - h) / 2) / base_h,
                                       w / base_w, h / base_h))
        env_ax.set_axis_off()
        self.env_image = env_ax.imshow(frame, interpolation="nearest", aspect="auto")
        size = SIZES[space][run.ensemble_size > 1]
        heading = (f"{episode.attrs['env_id']}: N_e = {run.ensemble_size} ({size}), seed "
                   f"{run.seed}, update {episode.attrs['update']} (step "
                   f"{episode.attrs['step']}), env seed {episode.attrs['env_seed']}")
        title = env_ax.set_title(heading, fontsize=8)
        if not inside(title):  # a narrow picture (a square one): from its left edge instead
            title.set_text("")
            fit_text(env_ax.set_title(heading, fontsize=8, loc="left"))
        first, second = grid.names
        (lo1, hi1, _), (lo2, hi2, _) = grid.axes[first], grid.axes[second]
        self.map_ax = self.figure.add_axes((700 / base_w, 70 / base_h, 430 / base_w,
                                            340 / base_h))
        self.map = MAPS[space](self, run, grid, follow, (lo1, hi1, lo2, hi2))
        self.panel = self.map.panel
        self.map_ax.set_xlim(lo1, hi1)
        self.map_ax.set_ylim(lo2, hi2)
        self.map_ax.set_xlabel(grid.label(first), fontsize=9)
        self.map_ax.set_ylabel(grid.label(second), fontsize=9)
        self.map_ax.tick_params(labelsize=8)
        self.text = self.figure.text(24 / base_w, 12 / base_h, "", fontsize=8, ha="left",
                                     va="bottom")
        self.title = self.figure.suptitle("", fontsize=11, y=1 - 8 / base_h, va="top")
        self.path = grid.project(episode["state"].values)  # [time, 2]: on the slice's axes
        self.wraps = tuple(name in grid.angles for name in grid.names)
        self.animate([self.env_image, *self.panel.artists, self.text, self.title])

    def draw(self, t: int, decisions: np.ndarray, fps: float, image: np.ndarray) -> np.ndarray:
        episode = self.episode
        states = episode["state"].values
        self.env_image.set_data(image)
        xs, ys = self.path[: t + 1, 0], self.path[: t + 1, 1]
        self.panel.path.set_data(*broken_path(xs, ys, *self.wraps))
        self.panel.show(decisions, xs[-1], ys[-1])
        shown = self.map.shown(episode, t)
        so_far = float(np.nansum(episode["reward"].values[1:t + 1]))
        variables = ", ".join(f"{n} = {v:+.3f}" for n, v in
                              zip(self.run.state_variables, states[t]))
        self.text.set_text(f"{variables}\n{shown}; return so far {so_far:+.0f}")
        self.title.set_text(f"time step {t} ({t / fps:.2f} s)")
        return self.frame()


def frames(runs: list[Run], *, update: int | str = "last", evaluation: int | None = None,
           steps: int | None = None, every: int = 1, slice: str = "follow",
           grid: StateGrid | str | None = None, width: int | None = None
           ) -> tuple[Iterator[np.ndarray], int, dict]:
    """The frames of the movie of one greedy episode of ``runs[0]``, their count and what was
    drawn (``episode``, the rollout; ``fps``, the environment's rate over ``every``)."""
    (run,) = runs
    if steps is not None and not 1 <= steps <= MAX_FRAMES:
        raise ValueError(f"steps must lie in 1..{MAX_FRAMES}, got {steps}")
    follow = slice == "follow"
    chosen = _slice_grid(run, grid, follow)
    # the pictures are replayed from the episode's actions: one at a time in memory
    episode = rollout(run, update, evaluation=evaluation, steps=steps)
    times = np.arange(0, episode.sizes["time"], every)
    if len(times) > MAX_FRAMES:
        raise ValueError(f"the movie would have {len(times)} frames, more than {MAX_FRAMES}: "
                         f"give --every {-(-episode.sizes['time'] // MAX_FRAMES)} or --steps")
    maps = _decision_maps(run, episode, chosen, follow, times)
    images = replay_frames(run, episode, times)

    def drawn() -> Iterator[np.ndarray]:
        canvas = None
        for k, (t, image) in enumerate(zip(times, images)):
            if canvas is None:
                canvas = _GymCanvas(run, episode, chosen, follow, width, image)
            yield canvas.draw(int(t), maps[k], episode.attrs["fps"], image)

    return drawn(), len(times), {"episode": episode, "fps": episode.attrs["fps"] / every}
