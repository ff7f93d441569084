"""What every movie's canvas shares: one off-screen figure redrawn in place (blitting), its
size in pixels, the colours of actions, and the map panel (a 2-D slice of states with a red
dot at the agent).

A canvas lays its figure out in "base pixels" (its default size) and scales the dpi to the
width asked for, so text and lines keep their proportions at any width; both sides of a frame
are multiples of 16 (an MP4's macro blocks). Per task, :mod:`volatility.plots.canvases` holds
the pictures drawn beside the map (the cart-pole, the environment's own picture, the walker's
traces); :mod:`volatility.plots.movies` composes them into a movie.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["Blitter", "frame_size", "action_colours", "action_labels", "MapPanel", "DPI",
           "SIGNED_COLOURS", "MAX_FRAMES", "GYM_SIZE", "slice_words", "fit_text", "inside",
           "broken_path"]

MAX_FRAMES = 2000
"""The most frames a movie may have: a rollout of one whole evaluation episode (2000 steps), or
2000 updates of a decisions movie. Every frame of a swing-up slice that follows the agent costs
a whole slice analysis of the window (120 frames of a 20-member run: about a minute on two
cores), so more would run for hours; a longer episode or run takes ``every``."""
GYM_SIZE = (1216, 480)
"""The default frame size in pixels (width, height) of a gymnasium run's movie: the
environment's picture (the walker at its own 600 x 400 pixels) beside its map or traces.
Another ``width`` scales everything."""
DPI = 100
"""Dots per inch of a canvas at its base size."""
SIGNED_COLOURS = {-1.0: "#3b6fb6", 0.0: "#bdbdbd", 1.0: "#e08a2c"}
"""The colours of the actions -1, 0 and +1 (push left, none, right)."""
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")
"""The colours of other actions, in the order of their index."""


def frame_size(width: int | None, base: tuple[int, int], min_height: int = 160
               ) -> tuple[int, int]:
    """Frame width and height in pixels for a canvas of ``base`` (width, height) base pixels:
    ``width`` rounded to a multiple of 16 (at least 320; default the base width), the height in
    proportion, a multiple of 16 too."""
    base_w, base_h = base
    width = base_w if width is None else max(320, int(round(width / 16)) * 16)
    height = max(min_height, int(round(width * base_h / base_w / 16)) * 16)
    return width, height


def action_labels(action_space: dict, actions: Sequence[float]) -> list[str]:
    """A legend's name of each action: the run's action name (run.json ``action_space.name``,
    default ``action``) with the value, signed where every action is -1, 0 or +1."""
    name = str(action_space.get("name") or "action")
    signed = set(float(a) for a in actions) <= set(SIGNED_COLOURS)
    return [f"{name} {a:+g}" if signed else f"{name} {a:g}" for a in actions]


def action_colours(actions: Sequence[float], other: str | None = None) -> list[str]:
    """One colour per action: :data:`SIGNED_COLOURS` where every action is -1, 0 or +1; else
    ``other`` for each action that is not (or, without ``other``, the :data:`PALETTE`)."""
    actions = [float(a) for a in actions]
    if other is not None:
        return [SIGNED_COLOURS.get(a, other) for a in actions]
    if set(actions) <= set(SIGNED_COLOURS):
        return [SIGNED_COLOURS[a] for a in actions]
    return [PALETTE[k % len(PALETTE)] for k in range(len(actions))]


def slice_words(grid, follow: bool, symbols: dict[str, str] | None = None) -> str:
    """How a movie names its slice: through the agent's state, or fixed at ``grid``'s values
    (each variable written as in ``symbols``)."""
    fixed = ", ".join(f"{(symbols or {}).get(v, v)} = {x:g}" for v, x in grid.fixed.items())
    return ("slice through the agent's state" if follow
            else f"fixed slice ({fixed or 'defaults'})")


def inside(text, margin: float = 8.0) -> bool:
    """Whether ``text`` (a matplotlib Text of a canvas's Agg figure) lies inside its figure,
    with ``margin`` base pixels to spare on the left and the right (scaled with the figure's
    dpi, as everything else a canvas draws)."""
    figure = text.get_figure()
    pad = margin * figure.dpi / DPI
    box = text.get_window_extent(figure.canvas.get_renderer())
    return box.x0 >= figure.bbox.x0 + pad and box.x1 <= figure.bbox.x1 - pad


def fit_text(text, margin: float = 8.0, smallest: float = 6.0) -> None:
    """Shrink the font of ``text`` (a matplotlib Text of a canvas's Agg figure, its string set)
    until it lies inside its figure with ``margin`` base pixels to spare on each side (at most
    to ``smallest`` points; a string still too wide then loses its end to an ellipsis, keeping
    its first dozen characters), so a long title is never clipped by the frame's edge. A text
    that fits is left as it is."""
    while not inside(text, margin) and text.get_fontsize() > smallest:
        text.set_fontsize(max(smallest, text.get_fontsize() - 0.5))
    words = text.get_text()
    while not inside(text, margin) and len(words) > 12:
        words = words[:-1]
        text.set_text(words.rstrip() + "…")


def broken_path(xs: np.ndarray, ys: np.ndarray, wrap_x: bool, wrap_y: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """A path's points with a gap (NaN) where an angle coordinate wraps (a step longer than pi
    across the -pi/pi edge), so the line drawn does not cross the whole map."""
    xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
    jumps = np.zeros(max(len(xs) - 1, 0), dtype=bool)
    for values, wraps in ((xs, wrap_x), (ys, wrap_y)):
        if wraps:
            jumps |= np.abs(np.diff(values)) > np.pi
    where = np.flatnonzero(jumps) + 1
    return np.insert(xs, where, np.nan), np.insert(ys, where, np.nan)


class Blitter:
    """One Agg figure of ``width`` x ``height`` pixels laid out on ``base_width`` base pixels:
    :meth:`animate` draws everything but the artists that change once, :meth:`frame` redraws
    only those (much faster than a figure per frame)."""

    def __init__(self, width: int, height: int, base_width: float):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.width, self.height = width, height
        dpi = DPI * width / base_width
        self.figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
        FigureCanvasAgg(self.figure)
        self.artists: list = []

    def animate(self, artists: list) -> None:
        """Draw everything but ``artists`` once; frames then redraw only those (blitting)."""
        self.artists = list(artists)
        for artist in self.artists:
            artist.set_animated(True)
        canvas = self.figure.canvas
        canvas.draw()
        self.background = canvas.copy_from_bbox(self.figure.bbox)

    def frame(self) -> np.ndarray:
        """The current frame, uint8 ``[height, width, 3]``."""
        canvas = self.figure.canvas
        canvas.restore_region(self.background)
        for artist in self.artists:
            self.figure.draw_artist(artist)
        image = np.asarray(canvas.buffer_rgba())[..., :3]
        return np.ascontiguousarray(image[: self.height, : self.width])


class MapPanel:
    """The map of a movie: an image over a 2-D slice of states (``extent`` ``(x0, x1, y0,
    y1)``), a red dot at the agent (kept inside the slice; none with ``dot_size`` ``None``)
    and, with ``path``, the line of its states so far."""

    def __init__(self, ax, extent: tuple[float, float, float, float], image: np.ndarray, *,
                 dot_size: float | None, path: bool = False, **imshow):
        self.ax, self.extent = ax, extent
        self.image = ax.imshow(image, origin="lower", extent=extent, aspect="auto",
                               interpolation="nearest", **imshow)
        self.path = ax.plot([], [], color="white", lw=1.4, alpha=0.9)[0] if path else None
        self.dot = None if dot_size is None else ax.scatter(
            [0], [0], s=dot_size, c="red", edgecolors="white", linewidths=1.2, zorder=3)

    @classmethod
    def over(cls, ax, grid, image: np.ndarray, **options) -> MapPanel:
        """The panel over ``grid``'s slice (its first two axes, labelled on ``ax``)."""
        first, second = grid.names
        extent = (*grid.coords[first][[0, -1]], *grid.coords[second][[0, -1]])
        ax.set_xlabel(grid.label(first))
        ax.set_ylabel(grid.label(second))
        return cls(ax, extent, image, **options)

    @property
    def artists(self) -> list:
        """What changes from frame to frame."""
        return [a for a in (self.image, self.path, self.dot) if a is not None]

    def show(self, data: np.ndarray, x: float | None = None, y: float | None = None) -> None:
        """Show ``data`` with the dot at ``(x, y)`` (clamped into the slice)."""
        lo1, hi1, lo2, hi2 = self.extent
        self.image.set_data(data)
        if self.dot is not None:
            self.dot.set_offsets([[min(max(x, lo1), hi1), min(max(y, lo2), hi2)]])
