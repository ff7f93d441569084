"""A reference controller for the swing-up: energy pumping, then a linear balancing law.

It says what evaluation return is achievable on this physics with the three actions, which sets
the default solved threshold (``docs/reproduction.md``). Near upright it applies the discrete-time
LQR gain of the linearised cart-pole, quantised to {-1, 0, +1}; elsewhere it pumps the pole's
energy towards that of the upright pole at rest (Astrom & Furuta 2000) while pulling the cart
back towards the centre of the track.
"""

from __future__ import annotations

import numpy as np
import torch

from agents.tasks.swingup import SwingUpPhysics

__all__ = ["SwingUpController", "linearised_model", "discrete_lqr"]


def linearised_model(physics: SwingUpPhysics) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the cart-pole linearised at the upright rest state.

    State (x, x_dot, theta, theta_dot); input the horizontal force on the cart (N).
    """
    m, big_m = physics.pole_mass, physics.cart_mass
    l, length = physics.pole_length / 2, physics.pole_length
    j = m * length**2 / 3
    mass = np.array([[big_m + m, m * l], [m * l, j]])
    inverse = np.linalg.inv(mass)
    # Generalised forces at theta ~ 0: [F, m g l theta].
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    a[1, 2] = inverse[0, 1] * m * physics.gravity * l
    a[3, 2] = inverse[1, 1] * m * physics.gravity * l
    b = np.array([0.0, inverse[0, 0], 0.0, inverse[1, 0]])
    return a, b[:, None]


def discrete_lqr(a: np.ndarray, b: np.ndarray, dt: float, q: np.ndarray, r: float,
                 iterations: int = 5000) -> np.ndarray:
    """Gain K of u = -K s for the zero-order-hold discretisation of (a, b) at step ``dt``."""
    n = a.shape[0]
    # Zero-order hold by the matrix exponential of the augmented system (Taylor series).
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = a * dt, b * dt
    expm, term = np.eye(n + 1), np.eye(n + 1)
    for k in range(1, 30):
        term = term @ aug / k
        expm = expm + term
    ad, bd = expm[:n, :n], expm[:n, n:]
    p = q.copy()
    for _ in range(iterations):
        gain = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
        p = q + ad.T @ p @ (ad - bd @ gain)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)


class SwingUpController:
    """``controller(states [n, 4]) -> actions [n]`` in {-1, 0, +1}."""

    def __init__(self, physics: SwingUpPhysics | None = None, *, balance_angle: float = 0.5,
                 pump_gain: float = 1.0, centring_gain: float = 0.3):
        self.physics = physics or SwingUpPhysics()
        a, b = linearised_model(self.physics)
        dt = self.physics.substeps * self.physics.substep_duration
        self.gain = discrete_lqr(a, b, dt, np.diag([1.0, 0.1, 10.0, 0.1]), r=100.0)[0]
        self.balance_angle = balance_angle
        self.pump_gain = pump_gain
        self.centring_gain = centring_gain
        m, length = self.physics.pole_mass, self.physics.pole_length
        self._inertia = m * length**2 / 3
        self._mgl = m * self.physics.gravity * length / 2

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        s = states.detach().cpu().numpy().astype(np.float64)
        x, x_dot, theta, theta_dot = s.T
        # Pole energy relative to the upright pole at rest (0 there, -2 m g l hanging still).
        energy = 0.5 * self._inertia * theta_dot**2 + self._mgl * (np.cos(theta) - 1)
        # Cart acceleration a changes that energy at rate -m l cos(theta) theta_dot a.
        pump = -self.pump_gain * np.sign(-energy) * np.sign(theta_dot * np.cos(theta))
        pump = np.where(theta_dot == 0, 1.0, pump)  # kick a pole at rest out of equilibrium
        centring = -self.centring_gain * (x + 0.5 * x_dot)
        swing = np.sign(pump + centring)
        force = -(s @ self.gain)
        balance = np.where(np.abs(force) > 0.5 * self.physics.force, np.sign(force), 0.0)
        near = np.abs(theta) < self.balance_angle
        action = np.where(near, balance, swing)
        return torch.from_numpy(action).to(states.dtype)


def evaluate_controller(physics: SwingUpPhysics | None = None, steps: int = 2000) -> dict:
    """The controller's evaluation return and first upright step under the standard protocol."""
    from agents.tasks.swingup import evaluate

    physics = physics or SwingUpPhysics()
    result = evaluate(SwingUpController(physics), 1, steps, physics)
    return {"return": float(result.returns[0]), "first_up_step": int(result.first_up_step[0]),
            "steps": steps, "max_return": float(steps)}


if __name__ == "__main__":  # python -m agents.tasks.swingup.controllers
    print(evaluate_controller())
