"""Cart-pole swing-up physics: constants, the equations of motion and the compiled integrator.

Coordinates are ``q = (x, theta)``: ``x`` is the cart centre on the track, ``theta`` the pole
angle from the upward vertical (0 up, +-pi down, positive clockwise so that the pole tip is at
``x + L sin(theta)``, height ``L cos(theta)`` above the pivot). A state is the column
``(x, x_dot, theta, theta_dot)``; batches are float64 arrays of shape ``(4, n)``, one column per
cart. The derivation of every formula is in ``docs/simulator.md``.

The integrator (:meth:`Dynamics.integrate`, :meth:`Dynamics.step`) is a numba kernel: a plain
loop over carts with scalar arithmetic per cart. In numpy a batch of 30 carts cost 0.2-0.7 ms
per control step, nearly all of it per-call overhead (about 20 calls per derivative, and many
more on the wall-collision path, which a cart resting against a wall takes every internal step);
compiled, it costs microseconds, and each cart's result depends on its own column only. All the
kernels live in this file on purpose: numba's on-disk cache is invalidated when the file of the
cached function changes, not when a function it calls from another file does. The numpy
:meth:`Dynamics.derivative` is the readable reference that the tests compare the kernel with.

Two wall models (:attr:`SwingUpPhysics.version`): version 1 (:func:`_advance`) treats walls as
impacts only, so a cart pushed against a wall chatters on it; version 2 (:func:`_advance_v2`,
the default) holds such a cart exactly on the wall while the pole swings about a fixed pivot,
and releases it when the contact force would turn negative (``docs/simulator.md``, "Resting
contact").
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TypeVar

import numba
import numpy as np

#: Velocity scale (m/s) of the smooth sign ``tanh(v / FRICTION_SMOOTHING)`` in Coulomb friction.
FRICTION_SMOOTHING = 0.01

#: Physics versions :class:`SwingUpPhysics` accepts; :data:`PHYSICS_VERSION` is the default.
PHYSICS_VERSIONS = (1, 2)
PHYSICS_VERSION = 2

#: Version 2: a wall impact whose rebound speed ``restitution * |x_dot|`` would be at most this
#: (m/s) is plastic instead: the cart stops on the wall and, if pressed into it, rests there.
CONTACT_SETTLE_SPEED = 1e-3

#: Version 2: the most events (impacts, releases) resolved within one internal RK4 step; a cart
#: still crossing after that is put on the wall with a plastic impact at the end of the step.
MAX_CONTACT_EVENTS = 16

TWO_PI = 2.0 * math.pi

_F = TypeVar("_F", bound=Callable)
_uncached: list[str] = []


def _compiled(function: _F) -> _F:
    """``numba.njit(cache=True)`` with numpy's floating-point error model (no division checks).

    The machine code is cached next to this file (``__pycache__``), or in the user's cache
    directory where that is read-only; where neither is writable it is compiled without a cache
    (on the first call in every process, a few seconds) instead of failing at import, with one
    warning.
    """
    try:
        return numba.njit(cache=True, error_model="numpy")(function)
    except RuntimeError as error:  # numba found no writable cache directory
        if not _uncached:
            warnings.warn(
                f"{error}: the simulator kernels are compiled without a cache",
                RuntimeWarning,
                stacklevel=2,
            )
        _uncached.append(function.__name__)
        return numba.njit(error_model="numpy")(function)


@dataclass(frozen=True)
class SwingUpPhysics:
    """Physical constants of the swing-up task (SI units), after the authors' Box2D set-up."""

    gravity: float = 10.0
    """Gravitational acceleration (m/s^2)."""
    cart_mass: float = 0.03
    """Mass of the cart (kg)."""
    cart_width: float = 0.3
    """Width of the cart box (m); with ``wall_x`` it sets how far the cart centre can go."""
    cart_height: float = 0.2
    """Height of the cart box (m); only drawn, it does not enter the dynamics."""
    pole_mass: float = 0.0048
    """Mass of the pole (kg), spread uniformly along its length."""
    pole_length: float = 1.2
    """Length of the pole (m); a uniform rod pivoting at one end on the cart centre."""
    force: float = 0.15
    """Horizontal force on the cart per unit action (N); actions are -1, 0, +1."""
    substeps: int = 2
    """Physics sub-steps per control step; the force is held over all of them."""
    substep_duration: float = 1.0 / 30.0
    """Duration of one physics sub-step (s)."""
    wall_x: float = 2.3
    """Position of the inner faces of the two walls, at ``-wall_x`` and ``+wall_x`` (m)."""
    restitution: float = 0.5
    """Coefficient of restitution of a wall hit: 1.0 is elastic, 0.0 stops the cart."""
    cart_friction: float = 0.001
    """Coulomb friction coefficient between cart and track (normal force (M + m) g)."""
    integrator_steps: int = 2
    """Classical RK4 steps per sub-step. Two (h = 1/60 s) is the smallest count that keeps the
    energy drift of an elastic, frictionless, unforced run with wall hits below 1e-3 of the
    swing-up energy 2 m g l over 2000 control steps (measured 7e-5; one step gives 2.4e-3).
    See ``tests/test_envs.py`` and ``docs/simulator.md``."""
    version: int = PHYSICS_VERSION
    """Which wall-contact model the integrator runs (``docs/simulator.md``, "Resting contact").

    - ``1``: walls are impacts only. A cart pushed against a wall bounces ever lower and then
      chatters on it (re-crossing within every internal step, put back and bounced by a guard):
      first order in the step, with ``x_dot`` a few cm/s outward while it should be 0. Kept bit
      for bit, for runs saved before versioning (:meth:`from_dict` of a dict without
      ``version`` gives 1).
    - ``2`` (default): exact resting contact. A cart on a wall (``x = +-x_limit``,
      ``x_dot = 0``) whose free acceleration would point into the wall (push, friction and the
      pole's reaction, i.e. the constrained equations give a compressive contact force) is
      held there exactly while the pole swings about a fixed pivot (``theta_ddot = g p
      sin(theta)``); it is released, within the step, when the contact force would turn
      negative. Impacts still bounce with ``restitution``; one whose rebound speed would be at
      most :data:`CONTACT_SETTLE_SPEED` is plastic (the cart stops on the wall) instead of
      chattering.
    """

    @classmethod
    def from_dict(cls, values: dict) -> SwingUpPhysics:
        """Build from a saved dict (``dataclasses.asdict`` of one); a missing ``version`` is 1.

        Runs saved before versioning simulated version 1, so they resume with it. Missing other
        fields take their defaults; unknown keys are a ``ValueError`` naming them.
        """
        values = dict(values)
        known = {field.name for field in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown SwingUpPhysics fields: {unknown}")
        values.setdefault("version", 1)
        return cls(**values)

    def __setstate__(self, state: dict) -> None:
        """Unpickle; an object pickled before versioning (no ``version``) is version 1."""
        state = dict(state)
        state.setdefault("version", 1)
        self.__dict__.update(state)

    def __post_init__(self) -> None:
        if not (
            isinstance(self.version, (int, np.integer))
            and not isinstance(self.version, bool)
            and self.version in PHYSICS_VERSIONS
        ):
            raise ValueError(f"SwingUpPhysics.version must be 1 or 2, got {self.version!r}")
        positive = {
            "gravity": self.gravity,
            "cart_mass": self.cart_mass,
            "cart_width": self.cart_width,
            "cart_height": self.cart_height,
            "pole_mass": self.pole_mass,
            "pole_length": self.pole_length,
            "substep_duration": self.substep_duration,
            "wall_x": self.wall_x,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SwingUpPhysics.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.force) and self.force >= 0):
            raise ValueError(f"SwingUpPhysics.force must be >= 0, got {self.force!r}")
        if not (math.isfinite(self.cart_friction) and self.cart_friction >= 0):
            raise ValueError(
                f"SwingUpPhysics.cart_friction must be >= 0, got {self.cart_friction!r}"
            )
        if not 0.0 <= self.restitution <= 1.0:
            raise ValueError(
                f"SwingUpPhysics.restitution must lie in [0, 1], got {self.restitution!r}"
            )
        for name in ("substeps", "integrator_steps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"SwingUpPhysics.{name} must be an integer >= 1, got {value!r}")
        if self.cart_width / 2 >= self.wall_x:
            raise ValueError(
                f"SwingUpPhysics.wall_x = {self.wall_x} leaves no room for a cart of width "
                f"{self.cart_width}"
            )

    @property
    def x_limit(self) -> float:
        """Largest ``abs(x)`` of the cart centre: the cart's side touches a wall there (m)."""
        return self.wall_x - self.cart_width / 2

    @property
    def control_dt(self) -> float:
        """Duration of one control step (s): ``substeps * substep_duration``."""
        return self.substeps * self.substep_duration

    @property
    def integrator_dt(self) -> float:
        """Fixed internal RK4 step (s): ``substep_duration / integrator_steps``."""
        return self.substep_duration / self.integrator_steps


class Dynamics:
    """The equations of motion of one :class:`SwingUpPhysics` and its compiled integrator.

    The constants are folded once here. Dividing the cart equation by ``m l`` gives, with
    ``p = m l / J`` and ``c, s = cos(theta), sin(theta)``::

        x_ddot     = [(F + F_fric) / (m l) + s (theta_dot^2 - g p c)] / [(M + m) / (m l) - p c^2]
        theta_ddot = p (g s - c x_ddot)

    which is the analytic solution of ``A(theta) q_ddot = rhs`` (see ``docs/simulator.md``).
    :meth:`derivative`, :meth:`energy` and :meth:`wall_impulse` work on ``(4, n)`` arrays;
    :meth:`integrate` and :meth:`step` run the compiled kernel, which takes the constants as
    plain floats and ints (:attr:`kernel_constants`).
    """

    def __init__(self, physics: SwingUpPhysics) -> None:
        self.physics = physics
        total_mass = physics.cart_mass + physics.pole_mass
        self.total_mass = total_mass
        #: m l, with l = L / 2 the distance from the pivot to the pole's centre of mass.
        self.ml = physics.pole_mass * physics.pole_length / 2
        #: J = m L^2 / 3, the pole's moment of inertia about the pivot.
        self.inertia = physics.pole_mass * physics.pole_length**2 / 3
        self.p = self.ml / self.inertia
        self.gp = physics.gravity * self.p
        self.mass_ratio = total_mass / self.ml
        #: Force per unit action and friction amplitude, both divided by m l.
        self.force_per_action = physics.force / self.ml
        self.friction = physics.cart_friction * total_mass * physics.gravity / self.ml
        self.steps_per_control = physics.substeps * physics.integrator_steps
        #: The arguments of :func:`_advance` after the state and push, in its order.
        self.kernel_constants: tuple[float | int, ...] = (
            float(physics.integrator_dt),
            int(self.steps_per_control),
            float(physics.x_limit),
            float(physics.restitution),
            float(self.p),
            float(self.gp),
            float(self.friction),
            1.0 / FRICTION_SMOOTHING,
            float(self.mass_ratio),
            int(physics.version),
            float(CONTACT_SETTLE_SPEED),
        )

    def generalized_force(self, actions: np.ndarray) -> np.ndarray:
        """The push ``F / (m l)`` of each cart for actions in {-1, 0, +1}."""
        return actions * self.force_per_action

    def derivative(self, s: np.ndarray, push: np.ndarray) -> np.ndarray:
        """Time derivative of states ``s`` (4, n) under scaled pushes ``push`` (n,).

        The numpy reference of the compiled :func:`_accelerations` (same formula, same order of
        operations); the integrator does not use it, the tests compare the two.
        """
        v, th, w = s[1], s[2], s[3]
        c = np.cos(th)
        sn = np.sin(th)
        pc = self.p * c
        num = (w * w - self.gp * c) * sn + push
        if self.friction:
            # Coulomb friction with a smooth sign: an exact sign would make the right side
            # discontinuous at v = 0, which a fixed-step RK4 integrates badly.
            num = num - self.friction * np.tanh(v * (1.0 / FRICTION_SMOOTHING))
        acc = num / (self.mass_ratio - pc * c)
        return np.stack([v, acc, w, self.gp * sn - pc * acc])

    def wall_impulse(self, s: np.ndarray, restitution: float) -> np.ndarray:
        """Bounce carts that touch a wall, ``s`` (4, n) float64, in place; returns ``s``.

        Every cart of ``s`` is taken to touch the wall on the side of its ``x``; those moving
        outward bounce (the others are left alone). A horizontal impulse ``P`` on the cart
        changes the velocities by ``A^{-1} [P, 0]``; ``P`` is chosen so that the cart's velocity
        becomes ``-restitution`` times its value, and the pole responds with
        ``delta theta_dot = (1 + e) x_dot m l cos(theta) / J``. With ``e = 1`` the kinetic
        energy is unchanged (``docs/simulator.md``). It runs the kernel's own :func:`_bounce`.
        """
        _bounce_columns(s, float(restitution), float(self.p))
        return s

    def contact_push(self, s: np.ndarray, push: np.ndarray) -> np.ndarray:
        """How hard carts at rest would press outward, ``(w^2 - g p c) s + push`` (scaled).

        For a cart at rest (``x_dot = 0``) it is the numerator ``num`` of its free acceleration
        ``x_ddot = num / ((M + m) / (m l) - p c^2)``: positive pushes it right, negative left.
        The wall's contact force on a held cart is ``-m l num``; version 2 holds a cart on the
        wall on the side of ``x`` while it presses (``x * num > 0``). The smoothed friction
        vanishes at rest.
        """
        th, w = s[2], s[3]
        return (w * w - self.gp * np.cos(th)) * np.sin(th) + push

    def pinned(self, s: np.ndarray, push: np.ndarray) -> np.ndarray:
        """Which carts version 2 holds on a wall: ``|x| = x_limit``, ``x_dot = 0``, pressing."""
        on_wall = (np.abs(s[0]) == self.physics.x_limit) & (s[1] == 0.0)
        return on_wall & (s[0] * self.contact_push(s, push) > 0.0)

    def energy(self, s: np.ndarray) -> np.ndarray:
        """Mechanical energy ``1/2 qdot^T A qdot + m g l cos(theta)`` of states ``s`` (4, n)."""
        v, th, w = s[1], s[2], s[3]
        c = np.cos(th)
        kinetic = 0.5 * self.total_mass * v * v + self.ml * c * v * w + 0.5 * self.inertia * w * w
        return kinetic + self.ml * self.physics.gravity * c

    def integrate(self, s: np.ndarray, push: np.ndarray) -> np.ndarray:
        """Advance states ``s`` (4, n) by one control step with walls; returns a new array.

        ``push`` (n,) is the scaled force of each cart (:meth:`generalized_force`). Theta is not
        wrapped. The first call in a process compiles the kernel or loads it from the cache.
        """
        s = np.ascontiguousarray(s, dtype=np.float64)
        push = np.ascontiguousarray(push, dtype=np.float64)
        if s.ndim != 2 or s.shape[0] != 4 or push.shape != (s.shape[1],):
            raise ValueError(f"expected states (4, n) and pushes (n,), got {s.shape}, {push.shape}")
        out = np.empty_like(s)
        _integrate_columns(s, push, out, *self.kernel_constants)
        return out

    def step(
        self,
        state: np.ndarray,
        actions: np.ndarray,
        out_state: np.ndarray,
        out_reward: np.ndarray,
        up_angle: float,
        down_angle: float,
    ) -> bool:
        """One control step of a batch in one compiled call (what ``SwingUpBatch.step`` runs).

        ``state`` (4, n) C-contiguous float64 is advanced in place under ``actions`` (n,)
        float64, theta wrapped to (-pi, pi] as :func:`wrap_angle` does; the new states are also
        written to ``out_state`` (n, 4) and the rewards (+1 inside ``up_angle`` of upright, -1
        beyond ``down_angle``, else 0) to ``out_reward`` (n,). Returns False, having changed
        nothing, when an action is not -1, 0 or +1.
        """
        return _step_columns(
            state,
            actions,
            out_state,
            out_reward,
            self.force_per_action,
            *self.kernel_constants,
            up_angle,
            down_angle,
        )


# --- the compiled kernel: scalar functions of one cart ---------------------------------------
#
# A state travels as four floats (x, v, th, w) and a slope as the tuple of its four rows; the
# constants of the derivative as the tuple ``k = (p, gp, friction, 1 / smoothing, mass ratio)``.
# The entry points, :func:`_integrate_columns` and :func:`_step_columns`, loop over the carts
# and run :func:`_advance` on each; nothing in a cart's computation reads another column.


@_compiled
def _accelerations(
    v: float, th: float, w: float, push: float, k: tuple[float, float, float, float, float]
) -> tuple[float, float]:
    """``(x_ddot, theta_ddot)`` of one cart: :meth:`Dynamics.derivative`, scalar."""
    p, gp, friction, inv_smoothing, mass_ratio = k
    c = math.cos(th)
    sn = math.sin(th)
    pc = p * c
    num = (w * w - gp * c) * sn + push
    if friction != 0.0:
        num = num - friction * math.tanh(v * inv_smoothing)
    acc = num / (mass_ratio - pc * c)
    return acc, gp * sn - pc * acc


@_compiled
def _rk4(x, v, th, w, h, push, k):
    """One classical RK4 step of length ``h``: the new state and the slopes ``k1, k2 + k3, k4``.

    Each slope is ``(x_dot, x_ddot, theta_dot, theta_ddot)``; the three define the step's
    continuous extension (:func:`dense_output`).
    """
    half = 0.5 * h
    a1, b1 = _accelerations(v, th, w, push, k)
    v2, th2, w2 = v + half * a1, th + half * w, w + half * b1
    a2, b2 = _accelerations(v2, th2, w2, push, k)
    v3, th3, w3 = v + half * a2, th + half * w2, w + half * b2
    a3, b3 = _accelerations(v3, th3, w3, push, k)
    v4, th4, w4 = v + h * a3, th + h * w3, w + h * b3
    a4, b4 = _accelerations(v4, th4, w4, push, k)
    k1 = (v, a1, w, b1)
    k23 = (v2 + v3, a2 + a3, w2 + w3, b2 + b3)
    k4 = (v4, a4, w4, b4)
    sixth = h / 6.0
    new = (
        x + (k23[0] + k23[0] + k1[0] + k4[0]) * sixth,
        v + (k23[1] + k23[1] + k1[1] + k4[1]) * sixth,
        th + (k23[2] + k23[2] + k1[2] + k4[2]) * sixth,
        w + (k23[3] + k23[3] + k1[3] + k4[3]) * sixth,
    )
    return new, k1, k23, k4


@_compiled
def dense_output(y: float, k1: float, k23: float, k4: float, h: float, u: float) -> float:
    """One coordinate a fraction ``u`` of the way through an RK4 step (its third-order extension).

    ``y(t + u h) = y + h [b1(u) k1 + b23(u) (k2 + k3) + b4(u) k4]`` with
    ``b1 = u - 3u^2/2 + 2u^3/3``, ``b23 = u^2 - 2u^3/3``, ``b4 = 2u^3/3 - u^2/2``; at ``u = 1``
    it is the RK4 step itself. It needs no further evaluation of the dynamics. Takes floats
    (the coordinate's row of each slope); callable from Python too.
    """
    u2 = u * u
    u3 = (2.0 / 3.0) * u2 * u
    b1 = u - 1.5 * u2 + u3
    b23 = u2 - u3
    b4 = u3 - 0.5 * u2
    return y + h * (b1 * k1 + b23 * k23 + b4 * k4)


@_compiled
def crossing_fraction(x0: float, hk1: float, hk23: float, hk4: float) -> float:
    """Fraction ``u`` in [0, 1] of an RK4 step at which its extended ``x(u)`` hits the wall.

    ``x0`` is the start position relative to the wall and ``hk*`` the x rows of the slopes
    times the step; :func:`dense_output` gives ``x(u) - wall = x0 + a1 u + a2 u^2 + a3 u^3``.
    The root is the linear guess (x0 and x(1) lie on opposite sides of the wall) refined by
    one Newton correction, which leaves an error far below the integrator's. Takes floats.
    """
    a2 = hk23 - 1.5 * hk1 - 0.5 * hk4
    a3 = (2.0 / 3.0) * (hk1 - hk23 + hk4)
    u = x0 / -(hk1 + a2 + a3)
    value = ((a3 * u + a2) * u + hk1) * u + x0
    slope = (3.0 * a3 * u + 2.0 * a2) * u + hk1
    # A slope of zero only occurs for a cart at rest on the wall (u = 0, value = 0).
    if slope != 0.0:
        u -= value / slope
    if u < 0.0:
        return 0.0
    if u > 1.0:
        return 1.0
    return u


@_compiled
def _bounce(x: float, v: float, th: float, w: float, e: float, p: float) -> tuple[float, float]:
    """The wall impulse of one cart touching the wall on the side of ``x``: new ``(v, w)``."""
    if v * x > 0.0:  # moving outward
        w = w + (1.0 + e) * p * math.cos(th) * v
        v = -e * v
    return v, w


@_compiled
def _collide(x, v, th, w, end_x, k1, k23, k4, h, push, limit, e, k):
    """Redo one RK4 step of length ``h`` from ``(x, v, th, w)`` for a cart that crossed a wall.

    The crossing time is the root of x(t) on the step's continuous extension
    (:func:`crossing_fraction`), which also gives the state there without evaluating the
    dynamics again (:func:`dense_output`). That state is put exactly on the wall and bounced,
    and the rest of the step integrated with RK4 of the remaining length.
    """
    wall = math.copysign(limit, end_x)
    u = crossing_fraction(x - wall, h * k1[0], h * k23[0], h * k4[0])
    hit_v = dense_output(v, k1[1], k23[1], k4[1], h, u)
    hit_th = dense_output(th, k1[2], k23[2], k4[2], h, u)
    hit_w = dense_output(w, k1[3], k23[3], k4[3], h, u)
    hit_v, hit_w = _bounce(wall, hit_v, hit_th, hit_w, e, k[0])
    end = _rk4(wall, hit_v, hit_th, hit_w, h * (1.0 - u), push, k)[0]
    if abs(end[0]) > limit:
        # Crossing again within the same step takes an inward speed below a h / 2 (a few
        # cm/s): a cart resting against the wall while pushed into it. It is put back on the
        # wall and bounced at the end of the step; this is also the guard that keeps every
        # cart inside.
        end_x = math.copysign(limit, end[0])
        end_v, end_w = _bounce(end_x, end[1], end[2], end[3], e, k[0])
        end = (end_x, end_v, end[2], end_w)
    return end


@_compiled
def _advance(
    x, v, th, w, push, h, steps, limit, e, p, gp, friction, inv_smoothing, mass_ratio
):
    """One control step of one cart: ``steps`` RK4 steps of length ``h``, walls at ``+-limit``."""
    k = (p, gp, friction, inv_smoothing, mass_ratio)
    for _ in range(steps):
        new, k1, k23, k4 = _rk4(x, v, th, w, h, push, k)
        if abs(new[0]) > limit:
            new = _collide(x, v, th, w, new[0], k1, k23, k4, h, push, limit, e, k)
        x, v, th, w = new
    return x, v, th, w


# --- version 2: resting contact ---------------------------------------------------------------
#
# A cart is in contact when it sits exactly on a wall at rest (|x| == limit, v == 0.0) and
# presses into it. Contact needs no extra state: version 2 writes x = +-limit and v = 0.0
# exactly, and every internal step starts by checking them.


@_compiled
def _contact_push(th: float, w: float, push: float, gp: float) -> float:
    """``num`` of a cart at rest: ``(w^2 - g p c) s + push``; it presses right when positive.

    The wall holds the cart with the force ``-m l num`` (x_ddot = 0 in the constrained
    equations, the pole on a fixed pivot); the smoothed friction ``tanh(0)`` is zero at rest.
    """
    return (w * w - gp * math.cos(th)) * math.sin(th) + push


@_compiled
def _rk4_pinned(th, w, h, gp):
    """One RK4 step of the pole about a fixed pivot, ``theta_ddot = g p sin(theta)``.

    Returns the new ``(theta, theta_dot)`` and the slopes ``k1, k2 + k3, k4`` (each
    ``(theta_dot, theta_ddot)``) for :func:`dense_output`. No pole friction is modelled.
    """
    half = 0.5 * h
    b1 = gp * math.sin(th)
    th2, w2 = th + half * w, w + half * b1
    b2 = gp * math.sin(th2)
    th3, w3 = th + half * w2, w + half * b2
    b3 = gp * math.sin(th3)
    th4, w4 = th + h * w3, w + h * b3
    b4 = gp * math.sin(th4)
    k1 = (w, b1)
    k23 = (w2 + w3, b2 + b3)
    k4 = (w4, b4)
    sixth = h / 6.0
    new = (
        th + (k23[0] + k23[0] + k1[0] + k4[0]) * sixth,
        w + (k23[1] + k23[1] + k1[1] + k4[1]) * sixth,
    )
    return new, k1, k23, k4


@_compiled
def release_fraction(side, th, w, k1, k23, k4, h, push, gp):
    """Fraction ``u`` of a pinned RK4 step at which the contact force reaches zero.

    ``side * _contact_push`` is positive at ``u = 0`` and not positive at ``u = 1``; it is
    evaluated on the step's dense output and its root bracketed by four Illinois (regula falsi)
    iterations. Returns the bracket's end where the cart no longer presses, so the free
    motion from there starts moving away from the wall.
    """
    lo, hi = 0.0, 1.0
    g_lo = side * _contact_push(th, w, push, gp)
    th1 = dense_output(th, k1[0], k23[0], k4[0], h, 1.0)
    w1 = dense_output(w, k1[1], k23[1], k4[1], h, 1.0)
    g_hi = side * _contact_push(th1, w1, push, gp)
    last = 0
    for _ in range(4):
        if g_lo - g_hi <= 0.0:
            break
        u = lo + (hi - lo) * g_lo / (g_lo - g_hi)
        if not lo < u < hi:
            u = 0.5 * (lo + hi)
        thu = dense_output(th, k1[0], k23[0], k4[0], h, u)
        wu = dense_output(w, k1[1], k23[1], k4[1], h, u)
        g = side * _contact_push(thu, wu, push, gp)
        if g > 0.0:
            lo, g_lo = u, g
            if last == 1:
                g_hi *= 0.5
            last = 1
        else:
            hi, g_hi = u, g
            if last == -1:
                g_lo *= 0.5
            last = -1
    return hi


@_compiled
def _cubic_root(c0, c1, c2, c3, lo, hi):
    """A root in ``[lo, hi]`` of ``c0 + c1 u + c2 u^2 + c3 u^3``, negative at lo, positive at hi.

    Newton's method from the linear guess, kept inside the bracket (bisection when a Newton
    step leaves it), to a step below 1e-13.
    """
    f_lo = ((c3 * lo + c2) * lo + c1) * lo + c0
    f_hi = ((c3 * hi + c2) * hi + c1) * hi + c0
    u = lo + (hi - lo) * f_lo / (f_lo - f_hi)
    for _ in range(30):
        value = ((c3 * u + c2) * u + c1) * u + c0
        if value > 0.0:
            hi = u
        elif value < 0.0:
            lo = u
        else:
            return u
        slope = (3.0 * c3 * u + 2.0 * c2) * u + c1
        step = value / slope if slope != 0.0 else 0.0
        new = u - step
        if not lo < new < hi:
            new = 0.5 * (lo + hi)
            step = u - new
        u = new
        if abs(step) < 1e-13 or hi - lo < 1e-13:
            break
    return u


@_compiled
def wall_fraction(x0: float, hk1: float, hk23: float, hk4: float) -> float:
    """Fraction ``u`` in [0, 1] at which an RK4 step that ends beyond the wall first reaches it.

    The version-2 :func:`crossing_fraction`: ``x(u) - wall = x0 + a1 u + a2 u^2 + a3 u^3`` on
    the step's dense output, with ``x0`` (<= 0 inside, relative to the wall, signed so that
    outward is the sign of ``x(1) - wall``) and ``hk*`` the x rows of the slopes times the step.
    The root is found to rounding by a bracketed Newton iteration (:func:`_cubic_root`); one
    Newton correction of the linear guess, enough for a cart running into the wall, is far off
    for one that turns round near it (moving away, pushed back: a bounce on a pushed cart). A
    step that starts on the wall (``x0 == 0``) has the root ``u = 0``; the crossing is then
    the root of ``a1 + a2 u + a3 u^2`` (of ``a2 + a3 u`` when ``a1 = h x_dot = 0``).
    """
    a1 = hk1
    a2 = hk23 - 1.5 * hk1 - 0.5 * hk4
    a3 = (2.0 / 3.0) * (hk1 - hk23 + hk4)
    end = x0 + a1 + a2 + a3
    side = 1.0 if end > 0.0 else -1.0
    c0, c1, c2, c3 = side * x0, side * a1, side * a2, side * a3
    if c0 == 0.0:  # on the wall: divide x(u) - wall by u (twice, starting at rest)
        c0, c1, c2, c3 = c1, c2, c3, 0.0
        if c0 == 0.0:
            c0, c1, c2 = c1, c2, 0.0
    if c0 >= 0.0:  # already outward: it crosses at once
        return 0.0
    if not c0 + c1 + c2 + c3 > 0.0:  # rounding: no crossing within the step's extension
        return 1.0
    return _cubic_root(c0, c1, c2, c3, 0.0, 1.0)


@_compiled
def peak_crossing(side: float, x0: float, hk1: float, hk23: float, hk4: float) -> float:
    """For an RK4 step that ends inside but turned round: where it touched the wall, or -1.

    A cart moving towards the wall on ``side`` (+1 right, -1 left) at the start of the step
    and away from it at the end may have reached the wall in between without either end
    being beyond it (a pushed cart that just bounced, or one pulled back from near the wall).
    The peak of the dense output ``x(u)`` is the root of its derivative; if ``x`` there is
    beyond the wall, the first crossing (bracketed in ``[0, peak]``) is returned.
    """
    c0 = side * x0
    c1 = side * hk1
    c2 = side * (hk23 - 1.5 * hk1 - 0.5 * hk4)
    c3 = side * (2.0 / 3.0) * (hk1 - hk23 + hk4)
    if not (c1 > 0.0 and c1 + 2.0 * c2 + 3.0 * c3 < 0.0 and c0 < 0.0):
        return -1.0
    peak = _cubic_root(-c1, -2.0 * c2, -3.0 * c3, 0.0, 0.0, 1.0)
    if not ((c3 * peak + c2) * peak + c1) * peak + c0 > 0.0:
        return -1.0
    return _cubic_root(c0, c1, c2, c3, 0.0, peak)


@_compiled
def _impact(wall, v, th, w, e, p, settle):
    """Version 2 wall impact at the wall ``wall``: new ``(v, w)``.

    Moving outward, the cart bounces (``x_dot -> -e x_dot``) unless the rebound would be at
    most ``settle``; then the impact is plastic (``x_dot -> 0``, the pole's response that of
    ``e = 0``) and the cart stays on the wall. Moving inward (or at rest) nothing changes.
    """
    if v * wall > 0.0:
        if e * abs(v) > settle:
            w = w + (1.0 + e) * p * math.cos(th) * v
            v = -e * v
        else:
            w = w + p * math.cos(th) * v
            v = 0.0
    return v, w


@_compiled
def _substep_v2(x, v, th, w, h, push, limit, e, k, settle):
    """One internal step of length ``h`` of one cart with resting contact (version 2).

    The step is a chain of segments, each ending at an event or at the end of the step:

    - pinned (on the wall at rest and pressing): RK4 of the pole about a fixed pivot; if it no
      longer presses at the end, the release time is found (:func:`release_fraction`) and the
      rest of the step is free;
    - free: the usual RK4; if it ends beyond a wall (or turned round near one and touched it
      in between, :func:`peak_crossing`), the crossing time is found on the dense output
      (:func:`wall_fraction`), the cart is put on the wall and given the impulse of
      :func:`_impact` (bounce, or plastic and at rest), and the rest of the step continues.

    After :data:`MAX_CONTACT_EVENTS` events the last free segment ends with v1's guard, made
    plastic: a cart beyond the wall is put on it at rest.
    """
    p = k[0]
    gp = k[1]
    left = h
    for _ in range(MAX_CONTACT_EVENTS):
        if v == 0.0 and abs(x) == limit and x * _contact_push(th, w, push, gp) > 0.0:
            pole, k1, k23, k4 = _rk4_pinned(th, w, left, gp)
            if x * _contact_push(pole[0], pole[1], push, gp) > 0.0:
                return x, 0.0, pole[0], pole[1]
            u = release_fraction(x, th, w, k1, k23, k4, left, push, gp)
            th = dense_output(th, k1[0], k23[0], k4[0], left, u)
            w = dense_output(w, k1[1], k23[1], k4[1], left, u)
            left = left * (1.0 - u)
            if not left > 0.0:
                return x, 0.0, th, w
            continue
        new, k1, k23, k4 = _rk4(x, v, th, w, left, push, k)
        wall = math.copysign(limit, new[0])
        if abs(new[0]) <= limit:
            if not (v * new[0] > 0.0 and new[1] * new[0] < 0.0):
                return new
            # Turned round within the step: it may have touched the wall in between.
            side = math.copysign(1.0, new[0])
            u = peak_crossing(side, x - wall, left * k1[0], left * k23[0], left * k4[0])
            if u < 0.0:
                return new
        else:
            u = wall_fraction(x - wall, left * k1[0], left * k23[0], left * k4[0])
        v = dense_output(v, k1[1], k23[1], k4[1], left, u)
        th = dense_output(th, k1[2], k23[2], k4[2], left, u)
        w = dense_output(w, k1[3], k23[3], k4[3], left, u)
        x = wall
        v, w = _impact(wall, v, th, w, e, p, settle)
        left = left * (1.0 - u)
        if not left > 0.0:
            return x, v, th, w
    # Out of events (only for many tiny bounces within one step, e.g. restitution near 1):
    new = _rk4(x, v, th, w, left, push, k)[0]
    if abs(new[0]) <= limit:
        return new
    wall = math.copysign(limit, new[0])
    end_v, end_w = _impact(wall, new[1], new[2], new[3], 0.0, p, settle)
    return wall, end_v, new[2], end_w


@_compiled
def _advance_v2(
    x, v, th, w, push, h, steps, limit, e, p, gp, friction, inv_smoothing, mass_ratio, settle
):
    """:func:`_advance` with resting contact (version 2): ``steps`` calls of :func:`_substep_v2`."""
    k = (p, gp, friction, inv_smoothing, mass_ratio)
    for _ in range(steps):
        x, v, th, w = _substep_v2(x, v, th, w, h, push, limit, e, k, settle)
    return x, v, th, w


@_compiled
def _wrap(theta: float) -> float:
    """:func:`wrap_angle` of one float, with the same operations (so the same result)."""
    wrapped = theta - TWO_PI * math.ceil((theta - math.pi) / TWO_PI)
    if wrapped <= -math.pi:
        wrapped = wrapped + TWO_PI
    return wrapped


@_compiled
def _integrate_columns(
    s, push, out, h, steps, limit, e, p, gp, friction, inv_smoothing, mass_ratio, version, settle
):
    """:meth:`Dynamics.integrate`: ``out[:, i]`` is column ``i`` of ``s`` advanced one step."""
    for i in range(s.shape[1]):
        x, v, th, w = s[0, i], s[1, i], s[2, i], s[3, i]
        constants = (h, steps, limit, e, p, gp, friction, inv_smoothing, mass_ratio)
        if version == 1:
            x, v, th, w = _advance(x, v, th, w, push[i], *constants)
        else:
            x, v, th, w = _advance_v2(x, v, th, w, push[i], *constants, settle)
        out[0, i], out[1, i], out[2, i], out[3, i] = x, v, th, w


@_compiled
def _step_columns(
    state,
    actions,
    out_state,
    out_reward,
    force_per_action,
    h,
    steps,
    limit,
    e,
    p,
    gp,
    friction,
    inv_smoothing,
    mass_ratio,
    version,
    settle,
    up_angle,
    down_angle,
):
    """:meth:`Dynamics.step`: validate, advance, wrap, write the outputs and rewards."""
    n = state.shape[1]
    for i in range(n):
        a = abs(actions[i])
        if a != 1.0 and a != 0.0:  # nan and inf fail too
            return False
    for i in range(n):
        x, v, th, w = state[0, i], state[1, i], state[2, i], state[3, i]
        push = actions[i] * force_per_action
        constants = (h, steps, limit, e, p, gp, friction, inv_smoothing, mass_ratio)
        if version == 1:
            x, v, th, w = _advance(x, v, th, w, push, *constants)
        else:
            x, v, th, w = _advance_v2(x, v, th, w, push, *constants, settle)
        th = _wrap(th)
        state[0, i], state[1, i], state[2, i], state[3, i] = x, v, th, w
        out_state[i, 0], out_state[i, 1], out_state[i, 2], out_state[i, 3] = x, v, th, w
        magnitude = abs(th)
        out_reward[i] = (1.0 if magnitude < up_angle else 0.0) - (
            1.0 if magnitude > down_angle else 0.0
        )
    return True


@_compiled
def _bounce_columns(s, e, p):
    """:meth:`Dynamics.wall_impulse` on the columns of ``s``, in place."""
    for i in range(s.shape[1]):
        s[1, i], s[3, i] = _bounce(s[0, i], s[1, i], s[2, i], s[3, i], e, p)


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]: pi stays pi, -pi becomes pi, 3 pi / 2 becomes -pi / 2."""
    theta = np.asarray(theta, dtype=np.float64)
    # Division (not multiplication by 1/(2 pi)) makes (+-pi - pi) / (2 pi) exact, so the
    # boundary values land on pi; the guard catches rounding for angles many turns out.
    wrapped = theta - TWO_PI * np.ceil((theta - math.pi) / TWO_PI)
    return np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)
