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
import threading
import uuid
import weakref
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.core.format import MetaError, check_meta
from agents.core.locking import LOCK_NAME
from agents.core.remote_lock import Lock, RunLocks, release_all
from agents.core.remote_read import (
    META_NAMES,
    UrlPath,
    check_remote_run,
    filesystem,
    is_url,
    kept_objects,
    key_order,
    list_folder,
    list_objects,
    meta_counts,
    not_behind,
    object_exists,
    one_line,
    read_bytes,
    remote_error,
    same_run,
    url_path,
    zarr_store,
)
from agents.core.rundir import WRITER_FILES, RunStoreError, no_run_json_error, run_contents

__all__ = ["is_url", "UrlPath", "url_path", "filesystem", "zarr_store", "read_bytes",
           "list_objects", "list_folder", "object_exists", "check_remote_run", "remote_error",
           "default_staging", "RemoteRuns", "LEASE_SECONDS"]

LEASE_SECONDS = 300.0
"""How long a remote lock outlives its holder's last heartbeat (the holder renews it every
quarter of this, and at every push): a writer killed on another machine lets go after this."""
_BATCH_FILES = 256
_BATCH_BYTES = 32 << 20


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
            if name.startswith(".") and name not in META_NAMES or name.endswith(".partial"):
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


class RemoteRuns(RunLocks):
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
        self._held: dict[str, Lock] = {}
        self._lost: dict[str, str] = {}
        self._mutex = threading.RLock()
        self._heartbeat = heartbeat
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        atexit.register(release_all, weakref.ref(self))  # a normal exit lets go of the locks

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
        if remote is None:  # recorded work without its run.json is nobody's to write over
            kept = kept_objects(state.objects)
            if kept:
                raise no_run_json_error(self.where(name), kept)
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
        if isinstance(mine, dict) and same_run(mine, remote) and not_behind(mine, remote):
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
                     if key_order(rel) == rank]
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
            continues = same_run(meta, remote) and not_behind(meta, remote)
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
        counts = meta_counts(state.meta)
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
        return sorted(changed, key=lambda r: (key_order(r), r))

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
                f"{one_line(getattr(error, 'strerror', None) or error)}); the remote copy is "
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
