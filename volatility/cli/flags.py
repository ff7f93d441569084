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
           "add_training_options", "options_for", "parse_screen", "show_screen"]


def parse_seeds(items: Sequence[str]) -> list[int]:
    """Seeds from ``["0-29"]``, ``["0,3,5"]`` or ``["1", "2"]``; raise UsageError if malformed."""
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
                    seeds.extend(range(a, b + 1))
                else:
                    seeds.append(int(part))
            except ValueError:
                raise UsageError(f"malformed seed {part!r}: give a list (0,1,2) or a range "
                                 "(0-29) of non-negative integers") from None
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


def show_screen(value: Any) -> str:
    """A stored screen (run.json ``task.settings.screen``) as ``--screen`` reads it."""
    return f"{value['width']}x{value['height']}"


LOW = ("swingup",)
PIXELS = ("swingup-pixels",)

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
                   "swingup-pixels: transitions each member samples per replay (default 128)",
                   tasks=PIXELS),
    TrainingOption("--adam-steps", "adam_steps", int,
                   "swingup-pixels: Adam updates per replay (default 20)", tasks=PIXELS),
    TrainingOption("--replays-per-episode", "replays_per_episode", int,
                   "swingup-pixels: replays after each episode (default 5)", tasks=PIXELS),
    TrainingOption("--learning-rate", "learning_rate", float,
                   "swingup-pixels: Adam's step size (default 1e-3)", tasks=PIXELS),
    TrainingOption("--evaluation-every", "evaluation_every", int,
                   "swingup-pixels: episodes between evaluations (default 5)", tasks=PIXELS),
    TrainingOption("--checkpoint-every", "checkpoint_every", int,
                   "swingup-pixels: keep the full weights every this many updates (default "
                   "1000; the decisions on the probe grid are recorded after every update)",
                   tasks=PIXELS),
)
"""In the order ``volatility train --help`` lists them (besides ``--ensemble-size`` and
``--steps``)."""

TRAIN_FLAGS = {o.setting: o.flag for o in TRAINING_OPTIONS if "swingup" in o.tasks}
"""Setting name -> flag, of the low-dimensional task (:func:`options_for` gives any task's)."""


def options_for(task: str) -> dict[str, TrainingOption]:
    """Setting name -> option, of the options ``volatility train TASK`` takes."""
    return {o.setting: o for o in TRAINING_OPTIONS if task in o.tasks}


def add_training_options(parser: argparse.ArgumentParser) -> None:
    """Add every :data:`TRAINING_OPTIONS` flag to ``parser`` (default ``None``: not given)."""
    for option in TRAINING_OPTIONS:
        parser.add_argument(option.flag, type=option.type, default=None, help=option.help,
                            choices=list(option.choices) if option.choices else None)
