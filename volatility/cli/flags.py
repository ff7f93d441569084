"""The command-line options that more than one subcommand shares, each defined once.

:data:`TRAINING_OPTIONS` is every setting of a training run that ``volatility train`` takes as a
flag: ``train`` builds its parser from it, and the report rebuilds a run's ``train`` command
from the stored settings through it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from volatility.errors import UsageError

__all__ = ["parse_seeds", "TrainingOption", "TASK_OPTIONS",
           "training_options", "config_options", "task_options", "field_docs",
           "add_training_options", "options_for", "parse_screen", "show_screen",
           "parse_kwargs", "show_kwargs", "finite_float", "SHARED_OPTIONS", "add_shared_options"]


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
    tasks: tuple[str, ...] = ()
    """The ``volatility train`` words whose algorithms have the setting (in
    :data:`TASK_OPTIONS`: the :mod:`agents.tasks` ids whose settings hold it)."""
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


def parse_kwargs(text: str) -> dict[str, Any]:
    """``'{"hardcore": true}'`` -> the environment's keyword arguments (``--env-kwargs``)."""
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
    return json.dumps(value, sort_keys=True)

SWINGUPS = ("swingup", "swingup-pixels")
GYM = ("gym",)

TASK_OPTIONS: tuple[TrainingOption, ...] = (
    TrainingOption("--restitution", "task.restitution", float,
                   "wall restitution, 0..1 (default 0.5; 1 is elastic)", tasks=SWINGUPS),
    TrainingOption("--physics-version", "task.version", int,
                   "simulator version: 1 (wall impacts only, as runs made before versions) or 2 "
                   "(exact resting contact on a wall; the default)", (1, 2), tasks=SWINGUPS),
    TrainingOption("--screen", "task.screen", parse_screen,
                   "frame size WIDTHxHEIGHT (default 64x24; the authors' screen was 84x84)",
                   tasks=("swingup-pixels",), show=show_screen),
    TrainingOption("--push-force", "task.force", float,
                   "push force in N (default 0.2, the authors' pixel variant; the "
                   "low-dimensional task uses 0.15)", tasks=("swingup-pixels",)),
    TrainingOption("--env", "task.env_id", str,
                   "the gymnasium id of an environment with Box observations and Box actions "
                   "(default BipedalWalker-v3)", tasks=GYM),
    TrainingOption("--env-kwargs", "task.kwargs", parse_kwargs,
                   "the environment's keyword arguments as JSON, e.g. '{\"hardcore\": true}'",
                   tasks=GYM, show=show_kwargs),
    TrainingOption("--evaluation-steps", "task.evaluation_steps", int,
                   "steps of an evaluation episode (default: 2000 for BipedalWalker, the "
                   "paper's; other environments their own time limit)", tasks=GYM),
    TrainingOption("--exploration-cap", "task.exploration_cap", int,
                   "steps after which an exploration episode is cut (default 1600, the "
                   "authors')", tasks=GYM),
)
"""The flags of a task's settings (run.json ``task.settings``), by :mod:`agents.tasks` id in
``tasks``: a task's settings are not a learner's, so they are listed here rather than derived
from a config dataclass."""


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass's fields (the string literal after each field,
    as Sphinx reads them), on one line each; its bases' too."""
    import ast
    import inspect
    import textwrap

    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        except (OSError, TypeError, IndexError, AttributeError, SyntaxError):
            continue
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _field_type(hint: Any) -> tuple[Any, tuple[Any, ...] | None]:
    """A flag's argument type and choices from a field's annotation (``Literal[...]``: its
    values are the choices)."""
    if typing.get_origin(hint) is typing.Literal:
        values = typing.get_args(hint)
        return type(values[0]), tuple(values)
    return hint, None


NAMES = ("Adam", "Polyak", "Ornstein")
"""Words a field's docstring may start with that keep their capital after ``"ddpg: "``."""


def _default_text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def config_options() -> list[TrainingOption]:
    """The flags of the registered algorithms' config fields (:attr:`AlgorithmSpec.flags
    <agents.core.registry.AlgorithmSpec.flags>`): ``--field-name``, its type and choices from
    the annotation, its help the field's docstring and default, for each algorithm that has it;
    a flag several algorithms share is one option."""
    from agents.core.registry import algorithms

    found: dict[str, dict[str, Any]] = {}
    for spec in algorithms().values():
        hints = typing.get_type_hints(spec.config)
        docs = field_docs(spec.config)
        for item in spec.flag_fields():
            kind, choices = _field_type(hints[item.name])
            default = item.default if item.default is not dataclasses.MISSING else None
            doc = docs.get(item.name, item.name.replace("_", " ")).rstrip(".")
            if doc[1:2].islower() and not doc.startswith(NAMES):  # "ddpg: discount factor"
                doc = doc[0].lower() + doc[1:]  # (not SCG, Adam's)
            if kind is not bool:
                doc += f" (default {_default_text(default)})"
            entry = found.setdefault(item.name, {"type": kind, "choices": choices, "helps": {}})
            entry["helps"].setdefault(doc, []).append(spec.word)
    options = []
    for name, entry in found.items():
        helps = "; ".join(f"{', '.join(words)}: {doc}" for doc, words in entry["helps"].items())
        words = tuple(w for ws in entry["helps"].values() for w in ws)
        options.append(TrainingOption("--" + name.replace("_", "-"), name, entry["type"],
                                      helps.replace("``", "").replace("%", "%%"),
                                      entry["choices"], tasks=words))
    return options


def task_options() -> list[TrainingOption]:
    """:data:`TASK_OPTIONS` with their ``tasks`` as the words of the algorithms that train on
    those tasks (an option no registered algorithm takes is left out)."""
    from agents.core.registry import algorithms

    out = []
    for option in TASK_OPTIONS:
        words = tuple(s.word for s in algorithms().values() if s.task in option.tasks)
        if words:
            out.append(dataclasses.replace(option, tasks=words,
                                           help=f"{', '.join(words)}: {option.help}"))
    return out


def training_options() -> list[TrainingOption]:
    """Every setting of a training run that ``volatility train`` takes as a flag (besides
    ``--ensemble-size`` and ``--steps``): the tasks' settings (the environment is named
    first), then the algorithms' config fields, in the order ``volatility train --help`` lists
    them."""
    return [*task_options(), *config_options()]


def __getattr__(name: str) -> Any:
    if name == "TRAINING_OPTIONS":  # computed: an algorithm registered later has its flags
        return tuple(training_options())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def options_for(task: str) -> dict[str, TrainingOption]:
    """Setting name -> option, of the options ``volatility train TASK`` takes."""
    return {o.setting: o for o in training_options() if task in o.tasks}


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
    """Add every :func:`training_options` flag to ``parser`` (default ``None``: not given; a
    float flag must be finite; a ``bool`` field is a switch)."""
    for option in training_options():
        if option.type is bool:
            parser.add_argument(option.flag, action="store_true", default=None,
                                help=option.help)
            continue
        kind = finite_float if option.type is float else option.type
        parser.add_argument(option.flag, type=kind, default=None, help=option.help,
                            choices=list(option.choices) if option.choices else None)


SHARED_OPTIONS: dict[str, dict[str, Any]] = {
    "out": {"type": output_path, "default": None},
    "threads": {"type": int, "default": None, "metavar": "N"},
    "device": {"default": None},
    "workers": {"type": int, "default": None, "metavar": "N"},
    "scheduler": {"default": None, "metavar": "ADDRESS"},
    "window": {"default": None, "metavar": "solved|all|A:B"},
    "no_progress": {"action": "store_true"},
}
"""The options several subcommands take, by destination: their type, default and metavar (the
help is the subcommand's: what the option means there)."""


def add_shared_options(parser: argparse.ArgumentParser, **helps: str | tuple[str, Any]) -> None:
    """Add the :data:`SHARED_OPTIONS` named, in the order given, each with its help
    (``threads="torch threads"``) or its help and another default (``out=("...", "runs")``)."""
    for dest, help in helps.items():
        settings = dict(SHARED_OPTIONS[dest])
        if isinstance(help, tuple):
            help, settings["default"] = help
        parser.add_argument("--" + dest.replace("_", "-"), help=help, **settings)
