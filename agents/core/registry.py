"""The algorithm registry: what ``volatility train TASK`` can train, one :class:`AlgorithmSpec`
per algorithm.

A spec says everything the training side needs to know about an algorithm: its word on the
command line (``swingup``), the name its runs carry (run.json ``algorithm``: ``crowdq``), the
task it trains on (an :mod:`agents.tasks` id), its config dataclass (whose fields with a
docstring become ``volatility train``'s flags, :attr:`AlgorithmSpec.flags`), the learner
factory, the action spaces it supports, whether its seeds train in lockstep, and a lower bound
on the memory a group needs. :func:`agents.core.driver.train_group` and
:func:`~agents.core.driver.plan_group` train and plan any registered algorithm; the sweep
(:mod:`agents.core.sweep`), ``volatility train`` and the report's ``train`` commands look the
algorithm up here rather than switching on its name.

Adding an algorithm is one module (its config dataclass and learner, :mod:`agents.core.learner`)
plus one :func:`register_algorithm` call; the built-in three are registered by
:mod:`agents.algorithms`. Outside the package, an installed distribution makes its algorithm
known to every process (``volatility train`` from a shell, the workers of ``--workers``) by an
entry point in the group :data:`ENTRY_POINTS`, naming its spec (or a function that registers
specs), in its ``pyproject.toml``::

    [project.entry-points."crowd_volatility.algorithms"]
    descent = "my_package.descent:DESCENT"

Entry points are read from what is installed, never from a run folder: a run.json naming an
algorithm imports nothing.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["AlgorithmSpec", "register_algorithm", "unregister_algorithm", "algorithm",
           "algorithms", "algorithm_of_run", "ENTRY_POINTS", "AlgorithmPluginWarning"]


@dataclass(frozen=True)
class AlgorithmSpec:
    """One trainable algorithm: how ``volatility train WORD`` builds, names, plans and trains
    its runs."""

    word: str
    """The ``volatility train`` positional (``swingup``) and a sweep group's ``kind``."""
    algorithm: str
    """run.json ``algorithm`` and the middle of the run names (``crowdq``)."""
    task: str
    """The :mod:`agents.tasks` id its runs train on (``swingup``, ``gym``...)."""
    config: type
    """The config dataclass (``to_dict``/``from_dict``; ``ensemble_size``, ``total_steps``)."""
    learner: Callable[..., Any]
    """``learner(task, config, seeds, device, **options)``: a fresh
    :class:`agents.core.learner.Learner` for a group of ``seeds``."""
    action_spaces: tuple[str, ...]
    """The run.json ``action_space`` kinds it trains (``discrete``, ``box``)."""
    summary: str
    """One line for ``volatility train --help``."""
    flags: tuple[str, ...] = ()
    """The config fields ``volatility train`` sets by a flag (``--field-name``; its help is the
    field's docstring, its default the field's default, its choices a ``Literal`` annotation)."""
    lockstep: bool = True
    """Whether a group's seeds train in lockstep; ``False``: one seed after another, each its
    own group (episodes of their own lengths)."""
    settings_over_defaults: bool = True
    """Whether the task flags' settings overlay the task's default settings (``False``: they
    are the whole settings, as a gym task's defaults depend on its environment)."""
    memory: Callable[[Any, int, dict[str, Any] | None], int] | None = None
    """``memory(config, seeds, settings)``: a lower bound on the bytes one group holds."""
    smaller: str = "a smaller --ensemble-size, or fewer seeds per group with --seeds-per-group"
    """What to ask for instead when a group does not fit in memory."""
    threads: int | None = None
    """The torch threads it trains with when ``--threads`` is not given (``None``: torch's)."""
    overrides: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    """``overrides(values)``: the config fields from the flags, completed (a setting implied by
    another) before the config is built."""
    python: str = "agents.core.driver.train_group"
    """The Python function that trains it with settings no flag sets (the report names it)."""
    presets: Mapping[str, Mapping[str, Any]] | None = None
    """Named settings of its config (``volatility train --preset NAME``; the flags given
    besides win); ``None``: it has none."""

    def make_task(self, config: Any, settings: dict[str, Any] | None = None) -> Any:
        """The task of ``settings`` (run.json ``task.settings``; ``None``: the task's
        defaults), evaluated as ``config`` says where it has ``evaluation_steps`` or
        ``solved_threshold``."""
        from agents.tasks import get

        task = get(self.task, settings)
        if hasattr(config, "evaluation_steps"):
            task.evaluation_steps = int(config.evaluation_steps)
        if hasattr(config, "solved_threshold"):
            task.solved_threshold = float(config.solved_threshold)
        return task

    def chunks(self, seeds: Sequence[int]) -> list[list[int]]:
        """The lockstep groups ``seeds`` train in: all at once, or one by one."""
        seeds = [int(s) for s in seeds]
        return [seeds] if self.lockstep else [[s] for s in seeds]

    def run_names(self, task: Any, config: Any, seeds: Sequence[int]) -> list[str]:
        """The run directory names of ``seeds`` of ``config`` on ``task``
        (``<task>-<algorithm>-e<N>-s<seed>``, a gym task's part its environment's slug)."""
        from agents.core.store import run_name

        prefix = getattr(task, "slug", None) or task.id
        return [run_name(prefix, self.algorithm, config.ensemble_size, s) for s in seeds]

    def task_settings(self, given: dict[str, Any]) -> dict[str, Any]:
        """The task's full settings from the flags' ``given`` ones (a ``ValueError`` or
        ``TypeError`` for settings the task refuses)."""
        from agents.tasks import get

        base = get(self.task).settings() if self.settings_over_defaults else {}
        return get(self.task, {**base, **given} if (base or given) else None).settings()

    def build_config(self, values: dict[str, Any], preset: str | None = None) -> Any:
        """The config of ``values`` over the settings of ``preset`` (:attr:`presets`;
        ``overrides`` applied first); a ``ValueError`` naming the presets for an unknown one,
        and the config's where it refuses them."""
        if preset is not None:
            known = dict(self.presets or {})
            if preset not in known:
                raise ValueError(f"{self.word} has no preset {preset!r}" + (
                    f"; its presets are {', '.join(sorted(known))}" if known else
                    " (it has none)"))
            values = {**known[preset], **values}
        if self.overrides is not None:
            values = self.overrides(dict(values))
        return self.config(**values)

    def flag_fields(self) -> list[dataclasses.Field]:
        """The config's fields named by :attr:`flags`, in that order."""
        fields = {f.name: f for f in dataclasses.fields(self.config)}
        return [fields[name] for name in self.flags]


ENTRY_POINTS = "crowd_volatility.algorithms"
"""The entry-point group of installed distributions' algorithms: each names an
:class:`AlgorithmSpec` or a function (no arguments) that registers specs."""

_SPECS: dict[str, AlgorithmSpec] = {}
_BUILTINS_LOADED = [False]


class AlgorithmPluginWarning(UserWarning):
    """An installed algorithm's entry point that cannot be loaded or is not a spec: it is
    left out (every other algorithm and command still works)."""


def _builtins() -> None:
    if not _BUILTINS_LOADED[0]:
        _BUILTINS_LOADED[0] = True
        importlib.import_module("agents.algorithms")  # registers the built-in algorithms
        for point in importlib.metadata.entry_points(group=ENTRY_POINTS):
            _load(point)


def _load(point: importlib.metadata.EntryPoint) -> None:
    """Register what one installed entry point names."""
    where = f"the algorithm entry point {point.name} = {point.value}"
    fix = "fix or uninstall the distribution that declares it; it is left out"
    try:
        found = point.load()
        if isinstance(found, AlgorithmSpec):
            register_algorithm(found)
        elif callable(found):
            found()
        else:
            problem = (f"names a {type(found).__name__}, not an AlgorithmSpec or a function "
                       "that registers one")
            warnings.warn(f"{where} {problem}: {fix}", AlgorithmPluginWarning, stacklevel=3)
    except Exception as error:  # an installed plugin's own fault, whatever it raises
        warnings.warn(f"{where} cannot be loaded ({type(error).__name__}: {error}): {fix}",
                      AlgorithmPluginWarning, stacklevel=3)


def register_algorithm(spec: AlgorithmSpec, *, replace: bool = False) -> AlgorithmSpec:
    """Make ``spec`` trainable as ``volatility train {spec.word}``; return it. A word already
    registered is a ``ValueError`` unless ``replace``."""
    _builtins()
    if not isinstance(spec, AlgorithmSpec):
        raise TypeError(f"register an AlgorithmSpec, not {type(spec).__name__}")
    unknown = set(spec.flags) - {f.name for f in dataclasses.fields(spec.config)}
    if unknown:
        raise ValueError(f"{spec.word}: flags {sorted(unknown)} are not fields of "
                         f"{spec.config.__name__}")
    if spec.word in _SPECS and not replace and _SPECS[spec.word] is not spec:
        raise ValueError(f"an algorithm is already registered as {spec.word!r}")
    _SPECS[spec.word] = spec
    return spec


def unregister_algorithm(word: str) -> None:
    """Forget the algorithm registered as ``word`` (tests register toys and remove them)."""
    _SPECS.pop(word, None)


def algorithms() -> dict[str, AlgorithmSpec]:
    """Every registered algorithm by its word, in the order registered."""
    _builtins()
    return dict(_SPECS)


def algorithm(word: str) -> AlgorithmSpec:
    """The algorithm registered as ``word``; a one-line ``ValueError`` naming the known ones."""
    specs = algorithms()
    if word not in specs:
        raise ValueError(f"unknown algorithm {word!r}; known: {', '.join(specs)}")
    return specs[word]


def algorithm_of_run(task: str, name: str) -> AlgorithmSpec | None:
    """The registered algorithm that writes runs of task id ``task`` and algorithm ``name``
    (run.json ``task.id`` and ``algorithm``), or ``None`` (another tool wrote them)."""
    return next((s for s in algorithms().values() if (s.task, s.algorithm) == (task, name)),
                None)
