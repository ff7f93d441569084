"""A batch of independent cart-pole swing-up simulations stepped in lockstep.

The public face speaks torch (``[n, 4]`` states, ``[n]`` actions and rewards); inside, the state
is a float64 numpy array of shape ``(4, n)``, one column per cart, that one compiled call
(:meth:`Dynamics.step`) advances, wraps and scores in place.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from agents.tasks.swingup.physics import Dynamics, SwingUpPhysics, wrap_angle

#: The start state (x, x_dot, theta, theta_dot): cart at the centre, at rest, pole hanging down.
START_STATE: tuple[float, float, float, float] = (0.0, 0.0, math.pi, 0.0)

#: Angle thresholds of the reward: +1 inside UP_ANGLE of upright, -1 beyond DOWN_ANGLE.
UP_ANGLE = 0.25 * math.pi
DOWN_ANGLE = 0.75 * math.pi

ArrayLike = torch.Tensor | np.ndarray | list | tuple | float


def reward(theta: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Reward of pole angles: -1 if ``abs(theta) > 0.75 pi``, +1 if ``< 0.25 pi``, else 0.

    Returns the same kind as its input (a tensor of the input's dtype, or a float64 array).
    """
    if isinstance(theta, torch.Tensor):
        magnitude = theta.abs()
        return (magnitude < UP_ANGLE).to(theta.dtype) - (magnitude > DOWN_ANGLE).to(theta.dtype)
    magnitude = np.abs(np.asarray(theta, dtype=np.float64))
    return (magnitude < UP_ANGLE).astype(np.float64) - (magnitude > DOWN_ANGLE)


def as_array(values: ArrayLike) -> np.ndarray:
    """A numpy view (or copy) of a tensor, array or sequence."""
    if isinstance(values, torch.Tensor):
        return values.numpy(force=True)
    return np.asarray(values)


def _numpy_dtype(dtype: torch.dtype) -> np.dtype | None:
    """The numpy twin of a torch dtype, or None (bfloat16) when numpy has none."""
    try:
        return torch.empty((), dtype=dtype).numpy().dtype
    except TypeError:
        return None


class SwingUpBatch:
    """``n`` independent swing-up carts; :meth:`step` advances all of them by one control step.

    Parameters
    ----------
    n:
        Number of carts.
    physics:
        The constants, shared by all carts.
    dtype:
        Floating dtype of the tensors returned (the arithmetic is float64 regardless).
    """

    def __init__(
        self,
        n: int,
        physics: SwingUpPhysics | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"n must be a positive integer, got {n!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        self.n = int(n)
        self.physics = physics if physics is not None else SwingUpPhysics()
        self.dtype = dtype
        self._numpy_dtype = _numpy_dtype(dtype)
        self._dynamics = Dynamics(self.physics)
        self._state = np.empty((4, self.n))
        self.reset()

    def _as_tensor(self, array: np.ndarray) -> torch.Tensor:
        """A fresh tensor of ``self.dtype`` (never a view of internal state)."""
        # Converting in numpy: torch's .to() costs a microsecond even when it does nothing.
        if self._numpy_dtype is None:
            return torch.from_numpy(np.array(array, dtype=np.float64, order="C")).to(self.dtype)
        return torch.from_numpy(np.array(array, dtype=self._numpy_dtype, order="C"))

    def reset(self, state: ArrayLike | None = None) -> torch.Tensor:
        """Put every cart in ``state`` ([4] for all, or [n, 4]); default :data:`START_STATE`."""
        if state is None:
            state = START_STATE
        values = as_array(state).astype(np.float64)
        if values.shape == (4,):
            values = np.broadcast_to(values, (self.n, 4))
        if values.shape != (self.n, 4):
            raise ValueError(f"state must have shape [4] or [{self.n}, 4], got {values.shape}")
        if not np.isfinite(values).all():
            raise ValueError("state must be finite")
        if (np.abs(values[:, 0]) > self.physics.x_limit).any():
            raise ValueError(f"cart positions must lie within +-{self.physics.x_limit}")
        self._state = values.T.copy()
        self._state[2] = wrap_angle(self._state[2])
        return self.state

    @property
    def state(self) -> torch.Tensor:
        """Current states, a new ``[n, 4]`` tensor (x, x_dot, theta, theta_dot)."""
        return self._as_tensor(self._state.T)

    def energy(self) -> torch.Tensor:
        """Mechanical energy of each cart (J), ``[n]``."""
        return self._as_tensor(self._dynamics.energy(self._state))

    def _action_array(self, actions: ArrayLike) -> np.ndarray:
        """``actions`` as a contiguous float64 array of shape ``[n]`` (a view where possible)."""
        values = as_array(actions)
        if values.shape != (self.n,):
            raise ValueError(f"actions must have shape [{self.n}], got {values.shape}")
        return np.ascontiguousarray(values, dtype=np.float64)

    def validate_actions(self, actions: ArrayLike) -> np.ndarray:
        """Return ``actions`` as a float64 array of shape ``[n]``, or raise ValueError."""
        values = self._action_array(actions)
        magnitude = np.abs(values)
        if np.count_nonzero((magnitude != 1.0) & (magnitude != 0.0)):  # nan and inf fail too
            raise ValueError("actions must be -1, 0 or +1")
        return values

    def step(self, actions: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Advance every cart one control step under ``actions`` in {-1, 0, +1}.

        Returns the new states ``[n, 4]`` and the rewards ``[n]`` of those new states, fresh
        tensors. The actions are checked inside the compiled step, before anything changes.
        """
        values = self._action_array(actions)
        out_state = np.empty((self.n, 4))
        out_reward = np.empty(self.n)
        if not self._dynamics.step(
            self._state, values, out_state, out_reward, UP_ANGLE, DOWN_ANGLE
        ):
            raise ValueError("actions must be -1, 0 or +1")
        if self._numpy_dtype == np.float64:
            return torch.from_numpy(out_state), torch.from_numpy(out_reward)
        return self._as_tensor(out_state), self._as_tensor(out_reward)

    def get_state_dict(self) -> dict[str, Any]:
        """A copy of the simulator state; :meth:`set_state_dict` restores it bit for bit."""
        return {"state": self._state.T.copy(), "physics": self.physics}

    def set_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore a state saved by :meth:`get_state_dict` (its physics must match)."""
        if state_dict.get("physics", self.physics) != self.physics:
            raise ValueError("the saved state was simulated with different physics")
        values = np.asarray(state_dict["state"], dtype=np.float64)
        if values.shape != (self.n, 4):
            raise ValueError(f"saved state has shape {values.shape}, expected ({self.n}, 4)")
        self._state = values.T.copy()
