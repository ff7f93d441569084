"""The crowd DDPG's settings (:class:`DDPGConfig`) and its named presets (:data:`PRESETS`).

The dataclass defaults are settings that learn (the preset ``warm``): rl-baselines3-zoo's TD3
settings as far as a crowd DDPG takes them, the action at the critics' input, and the critics
trained alone for their first 1000 updates. The paper's settings (the authors' crowd settings
where they give one, ``REFERENCE.md``, else Lillicrap et al. 2016, the defaults before issue 25)
are the preset ``paper``, which ``benchmarks/reproduce_biped.sh`` trains with; its measurement
against the defaults is ``docs/reproduction.md``, "Presets". A field given besides a preset wins
(:meth:`DDPGConfig.preset`). A stored config (run.json) that lacks a field reads it as the
paper's value: the runs written before a field existed trained that way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from agents.core.configs import config_from_dict, config_to_dict
from agents.core.critics import PAPER_HIDDEN
from agents.core.divergence import check_finite_fields

__all__ = ["DDPGConfig", "PAPER", "PRESETS", "SCHEDULES", "COMBINES", "WARMUP_POLICIES", "NOISES"]

SCHEDULES, WARMUP_POLICIES, COMBINES = ("episode", "step"), ("uniform", "actor"), ("mean", "median")
NOISES = ("ou", "gaussian")


@dataclass(frozen=True)
class DDPGConfig:
    """Every hyper-parameter of the crowd DDPG (the environment and episode lengths are the
    task's settings). Defaults: settings that learn (the preset ``warm``); the paper's are the
    preset ``paper`` (:data:`PAPER`, each field's docstring names its value)."""

    ensemble_size: int = 10
    """N_e: critics (1 = plain DDPG)."""
    total_steps: int = 1_000_000
    """Training steps of a run; training stops at the end of the first episode that reaches it."""
    schedule: Literal["episode", "step"] = "step"
    """``step``: one update after every step (Lillicrap's, the zoo's); ``episode``:
    ``updates_per_episode`` updates after each episode (the authors', the paper preset's)."""
    updates_per_episode: int = 100
    """Optimiser updates after each episode (the ``episode`` schedule)."""
    batch_size: int = 256
    """Transitions each critic (and the actor) samples per update (the zoo's; the authors' 128,
    Lillicrap 64)."""
    actor_learning_rate: float = 1e-3
    """Adam's step size for the actor (the authors'; Lillicrap 1e-4)."""
    critic_learning_rate: float = 1e-3
    """Adam's step size for the critics."""
    critic_weight_decay: float = 0.0
    """L2 penalty on the critics' weights, added to their gradients (paper: 1e-2, Lillicrap's)."""
    gamma: float = 0.98
    """Discount factor (the zoo's; paper 0.99)."""
    tau: float = 0.005
    """Polyak rate of the target networks (the zoo's; paper 1e-3)."""
    hidden: tuple[int, int] = PAPER_HIDDEN
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck exploration noise (in units of half the action range), reset every
    episode."""
    replay_capacity: int = 200_000
    """Transitions the replay holds, the oldest overwritten (the zoo's; paper 1 000 000)."""
    combine: Literal["mean", "median"] = "mean"
    """How the actor combines the critics: ``mean`` (the authors') or ``median``."""
    warmup_steps: int = 10_000
    """Steps (whole episodes) before the first update (the zoo's ``learning_starts``; paper
    2000)."""
    warmup_policy: Literal["actor", "uniform"] = "uniform"
    """How the warm-up acts: ``uniform`` (uniformly random actions over the bounds, as SB3's
    ``learning_starts`` and TD3's start steps) or ``actor`` (the initial actor with the noise,
    as the authors' first episodes act: the paper preset)."""
    probe_size: int = 128
    """Probe states (drawn from the warm-up's) on which every update's decisions are recorded."""
    evaluation_every: int = 5
    """Evaluate the deterministic actor after every this many episodes."""
    solved_threshold: float = 300.0
    checkpoint_every: int = 1000
    """Keep the full weights every this many updates (decision records after every one)."""
    critic_action_layer: int = 0
    """Where the action enters a critic: 0, beside the state at its input (SB3's and TD3's);
    1, the input of its second layer (Lillicrap's, the paper preset's)."""
    noise: Literal["ou", "gaussian"] = "gaussian"
    """The exploration noise: ``gaussian`` (independent normals of ``noise_sigma`` every step,
    TD3's) or ``ou`` (Ornstein-Uhlenbeck, ``ou_theta``/``ou_sigma``, Lillicrap's, the paper
    preset's)."""
    noise_sigma: float = 0.1
    """The standard deviation of the ``gaussian`` noise, in units of half the action range."""
    policy_delay: int = 2
    """The actor and every target network step at every ``policy_delay``-th update only (the
    critics at every one): 2, TD3's; 1, Lillicrap's (the paper preset's)."""
    critic_warmup_updates: int = 1000
    """Updates of the critics alone before the actor's first step, the targets still moving
    (paper 0): the actor's first steps then follow critics that have learnt something."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # inf and nan are refused as settings
        checks = [
            (self.ensemble_size >= 1, "ensemble_size must be >= 1"),
            (self.total_steps >= 1, "total_steps must be >= 1"),
            (self.schedule in SCHEDULES, f"schedule must be one of {', '.join(SCHEDULES)}"),
            (self.warmup_policy in WARMUP_POLICIES,
             f"warmup_policy must be one of {', '.join(WARMUP_POLICIES)}"),
            (self.updates_per_episode >= 0, "updates_per_episode must be >= 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.actor_learning_rate > 0 and self.critic_learning_rate > 0,
             "learning rates must be > 0"),
            (self.critic_weight_decay >= 0, "critic_weight_decay must be >= 0"),
            (0.0 <= self.gamma < 1.0, "gamma must lie in [0, 1)"),
            (0.0 < self.tau <= 1.0, "tau must lie in (0, 1]"),
            (len(self.hidden) == 2 and min(self.hidden) >= 1, "hidden needs two positive sizes"),
            (self.ou_theta >= 0 and self.ou_sigma >= 0, "ou_theta and ou_sigma must be >= 0"),
            (self.replay_capacity >= 1, "replay_capacity must be >= 1"),
            (self.combine in COMBINES, f"combine must be one of {', '.join(COMBINES)}"),
            (self.probe_size >= 1, "probe_size must be >= 1"),
            (self.total_steps > self.warmup_steps,
             f"total_steps ({self.total_steps}, --steps) must exceed warmup_steps "
             f"({self.warmup_steps}, --warmup-steps: the steps before the first update): train "
             "longer or give a shorter warm-up"),
            (self.warmup_steps >= self.probe_size,
             "warmup_steps must be >= probe_size (the probe states are drawn from the warm-up)"),
            (self.evaluation_every >= 1, "evaluation_every must be >= 1"),
            (self.checkpoint_every >= 1, "checkpoint_every must be >= 1"),
            (self.critic_action_layer in (0, 1), "critic_action_layer must be 0 or 1"),
            (self.noise in NOISES, f"noise must be one of {', '.join(NOISES)}"),
            (self.noise_sigma >= 0, "noise_sigma must be >= 0"),
            (self.policy_delay >= 1, "policy_delay must be >= 1"),
            (self.critic_warmup_updates >= 0, "critic_warmup_updates must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @property
    def steps_per_episode(self) -> int:
        """Steps of a full exploration episode (what a progress display steps by)."""
        return 1

    def extendable(self) -> bool:
        """A complete run can always train on exactly: it stops at an episode's end, and
        evaluations are on the episode schedule only."""
        return True

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dictionary (``from_dict`` inverts it)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DDPGConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``. A field ``values``
        lacks reads as the paper's (:data:`PAPER`): a run written before the field existed
        trained with that value."""
        return config_from_dict(cls, {**PAPER, **values}, ("hidden",))

    @classmethod
    def preset(cls, name: str, **fields: Any) -> DDPGConfig:
        """The settings of preset ``name`` (:data:`PRESETS`), ``fields`` over them; a
        ``ValueError`` naming the presets for another name."""
        if name not in PRESETS:
            raise ValueError(f"unknown DDPG preset {name!r}; the presets are "
                             f"{', '.join(sorted(PRESETS))}")
        return cls(**{**PRESETS[name], **fields})


PAPER: dict[str, Any] = {
    "schedule": "episode", "batch_size": 128, "critic_weight_decay": 1e-2, "gamma": 0.99,
    "tau": 1e-3, "replay_capacity": 1_000_000, "warmup_steps": 2000, "warmup_policy": "actor",
    "critic_action_layer": 1, "noise": "ou", "policy_delay": 1, "critic_warmup_updates": 0}
"""The paper's value of every field whose default differs from it: the authors' crowd settings
where they give one (REFERENCE.md), else Lillicrap et al. (2016); the defaults before issue 25,
and the values a stored config without the field is read with (:meth:`DDPGConfig.from_dict`)."""

PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "zoo": {"critic_warmup_updates": 0},
    "warm": {},
}
"""Named settings over the dataclass defaults: ``paper``, the paper's (:data:`PAPER`; the
defaults before issue 25, bit for bit); ``zoo``, rl-baselines3-zoo's TD3 settings for
BipedalWalker-v3, LunarLanderContinuous-v3 and Pendulum-v1 as far as they fit a crowd DDPG
(one update per step, batch 256, Adam at 1e-3 for both, no weight decay, gamma 0.98, tau 0.005,
Gaussian noise 0.1, 10 000 uniform warm-up steps, a replay of 200 000, the action at the
critics' input, the actor and targets every second update), the actor training from the first
update; ``warm``, the defaults: ``zoo`` with the critics trained alone for their first 1000
updates, so that the actor's first steps follow critics that have learnt something (on
BipedalWalker the ``zoo`` actor saturates within 50 updates and comes back after about 1000; the
``paper`` actor saturates and stays; the ``warm`` one does neither: ``docs/reproduction.md``)."""
