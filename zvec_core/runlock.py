"""One run at a time per output folder.

A run holds an exclusive ``flock`` on ``.<OUT name>.zvec-lock`` beside OUT for as long as it
writes there; a second run on the same OUT is refused by the preflight check, which only
tries the lock. The lock dies with its process (no stale locks after a crash or kill -9);
the small file is removed when the run ends.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path
from typing import Iterator

from . import interrupt
from .errors import FileAccessError


def lock_path(out: str | os.PathLike) -> Path:
    out = Path(out).absolute()
    return out.parent / f".{out.name}.zvec-lock"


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
            text = os.read(fd, 32).decode("ascii", "replace").strip()
            return int(text) if text.isdigit() else -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def run_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold OUT's lock for the duration; :class:`FileAccessError` if another run holds it."""
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.read(fd, 32).decode("ascii", "replace").strip() or "?"
            raise FileAccessError(f"in use by another run (pid {pid}); wait for it or choose "
                                  "another --out", out) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        try:
            with interrupt.on_interrupt(lambda: os.unlink(path)):
                yield path
        finally:
            with contextlib.suppress(OSError):
                os.unlink(path)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
