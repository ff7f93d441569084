"""The live view of :class:`agents.sb3.RecordRun` (``live=True``): per gradient step, how the
decisions on the probe states moved, written to SB3's logger (``self.logger.record``), so that
TensorBoard (``tensorboard_log=...``) and SB3's console table show it while training runs.

The numbers are those ``volatility analyze`` computes from the same probe states afterwards
(``docs/analysis.md``), counted as the updates come:

* ``decisions/churn``: the newest update's policy churn, the fraction of probe states whose
  decision changed since the previous update (greedy action index for DQN; for the
  actor-critics, the moved fraction: ``||a_k - a_(k-1)||_2 > tolerance``, the box analysis's
  default tolerance :data:`MOVE_TOLERANCE_FRACTION` of the action range, over the states with
  a finite change);
* ``decisions/churn_mean``: the mean of the updates' churn since SB3's last dump
  (``record_mean``: what happened between two rows of the log);
* ``decisions/change_fraction``: the decision changes counted at every probe state over the
  update pairs from update 0 to the newest, over the pairs and states (the mean over the
  probe states of ``volatility analyze --window all``'s change fraction up to that update);
* ``decisions/saturated_fraction`` (box actions only): the newest update's fraction of probe
  actions within 1% of a bound, the highest over the action components
  (:mod:`agents.core.saturation`, what ``volatility train``'s progress line shows as
  ``saturated=`` and ``volatility analyze``'s ``run_saturated_fraction`` holds);
* ``decisions/update``: the newest update (0: the initial networks).

SB3 writes a row of its log every ``log_interval`` episodes (``learn(log_interval=...)``), with
the values recorded by then.
"""

from __future__ import annotations

import math

import numpy as np

from agents.core.saturation import saturated_fraction

MOVE_TOLERANCE_FRACTION = 0.05
"""A box action's move counts above this fraction of the mean width of the action components:
``volatility.data.spaces.TOLERANCE_FRACTION``, the analysis's default (``agents`` imports
nothing of ``volatility``; ``tests/test_sb3.py`` checks that the two agree)."""
PREFIX = "decisions/"
"""The logger keys' prefix (TensorBoard's section)."""


class LiveView:
    """Counts decision changes on the probe states update by update and records them to an
    SB3 logger. ``tolerance``: ``None`` for discrete decisions (action indices ``[P]``), else a
    box action's move tolerance (actions ``[A, P]``); ``bounds``: a box's ``(low, high)``, to
    record the saturated fraction too."""

    def __init__(self, logger, tolerance: float | None = None,
                 bounds: tuple | None = None):
        self.logger = logger
        self.tolerance = tolerance
        self.bounds = bounds
        self.previous: np.ndarray | None = None
        self.update = -1
        self.changes = 0  # decision changes summed over the probe states and the update pairs
        self.counted = 0  # (state, pair)s whose change is defined

    def add(self, update: int, decisions: np.ndarray) -> None:
        """The decisions of ``update`` (the first call: the baseline, update 0)."""
        decisions = np.asarray(decisions)
        previous, self.previous, self.update = self.previous, decisions, int(update)
        if self.bounds is not None:
            fractions = saturated_fraction(decisions, *self.bounds)
            self.logger.record(f"{PREFIX}saturated_fraction",
                               float(np.nanmax(fractions)) if np.isfinite(fractions).any()
                               else math.nan)
        if previous is None:
            self.logger.record(f"{PREFIX}update", self.update)
            return
        if self.tolerance is None:
            changed = decisions != previous
            finite = np.ones(changed.shape, dtype=bool)
        else:
            step = decisions.astype(np.float64) - previous.astype(np.float64)
            distance = np.sqrt(np.sum(step ** 2, axis=0))
            finite = np.isfinite(distance)
            changed = distance > self.tolerance
        moved, counted = int(changed.sum()), int(finite.sum())
        churn = moved / counted if counted else math.nan
        self.changes += moved
        self.counted += counted
        self.logger.record(f"{PREFIX}churn", churn)
        self.logger.record_mean(f"{PREFIX}churn_mean", churn)
        self.logger.record(f"{PREFIX}change_fraction",
                           self.changes / self.counted if self.counted else math.nan)
        self.logger.record(f"{PREFIX}update", self.update)


def move_tolerance(low, high) -> float:
    """The box analysis's default move tolerance of actions in ``[low, high]``."""
    width = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    return float(MOVE_TOLERANCE_FRACTION * width.mean())
