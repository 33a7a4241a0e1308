"""One run per output folder: the lock file ``study.lock`` (see `study_lock`)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from ..errors import InputError
from ._files import check_own_path
from ._files import remove as _remove
from ._files import warn as _warn

LOCK_FILE = "study.lock"
_HELD: dict[str, _FolderLock] = {}  # resolved folder -> the lock this process holds on it


class StudyBusyError(InputError):
    """Another live run holds the folder's lock (the CLI exits 2)."""


def _flock(fd: int) -> bool | None:
    """Try an exclusive, non-blocking ``flock`` on `fd`: True if taken,
    False if another open file holds it, None if the file system (or the
    OS) has no flock, where the pid in the file decides instead."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL, errno.ENOSYS):
            return None
        raise


def _read_holder(fd: int) -> dict:
    """The lock file's ``{"pid", "host"}`` (empty if unreadable: a lock
    being written, or damaged)."""
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode())
        if isinstance(data, dict) and isinstance(data.get("pid"), int):
            return data
    except (ValueError, UnicodeDecodeError, OSError):
        pass
    return {}


def _pid_alive(holder: dict) -> bool:
    """Whether the lock's process may still run (unknown host: assume so)."""
    if not holder:
        return False
    if holder.get("host") != socket.gethostname():
        return True
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


class _FolderLock:
    """The lock of one output folder held by this process (see `study_lock`)."""

    def __init__(self, folder: Path, path: Path, fd: int, made_folder: bool):
        self.folder, self.path, self.fd, self.made_folder = folder, path, fd, made_folder
        self.depth = 1

    def release(self) -> None:
        try:
            if _same_file(self.fd, self.path) and _read_holder(self.fd).get("pid") == os.getpid():
                _remove(self.path)  # while still flock-ed: a waiter then sees a new file, not this one
        finally:
            os.close(self.fd)
        if self.made_folder:
            with contextlib.suppress(OSError):
                self.folder.rmdir()  # nothing was written: leave no empty folder behind


def _busy(folder: Path, path: Path, holder: dict) -> StudyBusyError:
    who = f"pid {holder['pid']} on {holder.get('host', '?')}" if holder else "a process that has not written its pid yet"
    return StudyBusyError(
        f"{folder}: another study is running in this folder ({who}; lock {path}). "
        f"Wait for it to finish or choose another --out; if that process no longer exists, delete {path}"
    )


def _acquire(folder: Path) -> _FolderLock:
    made = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{folder}: cannot create the output folder ({e.strerror})") from None
    path = folder / LOCK_FILE
    # a folder there crashed os.open (IsADirectoryError); a link would have the lock written through it
    check_own_path(path, "lock file")
    me = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
    for _ in range(10):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            created = True
        except FileExistsError:
            try:
                fd = os.open(path, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0))  # a link made since the check: ELOOP
            except FileNotFoundError:
                continue  # released in between: try to create it again
            except OSError:
                check_own_path(path, "lock file")  # what is there now, named
                raise
            created = False
        except OSError as e:
            raise InputError(f"{path}: cannot create the lock file ({e.strerror})") from None
        got = _flock(fd)
        if got is False:
            # held: by a live run, or by one that took over a stale lock (or our
            # fresh file) an instant before us; either way it is not ours
            holder = _read_holder(fd)
            os.close(fd)
            raise _busy(folder, path, holder)
        if not _same_file(fd, path):
            os.close(fd)  # removed (released) between our open and flock: start over
            continue
        if not created:
            holder = _read_holder(fd)
            if got is None and _pid_alive(holder):
                os.close(fd)
                raise _busy(folder, path, holder)
            # flock taken on an existing file: its creator's process has ended
            # (the kernel drops a flock with the process, SIGKILL included)
            what = f"pid {holder['pid']}, no longer running" if holder else "empty or damaged"
            _warn(f"{path}: taking over a stale lock ({what})")
        os.ftruncate(fd, 0)
        os.pwrite(fd, (me + "\n").encode(), 0)
        os.fsync(fd)
        return _FolderLock(folder, path, fd, made and created)
    raise InputError(f"{path}: could not take the lock (it keeps changing); is another study starting here?")


@contextlib.contextmanager
def study_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of a study's output folder for the block.

    Protocol: the lock is the file ``FOLDER/study.lock``, created with
    ``O_CREAT | O_EXCL`` and holding ``{"pid", "host", "started"}`` (JSON);
    the holder also keeps an exclusive ``flock`` on it, which the kernel
    drops when the process ends however it ends. A second run finds the
    file, fails to take the flock and raises `StudyBusyError` (an
    `InputError`: exit 2) naming the folder and the holder's pid. A lock
    whose flock is free is stale (its process died, e.g. SIGKILL): it is
    taken over, with a one-line warning. Where flock is unavailable (some
    network file systems) a lock is stale when its pid no longer exists on
    this host. On leaving the block (normally, on an error or
    KeyboardInterrupt) the file is removed, and so is the folder if this
    lock created it and it is still empty. Re-entrant within a process.

    Yields the folder.
    """
    folder = Path(folder)
    key = str(folder.resolve())
    held = _HELD.get(key)
    if held is not None:
        held.depth += 1
    else:
        held = _HELD[key] = _acquire(folder)
    try:
        yield folder
    finally:
        held.depth -= 1
        if held.depth == 0:
            del _HELD[key]
            held.release()
