"""The tiny pixel crowd DQN runs of the tests of pixel figures, movies and notebooks."""

from agents.algorithms.crowddqn import CrowdDQNConfig


def tiny_config(**changes) -> CrowdDQNConfig:
    """A pixel crowd DQN run that trains in about a second: 4 episodes of 100 steps, 2 Adam
    updates each, 40-step evaluations, the pixel threshold of 1800 (nothing solves)."""
    settings = dict(total_steps=400, steps_per_episode=100, replays_per_episode=1, adam_steps=2,
                    batch_size=16, evaluation_every=1, evaluation_steps=40, checkpoint_every=1)
    return CrowdDQNConfig(**(settings | changes))
