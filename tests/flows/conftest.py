"""One Prefect test server for the whole session (start-up takes 10–20 s here)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
if "PREFECT_HOME" not in os.environ:
    _home = tempfile.mkdtemp(prefix="zvec-prefect-home-")
    os.environ["PREFECT_HOME"] = _home
    # the session's Prefect home (its database, logs) goes when the session ends
    atexit.register(shutil.rmtree, _home, ignore_errors=True)

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def prefect_server():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield
