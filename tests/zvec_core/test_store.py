"""The artifact store directly, over a folder, file:// and memory:// (fsspec): atomic
puts, checksums verified, corrupt and missing objects never trusted."""

from __future__ import annotations

import hashlib
import io
import os
import time
import uuid
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from zvec_core import interrupt
from zvec_core.cloud import PointCloud
from zvec_core.store import (_HOST, _TEMP, ArtifactStore, _temp_name, array_bytes, artifact_key, bytes_key,
                             default_store, json_bytes)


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


def test_two_writers_of_one_artifact_at_once_leave_one_whole(store):
    """Two runs write one artifact at the same time with different bytes (timings in a
    record, a GPU completion): their writes interleave file by file, the first's record
    last. What is left verifies and holds one writer's files together, never a mix; each
    record only ever names its own writer's files, so a reader holding the first's record
    still reads the first's bytes."""
    key = artifact_key("s", "v", None, "two")
    mine, theirs = {"a": b"a-1", "b": b"b-1"}, {"a": b"a-2", "b": b"b-2"}
    other = ArtifactStore(store.url)
    real = store._atomic

    def interleaved(path, data):
        real(path, data)
        if data == mine["a"]:  # the other writer runs whole between our two files
            other.put(key, theirs)

    store._atomic = interleaved
    store.put(key, mine)
    assert store.verify(key)
    assert {n: store.get_bytes(key, n) for n in "ab"} == mine  # ours, written last
    stored = {Path(p).name for p in store.fs.ls(store._dir(key), detail=False)}
    assert {f"{hashlib.sha256(d).hexdigest()[:16]}-{n}" for n, d in theirs.items()} <= stored  # for its readers
    other.put(key, theirs)  # and a writer after us: its record, its files
    assert store.verify(key) and {n: store.get_bytes(key, n) for n in "ab"} == theirs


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
    assert out == {"instances/3/partial.ply": tmp_path / "copy" / "instances" / "3" / "partial.ply",
                   "scene.laz": tmp_path / "copy" / "scene.laz"}
    assert (tmp_path / "copy" / "scene.laz").read_bytes() == b"scene" * 1000
    assert (tmp_path / "copy" / "instances" / "3" / "partial.ply").read_bytes() == b"ply data"


def test_a_killed_writers_temporary_files_are_swept_by_the_next_writer(store):
    """kill -9 runs no clean-up: a temporary file stays in the artifact's folder. The next
    write of that artifact removes it when its process (named in it) is gone; a live
    writer's (this process's) and another host's are left alone."""
    import subprocess
    import sys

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


def test_keys_are_stable_and_depend_on_everything_that_made_the_artifact():
    """The key format is the cache contract: a store written by one version is read by the
    next, so its bytes are pinned (a change must be deliberate, and bumps every key)."""
    doc = '{"config": {"a": 1, "b": "x"}, "inputs": ["k1", "k2"], "stage": "segment", "version": "3"}'
    assert artifact_key("segment", "3", {"b": "x", "a": 1}, "k1", "k2") == hashlib.sha256(doc.encode()).hexdigest()
    base = artifact_key("s", "v", {"a": 1}, "i")
    others = [artifact_key("t", "v", {"a": 1}, "i"), artifact_key("s", "w", {"a": 1}, "i"),
              artifact_key("s", "v", {"a": 2}, "i"), artifact_key("s", "v", {"a": 1}, "j"),
              artifact_key("s", "v", {"a": 1}), artifact_key("s", "v", {"a": 1}, "i", "i")]
    assert len({base, *others}) == 7
    assert artifact_key("s", "v", None) == artifact_key("s", "v", {})  # no config is the empty config
    assert artifact_key("s", "v", {"p": Path("a/b")}) == artifact_key("s", "v", {"p": "a/b"})
    assert bytes_key(b"abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"  # FIPS 180-2


def test_default_store_location(monkeypatch, tmp_path):
    monkeypatch.setenv("ZVEC_STORE", "s3://bucket/zvec")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_store() == "s3://bucket/zvec"
    monkeypatch.delenv("ZVEC_STORE")
    assert default_store() == str(tmp_path / "xdg" / "zvec" / "store")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_store() == str(tmp_path / "home" / ".cache" / "zvec" / "store")


def test_records_meta_and_json_round_trip(store, tmp_path):
    assert ArtifactStore(store.url).url == store.url  # a second store over the same root
    key = artifact_key("s", "v", None, "meta")
    store.put(key, {"doc.json": json_bytes({"b": np.float32(1.5), "a": np.arange(2), "p": Path("x")})},
              meta={"where": Path("a/b")})
    rec = store.record(key)
    assert rec["key"] == key and rec["meta"] == {"where": "a/b"} and set(rec["files"]) == {"doc.json"}
    assert store.get_json(key, "doc.json") == {"a": [0, 1], "b": 1.5, "p": "x"}
    assert store.get_bytes(key, "doc.json").index(b'"a"') < store.get_bytes(key, "doc.json").index(b'"b"')
    with pytest.raises(TypeError, match="object"):
        json_bytes({"o": object()})
    (tmp_path / "f").write_bytes(b"1")
    fk = artifact_key("files", "v", None)
    store.put_files(fk, {"f": tmp_path / "f"}, meta={"n": Path("n")})
    assert store.record(fk)["key"] == fk and store.meta(fk) == {"n": "n"}
    ck = artifact_key("cloud", "v", None)
    store.put_cloud(ck, PointCloud(np.zeros((3, 3))), extra={"e.bin": b"e"}, meta={"m": 1})
    assert store.meta(ck) == {"m": 1} and store.get_bytes(ck, "e.bin") == b"e"
    parquet = pq.ParquetFile(io.BytesIO(store.get_bytes(ck, "cloud.parquet")))
    assert parquet.metadata.row_group(0).column(0).compression == "ZSTD"
    assert store.get_files(key, tmp_path / "none") == {}  # put() stored no named files


def test_arrays_never_go_through_pickle(store):
    with pytest.raises(ValueError):
        array_bytes(np.array([{"a": 1}], dtype=object))
    key = artifact_key("s", "v", None, "pickle")
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    store.put(key, {"o.npy": buf.getvalue()})
    with pytest.raises(ValueError):
        store.get_array(key, "o.npy")


def test_an_interrupt_during_a_write_removes_its_temporary(store, tmp_path, monkeypatch):
    """What the signal handler runs (interrupt._run_cleanups) at the moment a temporary file
    exists and is about to be renamed removes it, for every writer of the store."""
    seen = []

    def at_rename(src, *args, **kwargs):
        src = str(src)
        exists = os.path.exists(src) or store.fs.exists(src)  # a local copy, or in the store
        interrupt._run_cleanups(time.monotonic() + 1)
        seen.append(src)
        assert exists and not (os.path.exists(src) or store.fs.exists(src)), src
        assert Path(src).parent in (Path(store.root) / key[:2] / key, tmp_path / "copy")  # beside its target
        raise OSError("interrupted")

    monkeypatch.setattr(store.fs, "mv", at_rename)
    key = artifact_key("s", "v", None, "interrupt")
    with pytest.raises(OSError):
        store.put(key, {"a": b"1"})
    (tmp_path / "f").write_bytes(b"1")
    with pytest.raises(OSError):
        store.put_files(key, {"f": tmp_path / "f"})
    monkeypatch.undo()
    store.put_files(key, {"f": tmp_path / "f"})
    monkeypatch.setattr(os, "replace", at_rename)
    with pytest.raises(OSError):
        store.get_files(key, tmp_path / "copy")
    assert len(seen) == 3 and all(".tmp-" in s for s in seen)
    assert not list((tmp_path / "copy").iterdir())


def test_temporary_names_of_this_process_are_its_own():
    """The sweep tells a dead writer's temporary from a live one's by the name alone."""
    m = _TEMP.search(_temp_name("a/b/cloud.parquet"))
    assert m and m[1] == _HOST and int(m[2]) == os.getpid()
    assert _temp_name("a") != _temp_name("a")
