"""What a run's zarr stores hold, as the learner declares it (run format 2, ``stores``).

A learner declares each stored array as an :class:`ArraySpec` (its dims, the first being the
store's row dim, its shape after the row dim, its dtype) and each store as a :class:`StoreSpec`.
The run store (:mod:`agents.core.store`) creates the stores from these and writes them into
``run.json`` as ``stores``; it knows no layers or networks.

Creating, opening and consolidating the zarr stores lives here too, so that every store is
written with the same codecs (:data:`COMPRESSORS`, :data:`WRITE_CONFIG`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

__all__ = ["ArraySpec", "StoreSpec", "STORE_NAMES", "ROWS", "COORDINATES", "FIXED_DIMS",
           "COMPRESSORS", "WRITE_CONFIG", "CHECKPOINT_CHUNK", "TRANSITION_CHUNK", "replay_spec",
           "stores_meta", "row_dim", "fixed_names", "fixed_dims", "data_names", "empty_counts",
           "check_specs", "create_store", "open_arrays", "consolidate", "quiet_missing_metadata"]


def quiet_missing_metadata() -> None:
    """Silence zarr's warning about a folder without its ``zarr.json`` in a store (zarr warns on
    its own thread, so no caller can catch it): the integrity check reports that folder as
    damage in one line, and the warning would only print a second, library-worded line beside
    the refusal. Called on import and by the command line (a ``warnings.catch_warnings`` block
    around an import, as test runners use, would drop the filter at its end)."""
    warnings.filterwarnings("ignore", message=r"Object at .* is not recognized as a component "
                            r"of a Zarr hierarchy", category=UserWarning)


quiet_missing_metadata()

STORE_NAMES = ("checkpoints.zarr", "replay.zarr", "decisions.zarr")
"""The stores a run may hold (a learner names some of these; a run directory holds no others)."""
CHECKPOINTS, REPLAY, DECISIONS = STORE_NAMES
ROWS = {CHECKPOINTS: "checkpoints", REPLAY: "transitions", DECISIONS: "decisions"}
"""The ``counts`` key that counts each store's rows."""
CHECKPOINT_CHUNK = 50
"""Rows per chunk of checkpoints.zarr (as format 1 wrote)."""
TRANSITION_CHUNK = 10_000
"""Rows per chunk of replay.zarr (as format 1 wrote)."""
COMPRESSORS = (ZstdCodec(level=1, checksum=True),)
"""Chunks carry a checksum, so a flipped or overwritten byte fails to decode instead of reading
as other numbers. Level 1: trained float32 weights compress as well as at zstd's default level
3, at half the CPU (``benchmarks/bench_record.py``); any level reads back the same."""
WRITE_CONFIG = {"write_empty_chunks": True}
"""zarr skips chunks that hold only the fill value unless told otherwise; the format wants every
chunk on disk, so that a missing one means damage (``docs/run-format.md``, Integrity)."""
COORDINATES: dict[str, tuple[tuple[str, str], ...]] = {
    "checkpoints.zarr": (("update", "checkpoint index (0 = initial weights)"),
                         ("step", "training steps taken before this update"),
                         ("episode", "episodes completed at this update"),
                         ("replay", "replay index within the episode (0 = initial)")),
    "decisions.zarr": (("update", "optimiser-update index of the decision record"),
                       ("step", "training steps taken before this update")),
}
"""The int64 coordinate arrays (dims ``["update"]``) the writer adds to a store: name and
long_name. The learner declares none of them."""
COORDINATE_CHUNK_FACTOR = 20
"""A coordinate array's chunk holds this many times the store's ``chunk_rows`` rows."""
FIXED_DIMS = {"probe_state": ("probe", "variable")}
"""Dimension names of the known fixed arrays (others get ``<name>_<axis>``)."""


@dataclass(frozen=True)
class ArraySpec:
    """One stored array, declared by the learner.

    ``dims[0]`` is the store's row dim (``update`` or ``transition``); ``shape`` is the shape
    after it (``len(dims) == 1 + len(shape)``). An array shared by every member (a trunk) has
    no ``member`` in its dims.
    """

    dims: tuple[str, ...]
    shape: tuple[int, ...]
    dtype: str = "float32"
    long_name: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dims", tuple(str(d) for d in self.dims))
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if len(self.dims) != 1 + len(self.shape):
            raise ValueError(f"an ArraySpec with dims {list(self.dims)} needs a shape of "
                             f"{len(self.dims) - 1} sizes after the row dim, got "
                             f"{list(self.shape)}")
        if len(set(self.dims)) != len(self.dims):
            raise ValueError(f"an ArraySpec's dims must be distinct, got {list(self.dims)}")
        if any(s < 0 for s in self.shape):
            raise ValueError(f"an ArraySpec's shape cannot be negative, got {list(self.shape)}")
        np.dtype(self.dtype)  # raises TypeError naming an unknown dtype


@dataclass(frozen=True)
class StoreSpec:
    """One zarr store of a run: what counts its rows, its arrays, and its chunking.

    ``rows`` is the key of ``run.json`` ``counts`` that counts the rows (``checkpoints``,
    ``transitions``, ``decisions``); ``chunk_rows`` the rows per chunk (50 for checkpoints,
    10 000 for transitions); ``fixed`` arrays are written once at creation, not along the rows
    (e.g. ``probe_state``).
    """

    rows: str
    arrays: Mapping[str, ArraySpec]
    chunk_rows: int
    fixed: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.arrays:
            raise ValueError("a StoreSpec declares at least one array")
        if not isinstance(self.chunk_rows, int) or self.chunk_rows < 1:
            raise ValueError(f"chunk_rows must be an integer >= 1, got {self.chunk_rows!r}")
        first = {spec.dims[0] for spec in self.arrays.values()}
        if len(first) != 1:
            raise ValueError(f"the arrays of one store share their row dim; got {sorted(first)}")
        clash = set(self.arrays) & set(self.fixed)
        if clash:
            raise ValueError(f"{sorted(clash)[0]} is declared both along the rows and fixed")

    @property
    def row_dim(self) -> str:
        """The name of the row dimension (``dims[0]`` of every array)."""
        return next(iter(self.arrays.values())).dims[0]


def fixed_dims(name: str, value: np.ndarray) -> list[str]:
    """Dimension names of the fixed array ``name``."""
    known = FIXED_DIMS.get(name)
    if known is not None and len(known) == value.ndim:
        return list(known)
    return [f"{name}_{axis}" for axis in range(value.ndim)]


def stores_meta(stores: Mapping[str, StoreSpec]) -> dict[str, Any]:
    """``run.json`` ``stores``: each store's rows key and every array's dims and dtype, the
    writer's coordinate arrays and the fixed arrays included (row arrays first)."""
    out: dict[str, Any] = {}
    for name, spec in stores.items():
        arrays = {a: {"dims": list(s.dims), "dtype": str(np.dtype(s.dtype))}
                  for a, s in spec.arrays.items()}
        for coord, _ in COORDINATES.get(name, ()):
            arrays[coord] = {"dims": [spec.row_dim], "dtype": "int64"}
        for fixed, value in spec.fixed.items():
            value = np.asarray(value)
            arrays[fixed] = {"dims": fixed_dims(fixed, value), "dtype": str(value.dtype)}
        out[name] = {"rows": spec.rows, "arrays": arrays}
    return out


def row_dim(store: Mapping[str, Any]) -> str | None:
    """The row dim of a ``run.json`` ``stores`` entry: ``dims[0]`` of its first array."""
    arrays = store.get("arrays") if isinstance(store, Mapping) else None
    if not isinstance(arrays, Mapping):
        return None
    for entry in arrays.values():
        dims = entry.get("dims") if isinstance(entry, Mapping) else None
        if isinstance(dims, list) and dims and isinstance(dims[0], str):
            return dims[0]
    return None


def fixed_names(store: Mapping[str, Any]) -> list[str]:
    """The arrays of a ``run.json`` ``stores`` entry that are not along its row dim."""
    dim = row_dim(store)
    arrays = store.get("arrays") if isinstance(store, Mapping) else None
    if dim is None or not isinstance(arrays, Mapping):
        return []
    return [name for name, entry in arrays.items()
            if isinstance(entry, Mapping) and isinstance(entry.get("dims"), list)
            and (not entry["dims"] or entry["dims"][0] != dim)]


def replay_spec(state_dim: int) -> StoreSpec:
    """``replay.zarr`` of a task with ``state_dim`` state variables and one scalar action:
    ``state``, ``action`` (the action value), ``reward``, ``next_state``, float32."""
    vector = ArraySpec(("transition", "variable"), (state_dim,))
    scalar = ArraySpec(("transition",), ())
    return StoreSpec("transitions", {"state": vector, "action": scalar, "reward": scalar,
                                     "next_state": vector}, TRANSITION_CHUNK)


def empty_counts(stores: Mapping[str, Any]) -> dict[str, int]:
    """``run.json`` ``counts`` of a run with ``stores`` before its first flush."""
    counts = {"updates": 0, "checkpoints": 0, "transitions": 0, "episodes": 0, "evaluations": 0,
              "training_bytes": 0, "evaluation_bytes": 0, "flushes": 0}
    if DECISIONS in stores:
        counts["decisions"] = 0
    return counts


def data_names(store: Mapping[str, Any], name: str) -> list[str]:
    """The learner's row arrays of the ``run.json`` ``stores`` entry ``store`` of the store
    ``name`` (no coordinates, no fixed arrays), in declared order."""
    skip = {c for c, _ in COORDINATES.get(name, ())} | set(fixed_names(store))
    return [a for a in store["arrays"] if a not in skip]


def check_specs(stores: Mapping[str, StoreSpec]) -> None:
    """Raise ``ValueError`` (one line) unless ``stores`` declares a run's stores as the format
    wants: checkpoints.zarr and replay.zarr at least, known names, their rows keys, and no
    coordinate the writer adds."""
    for name in (CHECKPOINTS, REPLAY):
        if name not in stores:
            raise ValueError(f"a run needs a {name} store; declare it in the learner's stores")
    for name, spec in stores.items():
        if name not in ROWS:
            raise ValueError(f"unknown store {name!r}: a run holds {', '.join(STORE_NAMES)}")
        if spec.rows != ROWS[name]:
            raise ValueError(f"{name}'s rows are counted by {ROWS[name]!r}, not {spec.rows!r}")
        taken = {c for c, _ in COORDINATES.get(name, ())} & set(spec.arrays)
        if taken:
            raise ValueError(f"{name}: {sorted(taken)[0]!r} is a coordinate the writer adds; "
                             "do not declare it")


def create_store(path: Path, name: str, spec: StoreSpec) -> None:
    """Create the empty store ``path / name`` from ``spec``: every row array (chunks
    ``(chunk_rows, *shape)``), the writer's coordinate arrays, and the fixed arrays with their
    values; then consolidate its metadata."""
    group = zarr.open_group(path / name, mode="w", zarr_format=3)
    coords = COORDINATES.get(name, ())
    for array, a in spec.arrays.items():
        # xarray attaches these as coordinates of the learner's checkpoint arrays.
        attributes = ({"coordinates": " ".join(c for c, _ in coords[1:])}
                      if name == CHECKPOINTS else {})
        if a.long_name is not None:
            attributes["long_name"] = a.long_name
        group.create_array(array, shape=(0, *a.shape), chunks=(spec.chunk_rows, *a.shape),
                           dtype=a.dtype, compressors=COMPRESSORS, config=WRITE_CONFIG,
                           dimension_names=list(a.dims), attributes=attributes)
    for coord, doc in coords:
        group.create_array(coord, shape=(0,), chunks=(spec.chunk_rows * COORDINATE_CHUNK_FACTOR,),
                           dtype="int64", compressors=COMPRESSORS, config=WRITE_CONFIG,
                           dimension_names=[spec.row_dim], attributes={"long_name": doc})
    for fixed, value in spec.fixed.items():
        value = np.asarray(value)
        array = group.create_array(fixed, shape=value.shape, chunks=value.shape or (1,),
                                   dtype=value.dtype, compressors=COMPRESSORS,
                                   config=WRITE_CONFIG, dimension_names=fixed_dims(fixed, value))
        array[...] = value
    consolidate(path / name)


def open_arrays(store: Path) -> dict[str, zarr.Array]:
    """Every array of ``store`` opened for writing, from each array's own metadata (never the
    consolidated copy, which lags one flush behind by design)."""
    group = zarr.open_group(store, mode="r+", use_consolidated=False)
    return {name: group[name].with_config(WRITE_CONFIG) for name in group.array_keys()}


def consolidate(store: Path) -> None:
    """Write ``store``'s consolidated metadata (what ``xarray.open_zarr`` reads)."""
    with warnings.catch_warnings():
        # zarr 3 warns that consolidated metadata is not in its v3 spec; xarray relies on it.
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(store)
