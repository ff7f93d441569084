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
           "add_training_options"]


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

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


TRAINING_OPTIONS: tuple[TrainingOption, ...] = (
    TrainingOption("--scg-iterations", "scg_iterations", int,
                   "SCG iterations per replay (default: CrowdQConfig's)"),
    TrainingOption("--scg-rule", "scg_rule", str, "SCG scale update (default nabney)",
                   ("nabney", "moller")),
    TrainingOption("--restitution", "task.restitution", float,
                   "wall restitution, 0..1 (default 0.5; 1 is elastic)"),
    TrainingOption("--physics-version", "task.version", int,
                   "simulator version: 1 (wall impacts only, as runs made before versions) or 2 "
                   "(exact resting contact on a wall; the default)", (1, 2)),
    TrainingOption("--sampling", "sampling", str, "replay sampling (default transitions)",
                   ("transitions", "sequences")),
    TrainingOption("--epsilon", "epsilon", float, "exploration rate (0.1)"),
    TrainingOption("--steps-per-episode", "steps_per_episode", int,
                   "steps between replay rounds (default 1000)"),
)
"""In the order ``volatility train --help`` lists them (besides ``--ensemble-size`` and
``--steps``)."""

TRAIN_FLAGS = {o.setting: o.flag for o in TRAINING_OPTIONS}
"""Setting name -> flag."""


def add_training_options(parser: argparse.ArgumentParser) -> None:
    """Add every :data:`TRAINING_OPTIONS` flag to ``parser`` (default ``None``: not given)."""
    for option in TRAINING_OPTIONS:
        parser.add_argument(option.flag, type=option.type, default=None, help=option.help,
                            choices=list(option.choices) if option.choices else None)
