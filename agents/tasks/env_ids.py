"""Which gymnasium environment ids may be made: no code runs because a file says so.

``gymnasium.make("module:Name-v0")`` imports ``module`` first (running its import-time code;
under ``python -m`` a file of that name in the working directory), so an id read from a run's
``run.json`` must never reach it as it is. :func:`resolve_env_id` is the one gate every place
that makes an environment passes: the id must name an environment already registered with
gymnasium (by gymnasium itself, by installed packages, by ``import agents``), and a ``module:``
prefix is refused unless the user allowed that module, on the command line
(``--allow-env-module NAME``), in Python (:func:`allow_env_module`, :func:`allowed_env_modules`)
or in the environment variable :data:`ENV_VAR` (a comma-separated list; how a command hands
its permission to the worker processes it starts). An allowed module is imported (it may
register environments) before the id is looked up.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import shlex
from collections.abc import Iterable, Iterator

from agents.core.text import printable

__all__ = ["EnvIdError", "ENV_VAR", "OWN_MODULES", "resolve_env_id", "split_env_id",
           "allow_env_module", "allowed_env_modules", "env_modules_allowed"]

ENV_VAR = "AGENTS_ALLOW_ENV_MODULES"
"""Modules (comma-separated) whose import an environment id may ask for, besides those allowed
in this process."""
OWN_MODULES = frozenset({"agents"})
"""This project's own package: importing it registers its environments and runs nothing else."""
_MODULE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
_allowed: list[str] = []


class EnvIdError(ValueError):
    """An environment id that may not be made (a one-line message naming the id and the fix)."""


def _shown(text: str) -> str:
    return printable(repr(text))


def _check_module_name(name: str) -> str:
    if not isinstance(name, str) or not _MODULE.fullmatch(name):
        raise EnvIdError(f"--allow-env-module {_shown(str(name))}: give a module name such as "
                         "mypackage.envs (letters, digits, _ and dots)")
    return name


def allow_env_module(*names: str) -> None:
    """Allow environment ids to import the modules ``names`` for the rest of this process
    (``agents.tasks.env_ids.allow_env_module("mypackage.envs")``)."""
    for name in names:
        _allowed.append(_check_module_name(name))


def allowed_env_modules(names: Iterable[str], *,
                        export: bool = False) -> contextlib.AbstractContextManager[None]:
    """A context manager: the modules ``names`` are allowed inside its block; with ``export``,
    also in the processes started inside it (through :data:`ENV_VAR`); both are restored
    after. A malformed name is an :class:`EnvIdError` here, before the block."""
    return _allowed_block([_check_module_name(n) for n in names], export)


@contextlib.contextmanager
def _allowed_block(names: list[str], export: bool) -> Iterator[None]:
    before, variable = len(_allowed), os.environ.get(ENV_VAR)
    _allowed.extend(names)
    if export and names:
        os.environ[ENV_VAR] = ",".join([*filter(None, (variable or "").split(",")), *names])
    try:
        yield
    finally:
        del _allowed[before:]
        if export and names:
            if variable is None:
                os.environ.pop(ENV_VAR, None)
            else:
                os.environ[ENV_VAR] = variable


def env_modules_allowed() -> frozenset[str]:
    """Every module an environment id may import now: this project's, those allowed in this
    process, and those :data:`ENV_VAR` names."""
    from_env = (n.strip() for n in os.environ.get(ENV_VAR, "").split(","))
    return frozenset({*OWN_MODULES, *_allowed, *(n for n in from_env if _MODULE.fullmatch(n))})


def split_env_id(env_id: str) -> tuple[str | None, str]:
    """``"module:Name-v0"`` -> ``("module", "Name-v0")``; ``"Name-v0"`` -> ``(None, ...)``."""
    if not isinstance(env_id, str) or not env_id or env_id.count(":") > 1:
        raise EnvIdError(f"{_shown(str(env_id))} is not a gymnasium environment id (Name-v0, "
                         "or module:Name-v0)")
    module, _, name = env_id.rpartition(":")
    return module or None, name


def resolve_env_id(env_id: str, allow_modules: Iterable[str] = ()) -> str:
    """The registered id that ``gymnasium.make`` may be given for ``env_id``, importing nothing
    the user did not allow: a ``module:`` prefix must name this project (``agents``) or a module
    in ``allow_modules`` or :func:`env_modules_allowed` (it is then imported, so that it may
    register its environments), else :class:`EnvIdError`; the id must then be registered with
    gymnasium, else :class:`EnvIdError`. Allowed modules are imported even where the id has no
    prefix and is not registered yet (a module that registers it when imported)."""
    import gymnasium

    import agents  # noqa: F401  (registers this project's environments)

    module, name = split_env_id(env_id)
    allowed = env_modules_allowed() | {_check_module_name(n) for n in allow_modules}
    if module is not None and module not in allowed:
        flag = shlex.quote(printable(module))
        raise EnvIdError(
            f"environment id {_shown(env_id)} asks gymnasium to import the module "
            f"{_shown(module)} (running its code), and a run's files never choose code to run: "
            f"if you trust that module, pass --allow-env-module {flag} (in Python: "
            f"agents.tasks.env_ids.allow_env_module({_shown(module)}))")
    for allowed_module in sorted(allowed - OWN_MODULES):
        if allowed_module == module or (module is None and name not in gymnasium.envs.registry):
            try:
                importlib.import_module(allowed_module)
            except ImportError as error:
                raise EnvIdError(f"--allow-env-module {_shown(allowed_module)} cannot be "
                                 f"imported ({_shown(str(error))}): install it, or check the "
                                 "name") from None
    if name not in gymnasium.envs.registry:
        raise EnvIdError(
            f"gymnasium cannot make {_shown(env_id)}: it is not a registered environment; give "
            "a registered id (such as Pendulum-v1), or install the package that registers it "
            "and pass --allow-env-module NAME for the module whose import registers it")
    return name
