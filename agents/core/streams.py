"""What every learner does alike: per-seed random streams, the episode schedule, epsilon-greedy
and Ornstein-Uhlenbeck exploration (:func:`ou_path`), one torch thread while acting.

Every seed has three independent streams (:func:`seed_streams`): the weight initialisation, the
exploration and the replay sampling, so a seed behaves the same whether it trains alone or
beside others. :class:`EpisodeSchedule` is the part of a learner's config that counts episodes
and gives epsilon at each step; :func:`exploration` draws an episode's exploration in one go.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["seed_streams", "EpisodeSchedule", "exploration", "stream_states",
           "restore_streams", "acting_threads", "ou_path"]


def seed_streams(seed: int, salt: int | None = None
                 ) -> tuple[int, np.random.Generator, np.random.Generator]:
    """A seed's independent streams: an integer seed for the weights' torch generator, and the
    exploration and the sampling generators. ``salt`` keys another learner's streams, so two
    learners of one seed do not share them (``None``: the crowd Q-learner's, as it always had)."""
    key = seed if salt is None else [seed, salt]
    init, explore, sample = np.random.SeedSequence(key).spawn(3)
    init_seed = int(init.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
    return init_seed, np.random.Generator(np.random.PCG64(explore)), np.random.Generator(
        np.random.PCG64(sample))


class EpisodeSchedule:
    """Methods of a learner config with ``total_steps``, ``steps_per_episode``, ``epsilon``,
    ``epsilon_final`` and ``epsilon_decay_steps`` (a mixin of frozen dataclasses)."""

    total_steps: int
    steps_per_episode: int
    epsilon: float
    epsilon_final: float | None
    epsilon_decay_steps: int

    @property
    def episodes(self) -> int:
        """Episodes of a run (the last one may be shorter than ``steps_per_episode``)."""
        return math.ceil(self.total_steps / self.steps_per_episode)

    def epsilon_at(self, steps: np.ndarray) -> np.ndarray:
        """Exploration probability at each of the training steps ``steps``: ``epsilon``, or
        a linear decay to ``epsilon_final`` over ``epsilon_decay_steps`` where that is set."""
        if self.epsilon_final is None or self.epsilon_decay_steps <= 0:
            return np.full(steps.shape, self.epsilon)
        fraction = np.clip(steps / self.epsilon_decay_steps, 0.0, 1.0)
        return self.epsilon + fraction * (self.epsilon_final - self.epsilon)


def exploration(rngs: Sequence[np.random.Generator], n_actions: int,
                epsilon: np.ndarray) -> tuple[Tensor, Tensor]:
    """One episode's exploration for every seed (one draw per episode from its own stream):
    whether each step explores ``[R, T]`` (bool) and the random action index ``[R, T]`` it
    would take; ``epsilon [T]`` is the probability at each step."""
    steps = len(epsilon)
    explore = np.stack([rng.random(steps) for rng in rngs])
    random_actions = np.stack([rng.integers(0, n_actions, steps) for rng in rngs])
    return torch.from_numpy(explore < epsilon), torch.from_numpy(random_actions)


def stream_states(explore: np.random.Generator, sample: np.random.Generator) -> dict[str, Any]:
    """A seed's exploration and sampling streams as resume-state JSON."""
    return {"explore_rng": explore.bit_generator.state, "sample_rng": sample.bit_generator.state}


def restore_streams(explore: Sequence[np.random.Generator], sample: Sequence[np.random.Generator],
                    states: Sequence[dict[str, Any]]) -> None:
    """Set every seed's streams to their :func:`stream_states` in ``states``."""
    for i, saved in enumerate(states):
        explore[i].bit_generator.state = saved["explore_rng"]
        sample[i].bit_generator.state = saved["sample_rng"]


@contextlib.contextmanager
def acting_threads():
    """One torch thread while acting and evaluating: a step evaluates one observation per seed,
    ops far too small to share between threads, and on a busy machine a second thread waiting
    for a core costs milliseconds per op. Updates and decision records run on every thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def ou_path(rng: np.random.Generator, steps: int, dims: int, theta: float,
            sigma: float) -> np.ndarray:
    """An Ornstein-Uhlenbeck path ``[steps, dims]`` from 0: ``x_t = x_{t-1} - theta x_{t-1} +
    sigma N(0, 1)`` (one draw of ``steps x dims`` normals, so its length never depends on how
    long the episode lasts)."""
    noise = rng.standard_normal((steps, dims))
    out = np.empty_like(noise)
    x = np.zeros(dims)
    for t in range(steps):
        x = x - theta * x + sigma * noise[t]
        out[t] = x
    return out
