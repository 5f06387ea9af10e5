"""The artifact store directly, over a folder, file:// and memory:// (fsspec): atomic
puts, checksums verified, corrupt and missing objects never trusted."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from zvec_core.cloud import PointCloud
from zvec_core.store import ArtifactStore, array_bytes, artifact_key


@pytest.fixture(params=["folder", "file", "memory"])
def store(request, tmp_path):
    if request.param == "folder":
        return ArtifactStore(tmp_path / "s")
    if request.param == "file":
        return ArtifactStore(f"file://{tmp_path}/s")
    return ArtifactStore(f"memory://zvec-{uuid.uuid4().hex}")


def test_put_get_verify_round_trip(store):
    key = artifact_key("stage", "v1", {"a": 1}, "in")
    assert not store.verify(key) and store.record(key) is None
    store.put(key, {"x.bin": b"hello", "y.npy": array_bytes(np.arange(5))}, meta={"n": 5})
    assert store.verify(key)
    assert store.get_bytes(key, "x.bin") == b"hello"
    assert np.array_equal(store.get_array(key, "y.npy"), np.arange(5))
    assert store.meta(key) == {"n": 5}
    cloud = PointCloud(np.random.default_rng(0).random((50, 3)), origin=[5e5, 5e6, 0.0],
                       attributes={"i": np.arange(50, dtype=np.uint16)})
    ck = artifact_key("cloud", "v1", None, "in")
    store.put_cloud(ck, cloud)
    back = store.get_cloud(ck)
    assert np.array_equal(back.xyz, cloud.xyz) and np.array_equal(back.origin, cloud.origin)
    assert np.array_equal(back.attributes["i"], cloud.attributes["i"])


def test_corrupt_or_missing_objects_fail_verification(store):
    key = artifact_key("s", "v", None)
    store.put(key, {"a": b"1234", "b": b"5678"})
    with store.fs.open(store.path(key, "a"), "wb") as f:
        f.write(b"12x4")  # same size, other bytes
    assert not store.verify(key)
    store.put(key, {"a": b"1234", "b": b"5678"})
    assert store.verify(key)
    store.fs.rm(store.path(key, "b"))
    assert not store.verify(key)
    with store.fs.open(store.path(key, "_artifact.json"), "wb") as f:
        f.write(b"{not json")
    assert not store.verify(key) and store.meta(key) == {}


def test_a_put_that_fails_half_way_leaves_no_valid_artifact(store, monkeypatch):
    key = artifact_key("s", "v", None, "half")
    calls = []
    real = store._atomic

    def failing(path, data):
        calls.append(path)
        if path.endswith("_artifact.json"):
            raise OSError("disk full")
        real(path, data)

    monkeypatch.setattr(store, "_atomic", failing)
    with pytest.raises(OSError):
        store.put(key, {"a": b"1", "b": b"2"})
    assert len(calls) == 3  # both files written, the record (written last) failed
    assert not store.verify(key) and store.record(key) is None


def test_files_stored_and_copied_back_verbatim(store, tmp_path):
    src = tmp_path / "run"
    (src / "instances" / "3").mkdir(parents=True)
    (src / "scene.laz").write_bytes(b"scene" * 1000)
    (src / "instances" / "3" / "partial.ply").write_bytes(b"ply data")
    key = artifact_key("outputs", "v", None)
    store.put_files(key, {"scene.laz": src / "scene.laz",
                          "instances/3/partial.ply": src / "instances" / "3" / "partial.ply"})
    assert store.verify(key)
    out = store.get_files(key, tmp_path / "copy")
    assert sorted(out) == ["instances/3/partial.ply", "scene.laz"]
    assert (tmp_path / "copy" / "scene.laz").read_bytes() == b"scene" * 1000
    assert (tmp_path / "copy" / "instances" / "3" / "partial.ply").read_bytes() == b"ply data"


def test_a_killed_writers_temporary_files_are_swept_by_the_next_writer(store):
    """kill -9 runs no clean-up: a temporary file stays in the artifact's folder. The next
    write of that artifact removes it when its process (named in it) is gone; a live
    writer's (this process's) and another host's are left alone."""
    import subprocess
    import sys

    from zvec_core.store import _HOST, _temp_name

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    dead_pid = int(dead.stdout)
    key = "ab" + "0" * 62
    d = f"{store.root}/{key[:2]}/{key}"
    store.fs.makedirs(d, exist_ok=True)
    other_host = "f" * 6 if _HOST != "f" * 6 else "e" * 6
    killed = f"{d}/cloud.parquet.tmp-{_HOST}-{dead_pid}-0123abcd"
    live = _temp_name(f"{d}/cloud.parquet")
    elsewhere = f"{d}/cloud.parquet.tmp-{other_host}-{dead_pid}-0123abcd"
    for p in (killed, live, elsewhere):
        store.fs.pipe(p, b"half")
    store.put(key, {"cloud.parquet": b"whole"})
    assert not store.fs.exists(killed) and store.fs.exists(live) and store.fs.exists(elsewhere)
    assert store.verify(key) and store.get_bytes(key, "cloud.parquet") == b"whole"
