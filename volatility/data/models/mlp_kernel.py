"""A compiled kernel: ensemble-decision changes over many 2-D slices of state space at once.

A movie that follows the agent needs, for every frame, the decision-change counts over a slice
through the agent's current state: frames x updates x members x actions x cells evaluations of
a Q-network (about 1e10 for 120 frames of a 20-member run over its 1000-update ``solved``
window). This kernel evaluates the one-hidden-layer, action-input networks of the swing-up
(the fast path of the ``mlp`` decision model, :mod:`volatility.data.models.mlp`) over all of
them in one fused pass: the first layer as an outer sum of per-row, per-column, per-action and
per-frame vectors, the hidden units, each member's greedy action, the ensemble vote of
:func:`agents.algorithms.crowdq.vote` and the comparison with the previous update, without
materialising any Q-value array.

A member whose Q at a cell is not finite (NaN or inf: a diverged member) casts no vote there and
is left out of the tie's mean, the rule of :func:`volatility.stats.metrics.ensemble_decision`; a
cell where no member is finite has no decision (:data:`NO_DECISION`, a change against every
decision, itself included, as a NaN decision is in metrics' change counts). The loops are
compiled with every fast-math flag but ``nnan`` and ``ninf`` (:data:`FASTMATH`), so that a NaN
stays a NaN and the finiteness test is kept; the flags left out do not change the arithmetic of
finite values (the same bits as with all of them).

``tanh`` is a rational approximation that the compiler can vectorise (numba's ``math.tanh`` is
a scalar library call): ``x P(x^2) / Q(x^2)`` with ``x`` clipped to [-9, 9], fitted (minimax,
Lawson iterations) for this module. In float32 its largest error is 3.5e-7 against 5.5e-8 for
``torch.tanh``; decisions can differ from the torch path only where two actions' Q-values lie
within about 1e-5 of each other (tests/test_slices.py measures the agreement).

The machine code is cached beside this file like the simulator's (``agents.tasks.swingup.physics``).
"""

from __future__ import annotations

import math
import warnings

import numba
import numpy as np

from agents.core.nets import ACTIVATIONS as _ACTIVATION_TABLE

__all__ = ["slice_decision_changes", "KERNEL_CODES", "tanh_approx", "NO_DECISION",
           "NO_PREVIOUS", "FASTMATH"]

NO_DECISION = -2
"""The decision index of a cell where no member's Q is finite
(:data:`volatility.stats.slices.NO_DECISION`)."""
NO_PREVIOUS = -1
"""The ``previous`` index before the first update: nothing to compare with."""
FASTMATH = frozenset({"nsz", "arcp", "contract", "afn", "reassoc"})
"""LLVM's fast-math flags but ``nnan`` and ``ninf``: with those, a NaN test folds to false."""

_BRANCHES = {"identity": 0, "tanh": 1, "relu": 2}
"""The kernel's activation branches (integer codes inside the compiled loop)."""
KERNEL_CODES = {name: _BRANCHES[name] for name in _ACTIVATION_TABLE if name in _BRANCHES}
"""Activation name -> kernel code, for the names of :data:`agents.core.nets.ACTIVATIONS` (the
one activation table) that the kernel has; other activations take the general path."""

# tanh(x) ~ x * P(x^2) / Q(x^2) on |x| <= 9 (beyond 9, tanh rounds to +-1 in float32).
_P0, _P1, _P2, _P3 = 1.0, 0.1385316401720047, 0.00409075990319252, 3.292720430181362e-05
_P4, _P5, _P6 = 4.5510741841781055e-08, -3.14668568979215e-11, 2.5434507134442473e-14
_Q0, _Q1, _Q2 = 1.0, 0.4718649685382843, 0.02804575487971306
_Q3, _Q4 = 0.00043443392496556044, 1.6642006812617183e-06
_LIMIT = 9.0


def _jit(**options):
    def wrap(function):
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError as error:  # no writable cache directory
            warnings.warn(f"{error}: the movie kernel is compiled without a cache",
                          RuntimeWarning, stacklevel=2)
            return numba.njit(**options)(function)
    return wrap


@_jit(fastmath=set(FASTMATH), inline="always")
def _tanh(x):
    x = min(max(x, np.float32(-_LIMIT)), np.float32(_LIMIT))
    z = x * x
    p = (((((np.float32(_P6) * z + np.float32(_P5)) * z + np.float32(_P4)) * z
           + np.float32(_P3)) * z + np.float32(_P2)) * z + np.float32(_P1)) * z + np.float32(_P0)
    q = (((np.float32(_Q4) * z + np.float32(_Q3)) * z + np.float32(_Q2)) * z
         + np.float32(_Q1)) * z + np.float32(_Q0)
    return x * p / q


@_jit(fastmath=set(FASTMATH))
def _tanh_array(x):
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = _tanh(x[i])
    return out


def tanh_approx(x: np.ndarray) -> np.ndarray:
    """The kernel's ``tanh`` on a float32 array (for tests and for checking its accuracy)."""
    flat = np.ascontiguousarray(x, dtype=np.float32).reshape(-1)
    return _tanh_array(flat).reshape(np.shape(x))


@_jit(parallel=True, fastmath=set(FASTMATH))
def _changes(frame_part, row_part, action_part, column_part, w_out, b_out, activation,
             previous, counts):
    n_updates, members, frames, hidden = frame_part.shape
    rows = row_part.shape[2]
    n_actions = action_part.shape[2]
    columns = column_part.shape[3]
    for task in numba.prange(frames * rows):
        f = task // rows
        k = task % rows
        q = np.empty((n_actions, columns), np.float32)
        votes = np.empty((n_actions, columns), np.int32)
        q_sum = np.empty((n_actions, columns), np.float32)
        for u in range(n_updates):
            votes[:] = 0
            q_sum[:] = 0
            for m in range(members):
                q[:] = b_out[u, m]
                for j in range(hidden):
                    line = frame_part[u, m, f, j] + row_part[u, m, k, j]
                    w = w_out[u, m, j]
                    for a in range(n_actions):
                        pre = line + action_part[u, m, a, j]
                        if activation == 1:
                            for i in range(columns):
                                q[a, i] += w * _tanh(pre + column_part[u, m, j, i])
                        elif activation == 2:
                            for i in range(columns):
                                q[a, i] += w * max(pre + column_part[u, m, j, i], np.float32(0))
                        else:
                            for i in range(columns):
                                q[a, i] += w * (pre + column_part[u, m, j, i])
                # Each member votes for its greedy action (ties to the lowest index), where
                # its Q-values are finite (else it casts no vote and is left out of the mean) ...
                for i in range(columns):
                    finite = True
                    for a in range(n_actions):
                        if not math.isfinite(q[a, i]):
                            finite = False
                    if not finite:
                        continue
                    best = 0
                    for a in range(1, n_actions):
                        if q[a, i] > q[best, i]:
                            best = a
                    votes[best, i] += 1
                    for a in range(n_actions):
                        q_sum[a, i] += q[a, i]
                # Stop early once every cell's vote is decided: the leader is ahead of every
                # other action by more than the members still to vote (so no tie can follow).
                remaining = members - m - 1
                if remaining > 0 and 2 * (m + 1) > members:
                    decided = True
                    for i in range(columns):
                        top = 0
                        for a in range(1, n_actions):
                            if votes[a, i] > votes[top, i]:
                                top = a
                        for a in range(n_actions):
                            if a != top and votes[top, i] <= votes[a, i] + remaining:
                                decided = False
                        if not decided:
                            break
                    if decided:
                        break
            # ... the most votes win; a tie goes to the higher mean Q, then the lower index;
            # no vote at all, no decision (a change against anything).
            for i in range(columns):
                best = 0
                cast = votes[0, i]
                for a in range(1, n_actions):
                    cast += votes[a, i]
                    if votes[a, i] > votes[best, i] or (votes[a, i] == votes[best, i]
                                                        and q_sum[a, i] > q_sum[best, i]):
                        best = a
                if cast == 0:
                    best = NO_DECISION
                before = previous[f, k, i]
                if before != NO_PREVIOUS and (before != best or best == NO_DECISION):
                    counts[f, k, i] += 1
                previous[f, k, i] = best


def slice_decision_changes(frame_part: np.ndarray, row_part: np.ndarray, action_part: np.ndarray,
                           column_part: np.ndarray, w_out: np.ndarray, b_out: np.ndarray,
                           activation: str, previous: np.ndarray, counts: np.ndarray) -> None:
    """Add one chunk of consecutive updates' decision changes to ``counts``, in place.

    The first layer's pre-activation of member ``m`` at update ``u``, frame ``f``, action ``a``
    and grid cell ``(k, i)`` is ``frame_part[u, m, f] + row_part[u, m, k] + action_part[u, m, a]
    + column_part[u, m, :, i]`` (vectors over the hidden units: the bias and the fixed state
    variables, the vertical axis, the action and the horizontal axis); ``w_out [U, M, H]`` and
    ``b_out [U, M]`` are the output layer. ``previous [F, n2, n1]`` (int8) holds the decision
    index of the update before the chunk (:data:`NO_PREVIOUS` for none) and is left holding the
    chunk's last (:data:`NO_DECISION` where no member's Q is finite); ``counts [F, n2, n1]``
    (int32) is incremented where consecutive decisions differ (a :data:`NO_DECISION` always).
    """
    f32 = [np.ascontiguousarray(a, dtype=np.float32)
           for a in (frame_part, row_part, action_part, column_part, w_out, b_out)]
    if previous.dtype != np.int8 or counts.dtype != np.int32:
        raise TypeError("previous must be int8 and counts int32")
    if not (previous.flags.c_contiguous and counts.flags.c_contiguous):
        raise ValueError("previous and counts must be C-contiguous (they are updated in place)")
    if activation not in KERNEL_CODES:
        raise ValueError(f"the kernel has no activation {activation!r}; it has "
                         f"{', '.join(KERNEL_CODES)}")
    _changes(*f32, KERNEL_CODES[activation], previous, counts)
