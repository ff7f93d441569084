"""The command-line options that more than one subcommand shares, each defined once.

:data:`TRAINING_OPTIONS` is every setting of a training run that ``volatility train`` takes as a
flag: ``train`` builds its parser from it, and the report rebuilds a run's ``train`` command
from the stored settings through it.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from volatility.errors import UsageError

__all__ = ["parse_seeds", "TrainingOption", "TRAINING_OPTIONS", "TRAIN_FLAGS",
           "add_training_options", "options_for", "parse_screen", "show_screen",
           "parse_kwargs", "show_kwargs", "finite_float"]


MAX_SEEDS = 100_000
"""The most seeds ``--seeds`` names (the paper trains 30 per ensemble size)."""
MAX_SEED = 2**63 - 1
"""The largest seed (it is stored as a 64-bit integer)."""


def parse_seeds(items: Sequence[str]) -> list[int]:
    """Seeds from ``["0-29"]``, ``["0,3,5"]`` or ``["1", "2"]``; raise UsageError if malformed
    (or more than :data:`MAX_SEEDS` seeds, or one above :data:`MAX_SEED`)."""
    seeds: list[int] = []
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            try:
                if "-" in part:
                    lo, hi = part.split("-", 1)
                    a, b = int(lo), int(hi)
                    if b < a:
                        raise ValueError
                else:
                    a = b = int(part)
            except ValueError:
                raise UsageError(f"--seeds: malformed seed {part!r}: give a list (0,1,2) or a "
                                 "range (0-29) of non-negative integers") from None
            if b > MAX_SEED:
                raise UsageError(f"--seeds {part}: a seed is at most 2**63 - 1 ({MAX_SEED})")
            if len(seeds) + b - a + 1 > MAX_SEEDS:
                raise UsageError(f"--seeds {part}: that is {len(seeds) + b - a + 1:,} seeds; "
                                 f"give at most {MAX_SEEDS:,}")
            seeds.extend(range(a, b + 1))
    if not seeds or min(seeds) < 0:
        raise UsageError("give at least one non-negative seed, e.g. --seeds 0-9")
    if len(set(seeds)) != len(seeds):
        raise UsageError("a seed is repeated in --seeds")
    return seeds


@dataclass(frozen=True)
class TrainingOption:
    """One setting of a run that ``volatility train`` sets by a flag."""

    flag: str
    setting: str
    """Its dotted name among a run's settings (``config`` keys; ``task.`` for the task's
    settings, run.json ``task.settings``)."""
    type: Any
    help: str
    choices: tuple[Any, ...] | None = None
    tasks: tuple[str, ...] = ("swingup", "swingup-pixels")
    """The tasks whose learners have the setting."""
    show: Any = None
    """The flag's text of a stored value (default ``str``), where they differ."""

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def parse_screen(text: str) -> dict[str, int]:
    """``84x84`` -> ``{"width": 84, "height": 84}`` (``--screen``)."""
    try:
        width, height = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"malformed screen {text!r}: give WIDTHxHEIGHT in "
                                         "pixels, e.g. 64x24 or 84x84") from None
    if width < 12 or height < 12:
        raise argparse.ArgumentTypeError(f"screen {text!r} is too small for the convolutions "
                                         "(at least 12x12)")
    return {"width": width, "height": height}


def output_path(text: str) -> str:
    """The argument type of every ``--out``: the text as given, refused when empty (``Path("")``
    is the working directory, which nobody means by it)."""
    if not str(text).strip():
        raise argparse.ArgumentTypeError(f"{text!r} is empty: name a folder or file (an "
                                         "empty name would mean the working directory)")
    return text


def show_screen(value: Any) -> str:
    """A stored screen (run.json ``task.settings.screen``, missing fields at their defaults, as
    the task reads it) as ``--screen`` reads it."""
    from agents.tasks.swingup.pixels import Screen

    screen = Screen.from_dict(value)
    return f"{screen.width}x{screen.height}"


LOW = ("swingup",)
PIXELS = ("swingup-pixels",)
DDPG = ("ddpg",)


def parse_kwargs(text: str) -> dict[str, Any]:
    """``'{"hardcore": true}'`` -> the environment's keyword arguments (``--env-kwargs``)."""
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"malformed --env-kwargs {text!r}: give a JSON object, "
                                         'e.g. \'{"hardcore": true}\'')
    return value


def show_kwargs(value: Any) -> str:
    """Stored environment keyword arguments as ``--env-kwargs`` reads them."""
    import json

    return json.dumps(value, sort_keys=True)

TRAINING_OPTIONS: tuple[TrainingOption, ...] = (
    TrainingOption("--scg-iterations", "scg_iterations", int,
                   "swingup: SCG iterations per replay (default: CrowdQConfig's)", tasks=LOW),
    TrainingOption("--scg-rule", "scg_rule", str, "swingup: SCG scale update (default nabney)",
                   ("nabney", "moller"), tasks=LOW),
    TrainingOption("--restitution", "task.restitution", float,
                   "wall restitution, 0..1 (default 0.5; 1 is elastic)"),
    TrainingOption("--physics-version", "task.version", int,
                   "simulator version: 1 (wall impacts only, as runs made before versions) or 2 "
                   "(exact resting contact on a wall; the default)", (1, 2)),
    TrainingOption("--sampling", "sampling", str,
                   "swingup: replay sampling (default transitions)",
                   ("transitions", "sequences"), tasks=LOW),
    TrainingOption("--epsilon", "epsilon", float, "exploration rate (0.1)"),
    TrainingOption("--steps-per-episode", "steps_per_episode", int,
                   "steps between replay rounds (default 1000)"),
    TrainingOption("--screen", "task.screen", parse_screen,
                   "swingup-pixels: frame size WIDTHxHEIGHT (default 64x24; the authors' "
                   "screen was 84x84)", tasks=PIXELS, show=show_screen),
    TrainingOption("--push-force", "task.force", float,
                   "swingup-pixels: push force in N (default 0.2, the authors' pixel "
                   "variant; the low-dimensional task uses 0.15)", tasks=PIXELS),
    TrainingOption("--batch-size", "batch_size", int,
                   "swingup-pixels, ddpg: transitions each member samples per replay (pixels) or "
                   "each critic and the actor per update (ddpg); default 128", tasks=PIXELS + DDPG),
    TrainingOption("--adam-steps", "adam_steps", int,
                   "swingup-pixels: Adam updates per replay (default 20)", tasks=PIXELS),
    TrainingOption("--replays-per-episode", "replays_per_episode", int,
                   "swingup-pixels: replays after each episode (default 5)", tasks=PIXELS),
    TrainingOption("--learning-rate", "learning_rate", float,
                   "swingup-pixels: Adam's step size (default 1e-3)", tasks=PIXELS),
    TrainingOption("--evaluation-every", "evaluation_every", int,
                   "swingup-pixels, ddpg: episodes between evaluations (default 5)",
                   tasks=PIXELS + DDPG),
    TrainingOption("--checkpoint-every", "checkpoint_every", int,
                   "swingup-pixels, ddpg: keep the full weights every this many updates "
                   "(default 1000; the decision records are kept after every update)",
                   tasks=PIXELS + DDPG),
    TrainingOption("--env", "task.env_id", str,
                   "ddpg: the gymnasium id of an environment with Box observations and Box "
                   "actions (default BipedalWalker-v3)", tasks=DDPG),
    TrainingOption("--env-kwargs", "task.kwargs", parse_kwargs,
                   "ddpg: the environment's keyword arguments as JSON, e.g. "
                   "'{\"hardcore\": true}'", tasks=DDPG, show=show_kwargs),
    TrainingOption("--evaluation-steps", "task.evaluation_steps", int,
                   "ddpg: steps of an evaluation episode (default: 2000 for BipedalWalker, the "
                   "paper's; other environments their own time limit)",
                   tasks=DDPG),
    TrainingOption("--exploration-cap", "task.exploration_cap", int,
                   "ddpg: steps after which an exploration episode is cut (default 1600, "
                   "the authors')", tasks=DDPG),
    TrainingOption("--schedule", "schedule", str,
                   "ddpg: episode (--updates-per-episode updates after each episode, the "
                   "authors'; the default) or step (one update per step, Lillicrap's)",
                   ("episode", "step"), tasks=DDPG),
    TrainingOption("--updates-per-episode", "updates_per_episode", int,
                   "ddpg: optimiser updates after each episode (default 100)", tasks=DDPG),
    TrainingOption("--actor-learning-rate", "actor_learning_rate", float,
                   "ddpg: the actor's Adam step size (default 1e-3, the authors'; Lillicrap "
                   "1e-4)", tasks=DDPG),
    TrainingOption("--critic-learning-rate", "critic_learning_rate", float,
                   "ddpg: the critics' Adam step size (default 1e-3)", tasks=DDPG),
    TrainingOption("--critic-weight-decay", "critic_weight_decay", float,
                   "ddpg: L2 penalty on the critics' weights (default 1e-2, Lillicrap's)",
                   tasks=DDPG),
    TrainingOption("--tau", "tau", float, "ddpg: Polyak rate of the targets (default 1e-3)",
                   tasks=DDPG),
    TrainingOption("--gamma", "gamma", float, "ddpg: discount factor (default 0.99)",
                   tasks=DDPG),
    TrainingOption("--combine", "combine", str,
                   "ddpg: how the actor combines the critics' Q (default mean, the authors')",
                   ("mean", "median"), tasks=DDPG),
    TrainingOption("--ou-sigma", "ou_sigma", float,
                   "ddpg: Ornstein-Uhlenbeck noise scale (default 0.2; theta 0.15)", tasks=DDPG),
    TrainingOption("--warmup-steps", "warmup_steps", int,
                   "ddpg: steps of the initial actor before the first update; the probe states "
                   "are drawn from them (default 2000)", tasks=DDPG),
    TrainingOption("--warmup-policy", "warmup_policy", str,
                   "ddpg: the warm-up's actions: actor (the initial actor with the noise, the "
                   "default) or uniform (random over the bounds)", ("actor", "uniform"),
                   tasks=DDPG),
    TrainingOption("--probe-size", "probe_size", int,
                   "ddpg: probe states of the decision records (default 128)", tasks=DDPG),
    TrainingOption("--replay-capacity", "replay_capacity", int,
                   "ddpg: transitions the replay holds (default 1e6)", tasks=DDPG),
)
"""In the order ``volatility train --help`` lists them (besides ``--ensemble-size`` and
``--steps``)."""

TRAIN_FLAGS = {o.setting: o.flag for o in TRAINING_OPTIONS if "swingup" in o.tasks}
"""Setting name -> flag, of the low-dimensional task (:func:`options_for` gives any task's)."""


def options_for(task: str) -> dict[str, TrainingOption]:
    """Setting name -> option, of the options ``volatility train TASK`` takes."""
    return {o.setting: o for o in TRAINING_OPTIONS if task in o.tasks}


def finite_float(text: str) -> float:
    """A float flag's value, refused unless finite (``inf`` and ``nan`` train nothing)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number: give a finite "
                                         "value, e.g. 1e-3")
    return value


def add_training_options(parser: argparse.ArgumentParser) -> None:
    """Add every :data:`TRAINING_OPTIONS` flag to ``parser`` (default ``None``: not given; a
    float flag must be finite)."""
    for option in TRAINING_OPTIONS:
        kind = finite_float if option.type is float else option.type
        parser.add_argument(option.flag, type=kind, default=None, help=option.help,
                            choices=list(option.choices) if option.choices else None)
