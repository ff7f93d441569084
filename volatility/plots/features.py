"""What a pixel agent sees: its input frames and the feature maps of its convolutional layers.

Runs of the pixel swing-up (task ``swingup-pixels``, decision model ``cnn``) act on two grey
frames: the previous state's and the current one's (the start state is its own previous). This
module draws them:

* :func:`plot_features`: the paper's Figure 10. For one frame pair (a state on the run's greedy
  rollout, or a state you give), the two input frames and two feature maps of each
  convolutional layer (by default the first and last feature of each: features 1 and 20 of
  layer 1, 1 and 40 of layer 2, as in the paper)::

      import volatility as vol

      figure = vol.plot_features("runs/pixels/swingup-pixels-crowddqn-ne10-s0", time=40)
      figure.savefig("fig10.png")

* :func:`seen_frames`: the frame pairs of the states of a rollout, as the agent saw them (the
  movie of a pixel run shows them beside its map); :func:`enlarge` scales frames up by whole
  pixels (nearest neighbour), so that a 64 x 24 frame is readable.

Feature indices are 0-based here (``features=((0, 19), (0, 39))``) and 1-based in titles.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from volatility.data.records import RunError
from volatility.data.runs import Run, open_run

__all__ = ["plot_features", "feature_maps", "seen_frames", "enlarge", "frame_scale",
           "seen_scale", "rotating_time", "is_pixel_task", "FEATURES", "ROLLOUT_STEPS",
           "SEEN_HEIGHT"]

FEATURES = ((0, 19), (0, 39))
"""Per convolutional layer, the two features Figure 10 shows (0-based): the paper's 1 and 20
of layer 1, 1 and 40 of layer 2."""
STILL = 1e-3
"""A pole slower than this (rad/s) does not rotate: the default time is then the start."""
SEEN_HEIGHT = 200
"""The most pixels (at a movie's default width) an enlarged input frame may be high."""
ROLLOUT_STEPS = 200
"""The steps of the greedy rollout searched for the default time (a time where the pole
rotates fastest)."""

RunLike = Run | str | os.PathLike


# --- frames ---------------------------------------------------------------------------------


def is_pixel_task(task: Any) -> bool:
    """Whether ``task`` (from :func:`agents.tasks.get`) is seen through frames (it has
    ``render_observation``)."""
    return callable(getattr(task, "render_observation", None))


def seen_frames(task: Any, states: np.ndarray) -> np.ndarray:
    """The frame pairs an agent saw along a rollout: uint8 ``[T, 2, H, W]``.

    ``states`` ``[T, S]`` in time order, the start state first; at time t the pair is (frame of
    state t-1, frame of state t), and the start state is its own previous (the evaluation
    protocol). One batched call of the task's ``render_observation``.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[0] < 1:
        raise ValueError(f"states must be [time, variable] with at least one time, got "
                         f"shape {states.shape}")
    previous = np.concatenate([states[:1], states[:-1]])
    return np.asarray(task.render_observation(states, previous=previous), dtype=np.uint8)


def frame_scale(frame_shape: Sequence[int], width: float, height: float) -> int:
    """The largest whole factor (at least 1) that fits two frames of ``(H, W)`` side by side,
    with a gap of a tenth of a frame, into ``width`` x ``height`` pixels."""
    h, w = int(frame_shape[0]), int(frame_shape[1])
    return max(1, min(int(width // (2.1 * w)), int(height // h)))


def seen_scale(frame_shape: Sequence[int], width: float) -> tuple[int, tuple[int, int]]:
    """A movie's enlargement of input frames ``(H, W)`` in a panel ``width`` pixels wide (at
    most :data:`SEEN_HEIGHT` high), and the enlarged frame's ``(height, width)``."""
    scale = frame_scale(frame_shape, width, SEEN_HEIGHT)
    return scale, (scale * int(frame_shape[0]), scale * int(frame_shape[1]))


def enlarge(frames: np.ndarray, scale: int) -> np.ndarray:
    """``frames [..., H, W]`` scaled up by ``scale`` in both directions, each pixel a
    ``scale`` x ``scale`` block (nearest neighbour)."""
    if scale < 1:
        raise ValueError(f"scale must be a whole number >= 1, got {scale}")
    return np.repeat(np.repeat(np.asarray(frames), scale, axis=-2), scale, axis=-1)


# --- feature maps ---------------------------------------------------------------------------


def _open(run: RunLike) -> Run:
    return run if isinstance(run, Run) else open_run(run)


def _cnn(run: Run) -> None:
    kind = run.decision_model.kind
    if not run.decision_model.feature_maps:
        raise RunError(f"{run.name} is not a pixel run: its decision model is {kind!r}, and "
                       "feature maps need a convolutional one ('cnn', the runs of "
                       "swingup-pixels)")


def _weights_update(run: Run, update: int | str) -> int:
    """The update whose weights are read: ``update`` (resolved), which must have them; "last"
    takes the last update with weights."""
    from volatility.stats.rollout import resolve_update

    index = resolve_update(run, update)
    if run.has_weights([index]):
        return index
    kept = run.weight_updates
    if update in ("last", None) and kept.size:
        return int(kept[-1])
    near = kept[np.argsort(np.abs(kept - index))[:2]] if kept.size else []
    hint = f" (the nearest are {', '.join(str(int(u)) for u in sorted(near))})" if len(near) \
        else ""
    raise ValueError(f"update {index} of {run.name} has no weights: they are kept every "
                     f"{run.checkpoint_every} updates; choose one of run.weight_updates{hint}")


def _network_params(run: Run, update: int, member: int) -> dict[str, Any]:
    """One network's parameters by name: the shared arrays (stored without a member
    dimension, whether or not :meth:`Run.parameters` gives them one) and member ``member``'s
    own."""
    names = list(run.decision_model.parameters)
    shared = set((run.meta.get("decision_model") or {}).get("shared") or ())
    stored = run.checkpoints
    out = {}
    for name, p in zip(names, run.parameters([update])):
        value = p[0]
        own = stored[name].ndim - 1 - (0 if name in shared else 1)  # one network's dims
        out[name] = value[member] if value.ndim > own else value
    return out


def feature_maps(run: RunLike, frames: np.ndarray, update: int | str = "last",
                 member: int = 0) -> list[np.ndarray]:
    """The activations (after ReLU) of each convolutional layer of checkpoint ``update`` for
    frame pairs ``frames`` (uint8 ``[N, 2, H, W]``): one float32 ``[N, C, h, w]`` per layer.

    The convolutional layers are shared by the members; ``member`` matters only to kinds whose
    members have their own. :func:`volatility.data.models.cnn.conv_features` computes them.
    """
    import torch

    from volatility.data.models.cnn import conv_features

    run = _open(run)
    _cnn(run)
    index = _weights_update(run, update)
    if not 0 <= member < run.ensemble_size:
        raise ValueError(f"member {member} is outside 0..{run.ensemble_size - 1}")
    params = _network_params(run, index, member)
    with torch.no_grad():
        out = conv_features(run.decision_model, params,
                            torch.as_tensor(np.asarray(frames, dtype=np.uint8)))
    return [np.asarray(a.detach().cpu().numpy() if hasattr(a, "detach") else a,
                       dtype=np.float32) for a in out]


def rotating_time(theta_dot: np.ndarray) -> int:
    """The default time of Figure 10: where the pole rotates fastest (the largest
    ``|theta_dot|``), after the start state where the rollout has more than one state."""
    speed = np.abs(np.asarray(theta_dot, dtype=np.float64))
    if speed.size <= 1:
        return 0
    return 1 + int(np.nanargmax(speed[1:]))


def _frame_pair(run: Run, task: Any, update: int, state: Any, time: int | None
                ) -> tuple[np.ndarray, str]:
    """The frame pair ``[1, 2, H, W]`` and the words that say where it comes from."""
    from volatility.stats.rollout import trajectory

    names = list(run.state_variables)
    if state is not None:
        if isinstance(state, Mapping):
            unknown = sorted(set(state) - set(names))
            if unknown:
                raise ValueError(f"state: unknown variables {', '.join(unknown)}; the run's "
                                 f"are {', '.join(names)}")
            start = dict(zip(names, getattr(task, "start_state", ()) or [0.0] * len(names)))
            values = [float(state.get(n, start.get(n, 0.0))) for n in names]
        else:
            values = [float(v) for v in np.asarray(state, dtype=np.float64).ravel()]
        if len(values) != len(names) or not all(math.isfinite(v) for v in values):
            raise ValueError(f"state must give {len(names)} finite values ({', '.join(names)}), "
                             f"got {state!r}")
        frames = task.render_observation(np.array([values]))  # its previous: previous_states
        where = "a given state (its previous: the task's previous_states)\n" + ", ".join(
            f"{n} = {v:+.2f}" for n, v in zip(names, values))
        return np.asarray(frames, dtype=np.uint8), where
    if time is not None and time < 0:
        raise ValueError(f"time must be a time step >= 0, got {time}")
    steps = max(1, ROLLOUT_STEPS if time is None else time)
    path = trajectory(run, update, steps)
    states = np.stack([path[n].values for n in names], axis=-1)
    if time is None:
        key = "theta_dot" if "theta_dot" in names else names[-1]
        time = rotating_time(path[key].values)
        why = " (the pole rotates fastest)"
        if not abs(float(path[key].values[time])) > STILL:
            time, why = 0, f" (the pole does not rotate in its first {steps} steps)"
    else:
        why = ""
    pair = seen_frames(task, states[max(0, time - 1): time + 1])[-1:]
    where = (f"time step {time} of the greedy rollout{why}\n"
             + ", ".join(f"{n} = {states[time, k]:+.2f}" for k, n in enumerate(names)))
    return pair, where


def _checked_features(features: Sequence[Sequence[int]], maps: list[np.ndarray]
                      ) -> list[tuple[int, ...]]:
    chosen = [tuple(int(f) for f in layer) for layer in features]
    if len(chosen) != len(maps):
        raise ValueError(f"features gives {len(chosen)} layers but the network has "
                         f"{len(maps)} convolutional layers: give one tuple per layer")
    for k, (layer, activation) in enumerate(zip(chosen, maps)):
        count = activation.shape[1]
        bad = [f for f in layer if not 0 <= f < count]
        if not layer or bad:
            raise ValueError(f"layer {k + 1} has features 0..{count - 1} (0-based); got "
                             f"{list(layer)}")
    return chosen


def plot_features(run: RunLike, update: int | str = "last", state: Any = None,
                  time: int | None = None,
                  features: Sequence[Sequence[int]] = FEATURES, member: int = 0,
                  figure: Any = None) -> Any:
    """Figure 10: two input frames and feature maps of each convolutional layer.

    Args:
        run: a pixel run (decision model ``cnn``) or its directory.
        update: the checkpoint: ``"last"`` (the last with weights) or an update index that
            has weights (``run.weight_updates``).
        state: a state (values in state order, or ``{name: value}`` with the start state's
            values for the rest) whose frame pair is shown; its previous frame is the task's
            ``previous_states``. Give ``state`` or ``time``, not both.
        time: a time step of the greedy rollout of ``update`` from the start state (the pair
            the agent saw then); default: where the pole rotates fastest in the first
            :data:`ROLLOUT_STEPS` steps.
        features: per convolutional layer, the (0-based) features to show.
        member: the member whose network is read (the convolutional layers are shared).
        figure: a matplotlib Figure to draw into (default a new one, without pyplot).

    Returns:
        The Figure: one row of the two frames, then one row per layer; each map with its own
        colour bar. ``figure.features_info``: the update, where the frames come from and the
        features shown. Raises :class:`~volatility.data.records.RunError` for a run that is not
        a pixel run, ``ValueError`` for a bad update, state, time or feature.
    """
    from matplotlib.figure import Figure

    from volatility.stats.rollout import task_of

    run = _open(run)
    _cnn(run)
    if state is not None and time is not None:
        raise ValueError("give a state or a time, not both")
    index = _weights_update(run, update)
    task = task_of(run)
    if not is_pixel_task(task):
        raise RunError(f"{run.name}'s task {run.task!r} draws no frames, so it has no input "
                       "frames to show")
    pair, where = _frame_pair(run, task, index, state, time)
    maps = feature_maps(run, pair, index, member)
    chosen = _checked_features(features, maps)
    columns = max(2, max(len(c) for c in chosen))
    rows = 1 + len(chosen)
    h, w = pair.shape[-2:]
    cell = (3.4, max(1.5, 3.4 * h / w + 0.6))
    if figure is None:
        figure = Figure(figsize=(cell[0] * columns, cell[1] * rows), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for c, label in enumerate(("input frame 1: previous state", "input frame 2: state")):
        ax = axes[0, c]
        ax.imshow(pair[0, c], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(f"{label}\n{w} x {h} pixels", fontsize=9)
    for k, (layer, activation) in enumerate(zip(chosen, maps)):
        count = activation.shape[1]
        for c, f in enumerate(layer):
            ax = axes[1 + k, c]
            image = ax.imshow(activation[0, f], cmap="magma", interpolation="nearest",
                              vmin=0.0, vmax=max(float(activation[0, f].max()), 1e-12))
            size = f"{activation.shape[3]} x {activation.shape[2]}"
            ax.set_title(f"layer {k + 1}, feature {f + 1} of {count} ({size})", fontsize=9)
            bar = figure.colorbar(image, ax=ax, shrink=0.8)
            bar.set_label("activation (ReLU)", fontsize=7)
            bar.ax.tick_params(labelsize=7)
    try:
        at = f"update {index} (step {int(run.steps[index])})"
    except RunError:  # weights every k updates and no decision record of every update
        at = f"update {index}"
    figure.suptitle(f"Fig. 10: input frames and convolutional features of {run.name}\n{at}, "
                    f"{where}", fontsize=9)
    figure.features_info = {"update": index, "where": where,
                            "features": [list(c) for c in chosen]}
    return figure
