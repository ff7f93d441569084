"""The crowd DDPG's settings (:class:`DDPGConfig`) and its named presets (:data:`PRESETS`).

The dataclass defaults are the paper's: the authors' crowd settings where they give one
(``REFERENCE.md``), else Lillicrap et al. (2016); the preset ``paper`` is exactly them (the
settings ``benchmarks/reproduce_biped.sh`` trains with). Other presets change some fields; a
field given besides a preset wins (:meth:`DDPGConfig.preset`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from agents.core.configs import config_from_dict, config_to_dict
from agents.core.critics import PAPER_HIDDEN
from agents.core.divergence import check_finite_fields

__all__ = ["DDPGConfig", "PRESETS", "SCHEDULES", "COMBINES", "WARMUP_POLICIES", "NOISES"]

SCHEDULES, WARMUP_POLICIES, COMBINES = ("episode", "step"), ("uniform", "actor"), ("mean", "median")
NOISES = ("ou", "gaussian")


@dataclass(frozen=True)
class DDPGConfig:
    """Every hyper-parameter of the crowd DDPG (the environment and episode lengths are the
    task's settings). Defaults: the authors' crowd settings where they give one (REFERENCE.md),
    else Lillicrap et al. (2016)."""

    ensemble_size: int = 10
    """N_e: critics (1 = plain DDPG)."""
    total_steps: int = 1_000_000
    """Training steps of a run; training stops at the end of the first episode that reaches it."""
    schedule: Literal["episode", "step"] = "episode"
    """``episode``: ``updates_per_episode`` updates after each episode (the authors');
    ``step``: one update after every step (Lillicrap's)."""
    updates_per_episode: int = 100
    """Optimiser updates after each episode (the ``episode`` schedule)."""
    batch_size: int = 128
    """Transitions each critic (and the actor) samples per update (the authors'; Lillicrap 64)."""
    actor_learning_rate: float = 1e-3
    """Adam's step size for the actor (the authors'; Lillicrap 1e-4)."""
    critic_learning_rate: float = 1e-3
    """Adam's step size for the critics."""
    critic_weight_decay: float = 1e-2
    """L2 penalty on the critics' weights (Lillicrap's), added to their gradients."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 1e-3
    """Polyak rate of the target networks."""
    hidden: tuple[int, int] = PAPER_HIDDEN
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck exploration noise (in units of half the action range), reset every
    episode."""
    replay_capacity: int = 1_000_000
    """Transitions the replay holds (the oldest are overwritten)."""
    combine: Literal["mean", "median"] = "mean"
    """How the actor combines the critics: ``mean`` (the authors') or ``median``."""
    warmup_steps: int = 2000
    """Steps (whole episodes) before the first update."""
    warmup_policy: Literal["actor", "uniform"] = "actor"
    """How the warm-up acts: ``actor`` (the initial actor with the noise, as the authors' first
    episodes act) or ``uniform`` (uniformly random actions over the bounds, as SB3's
    ``learning_starts`` and TD3's start steps)."""
    probe_size: int = 128
    """Probe states (drawn from the warm-up's) on which every update's decisions are recorded."""
    evaluation_every: int = 5
    """Evaluate the deterministic actor after every this many episodes."""
    solved_threshold: float = 300.0
    checkpoint_every: int = 1000
    """Keep the full weights every this many updates (decision records after every one)."""
    critic_action_layer: int = 1
    """Where the action enters a critic: 1, the input of its second layer (Lillicrap's); 0,
    beside the state at its input (SB3's and TD3's)."""
    noise: Literal["ou", "gaussian"] = "ou"
    """The exploration noise: ``ou`` (Ornstein-Uhlenbeck, ``ou_theta``/``ou_sigma``,
    Lillicrap's) or ``gaussian`` (independent normals of ``noise_sigma`` every step)."""
    noise_sigma: float = 0.1
    """The standard deviation of the ``gaussian`` noise, in units of half the action range."""
    policy_delay: int = 1
    """The actor and every target network step at every ``policy_delay``-th update only (the
    critics at every one): 1, Lillicrap's; 2, TD3's."""
    critic_warmup_updates: int = 0
    """Updates of the critics alone before the actor's first step (the targets still move)."""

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
            (self.total_steps > self.warmup_steps, "total_steps must exceed warmup_steps"),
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
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``."""
        return config_from_dict(cls, values, ("hidden",))

    @classmethod
    def preset(cls, name: str, **fields: Any) -> DDPGConfig:
        """The settings of preset ``name`` (:data:`PRESETS`), ``fields`` over them; a
        ``ValueError`` naming the presets for another name."""
        if name not in PRESETS:
            raise ValueError(f"unknown DDPG preset {name!r}; the presets are "
                             f"{', '.join(sorted(PRESETS))}")
        return cls(**{**PRESETS[name], **fields})


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "zoo": {"schedule": "step", "batch_size": 256, "actor_learning_rate": 1e-3,
            "critic_learning_rate": 1e-3, "critic_weight_decay": 0.0, "gamma": 0.98,
            "tau": 0.005, "noise": "gaussian", "noise_sigma": 0.1, "warmup_steps": 10_000,
            "warmup_policy": "uniform", "replay_capacity": 200_000, "critic_action_layer": 0,
            "policy_delay": 2},
}
PRESETS["warm"] = {**PRESETS["zoo"], "critic_warmup_updates": 1000}
"""Named settings over the dataclass defaults: ``paper``, the paper's (the defaults
themselves); ``zoo``, rl-baselines3-zoo's TD3 settings for BipedalWalker-v3 and
Pendulum-v1 as far as they fit a crowd DDPG (one update per step, batch 256, Adam at 1e-3 for
both, no weight decay, gamma 0.98, tau 0.005, Gaussian noise 0.1, 10 000 uniform warm-up
steps, a replay of 200 000, the action at the critics' input, the actor and targets every second
update); ``warm``, ``zoo`` with the critics trained alone for their first 1000 updates, so
that the actor's first steps follow critics that have learnt something (on BipedalWalker the
``zoo`` actor saturates within 50 updates and comes back after about 1000; the ``paper`` actor
saturates and stays; the ``warm`` one did neither: ``docs/reproduction.md``), the candidate
for a default that learns."""
