"""The grey-frame renderer, the pixel task and its gymnasium env (agents.tasks.swingup.pixels,
pixel_task, gym_env.CartPoleSwingUpPixels)."""

import json
import math
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import agents  # noqa: F401  (registers the envs)
from agents.tasks import get, known_tasks
from agents.tasks.swingup import (
    PROBE_POINTS,
    START_STATE,
    CartPoleSwingUpPixels,
    Screen,
    SwingUpBatch,
    SwingUpPhysics,
    SwingUpPixelsTask,
    frame_pairs,
    pixels,
    previous_states,
    render_grey,
)
from agents.tasks.swingup.physics import wrap_angle

SCREEN = Screen()
SCALE = SCREEN.pixels_per_metre[0]
#: Geometry that isolates one shape: a pole of no length, or a cart of no size.
NO_POLE = SwingUpPhysics(pole_length=1e-9)
NO_CART = SwingUpPhysics(cart_width=1e-9, cart_height=1e-9)


def states(*rows) -> torch.Tensor:
    """``[N, 4]`` float64 from (x, theta) pairs at rest."""
    return torch.tensor([[x, 0.0, theta, 0.0] for x, theta in rows], dtype=torch.float64)


def background(physics: SwingUpPhysics, screen: Screen) -> np.ndarray:
    return pixels._layout(screen, physics, "cpu").background_bytes.double().numpy()


def coverage(frame: torch.Tensor, physics: SwingUpPhysics, screen: Screen,
             grey: int) -> np.ndarray:
    """The coverage of each pixel by a shape of ``grey`` drawn over the background."""
    under = background(physics, screen)
    return (frame.double().numpy() - under) / (grey - under)


def random_states(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    limit = SwingUpPhysics().x_limit
    return torch.tensor(np.stack([rng.uniform(-limit, limit, n), rng.normal(0, 2, n),
                                  rng.uniform(-math.pi, math.pi, n), rng.normal(0, 5, n)], 1))


# --- the renderer --------------------------------------------------------------------------


def test_screen_defaults_round_trip_and_errors():
    assert (SCREEN.width, SCREEN.height) == (64, 24) and SCREEN.shape == (24, 64)
    assert SCREEN == Screen.fit(SwingUpPhysics(), 64, 24)
    sx, sy = SCREEN.pixels_per_metre
    assert sx == pytest.approx(sy) and sx > 8.5  # square pixels, about 9 per metre
    for screen in (SCREEN, Screen.fit(None, 84, 84), Screen(32, 32, (-4.0, 4.0), (-4, 4))):
        assert Screen.from_dict(json.loads(json.dumps(screen.to_dict()))) == screen
    for bad in (dict(width=2), dict(height=10.5), dict(x_range=(-1, 1)),
                dict(x_range=(1, -1), y_range=(0, 1)), dict(x_range="ab", y_range=(0, 1))):
        with pytest.raises(ValueError):
            Screen(**bad)
    with pytest.raises(ValueError, match="unknown Screen fields"):
        Screen.from_dict({"width": 64, "depth": 3})
    small = Screen(64, 24, (-2.0, 2.0), (-1.5, 1.5))  # cuts off the walls
    assert not small.shows(SwingUpPhysics())
    with pytest.raises(ValueError, match="Screen.fit"):
        render_grey(states((0.0, 0.0)), SwingUpPhysics(), small)


def test_grey_levels_are_distinct_and_the_pole_is_at_least_a_pixel_thick():
    levels = [pixels.BACKGROUND_GREY, pixels.TRACK_GREY, pixels.WALL_GREY, pixels.CART_GREY,
              pixels.POLE_GREY]
    assert len(set(levels)) == 5 and all(0 <= v <= 255 for v in levels)
    for screen in (SCREEN, Screen.fit(None, 84, 84)):
        assert 2 * pixels._layout(screen, SwingUpPhysics(), "cpu").half_thickness >= 1.0
    frame = render_grey(states((0.0, 0.0)))[0].numpy()
    assert frame[0, 0] == pixels.BACKGROUND_GREY
    assert frame.max() >= pixels.POLE_GREY // 2  # a 1-pixel pole straddles 2 columns at worst


def test_a_subpixel_shift_moves_the_cart_edges_monotonically():
    # theta = 0: the pole stands on the pivot row, so the cart's lower row holds only the cart
    # (and the track's static anti-aliased edge).
    shifts = np.linspace(0.0, 0.6, 7) / SCALE
    frames = render_grey(states(*[(s, 0.0) for s in shifts])).numpy().astype(int)
    pivot_row = SCREEN.y_range[1] * SCALE
    row = int(math.floor(pivot_row + 0.5))
    right = int((0.15 - SCREEN.x_range[0]) * SCALE)  # the column of the right edge
    left = int((-0.15 - SCREEN.x_range[0]) * SCALE)
    assert np.all(np.diff(frames[:, row, right]) >= 0)
    assert frames[-1, row, right] - frames[0, row, right] >= 50
    assert np.all(np.diff(frames[:, row, left]) <= 0)
    assert frames[0, row, left] - frames[-1, row, left] >= 50


@pytest.mark.parametrize("x", [0.0, 0.0371, -1.234, 2.15])
def test_the_cart_ink_is_its_area(x):
    frame = render_grey(states((x, 0.0)), NO_POLE, SCREEN)[0]
    ink = coverage(frame, NO_POLE, SCREEN, pixels.CART_GREY)
    area = NO_POLE.cart_width * NO_POLE.cart_height * SCALE**2
    assert ink.sum() == pytest.approx(area, abs=0.05)
    assert ink.max() <= 1.0 + 1e-9 and ink.min() >= -1e-9


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.0, math.pi / 4, 2.5, -1.9, math.pi])
def test_the_pole_coverage_matches_a_supersampled_rectangle(theta):
    x = 0.0537
    screen = Screen.fit(NO_CART)
    scale = screen.pixels_per_metre[0]
    frame = render_grey(states((x, theta)), NO_CART, screen)[0]
    ink = coverage(frame, NO_CART, screen, pixels.POLE_GREY)
    thickness = 2 * pixels._layout(screen, NO_CART, "cpu").half_thickness
    k = 64
    cols = (np.arange(screen.width * k) + 0.5) / k - (x - screen.x_range[0]) * scale
    rows = (np.arange(screen.height * k) + 0.5) / k - screen.y_range[1] * scale
    u_c, u_r = math.sin(theta), -math.cos(theta)
    along = cols[None, :] * u_c + rows[:, None] * u_r
    across = -cols[None, :] * u_r + rows[:, None] * u_c
    inside = (along >= 0) & (along <= NO_CART.pole_length * scale) & (abs(across) <= thickness / 2)
    reference = inside.reshape(screen.height, k, screen.width, k).mean(axis=(1, 3))
    assert np.abs(ink - reference).max() < 0.03
    assert ink.sum() == pytest.approx(NO_CART.pole_length * scale * thickness, rel=0.01)


def test_the_pole_points_up_at_zero_and_down_at_pi_and_right_at_half_pi():
    under = background(SwingUpPhysics(), SCREEN)
    up, down, right = (render_grey(states((0.0, theta))).numpy()[0] - under
                       for theta in (0.0, math.pi, math.pi / 2))
    pivot_row = int(round(SCREEN.y_range[1] * SCALE))
    pivot_col = int(round(-SCREEN.x_range[0] * SCALE))
    cart = slice(pivot_row - 2, pivot_row + 2)
    assert up[: pivot_row - 2].sum() > 1000 and up[pivot_row + 2:].sum() == 0
    assert down[pivot_row + 2:].sum() > 1000 and down[: pivot_row - 2].sum() == 0
    assert right[cart, pivot_col + 3:].sum() > 1000 and right[cart, : pivot_col - 3].sum() == 0


@pytest.mark.parametrize("size", [(64, 24), (84, 84)])
def test_the_view_shows_the_whole_pole_anywhere_between_the_walls(size):
    screen = Screen.fit(NO_CART, *size)
    limit = NO_CART.x_limit
    cases = [(x, theta) for x in (-limit, 0.0, limit)
             for theta in (0.0, math.pi, math.pi / 2, -math.pi / 2, 2.4, -0.7)]
    frames = render_grey(states(*cases), NO_CART, screen)
    assert frames.shape == (len(cases), size[1], size[0]) and frames.dtype == torch.uint8
    area = NO_CART.pole_length * screen.pixels_per_metre[0] \
        * 2 * pixels._layout(screen, NO_CART, "cpu").half_thickness
    for frame in frames:
        assert coverage(frame, NO_CART, screen, pixels.POLE_GREY).sum() == \
            pytest.approx(area, rel=0.01)


def test_batched_frames_equal_one_at_a_time_and_across_chunks(monkeypatch):
    values = random_states(40, seed=1)
    for screen in (SCREEN, Screen.fit(None, 84, 84)):
        batched = render_grey(values, None, screen)
        alone = torch.cat([render_grey(values[k: k + 1], None, screen) for k in range(40)])
        assert torch.equal(batched, alone)
        monkeypatch.setattr(pixels, "CHUNK", 7)
        assert torch.equal(render_grey(values, None, screen), batched)
        monkeypatch.undo()


def test_float32_states_are_drawn_as_their_float64_values():
    values = random_states(30, seed=2).float()
    assert torch.equal(render_grey(values), render_grey(values.double()))
    assert torch.equal(render_grey(values.numpy()), render_grey(values))  # arrays work too


def test_the_frames_are_on_the_states_device_and_the_same_bytes_on_a_gpu():
    values = random_states(64, seed=3)
    on_cpu = render_grey(values.to("cpu"))
    assert on_cpu.device.type == "cpu"
    pairs = frame_pairs(values, values, None, SCREEN)
    assert pairs.device.type == "cpu" and torch.equal(pairs[:, 0], on_cpu)
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device: the CPU path only")
    assert torch.equal(render_grey(values.cuda()).cpu(), on_cpu)


def test_bad_states_are_one_line_errors():
    for bad in (torch.zeros(3), torch.zeros(2, 3), torch.tensor([[0.0, 0.0, math.nan, 0.0]])):
        with pytest.raises(ValueError) as caught:
            render_grey(bad)
        assert "\n" not in str(caught.value)
    with pytest.raises(ValueError, match="same shape"):
        frame_pairs(torch.zeros(2, 4), torch.zeros(3, 4))
    assert render_grey(torch.zeros(0, 4)).shape == (0, 24, 64)


def test_previous_states():
    start = torch.tensor([START_STATE], dtype=torch.float64)
    assert torch.equal(previous_states(start, 1 / 15), start)  # at rest: its own previous state
    moving = torch.tensor([[1.0, 2.0, 3.1, -1.5], [0.5, -1.0, -3.1, 2.0]], dtype=torch.float64)
    dt = 1 / 15
    before = previous_states(moving, dt)
    expected = moving.numpy().copy()
    expected[:, 0] -= dt * expected[:, 1]
    expected[:, 2] = wrap_angle(expected[:, 2] - dt * expected[:, 3])
    np.testing.assert_array_equal(before.numpy(), expected)
    assert before[0, 2] < 0 < before[1, 2]  # both wrapped across pi
    assert previous_states(moving.float(), dt).dtype == torch.float32
    pairs = frame_pairs(before, moving)
    assert pairs.shape == (2, 2, 24, 64)
    assert torch.equal(pairs[:, 0], render_grey(before)) and torch.equal(pairs[:, 1],
                                                                         render_grey(moving))


# --- the task ------------------------------------------------------------------------------


def test_the_registry_knows_the_pixel_task_and_its_settings_round_trip():
    assert "swingup-pixels" in known_tasks()
    task = get("swingup-pixels")
    assert isinstance(task, SwingUpPixelsTask) and task.physics.force == 0.2
    assert task.screen == SCREEN and task.observation_shape == (2, 24, 64)
    assert task.env_id == "agents:CartPoleSwingUpPixels-v0"
    assert task.grid == {"theta": (-math.pi, math.pi, PROBE_POINTS),
                         "theta_dot": (-10.0, 10.0, PROBE_POINTS)}
    other = SwingUpPixelsTask(SwingUpPhysics(force=0.15, restitution=0.3),
                              Screen.fit(None, 84, 84))
    for original in (task, other):
        settings = json.loads(json.dumps(original.settings()))
        again = get("swingup-pixels", settings)
        assert again.physics == original.physics and again.screen == original.screen
        assert again.settings() == original.settings()
        assert json.loads(json.dumps(again.to_meta()))["settings"]["screen"] == \
            original.screen.to_dict()
    # Missing physics fields take the pixel defaults (force 0.2, current version).
    assert get("swingup-pixels", {"screen": SCREEN.to_dict()}).physics == task.physics
    with pytest.raises(ValueError, match="Screen.fit"):
        SwingUpPixelsTask(SwingUpPhysics(pole_length=3.0), SCREEN)


def test_evaluate_with_a_constant_policy_is_the_simulator_from_the_start_state():
    task = SwingUpPixelsTask()
    seen = []

    def push_right(frames: torch.Tensor) -> torch.Tensor:
        assert frames.shape == (3, 2, 24, 64) and frames.dtype == torch.uint8
        seen.append(frames.clone())
        return torch.ones(len(frames), dtype=torch.float64)

    result = task.evaluate(push_right, 3, 40, record_states=True)
    simulation = SwingUpBatch(3, task.physics)
    expected = [simulation.state]
    rewards = []
    for _ in range(40):
        state, reward = simulation.step(torch.ones(3, dtype=torch.float64))
        expected.append(state)
        rewards.append(reward)
    assert torch.equal(result.states, torch.stack(expected))
    assert torch.equal(result.returns, torch.stack(rewards).sum(0))
    # The frames: (start, start), then (previous state, state).
    assert torch.equal(seen[0], task.observe(result.states[0], result.states[0]))
    for k in (1, 17, 39):
        assert torch.equal(seen[k], task.observe(result.states[k - 1], result.states[k]))


def test_render_observation_uses_previous_states_by_default():
    task = SwingUpPixelsTask(screen=Screen.fit(None, 84, 84))
    values = random_states(5, seed=4)
    frames = task.render_observation(values.numpy())
    assert isinstance(frames, np.ndarray) and frames.shape == (5, 2, 84, 84)
    expected = task.observe(task.previous_states(values), values).numpy()
    np.testing.assert_array_equal(frames, expected)
    one = task.render_observation(np.asarray(START_STATE))
    np.testing.assert_array_equal(one[0, 0], one[0, 1])
    assert task.render(values.numpy()[:1]).shape == (1, 240, 480, 3)  # the RGB picture stays


# --- the gymnasium env ---------------------------------------------------------------------


def test_check_env_passes_for_the_pixel_env():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(CartPoleSwingUpPixels())
        check_env(gymnasium.make("agents:CartPoleSwingUpPixels-v0",
                                 render_mode="rgb_array").unwrapped)
    messages = [str(w.message) for w in caught]
    assert all("alternative render modes" in m for m in messages), messages


def test_pixel_env_observations_are_consecutive_frames():
    env = gymnasium.make("agents:CartPoleSwingUpPixels-v0")
    assert env.spec.max_episode_steps == 2000
    assert env.observation_space.shape == (2, 24, 64)
    observation, _ = env.reset(seed=0)
    assert observation.dtype == np.uint8
    np.testing.assert_array_equal(observation[0], observation[1])
    simulation = SwingUpBatch(1, SwingUpPhysics(force=0.2))
    for action in (2, 2, 0, 1):
        previous = observation
        observation, reward, terminated, truncated, _ = env.step(action)
        state, expected_reward = simulation.step([action - 1.0])
        np.testing.assert_array_equal(observation[0], previous[1])
        np.testing.assert_array_equal(observation[1], render_grey(state)[0].numpy())
        assert reward == expected_reward[0] and not terminated and not truncated
    moving = [0.5, 1.0, 0.3, 2.0]
    observation, _ = env.reset(options={"state": moving})
    expected = frame_pairs(previous_states(torch.tensor([moving]), 1 / 15), torch.tensor([moving]))
    np.testing.assert_array_equal(observation, expected[0].numpy())
    env.close()
