"""The artifact store on a real S3 API (issue 17): moto's server on loopback, s3fs as the
driver. A run with ``--store s3://bucket/zvec``, then a rerun that is all cache hits, and
the preflight's probe of the bucket."""

from __future__ import annotations

import json
import socket

import pytest

moto_server = pytest.importorskip("moto.server")  # the dev extra installs moto[server] and s3fs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A bucket on a local S3 server; fsspec told where it is, as a user does with
    FSSPEC_S3_ENDPOINT_URL (fsspec reads it when imported; here it is already imported)."""
    import os

    import boto3
    import fsspec.config

    port = _free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    old = {k: os.environ.get(k) for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION")}
    os.environ.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing",
                      AWS_DEFAULT_REGION="us-east-1")
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket="zvec-test")
    saved = fsspec.config.conf.get("s3")
    fsspec.config.conf["s3"] = {"endpoint_url": endpoint}
    try:
        yield endpoint
    finally:
        if saved is None:
            fsspec.config.conf.pop("s3", None)
        else:
            fsspec.config.conf["s3"] = saved
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def test_run_with_an_s3_store_then_all_cache_hits(s3, tmp_path):
    import boto3

    from flows.scan import scan_flow
    from zvec_core.synth import GarageConfig, make_garage, save_scan

    g = make_garage(GarageConfig(seed=5, size=(16.0, 12.0), cars=4, points=200_000, surface_density=20))
    scan = save_scan(g, tmp_path / "g.laz")["scan"]
    store = "s3://zvec-test/zvec"
    m1 = scan_flow(str(scan), str(tmp_path / "run1"), None, store)
    assert m1["summary"]["completed"] >= 3 and m1["store"] == store
    assert all(d["cache"] == "miss" for d in m1["instances"] if d["status"] == "completed")
    objects = boto3.client("s3", endpoint_url=s3).list_objects_v2(Bucket="zvec-test", Prefix="zvec/")
    names = [o["Key"] for o in objects.get("Contents", [])]
    assert sum(n.endswith("/_artifact.json") for n in names) >= 6  # the stages' artifacts are there
    assert not any(".zvec-probe-" in n for n in names)  # the preflight's probe was removed
    m2 = scan_flow(str(scan), str(tmp_path / "run2"), None, store)
    assert all(d["cache"] == "hit" for d in m2["instances"] if d["status"] == "completed")
    assert m2["summary"]["cache_hits"] == m1["summary"]["completed"]
    a = json.loads((tmp_path / "run1" / "manifest.json").read_text())["summary"]
    assert {k: v for k, v in a.items() if k != "cache_hits"} == {
        k: v for k, v in m2["summary"].items() if k != "cache_hits"}


def test_preflight_probes_the_bucket(s3, tmp_path):
    from zvec_core.errors import FileAccessError
    from zvec_core.preflight import check_store

    assert "reachable, writable" in check_store("s3://zvec-test/zvec").detail
    with pytest.raises(FileAccessError, match=r"s3://no-such-bucket/zvec: cannot write to the store"):
        check_store("s3://no-such-bucket/zvec")
