"""Saturation of a box actor: how many of its actions sit at a bound of the action box.

One definition for the trainer's progress line (:mod:`agents.algorithms.ddpg`) and the
analysis (``volatility.stats.saturation``, ``docs/analysis.md``): an action component ``a`` of
a box ``[low, high]`` is *saturated* when it is within :data:`SATURATION_MARGIN` of the
component's width of a bound, ``a - low <= m (high - low)`` or ``high - a <= m (high - low)``
(an action outside the box counts too: a clipped actor's). A non-finite action (NaN, inf) is
neither saturated nor counted: the fraction is over the finite actions only, NaN where none is
finite.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["SATURATION_MARGIN", "near_bound", "saturated_fraction"]

SATURATION_MARGIN = 0.01
"""Within this fraction of a component's width of a bound, an action is saturated (1%: a tanh
actor's pre-activation beyond about 2.6)."""


def _bounds(low: Sequence[float], high: Sequence[float], axis: int, ndim: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    shape = [1] * ndim
    shape[axis] = -1
    lo = np.asarray(low, dtype=np.float64).reshape(shape)
    hi = np.asarray(high, dtype=np.float64).reshape(shape)
    return lo, hi, SATURATION_MARGIN * (hi - lo)


def near_bound(actions: np.ndarray, low: Sequence[float], high: Sequence[float],
               axis: int = 0) -> np.ndarray:
    """Per entry of ``actions`` (components along ``axis``): whether it is within
    :data:`SATURATION_MARGIN` of its component's width of ``low`` or ``high`` (bool; False
    where not finite)."""
    values = np.asarray(actions, dtype=np.float64)
    axis = axis % values.ndim
    lo, hi, margin = _bounds(low, high, axis, values.ndim)
    with np.errstate(invalid="ignore"):
        return np.isfinite(values) & ((values - lo <= margin) | (hi - values <= margin))


def saturated_fraction(actions: np.ndarray, low: Sequence[float], high: Sequence[float],
                       axis: int = 0, over: int | tuple[int, ...] = -1) -> np.ndarray:
    """The fraction of the finite entries of ``actions`` along ``over`` (the states) that are
    saturated (:func:`near_bound`; components along ``axis``), float64; NaN where no entry is
    finite. ``actions [A, P]`` with the defaults gives one fraction per component."""
    values = np.asarray(actions, dtype=np.float64)
    near = near_bound(values, low, high, axis).sum(over)
    finite = np.isfinite(values).sum(over)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(finite > 0, near / np.maximum(finite, 1), np.nan)


def episode_saturation(decisions: list, low: Sequence[float], high: Sequence[float]) -> dict:
    """What a box learner's episode reports for the progress line
    (:attr:`agents.core.learner.EpisodeResult.extra`): ``{"saturated_fraction": [f]}``, ``f``
    the highest over the action components of the saturated fraction of the probe actions at
    the episode's last update (its decision record ``action [1, A, P]``; NaN where none is
    finite); ``{}`` for an episode without updates."""
    if not decisions:
        return {}
    fraction = saturated_fraction(np.asarray(decisions[-1]["action"][0]), low, high)
    finite = fraction[np.isfinite(fraction)]
    return {"saturated_fraction": [float(finite.max()) if finite.size else float("nan")]}
