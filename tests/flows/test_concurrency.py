"""Runs at the same time (issue 20): two runs of one scan against one store, in threads and
in separate processes, both finish with the same outputs and leave the store whole; two
runs into the same OUT never interleave — the second is refused, in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.contract import check_run
from tests.flows.helpers import artifact_file, run_files, store_whole
from zvec_core.synth import GarageConfig, make_garage, save_scan

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    g = make_garage(GarageConfig(seed=11, size=(16.0, 12.0), cars=4, points=300_000,
                                 surface_density=20))
    return save_scan(g, tmp_path_factory.mktemp("garage") / "g.laz")["scan"]


def _env() -> dict:
    from prefect.settings import PREFECT_API_URL

    return {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), "PYTHONPATH": str(ROOT)}


def _zvec(args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "zvec_core.cli", *args], env=_env(), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_runs_in_threads_share_one_store(scan, tmp_path):
    from flows.scan import scan_flow

    store = tmp_path / "store"

    def one(name):
        return scan_flow(str(scan), str(tmp_path / name), None, str(store))

    with ThreadPoolExecutor(max_workers=2) as pool:
        m1, m2 = pool.map(one, ["a", "b"])
    assert m1["summary"]["completed"] == m2["summary"]["completed"] >= 3
    assert m1["summary"]["failed"] == m2["summary"]["failed"] == 0
    assert run_files(tmp_path / "a") == run_files(tmp_path / "b")
    n = store_whole(store)
    # one artifact per stage and vehicle, not two: the runs shared them (the scan, its
    # preprocessing and segmentation; the normalize batch; each vehicle's canonical and
    # completed clouds; the run directory's files)
    assert n == 3 + 1 + 2 * m1["summary"]["completed"] + 1, n
    check_run(tmp_path / "a"), check_run(tmp_path / "b")


def test_two_processes_share_one_store_and_a_second_run_into_the_same_out_is_refused(scan, tmp_path):
    store = tmp_path / "store"
    a = _zvec(["run", str(scan), "--out", str(tmp_path / "a"), "--store", str(store)])
    b = _zvec(["run", str(scan), "--out", str(tmp_path / "b"), "--store", str(store)])
    out_a, err_a = a.communicate(timeout=600)
    out_b, err_b = b.communicate(timeout=600)
    assert a.returncode == 0 and b.returncode == 0, (err_a, err_b)
    assert run_files(tmp_path / "a") == run_files(tmp_path / "b")
    store_whole(store)
    # two runs into one OUT: the second, started while the first holds OUT's lock, is
    # refused in one line before it writes anything; OUT ends as the first's whole run
    import time

    from zvec_core.runlock import holder

    c = _zvec(["run", str(scan), "--out", str(tmp_path / "c"), "--store", str(tmp_path / "s2")])
    t0 = time.monotonic()
    while holder(tmp_path / "c") is None and c.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    assert holder(tmp_path / "c") is not None, "the first run never took the lock"
    d = _zvec(["run", str(scan), "--out", str(tmp_path / "c"), "--store", str(tmp_path / "s3")])
    out_d, err_d = d.communicate(timeout=600)
    out_c, err_c = c.communicate(timeout=600)
    assert c.returncode == 0, err_c
    assert d.returncode == 2 and "Traceback" not in out_d + err_d
    lines = err_d.strip().splitlines()
    assert len(lines) == 1 and "in use by another run" in lines[0], err_d
    assert not (tmp_path / "s3").exists()  # refused before its store was touched
    check_run(tmp_path / "c")
    assert run_files(tmp_path / "c") == run_files(tmp_path / "a")
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["summary"]["failed"] == 0


def test_two_different_scans_share_only_what_their_keys_match(scan, tmp_path):
    """A second scan — the first with 2 000 more floor points in an empty corner — in the
    same store: its scan, preprocessing and segmentation are its own (their keys hash its
    bytes); a vehicle of it is taken from the first's completions only where its key —
    its canonical points, the floor under it, the completer's code — is one of theirs;
    the first scan's rerun is all cache hits and byte-identical."""
    import numpy as np

    from flows.scan import scan_flow
    from zvec_core.cloud import PointCloud
    from zvec_core.io import read_cloud, write_cloud

    store = tmp_path / "store"
    m1 = scan_flow(str(scan), str(tmp_path / "a"), None, str(store))
    first = {p.parent.name for p in store.glob("*/*/_artifact.json")}
    cloud = read_cloud(scan)
    rng = np.random.default_rng(3)
    lo = cloud.xyz.min(axis=0)
    corner = np.c_[lo[:2] + rng.random((2000, 2)) * 0.5, np.full(2000, np.percentile(cloud.xyz[:, 2], 1))]
    other = tmp_path / "other.ply"
    write_cloud(other, PointCloud(np.concatenate([cloud.xyz, corner]), origin=cloud.origin))
    m2 = scan_flow(str(other), str(tmp_path / "b"), None, str(store))
    assert m2["summary"]["completed"] == m1["summary"]["completed"]
    second = {p.parent.name for p in store.glob("*/*/_artifact.json")} - first
    made = {n: [k for k in second if artifact_file(store / k[:2] / k, n)]
            for n in ("record.json", "instances.json", "info.json")}
    assert len(made["record.json"]) == 1 and len(made["instances.json"]) == 1  # its own stages
    done_b = [d for d in m2["instances"] if d["status"] == "completed"]
    hits = [d for d in done_b if d["cache"] == "hit"]
    # every vehicle either made anew or a completion of the first scan's (its key matched)
    assert len(made["info.json"]) + len(hits) == len(done_b)
    assert len(first & {k for k in first if artifact_file(store / k[:2] / k, "info.json")}) == m1["summary"]["completed"]
    m3 = scan_flow(str(scan), str(tmp_path / "a2"), None, str(store))
    assert all(d["cache"] == "hit" for d in m3["instances"] if d["status"] == "completed")
    assert run_files(tmp_path / "a") == run_files(tmp_path / "a2")
