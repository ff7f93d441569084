"""Atomic publication of output files: nothing half-written is ever visible.

Files are written beside their destination (a temporary file, or a temporary folder for a set
of files) and renamed into place, with the permissions a plain ``open`` would have given them.

A set of files (:func:`staged_folder`) is published as a whole: the new folder is completed
beside the output folder (the files of the old folder that the new set does not replace are
hard-linked into it, so a movie written there earlier survives) and swapped with the old one in
one step, ``renameat2(RENAME_EXCHANGE)`` on Linux. A reader, or a process killed at any moment,
sees the old folder or the new one, never a mix. Where the exchange is not available (another
OS, or a filesystem without it) the fallback renames the old folder aside, the new one in and
removes the old one; a writer killed between those two renames leaves the old folder aside,
and the next writer (:func:`clean_stale`) puts it back. An existing output folder whose parent
is not writable (say, a user's folder in a root-owned one) cannot be swapped: there the files are
staged inside it and moved in one by one, as before (not atomic; a kill can leave some new files
beside old ones), and the writer lock is a file inside it.

Temporary files and folders are held with an advisory lock (``flock``) while they are written,
so :func:`clean_stale` removes only those whose writer is gone (killed). Every writer of an
output folder holds :func:`output_lock` while it writes, and calls :func:`clean_stale` under it.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

__all__ = ["umask", "staged_file", "staged_folder", "unwritable_folder", "unpublishable_folder",
           "output_lock", "clean_stale", "remove_stale_temporaries", "enclosing_runs", "real_path",
           "encodable_path", "MAX_KEPT_FILES"]

MAX_KEPT_FILES = 10_000
"""At most this many files of an existing output folder are carried over into its new version
(hard links); a bigger folder is not an output folder of ours and is refused."""

_RANDOM = "[a-z0-9_]{8}"  # tempfile's random part of a name
_PARTIAL = ".partial-"  # a staging folder: .OUT.partial-XXXXXXXX
_OLD = ".old-"  # an old folder renamed aside by the fallback publication: .OUT.old-XXXXXXXX


def umask() -> int:
    """The process's umask (read without changing it for longer than the call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def real_path(path: Path) -> Path:
    """``path`` absolute, with symbolic links resolved (a link to the output folder is kept:
    the folder it points to is the one replaced)."""
    return Path(os.path.realpath(os.path.abspath(path)))


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _abandoned(path: Path) -> bool:
    """Whether no live process holds the temporary file or folder ``path`` (see the module)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        return _try_lock(fd)  # closing drops the lock again
    finally:
        os.close(fd)


# --- single files -------------------------------------------------------------------------------


def _temporary_pattern(name: str, suffix: str | None = None) -> re.Pattern:
    suffixes = [".partial", Path(name).suffix] if suffix is None else [suffix]
    ends = "|".join(re.escape(s) for s in dict.fromkeys(suffixes) if s)
    return re.compile(rf"\.{re.escape(name)}\.{_RANDOM}(?:{ends})\Z")


def remove_stale_temporaries(path: Path, suffix: str | None = None) -> list[Path]:
    """Remove the temporary files of :func:`staged_file` that killed writers left beside ``path``
    (``.NAME.XXXXXXXX<suffix>``; ``suffix`` default: ``.partial`` or ``path``'s own suffix).

    Files still held by a live writer stay. Returns the removed paths.
    """
    path = Path(path)
    pattern = _temporary_pattern(path.name, suffix)
    removed = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for entry in entries:
        if pattern.match(entry.name) and entry.is_file(follow_symlinks=False):
            if _abandoned(Path(entry.path)):
                try:
                    os.unlink(entry.path)
                    removed.append(Path(entry.path))
                except FileNotFoundError:
                    pass
    return removed


@contextmanager
def staged_file(path: Path, suffix: str = ".partial") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else vanishes.

    Stale temporary files of ``path`` (left by a killed writer) are removed first; the new one is
    held with an advisory lock while it is written, so no other writer removes it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path, suffix)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix,
                                         dir=path.parent)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX)  # a new file: no one else holds it
        yield Path(temporary)
        os.chmod(temporary, 0o666 & ~umask())  # mkstemp's 0o600 would outlive the rename
        os.replace(temporary, path)
    finally:
        try:
            if os.path.exists(temporary):
                os.unlink(temporary)
        finally:
            os.close(handle)


@contextmanager
def encodable_path(path: Path) -> Iterator[str]:
    """Yield a name of the file ``path`` that encodes as UTF-8, for libraries that cannot take
    any other (netCDF4 raises UnicodeEncodeError on a folder name that is not UTF-8).

    ``str(path)`` where it encodes; else the folder is opened and the file named through
    ``/proc/self/fd`` (Linux); else the file is written in the temporary folder and moved to
    ``path`` on success (nothing is left there on failure).
    """
    path = Path(path)
    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        pass
    else:
        yield text
        return
    try:
        path.name.encode("utf-8")
        name_ok = True
    except UnicodeEncodeError:
        name_ok = False
    if name_ok and os.path.isdir("/proc/self/fd"):
        folder = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            alias = f"/proc/self/fd/{folder}"
            if os.path.samefile(alias, path.parent):
                yield f"{alias}/{path.name}"
                return
        finally:
            os.close(folder)
    with tempfile.TemporaryDirectory(prefix=".volatility-") as temporary:
        name = os.path.join(temporary, "file")
        yield name
        shutil.move(name, path)


# --- folders ------------------------------------------------------------------------------------


def _stale_entries(out: Path) -> tuple[list[Path], list[Path]]:
    """The staging folders and old folders of ``out`` in its parent: (partial, old)."""
    partial = re.compile(rf"\.{re.escape(out.name)}{re.escape(_PARTIAL)}{_RANDOM}\Z")
    old = re.compile(rf"\.{re.escape(out.name)}{re.escape(_OLD)}{_RANDOM}\Z")
    found: tuple[list[Path], list[Path]] = ([], [])
    try:
        entries = sorted(os.scandir(out.parent), key=lambda e: e.name)
    except OSError:
        return found
    for entry in entries:
        if not entry.is_dir(follow_symlinks=False):
            continue
        if partial.match(entry.name):
            found[0].append(Path(entry.path))
        elif old.match(entry.name):
            found[1].append(Path(entry.path))
    return found


def _in_place(out: Path) -> bool:
    """Whether ``out`` is an existing folder whose parent cannot hold staging or lock files."""
    return out.is_dir() and not os.access(out.parent, os.W_OK | os.X_OK)


def clean_stale(out: Path) -> list[Path]:
    """Tidy what killed writers left around the output folder ``out``; call it holding
    :func:`output_lock` (``out``).

    * an old folder that the fallback publication renamed aside (``.OUT.old-*``) goes back to
      ``out`` if ``out`` is missing (the writer was killed between its two renames), else it is
      removed;
    * staging folders (``.OUT.partial-*``) are removed;
    * temporary files of :func:`staged_file` directly in ``out`` (``.NAME.XXXXXXXX<suffix>``)
      are removed.

    Anything a live process still holds stays. Returns the paths removed or restored.
    """
    out = real_path(out)
    done: list[Path] = []
    partials, olds = _stale_entries(out)
    for old in olds:
        if not _abandoned(old):
            continue
        if not os.path.lexists(out):
            os.rename(old, out)  # recovery: the old folder is the last complete one
        else:
            shutil.rmtree(old, ignore_errors=True)
        done.append(old)
    if out.is_dir():  # staging folders of in-place publication
        inside = re.compile(rf"{re.escape(_PARTIAL)}{_RANDOM}\Z")
        partials += [Path(e.path) for e in os.scandir(out)
                     if inside.match(e.name) and e.is_dir(follow_symlinks=False)]
    for staging in partials:
        if _abandoned(staging):
            shutil.rmtree(staging, ignore_errors=True)
            done.append(staging)
    if out.is_dir():
        pattern = re.compile(rf"\..+\.{_RANDOM}(\.[^.]+)\Z")
        for entry in list(os.scandir(out)):
            match = pattern.match(entry.name)
            if match and entry.is_file(follow_symlinks=False):
                name = entry.name[1:-(len(match.group(1)) + 9)]
                suffix = match.group(1)
                if suffix in (".partial", Path(name).suffix) and _abandoned(Path(entry.path)):
                    os.unlink(entry.path)
                    done.append(Path(entry.path))
    return done


def unpublishable_folder(out: Path) -> str | None:
    """Why ``out`` cannot be replaced as a whole by :func:`staged_folder`, or ``None``: it is a
    mount point or the filesystem root, or it holds a mount point, a run (``run.json``) or more
    than :data:`MAX_KEPT_FILES` files (then it is no output folder of ours)."""
    out = real_path(out)
    if out.parent == out:
        return f"--out {out} is the filesystem root"
    if not out.is_dir() or _in_place(out):
        return None  # a new folder, or one written in place (see the module)
    try:
        here = real_path(Path.cwd())
    except OSError:  # the working folder was removed
        here = None
    if here is not None and (here == out or out in here.parents):
        return (f"--out {out} holds the current folder, which replacing it as a whole would "
                "pull out from under the shell: give a folder of its own, e.g. analysis")
    if os.path.ismount(out):
        return (f"--out {out} is a mount point, which cannot be replaced as a whole: give a "
                "folder inside it")
    device, count = out.stat().st_dev, 0
    for folder, subfolders, files in os.walk(out):
        if "run.json" in files:
            return (f"--out {out} holds a run ({Path(folder) / 'run.json'}): the output would "
                    "replace it; write the output to a folder of its own")
        count += len(files) + len(subfolders)
        if count > MAX_KEPT_FILES:
            return (f"--out {out} holds more than {MAX_KEPT_FILES} files: it is replaced as a "
                    "whole, so give a folder of its own")
        for name in subfolders:
            sub = os.path.join(folder, name)
            if not os.path.islink(sub) and os.stat(sub).st_dev != device:
                return (f"--out {out} holds the mount point {sub}: the output folder is "
                        "replaced as a whole, so give a folder of its own")
    return None


def _carry_over(old: Path, new: Path) -> None:
    """Hard-link (copy where a link is refused) every entry of ``old`` that ``new`` lacks."""
    for entry in os.scandir(old):
        target = new / entry.name
        if os.path.lexists(target):
            continue  # the new set replaces it
        if entry.is_symlink():
            os.symlink(os.readlink(entry.path), target)
        elif entry.is_dir():
            os.mkdir(target)
            _carry_over(Path(entry.path), target)
            shutil.copystat(entry.path, target)
        else:
            try:
                os.link(entry.path, target, follow_symlinks=False)
            except OSError:  # a filesystem without hard links, or protected_hardlinks
                shutil.copy2(entry.path, target, follow_symlinks=False)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _renameat2():
    if not sys.platform.startswith("linux"):
        return None
    try:
        function = ctypes.CDLL(None, use_errno=True).renameat2  # glibc >= 2.28
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                         ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


_RENAMEAT2 = _renameat2()


def _exchange(a: Path, b: Path) -> bool:
    """Swap the folders ``a`` and ``b`` atomically; ``False`` where that is not supported."""
    if _RENAMEAT2 is None:
        return False
    if _RENAMEAT2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _swap_by_renames(staging: Path, out: Path) -> None:
    """The fallback: ``out`` aside, ``staging`` in, the old one removed (see the module)."""
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}{_OLD}", dir=out.parent))
    os.rename(out, old)  # onto the empty folder just made
    try:
        os.rename(staging, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _publish(staging: Path, out: Path) -> None:
    if not os.path.lexists(out):
        os.rename(staging, out)
        return
    if not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "not a folder", str(out))
    _carry_over(out, staging)
    if _exchange(staging, out):
        shutil.rmtree(staging, ignore_errors=True)  # now the old folder
    else:
        _swap_by_renames(staging, out)


@contextmanager
def staged_folder(out: Path, last: str | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside ``out`` to write a set of files into.

    On success the folder replaces ``out`` as a whole (see the module): files of an existing
    ``out`` that the new set does not replace are kept (hard-linked into the new folder), files
    of the same name are replaced. On failure the folder is removed and ``out`` is untouched.
    Call it holding :func:`output_lock` (``out``); stale staging folders of ``out`` are removed
    first (:func:`clean_stale`). ``last`` only matters where the folder cannot be swapped (its
    parent is not writable) and the files are moved in one by one: it goes last.

    Raises :class:`~volatility.errors.UsageError` if ``out`` cannot be replaced as a whole
    (:func:`unpublishable_folder`), OSError if it cannot be written.
    """
    from volatility.errors import UsageError

    out = real_path(out)
    in_place = _in_place(out)
    problem = unpublishable_folder(out)
    if problem:
        raise UsageError(problem)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out)
    staging = Path(tempfile.mkdtemp(prefix=_PARTIAL if in_place else f".{out.name}{_PARTIAL}",
                                    dir=out if in_place else out.parent))
    handle = os.open(staging, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX)  # so clean_stale leaves it alone while it is ours
        mode = stat.S_IMODE(out.stat().st_mode) if out.is_dir() else 0o777 & ~umask()
        os.chmod(staging, mode)  # mkdtemp's 0o700 would outlive the rename
        yield staging
        if in_place:
            for path in sorted(staging.iterdir(), key=lambda p: p.name == last):
                os.replace(path, out / path.name)
        else:
            _publish(staging, out)
    finally:
        try:
            if os.path.lexists(staging):
                shutil.rmtree(staging, ignore_errors=True)
        finally:
            os.close(handle)


def enclosing_runs(path: Path) -> list[Path]:
    """The run directories (folders holding ``run.json``) that are ``path`` or hold it,
    innermost first."""
    real = real_path(path)
    return [folder for folder in [real, *real.parents] if (folder / "run.json").is_file()]


def unwritable_folder(out: Path) -> str | None:
    """Why files cannot be written into the folder ``out`` (made if missing), or ``None``."""
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a folder (give a folder path)"
    existing = out if out.exists() else next(p for p in out.absolute().parents if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        return f"cannot write into {existing}"
    return None


# --- the writer lock ----------------------------------------------------------------------------


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the writer lock of the output folder ``out`` while the block runs: an advisory lock
    on the file ``.<name>.lock`` beside it (so it outlives the folder being replaced), which the
    kernel drops with a killed process. Raise :class:`~volatility.errors.UsageError` naming the
    holder if another process has it.

    The lock file is removed on release (under the lock; a process that opened it just before
    sees that it was removed and opens it again), so a finished writer leaves nothing behind.
    Folders made for it are removed again if they are still empty. For an existing folder whose
    parent is not writable the lock file is ``.output.lock`` inside it.
    """
    from agents.core.locking import LockedError, exclusive_lock
    from volatility.errors import UsageError

    out = real_path(out)
    made = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
    path = out / ".output.lock" if _in_place(out) else out.parent / f".{out.name}.lock"
    held = ExitStack()
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            held.enter_context(exclusive_lock(path, str(out), remove=True))
        except LockedError as error:
            raise UsageError(str(error)) from None
        except OSError as error:
            raise UsageError(f"cannot write into {out.parent} ({error.strerror or error}): "
                             "choose another --out") from None
        with held:
            yield
    finally:
        for folder in made:  # innermost first, once the lock file is gone
            try:
                folder.rmdir()
            except OSError:
                break
