"""What the training driver (:mod:`agents.core.driver`) needs of a learner.

A learner trains ``len(seeds)`` runs of one configuration in lockstep (``R`` = number of seeds).
Every tensor it hands over has the run index first: a checkpoint is ``{name: Tensor[R, ...]}``
(the arrays it declares in :meth:`Learner.stores`), transitions are ``{name: Tensor[R, T, ...]}``.
The driver writes what an episode produced (:class:`EpisodeResult`), flushes, and resumes a
learner exactly from its last flush (:meth:`Learner.resume_state`, :meth:`Learner.restore`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

__all__ = ["Learner", "LearnerConfig", "EpisodeResult"]


@runtime_checkable
class LearnerConfig(Protocol):
    """A learner's hyper-parameters: a frozen dataclass with a JSON round trip."""

    total_steps: int
    """Training steps of a run (the driver may extend a complete run to more)."""
    steps_per_episode: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly (run.json ``config``)."""

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LearnerConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``."""


@dataclass
class EpisodeResult:
    """What one episode of a learner produced, for every run of its lockstep group."""

    episode: int
    """Episodes completed, this one included (1 for the first)."""
    step: int
    """Training steps done after this episode."""
    updates: list[dict[str, Tensor]]
    """The checkpoint after each optimiser update of the episode, in order: ``{name: [R, ...]}``
    with the names of the learner's ``checkpoints.zarr`` arrays."""
    transitions: dict[str, Tensor]
    """This episode's transitions ``{name: [R, T, ...]}`` (the ``replay.zarr`` arrays)."""
    training: list[dict[str, Any]]
    """One training record per run (a line of ``training.jsonl``: ``episode``, ``step``, ...)."""
    evaluation: list[dict[str, Any]] | None = None
    """One evaluation record per run (``episode``, ``step``, ``return``, ``solved``, ...), if
    the episode ended with an evaluation."""
    decisions: list[dict[str, Tensor]] | None = None
    """The decision-record row after each update (aligned with ``updates``), if kept."""
    wall_time: float = 0.0
    """Seconds the episode took."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Learner-specific values (not written by the driver)."""


@runtime_checkable
class Learner(Protocol):
    """A lockstep group of learners, as the driver trains, writes and resumes it.

    ``checkpoint_every`` (k >= 1): checkpoints.zarr keeps updates 0, k, 2k, ... (and the last
    update before every flush). ``task`` is the :class:`agents.tasks.TaskSpec` it learns.
    """

    seeds: list[int]
    step: int
    """Training steps done."""
    episode: int
    """Episodes done."""
    config: Any
    """Its :class:`LearnerConfig`."""
    checkpoint_every: int

    @property
    def done(self) -> bool:
        """Whether every training step of ``config.total_steps`` has been taken."""

    def run_episode(self) -> EpisodeResult:
        """Act, observe and update for one episode (evaluating when due)."""

    def stores(self) -> dict:
        """``{store name: agents.core.store.StoreSpec}``: what it checkpoints ("checkpoints.zarr",
        rows "checkpoints"), its replay ("replay.zarr", rows "transitions") and its decision
        records ("decisions.zarr", rows "decisions"; only where kept)."""

    def checkpoint(self) -> dict[str, Tensor]:
        """The current checkpoint ``{name: [R, ...]}`` (update 0 before any training)."""

    def decision_record(self) -> dict[str, Tensor] | None:
        """The decision-record row of the current weights, or ``None`` if none are kept."""

    def decision_model(self) -> dict[str, Any]:
        """run.json ``decision_model`` (how to evaluate a checkpoint's decisions)."""

    def resume_state(self, index: int) -> dict[str, Any]:
        """JSON-friendly state of run ``index`` that, with its checkpoint and replay, continues
        it exactly."""

    def restore(self, states: list[dict[str, Any]], checkpoint: dict[str, Tensor],
                transitions: dict[str, Tensor]) -> None:
        """Continue from :meth:`resume_state` of every run, the last checkpoint and the stored
        transitions."""
