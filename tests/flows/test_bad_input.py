"""Bad input, end to end (issue 20): a corpus of files and settings a user can hand
`zvec run`, across LAS/LAZ/PLY/PCD/Parquet, config files and output folders. Each is
refused with exit code 2 and one line on stderr naming the problem — no traceback,
nothing written in OUT, nothing half-written in the store — or, where the input is
honest but empty of vehicles, succeeds with zero vehicles."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import laspy
import numpy as np
import pytest

from tests.flows.helpers import store_whole
from zvec_core.cloud import PointCloud
from zvec_core.io import write_cloud

RNG = np.random.default_rng(20)


def _level(n_floor=60_000, car=True) -> np.ndarray:
    """A small empty level (floor, ceiling, a wall), with one car-sized box when ``car``."""
    rng = np.random.default_rng(5)
    floor = np.c_[rng.random((n_floor, 2)) * [20, 15], rng.normal(0, 0.005, n_floor)]
    ceiling = np.c_[rng.random((40_000, 2)) * [20, 15], 2.8 + rng.normal(0, 0.005, 40_000)]
    wall = np.c_[rng.random(20_000) * 20, rng.normal(0, 0.005, 20_000), rng.random(20_000) * 2.8]
    parts = [floor, ceiling, wall]
    if car:
        parts += [np.c_[rng.random((8000, 2)) * [4.5, 1.8] + [5, 5], 1.45 + rng.normal(0, 0.005, 8000)],
                  np.c_[np.full(3000, 5.0), rng.random(3000) * 1.8 + 5, 0.3 + rng.random(3000) * 1.1],
                  np.c_[rng.random(4000) * 4.5 + 5, np.full(4000, 5.0), 0.3 + rng.random(4000) * 1.1]]
    return np.concatenate(parts)


def _bytes_of(tmp: Path, name: str, cloud: PointCloud) -> bytes:
    p = write_cloud(tmp / name, cloud)
    data = p.read_bytes()
    p.unlink()
    return data


def _ply(n_claim: int, rows: np.ndarray) -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n_claim}\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n")
    return head.encode() + rows.astype(np.float32).tobytes()


def _corpus(tmp: Path):
    """(case, files to write {name: bytes | None for a folder}, scan, extra argv,
    expected exit code, the message's telling part — or, for a success, None)."""
    cloud = PointCloud(RNG.random((300, 3)) * [20, 15, 2] + [500, 600, 80])
    las = _bytes_of(tmp, "ok.las", cloud)
    laz = _bytes_of(tmp, "ok.laz", PointCloud(RNG.random((5000, 3)) * [20, 15, 2]))
    parquet = _bytes_of(tmp, "ok.parquet", cloud)
    claims = bytearray(las)
    claims[247:255] = struct.pack("<Q", 10**12)  # LAS 1.4 "number of point records"
    empty = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    empty.x = np.zeros(0)
    empty.write(tmp / "empty.las")
    empty_las = (tmp / "empty.las").read_bytes()
    (tmp / "empty.las").unlink()
    pcd_head = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 300\n"
                "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 300\nDATA binary\n").encode()
    level = _level()
    some_nan = level.copy()
    some_nan[::997] = np.nan
    some_nan[5::1001, 2] = np.inf
    huge = RNG.random((5000, 3)) * [1e7, 1e7, 3]
    ok = "scan.ply"
    ok_file = {ok: _bytes_of(tmp, ok, PointCloud(level))}
    return [
        # LAS / LAZ
        ("las wrong magic", {"s.las": b"NOPE" + las[4:]}, "s.las", [], 2, "not a LAS/LAZ file"),
        ("las truncated", {"s.las": las[: len(las) - 30 * 150]}, "s.las", [], 2, "header claims 300 points"),
        ("las header claims 10^12 points", {"s.las": bytes(claims)}, "s.las", [], 2,
         "header claims 1000000000000 points but the file holds only 300"),
        ("las zero bytes", {"s.las": b""}, "s.las", [], 2, "not a LAS/LAZ file"),
        ("las zero points", {"s.las": empty_las}, "s.las", [], 2, "the file holds zero points"),
        ("laz cut in half", {"s.laz": laz[: len(laz) // 2]}, "s.laz", [], 2,
         "LAZ chunk table is damaged or missing"),
        # PLY
        ("ply wrong magic", {"s.ply": b"plx\n" + _ply(300, np.zeros((300, 3)))[4:]}, "s.ply", [], 2,
         "not a PLY file"),
        ("ply lying vertex count", {"s.ply": _ply(1000, np.zeros((700, 3)))}, "s.ply", [], 2,
         "claims 1000 vertices but the file holds only 700"),
        ("ply no end_header", {"s.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"},
         "s.ply", [], 2, "no 'end_header'"),
        ("ply without x", {"s.ply": b"ply\nformat ascii 1.0\nelement vertex 300\nproperty float y\n"
                                     b"property float z\nend_header\n" + b"1 2\n" * 300}, "s.ply", [], 2, "lacks x"),
        ("ply zero vertices", {"s.ply": _ply(0, np.zeros((0, 3)))}, "s.ply", [], 2,
         "the file holds zero points"),
        ("ply too few for a floor", {"s.ply": _ply(50, np.zeros((50, 3)))}, "s.ply", [], 2,
         "too few points to fit a floor: 50 (at least 100 needed)"),
        ("ply all NaN", {"s.ply": _ply(300, np.full((300, 3), np.nan))}, "s.ply", [], 2,
         "all 300 points have NaN or infinite coordinates"),
        # PCD, Parquet, formats, paths
        ("pcd wrong magic", {"s.pcd": b"HELLO world\n"}, "s.pcd", [], 2, "not a PCD file"),
        ("pcd short body", {"s.pcd": pcd_head + np.zeros((40, 3), np.float32).tobytes()}, "s.pcd", [], 2,
         "claims 300 points but the file holds only 40"),
        ("parquet wrong magic", {"s.parquet": b"PAR0" + parquet[4:]}, "s.parquet", [], 2, "not a Parquet file"),
        ("parquet cut in half", {"s.parquet": parquet[: len(parquet) // 2]}, "s.parquet", [], 2,
         "cannot read Parquet"),
        ("unknown extension", {"s.xyz": b"1 2 3\n"}, "s.xyz", [], 2, "unknown point-cloud format"),
        ("no extension", {"s": b"1 2 3\n"}, "s", [], 2, "no extension"),
        ("missing file", {}, "absent.laz", [], 2, "no such file"),
        ("a folder as the scan", {"d.las": None}, "d.las", [], 2, "is a directory"),
        # content
        ("absurd extents (10^7 m)", {"s.ply": _bytes_of(tmp, "s.ply", PointCloud(huge))}, "s.ply", [], 2,
         "wider than any garage (10,000 m at most): wrong units, or stray points far away?"),
        ("duplicate points only", {"s.ply": _bytes_of(tmp, "s.ply", PointCloud(np.tile([[1.0, 2.0, 3.0]], (5000, 1))))},
         "s.ply", [], 2, "no floor found"),
        ("some NaN: dropped and counted", {"s.ply": _bytes_of(tmp, "s.ply", PointCloud(some_nan))}, "s.ply", [],
         0, None),
        ("no vehicles", {"s.ply": _bytes_of(tmp, "s.ply", PointCloud(_level(car=False)))}, "s.ply", [], 0, None),
        ("one plane", {"s.ply": _bytes_of(tmp, "s.ply", PointCloud(np.c_[RNG.random((50_000, 2)) * 20,
                                                                          np.zeros(50_000)]))},
         "s.ply", [], 0, None),
        # settings
        ("config unknown key", {**ok_file, "c.toml": b"[segment]\nbackend = 'classical'\ncolour = 3\n"}, ok,
         ["--config", "c.toml"], 2, "segment.colour"),
        ("config wrong type", {**ok_file, "c.toml": b"[filter]\nh_min = 'tall'\n"}, ok,
         ["--config", "c.toml"], 2, "filter.h_min"),
        ("config out of range", {**ok_file, "c.yaml": b"filter:\n  w_min: 3.0\n  w_max: 2.0\n"}, ok,
         ["--config", "c.yaml"], 2, "w_max 2.0 m must exceed w_min 3.0 m"),
        ("config unparsable", {**ok_file, "c.toml": b"[segment\n"}, ok, ["--config", "c.toml"], 2,
         "cannot parse"),
        ("config of another kind", {**ok_file, "c.ini": b"[segment]\n"}, ok, ["--config", "c.ini"], 2,
         "config files are .toml, .json or .yaml"),
        # where the outputs go
        ("OUT is a file", {**ok_file, "outfile": b"x"}, ok, ["--out", "outfile"], 2, "is a file, not a folder"),
        ("OUT inside a file", {**ok_file, "outfile": b"x"}, ok, ["--out", "outfile/run"], 2, "outfile"),
        ("OUT holds someone else's files", {**ok_file, "theirs/notes.txt": b"mine"}, ok, ["--out", "theirs"], 2,
         "theirs"),
        ("store is a file", {**ok_file, "storefile": b"x"}, ok, ["--store", "storefile"], 2, "storefile"),
    ]


def _build() -> dict:
    import tempfile

    with tempfile.TemporaryDirectory() as d:  # the writers need a folder; the bytes are kept
        return {c[0]: c for c in _corpus(Path(d))}


CORPUS = _build()
NAMES = list(CORPUS)


def test_the_corpus_is_wide():
    assert len(NAMES) >= 25 and len(set(NAMES)) == len(NAMES)
    kinds = {n.split()[0] for n in NAMES}
    assert {"las", "laz", "ply", "pcd", "parquet", "config", "OUT"} <= kinds


@pytest.mark.parametrize("name", NAMES)
def test_bad_input_is_refused_in_one_line_or_honestly_empty(name, tmp_path, capsys):
    from zvec_core.cli import main

    _, files, scan, extra, code, message = CORPUS[name]
    for rel, data in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if data is None:
            p.mkdir()
        else:
            p.write_bytes(data)
    before = {p.relative_to(tmp_path).as_posix(): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    argv = ["run", str(tmp_path / scan), "--out", str(tmp_path / "run"), "--store", str(tmp_path / "store")]
    for k in range(0, len(extra), 2):  # options naming files are relative to the case's folder
        argv += [extra[k], str(tmp_path / extra[k + 1])]
    with pytest.raises(SystemExit) as info:
        main(argv)
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    store_whole(tmp_path / "store")
    after = {p.relative_to(tmp_path).as_posix(): p.read_bytes() for p in tmp_path.rglob("*")
             if p.is_file() and not p.relative_to(tmp_path).as_posix().startswith(("run/", "store/"))}
    assert after == before  # the inputs (and a file in OUT's place) untouched
    if message is not None:
        assert info.value.code == code, out.err
        lines = out.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("zvec: error: "), out.err
        assert message in lines[0], lines[0]
        assert not (tmp_path / "run").exists() or "--out" in extra  # nothing written in OUT
        return
    assert info.value.code in (0, None), out.err
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    if name.startswith("some NaN"):
        level = _level()
        n_bad = len(range(0, len(level), 997)) + len(set(range(5, len(level), 1001)) - set(range(0, len(level), 997)))
        assert manifest["input"]["dropped_non_finite"] == n_bad
        assert manifest["input"]["points"] == len(level) - n_bad
        assert manifest["summary"]["completed"] == 1
    else:
        assert manifest["summary"]["instances"] == 0 and manifest["summary"]["completed"] == 0
        assert manifest["input"]["dropped_non_finite"] == 0
