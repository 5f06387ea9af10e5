"""One run at a time per output folder.

A run holds an exclusive ``flock`` on ``.<OUT name>.zvec-lock`` beside OUT for as long as it
writes there; a second run on the same OUT is refused by the preflight check, which only
tries the lock. The lock dies with its process (no stale locks after a crash or kill -9).

The file names its holder: the PID on the first line and, when the run is a Prefect flow
run, its id on the second. It is removed when the run ends — and only then: a run killed
(kill -9), or interrupted before it could tell the Prefect server, leaves it behind, and the
next run on OUT, which takes the lock, reads in it which flow run never reported its end
(:attr:`Lock.previous`) and reports it (``flows.scan``): a run is never left Running on the
server for ever.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from .errors import FileAccessError


def lock_path(out: str | os.PathLike) -> Path:
    out = Path(out).absolute()
    return out.parent / f".{out.name}.zvec-lock"


@dataclass(frozen=True)
class Holder:
    pid: int | None
    run: str | None  # the Prefect flow run id, when it was one


@dataclass
class Lock:
    path: Path
    previous: Holder | None  # what a run that ended without removing the file left in it

    def release_file(self) -> None:
        """Remove the lock file (the lock itself is held until the block ends)."""
        with contextlib.suppress(OSError):
            os.unlink(self.path)


def _parse(text: str) -> Holder | None:
    lines = text.split()
    if not lines:
        return None
    return Holder(int(lines[0]) if lines[0].isdigit() else None, lines[1] if len(lines) > 1 else None)


def _pid(data: bytes) -> int | None:
    """The holder's PID in a lock file's bytes, None when it names none."""
    found = _parse(data.decode("ascii", "replace"))
    return None if found is None else found.pid


def holder(out: str | os.PathLike) -> int | None:
    """PID of the run that holds OUT's lock, or None when it is free (nothing is written)."""
    path = lock_path(out)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _pid(os.read(fd, 200))
            return -1 if pid is None else pid
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _open_locked(path: Path, out) -> int:
    """An fd of ``path`` holding its exclusive lock. The file a finishing run unlinks just
    after we opened it is not the lock any more: then open the new one (the usual flock +
    unlink race, which would let two runs each hold "the" lock)."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _pid(os.read(fd, 200))
            os.close(fd)
            raise FileAccessError(f"in use by another run (pid {pid or '?'}); wait for it or choose "
                                  "another --out", out) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def run_lock(out: str | os.PathLike, run: str | None = None) -> Iterator[Lock]:
    """Hold OUT's lock for the duration (``run``: this flow run's id, written in the file);
    :class:`FileAccessError` if another run holds it."""
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _open_locked(path, out)
    try:
        previous = _parse(os.read(fd, 200).decode("ascii", "replace"))
        os.lseek(fd, 0, os.SEEK_SET)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n{run or ''}\n".encode())
        lock = Lock(path, previous)
        try:
            yield lock
        finally:
            lock.release_file()
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
