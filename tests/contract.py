"""The run-directory contract check (``../shared/tools/check_run.py``, the checker other
programs' authors use) run on a test's run directory.

Without the checker the test fails, naming it, rather than passing unchecked; set
``ZVEC_CONTRACT_CHECK=skip`` to run the suite on a machine that lacks ``../shared``
(``.ci/run`` does so, and says so, only when the folder is absent).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

CHECK_RUN = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "check_run.py"


def check_run(run: Path) -> None:
    if not CHECK_RUN.is_file():
        if os.environ.get("ZVEC_CONTRACT_CHECK") == "skip":
            return
        pytest.fail(f"{CHECK_RUN} not found: the run-directory contract cannot be checked "
                    "(ZVEC_CONTRACT_CHECK=skip runs without it)")
    res = subprocess.run([sys.executable, str(CHECK_RUN), str(run)], capture_output=True, text=True)
    assert res.returncode == 0 and " 0 problem(s)" in res.stdout, res.stdout + res.stderr
