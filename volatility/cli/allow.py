"""``--allow-env-module NAME``: the user's permission for an environment id to import a module.

A run's ``task.env_id`` of the form ``module:Name`` would make gymnasium import ``module``; the
commands that build environments (``movie``, ``train``) refuse that unless the module is named
here (:mod:`agents.tasks.env_ids`). An id typed with ``train --env module:Name`` is the user's
own choice, so it allows its module for that command.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from typing import Any

from volatility.errors import UsageError

__all__ = ["add_allow_flag", "env_modules"]


def add_allow_flag(parser: Any) -> None:
    """Add ``--allow-env-module NAME`` (repeatable) to ``parser``."""
    parser.add_argument("--allow-env-module", action="append", default=None, metavar="NAME",
                        help="let an environment id of the form NAME:Env-v0 import the module "
                        "NAME (its code runs): a run's files never choose code to run, so a "
                        "run of an environment registered by a module of your own needs this "
                        "(repeatable)")


@contextlib.contextmanager
def env_modules(args: argparse.Namespace, *typed_ids: str | None,
                export: bool = False) -> Iterator[None]:
    """Inside the block, environment ids may import the modules of ``--allow-env-module`` and
    those of ``typed_ids`` (ids the user typed, e.g. ``--env mymodule:MyEnv-v0``); with
    ``export``, also in the worker processes started inside it. A malformed name is a
    UsageError."""
    from agents.tasks.env_ids import EnvIdError, allowed_env_modules, split_env_id

    names = list(getattr(args, "allow_env_module", None) or [])
    try:
        for env_id in typed_ids:
            if env_id is not None:
                module = split_env_id(env_id)[0]
                names += [module] if module is not None else []
        context = allowed_env_modules(names, export=export)
    except EnvIdError as error:
        raise UsageError(str(error)) from None
    with context:
        yield
