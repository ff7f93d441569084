"""Tests of the swing-up physics, the batched simulator, the gymnasium env and evaluation."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import gymnasium
import matplotlib.image
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import agents  # noqa: F401  (registers the env)
from agents.tasks.swingup import (
    EVALUATION_STEPS,
    START_STATE,
    CartPoleSwingUp,
    SwingUpBatch,
    SwingUpPhysics,
    evaluate,
    render_state,
    reward,
)
from agents.tasks.swingup.physics import (
    Dynamics,
    _wrap,
    crossing_fraction,
    dense_output,
    wrap_angle,
)

PHYSICS = SwingUpPhysics()
LIMIT = PHYSICS.x_limit
#: Physics whose mechanical energy is conserved: elastic walls, no friction (and no push).
ELASTIC = dataclasses.replace(PHYSICS, restitution=1.0, cart_friction=0.0)


def random_states(n: int, seed: int, spin: float = 2.0) -> torch.Tensor:
    """States typical of the task: anywhere on the track, speeds of 1 to ``spin``."""
    rng = np.random.default_rng(seed)
    signs = rng.choice([-1.0, 1.0], size=(2, n))
    states = np.stack(
        [
            rng.uniform(-2.0, 2.0, n),
            signs[0] * rng.uniform(1.0, 2.0, n),
            rng.uniform(-np.pi, np.pi, n),
            signs[1] * rng.uniform(1.0, spin, n),
        ],
        axis=1,
    )
    return torch.from_numpy(states)


def wall_hits(states: torch.Tensor) -> torch.Tensor:
    """Per cart, how often x_dot changes sign near a wall in a history ``[steps, n, 4]``."""
    flips = states[1:, :, 1] * states[:-1, :, 1] < 0
    near_wall = states[1:, :, 0].abs() > LIMIT - 0.3
    return (flips & near_wall).sum(dim=0)


def pump_policy(state: torch.Tensor) -> torch.Tensor:
    """Pump the pole's energy: accelerate the cart against theta_dot cos(theta)."""
    return -torch.sign(state[:, 3] * torch.cos(state[:, 2]))


# --- physics constants ---------------------------------------------------------------------


def test_constants_and_derived_quantities():
    assert PHYSICS.x_limit == pytest.approx(2.15)
    assert PHYSICS.control_dt == pytest.approx(1 / 15)
    assert PHYSICS.restitution == 0.5
    assert PHYSICS.integrator_dt == pytest.approx(1 / 30 / PHYSICS.integrator_steps)


@pytest.mark.parametrize(
    "change",
    [
        {"cart_mass": 0.0},
        {"pole_mass": -1.0},
        {"pole_length": float("nan")},
        {"restitution": 1.5},
        {"restitution": -0.1},
        {"integrator_steps": 0},
        {"substeps": 1.5},
        {"cart_friction": -0.1},
        {"wall_x": 0.1},
    ],
)
def test_invalid_physics_is_rejected(change):
    with pytest.raises(ValueError, match=next(iter(change))):
        SwingUpPhysics(**change)


def test_accelerations_solve_the_mass_matrix_system():
    """The folded formulas equal a direct solve of A(theta) q_ddot = rhs."""
    dynamics = Dynamics(PHYSICS)
    rng = np.random.default_rng(0)
    s = rng.uniform(-3, 3, size=(4, 50))
    actions = rng.integers(-1, 2, size=50).astype(float)
    derivative = dynamics.derivative(s, dynamics.generalized_force(actions))
    m, big_m, g = PHYSICS.pole_mass, PHYSICS.cart_mass, PHYSICS.gravity
    length = PHYSICS.pole_length
    ml, inertia = m * length / 2, m * length**2 / 3
    for i in range(50):
        _, v, th, w = s[:, i]
        a = np.array([[big_m + m, ml * np.cos(th)], [ml * np.cos(th), inertia]])
        friction = -PHYSICS.cart_friction * (big_m + m) * g * np.tanh(v / 0.01)
        rhs = [PHYSICS.force * actions[i] + friction + ml * np.sin(th) * w**2, ml * g * np.sin(th)]
        np.testing.assert_allclose(derivative[[1, 3], i], np.linalg.solve(a, rhs), rtol=1e-12)
        np.testing.assert_array_equal(derivative[[0, 2], i], [v, w])


# --- energy and walls ----------------------------------------------------------------------


def test_energy_is_conserved_through_many_elastic_wall_hits():
    """Relative drift < 1e-3 of the swing-up energy 2 m g l (the potential energy range)."""
    n = 64
    starts = random_states(n, seed=0)
    starts[:8] = random_states(8, seed=1, spin=8.0)  # some poles spinning fast
    simulation = SwingUpBatch(n, ELASTIC)
    states = [simulation.reset(starts)]
    energy0 = simulation.energy()
    drift = torch.zeros(n, dtype=torch.float64)
    zeros = torch.zeros(n)
    for _ in range(2000):
        states.append(simulation.step(zeros)[0])
        drift = torch.maximum(drift, (simulation.energy() - energy0).abs())
    hits = wall_hits(torch.stack(states))
    assert hits.sum() > 1500 and hits.min() >= 10
    scale = 2 * Dynamics(ELASTIC).ml * ELASTIC.gravity
    assert (drift / scale).max() < 1e-3


def test_wall_impulse_reverses_and_scales_the_cart_velocity():
    dynamics = Dynamics(PHYSICS)
    # Columns are carts at a wall; rows are x, x_dot, theta, theta_dot.
    before = np.array(
        [[LIMIT, -LIMIT, LIMIT], [1.3, -0.7, -0.4], [1.0, -2.5, 0.3], [0.4, -1.0, 2.0]]
    )
    after = dynamics.wall_impulse(before.copy(), restitution=0.5)
    # The first two move outward and bounce; the third already moves inward.
    np.testing.assert_array_equal(after[1, :2], -0.5 * before[1, :2])
    np.testing.assert_array_equal(after[:, 2], before[:, 2])
    # The impulse acts on the cart only: A dq = [P, 0] (no generalized force on the pole).
    ml, inertia = dynamics.ml, dynamics.inertia
    dq = after[[1, 3], :2] - before[[1, 3], :2]
    torque = ml * np.cos(before[2, :2]) * dq[0] + inertia * dq[1]
    np.testing.assert_allclose(torque, 0.0, atol=1e-15)
    # Energy lost: (1 - e^2) / 2 times the effective mass det(A) / J times v^2.
    det = dynamics.total_mass * inertia - (ml * np.cos(before[2, :2])) ** 2
    lost = dynamics.energy(before[:, :2]) - dynamics.energy(after[:, :2])
    np.testing.assert_allclose(lost, 0.5 * 0.75 * det / inertia * before[1, :2] ** 2)
    # Elastic: energy unchanged.
    elastic = dynamics.wall_impulse(before.copy(), restitution=1.0)
    np.testing.assert_allclose(dynamics.energy(elastic), dynamics.energy(before), rtol=1e-14)


def test_crossing_fraction_finds_the_root_of_the_dense_output():
    """x(u) of a step's extension, a cubic: one Newton correction lands on its root."""
    h, x0 = 1 / 60, -0.01  # starts 1 cm inside the wall, relative position
    k1, k23, k4 = 1.0, 2.05, 1.1  # x rows of the slopes: accelerating outward
    end = dense_output(x0, k1, k23, k4, h, 1.0)
    assert end == pytest.approx(x0 + h / 6 * (k1 + 2 * k23 + k4))  # u = 1: the RK4 step
    linear = x0 / (x0 - end)  # the guess: 0.2 mm off
    u = crossing_fraction(x0, h * k1, h * k23, h * k4)
    assert 0.0 < u < 1.0
    missed = abs(dense_output(x0, k1, k23, k4, h, u))
    assert missed < 1e-6 and missed < 1e-2 * abs(dense_output(x0, k1, k23, k4, h, linear))


def test_a_wall_hit_halves_the_cart_speed_in_a_step():
    """Pole hanging at rest: the cart coasts into the wall at 1 m/s and comes back at 0.5."""
    physics = dataclasses.replace(PHYSICS, cart_friction=0.0)
    simulation = SwingUpBatch(1, physics)
    simulation.reset([LIMIT - 0.01, 1.0, math.pi, 0.0])
    state, _ = simulation.step([0])
    # After the hit the pole swings and pulls a little on the cart.
    assert state[0, 1].item() == pytest.approx(-0.5, rel=0.02)
    assert state[0, 0] < LIMIT


@pytest.mark.parametrize("restitution", [0.0, 0.5, 1.0])
def test_carts_stay_inside_the_walls(restitution):
    physics = dataclasses.replace(PHYSICS, restitution=restitution)
    n = 100
    simulation = SwingUpBatch(n, physics)
    simulation.reset(random_states(n, seed=2))
    generator = torch.Generator().manual_seed(0)
    states = []
    for step in range(600):
        actions = torch.randint(-1, 2, (n,), generator=generator)
        if step >= 300:
            actions = torch.ones(n)  # then always push right
        states.append(simulation.step(actions)[0])
    x = torch.stack(states)[..., 0]
    assert x.abs().max() <= LIMIT
    assert wall_hits(torch.stack(states)).sum() > 100
    if restitution < 1:  # pushed into the right wall, the carts end up resting against it
        assert (x[-1] > LIMIT - 0.5).all()


# --- reward and angles ---------------------------------------------------------------------


def test_reward_thresholds():
    quarter = 0.25 * math.pi
    three_quarters = 0.75 * math.pi
    theta = np.array(
        [
            0.0,
            np.nextafter(quarter, 0),
            quarter,
            -quarter,
            1.5,
            three_quarters,
            np.nextafter(three_quarters, 4),
            -np.pi,
            np.pi,
        ]
    )
    expected = np.array([1, 1, 0, 0, 0, 0, -1, -1, -1], dtype=float)
    np.testing.assert_array_equal(reward(theta), expected)
    as_tensor = reward(torch.from_numpy(theta))
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.dtype == torch.float64
    np.testing.assert_array_equal(as_tensor.numpy(), expected)


def test_angle_wrapping():
    cases = {
        math.pi: math.pi,
        -math.pi: math.pi,
        1.5 * math.pi: -0.5 * math.pi,
        -1.5 * math.pi: 0.5 * math.pi,
        2 * math.pi: 0.0,
        3 * math.pi: math.pi,
        0.0: 0.0,
        -0.3: -0.3,
    }
    for theta, expected in cases.items():
        assert wrap_angle(theta) == pytest.approx(expected, abs=1e-12), theta
    assert wrap_angle(math.pi) == math.pi and wrap_angle(-math.pi) == math.pi
    theta = np.random.default_rng(0).uniform(-50, 50, 10_000)
    wrapped = wrap_angle(theta)
    assert (wrapped > -math.pi).all() and (wrapped <= math.pi).all()
    np.testing.assert_allclose(np.exp(1j * wrapped), np.exp(1j * theta), atol=1e-12)
    # The compiled step wraps with the same operations, so to the same floats.
    for value in [*cases, *theta[:200], np.nextafter(-math.pi, 0), 1e6 * math.pi]:
        assert _wrap(value) == wrap_angle(value), value


def test_simulator_wraps_theta():
    simulation = SwingUpBatch(3)
    state = simulation.reset(
        np.array([[0.0, 0.0, -math.pi, 0.0], [0.0, 0.0, 4.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    )
    assert state[0, 2] == math.pi
    assert state[1, 2] == pytest.approx(4.0 - 2 * math.pi)
    simulation.reset(torch.tensor([0.0, 0.0, 0.0, 30.0]))  # spinning pole
    for _ in range(50):
        theta = simulation.step(torch.zeros(3))[0][:, 2]
        assert (theta > -math.pi).all() and (theta <= math.pi).all()


# --- the batched simulator -----------------------------------------------------------------


def test_batch_equals_single_carts():
    n = 12
    starts = random_states(n, seed=3)
    starts[:4, 0] = torch.tensor([2.1, -2.1, 2.14, -2.0])  # hit the walls early
    actions = torch.randint(-1, 2, (200, n), generator=torch.Generator().manual_seed(1))
    batch = SwingUpBatch(n)
    batch.reset(starts)
    together = torch.stack([batch.step(a)[0] for a in actions])
    for i in range(n):
        single = SwingUpBatch(1)
        single.reset(starts[i])
        alone = torch.stack([single.step(a[i : i + 1])[0][0] for a in actions])
        # The kernel loops over carts with scalar arithmetic: nothing couples the columns.
        assert torch.equal(alone, together[:, i]), i


def reference_control_step(dynamics: Dynamics, s: np.ndarray, push: np.ndarray) -> np.ndarray:
    """One control step of classical RK4 in numpy with :meth:`Dynamics.derivative`, no walls."""
    h = dynamics.physics.integrator_dt
    for _ in range(dynamics.steps_per_control):
        k1 = dynamics.derivative(s, push)
        k2 = dynamics.derivative(s + 0.5 * h * k1, push)
        k3 = dynamics.derivative(s + 0.5 * h * k2, push)
        k4 = dynamics.derivative(s + h * k3, push)
        s = s + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
    return s


def test_compiled_step_matches_a_numpy_rk4_reference_in_free_flight():
    """Walls out of reach: each control step is RK4 on the numpy derivative, to rounding."""
    physics = dataclasses.replace(PHYSICS, wall_x=1e4)  # friction and pushes stay on
    dynamics = Dynamics(physics)
    n = 200
    simulation = SwingUpBatch(n, physics)
    simulation.reset(random_states(n, seed=6, spin=8.0))
    actions = torch.randint(-1, 2, (100, n), generator=torch.Generator().manual_seed(3))
    for a in actions:
        before = simulation.state.numpy().T.copy()
        push = dynamics.generalized_force(a.numpy().astype(np.float64))
        expected = reference_control_step(dynamics, before, push)
        np.testing.assert_allclose(dynamics.integrate(before, push), expected, rtol=0, atol=1e-12)
        state = simulation.step(a)[0].numpy().T
        np.testing.assert_allclose(state[[0, 1, 3]], expected[[0, 1, 3]], rtol=0, atol=1e-12)
        np.testing.assert_allclose(wrap_angle(state[2] - expected[2]), 0.0, atol=1e-12)
    assert simulation.state[:, 0].abs().max() > 1.0  # the carts did travel


def test_reset_step_shapes_dtypes_and_no_aliasing():
    simulation = SwingUpBatch(5, dtype=torch.float32)
    state = simulation.reset()
    assert state.shape == (5, 4) and state.dtype == torch.float32
    torch.testing.assert_close(state, torch.tensor([START_STATE] * 5, dtype=torch.float32))
    state, rewards = simulation.step(np.array([1, 0, -1, 1, 0]))
    assert state.shape == (5, 4) and rewards.shape == (5,) and rewards.dtype == torch.float32
    assert state.is_contiguous() and simulation.state.is_contiguous()
    state[:] = 99.0
    rewards[:] = 99.0
    assert (simulation.state != 99.0).all()
    assert simulation.energy().shape == (5,)
    assert simulation.n == 5 and simulation.physics == PHYSICS


@pytest.mark.parametrize(
    "actions",
    [[0, 0, 2], [0, 0.5, 0], [0, math.nan, 0], [math.inf, 0, 0], [0, 1], [[0, 1, 0]], "left"],
)
def test_invalid_actions_raise(actions):
    simulation = SwingUpBatch(3)
    simulation.reset(random_states(3, seed=5))
    before = simulation.state
    with pytest.raises(ValueError):
        simulation.step(actions if isinstance(actions, str) else np.array(actions))
    assert torch.equal(simulation.state, before)  # a rejected step changes nothing
    if not isinstance(actions, str) and np.shape(actions) == (3,):
        with pytest.raises(ValueError):
            simulation.validate_actions(np.array(actions))


def test_invalid_states_raise():
    simulation = SwingUpBatch(2)
    with pytest.raises(ValueError, match="shape"):
        simulation.reset(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="within"):
        simulation.reset([2.2, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        simulation.reset([0.0, float("inf"), 0.0, 0.0])


def test_state_dict_restores_bit_for_bit():
    simulation = SwingUpBatch(8)
    simulation.reset(random_states(8, seed=4))
    actions = torch.randint(-1, 2, (60, 8), generator=torch.Generator().manual_seed(2))
    for a in actions[:30]:
        simulation.step(a)
    saved = simulation.get_state_dict()
    first = [simulation.step(a) for a in actions[30:]]
    simulation.set_state_dict(saved)
    second = [simulation.step(a) for a in actions[30:]]
    for (s1, r1), (s2, r2) in zip(first, second, strict=True):
        assert torch.equal(s1, s2) and torch.equal(r1, r2)


# --- physical sanity -----------------------------------------------------------------------


def test_nothing_moves_without_a_push_from_the_start():
    simulation = SwingUpBatch(1)
    simulation.reset()
    for _ in range(2000):
        state, r = simulation.step([0])
        assert r.item() == -1.0
    x, x_dot, theta, theta_dot = state[0].tolist()
    assert max(abs(x), abs(x_dot), abs(theta_dot), math.pi - abs(theta)) < 1e-9


def test_the_pole_falls_from_near_upright():
    simulation = SwingUpBatch(2)
    simulation.reset(np.array([[0.0, 0.0, 0.01, 0.0], [0.0, 0.0, -0.01, 0.0]]))
    theta = torch.stack([simulation.step([0, 0])[0][:, 2] for _ in range(30)])
    # Each falls to its own side, faster and faster, and swings down through the bottom.
    assert (theta[:10, 0].diff() > 0).all() and (theta[:10, 1].diff() < 0).all()
    assert (theta.abs().max(dim=0).values > 0.9 * math.pi).all()


def test_a_push_moves_the_cart_in_its_direction():
    simulation = SwingUpBatch(2)
    simulation.reset()
    state, _ = simulation.step([1, -1])
    # At rest with the pole hanging, the cart starts with F / (M + m / 4): a quarter of the
    # pole's mass is carried, the rest turns about the pivot.
    acceleration = PHYSICS.force / (PHYSICS.cart_mass + PHYSICS.pole_mass / 4)
    expected = 0.5 * acceleration * PHYSICS.control_dt**2
    assert state[0, 0].item() == pytest.approx(expected, rel=0.05)
    assert state[1, 0].item() == pytest.approx(-expected, rel=0.05)
    assert state[0, 1] > 0 > state[1, 1]


def test_wall_hits_converge_with_the_step():
    """Bounces are located in time: refining the integrator step converges fast."""
    physics = dataclasses.replace(PHYSICS, cart_friction=0.0)
    starts = torch.tensor([[2.0, 1.5, 2.0, 1.0], [-1.9, -2.0, -0.5, 2.0], [1.5, 2.5, 1.0, -3.0]])
    histories = {}
    for steps in (PHYSICS.integrator_steps, 32):
        simulation = SwingUpBatch(3, dataclasses.replace(physics, integrator_steps=steps))
        simulation.reset(starts)
        histories[steps] = torch.stack([simulation.step([0, 0, 0])[0] for _ in range(40)])
    assert wall_hits(histories[32]).min() >= 1
    error = (histories[PHYSICS.integrator_steps] - histories[32]).abs().max()
    assert error < 1e-4


# --- gymnasium -----------------------------------------------------------------------------


def test_check_env_passes():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(CartPoleSwingUp())
        check_env(gymnasium.make("agents:CartPoleSwingUp-v0", render_mode="rgb_array").unwrapped)
    # The only warning: a bare env (no spec) cannot have its other render modes tried.
    messages = [str(w.message) for w in caught]
    assert all("alternative render modes" in m for m in messages), messages


def test_gymnasium_make_and_action_mapping():
    env = gymnasium.make("agents:CartPoleSwingUp-v0")
    assert env.spec.max_episode_steps == EVALUATION_STEPS
    observation, info = env.reset(seed=0)
    assert observation.dtype == np.float32
    np.testing.assert_allclose(observation, np.array(START_STATE, dtype=np.float32))
    for action, push in [(0, -1.0), (1, 0.0), (2, 1.0)]:
        env.reset()
        observation, r, terminated, truncated, _ = env.step(action)
        simulation = SwingUpBatch(1)
        expected = simulation.step([push])[0][0].numpy().astype(np.float32)
        np.testing.assert_array_equal(observation, expected)
        # sin(pi) = 1.2e-16 in floating point: the rest state is an equilibrium to that.
        assert observation[1] * push > 0.0 if push else abs(observation[1]) < 1e-12
        assert r == -1.0 and not terminated and not truncated
    env.close()


def test_env_reset_options_and_invalid_actions():
    env = CartPoleSwingUp()
    observation, _ = env.reset(options={"state": [1.0, 0.5, 0.2, -0.1]})
    np.testing.assert_allclose(observation, [1.0, 0.5, 0.2, -0.1], rtol=1e-6)
    for action in (3, -1, 1.5):
        with pytest.raises(ValueError):
            env.step(action)
    with pytest.warns(UserWarning, match="render mode"):
        assert env.render() is None


def test_registration_is_idempotent():
    from agents.tasks.swingup import register_envs

    register_envs()
    register_envs()
    assert "CartPoleSwingUp-v0" in gymnasium.registry


# --- rendering -----------------------------------------------------------------------------


def _pole_centroid(image: np.ndarray) -> np.ndarray:
    pole = np.all(image == (205, 120, 40), axis=-1)
    rows, cols = np.nonzero(pole)
    return np.array([cols.mean(), rows.mean()])


def test_render_draws_a_cart_pole(tmp_path):
    env = CartPoleSwingUp(render_mode="rgb_array")
    env.reset()
    frames = [env.render()]
    for theta in (0.0, math.pi / 2, -math.pi / 4):
        frames.append(render_state([1.0, 0.0, theta, 0.0], PHYSICS))
    for i, frame in enumerate(frames):
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert frame.shape[0] % 16 == 0 and frame.shape[1] % 16 == 0
        matplotlib.image.imsave(tmp_path / f"frame{i}.png", frame)
        assert (tmp_path / f"frame{i}.png").stat().st_size > 0
    down, up, right, up_left = (_pole_centroid(f) for f in frames)
    assert up[1] < down[1]  # the upright pole is higher (rows grow downward)
    assert right[0] > up[0] and right[1] > up[1]
    assert up_left[0] < up[0]
    small = render_state(START_STATE, width=96, height=48)
    assert small.shape == (48, 96, 3) and (small != 255).any()


# --- evaluation ----------------------------------------------------------------------------


def test_evaluation_of_a_do_nothing_policy():
    result = evaluate(lambda s: torch.zeros(s.shape[0]), n=3)
    assert result.returns.tolist() == [-EVALUATION_STEPS] * 3
    assert result.first_up_step.tolist() == [-1, -1, -1]
    assert result.first_up_step.dtype == torch.int64
    assert result.states is None


def test_evaluation_records_states_and_the_first_up_step():
    result = evaluate(pump_policy, n=2, steps=300, record_states=True)
    assert result.states.shape == (301, 2, 4)
    torch.testing.assert_close(
        result.states[0], torch.tensor([START_STATE] * 2, dtype=torch.float64)
    )
    rewards = reward(result.states[1:, :, 2])
    torch.testing.assert_close(result.returns, rewards.sum(dim=0))
    for i in range(2):
        k = result.first_up_step[i].item()
        assert k > 0, "the energy pump gets the pole up within 300 steps"
        assert result.states[k, i, 2].abs() < 0.25 * math.pi
        assert (result.states[1:k, i, 2].abs() >= 0.25 * math.pi).all()


# --- the task description ------------------------------------------------------------------------


def test_the_swingup_task_describes_itself_for_run_json():
    from agents.tasks import StateVariable, get
    from agents.tasks.swingup import SwingUpTask

    task = SwingUpTask(dataclasses.replace(PHYSICS, restitution=0.9))
    meta = task.to_meta()
    assert meta["id"] == "swingup" and meta["env_id"] == "agents:CartPoleSwingUp-v0"
    assert meta["settings"] == dataclasses.asdict(task.physics)
    assert meta["settings"]["restitution"] == 0.9 and "version" in meta["settings"]
    assert [v["name"] for v in meta["state"]] == ["x", "x_dot", "theta", "theta_dot"]
    assert [v["units"] for v in meta["state"]] == ["m", "m/s", "rad", "rad/s"]
    assert meta["state"][2]["wrap"] == [-math.pi, math.pi] and meta["state"][0]["wrap"] is None
    assert meta["grid"] == {"theta": [-math.pi, math.pi, 64], "theta_dot": [-10.0, 10.0, 64]}
    assert meta["fixed"] == {"x": 0.0, "x_dot": 0.0} and meta["reference_state"] is None
    assert meta["start_state"] == [0.0, 0.0, math.pi, 0.0]
    assert meta["evaluation"] == {"steps": 2000, "solved_threshold": 1800.0}
    assert task.action_values == (-1.0, 0.0, 1.0) and task.state_dim == 4
    assert task.state[2] == StateVariable("theta", "rad", (-math.pi, math.pi))
    assert json.loads(json.dumps(meta)) == meta
    # The registry rebuilds the same task from its settings; a dict without a version is 1.
    again = get("swingup", meta["settings"])
    assert again.physics == task.physics and get("swingup").physics == SwingUpPhysics()
    old = {k: v for k, v in meta["settings"].items() if k != "version"}
    assert get("swingup", old).physics.version == 1


def test_an_unknown_task_is_refused_in_one_line():
    from agents.tasks import get

    with pytest.raises(ValueError,
                       match=r"^unknown task 'pixels'; known tasks: swingup, "
                             r"swingup-pixels, gym, gym-discrete$"):
        get("pixels")


def test_the_task_simulates_evaluates_and_renders():
    from agents.tasks.swingup import SwingUpTask

    task = SwingUpTask(PHYSICS, evaluation_steps=30)
    batch = task.batch(3)
    assert batch.n == 3 and batch.physics == PHYSICS
    torch.testing.assert_close(batch.state[0], torch.tensor(START_STATE, dtype=torch.float64))
    result = task.evaluate(lambda s: torch.zeros(len(s)), 2)
    assert result.returns.tolist() == [-30.0, -30.0]
    assert task.evaluate(lambda s: torch.zeros(len(s)), 1, steps=5).returns.item() == -5.0
    states = np.array([START_STATE, [1.0, 0.0, 0.0, 0.0]])
    frames = task.render(states, width=160, height=80)
    assert frames.shape == (2, 80, 160, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[1], render_state(states[1], PHYSICS, 160, 80))
    assert not np.array_equal(frames[0], frames[1])
