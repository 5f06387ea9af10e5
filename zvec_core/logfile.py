"""Where the full story of a command goes: one log file per command, never the terminal.

The terminal gets progress and one-line results; tracebacks and Prefect's own logging
(task retries, failed states with their traces, server start-up) go to a log file under
``$ZVEC_LOG_DIR`` (default ``~/.cache/zvec/logs``), named in the one line a user sees
when something went wrong.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

_KEEP = 50  # log files kept; older ones are removed when a new one is opened
_handler: logging.FileHandler | None = None


def log_dir() -> Path:
    """``$ZVEC_LOG_DIR``, else ``$XDG_CACHE_HOME/zvec/logs`` (``~/.cache/zvec/logs``)."""
    env = os.environ.get("ZVEC_LOG_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "zvec" / "logs"


def log_path() -> Path | None:
    """The current command's log file, if one was opened."""
    return Path(_handler.baseFilename) if _handler is not None else None


def open_log(command: str) -> Path:
    """Open (lazily: the file appears with its first record) this command's log file and
    attach it to the root logger; returns its path. Idempotent within a process."""
    global _handler
    if _handler is not None:
        return Path(_handler.baseFilename)
    folder = log_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        old = sorted(folder.glob("zvec-*.log"), key=lambda p: p.stat().st_mtime)
        for p in old[: max(len(old) - _KEEP + 1, 0)]:
            p.unlink(missing_ok=True)
    except OSError:
        folder = Path(os.environ.get("TMPDIR", "/tmp"))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = folder / f"zvec-{command}-{stamp}-{os.getpid()}.log"
    _handler = logging.FileHandler(path, delay=True, encoding="utf-8")
    _handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    _handler.setLevel(logging.DEBUG)
    logging.getLogger().addHandler(_handler)
    return path


def quiet_console(command: str = "run") -> None:
    """Move every logging handler that writes to the terminal onto the log file.

    Prefect configures its console handlers (``PrefectConsoleHandler``, a StreamHandler on
    stderr) when it is imported; call this after importing it. Its API handler, which sends
    flow-run logs to the server (and so to the UI), stays.
    """
    open_log(command)
    root = logging.getLogger()
    loggers = [root] + [lg for lg in logging.Logger.manager.loggerDict.values()
                        if isinstance(lg, logging.Logger)]
    for lg in loggers:
        console = [h for h in lg.handlers if _on_terminal(h)]
        for h in console:
            lg.removeHandler(h)
        # a logger that does not pass records up to the root writes to the file itself
        if console and lg is not root and not lg.propagate and _handler not in lg.handlers:
            lg.addHandler(_handler)


def _on_terminal(handler: logging.Handler) -> bool:
    if type(handler).__name__ == "PrefectConsoleHandler":
        return True
    return (isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler)
            and getattr(handler, "stream", None) in (sys.stderr, sys.stdout, sys.__stderr__,
                                                     sys.__stdout__))


def log_exception(where: str, exc: BaseException) -> Path:
    """Write ``exc`` with its traceback to the log file (opening one if needed)."""
    path = open_log(where)
    logging.getLogger("zvec").error("unexpected error in %s", where, exc_info=exc)
    _handler.flush()
    return path
