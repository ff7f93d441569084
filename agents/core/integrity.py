"""Integrity of a run directory: ``run.json`` follows the format (:func:`check_meta`, used by
the reader and the resuming writer alike), and everything its counts promise exists and decodes.

zarr reads a missing chunk as its fill value (zeros) without a word, and the JSON-lines records
can be cut short or overwritten, so a damaged run would otherwise be analysed, or resumed, as if
it were whole. :func:`check_run` finds such damage from the documented format alone (any
writer's runs, ``docs/run-format.md``); readers run the quick form (every implied chunk file
exists, every record file is long enough) when they open a run, and ``volatility check`` and
``volatility train --resume`` the full form (every chunk up to the counts decodes, every counted
record line parses).

The checks are written once for any place a run is kept: :func:`check_layout` (the stores of
``run.json``, then the records), :func:`check_arrays` (the arrays of one opened store) and
:func:`check_records` take the way to reach files as functions;
:func:`agents.core.remote.check_remote_run` reaches them through an object listing.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, TypeVar

import numpy as np
import zarr

from agents.core.declaration import INDEX_RECORDS, DeclarationError, check_stored_arrays
from agents.core.format import FORMAT, FORMAT_VERSION, MetaError, check_meta, upgrade_meta
from agents.core.layout import fixed_names, row_dim
from agents.core.rundir import RunStoreError

__all__ = ["Damage", "check_run", "check_store", "check_meta", "check_declared_arrays",
           "check_recorded_indices", "stored_arrays", "DeclaredMistake", "MetaError", "FORMAT",
           "FORMAT_VERSION", "REPLAY_ARRAYS"]

REPLAY_ARRAYS = ("state", "action", "reward", "next_state")
"""The arrays every replay.zarr holds."""
RECORDS = (("training.jsonl", "training_bytes", "episodes"),
           ("evaluation.jsonl", "evaluation_bytes", "evaluations"))
"""The JSON-lines record files: ``(file, counts key of its bytes, counts key of its lines)``."""
RunPath = TypeVar("RunPath", bound=PurePath)
"""A run's paths: :class:`~pathlib.Path` locally, ``UrlPath`` on object storage."""
StoreCheck = Callable[..., "list[Damage]"]
"""A check of one store of a run, called as :func:`check_layout` says."""


@dataclass(frozen=True)
class Damage:
    """One damaged part of a run: the path (file, array or chunk) and what is wrong with it."""

    path: Path
    problem: str

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


class DeclaredMistake(RunStoreError):
    """run.json disagrees with the run's own arrays (a member count that is not
    ``ensemble_size``, replay states of another width than ``task.state``): a declaration
    mistake in the words of :mod:`agents.core.declaration`, never called damage (the fix is in
    run.json or its writer, not a copy of the files)."""


def counted(counts: dict[str, Any], key: str) -> int | None:
    value = counts.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        return None
    return value


def _open_group(store: Path) -> zarr.Group:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return zarr.open_group(store, mode="r", use_consolidated=False)


def _chunk_rows(array: zarr.Array, count: int) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of each chunk along the first axis that holds rows below ``count``."""
    step = array.chunks[0] if array.ndim else 1
    for start in range(0, count, step):
        yield start, min(start + step, count)


def missing_chunks(array: Any, count: int, exists: Callable[[str], bool]) -> list[str]:
    """Chunk keys implied by the first ``count`` rows of ``array`` (zarr 3 metadata, or any
    with ``encode_chunk_key``) for which ``exists(key)`` is false."""
    metadata = array.metadata
    encode = getattr(metadata, "encode_chunk_key", None)
    if encode is None or array.ndim == 0:
        return []
    grid = [math.ceil(s / c) for s, c in zip(array.shape[1:], array.chunks[1:])]
    rows = math.ceil(count / array.chunks[0])
    missing = []
    for coords in itertools.product(range(rows), *(range(g) for g in grid)):
        key = encode(coords)
        if not exists(key):
            missing.append(key)
    return missing


def check_arrays(store: RunPath, names: Sequence[str], dim: str, count: int, *,
                 open_array: Callable[[str], tuple[Any, list[str]]],
                 chunk_test: Callable[[str], Callable[[str], bool]],
                 decode: Callable[[RunPath, Any, int], list[Damage]] | None,
                 members: int | None, required: tuple[str, ...],
                 fixed: tuple[str, ...]) -> list[Damage]:
    """The damage in the arrays ``names`` of the opened store ``store`` (the checks of
    :func:`check_store`, however the store is reached): the ``required`` and ``fixed`` arrays
    exist, ``member`` dimensions hold ``members``, arrays along ``dim`` hold ``count`` rows (a
    fixed array: all its rows) with every chunk, and then ``decode(path, array, rows)`` gives
    the damage of decoding them (``None``: no decoding).

    ``open_array(name)`` gives the array and its dimension names (it raises when the metadata
    is unreadable); ``chunk_test(name)`` a test of whether a chunk key of that array exists.
    """
    damage = [Damage(store / name, "is missing (run.json or the format requires it)")
              for name in (*required, *(f for f in fixed if f not in required))
              if name not in names]
    for name in names:
        path = store / name
        try:
            array, dims = open_array(name)
        except Exception as error:  # zarr raises many kinds for unreadable metadata
            damage.append(Damage(path, f"has unreadable metadata ({type(error).__name__})"))
            continue
        held = array.shape[dims.index("member")] if "member" in dims else None
        if members is not None and held is not None and held != members:
            damage.append(Damage(path, f"has {held} members but run.json says ensemble_size "
                                       f"{members}"))
        rows = count
        if name in fixed and array.ndim:
            rows = array.shape[0]  # a fixed array is whole from its creation
        elif not dims or dims[0] != dim or count <= 0:
            continue
        if array.shape[0] < rows:
            damage.append(Damage(path, f"holds {array.shape[0]} {dim}s but run.json counts "
                                       f"{count}"))
            continue
        missing = missing_chunks(array, rows, chunk_test(name))
        if missing:
            more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
            damage.append(Damage(path / missing[0], f"chunk file is missing{more} (it would "
                                                    "read as zeros)"))
            continue
        if decode is not None:
            damage += decode(path, array, rows)
    return damage


def _decode_chunks(path: Path, array: zarr.Array, rows: int) -> list[Damage]:
    """The first chunk of ``array``'s first ``rows`` rows that does not decode, if any (read
    chunk by chunk)."""
    for start, stop in _chunk_rows(array, rows):
        try:
            array[start:stop]
        except Exception as error:
            key = array.metadata.encode_chunk_key((start // array.chunks[0],
                                                   *[0] * (array.ndim - 1)))
            return [Damage(path / key, f"cannot be decoded ({type(error).__name__}: {error})")]
    return []


def check_store(store: Path, dim: str, count: int, *, decode: bool = True,
                members: int | None = None, required: tuple[str, ...] = (),
                fixed: tuple[str, ...] = ()) -> list[Damage]:
    """The damage in one zarr store of a run whose ``run.json`` counts ``count`` rows of ``dim``.

    Arrays whose first dimension is ``dim`` must hold at least ``count`` rows, every chunk of
    those rows must exist, and (with ``decode``) decode. The ``fixed`` arrays (written whole at
    creation, not along ``dim``) must exist with every chunk. ``members`` checks the length of
    any ``member`` dimension against the run's ensemble size.
    """
    if not store.is_dir():
        return [Damage(store, "is missing")] if count > 0 or fixed else []
    try:
        group = _open_group(store)
        names = sorted(group.array_keys())
    except Exception as error:  # zarr raises many kinds for unreadable metadata
        return [Damage(store, f"cannot be opened ({type(error).__name__}: {error})")]

    def open_array(name: str) -> tuple[zarr.Array, list[str]]:
        array = group[name]
        return array, list(array.metadata.dimension_names or [])

    def chunk_test(name: str) -> Callable[[str], bool]:
        folder = store / name
        return lambda key: (folder / key).is_file()

    return check_arrays(store, names, dim, count, open_array=open_array, chunk_test=chunk_test,
                        decode=_decode_chunks if decode else None, members=members,
                        required=required, fixed=fixed)


def check_records(run: RunPath, counts: dict[str, Any], decode: bool, *,
                  size: Callable[[str], int | None],
                  head: Callable[[str, int], bytes]) -> list[Damage]:
    """The damage in the JSON-lines records (:data:`RECORDS`) of the run at ``run``: each file
    holds the bytes ``counts`` counts and (with ``decode``) their lines parse, one JSON object
    each, as many as counted. ``size(file)`` is the size of the run's ``file`` in bytes (``None``
    when there is none), ``head(file, n)`` its first ``n`` bytes."""
    damage = []
    for file, bytes_key, lines_key in RECORDS:
        path = run / file
        n_bytes = counted(counts, bytes_key)
        expected = counted(counts, lines_key)
        if not n_bytes:
            if n_bytes == 0 and expected:  # lines counted in no bytes: the counts lie
                damage.append(Damage(path, f"holds 0 records but run.json counts {expected}"))
            continue
        held = size(file)
        if held is None:
            damage.append(Damage(path, f"is missing but run.json counts {n_bytes} bytes of it"))
            continue
        if held < n_bytes:
            damage.append(Damage(path, f"holds {held} bytes but run.json counts {n_bytes}"))
            continue
        if not decode:
            continue
        data = head(file, n_bytes)
        try:
            lines = [json.loads(line) for line in data.decode().splitlines()]
            if not data.endswith(b"\n") or not all(isinstance(x, dict) for x in lines):
                raise ValueError("not one JSON object per line")
        except ValueError as error:
            damage.append(Damage(path, f"has a damaged record in its counted part ({error})"))
            continue
        if expected is not None and expected != len(lines):
            damage.append(Damage(path, f"holds {len(lines)} records but run.json counts "
                                       f"{expected}"))
    return damage


def store_layout(meta: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(stores, counts)`` of a checked run.json: format 2's own, format 1's through
    :func:`agents.core.format.upgrade_meta` (the v1 layout as v2 describes it)."""
    if meta.get("format_version") == 1:
        meta = upgrade_meta(meta)
    stores = meta.get("stores") if isinstance(meta.get("stores"), dict) else {}
    counts = meta.get("counts") if isinstance(meta.get("counts"), dict) else {}
    return stores, counts


def _record_arrays(meta: dict[str, Any], records: dict[str, Any]) -> tuple[str, ...]:
    """The decision-record arrays a run must hold: ``greedy`` for discrete actions; for box
    actions (DDPG) the actor's ``action`` and, where ``records`` lists it (or lists nothing),
    each critic's ``critic_q``."""
    space = meta.get("action_space")
    if not (isinstance(space, dict) and space.get("kind") == "box"):
        return ("greedy",)
    listed = records.get("records")
    listed = listed if isinstance(listed, list) else ["action", "critic_q"]
    return ("action", *(["critic_q"] if "critic_q" in listed else []))


def required_arrays(meta: dict[str, Any], stores: dict[str, Any]) -> dict[str, tuple[str, ...]]:
    """The arrays each store must hold when it counts rows (fixed arrays: always)."""
    model = meta.get("decision_model") if meta.get("format_version", 1) >= 2 else \
        {"parameters": (meta.get("network") or {}).get("parameter_names")}
    names = model.get("parameters") if isinstance(model, dict) else None
    parameters = tuple(n for n in names if isinstance(n, str)) if isinstance(names, list) else ()
    required = {"checkpoints.zarr": ("step", *parameters), "replay.zarr": REPLAY_ARRAYS}
    records = meta.get("decision_records")
    if isinstance(records, dict) and isinstance(records.get("store"), str):
        required[records["store"]] = ("update", *_record_arrays(meta, records))
    if meta.get("format_version", 1) >= 2:  # the run declares its arrays: all are required
        for name, store in stores.items():
            arrays = store.get("arrays") if isinstance(store, dict) else None
            if isinstance(arrays, dict):
                declared = tuple(a for a in arrays if a not in fixed_names(store))
                required[name] = (*required.get(name, ()),
                                  *(a for a in declared if a not in required.get(name, ())))
    return required


def _links(run_dir: Path, names: Sequence[str]) -> list[Damage]:
    """The first symbolic link among the run's stores (anywhere inside them) and record files:
    a run's data lies inside its own folder."""
    problem = ("is a symbolic link; a run's data must lie inside its own folder: replace the "
               "link with a copy of what it points to")
    for name in names:
        top = run_dir / name
        if top.is_symlink():
            return [Damage(top, problem)]
        if not top.is_dir():
            continue
        for folder, dirs, files in os.walk(top):
            for entry in (*dirs, *files):
                if os.path.islink(os.path.join(folder, entry)):
                    return [Damage(Path(folder) / entry, problem)]
    return []


def check_run(run_dir: Path, meta: dict[str, Any], *, decode: bool = True,
              declarations: bool = True) -> list[Damage]:
    """Every damaged part of the run at ``run_dir`` whose checked ``run.json`` is ``meta``.

    Generic over ``meta["stores"]`` (a format-1 run: its v1 layout): each store's arrays along
    its row dim hold the rows ``counts[rows]`` counts, with a chunk file for each chunk of them;
    the fixed arrays (``probe_state``) exist whole; the parameters of ``decision_model``, the
    four replay arrays, ``step`` and (with decision records) ``update`` and ``greedy`` (box
    actions: ``action`` and ``critic_q``) exist.
    Empty when the run is whole up to its counts. ``decode=False`` is the quick form (files and
    shapes only, no chunk is read). First (``declarations``; the readers, which check every
    declaration before, skip it) what any run's arrays answer to whatever its decision model
    (:func:`check_declared_arrays`): a run.json that disagrees with its own arrays is a
    :class:`DeclaredMistake`, raised, not damage (``train --resume`` says so in its words).
    """
    run_dir = Path(run_dir)
    linked = _links(run_dir, [*store_layout(meta)[0], *(file for file, _, _ in RECORDS)])
    if linked:  # reading would follow it out of the run folder, a resume write through it
        return linked
    if declarations:
        check_declared_arrays(run_dir, meta)

    def check_one(name: str, dim: str, count: int, **options: Any) -> list[Damage]:
        return check_store(run_dir / name, dim, count, **options)

    def size(file: str) -> int | None:
        path = run_dir / file
        return path.stat().st_size if path.is_file() else None

    def head(file: str, n: int) -> bytes:
        with (run_dir / file).open("rb") as f:
            return f.read(n)

    return check_layout(run_dir, meta, decode=decode, store_check=check_one, size=size,
                        head=head)


def check_layout(run: RunPath, meta: dict[str, Any], *, decode: bool, store_check: StoreCheck,
                 size: Callable[[str], int | None],
                 head: Callable[[str, int], bytes]) -> list[Damage]:
    """:func:`check_run` of the run at ``run``, however it is reached: for each store of
    ``meta`` that counts rows, ``store_check(name, dim, count, decode=, members=, required=,
    fixed=)`` (as :func:`check_store`), then :func:`check_records` through ``size`` and
    ``head``."""
    members = meta.get("ensemble_size")
    members = members if isinstance(members, int) and not isinstance(members, bool) else None
    stores, counts = store_layout(meta)
    required = required_arrays(meta, stores)
    damage: list[Damage] = []
    for name, store in stores.items():
        if not isinstance(store, dict):
            continue
        rows = store.get("rows")
        count = counted(counts, rows) if isinstance(rows, str) else None
        dim = row_dim(store)
        if count is None or dim is None:
            continue
        damage += store_check(name, dim, count, decode=decode, members=members,
                              required=required.get(name, ()) if count > 0 else (),
                              fixed=tuple(fixed_names(store)))
    damage += check_records(run, counts, decode, size=size, head=head)
    return damage


def stored_arrays(meta: dict[str, Any], open_store: Callable[[str], Any]
                  ) -> tuple[dict[str, dict], dict[str, dict]]:
    """The shapes (a row array's after its row dim, a fixed array's whole:
    :data:`agents.core.declaration.Shapes`) and dtypes (``store -> array -> dtype``) of the
    arrays ``meta`` declares, as stored; ``open_store(name)`` gives a store's zarr group, or
    ``None`` where it is absent. What cannot be opened is left out (the damage check names
    it)."""
    shapes: dict[str, dict] = {}
    dtypes: dict[str, dict] = {}
    for store, entry in (upgrade_meta(meta).get("stores") or {}).items():
        if not isinstance(entry, dict) or not isinstance(entry.get("arrays"), dict):
            continue
        try:
            group = open_store(store)
        except Exception:  # unreadable metadata is damage, named by the damage check
            continue
        if group is None:
            continue
        rows = row_dim(entry)
        shapes[store], dtypes[store] = {}, {}
        for name, spec in entry["arrays"].items():
            try:
                array = group[name]
                shape = tuple(int(n) for n in array.shape)
                dtypes[store][name] = str(array.dtype)
            except Exception:  # as above
                continue
            dims = spec.get("dims") if isinstance(spec, dict) else None
            along = isinstance(dims, list) and dims[:1] == [rows] and len(shape) == len(dims)
            shapes[store][name] = shape[1:] if along else shape
    return shapes, dtypes


def _stored(run_dir: Path, meta: dict[str, Any]) -> tuple[dict[str, dict], dict[str, dict]]:
    """:func:`stored_arrays` of a local run folder."""
    return stored_arrays(meta, lambda store: _open_group(run_dir / store)
                         if (run_dir / store).is_dir() else None)


def check_declared_arrays(run_dir: Path, meta: dict[str, Any]) -> None:
    """Raise :class:`DeclaredMistake` (one line: the run, then the declaration checker's words)
    where ``meta`` (as upgraded to the current format) disagrees with the run's arrays as
    stored in what holds whatever the decision model says
    (:func:`agents.core.declaration.check_stored_arrays`: members, state widths, index
    dtypes). The decision model's own declarations are the readers' to check: a resume
    continues the learner that wrote them."""
    run_dir = Path(run_dir)
    try:
        check_stored_arrays(upgrade_meta(meta), *_stored(run_dir, meta))
    except DeclarationError as error:
        raise DeclaredMistake(f"{run_dir}: {error}") from None


def check_recorded_indices(meta: dict[str, Any], open_array: Callable[[str, str], Any]) -> None:
    """Raise :class:`~agents.core.declaration.DeclarationError` (one line, in the words
    ``volatility analyze`` refuses it with) where a recorded action index (``greedy``,
    ``decision`` of the decision records, discrete actions) of a counted record lies outside
    the action set. ``open_array(store, name)`` gives the stored array; read chunk by chunk."""
    records = meta.get("decision_records")
    space = meta.get("action_space") if isinstance(meta.get("action_space"), dict) else {}
    count = counted(meta.get("counts") or {}, "decisions") or 0
    if not isinstance(records, dict) or not isinstance(records.get("store"), str) or \
            space.get("kind") != "discrete" or count <= 0:
        return
    store, n = records["store"], len(space.get("values") or [])
    declared = (meta.get("stores") or {}).get(store, {}).get("arrays") or {}
    for name in (r for r in INDEX_RECORDS if r in declared):
        array = open_array(store, name)
        for start, stop in _chunk_rows(array, min(count, array.shape[0])):
            values = np.asarray(array[start:stop])
            bad = (values < 0) | (values >= n)
            if not bad.any():
                continue
            at = tuple(int(i) for i in np.argwhere(bad)[0])
            update = int(np.asarray(open_array(store, "update")[start + at[0]]))
            raise DeclarationError(
                f"{store}/{name} holds action index {int(values[at])} at update {update}, "
                f"outside 0..{n - 1} (the {n} actions of action_space.values): fix the writer "
                "and record the run again")
