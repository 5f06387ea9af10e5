"""The preflight check (issue 22): every problem that can be known before the first stage
is refused in seconds with one line, exit 2 and nothing written; `zvec check` says what it
verified. Times are printed by `benchmarks/preflight.py`, not asserted here."""

from __future__ import annotations

import fcntl
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest

from zvec_core.cli import main
from zvec_core.errors import FileAccessError, InputError, ModelUnavailableError
from zvec_core.preflight import preflight
from zvec_core.runlock import holder, lock_path, run_lock


def _scan(path, n=500):
    header = laspy.LasHeader(version="1.4", point_format=6)
    las = laspy.LasData(header)
    rng = np.random.default_rng(0)
    las.x, las.y = rng.uniform(0, 10, n), rng.uniform(0, 10, n)
    las.z = rng.normal(0, 0.01, n)
    las.write(str(path))
    return path


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A folder with a scan, a store and an empty Hugging Face cache (no weights here)."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("ZVEC_STORE", str(tmp_path / "store"))
    monkeypatch.setenv("ZVEC_LOG_DIR", str(tmp_path / "logs"))
    _scan(tmp_path / "scan.las")
    return tmp_path


def _refused(argv, capsys, tmp_path):
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    out = capsys.readouterr()
    assert info.value.code == 2, out
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.out + out.err
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == before  # nothing written: no OUT, no store, no lock, no log
    return lines[0]


# ------------------------------------------------------------------ the table

def test_sam3_without_weights_fails_in_preflight_not_after_preprocessing(place, capsys):
    line = _refused(["run", place / "scan.las", "--out", place / "run", "--segmenter", "sam3"],
                    capsys, place)
    assert "SAM 3 weights 'facebook/sam3' are not on this machine" in line
    assert "zvec models fetch sam3" in line


def test_genpc_without_gpu_or_weights_fails_before_any_stage(place, capsys):
    """Issue 18: `zvec run --completer genpc` where it cannot run — one line naming what is
    missing, exit 2, nothing written; `zvec complete` likewise, before reading its input."""
    line = _refused(["run", place / "scan.las", "--out", place / "run", "--completer", "genpc"], capsys, place)
    assert "the genpc completer cannot run here" in line and "zvec models fetch genpc" in line
    assert "stabilityai/stable-diffusion-xl-base-1.0" in line and "openai/shap-e-img2img" in line
    import torch

    if not torch.cuda.is_available():
        assert "a GPU (torch sees none" in line
    line = _refused(["complete", place / "scan.las", "--out", place / "done.ply", "--completer", "genpc"],
                    capsys, place)
    assert "the genpc completer cannot run here" in line


def test_genpc_on_the_gpu_pool_is_checked_by_the_gpu_worker(place):
    """A scan whose vehicles go to the GPU pool cannot check the GPU box from the CPU
    worker: its preflight passes, and the GPU pool's batch refuses itself in one line."""
    from flows.scan import _models_missing

    _, rows = preflight(place / "scan.las", config={"fanout": "gpu-pool", "complete": {"backend": "genpc"}})
    assert any(r.name == "completer" and "GPU pool's worker" in r.detail for r in rows)
    why = _models_missing({"backend": "genpc"})
    assert why.startswith("the genpc completer cannot run here") and "\n" not in why
    assert _models_missing({"backend": "prior"}) is None


def test_out_is_an_existing_file(place, capsys):
    (place / "taken").write_text("x")
    line = _refused(["run", place / "scan.las", "--out", place / "taken"], capsys, place)
    assert line == f"zvec: error: {place / 'taken'}: is a file, not a folder: choose another --out"


def test_store_driver_not_installed(place, capsys, monkeypatch):
    # no traffic leaves this machine: S3 is pointed at a closed loopback port, credentials
    # are dummies and the EC2 metadata lookup (a link-local address) is off
    import fsspec.config

    monkeypatch.setitem(fsspec.config.conf, "s3", {"endpoint_url": "http://127.0.0.1:9"})
    for k, v in (("AWS_ACCESS_KEY_ID", "x"), ("AWS_SECRET_ACCESS_KEY", "x"),
                 ("AWS_EC2_METADATA_DISABLED", "true"), ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(k, v)
    line = _refused(["run", place / "scan.las", "--out", place / "run", "--store", "gcs://bucket/zvec"],
                    capsys, place)
    assert "gcs://bucket/zvec: the store's gcs:// driver is not installed (pip install 'zvec[gcs]')" in line
    line = _refused(["run", place / "scan.las", "--out", place / "run", "--store", "s3://bucket/zvec"],
                    capsys, place)
    if importlib.util.find_spec("s3fs") is None:
        assert "pip install 'zvec[s3]'" in line
    else:  # the driver is there, the bucket is not reachable from here
        assert "s3://bucket/zvec: " in line and ("did not answer" in line or "cannot write" in line)


def test_yaml_config_is_read(place, capsys):
    (place / "run.yaml").write_text("segment:\n  resolution: 0.1\ncomplete:\n  backend: none\n")
    cfg, rows = preflight(place / "scan.las", place / "run", place / "run.yaml")
    assert cfg.segment.resolution == 0.1 and cfg.complete.backend == "none"
    with pytest.raises(SystemExit) as info:
        main(["check", str(place / "scan.las"), "--config", str(place / "run.yaml")])
    assert info.value.code in (0, None)
    assert "completer none" in capsys.readouterr().out


@pytest.mark.parametrize("text,message", [
    ("segment:\n  colour: red\n", "unknown setting segment.colour"),
    ("preprocess:\n  band:\n    max_height: tall\n", "bad setting preprocess.band.max_height: Input should be a valid number"),
    ("segment: [1, 2\n", "cannot parse"),
    ("- a\n- b\n", "settings must be a table of keys, got list"),
    ("fanout: everywhere\n", "bad setting fanout"),
])
def test_bad_settings_name_the_key(place, capsys, text, message):
    (place / "run.yaml").write_text(text)
    line = _refused(["run", place / "scan.las", "--out", place / "run", "--config", place / "run.yaml"],
                    capsys, place)
    assert line.startswith(f"zvec: error: {place / 'run.yaml'}")
    assert message in line


# ------------------------------------------------------------------------- each check

def test_scan_checks_read_only_the_header(place, capsys):
    line = _refused(["check", place / "missing.las"], capsys, place)
    assert "missing.las: no such file" in line
    (place / "fake.las").write_bytes(b"not a las file at all")
    assert "not a LAS/LAZ file" in _refused(["check", place / "fake.las"], capsys, place)
    _scan(place / "few.las", n=40)
    assert "too few points to fit a floor: 40 (at least 100 needed)" in _refused(
        ["check", place / "few.las"], capsys, place)
    # a header claiming 10¹² points is refused from the header alone, before any allocation
    raw = bytearray((place / "scan.las").read_bytes())
    raw[247:255] = (10**12).to_bytes(8, "little")  # LAS 1.4 64-bit point count
    (place / "huge.las").write_bytes(bytes(raw))
    assert "header claims 1000000000000 points but the file holds only 500" in _refused(
        ["check", place / "huge.las"], capsys, place)
    (place / "empty.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                      b"property float y\nproperty float z\nend_header\n")
    assert "zero points" in _refused(["check", place / "empty.ply"], capsys, place)


def test_memory_for_the_scan(place, monkeypatch):
    import zvec_core.preflight as pf

    monkeypatch.setattr(pf, "total_memory", lambda: 100_000)
    with pytest.raises(InputError, match=r"a scan of 500 points needs about .* of memory and this machine has 0 MiB"):
        preflight(place / "scan.las")


def test_out_folder_checks(place, capsys):
    (place / "theirs").mkdir()
    (place / "theirs" / "thesis.docx").write_text("x")
    assert "holds 1 other files and no ZVeC run" in _refused(
        ["check", place / "scan.las", "--out", place / "theirs"], capsys, place)
    (place / "afile").write_text("x")
    assert f"cannot be created: {place / 'afile'} is a file" in _refused(
        ["check", place / "scan.las", "--out", place / "afile" / "run"], capsys, place)
    # an earlier run's folder is fine (it is replaced), an empty one too
    (place / "old").mkdir()
    (place / "old" / "manifest.json").write_text("{}")
    preflight(place / "scan.las", place / "old")
    (place / "empty").mkdir()
    preflight(place / "scan.las", place / "empty")
    # what a run stopped while writing leaves: its INCOMPLETE mark; or, stopped sooner, an
    # empty folder and a temporary file of ours (issue 24) — not someone else's files
    (place / "stopped").mkdir()
    (place / "stopped" / "INCOMPLETE").write_text("x")
    (place / "stopped" / "scene_completed.laz").write_text("x")
    preflight(place / "scan.las", place / "stopped")
    (place / "killed" / "figures").mkdir(parents=True)
    (place / "killed" / ".INCOMPLETE.k2j4.tmp").write_text("x")
    preflight(place / "scan.las", place / "killed")
    (place / "killed" / "figures" / "theirs.png").write_text("x")
    assert "holds 1 other files and no ZVeC run" in _refused(
        ["check", place / "scan.las", "--out", place / "killed"], capsys, place)


def test_out_in_use_by_another_run(place):
    out = place / "run"
    assert holder(out) is None
    with run_lock(out):
        assert holder(out) == os.getpid()
        with pytest.raises(FileAccessError, match=r"in use by another run \(pid \d+\)"):
            preflight(place / "scan.las", out)
        with pytest.raises(FileAccessError, match="in use by another run"):
            with run_lock(out):
                pass
    assert holder(out) is None and not lock_path(out).exists()
    preflight(place / "scan.las", out)


def test_store_checks(place, capsys):
    (place / "afile").write_text("x")
    assert "the store is a file, not a folder" in _refused(
        ["check", place / "scan.las", "--store", place / "afile"], capsys, place)
    assert "unknown store protocol 'nosuch'" in _refused(
        ["check", place / "scan.las", "--store", "nosuch://x/y"], capsys, place)
    # an fsspec store that answers: the probe object is written and removed again
    import fsspec

    _, rows = preflight(place / "scan.las", store="memory://zvec-preflight")
    assert any(r.name == "store" and "reachable, writable" in r.detail for r in rows)
    mem = fsspec.filesystem("memory")
    assert not mem.exists("/zvec-preflight") or mem.ls("/zvec-preflight") == []


def test_sam3_weights_found_in_a_folder_and_device(place):
    weights = place / "sam3"
    weights.mkdir()
    (weights / "config.json").write_text("{}")
    (weights / "model.safetensors").write_bytes(b"\0")
    cfg, rows = preflight(place / "scan.las", config={"segment": {"backend": "sam3",
                                                                   "sam3": {"model": str(weights)}}})
    names = {r.name: r.detail for r in rows}
    assert names["sam3 weights"].endswith(str(weights))
    assert names["device"].startswith(("cpu", "cuda"))
    # downloads only when asked for: the check then lets the run fetch them
    _, rows = preflight(place / "scan.las", config={"segment": {"backend": "sam3",
                                                                "sam3": {"download": True}}})
    assert any("download allowed" in r.detail for r in rows)


def test_cuda_asked_for_without_a_gpu(place):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    weights = place / "sam3"
    weights.mkdir()
    (weights / "config.json").write_text("{}")
    (weights / "model.safetensors").write_bytes(b"\0")
    with pytest.raises(ModelUnavailableError, match="segment.sam3.device is 'cuda' but torch sees no GPU"):
        preflight(place / "scan.las", config={"segment": {"backend": "sam3", "sam3": {
            "model": str(weights), "device": "cuda"}}})


def test_sam3_load_never_downloads(place):
    """The segmenter's own loading is offline unless asked: missing weights fail at once
    with the way to get them (no Hub retries)."""
    from zvec_core.config import Sam3SegmenterConfig
    from zvec_core.segment._sam3 import Sam3Segmenter

    with pytest.raises(ModelUnavailableError, match="zvec models fetch sam3"):
        Sam3Segmenter(Sam3SegmenterConfig()).load()


def test_zvec_check_prints_what_it_verified_and_writes_nothing(place, capsys):
    before = sorted(place.rglob("*"))
    with pytest.raises(SystemExit) as info:
        main(["check", str(place / "scan.las"), "--out", str(place / "run")])
    out = capsys.readouterr().out
    assert info.value.code in (0, None)
    for row in ("settings", "scan", "500 points, las (LAS 1.4, point format 6)", "memory",
                "output folder", "new folder", "store", "segmenter", "completer", "ready"):
        assert row in out
    assert sorted(place.rglob("*")) == before


def test_the_lock_file_names_a_run_that_ended_without_removing_it(place):
    """kill -9 leaves the file (not the lock): the next holder reads who it was."""
    out = place / "killed-run"
    code = ("import os, sys; from zvec_core.runlock import run_lock; "
            f"held = run_lock({str(out)!r}, 'run-1234'); held.__enter__(); os._exit(9)")
    child = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2])
    assert child.returncode == 9 and lock_path(out).exists()
    assert holder(out) is None  # the lock died with its process
    with run_lock(out, "run-5678") as lock:
        assert lock.previous.run == "run-1234" and lock.previous.pid not in (None, os.getpid())
        assert lock_path(out).read_text().split() == [str(os.getpid()), "run-5678"]
    with run_lock(out) as lock:
        assert lock.previous is None  # a run that ended normally removed it


def test_a_lock_file_unlinked_between_open_and_lock_is_not_the_lock(place, monkeypatch):
    """The run that finishes unlinks its file; one that opened the old file just before must
    not take a lock on an unlinked file (then a third run could lock a new one: two holders)."""
    out = place / "race"
    lock_path(out).write_text("1\n\n")
    real, calls = fcntl.flock, []

    def flock(fd, op):
        if not calls:  # the finishing run removes its file between our open and our flock
            calls.append(op)
            os.unlink(lock_path(out))
        return real(fd, op)

    monkeypatch.setattr(fcntl, "flock", flock)
    with run_lock(out):
        assert calls and holder(out) == os.getpid()  # the lock is on the file at the path
