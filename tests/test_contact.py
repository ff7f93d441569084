"""Resting contact at the walls (physics version 2) and the frozen version 1."""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from agents.tasks.swingup import SwingUpBatch, SwingUpPhysics
from agents.tasks.swingup.batch import DOWN_ANGLE, START_STATE, UP_ANGLE
from agents.tasks.swingup.physics import (
    CONTACT_SETTLE_SPEED,
    Dynamics,
    peak_crossing,
    wall_fraction,
)

#: States, actions and results of the physics before versioning (version 1), generated from the
#: unmodified code: 8 carts x 300 control steps with fixed actions, 5 of them resting on a wall
#: for a long time, plus 100 steps of ``Dynamics.integrate`` with elastic walls.
REFERENCE = Path(__file__).parent / "data" / "physics_v1_reference.npz"

V1 = SwingUpPhysics(version=1)
V2 = SwingUpPhysics(version=2)
LIMIT = V2.x_limit


def trajectory(physics: SwingUpPhysics, start, actions) -> np.ndarray:
    """States ``[steps + 1, n, 4]`` (theta unwrapped) under ``actions`` ``[steps, n]``."""
    dynamics = Dynamics(physics)
    s = np.array(start, dtype=np.float64).reshape(-1, 4).T.copy()
    out = [s.T.copy()]
    for a in np.asarray(actions, dtype=np.float64):
        s = dynamics.integrate(s, dynamics.generalized_force(a))
        out.append(s.T.copy())
    return np.array(out)


def fine(physics: SwingUpPhysics) -> SwingUpPhysics:
    """The same physics with 100 times smaller RK4 steps."""
    return dataclasses.replace(physics, integrator_steps=100 * physics.integrator_steps)


# --- version 1 is frozen ---------------------------------------------------------------------


def test_version_1_is_bit_identical_to_the_stored_reference():
    ref = np.load(REFERENCE)
    dynamics = Dynamics(V1)
    state = np.ascontiguousarray(ref["initial"].T)
    n = state.shape[1]
    for t, actions in enumerate(ref["actions"]):
        out_state, out_reward = np.empty((n, 4)), np.empty(n)
        assert dynamics.step(state, actions.copy(), out_state, out_reward, UP_ANGLE, DOWN_ANGLE)
        np.testing.assert_array_equal(out_state, ref["states"][t + 1], err_msg=f"step {t}")
        np.testing.assert_array_equal(out_reward, ref["rewards"][t])
    # The reference includes long stretches against the walls (v1's chattering contact).
    assert (np.abs(ref["states"][:, :, 0]) > LIMIT - 1e-3).sum() > 500

    elastic = Dynamics(dataclasses.replace(V1, restitution=1.0))
    s = np.ascontiguousarray(ref["initial"].T)
    for t in range(ref["integrate_elastic"].shape[0] - 1):
        s = elastic.integrate(s, elastic.generalized_force(ref["actions"][t]))
        np.testing.assert_array_equal(s, ref["integrate_elastic"][t + 1])


def test_version_2_differs_from_version_1_only_at_the_walls():
    rng = np.random.default_rng(4)
    starts = np.stack(
        [
            rng.uniform(-0.5, 0.5, 20),
            rng.uniform(-0.5, 0.5, 20),
            rng.uniform(-3, 3, 20),
            rng.uniform(-3, 3, 20),
        ],
        axis=1,
    )
    actions = rng.choice([-1.0, 0.0, 1.0], size=(12, 20))
    free = trajectory(V1, starts, actions)
    assert np.abs(free[..., 0]).max() < LIMIT - 0.1  # the walls are never reached
    np.testing.assert_array_equal(free, trajectory(V2, starts, actions))


# --- version 2: the pinned phase -------------------------------------------------------------


def pushed_into_the_wall(push_steps: int = 80, away_steps: int = 10) -> np.ndarray:
    """One cart from x = 1.8 at rest, pole hanging, pushed right, then left."""
    actions = np.concatenate([np.ones(push_steps), -np.ones(away_steps)])[:, None]
    return trajectory(V2, [1.8, 0.0, math.pi, 0.0], actions)


def test_pushed_cart_is_held_exactly_at_the_wall_and_released_when_pushed_away():
    states = pushed_into_the_wall()[:, 0]
    pinned = (states[:, 0] == LIMIT) & (states[:, 1] == 0.0)
    first = int(np.argmax(pinned))
    assert 5 < first < 60  # bounced a few times, then settled
    # From then on, while pushed right, every step ends exactly on the wall at rest...
    assert pinned[first:81].all()
    # ... while the pole swings about the fixed pivot (it was set swinging by the impacts).
    assert np.ptp(states[first:81, 2]) > 0.05
    # Pushed left: released at once, moving away.
    assert (states[81:, 0] < LIMIT).all() and (states[81:, 1] < 0.0).all()
    assert states[-1, 0] < LIMIT - 0.05


def test_pinned_state_agrees_with_the_contact_rule():
    dynamics = Dynamics(V2)
    held = np.array(
        [
            [LIMIT, -LIMIT, LIMIT, LIMIT],
            [0.0, 0.0, 0.0, 1e-9],
            [3.0, 3.0, 3.0, 3.0],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    push = dynamics.generalized_force(np.array([1.0, -1.0, -1.0, 1.0]))
    # pressing right wall; pressing left wall; pulled off the right wall; moving (not at rest)
    np.testing.assert_array_equal(dynamics.pinned(held, push), [True, True, False, False])
    after = dynamics.integrate(held, push)
    np.testing.assert_array_equal(after[:2, :2], [[LIMIT, -LIMIT], [0.0, 0.0]])
    assert after[0, 2] < LIMIT and after[1, 2] < 0.0
    # The pole swings on a fixed pivot: theta_ddot = g p sin(theta).
    pendulum = dataclasses.replace(V2, cart_friction=0.0, integrator_steps=20)
    pole = trajectory(pendulum, [LIMIT, 0.0, 2.5, 0.0], np.ones((10, 1)))[:, 0]
    assert (pole[:, 0] == LIMIT).all() and (pole[:, 1] == 0.0).all()
    gp = dynamics.gp
    energy = 0.5 * pole[:, 3] ** 2 + gp * np.cos(pole[:, 2])  # pendulum energy per J
    np.testing.assert_allclose(energy, energy[0], rtol=0, atol=1e-10)


def test_release_by_the_pole_reaction_without_a_push():
    """Cart at the right wall at rest, no push, pole swinging: held while the pole's reaction
    presses into the wall, released (within a step) when it pulls away."""
    states = trajectory(V2, [LIMIT, 0.0, 2.0, 2.5], np.zeros((40, 1)))[:, 0]
    dynamics = Dynamics(V2)
    pressing = dynamics.contact_push(states[:-1].T, np.zeros(len(states) - 1)) > 0
    pinned = (states[:, 0] == LIMIT) & (states[:, 1] == 0.0)
    assert pinned[0] and pressing[0]
    first_free = int(np.argmin(pinned))
    assert first_free > 0 and not pinned[first_free]
    assert states[first_free, 1] < 0.0  # moving away from the wall
    # Held exactly while pressing (up to the step in which the release falls).
    assert pinned[:first_free].all()


def test_energy_is_constant_while_pinned_and_lost_only_in_impacts():
    # While held the push does no work (x fixed) and the smoothed friction vanishes (x_dot = 0).
    dynamics = Dynamics(V2)
    states = pushed_into_the_wall(push_steps=120, away_steps=0)
    s = states[:, 0]
    pinned = (s[:, 0] == LIMIT) & (s[:, 1] == 0.0)
    energy = dynamics.energy(states[:, 0].T)
    scale = 2 * dynamics.ml * V2.gravity
    first = int(np.argmax(pinned))
    assert pinned[first:].all() and len(s) - first > 40
    assert np.ptp(energy[first:]) / scale < 1e-8
    # Elastic walls, no friction, no push: a cart resting against a wall (settled) and swinging
    # free keeps its energy; the only losses are settling impacts below the settle speed.
    elastic = dataclasses.replace(V2, restitution=1.0, cart_friction=0.0)
    rng = np.random.default_rng(3)
    starts = np.stack(
        [
            rng.uniform(-2, 2, 16),
            rng.uniform(-2, 2, 16),
            rng.uniform(-3, 3, 16),
            rng.uniform(-3, 3, 16),
        ],
        axis=1,
    )
    starts[:4, :2] = [[LIMIT, 0.0], [-LIMIT, 0.0], [LIMIT, 0.0], [-LIMIT, 0.0]]
    run = trajectory(elastic, starts, np.zeros((600, 16)))
    e = Dynamics(elastic).energy(run.reshape(-1, 4).T).reshape(run.shape[:2])
    assert (np.abs(e - e[0]).max(axis=0) / scale).max() < 1e-3
    assert (np.abs(run[..., 0]) <= LIMIT).all()


def test_a_slow_impact_settles_instead_of_chattering():
    dynamics = Dynamics(V2)
    # Just inside the wall, creeping out slower than the settle speed / restitution, no push,
    # pole hanging at rest: the impact is plastic and the cart stays on the wall at rest.
    speed = 0.5 * CONTACT_SETTLE_SPEED / V2.restitution
    s = np.array([[LIMIT - 1e-6], [speed], [math.pi], [0.0]])
    after = dynamics.integrate(s, np.zeros(1))
    assert after[0, 0] == LIMIT and after[1, 0] == 0.0
    # A faster one bounces back with the restitution.
    s[1] = 0.5
    after = dynamics.integrate(s, np.zeros(1))
    assert after[0, 0] < LIMIT and after[1, 0] == pytest.approx(-0.25, rel=0.02)


def test_version_2_agrees_with_a_fine_step_reference():
    """Push into the wall, rest, release: the whole trajectory within 1e-3 of a 100x finer step
    (measured 1.2e-4; version 1 departs by 0.1)."""
    actions = np.concatenate([np.ones(100), -np.ones(30), np.zeros(20)])[:, None]
    start = [1.5, 0.0, math.pi, 0.0]
    errors = {}
    for physics in (V1, V2):
        errors[physics.version] = np.abs(
            trajectory(physics, start, actions) - trajectory(fine(physics), start, actions)
        ).max(axis=(0, 1))
    assert (errors[2] < 1e-3).all(), errors[2]
    assert errors[1][1] > 1e-2  # v1: first order while resting against the wall


def test_version_2_local_error_near_the_walls_is_small():
    """One control step against the fine reference from states of a wall-hugging random
    policy: bounces near the wall, turn-rounds that touch it mid-step, settling, release."""
    rng = np.random.default_rng(0)
    n = 10
    dynamics, reference = Dynamics(V2), Dynamics(fine(V2))
    s = np.tile(np.array(START_STATE), (n, 1)).T.copy()
    worst = 0.0
    on_wall = 0
    for _ in range(250):
        push = dynamics.generalized_force(rng.choice([-1.0, 0.0, 1.0], p=[0.2, 0.2, 0.6], size=n))
        new = dynamics.integrate(s, push)
        worst = max(worst, np.abs(new - reference.integrate(s, push)).max())
        on_wall += int(dynamics.pinned(new, push).sum())
        s = new
    assert on_wall > 50
    assert worst < 1e-3


def test_crossing_fractions_of_version_2():
    h = 1 / 60
    # A cart 0.1 mm inside, moving in at 4 mm/s, pushed out at 4.8 m/s^2: x(u) with slopes.
    x0, v0, a = -1e-4, -0.004, 4.8
    hk1, hk23, hk4 = h * v0, h * 2 * (v0 + a * h / 2), h * (v0 + a * h)
    u = wall_fraction(x0, hk1, hk23, hk4)
    t = u * h
    assert x0 + v0 * t + 0.5 * a * t * t == pytest.approx(0.0, abs=1e-10)
    # Starting on the wall (just bounced, moving in): the crossing is the return, not u = 0.
    v0 = -0.02
    hk1, hk23, hk4 = h * v0, h * 2 * (v0 + a * h / 2), h * (v0 + a * h)
    assert wall_fraction(0.0, hk1, hk23, hk4) == pytest.approx(-2 * v0 / a / h, rel=1e-9)
    # Moving out, pulled back: ends inside but touched the wall in between.
    x0, v0, a = -5e-5, 0.04, -4.8
    hk1, hk23, hk4 = h * v0, h * 2 * (v0 + a * h / 2), h * (v0 + a * h)
    assert x0 + (hk1 + 2 * hk23 + hk4) / 6 < 0  # the step's end is inside
    u = peak_crossing(1.0, x0, hk1, hk23, hk4)
    assert 0 < u < 0.5
    t = u * h
    assert x0 + v0 * t + 0.5 * a * t * t == pytest.approx(0.0, abs=1e-10)
    assert peak_crossing(1.0, -1e-3, hk1, hk23, hk4) == -1.0  # never reaches the wall


def test_batch_of_version_2_equals_single_carts():
    rng = np.random.default_rng(1)
    n = 12
    starts = np.stack(
        [
            rng.uniform(1.8, 2.15, n),
            rng.uniform(-1, 1, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-3, 3, n),
        ],
        axis=1,
    )
    actions = rng.choice([0.0, 1.0], size=(60, n))
    batch = SwingUpBatch(n, V2)
    batch.reset(starts)
    together = np.array([batch.step(a)[0].numpy() for a in actions])
    for i in range(n):
        single = SwingUpBatch(1, V2)
        single.reset(starts[i : i + 1])
        alone = np.array([single.step(a[i : i + 1])[0].numpy()[0] for a in actions])
        np.testing.assert_array_equal(together[:, i], alone)


# --- versions, saved dicts ---------------------------------------------------------------------


def test_default_is_version_2():
    assert SwingUpPhysics().version == 2


def test_from_dict_of_an_old_dict_gives_version_1():
    old = dataclasses.asdict(SwingUpPhysics())
    del old["version"]
    assert SwingUpPhysics.from_dict(old) == V1
    assert SwingUpPhysics.from_dict({"restitution": 1.0}).version == 1
    for physics in (V1, V2, dataclasses.replace(V2, restitution=0.25)):
        assert SwingUpPhysics.from_dict(dataclasses.asdict(physics)) == physics


def test_from_dict_rejects_unknown_keys_by_name():
    with pytest.raises(ValueError, match="bogus.*frobnicate|frobnicate.*bogus"):
        SwingUpPhysics.from_dict({"version": 2, "bogus": 1, "frobnicate": 2})


@pytest.mark.parametrize("version", [0, 3, -1, 2.0, "2", True, None])
def test_bad_version_raises(version):
    with pytest.raises(ValueError, match="version must be 1 or 2") as info:
        SwingUpPhysics(version=version)
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="version must be 1 or 2"):
        SwingUpPhysics.from_dict({"version": version})


def test_an_object_pickled_before_versioning_loads_as_version_1():
    old = SwingUpPhysics(restitution=0.7)
    del old.__dict__["version"]  # what an object pickled by the old class holds
    loaded = pickle.loads(pickle.dumps(old))
    assert loaded.version == 1 and loaded.restitution == 0.7
    assert pickle.loads(pickle.dumps(V2)) == V2
