"""Deployment steps of ``deployments/prefect.yaml`` (imported by a worker before it runs a
flow, so this module imports nothing heavy).

Prefect's prefect.yaml templating substitutes ``{{ $VAR }}`` but has no Jinja filters
(``{{ $X | default(...) }}`` stays a literal string — NOTES.md), and a placeholder whose
variable is unset is dropped from the step's arguments at run time. So the default lives
here: the folder that holds the ``flows`` package this worker has installed.
"""

from __future__ import annotations

import os
from pathlib import Path


def set_working_directory(directory: str | None = None) -> dict:
    """Pull step: ``cd`` into ZVeC's code before the flow's entry point is loaded.

    Parameters
    ----------
    directory : str, optional
        ``$ZVEC_REPO`` when the worker has it set; otherwise the folder that holds the
        installed ``flows`` package — the repository for an editable install
        (``make setup``), site-packages for ``pip install .`` (the Docker images), either
        of which has ``flows/scan.py`` where the deployments' entry points name it.
    """
    import flows

    path = Path(directory).expanduser() if directory else Path(flows.__file__).resolve().parents[1]
    if not (path / "flows" / "scan.py").is_file():
        raise FileNotFoundError(
            f"ZVeC's flows are not in {path} (no flows/scan.py): set ZVEC_REPO on the worker to "
            "the folder holding them, or unset it to use the installed package")
    os.chdir(path)
    return {"directory": str(path)}
