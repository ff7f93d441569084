"""A learner config dataclass as JSON (run.json ``config``) and back, for every algorithm: its
fields by name, tuples stored as lists, and an unknown key refused."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any, TypeVar

__all__ = ["config_to_dict", "config_from_dict"]

C = TypeVar("C")


def _listed(value: Any) -> Any:
    return [_listed(v) for v in value] if isinstance(value, (tuple, list)) else value


def _tupled(value: Any) -> Any:
    return tuple(_tupled(v) for v in value) if isinstance(value, (tuple, list)) else value


def config_to_dict(config: Any) -> dict[str, Any]:
    """JSON-friendly dictionary of a config dataclass (tuples, nested ones too, as lists)."""
    return {k: _listed(v) for k, v in dataclasses.asdict(config).items()}


def config_from_dict(cls: type[C], values: dict[str, Any], tuples: Iterable[str] = ()) -> C:
    """``cls(**values)`` with the fields named in ``tuples`` made tuples again (nested lists
    too); a ``ValueError`` naming unknown keys."""
    values = dict(values)
    unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    for key in tuples:
        if key in values:
            values[key] = _tupled(values[key])
    return cls(**values)
