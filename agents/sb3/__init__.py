"""Record a Stable-Baselines3 training in the run format, so ``volatility`` can analyse it.

:class:`RecordRun` is an SB3 callback (``stable_baselines3`` is imported only when it is first
asked for: ``pip install -e ".[sb3]"``). Given to ``learn``, it writes one run directory in run
format 2 (``docs/run-format.md``; ``docs/sb3.md`` is the user's page)::

    from stable_baselines3 import DQN
    from agents.sb3 import RecordRun

    model = DQN("MlpPolicy", "CartPole-v1", seed=0)
    model.learn(20_000, callback=RecordRun("runs/sb3"))
    # runs/sb3/cartpole-v1-sb3-dqn-e1-s0/ ; then: volatility analyze runs/sb3 --window all

What it records, for any gymnasium environment with a 1-D Box observation, trained with one
environment (``n_envs == 1``) and without ``VecNormalize``:

* **DQN** (Discrete actions): the ``q_net`` (SB3's ``QNetwork``: Flatten -> Linear/ReLU ... ->
  Linear) as decision model kind ``mlp`` (activation ``relu`` or ``tanh``, the state alone in,
  one Q per action out). With ``weights="every"`` its weights after *every* gradient step;
  with ``weights="probe"`` each gradient step's greedy action (and, with ``record_q``, its
  Q-values as float16) on a probe grid of states, and the full weights every
  ``checkpoint_every`` gradient steps and at every flush. ``weights="auto"`` (the default) is
  ``every`` while the network has at most :data:`AUTO_MAX_PARAMETERS` parameters (SB3's default
  64-64 network on CartPole-v1: 4 610), else ``probe``.
* **TD3, SAC, DDPG** (Box actions): the actor and every critic as decision model kind
  ``actor-critics``; after every gradient step the actor's deterministic action and each critic's
  ``Q_i(s, pi(s))`` on a probe set of ``probe_size`` states visited before the first update,
  and the full weights every ``checkpoint_every`` gradient steps and at every flush (every step
  with ``weights="every"``, or ``"auto"`` and at most :data:`AUTO_MAX_PARAMETERS` parameters).

Gradient steps are detected exactly: an optimizer step hook on the DQN's optimizer (the
``q_net`` is recorded right after each ``step()``), on the critics' optimizer for the
actor-critics (their record of gradient step ``k`` is taken when step ``k + 1`` starts or the
``train`` call returns, so the actor's and the targets' updates of step ``k`` are in it); the
count is checked against SB3's ``_n_updates`` after every ``train`` call. Update 0 holds the
initial weights. Every transition is kept (``replay.zarr``, with ``terminated``), one training
record per episode and one evaluation every ``evaluation_every`` training steps: the
deterministic policy for ``evaluation_steps`` steps on a fresh environment reset with a seed
derived from the run's seed (stored as ``env_seed``); ``solved`` when the return reaches the
environment's ``spec.reward_threshold`` or ``solved_threshold``. The weights of every
evaluated update are kept (with ``weights="probe"``, an evaluation between two kept
checkpoints flushes, and the format keeps the last update before a flush), so every evaluation
can be rolled out again (``volatility movie --evaluation I``). On the swing-up
(``agents:CartPoleSwingUp-v0``) the task is :class:`~agents.tasks.swingup.SwingUpTask` and the
evaluation is the house's: the greedy policy for 2000 steps from the pole hanging down, every
1000 training steps, solved at 1800.

The run is created when the first gradient step starts (the probe set and, for an environment
without a known grid, the default grid come from the states visited by then) and flushed every
``flush_every`` training steps (or once :data:`FLUSH_BYTES` of weights are buffered) and at the
end, through the run store's crash-safe flushes (:class:`agents.core.store.RunGroupWriter`,
what :class:`~agents.core.store.RunWriter` uses): a process killed at any moment leaves the run
readable up to its last flush. A flush runs in a thread of its own while training goes on (the
next one waits for it; the last one, at the end of ``learn``, is waited for), so a free core
takes the compression. The run directory is locked from the start of ``learn`` to its end.
The recording draws no random numbers from the training's generators, so a run trains the same
with and without it.

With ``live=True`` the decision changes on the probe states are written to SB3's logger after
every gradient step (``decisions/churn``, ``decisions/churn_mean``,
``decisions/change_fraction``, ``decisions/update``, and for box actions
``decisions/saturated_fraction``; :mod:`agents.sb3.live`), so TensorBoard
shows them while training runs.
"""

from __future__ import annotations

from typing import Any

from agents.sb3.common import (
    ALGORITHMS,
    AUTO_MAX_PARAMETERS,
    CHECKPOINT_EVERY,
    EVALUATION_EVERY,
    FLUSH_EVERY,
    INSTALL,
    PROBE_POINTS,
    PROBE_SIZE,
    SWINGUP_EVALUATION_EVERY,
    SB3RecordError,
    algorithm_of,
    check_spaces,
    run_name,
)

__all__ = ["RecordRun", "SB3RecordError", "check_spaces", "algorithm_of", "run_name",  # noqa: F822
           "AUTO_MAX_PARAMETERS", "CHECKPOINT_EVERY", "PROBE_POINTS", "PROBE_SIZE",
           "FLUSH_EVERY", "EVALUATION_EVERY", "SWINGUP_EVALUATION_EVERY", "ALGORITHMS",
           "INSTALL"]


_CLASS: type | None = None

_DOC = """A Stable-Baselines3 callback that records the training as a run (run format 2).

    ``RecordRun(out="runs/sb3", *, name=None, weights="auto", probe=None, probe_points=32,
    probe_size=128, record_q=False, checkpoint_every=1000, evaluation_every=None,
    evaluation_steps=None, solved_threshold=None, flush_every=10_000, seed=None, force=False,
    live=False, verbose=0)``

    Args:
        out: the folder of runs; the run is ``out/<name>``.
        name: the run directory's name (default :func:`run_name`, e.g.
            ``cartpole-v1-sb3-dqn-e1-s0``).
        weights: ``"every"`` (the weights after every gradient step), ``"probe"`` (decision
            records after every step, the weights every ``checkpoint_every`` steps and at each
            flush) or ``"auto"`` (``every`` up to :data:`AUTO_MAX_PARAMETERS` parameters).
        probe: probe states ``[P, observation size]`` for the decision records (default: a DQN's
            default grid at ``probe_points`` per axis; an actor-critic's ``probe_size`` states
            visited before the first gradient step).
        record_q: DQN decision records keep every action's Q (float16) beside the greedy one.
        checkpoint_every: gradient steps between full weights where records are kept (and
            the weights of every evaluated update).
        evaluation_every: training steps between evaluations (default 5000; the swing-up's
            1000; 0: none).
        evaluation_steps: steps of one evaluation (default the environment's time limit; the
            swing-up's 2000).
        solved_threshold: the return that counts as solved (default the environment's
            ``spec.reward_threshold``; the swing-up's 1800).
        flush_every: training steps between crash-safe flushes (at most: a flush is also made
            once 16 MB of weights are buffered, :data:`FLUSH_BYTES`).
        seed: the run's seed (default the model's, else 0).
        force: replace a run already at the path.
        live: write the decision-change fraction and churn on the probe states to SB3's logger
            after every gradient step (TensorBoard with ``tensorboard_log``; the keys
            ``decisions/...`` of :mod:`agents.sb3.live`), the numbers ``volatility analyze``
            computes on the same probe states. A DQN recorded with ``weights="every"`` and no
            ``probe`` gets a probe grid of ``probe_points`` per axis for it (not stored).

    See the module :mod:`agents.sb3` for what is recorded and ``docs/sb3.md``.
    """


def _record_run_class() -> type:
    global _CLASS
    if _CLASS is None:
        try:
            from stable_baselines3.common.callbacks import BaseCallback
        except ImportError:
            raise ImportError(f"agents.sb3.RecordRun needs stable-baselines3: {INSTALL}") from None

        from agents.sb3.recorder import Recording

        class RecordRun(Recording, BaseCallback):
            __doc__ = _DOC

        RecordRun.__module__ = __name__
        RecordRun.__qualname__ = "RecordRun"
        _CLASS = RecordRun
    return _CLASS


def __getattr__(name: str) -> Any:
    if name == "RecordRun":
        return _record_run_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
