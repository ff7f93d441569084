"""Run stores on object storage (``s3://bucket/runs`` or anything else fsspec reaches).

Reading needs nothing but a URL: :func:`filesystem` and :func:`zarr_store` open it through
fsspec and zarr's ``FsspecStore`` (nothing is downloaded whole), and :func:`check_remote_run` is
:func:`agents.core.integrity.check_run` over an object listing. ``volatility.open_run`` and
``open_runs`` take URLs through these.

Writing goes through a local *staging* copy, a normal run store (:class:`RemoteRuns`): the
trainer writes ``RemoteRuns.local`` exactly as it writes a local ``--out`` (locks, crash-safe
flushes, checksums), and :meth:`RemoteRuns.push`, called after every flush, uploads what changed
since the last push: zarr chunks first, then each array's metadata, then each store's
consolidated metadata, then the JSON-lines records, and ``run.json`` *last*. An object store's
PUT replaces an object atomically, so the remote ``run.json`` always describes a flush whose data
is already uploaded, and readers, who follow its counts, never see a half-pushed one. A remote
lock object per run (``RUN/.lock``, created with an S3 conditional write) keeps a second writer
out. ``docs/object-storage.md`` states exactly what differs from a local folder.

Credentials and endpoints come the usual way: the environment (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``, ``AWS_ENDPOINT_URL`` for an S3-compatible server)
or fsspec's configuration (``~/.config/fsspec/*.json``, ``FSSPEC_S3_*`` variables).
``fsspec`` and ``s3fs`` are imported only when a URL is used.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import json
import os
import re
import socket
import sys
import threading
import time
import uuid
import weakref
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from agents.core.format import MetaError, check_meta
from agents.core.integrity import RECORDS, Damage, _count, _layout, _required
from agents.core.layout import fixed_names, row_dim
from agents.core.locking import LOCK_NAME
from agents.core.rundir import WRITER_FILES, RunStoreError, run_contents

__all__ = ["is_url", "UrlPath", "url_path", "filesystem", "zarr_store", "read_bytes",
           "list_objects", "list_folder", "object_exists", "check_remote_run", "remote_error",
           "default_staging", "RemoteRuns", "LEASE_SECONDS"]

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://")
_LOCAL = frozenset({"file", "local"})
LEASE_SECONDS = 300.0
"""How long a remote lock outlives its holder's last heartbeat (the holder renews it every
quarter of this, and at every push): a writer killed on another machine lets go after this."""
_BATCH_FILES = 256
_BATCH_BYTES = 32 << 20
_META_NAMES = frozenset({"zarr.json", ".zarray", ".zgroup", ".zattrs", ".zmetadata"})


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


def _one_line(text: Any, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def remote_error(what: str, where: Any, error: BaseException) -> RunStoreError:
    """The one-line :class:`RunStoreError` for a failed remote operation (``what`` it was
    doing: "read", "upload to", ...; ``where``: the URL), with the fix the error suggests."""
    name = type(error).__name__
    detail = _one_line(getattr(error, "strerror", None) or error) or name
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
                            f"({_one_line(error)}); for s3:// pip install "
                            "'crowd-volatility[s3]'") from None
    except ValueError as error:
        raise RunStoreError(f"{url}: {_one_line(error)}; give an s3:// URL (or another "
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
    import itertools
    import math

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
        return [Damage(store, f"cannot be opened ({type(error).__name__}: {_one_line(error)})")]
    names = sorted({k.rsplit("/", 1)[0] for k in keys
                    if k.rsplit("/", 1)[-1] in ("zarr.json", ".zarray") and "/" in k})
    damage = [Damage(store / n, "is missing (run.json or the format requires it)")
              for n in (*required, *(f for f in fixed if f not in required)) if n not in names]
    opened = _open_arrays(store, names, keys)
    decoding = []
    for array_name in names:
        path = store / array_name
        array = opened[array_name]
        if isinstance(array, Exception):
            damage.append(Damage(path, f"has unreadable metadata ({type(array).__name__})"))
            continue
        dims = list(getattr(array.metadata, "dimension_names", None) or [])
        held = array.shape[dims.index("member")] if "member" in dims else None
        if members is not None and held is not None and held != members:
            damage.append(Damage(path, f"has {held} members but run.json says ensemble_size "
                                       f"{members}"))
        rows = count
        if array_name in fixed and array.ndim:
            rows = array.shape[0]
        elif not dims or dims[0] != dim or count <= 0:
            continue
        if array.shape[0] < rows:
            damage.append(Damage(path, f"holds {array.shape[0]} {dim}s but run.json counts "
                                       f"{count}"))
            continue
        encode = getattr(array.metadata, "encode_chunk_key", None)
        if encode is not None and array.ndim:
            grid = [math.ceil(s / c) for s, c in zip(array.shape[1:], array.chunks[1:])]
            missing = []
            for coords in itertools.product(range(math.ceil(rows / array.chunks[0])),
                                            *(range(g) for g in grid)):
                key = encode(coords)
                if f"{array_name}/{key}" not in keys:
                    missing.append(key)
            if missing:
                more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
                damage.append(Damage(path / missing[0], f"chunk file is missing{more} (it "
                                                        "would read as zeros)"))
                continue
        if decode:
            decoding.append((path, array, rows))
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


def _check_remote_records(run: UrlPath, objects: dict[str, int], counts: dict[str, Any],
                          decode: bool) -> list[Damage]:
    damage = []
    for file, bytes_key, lines_key in RECORDS:
        path = run / file
        n_bytes = _count(counts, bytes_key)
        if not n_bytes:
            continue
        if file not in objects:
            damage.append(Damage(path, f"is missing but run.json counts {n_bytes} bytes of it"))
            continue
        if objects[file] < n_bytes:
            damage.append(Damage(path, f"holds {objects[file]} bytes but run.json counts "
                                       f"{n_bytes}"))
            continue
        if not decode:
            continue
        data = read_bytes(path, n_bytes)
        try:
            lines = [json.loads(line) for line in data.decode().splitlines()]
            if not data.endswith(b"\n") or not all(isinstance(x, dict) for x in lines):
                raise ValueError("not one JSON object per line")
        except ValueError as error:
            damage.append(Damage(path, f"has a damaged record in its counted part ({error})"))
            continue
        expected = _count(counts, lines_key)
        if expected is not None and expected != len(lines):
            damage.append(Damage(path, f"holds {len(lines)} records but run.json counts "
                                       f"{expected}"))
    return damage


def check_remote_run(run: str | UrlPath, meta: dict[str, Any], *,
                     decode: bool = True) -> list[Damage]:
    """:func:`agents.core.integrity.check_run` of the run at the URL ``run``: every object its
    checked ``run.json`` (``meta``) counts is there (one listing of the run), arrays are long
    enough and hold ``ensemble_size`` members; with ``decode`` every counted chunk decodes and
    every counted record parses. The damaged parts' paths are :class:`UrlPath` s."""
    run = url_path(run)
    objects = list_objects(run)
    members = meta.get("ensemble_size")
    members = members if isinstance(members, int) and not isinstance(members, bool) else None
    stores, counts = _layout(meta)
    required = _required(meta, stores)
    damage: list[Damage] = []
    for name, store in stores.items():
        if not isinstance(store, dict):
            continue
        rows = store.get("rows")
        count = _count(counts, rows) if isinstance(rows, str) else None
        dim = row_dim(store)
        if count is None or dim is None:
            continue
        damage += _check_remote_store(run, objects, name, dim, count, decode=decode,
                                      members=members,
                                      required=required.get(name, ()) if count > 0 else (),
                                      fixed=tuple(fixed_names(store)))
    damage += _check_remote_records(run, objects, counts, decode)
    return damage


# --- writing: a local staging copy, pushed after every flush ---------------------------------


def default_staging(url: str) -> Path:
    """The staging folder of ``url`` when none is given: ``$XDG_CACHE_HOME`` (or
    ``~/.cache``) ``/crowd-volatility/remote/<readable url>-<hash of the url>``."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    digest = hashlib.sha256(url.encode()).hexdigest()[:12]
    readable = re.sub(r"[^A-Za-z0-9._-]+", "_", url.split("://", 1)[-1]).strip("_")[:60]
    return cache / "crowd-volatility" / "remote" / f"{readable}-{digest}"


def _signature(stat: os.stat_result) -> tuple[int, int, int, int]:
    """What says a local file changed: a chunk is replaced by a rename (a new inode), a
    record file grows in place (size, times)."""
    return (stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)


def _local_files(run: Path) -> dict[str, tuple[tuple[int, int, int, int], int]]:
    """Every file of a staged run a remote copy holds: relative key -> (signature, size).
    The lock, temporary files and zarr's ``.partial`` files are left out; so is run.json."""
    out = {}
    for folder, subfolders, files in os.walk(run):
        subfolders[:] = [d for d in subfolders if not d.startswith(".")]
        for name in files:
            if name.startswith(".") and name not in _META_NAMES or name.endswith(".partial"):
                continue
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, run).replace(os.sep, "/")
            if rel == "run.json":
                continue
            try:
                stat = os.stat(path)
            except FileNotFoundError:
                continue
            out[rel] = (_signature(stat), stat.st_size)
    return out


def _md5(path: Path) -> str:
    digest = hashlib.md5(usedforsecurity=False)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _etag(info: dict[str, Any]) -> str | None:
    """The MD5 of an object where its ETag is one (a single-part upload), else ``None``."""
    tag = str(info.get("ETag") or info.get("etag") or "").strip('"')
    return tag if re.fullmatch(r"[0-9a-f]{32}", tag) else None


def _order(rel: str) -> int:
    """Upload order: chunks, then arrays' metadata, then stores' (consolidated) metadata,
    then the JSON-lines records (run.json comes after all of these)."""
    if rel.endswith(".jsonl"):
        return 3
    leaf = rel.rsplit("/", 1)[-1]
    if leaf in _META_NAMES:
        return 2 if rel.count("/") == 1 else 1
    return 0


def _counts(meta: dict[str, Any] | None) -> dict[str, int]:
    counts = (meta or {}).get("counts")
    if not isinstance(counts, dict):
        return {}
    return {k: v for k, v in counts.items() if isinstance(v, int) and not isinstance(v, bool)}


def _same_run(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two run.json describe the same training (one may be a later flush of it)."""
    return bool(a and b) and all(a.get(k) == b.get(k) for k in ("created", "seed", "algorithm"))


def _not_behind(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether ``a``'s counts are each at least ``b``'s."""
    mine = _counts(a)
    return all(mine.get(k, 0) >= v for k, v in _counts(b).items())


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class _Taken(Exception):
    """A conditional write found the lock object taken (or changed)."""


def _precondition_failed(error: BaseException) -> bool:
    if isinstance(error, FileExistsError):
        return True
    cause = error.__cause__ or error
    code = str(getattr(cause, "response", {}).get("Error", {}).get("Code", ""))
    return code in ("PreconditionFailed", "ConditionalRequestConflict", "412", "409") or (
        "pre-condition" in str(error) or "precondition" in str(error).lower())


@dataclass
class _Remote:
    """What this process knows the remote copy of one run holds."""

    objects: dict[str, tuple[int, str | None]]
    """Relative key -> (size, MD5 where known) of every object but run.json and the lock."""
    meta_bytes: bytes | None
    """The remote run.json as last read or written (``None``: there is none)."""
    pushed: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)
    """Relative key -> the signature of the local file known to equal the remote object."""

    @property
    def meta(self) -> dict[str, Any] | None:
        if self.meta_bytes is None:
            return None
        try:
            meta = json.loads(self.meta_bytes)
        except ValueError:
            return {}
        return meta if isinstance(meta, dict) else {}


@dataclass
class _Lock:
    key: str
    etag: str
    body: dict[str, Any]
    renewed: float


class RemoteRuns:
    """A run store at a URL, written through a local staging copy.

    ``RemoteRuns(url, staging=None)``: ``url`` is the remote ``--out`` (``s3://bucket/runs``);
    :attr:`local` the staging folder the trainer writes to, a normal run store (given, or
    :func:`default_staging` of the URL). Use it as::

        with RemoteRuns("s3://bucket/runs") as remote:
            remote.lock(names)            # refuses in one line if another writer holds one
            remote.pull(names)            # the remote runs, where the staging copy lacks them
            train(..., out=remote.local, on_flush=remote.push)

    :meth:`pull` and :meth:`push` take the locks they need themselves; leaving the ``with``
    block (or :meth:`close`) releases every lock held. Every failure is a one-line
    :class:`RunStoreError`. ``lease`` is how long a lock outlives its holder's last heartbeat
    (:data:`LEASE_SECONDS`); ``heartbeat`` renews held locks from a background thread.
    """

    def __init__(self, url: str, staging: Path | str | None = None, *,
                 lease: float = LEASE_SECONDS, heartbeat: bool = True):
        if not is_url(url):
            raise RunStoreError(f"{url} is not a URL (such as s3://bucket/runs): write local "
                                "runs without RemoteRuns")
        self.url = str(url).rstrip("/")
        self.fs, self._root = filesystem(self.url)
        self.local = Path(staging) if staging is not None else default_staging(self.url)
        """The staging folder: a normal run store the trainer writes (``--out``)."""
        try:
            self.local.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise RunStoreError(f"cannot make the staging folder {self.local} "
                                f"({error.strerror or error}): give another staging") from None
        self.lease = float(lease)
        self._s3 = hasattr(self.fs, "call_s3")
        self.conditional: bool | None = None
        """Whether the server honours conditional writes (``If-None-Match``/``If-Match``):
        then the lock is exact; ``False``: best-effort (see docs/object-storage.md). Known
        after the first lock is taken."""
        self._known: dict[str, _Remote] = {}
        self._reconciled: set[str] = set()
        self._replacing: set[str] = set()
        self._held: dict[str, _Lock] = {}
        self._lost: dict[str, str] = {}
        self._mutex = threading.RLock()
        self._heartbeat = heartbeat
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        atexit.register(_release_all, weakref.ref(self))  # a normal exit lets go of the locks

    # -- naming ----------------------------------------------------------------------------

    def _key(self, name: str, rel: str = "") -> str:
        return f"{self._root}/{name}" + (f"/{rel}" if rel else "")

    def where(self, name: str, rel: str = "") -> str:
        """The URL of the run ``name`` (or of ``rel`` inside it)."""
        return f"{self.url}/{name}" + (f"/{rel}" if rel else "")

    @staticmethod
    def _check_name(name: str) -> str:
        if not name or "/" in name or name in (".", "..") or name.startswith("."):
            raise RunStoreError(f"{name!r} is not a run name (a folder name without '/')")
        return name

    def _name_of(self, path: Path | str) -> str:
        path = Path(path)
        try:
            inside = path.resolve().parent == self.local.resolve()
        except OSError:
            inside = False
        if not inside:
            raise RunStoreError(f"{path} is not a run of the staging folder {self.local}: "
                                f"RemoteRuns({self.url!r}) pushes only the runs written there")
        return self._check_name(path.name)

    # -- locks -----------------------------------------------------------------------------

    def _split(self, key: str) -> tuple[str, str]:
        bucket, _, rest = key.partition("/")
        return bucket, rest

    def _lock_info(self, key: str) -> tuple[dict[str, Any], str, float] | None:
        """The lock object's body, ETag and age in seconds (server time), or ``None``."""
        try:
            info = self.fs.info(key)
            body = self.fs.cat_file(key)
        except FileNotFoundError:
            return None
        try:
            parsed = json.loads(body)
        except ValueError:
            parsed = {}
        modified = info.get("LastModified") or info.get("mtime")
        age = 0.0
        if hasattr(modified, "timestamp"):
            age = time.time() - modified.timestamp()
        elif isinstance(modified, (int, float)):
            age = time.time() - float(modified)
        tag = str(info.get("ETag") or info.get("etag") or "")
        return (parsed if isinstance(parsed, dict) else {}), tag, age

    def _put_lock(self, key: str, body: bytes, *, if_match: str | None = None) -> str:
        """Write the lock object: created only if absent, or replaced only if its ETag is
        ``if_match``; raise :class:`_Taken` otherwise. Returns the new ETag."""
        if self._s3 and self.conditional is not False:
            bucket, rest = self._split(key)
            condition = {"IfMatch": if_match} if if_match else {"IfNoneMatch": "*"}
            try:
                reply = self.fs.call_s3("put_object", Bucket=bucket, Key=rest, Body=body,
                                        **condition)
                return str(reply.get("ETag", ""))
            except Exception as error:
                if _precondition_failed(error):
                    raise _Taken from None
                if isinstance(error, FileNotFoundError) and if_match:
                    raise _Taken from None
                code = str(getattr(error.__cause__, "response", {}).get("Error", {})
                           .get("Code", ""))
                if code not in ("NotImplemented", "InvalidArgument", "InvalidRequest"):
                    raise
                self.conditional = False  # the server refuses the conditions: best effort
        found = self._lock_info(key)
        if (found is None) != (if_match is None) or (if_match and found[1] != if_match):
            raise _Taken
        self.fs.pipe_file(key, body)
        return str(self.fs.info(key).get("ETag") or "")

    def _probe_conditional(self, key: str, body: bytes) -> None:
        """Learn whether the server honours If-None-Match (a second create must fail)."""
        if self.conditional is not None or not self._s3:
            self.conditional = self.conditional if self._s3 else False
            return
        try:
            self._put_lock(key, body)
        except _Taken:
            self.conditional = True
            return
        self.conditional = False

    def _stale(self, body: dict[str, Any], age: float) -> str | None:
        """Why the lock ``body`` (last written ``age`` seconds ago) is stale, or ``None``."""
        pid = body.get("pid")
        if (body.get("host") == socket.gethostname() and body.get("boot") == _boot_id()
                and isinstance(pid, int) and not _alive(pid)):
            return f"its process {pid} on this machine is gone"
        if body.get("host") == socket.gethostname() and body.get("boot") != _boot_id():
            return "this machine was restarted since"
        declared = body.get("lease_s")
        lease = max(self.lease, float(declared) if isinstance(declared, (int, float)) else 0.0)
        if age > lease:
            return f"it was last renewed {age:.0f} s ago (lease {lease:.0f} s)"
        return None

    def _body(self, name: str, token: str, started: str) -> dict[str, Any]:
        command = " ".join(["volatility", *sys.argv[1:]]) if sys.argv else ""
        command = "".join(c if c.isprintable() else "?" for c in command[:300])
        return {"host": socket.gethostname(), "boot": _boot_id(), "pid": os.getpid(),
                "command": command, "token": token, "run": self.where(name),
                "started": started, "renewed": _now(), "lease_s": self.lease}

    def _acquire(self, name: str) -> _Lock:
        key = self._key(name, LOCK_NAME)
        token = uuid.uuid4().hex
        body = self._body(name, token, _now())
        data = json.dumps(body).encode()
        for _ in range(3):
            try:
                try:
                    etag = self._put_lock(key, data)
                except _Taken:
                    found = self._lock_info(key)
                    if found is None:
                        continue  # released meanwhile: try again
                    holder, tag, age = found
                    why = self._stale(holder, age)
                    if why is None:
                        raise RunStoreError(self._refusal(name, holder, age)) from None
                    try:
                        etag = self._put_lock(key, data, if_match=tag)
                    except _Taken:
                        continue
                self._probe_conditional(key, data)
                if not self.conditional:  # best effort: read it back
                    found = self._lock_info(key)
                    if found is None or found[0].get("token") != token:
                        continue
                    etag = found[1]
                return _Lock(key, etag, body, time.monotonic())
            except RunStoreError:
                raise
            except Exception as error:
                raise remote_error("lock", self.where(name), error) from None
        found = self._lock_info(key)
        raise RunStoreError(self._refusal(name, found[0] if found else {}, found[2] if found
                                          else 0.0))

    def _refusal(self, name: str, holder: dict[str, Any], age: float) -> str:
        who = f"process {holder.get('pid', '?')}"
        if holder.get("command"):
            who += f" ({_one_line(holder['command'], 120)})"
        who += f" on {holder.get('host', 'another machine')}"
        return (f"the run {self.where(name)} is being written by {who} since "
                f"{holder.get('started', '?')} (lock renewed {age:.0f} s ago); wait for it to "
                "finish or stop it, then try again (a writer killed on another machine lets go "
                f"{holder.get('lease_s', self.lease):.0f} s after its last renewal)")

    def lock(self, names: Iterable[str]) -> _Locks:
        """Take the remote lock (``URL/<name>/.lock``) of every run in ``names``, all or none.

        Refuses in one line, naming the other writer, when another holds one that is not
        stale (its process on this machine is gone, or it was not renewed for
        :attr:`lease` seconds). Returns a context manager that releases them; they are also
        released by :meth:`unlock`, :meth:`close`, or at exit.
        """
        names = [self._check_name(n) for n in names]
        taken = []
        with self._mutex:
            try:
                for name in names:
                    if name in self._held:
                        continue
                    self._held[name] = self._acquire(name)
                    self._lost.pop(name, None)
                    taken.append(name)
            except BaseException:
                self.unlock(taken)
                raise
        if self._heartbeat and self._thread is None and self._held:
            self._thread = threading.Thread(target=self._beat, name="remote-lock-heartbeat",
                                            daemon=True)
            self._thread.start()
        return _Locks(self, taken)

    def _renew(self, name: str) -> None:
        """Renew a held lock (a conditional replace: a lock broken by another writer is
        noticed here, and then nothing more is pushed)."""
        with self._mutex:
            held = self._held.get(name)
            if held is None or name in self._lost:
                return
            body = {**held.body, "renewed": _now()}
            try:
                held.etag = self._put_lock(held.key, json.dumps(body).encode(),
                                           if_match=held.etag)
                if not self.conditional:
                    found = self._lock_info(held.key)
                    if found is None or found[0].get("token") != held.body["token"]:
                        raise _Taken
                    held.etag = found[1]
            except _Taken:
                self._lost[name] = (f"lost the lock of {self.where(name)}: another writer took "
                                    "it (this one was not heard from for longer than its "
                                    "lease?); nothing more is pushed: stop this writer")
                return
            except Exception as error:
                raise remote_error("renew the lock of", self.where(name), error) from None
            held.body, held.renewed = body, time.monotonic()

    def _beat(self) -> None:
        while not self._stop.wait(max(self.lease / 4, 0.05)):
            for name in list(self._held):
                held = self._held.get(name)
                if held is not None and time.monotonic() - held.renewed >= self.lease / 4:
                    with contextlib.suppress(Exception):  # a push reports a lost lock
                        self._renew(name)

    def unlock(self, names: Iterable[str] | None = None) -> None:
        """Release the locks of ``names`` (default: every lock held); a lock another writer
        has taken since is left alone."""
        with self._mutex:
            for name in list(self._held) if names is None else list(names):
                held = self._held.pop(name, None)
                if held is None:
                    continue
                self._lost.pop(name, None)
                with contextlib.suppress(Exception):
                    if self._s3 and self.conditional:
                        bucket, rest = self._split(held.key)
                        try:
                            self.fs.call_s3("delete_object", Bucket=bucket, Key=rest,
                                            IfMatch=held.etag)
                            continue
                        except Exception as error:
                            if _precondition_failed(error) or isinstance(error,
                                                                         FileNotFoundError):
                                continue  # another writer holds it now: leave it
                    # no conditional delete: remove it only if it is still this one's
                    found = self._lock_info(held.key)
                    if found is not None and found[0].get("token") == held.body["token"]:
                        self.fs.rm_file(held.key)

    def close(self) -> None:
        """Stop the heartbeat and release every lock held."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self._thread = None
        self.unlock()
        self._stop.clear()

    def __enter__(self) -> RemoteRuns:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _holding(self, name: str) -> None:
        if name not in self._held:
            self.lock([name])
        if name in self._lost:
            raise RunStoreError(self._lost[name])

    # -- what the remote holds ---------------------------------------------------------------

    def _inventory(self, name: str, *, refresh: bool = False) -> _Remote:
        """What the remote copy of ``name`` holds: listed once (``run.json`` read first, so
        the objects listed are at least as new as the flush it describes)."""
        if name in self._known and not refresh:
            return self._known[name]
        where = self.where(name)
        try:
            meta_bytes: bytes | None = self.fs.cat_file(self._key(name, "run.json"))
        except FileNotFoundError:
            meta_bytes = None
        except Exception as error:
            raise remote_error("read", self.where(name, "run.json"), error) from None
        try:
            found = self.fs.find(self._key(name), detail=True)
        except FileNotFoundError:
            found = {}
        except Exception as error:
            raise remote_error("list", where, error) from None
        prefix = self._key(name) + "/"
        objects = {}
        for key, info in found.items():
            rel = key[len(prefix):] if key.startswith(prefix) else None
            if not rel or rel in ("run.json", LOCK_NAME, ".run.json.tmp"):
                continue
            objects[rel] = (int(info.get("size") or 0), _etag(info))
        foreign = sorted({rel.split("/", 1)[0] for rel in objects} - WRITER_FILES)
        if foreign:
            raise RunStoreError(f"{where} holds objects that are not part of a run "
                                f"({foreign[0]}{' and more' if len(foreign) > 1 else ''}); it "
                                "is not a run, so it is left alone: choose another --out")
        known = self._known.get(name)
        state = _Remote(objects, meta_bytes)
        if known is not None:  # keep what is known to match, where the listing agrees
            state.pushed = {k: s for k, s in known.pushed.items()
                            if k in objects and known.objects.get(k, (None,))[0] == objects[k][0]}
        self._known[name] = state
        return state

    # -- pull ------------------------------------------------------------------------------

    def existing(self, names: Iterable[str]) -> dict[str, dict[str, Any]]:
        """The remote ``run.json`` (parsed) of each run in ``names`` that exists remotely: one
        GET each, nothing downloaded (for refusing a run that exists, before any pull). A
        remote ``run.json`` that is not valid JSON reads as ``{}``."""
        out = {}
        for name in names:
            name = self._check_name(name)
            try:
                data = self.fs.cat_file(self._key(name, "run.json"))
            except FileNotFoundError:
                continue
            except Exception as error:
                raise remote_error("read", self.where(name, "run.json"), error) from None
            try:
                meta = json.loads(data)
            except ValueError:
                meta = {}
            out[name] = meta if isinstance(meta, dict) else {}
        return out

    def pull(self, names: Iterable[str], *, replace: bool = False) -> dict[str, str]:
        """Bring the staging copy of each run in ``names`` up to its remote copy, before
        training (a resume, or a refusal of a run that exists, needs to see it).

        Per run: ``"absent"`` (no remote run), ``"current"`` (the staging copy is the remote
        one), ``"ahead"`` (the staging copy holds flushes not yet pushed: kept, the next push
        uploads them), ``"pulled"`` (downloaded: only the objects that differ, data first,
        run.json last, then checked complete up to its counts; a damaged remote run is
        refused). ``replace`` (``--force``): nothing is downloaded and the next push replaces
        the remote run. Takes the runs' locks.
        """
        names = [self._check_name(n) for n in names]
        for name in names:
            self._holding(name)
        out = {}
        for name in names:
            if replace:
                self._inventory(name, refresh=True)
                self._replacing.add(name)
                out[name] = "replace"
            else:
                self._replacing.discard(name)
                out[name] = self._pull_one(name)
            self._reconciled.add(name)  # only once pulled whole (a failed pull reconciles none)
        return out

    def _pull_one(self, name: str) -> str:
        state = self._inventory(name, refresh=True)
        remote = state.meta
        if remote is None:
            return "absent"
        where = self.where(name, "run.json")
        if not remote:
            raise RunStoreError(f"{where} is damaged (not valid JSON); replace the run with "
                                "--force, or restore it from a copy")
        try:
            check_meta(remote, where)
        except MetaError as error:
            raise RunStoreError(str(error)) from None
        local = self.local / name
        try:
            local_bytes = (local / "run.json").read_bytes()
            mine = json.loads(local_bytes)
        except (OSError, ValueError):
            local_bytes, mine = None, None
        if isinstance(mine, dict) and _same_run(mine, remote) and _not_behind(mine, remote):
            return "current" if local_bytes == state.meta_bytes else "ahead"
        self._download(name, local, state, remote)
        return "pulled"

    def _download(self, name: str, local: Path, state: _Remote, meta: dict[str, Any]) -> None:
        from agents.core.integrity import check_run

        run_contents(local)  # refuses a folder holding anything a writer does not write
        local.mkdir(parents=True, exist_ok=True)
        (local / "run.json").unlink(missing_ok=True)  # uncommitted until the pull is whole
        files = _local_files(local)
        wanted = []
        for rel, (size, md5) in state.objects.items():
            have = files.get(rel)
            if have is not None and have[1] == size and md5 is not None and \
                    _md5(local / rel) == md5:
                continue
            wanted.append(rel)
        try:
            for batch in _batches(wanted, {r: state.objects[r][0] for r in wanted}):
                data = self.fs.cat([self._key(name, r) for r in batch])
                for rel in batch:
                    target = local / rel
                    target.parent.mkdir(parents=True, exist_ok=True)
                    tmp = target.with_name(f"{target.name}.{uuid.uuid4().hex}.partial")
                    tmp.write_bytes(data[self._key(name, rel)])
                    os.replace(tmp, target)
        except OSError as error:
            if getattr(error, "filename", None):
                raise RunStoreError(f"cannot write {error.filename} ({error.strerror or error}):"
                                    " free some space or fix its permissions, then pull "
                                    "again") from None
            raise remote_error("download", self.where(name), error) from None
        except Exception as error:
            raise remote_error("download", self.where(name), error) from None
        for rel in set(files) - set(state.objects):
            with contextlib.suppress(FileNotFoundError):
                (local / rel).unlink()
        tmp = local / ".run.json.tmp"
        tmp.write_bytes(state.meta_bytes or b"")
        os.replace(tmp, local / "run.json")
        damage = check_run(local, meta, decode=False)
        if damage:
            more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
            first = damage[0]
            rel = os.path.relpath(first.path, local)
            raise RunStoreError(f"{self.where(name)} is damaged: {rel}: {first.problem}{more}; "
                                "it cannot be resumed: restore it from a copy, or retrain with "
                                "--force")
        state.pushed = {rel: sig for rel, (sig, _) in _local_files(local).items()
                        if rel in state.objects}

    # -- push ------------------------------------------------------------------------------

    def push(self, paths: Iterable[Path | str]) -> None:
        """Upload what changed in the staged runs ``paths`` (a lockstep group) since the last
        push: the trainer's ``on_flush``. Every run's chunks first, then the arrays' metadata,
        then each store's consolidated metadata, then the records; then every ``run.json``
        (each lock renewed first); then the removal of objects the staging copy no longer
        holds. Takes the runs' locks.

        A push cut short (a kill, a network failure) leaves every remote run at its previous
        flush, or (cut between two ``run.json`` PUTs) some runs one flush ahead, as a kill
        between two ``run.json`` writes leaves a local group; the next push finishes it. A
        remote run that this staging copy does not continue (one that was not :meth:`pull` ed)
        is refused rather than overwritten.
        """
        plans = []
        for path in paths:
            name = self._name_of(path)
            self._holding(name)
            plan = self._plan(name, Path(path))
            if plan is not None:
                plans.append(plan)
        for plan in plans:  # a replaced run: its old run.json goes first
            self._hide(plan)
        for rank in range(4):
            ready = [(plan, rel) for plan in plans for rel in plan.changed
                     if _order(rel) == rank]
            sizes = {item: item[0].files[item[1]][1] for item in ready}
            for batch in _batches(ready, sizes):
                self._upload(batch)
        for plan in plans:
            self._renew(plan.name)
            if plan.name in self._lost:
                raise RunStoreError(self._lost[plan.name])
        for plan in plans:
            try:
                self.fs.pipe_file(self._key(plan.name, "run.json"), plan.meta_bytes)
            except Exception as error:
                raise remote_error("upload to", self.where(plan.name, "run.json"),
                                   error) from None
            plan.state.meta_bytes = plan.meta_bytes
            self._replacing.discard(plan.name)
        for plan in plans:
            self._remove_stale(plan)

    def _put_many(self, objects: dict[str, bytes]) -> None:
        """Upload ``{key: data}`` (concurrently)."""
        self.fs.pipe(objects)

    def _plan(self, name: str, path: Path) -> _Push | None:
        """What pushing the staged run ``path`` takes (``None``: nothing changed)."""
        try:
            meta_bytes = (path / "run.json").read_bytes()  # first: the data read later is newer
            meta = json.loads(meta_bytes)
        except FileNotFoundError:
            return None  # nothing committed locally yet
        except (OSError, ValueError) as error:
            raise RunStoreError(f"cannot read {path / 'run.json'} ({error}): the staged run is "
                                "damaged; nothing was pushed") from None
        state = self._inventory(name)
        files = _local_files(path)
        changed = self._changes(path, state, files)
        if state.meta_bytes == meta_bytes and not changed:
            return None
        remote = state.meta
        hide = False  # remove the remote run.json before any data is replaced
        if remote is not None and name in self._replacing:
            hide = True  # --force: the old run goes before any of the new one is up
        elif remote is not None and state.meta_bytes != meta_bytes:
            continues = _same_run(meta, remote) and _not_behind(meta, remote)
            if not continues and name not in self._reconciled:
                raise RunStoreError(
                    f"{self.where(name)} holds a run that the staged {path} does not continue "
                    "(it was not pulled first): pull it before training (--resume continues "
                    "it, --force replaces it)")
            # A later flush of the same run only appends: the rows and record bytes the remote
            # run.json counts stay as they are while the push replaces objects. Anything else
            # (a run rolled back and trained again, replaced) is hidden while it is pushed.
            hide = not (continues and self._appends(name, path, state, changed))
        return _Push(name, path, meta_bytes, files, changed, state, hide)

    def _appends(self, name: str, path: Path, state: _Remote, changed: list[str]) -> bool:
        """Whether every record file about to be replaced begins with the bytes the remote
        run.json counts of it (zarr rows are append-only, and a resume reproduces them bit for
        bit; record lines carry wall times, so they are compared)."""
        counts = _counts(state.meta)
        for rel in changed:
            if not rel.endswith(".jsonl") or rel not in state.objects:
                continue
            counted = counts.get(f"{rel.removesuffix('.jsonl')}_bytes", 0)
            if not counted:
                continue
            size, md5 = state.objects[rel]
            try:
                with open(path / rel, "rb") as f:
                    head = f.read(counted)
            except OSError:
                return False
            if len(head) != counted:
                return False
            if counted == size and md5 is not None:
                if hashlib.md5(head, usedforsecurity=False).hexdigest() != md5:
                    return False
                continue
            try:
                remote = self.fs.cat_file(self._key(name, rel), start=0, end=counted)
            except Exception as error:
                raise remote_error("read", self.where(name, rel), error) from None
            if remote != head:
                return False
        return True

    def _hide(self, plan: _Push) -> None:
        """Remove the remote run.json of a run whose pushed objects will not simply append to
        what it counts: until the new run.json is up, readers see no run there (rather than a
        mix)."""
        if not plan.hide or plan.state.meta_bytes is None:
            return
        try:
            self.fs.rm_file(self._key(plan.name, "run.json"))
        except FileNotFoundError:
            pass
        except Exception as error:
            raise remote_error("remove", self.where(plan.name, "run.json"), error) from None
        plan.state.meta_bytes = None

    def _remove_stale(self, plan: _Push) -> None:
        """Remove the remote objects the staging copy no longer holds (a truncation on resume,
        a run replaced with --force, a push killed long ago): after run.json, which no longer
        counts them."""
        stale = sorted(set(plan.state.objects) - set(plan.files))
        if not stale:
            return
        try:
            self.fs.rm([self._key(plan.name, rel) for rel in stale])
        except FileNotFoundError:
            pass
        except Exception as error:
            raise remote_error("remove old objects of", self.where(plan.name), error) from None
        for rel in stale:
            plan.state.objects.pop(rel, None)
            plan.state.pushed.pop(rel, None)

    def _changes(self, path: Path, state: _Remote,
                 files: dict[str, tuple[tuple[int, int, int, int], int]]) -> list[str]:
        """The staged files whose remote object differs (or is unknown), in upload order."""
        changed = []
        for rel, (sig, size) in files.items():
            if state.pushed.get(rel) == sig:
                continue
            remote = state.objects.get(rel)
            if remote is not None and remote[0] == size and remote[1] is not None:
                try:
                    same = _md5(path / rel) == remote[1]
                except FileNotFoundError:
                    continue
                if same:
                    state.pushed[rel] = sig
                    continue
            changed.append(rel)
        return sorted(changed, key=lambda r: (_order(r), r))

    def _upload(self, batch: list[tuple[_Push, str]]) -> None:
        data = {}
        for plan, rel in batch:
            try:
                data[self._key(plan.name, rel)] = (plan.path / rel).read_bytes()
            except FileNotFoundError:
                continue
        try:
            self._put_many(data)
        except Exception as error:
            plan = batch[0][0]
            raise RunStoreError(
                f"cannot upload {plan.path} to {self.where(plan.name)} ({type(error).__name__}: "
                f"{_one_line(getattr(error, 'strerror', None) or error)}); the remote copy is "
                f"intact at its last pushed flush and {self.local} holds everything: fix that "
                "and push again (the next flush, or --resume, does)") from None
        for plan, rel in batch:
            sent = data.get(self._key(plan.name, rel))
            if sent is not None:
                plan.state.pushed[rel] = plan.files[rel][0]
                md5 = hashlib.md5(sent, usedforsecurity=False).hexdigest() \
                    if rel.endswith(".jsonl") else None
                plan.state.objects[rel] = (len(sent), md5)


@dataclass(eq=False)
class _Push:
    """One staged run's part of a push."""

    name: str
    path: Path
    meta_bytes: bytes
    files: dict[str, tuple[tuple[int, int, int, int], int]]
    changed: list[str]
    state: _Remote
    hide: bool


class _Locks:
    """The locks one :meth:`RemoteRuns.lock` call took (a context manager releasing them)."""

    def __init__(self, remote: RemoteRuns, names: list[str]):
        self.remote = remote
        self.names = names

    def __enter__(self) -> _Locks:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remote.unlock(self.names)


def _release_all(ref: weakref.ref) -> None:
    remote = ref()
    if remote is not None:
        with contextlib.suppress(Exception):
            remote.close()


def _batches(keys: Sequence[Any], sizes: dict[Any, int]) -> Iterator[list[Any]]:
    """``keys`` in batches of at most :data:`_BATCH_FILES` files and about
    :data:`_BATCH_BYTES` bytes."""
    batch: list[Any] = []
    total = 0
    for key in keys:
        if batch and (len(batch) >= _BATCH_FILES or total + sizes.get(key, 0) > _BATCH_BYTES):
            yield batch
            batch, total = [], 0
        batch.append(key)
        total += sizes.get(key, 0)
    if batch:
        yield batch
