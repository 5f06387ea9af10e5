"""Deployments on a real Prefect server with real workers, exactly as the README says
(issue 17): `prefect server start`, `prefect work-pool create`, `prefect deploy --all
--prefect-file deployments/prefect.yaml`, `prefect worker start` for both pools, then
`prefect deployment run 'scan/zvec-scan' --param ... --watch`.

Nothing here is served in-process: the workers read deployments/prefect.yaml's pull step
and entry points like a user's would. Everything started is stopped, also on failure.
"""

from __future__ import annotations

import json
import time

import pytest

from flows.local_prefect import LocalPrefect
from tests.contract import check_run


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


def _deploy_and_start_workers(prefect) -> None:
    """The README's setup commands, then a worker for each pool."""
    for args in README_SETUP:
        res = prefect.cli(*args)
        assert res.returncode == 0, res.stdout + res.stderr
    prefect.start("worker-cpu", "prefect", "worker", "start", "--pool", "cpu")
    prefect.start("worker-gpu", "prefect", "worker", "start", "--pool", "gpu", "--limit", "1")


def test_deployment_run_on_real_workers(prefect, tmp_path):
    from prefect.client.orchestration import SyncPrefectClient

    from zvec_core.synth import GarageConfig, make_garage, save_scan

    t_start = time.perf_counter()
    (tmp_path / "data").mkdir()
    g = make_garage(GarageConfig(seed=7, size=(20.0, 15.0), cars=6, points=400_000, surface_density=20))
    scan = save_scan(g, tmp_path / "data" / "level2.laz")["scan"]
    _deploy_and_start_workers(prefect)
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
    check_run(out)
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


def test_cancel_a_deployment_run_mid_fan_out(prefect, tmp_path):
    """`prefect flow-run cancel` (the UI's Cancel) on a scan run while its complete-vehicles
    child runs on the gpu pool (issue 24): parent and child end Cancelled, not Completed,
    and the store holds only whole artifacts (every record verifies)."""
    import re

    from prefect.client.orchestration import SyncPrefectClient

    from zvec_core.store import RECORD, ArtifactStore
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    (tmp_path / "data").mkdir()
    g = make_garage(GarageConfig(seed=8, size=(60.0, 30.0), cars=60, points=2_000_000,
                                 surface_density=20))
    scan = save_scan(g, tmp_path / "data" / "level3.laz")["scan"]
    _deploy_and_start_workers(prefect)
    out = tmp_path / "runs" / "level3"
    res = prefect.cli("prefect", "deployment", "run", "scan/zvec-scan", "--param", f"scan={scan}",
                      "--param", f"out={out}")
    assert res.returncode == 0, res.stdout + res.stderr
    parent_id = re.search(r"UUID: ([0-9a-f-]{36})", res.stdout).group(1)

    def runs(client):
        parent = client.read_flow_run(parent_id)
        children = [r for r in client.read_flow_runs() if r.parameters.get("items")]
        return parent, children

    with SyncPrefectClient(prefect.env["PREFECT_API_URL"]) as client:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:  # wait for the fan-out: a child run completing vehicles
            parent, children = runs(client)
            if children and children[0].state.is_running():
                break
            assert not parent.state.is_final(), f"{parent.state} before the fan-out" + prefect.tail()
            time.sleep(0.5)
        else:
            raise AssertionError("no complete-vehicles run started" + prefect.tail())
        time.sleep(1.0)  # a vehicle into it
        t0 = time.perf_counter()
        res = prefect.cli("prefect", "flow-run", "cancel", parent_id)
        assert res.returncode == 0, res.stdout + res.stderr
        while time.monotonic() < deadline:
            parent, children = runs(client)
            if parent.state.is_final() and all(c.state.is_final() for c in children):
                break
            time.sleep(0.5)
        seconds = time.perf_counter() - t0
        print(f"\ncancel → parent {parent.state.type.value}, children "
              f"{[c.state.type.value for c in children]} after {seconds:.1f} s")
        assert parent.state.is_cancelled(), parent.state
        assert children and all(c.state.is_cancelled() for c in children), \
            [c.state for c in children] + [prefect.tail()]
        from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

        tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(
            id=FlowRunFilterId(any_=[c.id for c in children])))
        n_items = sum(len(c.parameters["items"]) for c in children)
        done = sum(t.state is not None and t.state.is_completed() for t in tasks)
        print(f"vehicle tasks completed before the cancel took effect: {done} of {n_items}")
        assert done < n_items  # the child stopped mid-way, it did not run to the end
    assert not (out / "manifest.json").exists()
    store = ArtifactStore(str(tmp_path / "store"))
    records = list((tmp_path / "store").rglob(RECORD))
    assert records and all(store.verify(p.parent.name) for p in records)
    assert [p for p in (tmp_path / "store").rglob("*") if ".tmp" in p.name] == []
