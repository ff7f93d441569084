"""Grey frames of swing-up states, many at once: the observation of the pixel task.

:func:`render_grey` draws states ``[N, 4]`` as uint8 images ``[N, H, W]`` in one batched torch
computation on the states' device (no Python loop over states). The picture, in the world
window of a :class:`Screen`: a dark background, the track under the cart between the two walls,
the walls, the cart box centred on the pivot, and the pole drawn over the cart as a rotated
rectangle from the pivot. Each shape is anti-aliased by the area of each pixel it covers and
the shapes are composited in that order (coverage as opacity):

- the track, the walls and the cart are axis-aligned boxes: their coverage of a pixel is exact,
  the outer product of two 1-D interval overlaps. The track and walls never move, so they are
  drawn once per (screen, physics, device) and cached;
- the pole's coverage is the product of its coverage across (a strip of its thickness) and
  along (a strip of its length). Each strip's coverage is exact at every angle: the fraction
  of the pixel square on one side of a line is the distribution function of the square's
  projection on the line's normal (a trapezoid, piecewise quadratic); only the two corners of
  the far end are approximated by the product. Only a window around each cart (fixed size,
  just large enough for the cart and the pole at any angle) is computed per state.

Coordinates and coverages are float64 and use only correctly rounded IEEE operations (no fused
or approximate ones), then each pixel is quantised by rounding half up, so the CPU and a GPU
give the same bytes except where the pole's sine or cosine differ in their last bit and that
moves a pixel value across a rounding boundary: astronomically rare.

:func:`previous_states` makes the earlier frame of a state that has none (a grid or probe state):
the state moved back one control step at its own velocities. :func:`frame_pairs` draws the
observation of the pixel task: the previous and the current frame, ``[N, 2, H, W]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from agents.tasks.swingup.physics import TWO_PI, SwingUpPhysics

__all__ = [
    "BACKGROUND_GREY",
    "CART_GREY",
    "PIXEL_FORCE",
    "POLE_GREY",
    "POLE_THICKNESS",
    "TRACK_GREY",
    "TRACK_THICKNESS",
    "WALL_GREY",
    "WALL_HEIGHT",
    "WALL_THICKNESS",
    "Screen",
    "frame_pairs",
    "previous_states",
    "render_grey",
]

#: Force per unit action (N) of the pixel variant's default physics (the authors' pixel
#: swing-up pushed with 0.2 N instead of 0.15).
PIXEL_FORCE = 0.2

#: Grey levels (0-255) of the shapes; each is distinct, the pole brightest.
BACKGROUND_GREY = 0
TRACK_GREY = 70
WALL_GREY = 120
CART_GREY = 175
POLE_GREY = 255

#: Sizes of the drawn shapes (m). The pole, the track and the walls are drawn at least one
#: pixel thick (:data:`MIN_PIXELS`), so small screens (64 x 24) still show them.
POLE_THICKNESS = 0.06
TRACK_THICKNESS = 0.04
WALL_THICKNESS = 0.1
WALL_HEIGHT = 0.5
MIN_PIXELS = 1.0

#: Empty pixels :meth:`Screen.fit` leaves around everything that can be drawn.
FIT_MARGIN_PIXELS = 1.0

#: States drawn per pass: the temporaries of one pass stay in the CPU's caches.
CHUNK = 256


def _drawn_extent(physics: SwingUpPhysics) -> tuple[float, float]:
    """Half width and half height (m) around the pivot line that everything drawn can reach:
    the walls, and a pole at any angle on a cart anywhere between the walls."""
    floor = -physics.cart_height / 2
    half_x = max(physics.wall_x + WALL_THICKNESS,
                 physics.x_limit + physics.pole_length + POLE_THICKNESS / 2)
    half_y = max(physics.pole_length + POLE_THICKNESS / 2, physics.cart_height / 2,
                 floor + WALL_HEIGHT, -(floor - TRACK_THICKNESS))
    return half_x, half_y


@dataclass(frozen=True)
class Screen:
    """A frame's size in pixels and the world window it shows.

    ``x_range`` and ``y_range`` (m; the pivot line is ``y = 0``) default to
    :meth:`fit` of the default :class:`SwingUpPhysics` geometry. The documented sizes are
    64 x 24 (the default) and 84 x 84.
    """

    width: int = 64
    """Pixels per row."""
    height: int = 24
    """Rows."""
    x_range: tuple[float, float] | None = None
    """World ``(left, right)`` edges of the frame (m)."""
    y_range: tuple[float, float] | None = None
    """World ``(bottom, top)`` edges of the frame (m)."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) and value >= 4):
                raise ValueError(f"Screen.{name} must be an integer >= 4, got {value!r}")
            object.__setattr__(self, name, int(value))
        if (self.x_range is None) != (self.y_range is None):
            raise ValueError("give Screen both x_range and y_range, or neither (fitted)")
        if self.x_range is None:
            fitted = Screen.fit(None, self.width, self.height)
            object.__setattr__(self, "x_range", fitted.x_range)
            object.__setattr__(self, "y_range", fitted.y_range)
        for name in ("x_range", "y_range"):
            try:
                low, high = (float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"Screen.{name} must be two numbers (low, high), "
                                 f"got {getattr(self, name)!r}") from None
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"Screen.{name} must be finite with low < high, "
                                 f"got {(low, high)}")
            object.__setattr__(self, name, (low, high))

    @classmethod
    def fit(cls, physics: SwingUpPhysics | None = None, width: int = 64,
            height: int = 24) -> Screen:
        """The window of square pixels, centred on the pivot line at ``x = 0``, with the largest
        scale that shows the track, both walls, the cart and the whole pole at any angle and any
        cart position between the walls, with :data:`FIT_MARGIN_PIXELS` to spare."""
        half_x, half_y = _drawn_extent(physics if physics is not None else SwingUpPhysics())
        scale = min((width - 2 * FIT_MARGIN_PIXELS) / (2 * half_x),
                    (height - 2 * FIT_MARGIN_PIXELS) / (2 * half_y))
        if not scale > 0:
            raise ValueError(f"a {width} x {height} screen is too small to fit; use at least 4 x 4")
        x, y = width / (2 * scale), height / (2 * scale)
        return cls(width, height, (-x, x), (-y, y))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` of a frame."""
        return self.height, self.width

    @property
    def pixels_per_metre(self) -> tuple[float, float]:
        """Horizontal and vertical scale (pixels per metre; equal for a fitted screen)."""
        return (self.width / (self.x_range[1] - self.x_range[0]),
                self.height / (self.y_range[1] - self.y_range[0]))

    def shows(self, physics: SwingUpPhysics) -> bool:
        """Whether the window holds everything :func:`render_grey` can draw under ``physics``."""
        half_x, half_y = _drawn_extent(physics)
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        slack = 1e-9 * max(half_x, half_y)
        return x0 <= -half_x + slack and x1 >= half_x - slack and \
            y0 <= -half_y + slack and y1 >= half_y - slack

    def to_dict(self) -> dict[str, Any]:
        """``{"width", "height", "x_range", "y_range"}`` (JSON; :meth:`from_dict` inverts it)."""
        return {"width": self.width, "height": self.height,
                "x_range": list(self.x_range), "y_range": list(self.y_range)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Screen:
        """The screen of :meth:`to_dict`; missing keys take their defaults, unknown ones are a
        ``ValueError`` naming them."""
        unknown = sorted(set(values) - {"width", "height", "x_range", "y_range"})
        if unknown:
            raise ValueError(f"unknown Screen fields: {unknown}")
        values = dict(values)
        for name in ("x_range", "y_range"):
            if values.get(name) is not None:
                values[name] = tuple(values[name])
        return cls(**values)


@dataclass(frozen=True)
class _Layout:
    """Everything about a (screen, physics, device) that does not depend on the state."""

    scale_x: float
    scale_y: float
    left: float
    top: float
    pole_x: float
    """Pole length in horizontal pixels."""
    pole_y: float
    half_thickness: float
    """Half the pole's drawn thickness (pixels)."""
    cart_half_x: float
    cart_half_y: float
    reach_x: float
    """Half the window's width beyond the pole's horizontal extent (pixels)."""
    reach_y: float
    window: tuple[int, int]
    """(rows, columns) computed per state."""
    rows: torch.Tensor
    """float64 0 .. window rows - 1."""
    cols: torch.Tensor
    row_steps: torch.Tensor
    """int64 0 .. window rows - 1."""
    col_steps: torch.Tensor
    background: torch.Tensor
    """float64 ``[H * W]``: the track and walls on the background."""
    background_bytes: torch.Tensor
    """uint8 ``[H, W]``: the background quantised."""


def _overlap(low: torch.Tensor, high: torch.Tensor, count: int) -> torch.Tensor:
    """Coverage of pixels ``0 .. count - 1`` (pixel k spans [k, k + 1)) by [low, high]."""
    edges = torch.arange(count, dtype=torch.float64)
    return (torch.minimum(edges + 1, high) - torch.maximum(edges, low)).clamp_(0.0, 1.0)


def _box(image: torch.Tensor, columns: tuple[float, float], rows: tuple[float, float],
         grey: float) -> None:
    """Composite an axis-aligned box (pixel coordinates) of ``grey`` over ``image [H, W]``."""
    height, width = image.shape
    cover = (_overlap(torch.tensor(rows[0]), torch.tensor(rows[1]), height)[:, None]
             * _overlap(torch.tensor(columns[0]), torch.tensor(columns[1]), width)[None, :])
    image += cover * (grey - image)


@lru_cache(maxsize=16)
def _layout(screen: Screen, physics: SwingUpPhysics, device: str) -> _Layout:
    """The cached :class:`_Layout` (the background is drawn on the CPU, then copied)."""
    if not screen.shows(physics):
        raise ValueError(
            f"screen x_range {screen.x_range}, y_range {screen.y_range} does not show the whole "
            f"track, walls and pole of this physics; use Screen.fit(physics, "
            f"{screen.width}, {screen.height})")
    scale_x, scale_y = screen.pixels_per_metre
    left, top = screen.x_range[0], screen.y_range[1]
    thickness = max(POLE_THICKNESS * math.sqrt(scale_x * scale_y), MIN_PIXELS)
    cart_half_x = physics.cart_width / 2 * scale_x
    cart_half_y = physics.cart_height / 2 * scale_y
    reach_x = max(thickness / 2, cart_half_x)
    reach_y = max(thickness / 2, cart_half_y)
    pole_x, pole_y = physics.pole_length * scale_x, physics.pole_length * scale_y
    # The window starts 1 to 2 pixels before the lowest pixel coordinate drawn; pixels whose
    # centres lie up to a pixel beyond the shapes' bounding box can be touched (the corners of
    # the pole's product coverage), hence 3.5 pixels beyond the span.
    window = (min(math.ceil(pole_y + 2 * reach_y + 3.5), screen.height),
              min(math.ceil(pole_x + 2 * reach_x + 3.5), screen.width))

    image = torch.full(screen.shape, float(BACKGROUND_GREY), dtype=torch.float64)
    floor = (top + physics.cart_height / 2) * scale_y  # the cart's bottom edge, in rows
    track = max(TRACK_THICKNESS * scale_y, MIN_PIXELS)
    wall = max(WALL_THICKNESS * scale_x, MIN_PIXELS)
    inner = ((-physics.wall_x - left) * scale_x, (physics.wall_x - left) * scale_x)
    _box(image, inner, (floor, floor + track), TRACK_GREY)
    wall_rows = (floor - WALL_HEIGHT * scale_y, floor + track)
    _box(image, (inner[0] - wall, inner[0]), wall_rows, WALL_GREY)
    _box(image, (inner[1], inner[1] + wall), wall_rows, WALL_GREY)
    background_bytes = (image + 0.5).floor_().to(torch.uint8)

    device = torch.device(device)
    rows, cols = window
    return _Layout(
        scale_x, scale_y, left, top, pole_x, pole_y, thickness / 2, cart_half_x, cart_half_y,
        reach_x, reach_y, window,
        torch.arange(rows, dtype=torch.float64, device=device),
        torch.arange(cols, dtype=torch.float64, device=device),
        torch.arange(rows, device=device), torch.arange(cols, device=device),
        image.reshape(-1).to(device), background_bytes.to(device),
    )


def _as_states(states: Any, name: str = "states") -> torch.Tensor:
    """``states`` as a float64 ``[N, 4]`` tensor on its device (non-tensors: on the CPU)."""
    if not isinstance(states, torch.Tensor):
        states = torch.as_tensor(np.asarray(states, dtype=np.float64))
    if states.ndim != 2 or states.shape[1] != 4:
        raise ValueError(f"{name} must have shape [N, 4] (x, x_dot, theta, theta_dot), "
                         f"got {list(states.shape)}")
    if states.dtype.is_complex or states.dtype == torch.bool:
        raise ValueError(f"{name} must be real numbers, got {states.dtype}")
    states = states.to(torch.float64)
    if not bool(torch.isfinite(states[:, [0, 2]]).all()):
        raise ValueError(f"{name} must have finite x and theta")
    return states


def _draw(states: torch.Tensor, layout: _Layout, out: torch.Tensor) -> None:
    """Draw float64 ``states [M, 4]`` into ``out [M, H, W]`` uint8 (same device)."""
    count, height, width = out.shape
    out.copy_(layout.background_bytes.expand(count, height, width))
    if count == 0:
        return
    # Per state: the pivot, the pole's direction and the window's corner (pixel coordinates).
    x, theta = states[:, 0], states[:, 2]
    pivot_c = (x - layout.left) * layout.scale_x
    pivot_r = torch.full_like(x, layout.top * layout.scale_y)
    reach_c = torch.sin(theta) * layout.pole_x
    reach_r = torch.cos(theta) * (-layout.pole_y)
    length = torch.sqrt(reach_c * reach_c + reach_r * reach_r)
    u_c, u_r = reach_c / length, reach_r / length
    big = torch.maximum(u_c.abs(), u_r.abs())
    small = torch.minimum(u_c.abs(), u_r.abs())
    rows, cols = layout.window
    corner_c = ((pivot_c + torch.minimum(reach_c, torch.zeros_like(reach_c)) - layout.reach_x)
                .floor_().sub_(1).clamp_(0, width - cols))
    corner_r = ((pivot_r + torch.minimum(reach_r, torch.zeros_like(reach_r)) - layout.reach_y)
                .floor_().sub_(1).clamp_(0, height - rows))
    # Pixel centres of the window relative to the pivot, per state: [M, cols] and [M, rows].
    rel_c = (corner_c - pivot_c + 0.5)[:, None] + layout.cols
    rel_r = (corner_r - pivot_r + 0.5)[:, None] + layout.rows
    # Across the pole: d = -rel_c u_r + rel_r u_c; along: a = rel_c u_c + rel_r u_r. The four
    # strip-edge arguments (t/2 - d, t/2 + d, L - a, a) are outer sums of 1-D terms.
    half = layout.half_thickness
    across_c, across_r = -rel_c * u_r[:, None], rel_r * u_c[:, None]
    along_c, along_r = rel_c * u_c[:, None], rel_r * u_r[:, None]
    terms_c = torch.stack([half - across_c, half + across_c, length[:, None] - along_c, along_c])
    terms_r = torch.stack([-across_r, across_r, -along_r, along_r])
    # The trapezoid's breakpoints h = (p - q)/2, w = (p + q)/2 and the scales 1/(2q), 1/p^2.
    outer = ((big + small) / 2)[None, :, None, None]
    inner = ((big - small) / 2)[None, :, None, None]
    inv_2q = (0.5 / torch.clamp(small, min=1e-12))[None, :, None, None]
    inv_p2 = (1.0 / (big * big))[:, None, None]
    # The cart: exact box coverage, per window column and row.
    cart_c = _window_overlap(rel_c, layout.cart_half_x)
    cart_r = _window_overlap(rel_r, layout.cart_half_y)
    index = ((corner_r.to(torch.int64)[:, None] + layout.row_steps) * width)[:, :, None] \
        + (corner_c.to(torch.int64)[:, None] + layout.col_steps)[:, None, :]

    flat = out.view(count, height * width)
    shape = (min(CHUNK, count), rows, cols)
    edges = torch.empty((4,) + shape, dtype=torch.float64, device=out.device)
    spare = torch.empty_like(edges)
    value = torch.empty(shape, dtype=torch.float64, device=out.device)
    cover = torch.empty_like(value)
    grey = torch.empty(shape, dtype=torch.uint8, device=out.device)
    for start in range(0, count, CHUNK):
        stop = min(start + CHUNK, count)
        m = stop - start
        part = slice(start, stop)
        e, t = edges[:, :m], spare[:, :m]
        torch.add(terms_c[:, part, None, :], terms_r[:, part, :, None], out=e)
        # e <- p * (coverage - 1/2) of each strip edge: y - sign(y) relu(|y| - h)^2 / (2q)
        # with y = clamp(e, -w, w).
        w, h = outer[:, part], inner[:, part]
        torch.maximum(e, -w, out=e)
        torch.minimum(e, w, out=e)
        torch.abs(e, out=t)
        t.sub_(h).clamp_(min=0.0)
        t.mul_(t).mul_(inv_2q[:, part]).copysign_(e)
        e.sub_(t)
        pole = e[0].add_(e[1])
        pole.mul_(e[2].add_(e[3])).mul_(inv_p2[part]).clamp_(0.0, 1.0)
        v, c, g, spare0 = value[:m], cover[:m], grey[:m], t[0]
        idx = index[part].reshape(m, -1)
        torch.take(layout.background, idx, out=v.view(m, -1))
        # Over the background: the cart, then the pole (v <- v + coverage (grey - v)).
        torch.mul(cart_r[part, :, None], cart_c[part, None, :], out=c)
        v.sub_(c.mul_(torch.sub(v, CART_GREY, out=spare0)))
        v.sub_(spare0.copy_(v).sub_(POLE_GREY).mul_(pole))
        v.add_(0.5).floor_()
        g.copy_(v)
        flat[part].scatter_(1, idx, g.view(m, -1))


def _window_overlap(rel: torch.Tensor, half: float) -> torch.Tensor:
    """Coverage of window pixels (centres ``rel`` from the pivot) by ``[-half, half]``."""
    return (torch.minimum(rel + 0.5, torch.full_like(rel, half))
            - torch.maximum(rel - 0.5, torch.full_like(rel, -half))).clamp_(0.0, 1.0)


def render_grey(states: torch.Tensor, physics: SwingUpPhysics | None = None,
                screen: Screen | None = None) -> torch.Tensor:
    """Grey frames ``[N, H, W]`` uint8 of states ``[N, 4]``, on the states' device.

    States of any floating dtype are drawn as their float64 values (so float32 states give the
    frames of the same numbers in float64). ``physics`` defaults to :class:`SwingUpPhysics`,
    ``screen`` to :meth:`Screen.fit` of it; a screen whose window does not show the whole scene
    under ``physics`` is a ``ValueError``.
    """
    physics = physics if physics is not None else SwingUpPhysics()
    screen = screen if screen is not None else Screen.fit(physics)
    values = _as_states(states)
    out = torch.empty((len(values),) + screen.shape, dtype=torch.uint8, device=values.device)
    _draw(values, _layout(screen, physics, str(values.device)), out)
    return out


def previous_states(states: torch.Tensor, dt: float) -> torch.Tensor:
    """The states ``dt`` seconds earlier at their own velocities, ``[N, 4]``: ``(x - dt x_dot,
    x_dot, wrap(theta - dt theta_dot), theta_dot)``, angles wrapped into (-pi, pi] as the
    simulator wraps them. A state at rest is its own previous state.

    This is how the earlier frame of a state without one (a grid or probe state) is made.
    Computed in float64; returned in the input's floating dtype, on its device.
    """
    values = _as_states(states)
    dtype = states.dtype if isinstance(states, torch.Tensor) and states.is_floating_point() \
        else torch.float64
    out = values.clone()
    out[:, 0] = values[:, 0] - dt * values[:, 1]
    theta = values[:, 2] - dt * values[:, 3]
    wrapped = theta - TWO_PI * torch.ceil((theta - math.pi) / TWO_PI)
    out[:, 2] = torch.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)
    return out.to(dtype)


def frame_pairs(previous: torch.Tensor, current: torch.Tensor,
                physics: SwingUpPhysics | None = None,
                screen: Screen | None = None) -> torch.Tensor:
    """Observations ``[N, 2, H, W]`` uint8: channel 0 the frame of ``previous [N, 4]``, channel
    1 that of ``current [N, 4]``, drawn together (one batched pass) on their device."""
    physics = physics if physics is not None else SwingUpPhysics()
    screen = screen if screen is not None else Screen.fit(physics)
    before, now = _as_states(previous, "previous"), _as_states(current, "current")
    if before.shape != now.shape or before.device != now.device:
        raise ValueError(f"previous and current must have the same shape and device, got "
                         f"{list(before.shape)} on {before.device} and {list(now.shape)} on "
                         f"{now.device}")
    out = torch.empty((len(now), 2) + screen.shape, dtype=torch.uint8, device=now.device)
    both = torch.stack((before, now), dim=1).reshape(-1, 4)
    _draw(both, _layout(screen, physics, str(now.device)), out.view((-1,) + screen.shape))
    return out
