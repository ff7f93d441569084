"""Cart-pole swing-up physics: constants and the numpy kernels of the equations of motion.

Coordinates are ``q = (x, theta)``: ``x`` is the cart centre on the track, ``theta`` the pole
angle from the upward vertical (0 up, +-pi down, positive clockwise so that the pole tip is at
``x + L sin(theta)``, height ``L cos(theta)`` above the pivot). A state is the column
``(x, x_dot, theta, theta_dot)``; the kernels work on arrays of shape ``(4, n)`` (one column per
cart) in float64, because numpy's per-call overhead, not arithmetic, is what a small batch costs.
The derivation of every formula is in ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Velocity scale (m/s) of the smooth sign ``tanh(v / FRICTION_SMOOTHING)`` in Coulomb friction.
FRICTION_SMOOTHING = 0.01

TWO_PI = 2.0 * math.pi

_VELOCITY_ROWS = np.array([1, 1, 3, 3])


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

    def __post_init__(self) -> None:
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
    """The equations of motion of one :class:`SwingUpPhysics`, evaluated on ``(4, n)`` arrays.

    The constants are folded once here so that each kernel needs few numpy calls. Dividing the
    cart equation by ``m l`` gives, with ``p = m l / J`` and ``c, s = cos(theta), sin(theta)``::

        x_ddot     = [(F + F_fric) / (m l) + s (theta_dot^2 - g p c)] / [(M + m) / (m l) - p c^2]
        theta_ddot = p (g s - c x_ddot)

    which is the analytic solution of ``A(theta) q_ddot = rhs`` (see ``docs/simulator.md``).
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
        self._coefficients: dict[int, tuple[np.ndarray, ...]] = {}

    def coefficients(self, n: int) -> tuple[np.ndarray, ...]:
        """The constants ``p, g p, friction, mass ratio, 1 / smoothing`` as arrays of length n.

        A numpy operation between two arrays costs less than one with a Python float, and a
        small batch is all per-call overhead, so :meth:`derivative` uses these (cached per n).
        """
        found = self._coefficients.get(n)
        if found is None:
            values = (self.p, self.gp, self.friction, self.mass_ratio, 1.0 / FRICTION_SMOOTHING)
            found = self._coefficients[n] = tuple(np.full(n, value) for value in values)
        return found

    def generalized_force(self, actions: np.ndarray) -> np.ndarray:
        """The push ``F / (m l)`` of each cart for actions in {-1, 0, +1}."""
        return actions * self.force_per_action

    def derivative(
        self, s: np.ndarray, push: np.ndarray, coefficients: tuple[np.ndarray, ...] | None = None
    ) -> np.ndarray:
        """Time derivative of states ``s`` (4, n) under scaled pushes ``push`` (n,)."""
        if coefficients is None:
            coefficients = self.coefficients(s.shape[1])
        p, gp, friction, mass_ratio, inv_smoothing = coefficients
        v, th, w = s[1], s[2], s[3]
        c = np.cos(th)
        sn = np.sin(th)
        pc = p * c
        num = w * w
        num -= gp * c
        num *= sn
        num += push
        if self.friction:
            # Coulomb friction with a smooth sign: an exact sign would make the right side
            # discontinuous at v = 0, which a fixed-step RK4 integrates badly.
            num -= friction * np.tanh(v * inv_smoothing)
        # Rows 0 and 2 of the derivative are the velocities; rows 1 and 3 are overwritten.
        ds = s.take(_VELOCITY_ROWS, axis=0)
        acc = np.divide(num, mass_ratio - pc * c, out=ds[1])
        np.subtract(gp * sn, pc * acc, out=ds[3])
        return ds

    def rk4(self, s: np.ndarray, h: float | np.ndarray, push: np.ndarray) -> np.ndarray:
        """One classical RK4 step of length ``h`` (a scalar or one per cart) from ``s``."""
        return self.rk4_stages(s, h, push)[0]

    def rk4_stages(
        self, s: np.ndarray, h: float | np.ndarray, push: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """An RK4 step, returning the new state and the slopes ``k1, k2 + k3, k4``.

        The slopes define the step's continuous extension (:func:`dense_output`).
        """
        coefficients = self.coefficients(s.shape[1])
        half = 0.5 * h
        k1 = self.derivative(s, push, coefficients)
        k2 = self.derivative(s + half * k1, push, coefficients)
        k3 = self.derivative(s + half * k2, push, coefficients)
        k4 = self.derivative(s + h * k3, push, coefficients)
        k2 += k3
        new = k2 + k2
        new += k1
        new += k4
        new *= h / 6.0
        new += s
        return new, k1, k2, k4

    def wall_impulse(self, s: np.ndarray, restitution: float) -> np.ndarray:
        """Bounce carts that touch a wall, ``s`` (4, n), in place; returns ``s``.

        Every cart of ``s`` is taken to touch the wall on the side of its ``x``; those moving
        outward bounce (the others are left alone). A horizontal impulse ``P`` on the cart
        changes the velocities by ``A^{-1} [P, 0]``; ``P`` is chosen so that the cart's velocity
        becomes ``-restitution`` times its value, and the pole responds with
        ``delta theta_dot = (1 + e) x_dot m l cos(theta) / J``. With ``e = 1`` the kinetic
        energy is unchanged (``docs/simulator.md``).
        """
        v = s[1]
        outward = v * s[0] > 0.0
        s[3] += (1.0 + restitution) * self.p * np.cos(s[2]) * np.where(outward, v, 0.0)
        s[1] = np.where(outward, -restitution * v, v)
        return s

    def energy(self, s: np.ndarray) -> np.ndarray:
        """Mechanical energy ``1/2 qdot^T A qdot + m g l cos(theta)`` of states ``s`` (4, n)."""
        v, th, w = s[1], s[2], s[3]
        c = np.cos(th)
        kinetic = 0.5 * self.total_mass * v * v + self.ml * c * v * w + 0.5 * self.inertia * w * w
        return kinetic + self.ml * self.physics.gravity * c

    def integrate(self, s: np.ndarray, push: np.ndarray) -> np.ndarray:
        """Advance states ``s`` (4, n) by one control step with walls; returns a new array."""
        h = self.physics.integrator_dt
        limit = self.physics.x_limit
        for _ in range(self.steps_per_control):
            new, k1, k23, k4 = self.rk4_stages(s, h, push)
            if np.abs(new[0]).max() > limit:
                # The slow path, for the few carts that crossed a wall during this step.
                crossed = np.flatnonzero(np.abs(new[0]) > limit)
                new[:, crossed] = self._collide(
                    s[:, crossed],
                    new[0, crossed],
                    k1[:, crossed],
                    k23[:, crossed],
                    k4[:, crossed],
                    push[crossed],
                    h,
                )
            s = new
        return s

    def _collide(
        self,
        start: np.ndarray,
        end_x: np.ndarray,
        k1: np.ndarray,
        k23: np.ndarray,
        k4: np.ndarray,
        push: np.ndarray,
        h: float,
    ) -> np.ndarray:
        """Redo one RK4 step of length ``h`` for carts (columns) that crossed a wall during it.

        The crossing time is the root of x(t) on the step's continuous extension
        (:func:`crossing_fraction`), which also gives the state there without evaluating the
        dynamics again (:func:`dense_output`). That state is put exactly on the wall and
        bounced, and the rest of the step integrated with RK4 of the remaining length.
        """
        limit = self.physics.x_limit
        wall = np.copysign(limit, end_x)
        fraction = crossing_fraction(start[0] - wall, h * k1[0], h * k23[0], h * k4[0])
        hit = dense_output(start, k1, k23, k4, h, fraction)
        hit[0] = wall
        self.wall_impulse(hit, self.physics.restitution)
        end = self.rk4(hit, h * (1.0 - fraction), push)
        outside = np.abs(end[0]) > limit
        if outside.any():
            # Crossing again within the same step takes an inward speed below a h / 2 (a few
            # cm/s): a cart resting against the wall while pushed into it. It is put back on
            # the wall and bounced at the end of the step; this is also the guard that keeps
            # every cart inside.
            again = end[:, outside]
            again[0] = np.copysign(limit, again[0])
            end[:, outside] = self.wall_impulse(again, self.physics.restitution)
        return end


def dense_output(
    s: np.ndarray,
    k1: np.ndarray,
    k23: np.ndarray,
    k4: np.ndarray,
    h: float,
    fraction: np.ndarray,
) -> np.ndarray:
    """The state a fraction of the way through an RK4 step (its third-order extension).

    ``y(t + u h) = y + h [b1(u) k1 + b23(u) (k2 + k3) + b4(u) k4]`` with
    ``b1 = u - 3u^2/2 + 2u^3/3``, ``b23 = u^2 - 2u^3/3``, ``b4 = 2u^3/3 - u^2/2``; at ``u = 1``
    it is the RK4 step itself. It needs no further evaluation of the dynamics.
    """
    u2 = fraction * fraction
    u3 = (2.0 / 3.0) * u2 * fraction
    b1 = fraction - 1.5 * u2 + u3
    b23 = u2 - u3
    b4 = u3 - 0.5 * u2
    return s + h * (b1 * k1 + b23 * k23 + b4 * k4)


def crossing_fraction(
    x0: np.ndarray, hk1: np.ndarray, hk23: np.ndarray, hk4: np.ndarray
) -> np.ndarray:
    """Fraction ``u`` in [0, 1] of an RK4 step at which its extended ``x(u)`` hits the wall.

    ``x0`` is the start position relative to the wall and ``hk*`` the x rows of the slopes
    times the step; :func:`dense_output` gives ``x(u) - wall = x0 + a1 u + a2 u^2 + a3 u^3``.
    The root is the linear guess (x0 and x(1) lie on opposite sides of the wall) refined by
    one Newton correction, which leaves an error far below the integrator's.
    """
    a2 = hk23 - 1.5 * hk1 - 0.5 * hk4
    a3 = (2.0 / 3.0) * (hk1 - hk23 + hk4)
    u = x0 / -(hk1 + a2 + a3)
    value = ((a3 * u + a2) * u + hk1) * u + x0
    slope = (3.0 * a3 * u + 2.0 * a2) * u + hk1
    # A slope of zero only occurs for a cart at rest on the wall (u = 0, value = 0).
    u -= value / np.where(slope == 0.0, 1.0, slope)
    return np.minimum(np.maximum(u, 0.0), 1.0)


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]: pi stays pi, -pi becomes pi, 3 pi / 2 becomes -pi / 2."""
    theta = np.asarray(theta, dtype=np.float64)
    # Division (not multiplication by 1/(2 pi)) makes (+-pi - pi) / (2 pi) exact, so the
    # boundary values land on pi; the guard catches rounding for angles many turns out.
    wrapped = theta - TWO_PI * np.ceil((theta - math.pi) / TWO_PI)
    return np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)
