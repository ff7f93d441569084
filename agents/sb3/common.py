"""The constants and checks of :mod:`agents.sb3`: what can be recorded, run names, JSON
values, chunk sizes and derived seeds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

AUTO_MAX_PARAMETERS = 20_000
"""``weights="auto"`` keeps the weights of every gradient step while the recorded networks
have at most this many parameters (80 kB a row as float32; 10 000 gradient steps: 800 MB before
compression), else decision records and the weights every ``checkpoint_every`` steps."""
CHECKPOINT_EVERY = 1000
"""Gradient steps between full weights where decision records are kept (and at every flush)."""
PROBE_POINTS = 32
"""Points per axis of a DQN's probe grid (32 x 32 = 1024 states), which is then the run's
default analysis grid."""
PROBE_SIZE = 128
"""States of an actor-critic's probe set, drawn from those visited before the first update."""
CHUNK_BYTES = 4 << 20
"""The size a chunk of the stores aims at (the largest array's rows in 4 MiB: 256 rows of the
64-64 CartPole network, 4 of TD3's 400-300 critics): zarr's cost is mostly per chunk."""
FLUSH_EVERY = 10_000
"""Training steps between flushes (at most)."""
FLUSH_BYTES = 16 << 20
"""A flush is also made once about this many bytes of weights are buffered (with the weights
of every gradient step: after a whole number of chunks, 768 gradient steps of the 64-64
CartPole network): it bounds the memory, and keeps the writer's buffers below the size glibc
serves by ``mmap``, whose fresh pages cost a page fault each (on a virtual machine, 10k faults
were 0.5 s a flush)."""
EVALUATION_EVERY = 5_000
"""Training steps between evaluations (the swing-up: :data:`SWINGUP_EVALUATION_EVERY`)."""
SWINGUP_EVALUATION_EVERY = 1000
"""The house swing-up learner evaluates after every 1000-step episode."""
SEED_SALT = 13
"""Keys the recorder's own random streams (the probe draw, the evaluation seeds)."""
ALGORITHMS = ("dqn", "td3", "sac", "ddpg")
"""The SB3 algorithms recorded (run.json ``algorithm``: ``sb3-<name>``)."""
INSTALL = 'pip install -e ".[sb3]"'
SWINGUP_IDS = ("CartPoleSwingUp-v0", "agents:CartPoleSwingUp-v0")
ACTIVATIONS = {"ReLU": "relu", "Tanh": "tanh"}


class SB3RecordError(ValueError):
    """The model or its environment cannot be recorded (a one-line message naming the problem
    and the fix)."""


# --- what can be recorded ---------------------------------------------------------------------


def algorithm_of(model: Any) -> str:
    """``"dqn"``, ``"td3"``, ``"sac"`` or ``"ddpg"`` for an SB3 model; SB3RecordError for
    another algorithm."""
    from stable_baselines3 import DDPG, DQN, SAC, TD3

    for cls, name in ((DQN, "dqn"), (DDPG, "ddpg"), (TD3, "td3"), (SAC, "sac")):
        if isinstance(model, cls):
            return name
    raise SB3RecordError(f"RecordRun records DQN, TD3, SAC and DDPG models; got "
                         f"{type(model).__name__}: train one of those")


def check_spaces(algorithm: str, observation_space: Any, action_space: Any,
                 env_id: str = "the environment") -> None:
    """SB3RecordError (one line) unless ``algorithm`` (``dqn``, ``td3``, ``sac``, ``ddpg``)
    can be recorded on these gymnasium spaces: a 1-D Box observation of at least two variables
    (the analysis maps two of them), Discrete actions for DQN and 1-D Box actions with finite
    bounds for the actor-critics."""
    from gymnasium import spaces

    if algorithm not in ALGORITHMS:
        raise SB3RecordError(f"unknown algorithm {algorithm!r}; RecordRun records "
                             f"{', '.join(ALGORITHMS)}")
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise SB3RecordError(f"{env_id} observes {observation_space}; RecordRun needs a 1-D "
                             "Box observation (a vector of numbers): wrap the environment so "
                             "that it observes one (e.g. gymnasium's FlattenObservation)")
    if observation_space.shape[0] < 2:
        raise SB3RecordError(f"{env_id} observes a single number; the analysis maps decisions "
                             "over two observation variables, so RecordRun needs at least two")
    if algorithm == "dqn":
        if not isinstance(action_space, spaces.Discrete):
            raise SB3RecordError(f"{env_id} has {type(action_space).__name__} actions; the DQN "
                                 "recorder needs Discrete actions: record TD3, SAC or DDPG on "
                                 "continuous (Box) actions")
        if int(action_space.n) > 127:
            raise SB3RecordError(f"{env_id} has {int(action_space.n)} actions; a run keeps an "
                                 "action index in an int8, so at most 127")
        return
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
        raise SB3RecordError(f"{env_id} has {type(action_space).__name__} actions; the "
                             f"{algorithm.upper()} recorder needs 1-D Box actions: record DQN "
                             "on Discrete actions")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise SB3RecordError(f"{env_id}'s actions {action_space} need finite bounds (the "
                             "actor's tanh spans them)")



def run_name(task_slug: str, algorithm: str, members: int, seed: int) -> str:
    """The default run name: ``<task>-sb3-<algorithm>-e<members>-s<seed>``, e.g.
    ``cartpole-v1-sb3-dqn-e1-s0``, ``swingup-sb3-dqn-e1-s3``, ``pendulum-v1-sb3-td3-e2-s0``."""
    return f"{task_slug}-sb3-{algorithm}-e{members}-s{seed}"


def jsonable(value: Any) -> Any:
    """``value`` as JSON can hold it: numbers, strings, lists and dicts as they are; classes
    and functions by their qualified name; anything else by its ``repr``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else repr(float(value))
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, type) or callable(value):
        name = getattr(value, "__qualname__", None) or type(value).__qualname__
        return f"{getattr(value, '__module__', '')}.{name}".lstrip(".")
    return repr(value)


HYPERPARAMETERS = ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau",
                    "gamma", "gradient_steps", "target_update_interval", "exploration_fraction",
                    "exploration_initial_eps", "exploration_final_eps", "max_grad_norm",
                    "policy_delay", "target_policy_noise", "target_noise_clip", "ent_coef",
                    "target_entropy", "use_sde", "n_steps", "optimize_memory_usage")


def chunk_rows(specs: dict[str, Any]) -> int:
    """Rows per zarr chunk: about :data:`CHUNK_BYTES` of the largest array (at most 1000
    rows, at least 1), so a flush writes few chunk files."""
    largest = max(int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize for s in specs.values())
    return int(max(1, min(1000, CHUNK_BYTES // max(largest, 1))))


def derived_seed(*keys: int) -> int:
    """A 32-bit seed from ``keys`` (numpy's SeedSequence)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])
