"""Stopping ``zvec run`` on Ctrl-C or SIGTERM: within about a second, cleanly.

Python's default Ctrl-C raises ``KeyboardInterrupt`` in the main thread, where Prefect's
task engine takes it for a task failure (and retries the stage), and Prefect's flow engine
swaps SIGTERM for its own handler, which unwinds the flow but leaves the temporary Prefect
server (a uvicorn child process) running. So the CLI's run commands hold :func:`armed` instead, and the scan
flow re-arms it on entry (:func:`rearm`, a no-op on workers, where Prefect's SIGTERM handling
is what cancellation from the UI relies on).

On the first signal the handler, in the main thread, stops the work there (it does not
return to it), and a helper thread:

1. prints one line: ``interrupted during <stage>; finished work is kept in the store —
   rerun to continue``;
2. runs the registered cleanups, together bounded in time: temporary files being written are
   removed (every writer registers its temporary name, :func:`temporary`), the flow run is
   set Cancelled on the Prefect server and then the run lock file removed (if the server
   does not answer in time, the lock file keeps the run's id and the next run on OUT
   reports it);
3. stops every child process (the temporary Prefect server and anything it started),
   SIGTERM then SIGKILL;
4. ends the process with 130 (SIGINT) or 143 (SIGTERM), ``os._exit``, so no worker thread
   carries on writing.

A second signal ends the process at once with the same code. What is in the store is
complete and checksummed (records are written last, temporary names never read), so the
next run takes every finished stage and vehicle from there.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

# registrations are single dict operations (atomic under the GIL), not guarded by a lock:
# the handler interrupts the main thread wherever it is, a lock included
_temps: dict[int, tuple[str, object]] = {}  # token → (path, fsspec filesystem or None)
_cleanups: dict[int, Callable[[], None]] = {}
_tokens = itertools.count()
_armed = False
_signalled = 0
stage = "startup"
_status = None  # a rich Status (spinner) to stop before the line is printed

# all cleanups together (they run at once); the process ends even if one hangs (what the
# Prefect server is not told in time, the next run on OUT reports: zvec_core.runlock)
CLEANUP_SECONDS = 1.5
CHILD_GRACE_SECONDS = 0.3


def is_temporary(name: str) -> bool:
    """Whether a file name is one of ZVeC's temporary names: ``.NAME.xxxx.tmp`` (atomic
    writes) or ``.NAME.tmp-xxxx`` (files copied from the store)."""
    return name.startswith(".") and (name.endswith(".tmp") or ".tmp-" in name)


@contextlib.contextmanager
def temporary(path: str | os.PathLike, fs=None) -> Iterator[None]:
    """Register ``path`` (a temporary file being written; on ``fs`` if given) for removal
    if the process is interrupted before the block ends."""
    token = next(_tokens)
    _temps[token] = (str(path), fs)
    try:
        yield
    finally:
        _temps.pop(token, None)


@contextlib.contextmanager
def on_interrupt(fn: Callable[[], None]) -> Iterator[None]:
    """Run ``fn`` if the process is interrupted while the block runs."""
    token = next(_tokens)
    _cleanups[token] = fn
    try:
        yield
    finally:
        _cleanups.pop(token, None)


def set_stage(name: str) -> None:
    global stage
    stage = name


def set_status(status) -> None:
    global _status
    _status = status


@contextlib.contextmanager
def armed(first_stage: str = "startup") -> Iterator[None]:
    """Handle SIGINT and SIGTERM as above while the block runs (the CLI's run commands);
    the previous handlers are put back after it. Nested use is one arming."""
    global _armed
    if _armed or threading.current_thread() is not threading.main_thread():
        set_stage(first_stage)
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    _armed = True
    set_stage(first_stage)
    rearm()
    try:
        yield
    finally:
        _armed = False
        set_status(None)
        for s, h in previous.items():
            signal.signal(s, h)


def rearm() -> None:
    """Put the handlers back while :func:`armed` holds (Prefect's flow engine replaces the
    SIGTERM handler while a flow runs); nothing otherwise, or outside the main thread."""
    if not _armed or threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def _handler(signum, frame) -> None:
    global _signalled
    code = 128 + signum
    _signalled += 1
    if _signalled > 1:  # the second Ctrl-C: at once
        os._exit(code)
    threading.Thread(target=_shutdown, args=(code,), name="zvec-interrupt", daemon=True).start()
    while True:  # the main thread stops here; a further signal still reaches the handler
        time.sleep(0.05)


def _shutdown(code: int) -> None:
    try:
        if _status is not None:
            with contextlib.suppress(Exception):
                _status.stop()
        sys.stderr.write(f"zvec: interrupted during {stage}; finished work is kept in the store "
                         "— rerun to continue\n")
        sys.stderr.flush()
        _run_cleanups(time.monotonic() + CLEANUP_SECONDS)
        stop_children()
    finally:
        os._exit(code)


def _run_cleanups(deadline: float) -> None:
    temps, cleanups = _snapshot(_temps), _snapshot(_cleanups)
    for path, fs in temps:
        with contextlib.suppress(Exception):
            if fs is None:
                os.unlink(path)
            else:
                fs.rm(path)
    threads = [threading.Thread(target=_quietly, args=(fn,), daemon=True) for fn in cleanups]
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))


def _snapshot(d: dict) -> list:
    for _ in range(100):  # another thread may add or remove an entry meanwhile
        try:
            return list(d.values())
        except RuntimeError:
            continue
    return []


def _quietly(fn: Callable[[], None]) -> None:
    with contextlib.suppress(Exception):
        fn()


def descendants(pid: int | None = None) -> list[int]:
    """PIDs of every process below ``pid`` (default: this one), read from /proc."""
    pid = os.getpid() if pid is None else pid
    parent_of: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses
        fields = stat[stat.rfind(")") + 2:].split()
        parent_of[int(entry.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent_of.items() if pp == p]
        found += kids
        frontier += kids
    return found


def stop_children() -> None:
    """SIGTERM to every descendant process, then SIGKILL to those still there."""
    kids = descendants()
    for pid in kids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + CHILD_GRACE_SECONDS
    while kids and time.monotonic() < deadline:
        kids = [p for p in kids if alive(p)]
        time.sleep(0.02)
    for pid in kids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


def alive(pid: int) -> bool:
    """Whether process ``pid`` of this host still runs (an exited, unreaped zombie does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    try:  # a zombie (exited, not yet reaped) is gone for our purpose
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
