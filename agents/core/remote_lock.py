"""The remote lock machinery of :class:`agents.core.remote.RemoteRuns`: one lock object per
run (``RUN/.lock``, created with an S3 conditional write), renewed by a heartbeat.

:class:`RunLocks` holds the naming and locking methods :class:`~agents.core.remote.RemoteRuns`
inherits; it relies on the attributes ``RemoteRuns.__init__`` sets.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
import uuid
import weakref
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.core.locking import LOCK_NAME
from agents.core.remote_read import one_line, remote_error
from agents.core.rundir import RunStoreError

__all__ = ["Lock", "Locks", "RunLocks", "release_all"]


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
class Lock:
    key: str
    etag: str
    body: dict[str, Any]
    renewed: float


class RunLocks:
    """The naming and locking half of :class:`agents.core.remote.RemoteRuns`."""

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

    def _acquire(self, name: str) -> Lock:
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
                return Lock(key, etag, body, time.monotonic())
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
            who += f" ({one_line(holder['command'], 120)})"
        who += f" on {holder.get('host', 'another machine')}"
        return (f"the run {self.where(name)} is being written by {who} since "
                f"{holder.get('started', '?')} (lock renewed {age:.0f} s ago); wait for it to "
                "finish or stop it, then try again (a writer killed on another machine lets go "
                f"{holder.get('lease_s', self.lease):.0f} s after its last renewal)")

    def lock(self, names: Iterable[str]) -> Locks:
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
        return Locks(self, taken)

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


class Locks:
    """The locks one :meth:`RemoteRuns.lock` call took (a context manager releasing them)."""

    def __init__(self, remote: RunLocks, names: list[str]):
        self.remote = remote
        self.names = names

    def __enter__(self) -> Locks:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remote.unlock(self.names)


def release_all(ref: weakref.ref) -> None:
    remote = ref()
    if remote is not None:
        with contextlib.suppress(Exception):
            remote.close()
