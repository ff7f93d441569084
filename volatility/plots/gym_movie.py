"""Movies of a discrete-action run on a gymnasium environment: the environment's own picture
beside the decision map, with the agent's path over it.

For runs of the task ``gym-discrete`` (Stable-Baselines3 DQN runs recorded by
:mod:`agents.sb3` on CartPole-v1 and the like). One episode is rolled out by the greedy
network of a kept checkpoint: the environment of ``run.json`` ``task`` is made with
``render_mode="rgb_array"`` and reset with an evaluation record's ``env_seed`` (by default the
last evaluation whose update has its weights kept, so the episode is that evaluation
re-simulated). Each frame shows, left, the environment's frame at time step ``t`` and, right,
the greedy decision over a 2-D slice of states (the run's default grid: CartPole's ``theta`` x
``theta_dot``), coloured by action, with the path of the agent's states so far projected on
the slice and a red dot at the agent::

    from volatility.plots import gym_movie as gm

    episode = gm.gym_episode(run)                   # states, actions, rewards, Q, frames
    frames = gm.gym_movie_frames(run, steps=50)     # [50, H, W, 3] uint8
    gm.gym_movie(run, "cartpole.mp4", every=2)

``slice="follow"`` (the default) passes every frame's slice through the agent's current state
(the variables off the grid at the agent's values; a 32 x 32 grid); ``"fixed"`` draws one slice
at the grid's fixed values (the task's: the cart at rest in the middle). With several members
the decision is the ensemble's vote (training's rule). Frames are drawn off-screen (Agg) and
written as H.264 MP4 (yuv420p) or GIF; both sides of a frame are multiples of 16.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import xarray as xr

from volatility.data.grid import StateGrid
from volatility.data.records import RunError
from volatility.data.runs import Run, open_run
from volatility.plots.video import movie_destination, write_atomically

__all__ = ["gym_episode", "gym_movie_frames", "gym_movie", "is_gym_discrete", "BASE_SIZE",
           "FOLLOW_POINTS", "MAX_FRAMES"]

BASE_SIZE = (1216, 480)
"""The default frame size in pixels (width, height); another ``width`` scales everything."""
FOLLOW_POINTS = 32
"""Points per axis of a slice that follows the agent (every frame is a slice of its own)."""
MAX_FRAMES = 2000
"""The most frames a movie may have."""
STATES_PER_BLOCK = 1 << 16
"""States evaluated at once when the maps of many frames are computed."""

RunLike = Run | str | os.PathLike
_SIGNED = {-1.0: "#3b6fb6", 0.0: "#bdbdbd", 1.0: "#e08a2c"}
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
            "#7f7f7f", "#bcbd22", "#17becf")


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


def is_gym_discrete(run: Run) -> bool:
    """Whether ``run`` is a discrete-action run of a gymnasium environment (task
    ``gym-discrete``), whose movie is this module's."""
    return run.task == "gym-discrete"


def _task(run: Run):
    import agents.tasks

    try:
        return agents.tasks.get(run.task, dict(run.task_spec.settings))
    except ValueError as error:
        raise RunError(f"{run.name}: its environment cannot be made ({error})") from None


def _vote(q: np.ndarray) -> np.ndarray:
    """The ensemble decision of Q ``[member, ..., action]`` -> action index ``[...]``."""
    import torch

    from agents.algorithms.crowdq import vote

    return vote(torch.as_tensor(q).movedim(0, -2)).numpy()


def _env_seed(run: Run, evaluation: int | None, update: int | None) -> tuple[int, dict]:
    """The env seed to reset with and the evaluation record it comes from (``{}`` when the
    run has none whose weights are kept: then a seed derived from the run's)."""
    from volatility.plots.walker_movie import choose_evaluation

    try:
        index, record = choose_evaluation(run, evaluation, update)
    except ValueError:
        if evaluation is not None:
            raise
        return int(np.random.SeedSequence([run.seed, 13, 99]).generate_state(1)[0]), {}
    if record.get("env_seed") is None:
        raise RunError(f"{run.name}: evaluation {index} has no env_seed, so its episode cannot "
                       "be re-simulated")
    return int(record["env_seed"]), {**record, "index": index}


def gym_episode(run: RunLike, update: int | str = "last", *, evaluation: int | None = None,
                steps: int | None = None) -> xr.Dataset:
    """Roll out the greedy network of a kept checkpoint for one episode, rendering it.

    The checkpoint and the environment's seed are those of evaluation record ``evaluation``
    (by default the last one whose weights are kept); with ``update`` an index, that
    checkpoint's last evaluation (or, without one, a seed derived from the run's). At most
    ``steps`` steps (default the task's evaluation length). Returns a Dataset along ``time``
    (0 = the reset state; ``t`` is the state before the ``t``-th action): ``state (time,
    variable)``, ``q (time, member, action_value)``, ``action`` (the value taken; NaN at the last),
    ``reward`` (received on arriving; NaN at 0), ``frame (time, row, column, rgb)`` uint8;
    attrs ``update``, ``step``, ``env_seed``, ``return``, ``recorded_return`` (NaN without
    a record), ``env_id`` and ``fps``.
    """
    run = _open(run)
    if not is_gym_discrete(run):
        raise ValueError(f"{run.name} is not a gym-discrete run (its task is {run.task!r}): "
                         "use volatility.movie")
    chosen = None if update in ("last", None) else int(update)
    seed, record = _env_seed(run, evaluation, chosen)
    if record:
        index = int(record["update"])
    else:
        from volatility.stats.trajectory import resolve_update

        index = resolve_update(run, "last" if chosen is None else chosen)
    if not run.has_weights([index]):
        kept = run.weight_updates
        index = int(kept[kept <= index][-1]) if (kept <= index).any() else int(kept[0])
    net = run.network(index)
    task = _task(run)
    limit = task.evaluation_steps if steps is None else int(steps)
    env = task.make(max_episode_steps=task.evaluation_steps, render_mode="rgb_array")
    values = np.asarray(run.actions, dtype=np.float64)
    states, qs, actions, rewards, frames = [], [], [], [np.nan], []
    try:
        obs, _ = env.reset(seed=seed)
        for t in range(limit + 1):
            state = np.asarray(obs, dtype=np.float32)
            q = np.asarray(net(state), dtype=np.float32)  # [member, action]
            states.append(state)
            qs.append(q)
            frames.append(np.asarray(env.render(), dtype=np.uint8))
            if t == limit:
                break
            chosen_action = int(_vote(q[:, None])[0])
            actions.append(values[chosen_action])
            obs, reward, terminated, truncated, _ = env.step(chosen_action)
            rewards.append(float(reward))
            if terminated or truncated:
                states.append(np.asarray(obs, dtype=np.float32))
                qs.append(np.asarray(net(states[-1]), dtype=np.float32))
                frames.append(np.asarray(env.render(), dtype=np.uint8))
                break
        fps = float(env.metadata.get("render_fps") or 30)
    finally:
        env.close()
    actions.append(np.nan)
    ret = float(np.nansum(rewards))
    recorded = float(record["return"]) if record else math.nan
    return xr.Dataset(
        {"state": (("time", "variable"), np.stack(states)),
         "q": (("time", "member", "action_value"), np.stack(qs)),
         "action": ("time", np.asarray(actions, dtype=np.float64)),
         "reward": ("time", np.asarray(rewards, dtype=np.float64)),
         "frame": (("time", "row", "column", "rgb"), np.stack(frames))},
        coords={"time": np.arange(len(states)), "variable": list(run.state_variables),
                "action_value": list(values)},
        attrs={"run": run.name, "update": index, "step": int(run.steps[index]),
               "env_seed": seed, "return": ret, "recorded_return": recorded,
               "evaluation": int(record["index"]) if record else -1,
               "env_id": task.env_id, "fps": fps, "seed": run.seed,
               "ensemble_size": run.ensemble_size})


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
    map repeated for a fixed slice)."""
    net = run.network(int(episode.attrs["update"]))
    base = grid.states().astype(np.float32)  # [n2, n1, S]
    if not follow:
        one = _vote(np.asarray(net(base)))
        return np.broadcast_to(one, (len(times), *one.shape))
    first, second = grid.names
    keep = [k for k, v in enumerate(run.state_variables) if v not in (first, second)]
    states = episode["state"].values[times]  # [T, S]
    out = np.empty((len(times), *grid.shape), dtype=np.int64)
    cells = int(np.prod(grid.shape))
    block = max(1, STATES_PER_BLOCK // cells)
    for t0 in range(0, len(times), block):
        chunk = np.repeat(base[None], min(block, len(times) - t0), axis=0)
        chunk[..., keep] = states[t0:t0 + block, None, None, keep]
        out[t0:t0 + block] = _vote(np.asarray(net(chunk)))
    return out


def _colours(actions: tuple[float, ...]) -> list[str]:
    if set(actions) <= set(_SIGNED):
        return [_SIGNED[a] for a in actions]
    return [_PALETTE[k % len(_PALETTE)] for k in range(len(actions))]


def _size(width: int | None) -> tuple[int, int]:
    base_w, base_h = BASE_SIZE
    width = base_w if width is None else max(320, int(round(width / 16)) * 16)
    height = max(160, int(round(width * base_h / base_w / 16)) * 16)
    return width, height


class _GymCanvas:
    """One figure redrawn in place per frame (blitting): the environment left, the map right."""

    def __init__(self, run: Run, episode: xr.Dataset, grid: StateGrid, follow: bool,
                 width: int | None, action_name: str):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.colors import ListedColormap
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch

        base_w, base_h = BASE_SIZE
        self.width, self.height = _size(width)
        dpi = 100 * self.width / base_w
        self.figure = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.figure)
        self.run, self.episode, self.grid = run, episode, grid
        frame = episode["frame"].values[0]
        fh, fw = frame.shape[:2]
        scale = min(560 / fw, 380 / fh)
        w, h = fw * scale, fh * scale
        env_ax = self.figure.add_axes((24 / base_w, (30 + (380 - h) / 2) / base_h,
                                       w / base_w, h / base_h))
        env_ax.set_axis_off()
        self.env_image = env_ax.imshow(frame, interpolation="nearest", aspect="auto")
        size = "single Q-network" if run.ensemble_size == 1 else "ensemble"
        env_ax.set_title(f"{episode.attrs['env_id']}: N_e = {run.ensemble_size} ({size}), seed "
                         f"{run.seed}, update {episode.attrs['update']} (step "
                         f"{episode.attrs['step']}), env seed {episode.attrs['env_seed']}",
                         fontsize=8)
        first, second = grid.names
        (lo1, hi1, _), (lo2, hi2, _) = grid.axes[first], grid.axes[second]
        self.map_ax = self.figure.add_axes((700 / base_w, 70 / base_h, 430 / base_w,
                                            340 / base_h))
        actions = tuple(float(a) for a in run.actions)
        self.cmap = ListedColormap(_colours(actions))
        self.map = self.map_ax.imshow(np.zeros(grid.shape), origin="lower",
                                      extent=(lo1, hi1, lo2, hi2), aspect="auto",
                                      cmap=self.cmap, vmin=-0.5, vmax=len(actions) - 0.5,
                                      interpolation="nearest")
        self.map_ax.set_xlim(lo1, hi1)
        self.map_ax.set_ylim(lo2, hi2)
        self.map_ax.set_xlabel(grid.label(first), fontsize=9)
        self.map_ax.set_ylabel(grid.label(second), fontsize=9)
        self.map_ax.tick_params(labelsize=8)
        fixed = ", ".join(f"{v} = {x:g}" for v, x in grid.fixed.items())
        where = ("slice through the agent's state" if follow
                 else f"fixed slice ({fixed or 'defaults'})")
        self.map_ax.set_title(f"greedy decision, {where}", fontsize=9)
        (self.path,) = self.map_ax.plot([], [], color="white", lw=1.4, alpha=0.9)
        self.dot = self.map_ax.scatter([0], [0], s=60, c="red", edgecolors="white",
                                       linewidths=1.2, zorder=3)
        handles = [Patch(color=c, label=f"{action_name} {a:+g}" if set(actions) <= set(_SIGNED)
                         else f"{action_name} {a:g}")
                   for a, c in zip(actions, _colours(actions))]
        self.map_ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12),
                           ncol=min(len(handles), 5), fontsize=8, frameon=False)
        self.text = self.figure.text(24 / base_w, 12 / base_h, "", fontsize=8, ha="left",
                                     va="bottom")
        self.title = self.figure.suptitle("", fontsize=11, y=1 - 8 / base_h, va="top")
        self.first = run.state_variables.index(first)
        self.second = run.state_variables.index(second)
        self.artists = [self.env_image, self.map, self.path, self.dot, self.text, self.title]
        for artist in self.artists:
            artist.set_animated(True)
        self.figure.canvas.draw()
        self.background = self.figure.canvas.copy_from_bbox(self.figure.bbox)
        (self.lo1, self.hi1), (self.lo2, self.hi2) = (lo1, hi1), (lo2, hi2)

    def draw(self, t: int, decisions: np.ndarray, fps: float) -> np.ndarray:
        episode = self.episode
        states = episode["state"].values
        self.env_image.set_data(episode["frame"].values[t])
        self.map.set_data(decisions)
        xs, ys = states[: t + 1, self.first], states[: t + 1, self.second]
        self.path.set_data(xs, ys)
        self.dot.set_offsets([[min(max(xs[-1], self.lo1), self.hi1),
                               min(max(ys[-1], self.lo2), self.hi2)]])
        q = episode["q"].values[t].mean(0)
        actions = episode["action_value"].values
        shown = ", ".join(f"{a:+g}: {v:.2f}" for a, v in zip(actions, q))
        so_far = float(np.nansum(episode["reward"].values[1:t + 1]))
        variables = ", ".join(f"{n} = {v:+.3f}" for n, v in
                              zip(self.run.state_variables, states[t]))
        self.text.set_text(f"{variables}\nQ ({shown}); return so far {so_far:+.0f}")
        self.title.set_text(f"time step {t} ({t / fps:.2f} s)")
        canvas = self.figure.canvas
        canvas.restore_region(self.background)
        for artist in self.artists:
            self.figure.draw_artist(artist)
        image = np.asarray(canvas.buffer_rgba())[..., :3]
        return np.ascontiguousarray(image[: self.height, : self.width])


def _frames(run: RunLike, update: int | str, evaluation: int | None, steps: int | None,
            every: int, slice: str, grid: StateGrid | str | None, width: int | None,
            progress: bool) -> tuple[Iterator[np.ndarray], int, xr.Dataset]:
    run = _open(run)
    if slice not in ("follow", "fixed"):
        raise ValueError(f"slice {slice!r}: use 'follow' (through the agent's state) or 'fixed'")
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    if steps is not None and not 1 <= steps <= MAX_FRAMES:
        raise ValueError(f"steps must lie in 1..{MAX_FRAMES}, got {steps}")
    follow = slice == "follow"
    chosen = _slice_grid(run, grid, follow)
    episode = gym_episode(run, update, evaluation=evaluation, steps=steps)
    times = np.arange(0, episode.sizes["time"], every)
    if len(times) > MAX_FRAMES:
        raise ValueError(f"the movie would have {len(times)} frames, more than {MAX_FRAMES}: "
                         f"give --every {-(-episode.sizes['time'] // MAX_FRAMES)} or --steps")
    maps = _decision_maps(run, episode, chosen, follow, times)
    action_name = str(run.action_space.get("name") or "action")
    canvas = _GymCanvas(run, episode, chosen, follow, width, action_name)

    def frames() -> Iterator[np.ndarray]:
        from volatility.progress import progress_bar

        for k, t in enumerate(progress_bar(times, enabled=progress, desc="drawing frames",
                                           unit="frame", leave=False, dynamic_ncols=True)):
            yield canvas.draw(int(t), maps[k], episode.attrs["fps"])

    return frames(), len(times), episode


def gym_movie_frames(run: RunLike, update: int | str = "last", *,
                     evaluation: int | None = None, steps: int | None = None, every: int = 1,
                     slice: str = "follow", grid: StateGrid | str | None = None,
                     width: int | None = None, progress: bool = False) -> np.ndarray:
    """The frames of :func:`gym_movie` as one uint8 array ``[frames, height, width, 3]``
    (both sides multiples of 16)."""
    stream, _, _ = _frames(run, update, evaluation, steps, every, slice, grid, width, progress)
    return np.stack(list(stream))


def gym_movie(run: RunLike, out: str | os.PathLike | None = None, update: int | str = "last",
              *, evaluation: int | None = None, steps: int | None = None, every: int = 1,
              slice: str = "follow", grid: StateGrid | str | None = None,
              fps: float | None = None, format: str | None = None, width: int | None = None,
              progress: bool = False, info: dict | None = None) -> Path:
    """Write a movie of one greedy episode of a gym-discrete run; return its path.

    Args:
        run: the run or its directory.
        out: the file; default ``analysis/movie-<run>.mp4`` beside the run.
        update: the acting checkpoint (``"last"`` or an index; the nearest kept one at or
            before it acts where its weights are not kept).
        evaluation: instead, the evaluation record whose episode is re-simulated (its index).
        steps: at most this many time steps (default the task's evaluation length).
        every: one frame every ``every`` time steps.
        slice: ``"follow"`` (each frame's slice through the agent's state) or ``"fixed"``.
        grid: the slice's axes (a StateGrid or ``NAME=LOW:HIGH:POINTS,...``; default the
            run's grid, at :data:`FOLLOW_POINTS` per axis when following).
        fps: frames per second (default the environment's over ``every``: real time).
        format: ``"mp4"`` or ``"gif"`` (default from ``out``'s suffix).
        width: frame width in pixels (a multiple of 16; default 1216); the height follows.
        progress: a progress bar over the frames.
        info: a dict that, if given, receives ``frames``, ``fps`` and ``episode``.

    The file is written beside its destination and renamed into place.
    """
    first = _open(run)
    path, fmt = movie_destination(out, first.path.parent / first.name, format, fps)
    stream, count, episode = _frames(first, update, evaluation, steps, every, slice, grid,
                                     width, progress)
    rate = fps if fps is not None else episode.attrs["fps"] / every
    write_atomically(path, fmt, stream, rate)
    if info is not None:
        info.update(frames=count, fps=rate, episode=episode)
    return path
