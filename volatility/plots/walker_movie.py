"""Movies of a DDPG run: the walker (the environment's own picture) beside its action traces.

One evaluation episode is re-simulated from the checkpoint it evaluated: the environment of
``run.json`` ``task`` (``gymnasium.make(env_id, max_episode_steps=evaluation steps, **kwargs)``)
is reset with the record's ``env_seed`` and the checkpoint's deterministic actor acts for the
record's ``length`` steps. Only evaluations whose update has a checkpoint row can be re-simulated
(rows are kept every ``checkpoint_every`` updates and at every flush, so the evaluation of every
flush episode has one); by default the movie shows the last of those. Each frame shows the
walker (``render_mode="rgb_array"``) at time step ``t`` beside two traces over the whole
episode with a cursor at ``t``: the action's components (hip and knee torques) and the critics'
spread, the standard deviation over the critics of ``Q_i(s_t, pi(s_t))`` (zero for a single
critic)::

    from volatility.plots import walker_movie as wm

    episode = wm.walker_episode(run)                # the last evaluation, as xarray
    episode.attrs["matches"]                        # the re-simulated return is the record's
    frames = wm.walker_movie_frames(run, steps=50)  # [50, H, W, 3] uint8
    wm.walker_movie(run, "walker.mp4", every=2)     # every 2nd step, at 25 fps

The actor of a checkpoint is evaluated the way the learner acts (one state at a time: a 2-D
``addmm`` per layer, then ``low + (u + 1) * (0.5 * (high - low))``), on the weights the run's
decision model (:mod:`volatility.data.models.ddpg`) reads, so a run trained on the CPU is
re-simulated bit for bit; the critics come from the decision model's networks. Where the
re-simulated return differs from the record's (beyond float rounding: a run trained on a GPU, a
different gymnasium or Box2D), :func:`walker_episode` warns in one line
(:class:`ResimulationWarning`) and the movie shows the re-simulation.

Frames are drawn off-screen (Agg) and written as H.264 MP4 (yuv420p) or GIF
(:mod:`volatility.plots.video`); both sides of a frame are multiples of 16.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from volatility.data.records import RunError, printable, read_records
from volatility.data.runs import Run, open_run
from volatility.plots.video import movie_destination, write_atomically

__all__ = ["walker_episode", "walker_movie_frames", "walker_movie", "choose_evaluation",
           "checkpoint_actor", "ResimulationWarning", "MAX_FRAMES", "BASE_SIZE"]

MAX_FRAMES = 2000
"""The most frames a walker movie may have (one 2000-step evaluation episode)."""
BASE_SIZE = (1216, 480)
"""The default frame size in pixels (width, height): the walker at its own 600 x 400 pixels
beside the traces. Another ``width`` scales everything."""
RETURN_RTOL = 1e-9
REWARD_ATOL = 2e-6
"""The re-simulation matches when its return is the record's within ``RETURN_RTOL`` (relative,
at least 1e-9 absolute) and every step's reward the record's (rounded to 6 decimals) within
``REWARD_ATOL``, over the same number of steps."""

RunLike = Run | str | os.PathLike


class ResimulationWarning(UserWarning):
    """The re-simulated evaluation episode does not reproduce its record (one line)."""


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


# --- the episode ------------------------------------------------------------------------------


def choose_evaluation(run: Run, evaluation: int | None = None,
                      update: int | None = None) -> tuple[int, dict[str, Any]]:
    """The evaluation record to re-simulate and its index in ``evaluation.jsonl``: the one at
    index ``evaluation`` (negative counts from the end), or the last one of checkpoint
    ``update``; by default the last one whose update has a checkpoint row (its weights kept).
    ``ValueError`` (one line) when there is none such."""
    records = read_records(run.path, "evaluation", run.meta)
    count = run.meta["counts"].get("evaluations")
    if count is not None:
        records = records[: int(count)]
    if not records:
        raise ValueError(f"{run.name} has no evaluation record yet: wait for its first "
                         "evaluation (every few episodes), or train it longer")
    if update is not None:
        if evaluation is not None:
            raise ValueError("give an evaluation index or an update, not both")
        updates = [int(r.get("update", -1)) for r in records]
        if int(update) not in updates:
            shown = ", ".join(map(str, updates[:8])) + (", ..." if len(updates) > 8 else "")
            raise ValueError(f"{run.name} has no evaluation of update {update}; its "
                             f"evaluations are of updates {shown}")
        index = len(updates) - 1 - updates[::-1].index(int(update))
        return index, records[index]
    if evaluation is None:
        kept = [i for i, r in enumerate(records)
                if 0 <= int(r.get("update", -1)) < run.complete_updates
                and run.has_weights([int(r["update"])])]
        if not kept:
            raise ValueError(f"{run.name} has no evaluation whose weights are kept yet (rows "
                             f"every {run.checkpoint_every} updates and at every flush): "
                             "train it longer")
        return kept[-1], records[kept[-1]]
    index = int(evaluation)
    if not -len(records) <= index < len(records):
        raise ValueError(f"evaluation {index}: {run.name} has {len(records)} evaluation "
                         f"records (0..{len(records) - 1}, or -1 for the last)")
    return index % len(records), records[index]


def checkpoint_actor(networks: Any) -> Any:
    """The deterministic actor of one checkpoint as the learner acts: ``actor(observation [S])
    -> action [A]`` (NumPy float32), from the decision model's networks
    (:meth:`volatility.data.runs.Run.network`: the actor's arrays first, as stored)."""
    import torch

    model = networks.model
    n = len(model.actor_parameters)
    layers = [(networks.params[2 * k], networks.params[2 * k + 1]) for k in range(n // 2)]
    hidden = {"relu": torch.relu, "tanh": torch.tanh}.get(model.actor_activation,
                                                         lambda x: x)
    squash = torch.tanh if model.actor_output == "tanh" else (lambda x: x)
    low = torch.tensor(model.action_low, dtype=torch.float32)
    high = torch.tensor(model.action_high, dtype=torch.float32)

    def actor(observation: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            h = torch.as_tensor(np.asarray(observation), dtype=torch.float32)[None]
            for k, (w, b) in enumerate(layers):
                h = torch.addmm(b, h, w)
                h = hidden(h) if k < len(layers) - 1 else squash(h)
            if model.actor_output == "tanh":
                h = low + (h + 1) * (0.5 * (high - low))
            return h[0].numpy()

    return actor


def _make_env(run: Run, render: bool = False) -> Any:
    import gymnasium as gym

    from agents.tasks.env_ids import EnvIdError, resolve_env_id

    task = run.task_spec
    settings = dict(task.settings)
    env_id = task.env_id or settings.get("env_id")
    if not env_id:
        raise RunError(f"{run.name}: run.json task names no env_id, so its environment cannot "
                       "be made")
    kwargs = settings.get("kwargs") or {}
    steps = settings.get("evaluation_steps") or task.evaluation.get("steps")
    if not isinstance(kwargs, dict) or not isinstance(steps or 0, int) or \
            isinstance(steps, bool):
        raise RunError(f"{printable(run.name)}: run.json task.settings kwargs {kwargs!r} and "
                       f"evaluation_steps {steps!r} must be an object and an integer: restore "
                       "run.json from a copy of the run")
    options = dict(kwargs)
    if steps:
        options["max_episode_steps"] = int(steps)
    if render:
        options["render_mode"] = "rgb_array"
    try:  # only a registered id; a module: prefix imports nothing the user did not allow
        registered = resolve_env_id(env_id)
    except EnvIdError as error:
        raise RunError(f"{printable(run.name)}: {error}") from None
    try:
        return gym.make(registered, **options)
    except gym.error.Error as error:
        raise RunError(f"gymnasium cannot make {env_id!r} ({error}): install the version that "
                       "trained the run") from None
    except ImportError as error:
        raise RunError(f"{env_id} needs a package that is not installed ({error}); for Box2D "
                       "environments: pip install 'gymnasium[box2d]'") from None
    except TypeError as error:  # keyword arguments the environment does not take
        raise RunError(f"{run.name}: gymnasium cannot make {env_id!r} with run.json's "
                       f"task.settings.kwargs {settings.get('kwargs')!r} ({error})") from None


def _mismatch(run: Run, record: dict[str, Any], rewards: np.ndarray, ret: float) -> str:
    """'' when the re-simulation reproduces the record, else the one-line warning."""
    recorded = np.asarray(record.get("rewards") or [], dtype=np.float64)
    want = float(record["return"])
    close = math.isclose(ret, want, rel_tol=RETURN_RTOL, abs_tol=1e-9)
    n = min(recorded.size, rewards.size)
    off = np.flatnonzero(np.abs(np.round(rewards[:n], 6) - recorded[:n]) > REWARD_ATOL)
    same_length = rewards.size == int(record.get("length", recorded.size or rewards.size))
    if close and same_length and (recorded.size == 0 or (off.size == 0
                                                         and n == recorded.size)):
        return ""
    first = (f"; the rewards first differ at step {int(off[0])}" if off.size else "")
    return (f"{run.name}: the re-simulated evaluation (episode {record.get('episode')}, update "
            f"{record.get('update')}, env seed {record.get('env_seed')}) does not reproduce its "
            f"record: return {ret:.6f} over {rewards.size} steps, recorded {want:.6f} over "
            f"{record.get('length')}{first}; the movie shows the re-simulation")


def walker_episode(run: RunLike, evaluation: int | None = None, *,
                   update: int | None = None, warn: bool = True) -> xr.Dataset:
    """Re-simulate one evaluation episode of a DDPG run (:func:`choose_evaluation` picks it).

    Dims ``time`` (the record's ``length`` steps; ``t`` is the state before the ``t``-th
    action), ``variable``, ``action_dim`` (coords the action names) and ``member``:
    ``state (time, variable)``, ``action (time, action_dim)``, ``reward (time)``,
    ``critic_q (member, time)`` (each critic's Q(s_t, pi(s_t))), ``critic_spread (time)``
    (their standard deviation) and ``value (time)`` (the crowd's combined value). Attrs: the
    record's ``episode``, ``update``, ``step``, ``env_seed``, ``recorded_return``,
    ``recorded_length`` and ``evaluation`` (its index); ``return`` (re-simulated),
    ``env_id``, ``fps`` (the environment's), ``matches`` and ``mismatch`` (the warning, or
    ''). With ``warn``, a mismatch is also a :class:`ResimulationWarning`.
    """
    import torch

    run = _open(run)
    if run.decision_model.kind != "actor-critics":
        raise ValueError(f"{run.name} is not an actor-critics run (its decision model is "
                         f"{run.decision_model.kind!r}): use volatility.movie")
    index, record = choose_evaluation(run, evaluation, update)
    checkpoint = int(record.get("update", -1))
    if not (0 <= checkpoint < run.complete_updates and run.has_weights([checkpoint])):
        raise RunError(f"{run.name}: evaluation {index} is of update {checkpoint}, which has no "
                       f"checkpoint row (weights are kept every {run.checkpoint_every} "
                       "updates), so it cannot be re-simulated: choose another --evaluation")
    networks = run.network(checkpoint)
    actor = checkpoint_actor(networks)
    length = int(record.get("length", len(record.get("rewards") or [])))
    env = _make_env(run)
    states, actions, rewards = [], [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one state at a time: a second thread only waits for a core
    try:
        observation, _ = env.reset(seed=int(record["env_seed"]))
        fps = float(env.metadata.get("render_fps") or 50)
        for _ in range(length):
            action = actor(observation)
            states.append(np.asarray(observation, dtype=np.float32))
            actions.append(action)
            observation, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            if terminated or truncated:
                break
    finally:
        torch.set_num_threads(threads)
        env.close()
    states_a = np.stack(states) if states else np.zeros((0, len(run.state_variables)),
                                                        np.float32)
    with torch.inference_mode():
        q = np.asarray(networks(states_a), dtype=np.float64)  # [member, time]
    rewards_a = np.asarray(rewards, dtype=np.float64)
    ret = float(np.sum(rewards_a, dtype=np.float64))
    mismatch = _mismatch(run, record, rewards_a, ret)
    if mismatch and warn:
        warnings.warn(printable(mismatch), ResimulationWarning, stacklevel=2)
    combined = q.mean(0) if networks.model.combine == "mean" else np.median(q, 0)
    names = list(networks.model.action_names)
    return xr.Dataset(
        {"state": (("time", "variable"), states_a),
         "action": (("time", "action_dim"), np.stack(actions) if actions else
                    np.zeros((0, len(names)), np.float32)),
         "reward": ("time", rewards_a),
         "critic_q": (("member", "time"), q),
         "critic_spread": ("time", q.std(0) if q.size else np.zeros(0)),
         "value": ("time", combined)},
        coords={"time": np.arange(rewards_a.size), "variable": list(run.state_variables),
                "action_dim": names, "member": np.arange(q.shape[0])},
        attrs={"run": run.name, "evaluation": index, "episode": int(record.get("episode", -1)),
               "update": checkpoint, "step": int(record.get("step", -1)),
               "env_seed": int(record["env_seed"]), "env_id": str(env.spec.id if env.spec
                                                                  else ""),
               "recorded_return": float(record["return"]), "recorded_length": length,
               "return": ret, "fps": fps, "matches": int(not mismatch), "mismatch": mismatch,
               "ensemble_size": run.ensemble_size, "seed": run.seed},
    )


# --- drawing ----------------------------------------------------------------------------------


def _size(width: int | None) -> tuple[int, int]:
    base_w, base_h = BASE_SIZE
    width = base_w if width is None else max(320, int(round(width / 16)) * 16)
    height = max(160, int(round(width * base_h / base_w / 16)) * 16)
    return width, height


_ACTION_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


class _WalkerCanvas:
    """One figure redrawn in place per frame (blitting): the walker left, the traces right."""

    def __init__(self, episode: xr.Dataset, first_image: np.ndarray, width: int | None):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        base_w, base_h = BASE_SIZE
        self.width, self.height = _size(width)
        dpi = 100 * self.width / base_w
        self.figure = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.figure)
        self.episode = episode
        image_h, image_w = first_image.shape[:2]
        scale = min(600 / image_w, 400 / image_h)
        w, h = image_w * scale, image_h * scale
        walker = self.figure.add_axes((16 / base_w, (24 + (400 - h) / 2) / base_h,
                                       w / base_w, h / base_h))
        walker.set_axis_off()  # the walker is pasted into each frame, pixel for pixel
        size = "single critic" if episode.attrs["ensemble_size"] == 1 else "crowd of critics"
        walker.set_title(f"N_e = {episode.attrs['ensemble_size']} ({size}), seed "
                         f"{episode.attrs['seed']}: evaluation after episode "
                         f"{episode.attrs['episode']} (update {episode.attrs['update']}), "
                         f"env seed {episode.attrs['env_seed']}", fontsize=8)
        time = episode["time"].values
        end = max(int(time[-1]) if time.size else 1, 1)
        left, right = 700 / base_w, (base_w - 20 - 700) / base_w
        actions_ax = self.figure.add_axes((left, 268 / base_h, right, 160 / base_h))
        spread_ax = self.figure.add_axes((left, 52 / base_h, right, 160 / base_h),
                                         sharex=actions_ax)
        self.markers = []
        for k, name in enumerate(episode["action_dim"].values):
            colour = _ACTION_COLOURS[k % len(_ACTION_COLOURS)]
            actions_ax.plot(time, episode["action"].values[:, k], lw=0.7, color=colour,
                            label=str(name))
            self.markers.append(actions_ax.plot([0], [episode["action"].values[0, k]], "o",
                                                ms=4, color=colour)[0])
        actions_ax.set_ylabel("action", fontsize=8)
        actions_ax.legend(fontsize=7, ncol=len(self.markers), loc="lower center",
                          bbox_to_anchor=(0.5, 1.0), frameon=False)
        actions_ax.tick_params(labelsize=7, labelbottom=False)
        spread = episode["critic_spread"].values
        spread_ax.plot(time, spread, lw=0.8, color="0.25")
        self.markers.append(spread_ax.plot([0], [spread[0]], "o", ms=4, color="red")[0])
        spread_ax.set_ylabel("critic spread\nstd_i Q_i(s, pi(s))", fontsize=8)
        spread_ax.set_xlabel("time step", fontsize=8)
        spread_ax.tick_params(labelsize=7)
        spread_ax.set_xlim(0, end)
        if not np.any(spread > 0):
            spread_ax.set_ylim(-1, 1)
        for ax in (actions_ax, spread_ax):
            ax.grid(True, alpha=0.3)
        self.cursors = [ax.axvline(0, color="red", lw=0.8) for ax in (actions_ax, spread_ax)]
        self.title = self.figure.suptitle("", fontsize=10, y=1 - 8 / base_h, va="top")
        self.artists = [*self.cursors, *self.markers, self.title]
        for artist in self.artists:
            artist.set_animated(True)
        self.figure.canvas.draw()
        self.background = self.figure.canvas.copy_from_bbox(self.figure.bbox)
        box = walker.get_window_extent()
        height = int(self.figure.canvas.get_width_height()[1])
        self.box = (int(round(box.x0)), int(round(box.x1)), height - int(round(box.y1)),
                    height - int(round(box.y0)))

    def _walker(self, image: np.ndarray) -> np.ndarray:
        """The environment's picture at the size of its place in the frame."""
        x0, x1, y0, y1 = self.box
        if image.shape[:2] == (y1 - y0, x1 - x0):
            return image
        from PIL import Image

        return np.asarray(Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
                          .resize((x1 - x0, y1 - y0), Image.Resampling.LANCZOS))

    def draw(self, t: int, image: np.ndarray) -> np.ndarray:
        episode = self.episode
        for cursor in self.cursors:
            cursor.set_xdata([t, t])
        for k, marker in enumerate(self.markers[:-1]):
            marker.set_data([t], [episode["action"].values[t, k]])
        self.markers[-1].set_data([t], [episode["critic_spread"].values[t]])
        so_far = float(episode["reward"].values[:t].sum())
        seconds = t / episode.attrs["fps"]
        self.title.set_text(f"{episode.attrs['env_id']}: time step {t} of "
                            f"{episode.sizes['time']} ({seconds:.2f} s), return so far "
                            f"{so_far:+.1f} (episode return {episode.attrs['return']:+.1f})")
        canvas = self.figure.canvas
        canvas.restore_region(self.background)
        for artist in self.artists:
            self.figure.draw_artist(artist)
        frame = np.array(np.asarray(canvas.buffer_rgba())[: self.height, : self.width, :3])
        x0, x1, y0, y1 = self.box
        frame[y0:y1, x0:x1] = self._walker(np.asarray(image)[..., :3])
        return frame


def _frames(run: RunLike, evaluation: int | None, update: int | None, steps: int | None,
            every: int, width: int | None, progress: bool
            ) -> tuple[Iterator[np.ndarray], int, xr.Dataset]:
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    run = _open(run)
    episode = walker_episode(run, evaluation, update=update)
    length = episode.sizes["time"]
    if length == 0:
        raise ValueError(f"{run.name}'s evaluation {episode.attrs['evaluation']} has no steps")
    last = length if steps is None else min(steps, length)
    times = list(range(0, last, every))
    if len(times) > MAX_FRAMES:
        raise ValueError(f"the movie would have {len(times)} frames, more than the "
                         f"{MAX_FRAMES} a movie may have: give --every "
                         f"{-(-last // MAX_FRAMES)} or more, or fewer --steps")
    actions = episode["action"].values

    def frames() -> Iterator[np.ndarray]:
        from volatility.progress import progress_bar

        env = _make_env(run, render=True)
        try:
            env.reset(seed=int(episode.attrs["env_seed"]))
            canvas = None
            bar = progress_bar(total=len(times), enabled=progress, desc="drawing frames",
                               unit="frame", leave=False, dynamic_ncols=True)
            wanted = set(times)
            with bar:
                for t in range(last):
                    if t in wanted:
                        image = np.asarray(env.render())
                        if canvas is None:
                            canvas = _WalkerCanvas(episode, image, width)
                        yield canvas.draw(t, image)
                        bar.update()
                    if t < last - 1:  # the actions the re-simulation took, replayed
                        env.step(actions[t])
        finally:
            env.close()

    return frames(), len(times), episode


def walker_movie_frames(run: RunLike, evaluation: int | None = None, *,
                        update: int | None = None, steps: int | None = None, every: int = 1,
                        width: int | None = None, progress: bool = False) -> np.ndarray:
    """The frames of :func:`walker_movie` as one uint8 array ``[frames, height, width, 3]``
    (both sides multiples of 16); the arguments are :func:`walker_movie`'s."""
    stream, _, _ = _frames(run, evaluation, update, steps, every, width, progress)
    return np.stack(list(stream))


def walker_movie(run: RunLike, out: str | os.PathLike | None = None,
                 evaluation: int | None = None, *, update: int | None = None,
                 steps: int | None = None, every: int = 1, fps: float | None = None,
                 format: str | None = None, width: int | None = None, progress: bool = False,
                 info: dict | None = None) -> Path:
    """Write a movie of one re-simulated evaluation episode of a DDPG run; return its path.

    Args:
        run: a DDPG run or its directory.
        out: the file; default ``analysis/movie-<run>.mp4`` beside the run.
        evaluation: the evaluation record's index (default the last; negative from the end).
        update: instead, the (last) evaluation of checkpoint ``update``.
        steps: draw the first ``steps`` time steps (default the whole episode).
        every: one frame every ``every`` time steps.
        fps: frames per second (default the environment's, 50 for the walker, over ``every``:
            real time).
        format: ``"mp4"`` (H.264, yuv420p) or ``"gif"``; default from ``out``'s suffix.
        width: frame width in pixels (a multiple of 16; default 1216); the height follows.
        progress: a progress bar over the frames.
        info: a dict that, if given, receives ``frames``, ``fps``, ``episode`` (the Dataset of
            :func:`walker_episode`), ``return``, ``recorded_return`` and ``mismatch``.

    A re-simulation that does not reproduce its record is a :class:`ResimulationWarning`.
    The file is written beside its destination and renamed into place.
    """
    first = _open(run)
    path, fmt = movie_destination(out, first.path.parent / first.name, format, fps)
    stream, count, episode = _frames(first, evaluation, update, steps, every, width, progress)
    rate = fps if fps is not None else episode.attrs["fps"] / every
    write_atomically(path, fmt, stream, rate)
    if info is not None:
        info.update(frames=count, fps=rate, episode=episode, mismatch=episode.attrs["mismatch"],
                    recorded_return=episode.attrs["recorded_return"],
                    **{"return": episode.attrs["return"]})
    return path
