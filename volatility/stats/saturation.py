"""Saturation of a box actor, as a volatility measure: per update and action component, the
fraction of the probe actions within 1% of a bound of the run's action box, and the rule by which
``volatility analyze`` says that an actor saturated and stayed (``docs/analysis.md``, "DDPG
runs").

* An action component ``a`` of the box ``[low, high]`` (the run's
  :class:`~volatility.data.spaces.Box`, ``action_space.low/high``) is *saturated* when
  ``|a - low| <= 0.01 (high - low)`` or ``|high - a| <= 0.01 (high - low)`` (or beyond a bound);
  :func:`saturated_fraction` counts them over the probe states. A non-finite action (NaN, inf)
  is neither saturated nor counted: the fraction is over the finite actions of the update, NaN
  where none is finite. The definition is the trainer's (:mod:`agents.core.saturation`), so the
  progress line of ``volatility train`` shows the same number.
* **Saturated and stayed** (:func:`saturated_and_stayed`): on some component, the fraction is
  >= :data:`SATURATED` (0.9) at every analysed update from an update U to the last analysed
  update, over at least :data:`STAYED_UPDATES` (2) updates; updates where the fraction is
  undefined (no finite action) are skipped, neither breaking the stretch nor counting in it.
  U is the first analysed update after the component's last one below 0.9 (its first update
  if none is below; the earliest U over the components, ties: the first component); the
  fraction reported is the component's lowest from U to the last update.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr

from agents.core.saturation import SATURATION_MARGIN, near_bound, saturated_fraction
from volatility.data.records import printable

__all__ = ["SATURATION_MARGIN", "SATURATED", "STAYED_UPDATES", "near_bound",
           "saturated_fraction", "Saturation", "saturated_and_stayed", "saturation_note",
           "final_saturation"]

SATURATED = 0.9
"""The fraction of saturated probe actions from which an actor counts as saturated."""
STAYED_UPDATES = 2
"""The fewest analysed updates (with a defined fraction) of a stretch that stayed saturated."""


@dataclass(frozen=True)
class Saturation:
    """An actor that saturated and stayed (:func:`saturated_and_stayed`)."""

    update: int
    """U: the first update of the saturated stretch that lasts to the last update."""
    fraction: float
    """The lowest saturated fraction of the component from U to the last update."""
    component: str
    """The action component's name."""
    index: int
    """The component's index along ``action_dim``."""
    last_update: int
    """The last analysed update with a defined fraction."""


def saturated_and_stayed(fraction: np.ndarray, updates: np.ndarray, names,
                         threshold: float = SATURATED, fewest: int = STAYED_UPDATES
                         ) -> Saturation | None:
    """The rule of the module's docstring on ``fraction [update, action_dim]`` (the saturated
    fraction of one run; NaN: undefined) at ``updates``; ``names``: the components'. ``None``
    where no component saturated and stayed."""
    fraction = np.asarray(fraction, dtype=np.float64).reshape(len(updates), -1)
    updates = np.asarray(updates, dtype=np.int64)
    found = None
    for k in range(fraction.shape[1]):
        defined = np.flatnonzero(np.isfinite(fraction[:, k]))
        below = defined[fraction[defined, k] < threshold]
        stretch = defined[defined > below[-1]] if below.size else defined
        if stretch.size < max(1, fewest):
            continue
        start = int(updates[stretch[0]])
        if found is None or start < found.update:
            found = Saturation(start, float(fraction[stretch, k].min()), str(names[k]), k,
                               int(updates[stretch[-1]]))
    return found


def saturation_note(name: str, curves: xr.Dataset) -> str | None:
    """The line ``volatility analyze`` prints (among its notes) for a run whose actor saturated
    and stayed, from its per-update curves (:func:`volatility.stats.box.run_curves`); else
    ``None``."""
    if "saturated_fraction" not in curves:
        return None
    values = curves["saturated_fraction"].transpose("update", "action_dim")
    found = saturated_and_stayed(values.values, curves["update"].values,
                                 curves["action_dim"].values)
    if found is None:
        return None
    return (f"{printable(name)}: actor saturated from update {found.update} on (fraction "
            f"{found.fraction:.3f} of probe actions within {SATURATION_MARGIN:.0%} of a bound, "
            f"component {printable(found.component)}), and stayed (>= {SATURATED:g} on every "
            f"update to the last, {found.last_update})")


def final_saturation(run, until: int | None = None) -> np.ndarray | None:
    """Per action component, the saturated fraction of ``run``'s probe actions at its last
    recorded update (at a training step <= ``until`` where given); ``None`` where the run's
    decision space has no bounds to saturate at
    (:attr:`~volatility.data.spaces.DecisionSpace.saturation_record`), it keeps no decision
    records, or none is at or before ``until``."""
    space = run.decision_space
    records = run.decision_records
    if space.saturation_record is None or records is None:
        return None
    steps = np.asarray(records["step"].values, dtype=np.int64)
    rows = np.flatnonzero(steps <= until) if until is not None else np.arange(steps.size)
    if rows.size == 0:
        return None
    last = records[space.saturation_record].isel(update=int(rows[-1]))
    return space.saturated_fraction(last.transpose("action_dim", ...).values)
