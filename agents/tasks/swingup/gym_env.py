"""The swing-up task as gymnasium environments (state or grey-frame observations), and a
numpy-only renderer of its states."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from agents.tasks.swingup.batch import START_STATE, ArrayLike, SwingUpBatch, as_array
from agents.tasks.swingup.physics import SwingUpPhysics
from agents.tasks.swingup.pixels import (
    PIXEL_FORCE,
    Screen,
    frame_pairs,
    previous_states,
    render_grey,
)

# Colours (RGB) of the drawing.
_BACKGROUND = (255, 255, 255)
_TRACK = (150, 150, 150)
_WALL = (70, 70, 70)
_CART = (40, 90, 170)
_POLE = (205, 120, 40)
_PIVOT = (20, 20, 20)

#: Thickness of the drawn pole, and sizes of wall and pivot, in metres.
_POLE_THICKNESS = 0.06
_WALL_THICKNESS = 0.1
_WALL_HEIGHT = 0.5
_PIVOT_RADIUS = 0.035

#: Bounds of the observed velocities (m/s, rad/s). They are generous: simple bang-bang
#: policies (pushing along x_dot, or pumping the pole) reach about 11 m/s and 46 rad/s under
#: the default physics. (Infinite bounds would do as well, but gymnasium's checker warns.)
SPEED_BOUND = 50.0
ANGULAR_SPEED_BOUND = 100.0


def _fill_rect(
    image: np.ndarray, left: float, right: float, top: float, bottom: float, colour: tuple
) -> None:
    """Paint pixels whose centres lie in [left, right] x [top, bottom] (pixel coordinates)."""
    height, width = image.shape[:2]
    c0, c1 = max(int(np.ceil(left - 0.5)), 0), min(int(np.floor(right - 0.5)) + 1, width)
    r0, r1 = max(int(np.ceil(top - 0.5)), 0), min(int(np.floor(bottom - 0.5)) + 1, height)
    if c0 < c1 and r0 < r1:
        image[r0:r1, c0:c1] = colour


def _fill_capsule(
    image: np.ndarray, start: np.ndarray, end: np.ndarray, radius: float, colour: tuple
) -> None:
    """Paint pixels within ``radius`` of the segment start-end (pixel (col, row) coordinates).

    A segment of length zero is a disc.
    """
    height, width = image.shape[:2]
    low = np.floor(np.minimum(start, end) - radius).astype(int)
    high = np.ceil(np.maximum(start, end) + radius).astype(int) + 1
    c0, r0 = max(low[0], 0), max(low[1], 0)
    c1, r1 = min(high[0], width), min(high[1], height)
    if c0 >= c1 or r0 >= r1:
        return
    cols = np.arange(c0, c1) + 0.5
    rows = np.arange(r0, r1)[:, None] + 0.5
    direction = end - start
    length2 = float(direction @ direction)
    if length2 > 0:
        t = ((cols - start[0]) * direction[0] + (rows - start[1]) * direction[1]) / length2
        t = np.clip(t, 0.0, 1.0)
    else:
        t = np.zeros((1, 1))
    dc = cols - (start[0] + t * direction[0])
    dr = rows - (start[1] + t * direction[1])
    inside = dc * dc + dr * dr <= radius * radius
    image[r0:r1, c0:c1][inside] = colour


def render_state(
    state: ArrayLike,
    physics: SwingUpPhysics | None = None,
    width: int = 480,
    height: int = 240,
) -> np.ndarray:
    """Draw one state (x, x_dot, theta, theta_dot) as an RGB image ``[height, width, 3]`` uint8.

    The track and both walls, the cart box, the pole as a thick line from its pivot, and the
    pivot. The scale (pixels per metre) is the largest that shows the walls and the pole in
    every position the cart can take; the pivot sits on the horizontal centre line. For video
    encoders, keep both sides multiples of 16 (the default 480 x 240 is).
    """
    physics = physics if physics is not None else SwingUpPhysics()
    values = as_array(state).astype(np.float64).reshape(-1)
    if values.shape != (4,):
        raise ValueError(f"state must hold 4 numbers (x, x_dot, theta, theta_dot), got {values}")
    x, _, theta, _ = values
    # Wide enough for the walls and for a horizontal pole on a cart against a wall.
    half_span = max(physics.wall_x + _WALL_THICKNESS, physics.x_limit + physics.pole_length) + 0.1
    half_rise = physics.pole_length + 0.1
    scale = min(width / (2 * half_span), height / (2 * half_rise))

    def to_pixels(wx: float, wy: float) -> np.ndarray:
        return np.array([width / 2 + wx * scale, height / 2 - wy * scale])

    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = _BACKGROUND
    floor = -physics.cart_height / 2
    left, track_y = to_pixels(-physics.wall_x, floor)
    right, _ = to_pixels(physics.wall_x, floor)
    _fill_rect(image, left, right, track_y - 1, track_y + 1, _TRACK)
    for side in (-1.0, 1.0):
        inner, top = to_pixels(side * physics.wall_x, floor + _WALL_HEIGHT)
        outer, bottom = to_pixels(side * (physics.wall_x + _WALL_THICKNESS), floor)
        _fill_rect(image, min(inner, outer), max(inner, outer), top, bottom + 1, _WALL)
    cart_left, cart_top = to_pixels(x - physics.cart_width / 2, physics.cart_height / 2)
    cart_right, cart_bottom = to_pixels(x + physics.cart_width / 2, -physics.cart_height / 2)
    _fill_rect(image, cart_left, cart_right, cart_top, cart_bottom, _CART)
    pivot = to_pixels(x, 0.0)
    tip = to_pixels(x + physics.pole_length * np.sin(theta), physics.pole_length * np.cos(theta))
    # At least a pixel thick, so that small frames (the pixel task) still show the pole.
    _fill_capsule(image, pivot, tip, max(_POLE_THICKNESS * scale / 2, 0.75), _POLE)
    _fill_capsule(image, pivot, pivot, max(_PIVOT_RADIUS * scale, 0.75), _PIVOT)
    return image


class CartPoleSwingUp(gymnasium.Env):
    """Swing a pole up from hanging down and balance it, pushing its cart between two walls.

    Observation: float32 (x, x_dot, theta, theta_dot), theta = 0 upright, wrapped to (-pi, pi].
    Actions: 0 push left, 1 no push, 2 push right. Reward: +1 with the pole within 45 degrees of
    upright, -1 within 45 degrees of hanging down, 0 otherwise. The task is continuing: an
    episode never terminates (gymnasium's registration truncates it after the evaluation length).
    The start is deterministic (:data:`START_STATE`); ``reset(options={"state": [...]})`` starts
    elsewhere.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self, physics: SwingUpPhysics | None = None, render_mode: str | None = None
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.physics = physics if physics is not None else SwingUpPhysics()
        self.render_mode = render_mode
        self._simulation = SwingUpBatch(1, self.physics)
        high = np.array(
            [self.physics.x_limit, SPEED_BOUND, np.pi, ANGULAR_SPEED_BOUND], dtype=np.float32
        )
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float32)
        self.action_space = spaces.Discrete(3)

    def _observation(self) -> np.ndarray:
        return self._simulation.state[0].numpy().astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to the start state (pole down, cart at rest), or to ``options["state"]``."""
        super().reset(seed=seed)
        state = (options or {}).get("state", START_STATE)
        self._simulation.reset(state)
        return self._observation(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Push with ``action - 1`` (0, 1, 2 -> -1, 0, +1 units of force) for one control step;
        the task never terminates (gymnasium's TimeLimit truncates after 2000 steps)."""
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0, 1 or 2, got {action!r}")
        state, reward = self._simulation.step(np.array([int(action) - 1.0]))
        return state[0].numpy().astype(np.float32), float(reward[0]), False, False, {}

    def render(self) -> np.ndarray | None:
        """The current state drawn as an RGB array (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render mode; make the env with render_mode='rgb_array'"
            )
            return None
        return render_state(self._simulation.state[0], self.physics)


class CartPoleSwingUpPixels(CartPoleSwingUp):
    """:class:`CartPoleSwingUp` observed as two grey frames (the pixel task).

    Observation: uint8 ``[2, H, W]``, the previous and the current frame drawn by
    :func:`agents.tasks.swingup.pixels.render_grey` on ``screen`` (default :meth:`Screen.fit`
    of the physics, 64 x 24). After a reset the previous frame is that of
    :func:`agents.tasks.swingup.pixels.previous_states` of the state (so the start state, at
    rest, is seen twice). ``physics`` defaults to :class:`SwingUpPhysics` with ``force = 0.2``
    (the authors' pixel variant). Actions, reward, truncation and ``render()`` are the state
    env's.
    """

    def __init__(
        self, physics: SwingUpPhysics | None = None, screen: Screen | None = None,
        render_mode: str | None = None,
    ) -> None:
        physics = physics if physics is not None else SwingUpPhysics(force=PIXEL_FORCE)
        super().__init__(physics, render_mode=render_mode)
        self.screen = screen if screen is not None else Screen.fit(physics)
        self.observation_space = spaces.Box(
            low=0, high=255, shape=(2,) + self.screen.shape, dtype=np.uint8
        )
        self._frame = np.zeros(self.screen.shape, dtype=np.uint8)

    def _observation(self) -> np.ndarray:
        state = self._simulation.state
        pair = frame_pairs(previous_states(state, self.physics.control_dt), state, self.physics,
                           self.screen)[0].numpy()
        self._frame = pair[1].copy()
        return pair

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """As :meth:`CartPoleSwingUp.step`; the observation is (last frame, new frame)."""
        _, reward, terminated, truncated, info = super().step(action)
        frame = render_grey(self._simulation.state, self.physics, self.screen)[0].numpy()
        observation = np.stack((self._frame, frame))
        self._frame = frame
        return observation, reward, terminated, truncated, info
