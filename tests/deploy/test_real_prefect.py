"""Deployments on a real Prefect server with real workers, exactly as the README says
(issue 17): `prefect server start`, `prefect work-pool create`, `prefect deploy --all
--prefect-file deployments/prefect.yaml`, `prefect worker start` for both pools, then
`prefect deployment run 'scan/zvec-scan' --param ... --watch`.

Nothing here is served in-process: the workers read deployments/prefect.yaml's pull step
and entry points like a user's would. Everything started is stopped, also on failure.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

from flows.local_prefect import LocalPrefect

ROOT = Path(__file__).resolve().parents[2]
CHECK_RUN = ROOT.parent / "shared" / "tools" / "check_run.py"

README_SETUP = [  # the README's "Deployments" commands (`make deploy` runs these four)
    ("prefect", "work-pool", "create", "cpu", "--type", "process"),
    ("prefect", "work-pool", "create", "gpu", "--type", "process"),
    ("prefect", "work-pool", "set-concurrency-limit", "gpu", "1"),
    ("prefect", "--no-prompt", "deploy", "--all", "--prefect-file", "deployments/prefect.yaml"),
]


@pytest.fixture
def prefect(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k != "ZVEC_REPO"}  # the default is tested
    env.update(ZVEC_STORE=str(tmp_path / "store"), ZVEC_LOG_DIR=str(tmp_path / "logs"))
    with LocalPrefect(tmp_path, env=env) as p:
        yield p


def test_deployment_run_on_real_workers(prefect, tmp_path):
    from prefect.client.orchestration import SyncPrefectClient

    from zvec_core.synth import GarageConfig, make_garage, save_scan

    t_start = time.perf_counter()
    (tmp_path / "data").mkdir()
    g = make_garage(GarageConfig(seed=7, size=(20.0, 15.0), cars=6, points=400_000, surface_density=20))
    scan = save_scan(g, tmp_path / "data" / "level2.laz")["scan"]
    for args in README_SETUP:
        res = prefect.cli(*args)
        assert res.returncode == 0, res.stdout + res.stderr
    prefect.start("worker-cpu", "prefect", "worker", "start", "--pool", "cpu")
    prefect.start("worker-gpu", "prefect", "worker", "start", "--pool", "gpu", "--limit", "1")
    out = tmp_path / "runs" / "level2"
    t0 = time.perf_counter()
    res = prefect.cli("prefect", "deployment", "run", "scan/zvec-scan", "--param", f"scan={scan}",
                      "--param", f"out={out}", "--watch")
    seconds = time.perf_counter() - t0
    assert res.returncode == 0, res.stdout + res.stderr + prefect.tail()
    print(f"\ndeployment run {seconds:.1f} s; the whole test up to here {time.perf_counter() - t_start:.1f} s")

    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["summary"]["completed"] >= 5 and manifest["summary"]["failed"] == 0
    assert manifest["stages"]["complete"]["fanout"] == "gpu-pool"
    if CHECK_RUN.is_file():
        check = prefect.cli(sys.executable, str(CHECK_RUN), str(out))
        assert check.returncode == 0 and " 0 problem(s)" in check.stdout, check.stdout
    with SyncPrefectClient(prefect.env["PREFECT_API_URL"]) as client:
        runs = client.read_flow_runs()
        scan_runs = [r for r in runs if r.parameters.get("scan") == str(scan)]
        assert len(scan_runs) == 1 and scan_runs[0].state.is_completed()
        assert scan_runs[0].work_pool_name == "cpu"
        children = [r for r in runs if r.parameters.get("items")]
        assert len(children) == 1 and children[0].state.is_completed()  # one batch, not a run per vehicle
        assert children[0].work_pool_name == "gpu"
        assert len(children[0].parameters["items"]) == manifest["summary"]["completed"]
        keys = {a.key for a in client.read_artifacts()}
        assert {"zvec-vehicles", "zvec-summary"} <= keys
    # the same deployment into a new OUT (a nightly job): everything from the store
    out2 = tmp_path / "runs" / "nightly"
    res = prefect.cli("prefect", "deployment", "run", "scan/zvec-scan", "--param", f"scan={scan}",
                      "--param", f"out={out2}", "--watch")
    assert res.returncode == 0, res.stdout + res.stderr + prefect.tail()
    m2 = json.loads((out2 / "manifest.json").read_text())
    assert m2["summary"]["cache_hits"] == manifest["summary"]["completed"]
