"""Reading run stores on object storage: URLs, fsspec filesystems, zarr stores, and
:func:`check_remote_run` (:func:`agents.core.integrity.check_run` over an object listing).

Split out of :mod:`agents.core.remote`, which re-exports every public name here.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import json
import os
import re
import threading
from collections.abc import Callable, Sequence
from pathlib import PurePosixPath
from typing import Any

from agents.core.integrity import Damage, check_arrays, check_layout
from agents.core.layout import FIXED_DIMS
from agents.core.rundir import RunStoreError

__all__ = ["is_url", "UrlPath", "url_path", "one_line", "remote_error", "filesystem",
           "zarr_store", "read_bytes", "object_exists", "list_objects", "list_folder",
           "check_remote_run", "key_order", "meta_counts", "same_run", "not_behind",
           "META_NAMES", "kept_objects"]

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://")
_LOCAL = frozenset({"file", "local"})


def is_url(out: Any) -> bool:
    """Whether ``out`` names a remote location (``s3://...``, ``gs://...``, any protocol but
    ``file://``) rather than a local path."""
    if isinstance(out, UrlPath):
        return True
    if not isinstance(out, str):
        return False
    match = _SCHEME.match(out)
    return bool(match) and match.group(1).lower() not in _LOCAL


class UrlPath(PurePosixPath):
    """A location in an object store that prints as its URL (``s3://bucket/runs/run``).

    A :class:`~pathlib.PurePosixPath`: ``/``, ``.name`` and ``.parent`` work as on a path, and
    ``str()`` / ``os.fspath()`` give the URL back. A run read from a URL has one as its ``path``.
    """

    def __str__(self) -> str:
        text = super().__str__()
        scheme, sep, rest = text.partition(":/")
        return f"{scheme}://{rest}" if sep and "/" not in scheme else text

    @property
    def url(self) -> str:
        """The URL (``str(self)``)."""
        return str(self)


def url_path(url: str | UrlPath) -> UrlPath:
    """``url`` as a :class:`UrlPath` (a trailing ``/`` dropped)."""
    return url if isinstance(url, UrlPath) else UrlPath(str(url).rstrip("/"))


def one_line(text: Any, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def remote_error(what: str, where: Any, error: BaseException) -> RunStoreError:
    """The one-line :class:`RunStoreError` for a failed remote operation (``what`` it was
    doing: "read", "upload to", ...; ``where``: the URL), with the fix the error suggests."""
    name = type(error).__name__
    detail = one_line(getattr(error, "strerror", None) or error) or name
    if isinstance(error, PermissionError) or "AccessDenied" in detail or "Forbidden" in detail:
        fix = ("access denied: check the credentials (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY "
               "or AWS_PROFILE) and the bucket's permissions")
    elif name in ("NoCredentialsError", "PartialCredentialsError"):
        fix = ("no credentials: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE);"
               " see docs/object-storage.md")
    elif "Connect" in name or "Connect" in detail or "Endpoint" in name:
        fix = "cannot reach the storage server: check AWS_ENDPOINT_URL and the network"
    elif isinstance(error, FileNotFoundError):
        fix = "it does not exist (is the bucket there?): check the URL"
    else:
        fix = "check the URL, the credentials and the storage server, then try again"
    return RunStoreError(f"cannot {what} {where} ({name}: {detail}): {fix}")


_FILESYSTEMS: dict[tuple, Any] = {}
_FILESYSTEMS_LOCK = threading.Lock()
_SETTINGS = ("AWS_", "FSSPEC_", "GOOGLE_", "GCS", "AZURE_")


def filesystem(url: str | UrlPath, *, asynchronous: bool = False) -> tuple[Any, str]:
    """The fsspec file system of ``url`` and the path inside it (no protocol, no trailing
    ``/``). Listings are never cached (a run being written changes under a reader). One file
    system per protocol is shared by every thread (fsspec would make one per thread, each with
    its own connections), and made again when the credentials or endpoint in the environment
    change. Raise :class:`RunStoreError` when the protocol is unknown or its package is not
    installed."""
    url = str(url)
    protocol = url.split("://", 1)[0].lower()
    settings = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith(_SETTINGS)))
    key = (protocol, asynchronous, os.getpid(), settings)
    with _FILESYSTEMS_LOCK:
        fs = _FILESYSTEMS.get(key)
        if fs is not None:
            return fs, fs._strip_protocol(url).rstrip("/")
        fs, path = _make_filesystem(url, asynchronous)
        _FILESYSTEMS[key] = fs
        return fs, path


def _make_filesystem(url: str, asynchronous: bool) -> tuple[Any, str]:
    try:
        from fsspec.core import url_to_fs
    except ImportError:
        raise RunStoreError(f"{url}: reading or writing URLs needs fsspec (and s3fs for "
                            "s3://): pip install 'crowd-volatility[s3]'") from None
    options: dict[str, Any] = {"use_listings_cache": False}
    if asynchronous:
        options["asynchronous"] = True
    try:
        fs, path = url_to_fs(url, **options)
    except ImportError as error:
        raise RunStoreError(f"{url}: its protocol needs a package that is not installed "
                            f"({one_line(error)}); for s3:// pip install "
                            "'crowd-volatility[s3]'") from None
    except ValueError as error:
        raise RunStoreError(f"{url}: {one_line(error)}; give an s3:// URL (or another "
                            "protocol fsspec knows) or a local folder") from None
    return fs, path.rstrip("/")


_ASYNC_FILESYSTEMS: dict[int, Any] = {}


def _close_sessions() -> None:
    """Close the HTTP sessions of the asynchronous file systems zarr read through, on zarr's
    event loop (else aiohttp warns "Unclosed client session" at exit)."""
    from zarr.core.sync import sync

    for fs in list(_ASYNC_FILESYSTEMS.values()):
        creator = getattr(fs, "_s3creator", None)
        if creator is not None and hasattr(creator, "__aexit__"):
            with contextlib.suppress(Exception):
                sync(creator.__aexit__(None, None, None), timeout=2)
    _ASYNC_FILESYSTEMS.clear()


def zarr_store(url: str | UrlPath, *, read_only: bool = True) -> Any:
    """A zarr ``FsspecStore`` of the store at ``url`` (read-only unless told otherwise)."""
    from zarr.storage import FsspecStore

    fs, path = filesystem(url, asynchronous=True)
    if not fs.async_impl:
        return FsspecStore.from_url(str(url), read_only=read_only,
                                    storage_options={"use_listings_cache": False})
    if not _ASYNC_FILESYSTEMS:
        atexit.register(_close_sessions)  # after zarr's own clean-up was registered: runs first
    _ASYNC_FILESYSTEMS[id(fs)] = fs
    return FsspecStore(fs, path=path, read_only=read_only)


def read_bytes(url: str | UrlPath, end: int | None = None) -> bytes:
    """The object at ``url`` (its first ``end`` bytes when given; fewer if it is shorter).
    ``FileNotFoundError`` when there is none; other failures as :class:`RunStoreError`."""
    fs, path = filesystem(url)
    try:
        if end is None:
            return fs.cat_file(path)
        if end <= 0:
            fs.info(path)  # still says whether it exists
            return b""
        return fs.cat_file(path, start=0, end=end)
    except FileNotFoundError:
        raise
    except Exception as error:  # botocore, aiohttp and fsspec raise many kinds
        raise remote_error("read", url, error) from None


def object_exists(url: str | UrlPath) -> bool:
    """Whether an object is at ``url``."""
    fs, path = filesystem(url)
    try:
        return bool(fs.isfile(path))
    except Exception as error:
        raise remote_error("read", url, error) from None


def list_objects(url: str | UrlPath, *, detail: bool = False) -> dict[str, Any]:
    """Every object below ``url``: relative key -> size (``detail``: fsspec's info dict)."""
    fs, path = filesystem(url)
    try:
        found = fs.find(path, detail=True)
    except FileNotFoundError:
        return {}
    except Exception as error:
        raise remote_error("list", url, error) from None
    prefix = path + "/"
    return {name[len(prefix):]: (info if detail else int(info.get("size") or 0))
            for name, info in found.items() if name.startswith(prefix)}


def list_folder(url: str | UrlPath) -> tuple[set[str], set[str]] | None:
    """``(object names, folder names)`` directly below ``url``, or ``None`` if nothing is
    below it (an object store's folders exist only through the objects they hold)."""
    fs, path = filesystem(url)
    try:
        entries = fs.ls(path, detail=True)
    except FileNotFoundError:
        return None
    except Exception as error:
        raise remote_error("list", url, error) from None
    files, folders = set(), set()
    for entry in entries:
        name = str(entry.get("name", "")).rstrip("/")
        if name == path:
            if entry.get("type") != "directory":
                raise RunStoreError(f"{url} is an object, not a folder: give the folder the "
                                    "runs were written to")
            continue
        (folders if entry.get("type") == "directory" else files).add(name.rsplit("/", 1)[-1])
    return (files, folders) if files or folders else None


# --- the integrity check over an object listing ----------------------------------------------


class _ArrayView:
    """What the integrity check needs of one array: shape, chunks, dimension names, chunk
    keys (from its own ``zarr.json``, parsed as zarr does), and reading rows (opened on
    demand)."""

    def __init__(self, store: UrlPath, name: str, metadata: Any):
        self.store, self.name, self.metadata = store, name, metadata
        self.shape = tuple(metadata.shape)
        self.ndim = len(self.shape)
        self.chunks = tuple(metadata.chunks)
        self._array: Any = None

    def __getitem__(self, key: Any) -> Any:
        if self._array is None:  # from the metadata already read (no request to open it)
            from zarr.core.array import Array, AsyncArray
            from zarr.storage import StorePath

            self._array = Array(AsyncArray(metadata=self.metadata, store_path=StorePath(
                zarr_store(self.store), path=self.name)))
        return self._array[key]


def _open_arrays(store: UrlPath, names: Sequence[str], keys: dict[str, int]) -> dict[str, Any]:
    """Each array of the zarr store ``store``, from its own metadata (fetched concurrently):
    an :class:`_ArrayView` for zarr 3 metadata, a zarr array for zarr 2's, or the exception
    that reading it raised."""
    import zarr
    from zarr.core.metadata.v3 import ArrayV3Metadata

    fs, base = filesystem(store)
    v3 = [n for n in names if f"{n}/zarr.json" in keys]
    try:
        found = fs.cat([f"{base}/{n}/zarr.json" for n in v3], on_error="return") if v3 else {}
    except Exception as error:
        raise remote_error("read", store, error) from None
    out: dict[str, Any] = {}
    for name in v3:
        data = found.get(f"{base}/{name}/zarr.json")
        try:
            if isinstance(data, BaseException):
                raise data
            out[name] = _ArrayView(store, name, ArrayV3Metadata.from_dict(json.loads(data)))
        except Exception as error:  # unreadable metadata: zarr raises many kinds
            out[name] = error
    for name in names:
        if name not in out:
            try:
                out[name] = zarr.open_array(zarr_store(store), path=name, mode="r")
            except Exception as error:
                out[name] = error
    return out


def _check_remote_store(run: UrlPath, objects: dict[str, int], name: str, dim: str, count: int,
                        *, decode: bool, members: int | None, required: tuple[str, ...],
                        fixed: tuple[str, ...]) -> list[Damage]:
    """:func:`agents.core.integrity.check_store` of the remote store ``run/name``."""
    store = run / name
    keys = {k[len(name) + 1:]: size for k, size in objects.items() if k.startswith(name + "/")}
    if not keys:
        return [Damage(store, "is missing")] if count > 0 or fixed else []
    try:
        group = json.loads(read_bytes(store / "zarr.json")) if "zarr.json" in keys else None
        if group is None and ".zgroup" not in keys:
            raise ValueError("no group metadata (zarr.json)")
        if group is not None and group.get("node_type") != "group":
            raise ValueError("zarr.json is not a group's")
    except RunStoreError:
        raise
    except Exception as error:
        return [Damage(store, f"cannot be opened ({type(error).__name__}: {one_line(error)})")]
    names = sorted({k.rsplit("/", 1)[0] for k in keys
                    if k.rsplit("/", 1)[-1] in ("zarr.json", ".zarray") and "/" in k})
    opened = _open_arrays(store, names, keys)

    def open_array(array_name: str) -> tuple[Any, list[str]]:
        array = opened[array_name]
        if isinstance(array, Exception):
            raise array
        return array, list(getattr(array.metadata, "dimension_names", None) or [])

    def chunk_test(array_name: str) -> Callable[[str], bool]:
        return lambda key: f"{array_name}/{key}" in keys

    decoding: list[tuple[UrlPath, Any, int]] = []

    def later(path: UrlPath, array: Any, rows: int) -> list[Damage]:
        decoding.append((path, array, rows))  # decoded below, several arrays at a time
        return []

    damage = check_arrays(store, names, dim, count, open_array=open_array,
                          chunk_test=chunk_test, decode=later if decode else None,
                          members=members, required=required, fixed=fixed)
    if decoding:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=4) as pool:
            for found in pool.map(lambda item: _decode(*item), decoding):
                damage += found
    return damage


def _decode(path: UrlPath, array: Any, rows: int) -> list[Damage]:
    """The first chunk of ``array``'s first ``rows`` rows that does not decode, if any: read
    several chunks at a time (zarr fetches them concurrently), chunk by chunk where a read
    fails, to name the chunk."""
    import numpy as np

    step = array.chunks[0] if array.ndim else 1
    dtype = array.metadata.dtype
    itemsize = dtype.to_native_dtype().itemsize if hasattr(dtype, "to_native_dtype") else 8
    row_bytes = int(np.prod(array.shape[1:], dtype=np.int64)) * itemsize
    per_read = max(1, (64 << 20) // max(1, row_bytes * step)) * step
    for begin in range(0, rows, per_read):
        try:
            array[begin:min(begin + per_read, rows)]
            continue
        except Exception:
            pass
        for start in range(begin, min(begin + per_read, rows), step):
            try:
                array[start:min(start + step, rows)]
            except Exception as error:
                key = array.metadata.encode_chunk_key((start // step, *[0] * (array.ndim - 1)))
                return [Damage(path / key, f"cannot be decoded ({type(error).__name__}: "
                                           f"{error})")]
    return []


def check_remote_run(run: str | UrlPath, meta: dict[str, Any], *,
                     decode: bool = True) -> list[Damage]:
    """:func:`agents.core.integrity.check_run` of the run at the URL ``run``: every object its
    checked ``run.json`` (``meta``) counts is there (one listing of the run), arrays are long
    enough and hold ``ensemble_size`` members; with ``decode`` every counted chunk decodes and
    every counted record parses. The damaged parts' paths are :class:`UrlPath` s."""
    run = url_path(run)
    objects = list_objects(run)

    def head(file: str, n: int) -> bytes:
        return read_bytes(run / file, n)

    return check_layout(run, meta, decode=decode,
                        store_check=functools.partial(_check_remote_store, run, objects),
                        size=objects.get, head=head)


# --- comparing run.json counts and ordering uploads (used by RemoteRuns) ---

META_NAMES = frozenset({"zarr.json", ".zarray", ".zgroup", ".zattrs", ".zmetadata"})


def key_order(rel: str) -> int:
    """Upload order: chunks, then arrays' metadata, then stores' (consolidated) metadata,
    then the JSON-lines records (run.json comes after all of these)."""
    if rel.endswith(".jsonl"):
        return 3
    leaf = rel.rsplit("/", 1)[-1]
    if leaf in META_NAMES:
        return 2 if rel.count("/") == 1 else 1
    return 0


def kept_objects(objects: dict[str, Any]) -> list[str]:
    """The parts of a remote run that hold recorded work, from its objects (key below the run
    -> size, or ``(size, etag)``), as :func:`agents.core.rundir.kept_parts` says of a folder: a
    store with a chunk of an array that is not fixed (``probe_state`` is written at creation),
    a record file that is not empty."""
    kept = set()
    for rel, info in objects.items():
        size = info[0] if isinstance(info, tuple) else info
        top, _, rest = rel.partition("/")
        if top.endswith(".jsonl") and not rest:
            if size:
                kept.add(top)
        elif rest and rest.rsplit("/", 1)[-1] not in META_NAMES and \
                rest.split("/", 1)[0] not in FIXED_DIMS:
            kept.add(top)
    return sorted(kept)


def meta_counts(meta: dict[str, Any] | None) -> dict[str, int]:
    counts = (meta or {}).get("counts")
    if not isinstance(counts, dict):
        return {}
    return {k: v for k, v in counts.items() if isinstance(v, int) and not isinstance(v, bool)}


def same_run(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two run.json describe the same training (one may be a later flush of it)."""
    return bool(a and b) and all(a.get(k) == b.get(k) for k in ("created", "seed", "algorithm"))


def not_behind(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether ``a``'s counts are each at least ``b``'s."""
    mine = meta_counts(a)
    return all(mine.get(k, 0) >= v for k, v in meta_counts(b).items())
