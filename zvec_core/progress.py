"""Progress of long work (reading a scan, preprocessing, completing the vehicles), told as
log records on the ``zvec.progress`` logger: ``zvec run`` draws them as progress bars on a
terminal (plain lines otherwise); elsewhere (a Prefect worker) they are ordinary log lines.
Each record carries ``zvec_progress = (task, done, total)`` for the handler to read."""

from __future__ import annotations

import logging

LOGGER = logging.getLogger("zvec.progress")
LOGGER.setLevel(logging.INFO)  # told whatever the root logger's level (a handler decides what to show)


def report(task: str, done: int, total: int) -> None:
    """``done`` of ``total`` units of ``task`` are done (e.g. "read", 2_000_000, 3_006_011)."""
    if LOGGER.isEnabledFor(logging.INFO):
        LOGGER.info("%s: %d of %d", task, done, total, extra={"zvec_progress": (task, int(done), int(total))})
