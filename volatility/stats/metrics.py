"""Decision-space metrics: pure functions on DataArrays (the windows of updates they are taken
over are :mod:`volatility.data.windows`).

Decisions are *action values* (-1, 0, +1 for the swing-up, taken from the ``action``
coordinate), never indices, so they read the same whatever the action order. Definitions
(``docs/analysis.md``):

* greedy action: argmax_a Q(s, a) of one member (ties to the first action);
* ensemble decision: :func:`agents.algorithms.crowdq.vote`, the very code that chose actions in
  training;
* majority size: members whose greedy action equals the ensemble decision;
* decision changes: consecutive pairs of updates whose decision differs at a cell;
* change fraction: decision changes / number of pairs;
* policy churn: per update, the fraction of cells whose decision changed since the previous one.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
import xarray as xr

from agents.algorithms.crowdq import vote
from volatility.data.runs import Run, RunError
from volatility.stats.qvalues import Updates, q_values_at_states, resolve_updates

__all__ = [
    "check_dims",
    "record_rows",
    "read_records",
    "greedy_actions",
    "probe_decisions",
    "recorded_decisions",
    "vote_greedy",
    "SOURCES",
    "ensemble_decision",
    "majority_size",
    "decision_changes",
    "change_fraction",
    "policy_churn",
    "policy_churn_on_states",
]

_VOTE_BLOCK = 1 << 22
"""Q-values voted on at once: bounds vote()'s temporaries (an int64 one-hot the size of q)."""


# --- decisions --------------------------------------------------------------------------------


def check_dims(q: xr.DataArray, *dims: str) -> None:
    """ValueError unless ``q`` has every dimension of ``dims``."""
    missing = [d for d in dims if d not in q.dims]
    if missing:
        raise ValueError(f"expected a DataArray with dimensions {', '.join(dims)}; it lacks "
                         f"{', '.join(missing)} (it has {', '.join(map(str, q.dims))})")


def _action_values(q: xr.DataArray) -> np.ndarray:
    if "action" in q.coords:
        return np.asarray(q["action"].values)
    return np.arange(q.sizes["action"])


def _without(q: xr.DataArray, *dims: str) -> xr.DataArray:
    """``q`` with ``dims`` taken out (and the coordinates along them dropped)."""
    return q.isel({d: 0 for d in dims}, drop=True)


def _result(template: xr.DataArray, values: np.ndarray, name: str, long_name: str
            ) -> xr.DataArray:
    return xr.DataArray(values, dims=template.dims, coords=template.coords, name=name,
                        attrs={"long_name": long_name})


def _values_at(q: xr.DataArray, index: np.ndarray) -> np.ndarray:
    """The action values of action indices ``index``; NaN where the index is -1 (no finite
    member: no greedy action, no decision), the values then as floats."""
    values = _action_values(q)
    if not index.size or index.min() >= 0:
        return values[index]
    out = values.astype(np.float64)[np.maximum(index, 0)]
    out[index < 0] = np.nan
    return out


def _greedy(q: xr.DataArray) -> xr.DataArray:
    """Each member's greedy action index (``action`` dropped); ties to the first action; -1
    where the member's Q-values are not all finite (it has no greedy action there).

    NumPy's argmax along the action axis in place (no transposed copy) picks the same index as
    torch's argmax in :func:`agents.algorithms.crowdq.vote`: the first maximum.
    """
    values = q.values
    axis = q.get_axis_num("action")
    index = np.argmax(values, axis=axis)
    if values.dtype.kind == "f":
        finite = np.isfinite(values).all(axis=axis)
        if not finite.all():
            index = np.where(finite, index, -1)
    return _result(_without(q, "action"), index, "greedy_index", "greedy action index")


def greedy_actions(q: xr.DataArray | Run, states: np.ndarray | None = None,
                   updates: Updates = None, *, source: str = "auto") -> xr.DataArray:
    """Each member's greedy action argmax_a Q, as an action value; ``action`` dimension removed.

    Ties go to the first action, as in training; a member whose Q-values at a cell are not all
    finite (NaN or inf: a diverged member) has no greedy action there: NaN. Given Q-values (a
    DataArray with an ``action`` dimension), their greedy actions. Given a run, its members'
    greedy actions ``(update, member, state)`` at ``states`` (evaluated from the weights), or, with
    ``states=None``, on the run's probe set (``probe_state`` of its decision records), read
    from the records or the weights as ``source`` says (:func:`probe_decisions`).
    """
    if isinstance(q, Run):
        run = q
        if states is None:
            return probe_decisions(run, updates, source=source)["greedy_action"]
        values = q_values_at_states(run, states, updates)
        return greedy_actions(values)
    check_dims(q, "action")
    index = _greedy(q)
    return index.copy(data=_values_at(q, index.values)).rename("greedy_action").assign_attrs(
        long_name="greedy action")


SOURCES = ("auto", "weights", "records")
"""Where :func:`probe_decisions` reads members' greedy actions: ``weights`` (evaluating the
decision model), ``records`` (``decisions.zarr``), or ``auto`` (the weights where every update
asked for has them, else the records)."""


def vote_greedy(greedy: np.ndarray, n_actions: int, q_mean: np.ndarray | None = None
                ) -> np.ndarray:
    """The ensemble decision index from greedy action indices ``[..., member]``.

    The training vote (:func:`agents.algorithms.crowdq.vote`) from the votes alone: the most
    votes win; a tie goes to the tied action with the highest ``q_mean [..., action]`` (the mean
    Q over members, where known), then to the lowest index.
    """
    greedy = np.asarray(greedy)
    counts = np.stack([(greedy == a).sum(-1) for a in range(n_actions)], axis=-1)
    top = counts == counts.max(-1, keepdims=True)
    if q_mean is None:
        return np.argmax(top, axis=-1)
    return np.argmax(np.where(top, np.asarray(q_mean, dtype=np.float32), -np.inf), axis=-1)


def _probe_coords(run: Run, index: np.ndarray, steps: np.ndarray, probe: np.ndarray) -> dict:
    coords: dict = {"update": index, "step": ("update", steps),
                    "member": np.arange(run.ensemble_size), "state": np.arange(len(probe))}
    for k, name in enumerate(run.state_variables):
        coords[name] = ("state", probe[:, k].astype(np.float64))
    return coords


def record_rows(run: Run, index: np.ndarray) -> np.ndarray:
    """The rows of ``decisions.zarr`` holding the updates ``index`` (ValueError if one has
    none)."""
    kept = np.asarray(run.decision_records["update"].values, dtype=np.int64)
    rows = np.searchsorted(kept, index)
    absent = (rows >= len(kept)) | (kept[np.minimum(rows, len(kept) - 1)] != index)
    if absent.any():
        raise ValueError(f"update {int(index[absent][0])} of {run.name} has no decision record "
                         "(records are kept every "
                         f"{run.meta['decision_records'].get('every', 1)} updates)")
    return rows


def read_records(run: Run, index: np.ndarray, rows: np.ndarray | None = None) -> xr.Dataset:
    """The decision records of the updates ``index`` (at ``rows``, default
    :func:`record_rows`): a plain zarr slice where the rows are consecutive. Every space's
    probe reader reads through it (:func:`probe_decisions`,
    :func:`volatility.stats.box.probe_policy`)."""
    rows = record_rows(run, index) if rows is None else rows
    selection: slice | np.ndarray = rows
    if rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
        selection = slice(int(rows[0]), int(rows[0]) + rows.size)
    return run.decision_records.isel(update=selection)


def _indices(run: Run, part: xr.Dataset, name: str, index: np.ndarray) -> np.ndarray:
    """The recorded action indices ``name`` (int64), refused in one :class:`RunError` line
    (the run, the array, the value) where one lies outside the action set."""
    values = np.asarray(part[name].values)
    n = len(run.actions)
    if values.dtype.kind not in "biu":
        raise RunError(f"{run.name}: decisions.zarr/{name} is of {values.dtype}, not action "
                       "indices (integers): fix the writer and record the run again")
    values = values.astype(np.int64)
    bad = (values < 0) | (values >= n)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise RunError(f"{run.name}: decisions.zarr/{name} holds action index {values[at]} at "
                       f"update {int(index[at[0]])}, outside 0..{n - 1} (the {n} actions of "
                       "action_space.values): fix the writer and record the run again")
    return values


def _from_records(run: Run, index: np.ndarray, rows: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Recorded greedy indices ``[U, M, P]``, steps ``[U]`` and decision indices ``[U, P]``."""
    part = read_records(run, index, rows)
    greedy = _indices(run, part, "greedy", index)
    steps = np.asarray(part["step"].values, dtype=np.int64)
    if "decision" in part:  # the vote as the learner cast it
        return greedy, steps, _indices(run, part, "decision", index)
    q_mean = None
    if "q" in part:  # (update, member, action, probe) -> mean over members (update, probe, A)
        q = np.asarray(part["q"].values, dtype=np.float32)
        q_mean = np.moveaxis(q.mean(1), 1, -1)
    chosen = vote_greedy(np.moveaxis(greedy, 1, -1), len(run.actions), q_mean)
    return greedy, steps, np.asarray(chosen, dtype=np.int64)


def recorded_decisions(run: Run, updates: Updates = None, chunk: int | None = None
                       ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The decision records of ``updates`` (default every recorded one), a chunk of updates at
    a time: ``(updates [c], steps [c], greedy [c, M, P], decision [c, P])``, action indices.

    ``decision`` is the recorded ``decision`` (the learner's vote) where the run records it,
    else :func:`vote_greedy` of the recorded greedy actions (ties by the recorded ``q``).
    ``chunk``: updates per piece (default: about 32 MiB of records).
    """
    records = run.decision_records
    if records is None:
        raise ValueError(f"{run.name} keeps no decision records")
    if updates is None:
        index = np.asarray(records["update"].values, dtype=np.int64)
    else:
        index = resolve_updates(run, updates)
    rows = record_rows(run, index)
    per_update = 8 * records.sizes["probe"] * (run.ensemble_size + 1)
    size = int(chunk) if chunk else max(1, (32 << 20) // per_update)
    for start in range(0, len(index), size):
        part = slice(start, start + size)
        greedy, steps, decision = _from_records(run, index[part], rows[part])
        yield index[part], steps, greedy, decision


def probe_decisions(run: Run, updates: Updates = None, *, source: str = "auto",
                    chunk: int | None = None) -> xr.Dataset:
    """Members' greedy actions, the ensemble decision and its majority on the run's probe set.

    The probe set is the ``probe_state`` of the run's decision records (``decisions.zarr``).
    With ``source="weights"`` the decision model is evaluated there (the decision is the
    training vote on the Q-values); with ``"records"`` the recorded greedy actions are read
    (the decision is the recorded ``decision``, the learner's own vote, where the run keeps it,
    else :func:`vote_greedy` of them, ties broken by the recorded ``q`` where it is kept);
    ``"auto"`` reads the weights when every update asked for has them, so a run that keeps
    weights only every k > 1 updates is read from its records. ``updates`` default:
    every recorded update.

    Returns a Dataset over ``(update, member, state)``: ``greedy_action``, ``decision`` and
    ``majority_size`` (as :func:`greedy_actions`, :func:`ensemble_decision` and
    :func:`majority_size`), coordinates ``update``, ``step`` and the probe states' values;
    attrs ``source`` (what was read) and ``run``. :func:`decision_changes`,
    :func:`change_fraction` and :func:`policy_churn` take its ``decision``.
    """
    if source not in SOURCES:
        raise ValueError(f"source {source!r}: use one of {', '.join(SOURCES)}")
    records = run.decision_records
    if records is None:
        raise ValueError(f"{run.name} keeps no decision records, so it has no probe set; give "
                         "states (volatility.greedy_actions(run, states=...))")
    probe = np.asarray(records["probe_state"].values, dtype=np.float32)
    if updates is None:
        index = np.asarray(records["update"].values, dtype=np.int64)
    else:
        index = resolve_updates(run, updates)
    if source == "auto":
        source = "weights" if run.has_weights(index) else "records"
    actions = np.asarray(run.actions, dtype=np.float64)
    if np.all(actions == np.round(actions)):  # as the action coordinate of q_values
        actions = actions.astype(np.int64)
    if source == "weights":
        q = q_values_at_states(run, probe, index, chunk)
        decision = ensemble_decision(q)
        greedy = greedy_actions(q)
        steps = np.asarray(q["step"].values, dtype=np.int64)
        majority = majority_size(q, decision)
        greedy_values, decision_values = greedy.values, decision.values
        majority_values = majority.values
    else:
        greedy_index, steps, chosen = _from_records(run, index)  # [U, M, P], [U], [U, P]
        greedy_values = actions[greedy_index]
        decision_values = actions[chosen]
        majority_values = (greedy_index == chosen[:, None, :]).sum(1).astype(np.int64)
    coords = _probe_coords(run, index, steps, probe)
    return xr.Dataset(
        {"greedy_action": (("update", "member", "state"), greedy_values,
                           {"long_name": "greedy action"}),
         "decision": (("update", "state"), decision_values, {"long_name": "ensemble decision"}),
         "majority_size": (("update", "state"), majority_values,
                           {"long_name": "members agreeing with the ensemble decision"})},
        coords=coords, attrs={"source": source, "run": run.name})


def _finite_vote(q: np.ndarray, voting: np.ndarray) -> np.ndarray:
    """The training vote on cells ``q [n, member, action]`` among the members ``voting [n,
    member]`` only (those whose Q-values there are finite): the most votes win, a tie goes to
    the highest mean Q over the voting members, then to the lowest index; -1 where none votes.
    """
    n_actions = q.shape[-1]
    greedy = np.argmax(np.where(voting[..., None], q, -np.inf), axis=-1)
    counts = np.stack([((greedy == a) & voting).sum(-1) for a in range(n_actions)], axis=-1)
    top = counts == counts.max(-1, keepdims=True)
    n_voting = voting.sum(-1)
    mean = np.where(voting[..., None], q, 0).sum(-2) / np.maximum(n_voting, 1)[:, None]
    chosen = np.argmax(np.where(top, mean, -np.inf), axis=-1)
    chosen[n_voting == 0] = -1
    return chosen


def _decision_index(q: xr.DataArray) -> np.ndarray:
    """:func:`agents.algorithms.crowdq.vote` on ``q`` ordered ``[..., member, action]``, in
    blocks of cells; where a member's Q-values are not all finite it does not vote
    (:func:`_finite_vote`; -1 where no member does)."""
    values = np.ascontiguousarray(q.values)
    members, actions = values.shape[-2:]
    flat = torch.from_numpy(values.reshape(-1, members, actions))
    out = torch.empty(flat.shape[0], dtype=torch.int64)
    step = max(1, _VOTE_BLOCK // (members * actions))
    for start in range(0, flat.shape[0], step):
        out[start:start + step] = vote(flat[start:start + step])
    index = out.numpy()
    if values.dtype.kind == "f":
        voting = np.isfinite(values.reshape(-1, members, actions)).all(-1)
        cells = np.flatnonzero(~voting.all(-1))
        if cells.size:
            index[cells] = _finite_vote(values.reshape(-1, members, actions)[cells],
                                        voting[cells])
    return index.reshape(values.shape[:-2])


def ensemble_decision(q: xr.DataArray) -> xr.DataArray:
    """The ensemble's decision per cell (and update): the training vote, as an action value.

    Every member votes for its greedy action; the most votes win; a tie between actions goes to
    the highest mean Q over members, then to the first action
    (:func:`agents.algorithms.crowdq.vote`). A member whose Q-values at a cell are not all
    finite (NaN or inf: a diverged member) does not vote there, and the mean of a tie is over
    the members that vote; a cell where no member's Q is finite has no decision: NaN (the
    result is then of floats). ``member`` and ``action`` dimensions removed.
    """
    check_dims(q, "member", "action")
    ordered = q.transpose(..., "member", "action")
    index = _decision_index(ordered)
    return _result(_without(ordered, "member", "action"), _values_at(q, index), "decision",
                   "ensemble decision")


def majority_size(q: xr.DataArray, decision: xr.DataArray | None = None) -> xr.DataArray:
    """Members whose greedy action equals the ensemble decision, per cell (and update).

    ``decision`` is :func:`ensemble_decision` of ``q`` when already at hand (saves a vote). A
    member without finite Q at a cell is not counted there (it has no greedy action); a cell
    without a finite member has majority 0.
    """
    check_dims(q, "member", "action")
    if decision is None:
        decision = ensemble_decision(q)
    greedy = _greedy(q)
    # Compare values by position, with the dimensions matched by name.
    chosen = decision.transpose(*[d for d in greedy.dims if d != "member"]).values
    greedy_values = _values_at(q, np.moveaxis(greedy.values, greedy.get_axis_num("member"), -1))
    agree = (greedy_values == chosen[..., None]).sum(-1).astype(np.int64)
    template = _without(greedy, "member")
    return _result(template, agree, "majority_size", "members agreeing with the ensemble decision")


# --- how decisions move -----------------------------------------------------------------------


def _changed(decisions: xr.DataArray, dim: str) -> xr.DataArray:
    """Whether each element differs from the previous one along ``dim`` (from the second on)."""
    check_dims(decisions, dim)
    n = decisions.sizes[dim]
    if n < 2:
        raise ValueError(f"need at least two entries along {dim!r} to see a change, got {n}")
    later = decisions.isel({dim: slice(1, None)})
    earlier = decisions.isel({dim: slice(None, -1)})
    # Compare by position: xarray would otherwise align the two by their (different) labels.
    return later.copy(data=np.asarray(later.values != earlier.values))


def decision_changes(decisions: xr.DataArray, dim: str = "update") -> xr.DataArray:
    """Per cell: how many consecutive pairs along ``dim`` have different decisions."""
    changes = _changed(decisions, dim).sum(dim).astype(np.int64)
    changes.attrs = {"long_name": f"decision changes along {dim}"}
    return changes.rename("decision_changes")


def change_fraction(decisions: xr.DataArray, dim: str = "update") -> xr.DataArray:
    """Per cell: decision changes / number of consecutive pairs along ``dim``."""
    fraction = decision_changes(decisions, dim) / (decisions.sizes[dim] - 1)
    fraction.attrs = {"long_name": f"fraction of consecutive {dim}s changing the decision"}
    return fraction.rename("change_fraction")


def policy_churn(decisions: xr.DataArray, dim: str = "update") -> xr.DataArray:
    """Per ``dim`` entry from the second on: the fraction of cells whose decision changed.

    Schaul et al. (2022)'s policy churn (CHAIN's greedy-action deviation) measured on the cells;
    the coordinates are those of the later entry of each pair.
    """
    changed = _changed(decisions, dim)
    others = [d for d in changed.dims if d != dim]
    churn = changed.mean(others) if others else changed.astype(np.float64)
    churn.attrs = {"long_name": f"fraction of cells whose decision changed since the previous "
                                f"{dim}"}
    return churn.rename("churn")


def policy_churn_on_states(run: Run, updates: Updates = None, n_states: int = 1000,
                           seed: int = 0, chunk: int | None = None) -> xr.DataArray:
    """:func:`policy_churn` of the ensemble decision on states the agent visited.

    ``n_states`` states are drawn without replacement (reproducibly, from ``seed``) from the
    complete transitions of the run's replay memory (``replay.zarr`` ``state``).
    """
    index = resolve_updates(run, updates)
    replay = run.replay
    n_transitions = replay.sizes.get("transition", 0)
    if n_transitions == 0:
        raise ValueError(f"{run.name} has no complete transitions in its replay memory")
    if n_states < 1:
        raise ValueError("n_states must be >= 1")
    picked = np.sort(np.random.default_rng(seed).choice(
        n_transitions, size=min(n_states, n_transitions), replace=False))
    states = np.asarray(replay["state"].isel(transition=picked).values, dtype=np.float32)
    per_update = 4 * run.ensemble_size * len(run.actions) * len(picked)
    size = chunk or max(1, (64 << 20) // per_update)
    # Stream over updates; the pieces' decisions are small ([update, state]), so keep them all.
    parts = [ensemble_decision(q_values_at_states(run, states, index[i:i + size]))
             for i in range(0, len(index), size)]
    decisions = xr.concat(parts, dim="update") if len(parts) > 1 else parts[0]
    churn = policy_churn(decisions, "update")
    churn.attrs.update({"n_states": len(picked), "seed": seed, "run": run.name,
                        "long_name": "fraction of visited states whose ensemble decision "
                                     "changed since the previous update"})
    return churn
