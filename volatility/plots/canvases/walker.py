"""The movie of a box-action run (DDPG, SB3 SAC/TD3): the environment's own picture (the
walker) beside its action and critic-spread traces.

One evaluation episode is re-simulated from the checkpoint it evaluated
(:func:`volatility.stats.rollout.rollout`: the record's ``env_seed``, the checkpoint's actor,
the decision model's forward pass one state at a time as the learner acts, for the record's
``length`` steps); only evaluations whose update has a checkpoint row can be (a run without
any evaluation record, an agent of one's own, acts from its last kept checkpoint on a seed of
its own, for the environment's evaluation length). Each frame shows
the walker (``render_mode="rgb_array"``, rendered again by replaying the episode's actions:
:func:`volatility.stats.rollout.replay_frames`) at time step ``t`` beside two traces over the
whole episode with a cursor at ``t``: the action's components (hip and knee torques) and the
critics' spread, the standard deviation over the critics of ``Q_i(s_t, pi(s_t))`` (zero for a
single critic). A re-simulation that does not reproduce its record is a
:class:`~volatility.stats.rollout.ResimulationWarning`; the movie shows the re-simulation.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import xarray as xr

from volatility.data.runs import Run
from volatility.plots.canvas import GYM_SIZE, MAX_FRAMES, Blitter, frame_size
from volatility.stats.rollout import replay_frames, rollout

__all__ = ["frames", "OPTIONS", "DESCRIPTION", "CHOOSE"]

OPTIONS = frozenset({"steps", "update", "evaluation", "every", "width"})
"""The options of :func:`volatility.plots.movies.movie` this movie takes."""
DESCRIPTION = "the walker beside its action and critic-spread traces"
CHOOSE = ("choose the episode with --evaluation or --update, the frames with --steps and --every; "
          "--grid or --slice fixed draw the actor's action over a slice beside the environment")
"""What to give instead of the options this movie does not take."""


# --- drawing ----------------------------------------------------------------------------------


_ACTION_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


class _WalkerCanvas(Blitter):
    """One figure redrawn in place per frame (blitting): the walker left, the traces right."""

    def __init__(self, episode: xr.Dataset, first_image: np.ndarray, width: int | None):
        """``episode``: a :func:`~volatility.stats.rollout.rollout` of a box run; its traces
        span the states acted on (all but the last)."""
        base_w, base_h = GYM_SIZE
        super().__init__(*frame_size(width, GYM_SIZE), base_w)
        self.rewards = episode["reward"].values[1:]  # the reward of each action
        self.episode = episode = episode.isel(time=slice(0, -1))
        image_h, image_w = first_image.shape[:2]
        scale = min(600 / image_w, 400 / image_h)
        w, h = image_w * scale, image_h * scale
        walker = self.figure.add_axes((16 / base_w, (24 + (400 - h) / 2) / base_h,
                                       w / base_w, h / base_h))
        walker.set_axis_off()  # the walker is pasted into each frame, pixel for pixel
        size = "single critic" if episode.attrs["ensemble_size"] == 1 else "crowd of critics"
        which = (f"evaluation after episode {episode.attrs['episode']} (update "
                 f"{episode.attrs['update']})" if episode.attrs["evaluation"] >= 0 else
                 f"update {episode.attrs['update']} (no evaluation record)")
        walker.set_title(f"N_e = {episode.attrs['ensemble_size']} ({size}), seed "
                         f"{episode.attrs['seed']}: {which}, env seed "
                         f"{episode.attrs['env_seed']}", fontsize=8)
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
        self.animate([*self.cursors, *self.markers, self.title])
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
        so_far = float(self.rewards[:t].sum())
        seconds = t / episode.attrs["fps"]
        self.title.set_text(f"{episode.attrs['env_id']}: time step {t} of "
                            f"{episode.sizes['time']} ({seconds:.2f} s), return so far "
                            f"{so_far:+.1f} (episode return {episode.attrs['return']:+.1f})")
        frame = self.frame()
        x0, x1, y0, y1 = self.box
        frame[y0:y1, x0:x1] = self._walker(np.asarray(image)[..., :3])
        return frame


def frames(runs: list[Run], *, evaluation: int | None = None, update: int | None = None,
           steps: int | None = None, every: int = 1, width: int | None = None
           ) -> tuple[Iterator[np.ndarray], int, dict]:
    """The frames of the movie of one re-simulated evaluation episode of ``runs[0]``, their
    count and what was drawn (``episode``, the rollout; ``fps``, the environment's rate over
    ``every``; ``return``, ``recorded_return`` and ``mismatch``)."""
    (run,) = runs
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    episode = rollout(run, "last" if update is None else update, evaluation=evaluation)
    length = episode.sizes["time"] - 1
    if length == 0:
        raise ValueError(f"{run.name}'s evaluation {episode.attrs['evaluation']} has no steps")
    last = length if steps is None else min(steps, length)
    times = list(range(0, last, every))
    if len(times) > MAX_FRAMES:
        raise ValueError(f"the movie would have {len(times)} frames, more than the "
                         f"{MAX_FRAMES} a movie may have: give --every "
                         f"{-(-last // MAX_FRAMES)} or more, or fewer --steps")

    def drawn() -> Iterator[np.ndarray]:
        canvas = None
        for t, image in zip(times, replay_frames(run, episode, times)):
            if canvas is None:
                canvas = _WalkerCanvas(episode, image, width)
            yield canvas.draw(t, image)

    attrs = episode.attrs
    return drawn(), len(times), {"episode": episode, "fps": attrs["fps"] / every,
                                 "mismatch": attrs["mismatch"], "return": attrs["return"],
                                 "recorded_return": attrs["recorded_return"]}
