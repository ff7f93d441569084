"""Windows: which updates of a run an analysis looks at, selected from its own records.

* ``"solved"``: the paper's Figure 6d protocol, from the first solving evaluation (and training
  step 1e5) to the end;
* ``"all"``: every complete update;
* ``(step_a, step_b)`` or ``"A:B"``: the updates made at training steps in that range.
"""

from __future__ import annotations

import math

import numpy as np

from volatility.data.runs import Run

__all__ = ["select_window", "with_weights", "parse_window", "window_spec",
           "first_solved_update", "Window", "NeverSolvedError", "EmptyWindowError",
           "SOLVED_MIN_STEP"]

Window = str | tuple[float, float]
SOLVED_MIN_STEP = 100_000
"""The paper's Figure 6d counts changes only after 1e5 training steps (and after solving)."""

class NeverSolvedError(ValueError):
    """The run never solved the task, so it has no ``solved`` window; leave it out, report it."""


class EmptyWindowError(ValueError):
    """The window holds fewer than the two updates needed to see a decision change."""



def parse_window(text: str) -> Window:
    """``solved``, ``all`` or ``A:B`` (training steps, either end may be left out) -> a window."""
    token = str(text).strip().lower()
    if token in ("solved", "all"):
        return token
    parts = token.split(":")
    hint = "use solved, all or STEP_A:STEP_B (e.g. 1e5:3e5)"
    if len(parts) != 2:
        raise ValueError(f"malformed window {text!r}: {hint}")
    try:
        low = float(parts[0]) if parts[0].strip() else 0.0
        high = float(parts[1]) if parts[1].strip() else math.inf
    except ValueError:
        raise ValueError(f"malformed window {text!r}: {hint}") from None
    if math.isnan(low) or math.isnan(high):
        raise ValueError(f"window {text!r}: nan is not a training step; {hint}")
    if math.isinf(low) or high == -math.inf:
        raise ValueError(f"window {text!r}: give finite training steps (leave the end out for "
                         "an open window, e.g. 1e5:)")
    if low > high:
        raise ValueError(f"window {text!r} needs STEP_A <= STEP_B: give the smaller step first")
    return (low, high)


def window_spec(window: Window) -> str:
    """A window as the string :func:`parse_window` reads back."""
    if isinstance(window, str):
        return window
    low, high = window
    def show(v: float) -> str:
        if math.isinf(v):
            return ""
        return str(int(v)) if float(v).is_integer() and abs(v) < 1e16 else repr(float(v))
    return f"{show(low)}:{show(high)}"


def first_solved_update(run: Run) -> int | None:
    """The checkpoint of the run's first solving evaluation (``None`` if it never solved)."""
    ev = run.evaluations
    hits = np.flatnonzero(ev["solved"].values)
    if hits.size == 0:
        return None
    first = hits[0]
    update = int(ev["update"].values[first])
    if update < 0:  # a writer that does not record it: the last update made by that step
        update = int(np.searchsorted(run.steps, ev["step"].values[first], side="right")) - 1
    return max(update, 0)


def select_window(run: Run, window: Window = "solved",
                  min_step: int = SOLVED_MIN_STEP) -> np.ndarray:
    """The update indices of a run's analysis window (int64, ascending).

    * ``"solved"``: the paper's Figure 6d protocol: from the later of the first solving update
      (the ``update`` of the first evaluation with ``solved`` true) and the first update at
      training step >= ``min_step``, to the last complete update. A run that never solved
      raises :class:`NeverSolvedError`.
    * ``(step_a, step_b)``: the updates whose training step lies in ``[step_a, step_b]``.
    * ``"all"``: every complete update. A string ``"A:B"`` is parsed by :func:`parse_window`.

    A window with fewer than two updates raises :class:`EmptyWindowError`.
    """
    if isinstance(window, str) and window not in ("solved", "all"):
        window = parse_window(window)
    steps = run.steps
    n = len(steps)
    last = f"its last complete update is {n - 1} (step {steps[-1]})"
    if window == "all":
        index = np.arange(n, dtype=np.int64)
        why = f"{run.name} has {n} complete update(s)"
    elif window == "solved":
        solved = first_solved_update(run)
        if solved is None:
            raise NeverSolvedError(
                f"{run.name} never solved (no evaluation return >= {run.solved_threshold:g}), "
                "so it has no 'solved' window; it is left out")
        start = max(solved, int(np.searchsorted(steps, min_step, side="left")))
        index = np.arange(start, n, dtype=np.int64)
        why = (f"{run.name} first solved at update {solved}; the window starts at step "
               f">= {min_step:g} and {last}")
    else:
        try:
            low, high = window
        except (TypeError, ValueError):
            raise ValueError(f"unknown window {window!r}: use 'solved', 'all' or "
                             "(step_a, step_b)") from None
        if low > high:
            raise ValueError(f"window ({low}, {high}) needs step_a <= step_b")
        index = np.flatnonzero((steps >= low) & (steps <= high)).astype(np.int64)
        why = (f"{run.name} has {index.size} update(s) with steps in [{low:g}, {high:g}]; "
               f"{last}")
    if index.size < 2:
        raise EmptyWindowError(f"the window {window_spec(window)!r} is empty (fewer than two "
                               f"updates): {why}; choose another --window or train longer")
    return index


def with_weights(run: Run, index: np.ndarray, window: Window = "solved") -> np.ndarray:
    """The updates of ``index`` (a window of ``run``) whose full weights are kept: all of them
    unless the run keeps weights only every ``checkpoint_every`` > 1 updates (its decision
    records hold the others). Raises :class:`EmptyWindowError` when fewer than two are left."""
    if run.has_weights(index):
        return index
    kept = index[np.isin(index, run.weight_updates)]
    if kept.size < 2:
        raise EmptyWindowError(
            f"{run.name} keeps weights every {run.checkpoint_every} updates and the window "
            f"{window_spec(window)!r} holds {kept.size} of them (of its {index.size} updates), "
            "fewer than the two a decision change needs: choose a longer --window")
    return kept

