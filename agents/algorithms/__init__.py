"""Learning algorithms, one module each, and their registrations (:mod:`agents.core.registry`).

* ``swingup``: :mod:`agents.algorithms.crowdq`, crowd-ensemble Q-learning with SCG on the
  low-dimensional swing-up (every seed of a size in lockstep);
* ``swingup-pixels``: :mod:`agents.algorithms.crowddqn`, the crowd DQN from two grey frames;
* ``ddpg``: :mod:`agents.algorithms.ddpg`, DDPG with a crowd of critics on a gymnasium Box
  environment (one seed after another).

Each registration below is the whole of what the training side knows about an algorithm; the
memory estimates are lower bounds (the arrays a learner certainly holds at once), so a command
that can run is never refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agents.core.registry import AlgorithmSpec, register_algorithm

__all__ = ["CROWDQ", "CROWDDQN", "DDPG", "mlp_parameters"]


def mlp_parameters(sizes: Sequence[int]) -> int:
    """Weights and biases of a fully connected network of layer ``sizes``."""
    return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))


def _crowdq(task, config, seeds, device, **options):
    from agents.algorithms.crowdq import crowdq_for

    return crowdq_for(task, config, list(seeds), device, **options)


def _crowdq_memory(config: Any, seeds: int, settings: dict | None) -> int:
    """float64 weights and their gradient, per seed and member."""
    import agents.tasks

    state = agents.tasks.get("swingup").state_dim
    return seeds * int(config.ensemble_size) * mlp_parameters([state + 1, *config.hidden, 1]) \
        * 8 * 2


def _crowdq_overrides(values: dict[str, Any]) -> dict[str, Any]:
    """A sequence replay draws one whole stored episode: the batch is the episode."""
    if values.get("sampling") == "sequences":
        from agents.algorithms.crowdq import CrowdQConfig

        values["batch_size"] = values.get("steps_per_episode", CrowdQConfig.steps_per_episode)
    return values


def _crowddqn(task, config, seeds, device):
    from agents.algorithms.crowddqn import crowddqn_for

    return crowddqn_for(task, config, list(seeds), device)


def _crowddqn_memory(config: Any, seeds: int, settings: dict | None) -> int:
    """float32 heads and Adam's two moments; the frames."""
    import agents.tasks
    from agents.core.convnets import conv_output_shape

    spec = agents.tasks.get("swingup-pixels", settings)
    channels, height, width = (int(v) for v in spec.observation_shape)
    try:
        c, rows, cols = conv_output_shape(height, width, config.conv)
    except ValueError:
        return 0  # refused where the network is built, with its own message
    head = mlp_parameters([c * rows * cols, *config.hidden, len(spec.action_values)])
    probes = 1
    for _, _, points in spec.grid.values():
        probes *= int(points)
    frames = (probes + seeds + int(config.batch_size)) * channels * height * width * 4
    return seeds * int(config.ensemble_size) * head * 4 * 3 + frames


def _ddpg(task, config, seeds, device):
    from agents.algorithms.ddpg import ddpg_for

    (seed,) = seeds
    return ddpg_for(task, config, seed, device)


def _ddpg_memory(config: Any, seeds: int, settings: dict | None) -> int:
    """The critics and Adam's moments; the replay and a batch (float32)."""
    import agents.tasks

    spec = agents.tasks.get("gym", settings)
    state, action = int(spec.state_dim), int(spec.action_dim)
    critics = mlp_parameters([state + action, *config.hidden, 1])
    capacity = min(int(config.replay_capacity),
                   int(config.total_steps) + int(spec.exploration_steps))
    replay = capacity * (2 * state + action + 2) * 4
    batch = int(config.batch_size) * (2 * state + action + 2
                                      + int(config.ensemble_size) * sum(config.hidden)) * 4
    return int(config.ensemble_size) * critics * 4 * 3 + replay + batch


def _specs() -> tuple[AlgorithmSpec, AlgorithmSpec, AlgorithmSpec]:
    from agents.algorithms.crowddqn import CrowdDQNConfig
    from agents.algorithms.crowdq import CrowdQConfig
    from agents.algorithms.ddpg import DDPGConfig
    from agents.algorithms.ddpg_config import PRESETS as DDPG_PRESETS

    crowdq = AlgorithmSpec(
        word="swingup", algorithm="crowdq", task="swingup", config=CrowdQConfig,
        learner=_crowdq, action_spaces=("discrete",),
        summary="the low-dimensional crowd Q-learner (SCG; all seeds of a size in lockstep)",
        flags=("scg_iterations", "scg_rule", "sampling", "epsilon", "steps_per_episode"),
        memory=_crowdq_memory, overrides=_crowdq_overrides,
        python="agents.core.driver.train_swingup")
    crowddqn = AlgorithmSpec(
        word="swingup-pixels", algorithm="crowddqn", task="swingup-pixels",
        config=CrowdDQNConfig, learner=_crowddqn, action_spaces=("discrete",),
        summary="the crowd DQN from two grey frames (shared convolutional trunk, Adam; "
        "decisions on a probe grid after every update, full weights every --checkpoint-every "
        "updates)",
        flags=("epsilon", "steps_per_episode", "batch_size", "adam_steps",
               "replays_per_episode", "learning_rate", "evaluation_every", "checkpoint_every",
               "record_q"),
        memory=_crowddqn_memory,
        smaller="a smaller --ensemble-size, --screen or --batch-size, or fewer seeds per group "
        "with --seeds-per-group",
        python="agents.core.driver.train_pixels")
    ddpg = AlgorithmSpec(
        word="ddpg", algorithm="ddpg", task="gym", config=DDPGConfig, learner=_ddpg,
        action_spaces=("box",),
        summary="DDPG with a crowd of critics on a gymnasium environment with Box actions "
        "(--env, default BipedalWalker-v3; one seed after another; the actor's action and "
        "every critic's Q on a probe set after every update, full weights every "
        "--checkpoint-every updates)",
        flags=("batch_size", "evaluation_every", "checkpoint_every", "schedule",
               "updates_per_episode", "actor_learning_rate", "critic_learning_rate",
               "critic_weight_decay", "tau", "gamma", "combine", "ou_sigma", "warmup_steps",
               "warmup_policy", "probe_size", "replay_capacity", "critic_action_layer", "noise",
               "noise_sigma", "policy_delay", "critic_warmup_updates"),
        lockstep=False, settings_over_defaults=False, memory=_ddpg_memory,
        smaller="a smaller --ensemble-size, --batch-size or --replay-capacity, or fewer --steps",
        threads=1,  # small matmuls and a Python environment: one thread is fastest
        python="agents.core.driver.train_ddpg", presets=DDPG_PRESETS)
    return crowdq, crowddqn, ddpg


CROWDQ, CROWDDQN, DDPG = (register_algorithm(spec) for spec in _specs())
