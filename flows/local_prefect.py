"""A real Prefect server and real process workers on this machine, started and stopped
as one: what the README's "Deployments" section does by hand, for the deployment test,
the pool benchmark, and anyone who wants to try the deployments on one box.

>>> with LocalPrefect(tmp) as p:                                       # doctest: +SKIP
...     p.cli("prefect", "work-pool", "create", "cpu", "--type", "process")
...     p.start("worker-cpu", "prefect", "worker", "start", "--pool", "cpu")

Every process runs in its own process group and is stopped (SIGTERM, then SIGKILL: a
worker may ignore one SIGTERM while it stops its runs) when the block ends, also on error.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalPrefect:
    """``prefect server start`` on a free loopback port with its own PREFECT_HOME under
    ``folder``; :attr:`env` is the environment for CLIs and workers talking to it."""

    def __init__(self, folder: Path, *, env: dict | None = None, startup_timeout: float = 120):
        self.folder = Path(folder)
        self.port = free_port()
        base = {k: v for k, v in (env or os.environ).items() if not k.startswith("PREFECT_")}
        self.env = {**base,
                    "PREFECT_HOME": str(self.folder / "prefect-home"),
                    "PREFECT_API_URL": f"http://127.0.0.1:{self.port}/api",
                    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                    "PREFECT_WORKER_QUERY_SECONDS": "1",
                    "PREFECT_RUNNER_POLL_FREQUENCY": "1",  # Cancel reaches a run in ~1 s, not ~10
                    "PREFECT_LOCAL_STORAGE_PATH": str(self.folder / "prefect-results"),
                    "PATH": f"{BIN}{os.pathsep}{base.get('PATH', '')}"}
        self.startup_timeout = startup_timeout
        self.logs = self.folder / "process-logs"
        self.procs: list[tuple[str, subprocess.Popen, object]] = []

    def __enter__(self) -> "LocalPrefect":
        self.logs.mkdir(parents=True, exist_ok=True)
        self.start("server", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(self.port))
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"{self.env['PREFECT_API_URL']}/health", timeout=2) as r:
                    if r.status == 200:
                        return self
            except OSError:
                time.sleep(0.5)
        self.stop()
        raise RuntimeError("prefect server did not start:\n" + self.tail())

    def __exit__(self, *exc) -> None:
        self.stop()

    def _exe(self, name: str) -> str:
        return str(BIN / name) if (BIN / name).exists() else name

    def start(self, name: str, *args: str) -> subprocess.Popen:
        """Start ``args`` in the background (its output in ``process-logs/<name>.log``)."""
        log = open(self.logs / f"{name}.log", "wb")
        p = subprocess.Popen([self._exe(args[0]), *args[1:]], env=self.env, cwd=ROOT,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append((name, p, log))
        return p

    def cli(self, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
        """Run a command to its end (from the repository root, as the README does)."""
        return subprocess.run([self._exe(args[0]), *args[1:]], env=self.env, cwd=ROOT,
                              capture_output=True, text=True, timeout=timeout)

    def stop(self) -> None:
        for _, p, _ in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 20
        for _, p, log in self.procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
            log.close()
        self.procs = []

    def tail(self, chars: int = 3000) -> str:
        out = []
        for f in sorted(self.logs.glob("*.log")):
            out.append(f"--- {f.stem}\n{f.read_text(errors='replace')[-chars:]}")
        return "\n".join(out)
