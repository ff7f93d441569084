"""Decision spaces: what a decision is, for each kind of action space, chosen once per run.

A run's ``action_space`` (``docs/run-format.md``) names its kind; :func:`space_of` turns it into
one small object that everything downstream asks, instead of testing the kind itself:

* :class:`Discrete` (``{"kind": "discrete", "values": [...]}``): the decision at a state is the
  vote of the members' greedy actions (argmax_a Q); a decision *changed* between two updates
  when the voted action differs; the agreement of the crowd is the majority size;
* :class:`Box` (``{"kind": "box", "low": [...], "high": [...], "names": [...]}``): the decision
  is the actor's action; it *changed* when ``||a_k - a_(k-1)||`` exceeds a tolerance (default
  :data:`TOLERANCE_FRACTION` of the box's mean width); the crowd's disagreement is the spread of
  the critics' Q(s, pi(s)).

A new kind of action space is one new subclass registered in :data:`SPACES`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from agents.core.saturation import saturated_fraction

__all__ = ["DecisionSpace", "Discrete", "Box", "SPACES", "space_of", "TOLERANCE_FRACTION",
           "UnknownSpaceError"]

TOLERANCE_FRACTION = 0.05
"""The default tolerance of a box action's move, as a fraction of the action range (the mean
width of the action components): 0.1 for BipedalWalker's [-1, 1]^4. Why: far above float32
noise and a small fraction of what training does to an action anyway (the Ornstein-Uhlenbeck
exploration noise of Lillicrap et al., theta 0.15 and sigma 0.2, has a stationary standard
deviation of about 0.37 per component), while a discrete decision change, its analogue, moves
the swing-up's force by at least half its range; smaller moves are drift, not a changed
decision."""


class UnknownSpaceError(ValueError):
    """A run's ``action_space.kind`` that no :class:`DecisionSpace` reads."""


@dataclass(frozen=True)
class DecisionSpace:
    """What a decision is in one kind of action space (a subclass per kind)."""

    kind: ClassVar[str]
    """The ``action_space.kind`` of ``run.json`` this space reads."""
    records: ClassVar[tuple[str, ...]]
    """The arrays a decision record of this space holds (``decisions.zarr``), the first
    required."""
    window: ClassVar[str]
    """The analysis window of these runs when none is given (``volatility analyze``)."""
    saturation_record: ClassVar[str | None] = None
    """The decision record whose values can saturate at the space's bounds
    (:meth:`saturated_fraction`), ``None`` where the space has no bounds."""

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> DecisionSpace:
        """The space of a parsed ``action_space``."""
        raise NotImplementedError

    def changed(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """Per state: whether the decision ``after`` differs from ``before`` (bool)."""
        raise NotImplementedError

    def required_records(self, listed: Sequence[str] | None) -> list[str]:
        """The arrays a decision record store must hold, given ``decision_records.records``
        (``None``: not listed): the first of :attr:`records` always."""
        return [self.records[0]]


@dataclass(frozen=True)
class Discrete(DecisionSpace):
    """Discrete actions: a decision is an action index, the crowd's the vote of its members'
    greedy actions; a change is a different index."""

    values: tuple[float, ...]
    """The action values, in the order of the action index."""
    name: str = "action"
    units: str = ""

    kind: ClassVar[str] = "discrete"
    records: ClassVar[tuple[str, ...]] = ("greedy", "q")
    window: ClassVar[str] = "solved"

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> Discrete:
        return cls(tuple(float(a) for a in meta.get("values", ())),
                   str(meta.get("name", "action")), str(meta.get("units", "")))

    @property
    def size(self) -> int:
        """How many actions."""
        return len(self.values)

    def changed(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        return np.asarray(before) != np.asarray(after)


@dataclass(frozen=True)
class Box(DecisionSpace):
    """Box actions: a decision is the actor's action vector (components along ``action_dim``,
    axis 0 of the arrays given here); a change is a move larger than :attr:`tolerance`."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    names: tuple[str, ...]
    tolerance: float | None = None
    """A move's tolerance in action units (``None``: :meth:`default_tolerance`)."""

    kind: ClassVar[str] = "box"
    records: ClassVar[tuple[str, ...]] = ("action", "critic_q")
    window: ClassVar[str] = "all"
    saturation_record: ClassVar[str | None] = "action"

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> Box:
        low = tuple(float(v) for v in meta.get("low", ()))
        high = tuple(float(v) for v in meta.get("high", ()))
        names = tuple(str(n) for n in meta.get("names", ())) or tuple(
            f"a{i}" for i in range(len(low)))
        return cls(low, high, names)

    @property
    def dim(self) -> int:
        """The number of action components."""
        return len(self.low)

    def default_tolerance(self, fraction: float = TOLERANCE_FRACTION) -> float:
        """``fraction`` of the mean width of the box's components."""
        return default_tolerance(self.low, self.high, fraction)

    @property
    def move_tolerance(self) -> float:
        """The tolerance in use: :attr:`tolerance`, else the default."""
        return self.default_tolerance() if self.tolerance is None else float(self.tolerance)

    def distance(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """Per state: ``||after - before||`` over the components (axis 0), float64."""
        a = np.asarray(before, dtype=np.float64)
        b = np.asarray(after, dtype=np.float64)
        return np.sqrt(np.sum((b - a) ** 2, axis=0))

    def changed(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        return self.distance(before, after) > self.move_tolerance

    def saturated_fraction(self, actions: np.ndarray, axis: int = 0,
                           over: int | tuple[int, ...] = -1) -> np.ndarray:
        """Per component (along ``axis``), the fraction of the finite actions along ``over``
        within 1% of the component's width of a bound (:mod:`agents.core.saturation`; NaN
        where none is finite)."""
        return saturated_fraction(actions, self.low, self.high, axis, over)

    def required_records(self, listed: Sequence[str] | None) -> list[str]:
        """The action, and each critic's Q(s, pi(s)) unless the listed records leave it out."""
        return [r for r in self.records
                if r == "action" or r in (["critic_q"] if listed is None else listed)]


def default_tolerance(low: Sequence[float], high: Sequence[float],
                      fraction: float = TOLERANCE_FRACTION) -> float:
    """The default move tolerance of a box ``[low, high]``: ``fraction`` of the mean width of
    its components (:data:`TOLERANCE_FRACTION`)."""
    width = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    if width.size == 0 or not np.isfinite(width).all():
        raise ValueError(f"no finite action range to take a tolerance from ({low} .. {high}); "
                         "give the tolerance")
    return float(fraction * width.mean())


SPACES: dict[str, type[DecisionSpace]] = {"discrete": Discrete, "box": Box}
"""The decision spaces by ``action_space.kind``."""


def space_of(action_space: Mapping[str, Any]) -> DecisionSpace:
    """The :class:`DecisionSpace` of a parsed ``action_space`` (raises
    :class:`UnknownSpaceError` for a kind no space reads)."""
    kind = action_space.get("kind", "discrete")
    cls = SPACES.get(kind)
    if cls is None:
        raise UnknownSpaceError(f"action_space kind {kind!r} is not one this reader knows "
                                f"({', '.join(sorted(SPACES))})")
    return cls.from_meta(action_space)
