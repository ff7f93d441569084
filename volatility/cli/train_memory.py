"""``volatility train``'s memory check: a training group whose networks, optimiser state, frames
or replay cannot fit in this machine's memory is refused before anything is written, naming the
flag that asks for it (an ``--ensemble-size`` of 1e8, a ``--screen`` of 100000x100000...).

The estimates are lower bounds (the arrays a learner certainly holds at once), so a command that
can run is never refused; what they miss, the allocation itself reports
(:func:`allocation_failure`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from volatility.errors import UsageError

__all__ = ["physical_memory", "training_bytes", "check_training_memory", "allocation_failure"]

_ALLOCATION_FAILURES = ("can't allocate memory", "not enough memory", "out of memory",
                        "cannot allocate memory")
"""What torch's allocators say when an allocation fails (CPU and CUDA)."""


def physical_memory() -> int | None:
    """This machine's physical memory in bytes (``None`` where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def training_bytes(task: str, config: Any, seeds: int, settings: dict | None = None) -> int:
    """A lower bound on the bytes one group of ``seeds`` seeds of ``config`` holds while it
    trains the algorithm ``task`` (``settings``: its task's): the algorithm's own estimate
    (:attr:`agents.core.registry.AlgorithmSpec.memory`), 0 where it gives none."""
    from agents.core.registry import algorithm

    memory = algorithm(task).memory
    return 0 if memory is None else int(memory(config, seeds, settings))


def _flags(task: str) -> str:
    from agents.core.registry import algorithm

    return algorithm(task).smaller


def check_training_memory(task: str, configs: Sequence[Any], group_seeds: int,
                          settings: dict | None = None, memory: int | None = None) -> None:
    """Refuse (UsageError) a training whose group of ``group_seeds`` seeds needs more than
    ``memory`` bytes (default :func:`physical_memory`) for some config of ``configs``."""
    memory = physical_memory() if memory is None else memory
    if not memory:
        return
    for config in configs:
        need = training_bytes(task, config, group_seeds, settings)
        if need > memory:
            raise UsageError(
                f"N_e={config.ensemble_size} x {group_seeds} seed(s) of {task} needs at least "
                f"{_gib(need)} of memory and this machine has {_gib(memory)}: ask for less "
                f"at once ({_flags(task)})")


def _gib(n: int) -> str:
    return f"{n / 2**30:,.1f} GiB"


def allocation_failure(error: BaseException, task: str) -> str | None:
    """The one-line message of a failed allocation while training (a MemoryError, torch's
    "can't allocate memory"/CUDA "out of memory" RuntimeError), else ``None``."""
    text = " ".join(str(error).split())
    if isinstance(error, MemoryError) or (
            isinstance(error, RuntimeError)
            and any(s in text.lower() for s in _ALLOCATION_FAILURES)):
        return (f"out of memory building or training the {task} learner: ask for less at once "
                f"({_flags(task)}), or use a machine with more memory")
    return None
