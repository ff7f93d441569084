"""Where an analysis came from, as text for its page: the commands that reproduce it and what
trained its runs.

* :func:`analysis_command`: ``volatility analyze`` with given options, as one shell line;
* :func:`train_commands`: the ``volatility train`` command of each configuration of runs;
* :func:`training_provenance`: the package version, git commit and torch threads of the runs.

Every line is safe to paste into a shell: each word is quoted
(:func:`volatility.report.page.shell_join`), and a command holding a control character is
withheld (a comment line says so).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

__all__ = ["analysis_command", "quoted_command", "train_commands", "training_provenance",
           "seed_ranges"]


def quoted_command(argv: Iterable[object], what: str = "this analysis's command line") -> str:
    """``volatility`` and ``argv`` as one shell line, every word quoted; if a word holds a
    control character (a newline...), a comment line saying ``what`` was withheld instead."""
    from volatility.report.page import shell_comment, shell_join

    try:
        return "volatility " + shell_join(str(a) for a in argv)
    except ValueError as error:
        return shell_comment(f"{what} is withheld: an argument ({error}) would not paste as "
                             "one line")


def analysis_command(root: str | Path, *, out: str | Path | None = None,
                     grid: str | None = None, fixed: str | None = None,
                     window: object = "solved", threads: int | None = None,
                     progress: bool = True, device: str | None = None) -> str:
    """The ``volatility analyze`` command with these options (those of
    :func:`volatility.report.analysis.analyze_folder`), as :func:`quoted_command` gives it:
    ``volatility analyze ROOT [--out OUT] [--grid G] [--fixed F] [--threads N] [--device D]
    [--window W] [--no-progress]``, each option only where it is not the default."""
    from volatility.data.windows import window_spec

    argv = ["analyze", str(root)]
    for flag, value in (("--out", out), ("--grid", grid), ("--fixed", fixed),
                        ("--threads", threads), ("--device", device)):
        if value is not None:
            argv += [flag, str(value)]
    spec = window if isinstance(window, str) else window_spec(window)
    if spec != "solved":
        argv += ["--window", str(spec)]
    if not progress:
        argv.append("--no-progress")
    return quoted_command(argv)


def seed_ranges(seeds) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``0-2,5,7-8`` (what ``--seeds`` reads)."""
    values = sorted(set(int(s) for s in seeds))
    parts: list[str] = []
    start = previous = values[0]
    for seed in [*values[1:], None]:
        if seed is not None and seed == previous + 1:
            previous = seed
            continue
        parts.append(str(start) if start == previous else f"{start}-{previous}")
        if seed is not None:
            start = previous = seed
    return ",".join(parts)


def _setting(config: dict, task_settings: dict, name: str) -> object:
    """The value of a dotted setting (``batch_size``, ``task.screen``) of a run, unflattened."""
    if name.startswith("task."):
        return task_settings.get(name[len("task."):])
    return config.get(name)


def train_commands(runs) -> list[str]:
    """The ``volatility train`` command of each configuration (and folder) of ``runs``, or a
    comment line where ``volatility train`` cannot write such runs.

    ``volatility train WORD`` writes the runs of each registered algorithm
    (:func:`agents.core.registry.algorithm_of_run` finds it from the run's task id and
    algorithm: ``swingup`` crowdq, ``swingup-pixels`` crowddqn, ``ddpg --env ID`` the task
    ``gym``'s ddpg). A flag is
    given for every setting (the learner's ``config`` and the task's settings, as
    :func:`agents.core.driver.run_settings` names them) that differs from the learner's
    default config and the task's default settings and that ``volatility train TASK``
    has a flag for (:func:`volatility.cli.flags.options_for`); settings that differ and have
    none follow the command in a comment (train those with the algorithm's Python function,
    :attr:`agents.core.registry.AlgorithmSpec.python`). The flags come in the order
    ``volatility train`` declares them: the task's settings first, then the learner's config
    fields in the order of its dataclass.

    The lines are safe to paste into a shell: every value from run.json or a path is quoted
    (:func:`volatility.report.page.shell_join`); a command with a value holding a control character
    is withheld (a comment says so), and comments show such characters escaped.
    """
    import agents.tasks
    from agents.core.driver import run_settings
    from agents.core.registry import algorithm_of_run
    from volatility.cli.flags import options_for
    from volatility.report.page import shell_comment, shell_join

    lines: list[str] = []
    for label, members in runs.groups.items():
        by_parent: dict[Path, list] = {}
        for run in members:
            by_parent.setdefault(run.path.parent, []).append(run)
        for parent, group in by_parent.items():
            first = group[0]
            seeds = seed_ranges(r.seed for r in group)
            where = f"{label} (seeds {seeds}, in {parent})"
            spec = algorithm_of_run(first.task, first.algorithm)
            if spec is None:
                lines.append(shell_comment(f"{where}: written by another tool (algorithm "
                                           f"{first.algorithm}, task {first.task}), not by "
                                           "volatility train"))
                continue
            defaults = spec.config().to_dict()
            default_task = agents.tasks.get(first.task).settings()
            default = run_settings(defaults, default_task)
            config = first.config
            task_settings = dict(first.task_spec.settings)
            options = options_for(spec.word)
            argv = ["volatility", "train", spec.word, "--ensemble-size",
                    str(first.ensemble_size), "--seeds", seeds, "--steps",
                    str(config.get("total_steps", defaults["total_steps"]))]
            flagged = {"seed", "ensemble_size", "total_steps", *options}
            unflagged = []
            for key, value in run_settings(config, task_settings).items():
                if key in flagged or any(key.startswith(f"{o}.") for o in options):
                    continue
                if key not in default or value != default[key]:
                    unflagged.append(f"{key}={value!r}")
            for name, option in options.items():
                value = _setting(config, task_settings, name)
                if value is None or (value == _setting(defaults, default_task, name)
                                     and name != "task.env_id"):  # the env is always named
                    continue
                if option.type is bool:  # a switch: given where true
                    argv += [option.flag] if value else []
                    continue
                argv += _option(option.flag, option.show(value) if option.show else value)
            argv += _option("--out", parent)
            try:
                lines.append(shell_join(argv))
            except ValueError as error:
                lines.append(shell_comment(f"{where}: the volatility train command is withheld: "
                                           f"a value from run.json or a path ({error}) would "
                                           "not paste as one line"))
                continue
            if unflagged:
                lines.append(shell_comment(f"  {label} also sets {', '.join(unflagged)}: "
                                           "volatility train has no flag for these (use "
                                           f"{spec.python})"))
    return lines


def _option(flag: str, value: object) -> list[str]:
    """``[flag, value]``, or ``[flag=value]`` for a value that starts with '-' (which argparse
    would otherwise read as an option)."""
    text = str(value)
    return [f"{flag}={text}"] if text.startswith("-") else [flag, text]


def training_provenance(runs) -> list[str]:
    """Per configuration: the package version, git commit and torch threads of its runs."""
    lines = []
    for label, members in runs.groups.items():
        seen: dict[str, int] = {}
        for run in members:
            # informational fields, not checked by the format: anything but an object is absent
            versions, group = (run.meta.get(key) for key in ("versions", "group"))
            versions = versions if isinstance(versions, dict) else {}
            threads = group.get("threads") if isinstance(group, dict) else None
            text = (f"crowd-volatility {versions.get('crowd_volatility', '?')}, commit "
                    f"{str(versions.get('git_commit') or '?')[:12]}, "
                    f"{threads if threads is not None else '?'} torch thread(s)")
            seen[text] = seen.get(text, 0) + 1
        parts = [text if len(seen) == 1 else f"{text} ({n} runs)" for text, n in seen.items()]
        lines.append(f"{label}: {'; '.join(parts)}")
    return lines
