"""Replay memories.

:class:`ReplayMemory`: an unbounded memory for many seeds trained in lockstep. Every seed keeps
every transition (s, a, r, s') it has seen; the seeds advance together, so they hold the same
number of transitions. Storage grows by doubling, so appends are amortised O(1) and nothing is
ever dropped (the paper stores all experiences). :func:`sample_indices` draws their batches.

:class:`RingReplay`: a bounded ring of named fields for one seed (DDPG's replay), sampled
uniformly with replacement (:meth:`RingReplay.sample`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["ReplayMemory", "RingReplay", "sample_indices"]

SAMPLING_MODES = ("transitions", "sequences")


class ReplayMemory:
    """Transitions of ``n_seeds`` seeds: ``state``, ``action`` value, ``reward``, ``next_state``.

    The memory lives on ``device``; transitions given from another device are copied to it, and
    :meth:`gather` takes indices from any device.
    """

    def __init__(self, n_seeds: int, state_dim: int, capacity: int = 1024,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"):
        self.n_seeds = n_seeds
        self.state_dim = state_dim
        self.dtype = dtype
        self.device = torch.device(device)
        self.size = 0
        self._alloc(max(1, capacity))

    def _alloc(self, capacity: int) -> None:
        old = getattr(self, "_state", None)
        fields = {
            "_state": (self.n_seeds, capacity, self.state_dim),
            "_next_state": (self.n_seeds, capacity, self.state_dim),
            "_action": (self.n_seeds, capacity),
            "_reward": (self.n_seeds, capacity),
        }
        for name, shape in fields.items():
            new = torch.empty(shape, dtype=self.dtype, device=self.device)
            if old is not None:
                new[:, : self.size] = getattr(self, name)[:, : self.size]
            setattr(self, name, new)
        self.capacity = capacity

    def append(self, state: Tensor, action: Tensor, reward: Tensor, next_state: Tensor) -> None:
        """Add one transition per seed: ``state [R, D]``, ``action [R]``, ``reward [R]``."""
        if self.size == self.capacity:
            self._alloc(2 * self.capacity)
        i = self.size
        self._state[:, i] = state
        self._action[:, i] = action
        self._reward[:, i] = reward
        self._next_state[:, i] = next_state
        self.size += 1

    def extend(self, state: Tensor, action: Tensor, reward: Tensor, next_state: Tensor) -> None:
        """Add ``T`` transitions per seed at once: ``state [R, T, D]``, ``action [R, T]``, ..."""
        t = state.shape[1]
        while self.size + t > self.capacity:
            self._alloc(2 * self.capacity)
        sl = slice(self.size, self.size + t)
        self._state[:, sl] = state
        self._action[:, sl] = action
        self._reward[:, sl] = reward
        self._next_state[:, sl] = next_state
        self.size += t

    def arrays(self, start: int = 0, stop: int | None = None) -> dict[str, Tensor]:
        """Views of the stored transitions ``[R, stop - start, ...]``."""
        sl = slice(start, self.size if stop is None else stop)
        return {
            "state": self._state[:, sl],
            "action": self._action[:, sl],
            "reward": self._reward[:, sl],
            "next_state": self._next_state[:, sl],
        }

    def gather(self, indices: Tensor) -> dict[str, Tensor]:
        """Transitions at ``indices [R, M, B]`` (per seed) as ``[R, M, B, ...]`` tensors."""
        r, m, b = indices.shape
        flat = indices.to(self.device).reshape(r, m * b)
        idx_state = flat.unsqueeze(-1).expand(r, m * b, self.state_dim)
        view = slice(0, self.size)
        return {
            "state": torch.gather(self._state[:, view], 1, idx_state).reshape(r, m, b, -1),
            "next_state": torch.gather(self._next_state[:, view], 1, idx_state)
            .reshape(r, m, b, -1),
            "action": torch.gather(self._action[:, view], 1, flat).reshape(r, m, b),
            "reward": torch.gather(self._reward[:, view], 1, flat).reshape(r, m, b),
        }


def sample_indices(
    rngs: Sequence[np.random.Generator],
    n_members: int,
    batch_size: int,
    size: int,
    mode: str = "transitions",
    sequence_length: int = 1000,
) -> Tensor:
    """Each member of each seed draws its own batch of replay indices: ``[R, M, batch]`` int64.

    ``transitions``: ``batch_size`` transitions uniformly with replacement (the authors' code).
    ``sequences``: one whole stored sequence of ``sequence_length`` consecutive transitions (the
    paper's Algorithm 1), so ``batch_size`` must equal ``sequence_length``.
    Every seed draws from its own generator: a seed samples the same whether alone or not.
    """
    if mode not in SAMPLING_MODES:
        raise ValueError(f"unknown sampling mode {mode!r}; choose one of {SAMPLING_MODES}")
    if size <= 0:
        raise ValueError("the replay memory is empty")
    if mode == "transitions":
        draws = [rng.integers(0, size, size=(n_members, batch_size)) for rng in rngs]
        return torch.from_numpy(np.stack(draws))
    n_sequences = size // sequence_length
    if n_sequences == 0:
        raise ValueError("no complete sequence stored yet")
    starts = np.stack([rng.integers(0, n_sequences, size=n_members) for rng in rngs])
    offsets = np.arange(sequence_length)
    return torch.from_numpy(starts[..., None] * sequence_length + offsets)


class RingReplay:
    """A replay of ``capacity`` slots for one seed: named fields of the given per-transition
    ``shapes`` (float32 on ``device``). The transition of global index ``t`` lives in slot
    ``t % capacity``; :attr:`count` is how many were ever stored."""

    def __init__(self, capacity: int, shapes: dict[str, tuple[int, ...]],
                 device: torch.device | str = "cpu"):
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.fields = {k: torch.zeros(self.capacity, *shape, device=self.device)
                       for k, shape in shapes.items()}
        self.count = 0

    def store(self, values: dict[str, np.ndarray]) -> None:
        """Append transitions (every field ``[n, ...]``), overwriting the oldest when full."""
        n = len(next(iter(values.values())))
        slots = torch.arange(self.count, self.count + n) % self.capacity
        slots = slots.to(self.device)
        for name, array in values.items():
            self.fields[name][slots] = torch.as_tensor(array, dtype=torch.float32,
                                                       device=self.device)
        self.count += n

    @property
    def size(self) -> int:
        """Transitions held (at most ``capacity``)."""
        return min(self.count, self.capacity)

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> dict[str, Tensor]:
        """Batches ``[*shape, ...]`` of every field at indices drawn uniformly with replacement
        by one ``rng.integers(0, size, size=shape)``."""
        index = torch.from_numpy(rng.integers(0, self.size, size=shape)).to(self.device)
        return {name: values[index] for name, values in self.fields.items()}
