"""Round trips through every format, and a malformed-file corpus with clear errors."""

from __future__ import annotations

import builtins
import struct

import laspy
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from zvec_core.cloud import PointCloud
from zvec_core.errors import (
    CorruptFileError,
    EmptyCloudError,
    FileAccessError,
    InvalidCoordinatesError,
    UnsupportedFormatError,
)
from zvec_core.io import read_cloud, write_cloud

UTM = np.array([537210.123, 4813650.456, 231.789])


def utm_cloud(rng, n=500, **extra) -> PointCloud:
    world = UTM + rng.random((n, 3)) * [40.0, 30.0, 3.0]
    world[0] = UTM  # the exact coordinates of the issue
    attrs = {
        "intensity": rng.integers(0, 65535, n).astype(np.uint16),
        "gps_time": 1.0e5 + rng.random(n) * 100,
        "label": rng.integers(-2, 40, n).astype(np.int32),
        "reflectance": rng.random(n).astype(np.float32),
    }
    attrs.update(extra)
    return PointCloud.from_world(world, attributes=attrs)


@pytest.mark.parametrize("ext", ["las", "laz", "ply", "pcd", "parquet"])
def test_round_trip_every_format(tmp_path, rng, ext):
    cloud = utm_cloud(rng)
    path = write_cloud(tmp_path / f"c.{ext}", cloud)
    back = read_cloud(path)
    assert len(back) == len(cloud)
    tol = 0.0005 + 1e-9 if ext in ("las", "laz") else 1e-9  # LAS stores 1 mm integers
    np.testing.assert_allclose(back.world, cloud.world, rtol=0, atol=tol)
    for name, values in cloud.attributes.items():
        assert name in back.attributes, name
        assert back.attributes[name].dtype == values.dtype, name
        np.testing.assert_array_equal(back.attributes[name], values)


def test_parquet_is_exact_and_keeps_index_origin_meta(tmp_path, rng):
    cloud = utm_cloud(rng).subset(np.arange(10, 300, 3))
    cloud.meta = {"format": "las", "las": {"scales": [0.01] * 3}}
    back = read_cloud(write_cloud(tmp_path / "c.parquet", cloud))
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.origin, cloud.origin)
    np.testing.assert_array_equal(back.index, cloud.index)
    assert back.meta == cloud.meta


def test_utm_survives_las_parquet_las_and_las_ply(tmp_path, rng):
    src = tmp_path / "src.las"
    write_cloud(src, utm_cloud(rng))
    original = read_cloud(src)
    via_parquet = read_cloud(write_cloud(tmp_path / "mid.parquet", original))
    again = read_cloud(write_cloud(tmp_path / "again.las", via_parquet))
    ply = read_cloud(write_cloud(tmp_path / "out.ply", original))
    for other in (again, ply):
        assert np.abs(other.world - original.world).max() < 0.001
    np.testing.assert_allclose(again.world[0], UTM, atol=0.001)
    # the input's scale and offset are reused on write, also after a detour through PLY
    assert again.meta["las"]["scales"] == original.meta["las"]["scales"]
    assert again.meta["las"]["offsets"] == original.meta["las"]["offsets"]
    from_ply = read_cloud(write_cloud(tmp_path / "back.las", ply))
    assert from_ply.meta["las"]["offsets"] == original.meta["las"]["offsets"]


# LAS 1.2 knows point formats 0–3, 1.3 up to 5, 1.4 up to 10 (ASPRS LAS 1.4 R15).
LAS_CASES = [("1.2", f) for f in range(4)] + [("1.3", 4), ("1.3", 5)] + [
    ("1.4", f) for f in range(11)
]


@pytest.mark.parametrize("version,fmt", LAS_CASES)
@pytest.mark.parametrize("compress", [False, True])
def test_las_all_point_formats_keep_every_dimension(tmp_path, rng, version, fmt, compress):
    n = 300
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = [537000.0, 4813000.0, 200.0]
    header.add_extra_dims([laspy.ExtraBytesParams("height_above", np.float32),
                           laspy.ExtraBytesParams("segment", np.int32)])
    las = laspy.LasData(header)
    las.x = UTM[0] + rng.random(n) * 50
    las.y = UTM[1] + rng.random(n) * 50
    las.z = UTM[2] + rng.random(n) * 3
    dims = set(las.point_format.dimension_names)
    las.intensity = rng.integers(0, 65535, n)
    las.classification = rng.integers(0, 20, n)
    las.return_number = rng.integers(1, 4, n)
    if "gps_time" in dims:
        las.gps_time = rng.random(n) * 1e5
    if "red" in dims:
        las.red, las.green, las.blue = (rng.integers(0, 65535, n) for _ in range(3))
    las.height_above = rng.random(n).astype(np.float32)
    las.segment = rng.integers(-5, 5, n).astype(np.int32)
    ext = "laz" if compress else "las"
    src = tmp_path / f"in.{ext}"
    las.write(src)

    cloud = read_cloud(src)
    np.testing.assert_allclose(cloud.world, np.stack([las.x, las.y, las.z], 1), atol=1e-9)
    assert cloud.meta["las"]["point_format"] == fmt
    for name in list(dims - {"X", "Y", "Z"}):
        np.testing.assert_array_equal(cloud.attributes[name], np.asarray(las[name]), err_msg=name)

    out = tmp_path / f"out.{ext}"
    write_cloud(out, cloud)
    again = laspy.read(out)
    assert again.header.point_format.id == fmt
    assert str(again.header.version) == version
    np.testing.assert_array_equal(again.header.offsets, header.offsets)
    np.testing.assert_array_equal(again.header.scales, header.scales)
    np.testing.assert_array_equal(again.X, las.X)
    np.testing.assert_array_equal(again.Y, las.Y)
    np.testing.assert_array_equal(again.Z, las.Z)
    for name in list(dims - {"X", "Y", "Z"}):
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(las[name]), err_msg=name)


def test_las_writer_adds_extra_dims_and_picks_rgb_format(tmp_path, rng):
    cloud = utm_cloud(rng, red=rng.integers(0, 65535, 500).astype(np.uint16),
                      green=np.zeros(500, np.uint16), blue=np.ones(500, np.uint16),
                      completed=np.ones(500, np.uint8))
    path = write_cloud(tmp_path / "rgb.laz", cloud)
    las = laspy.read(path)
    assert las.header.point_format.id == 7
    assert {"label", "reflectance", "completed"} <= set(las.point_format.extra_dimension_names)
    assert las["label"].dtype == np.int32
    np.testing.assert_array_equal(np.asarray(las.red), cloud.attributes["red"])


@pytest.mark.parametrize("coord", ["float", "double"])
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_reader_formats_and_extra_properties(tmp_path, rng, coord, fmt):
    n = 50
    xyz = rng.random((n, 3)) * 10
    if coord == "double":
        xyz += UTM
    props = [("x", coord), ("y", coord), ("z", coord), ("intensity", "ushort"),
             ("scalar_Classification", "uchar"), ("nx", "float"), ("curv", "double"),
             ("seg", "int")]
    np_types = {"float": "f4", "double": "f8", "ushort": "u2", "uchar": "u1", "int": "i4"}
    endian = ">" if fmt == "binary_big_endian" else "<"
    data = np.zeros(n, dtype=[(p, endian + np_types[t]) for p, t in props])
    data["x"], data["y"], data["z"] = xyz.T
    data["intensity"] = rng.integers(0, 60000, n)
    data["scalar_Classification"] = rng.integers(0, 30, n)
    data["nx"] = rng.random(n)
    data["curv"] = rng.random(n)
    data["seg"] = rng.integers(-100, 100, n)
    head = ["ply", f"format {fmt} 1.0", "comment made by a test", "element vertex %d" % n]
    head += [f"property {t} {p}" for p, t in props]
    head += ["element face 1", "property list uchar int vertex_indices", "end_header"]
    path = tmp_path / "in.ply"
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode())
        if fmt == "ascii":
            for row in data:
                f.write((" ".join(repr(v.item()) for v in row) + "\n").encode())
            f.write(b"3 0 1 2\n")
        else:
            f.write(data.tobytes())
            f.write(struct.pack(endian + "Biii", 3, 0, 1, 2))
    cloud = read_cloud(path)
    expect = np.stack([data[c].astype(np.float64) for c in "xyz"], axis=1)
    np.testing.assert_array_equal(cloud.world, expect)
    for p, t in props[3:]:
        assert cloud.attributes[p].dtype == np.dtype(np_types[t])
        np.testing.assert_array_equal(cloud.attributes[p], data[p].astype(np_types[t]))


def test_ply_writer_is_binary_double(tmp_path, rng):
    path = write_cloud(tmp_path / "o.ply", utm_cloud(rng))
    header = path.read_bytes()[:400].decode("ascii", "replace")
    assert "format binary_little_endian 1.0" in header
    for c in "xyz":
        assert f"property double {c}\n" in header


def test_pcd_ascii_with_packed_rgb_and_counts(tmp_path):
    rgb = (10 << 16) | (20 << 8) | 30  # PCL prints packed colour as its uint32
    text = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb hist\nSIZE 4 4 4 4 4\nTYPE F F F F F\n"
        "COUNT 1 1 1 1 2\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
        f"1.5 2.5 3.5 {rgb} 0.1 0.2\n4 5 6 {rgb} 0.3 0.4\n"
    )
    path = tmp_path / "a.pcd"
    path.write_text(text)
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.world, [[1.5, 2.5, 3.5], [4, 5, 6]])
    assert cloud.attributes["red"].tolist() == [10, 10]
    assert cloud.attributes["blue"].tolist() == [30, 30]
    np.testing.assert_allclose(cloud.attributes["hist_1"], [0.2, 0.4], rtol=1e-6)


def test_pcd_binary_compressed_via_open3d(tmp_path, rng):
    import open3d as o3d

    pts = rng.random((100, 3))
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts.astype(np.float32)))
    intensity = rng.random((100, 1)).astype(np.float32)
    pcd.point.intensity = o3d.core.Tensor(intensity)
    path = tmp_path / "c.pcd"
    o3d.t.io.write_point_cloud(str(path), pcd, compressed=True)
    assert b"binary_compressed" in path.read_bytes()[:400]
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.world, pts, atol=1e-6)
    np.testing.assert_array_equal(cloud.attributes["intensity"].reshape(-1), intensity[:, 0])


def test_foreign_parquet_world_coordinates(tmp_path):
    table = pa.table({"x": [537210.123, 537211.0], "y": [4813650.456, 4813651.0],
                      "z": [1.0, 2.0], "intensity": np.array([5, 6], np.uint16)})
    pq.write_table(table, tmp_path / "f.parquet")
    cloud = read_cloud(tmp_path / "f.parquet")
    np.testing.assert_allclose(cloud.world[0], [537210.123, 4813650.456, 1.0], atol=1e-9)
    assert cloud.attributes["intensity"].dtype == np.uint16


@pytest.mark.parametrize("ext", ["ply", "laz", "parquet", "pcd"])
def test_failed_write_leaves_nothing_and_keeps_old_file(tmp_path, rng, monkeypatch, ext):
    """The write fails half-way — the temporary file exists and holds data — and the old
    file is untouched, the temporary one gone."""
    import os as _os

    path = tmp_path / f"keep.{ext}"
    write_cloud(path, utm_cloud(rng, n=10))
    before = path.read_bytes()
    seen = []

    def failing_fsync(fd):
        tmp = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        seen.append((len(tmp), tmp[0].stat().st_size if tmp else 0))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space left"):
        write_cloud(path, utm_cloud(rng, n=500))
    assert seen and seen[0][0] == 1 and seen[0][1] > 0  # it failed after writing the data
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# ------------------------------------------------------------------ malformed corpus


def _las_bytes(tmp_path, rng, n=100, ext="las") -> bytes:
    p = write_cloud(tmp_path / f"ok.{ext}", utm_cloud(rng, n=n))
    data = p.read_bytes()
    p.unlink()
    return data


def _ply_binary(n_claim, n_real):
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {n_claim}\n" \
           "property float x\nproperty float y\nproperty float z\nend_header\n"
    return head.encode() + np.zeros((n_real, 3), np.float32).tobytes()


def _corpus(tmp_path, rng):
    las = _las_bytes(tmp_path, rng)
    laz = _las_bytes(tmp_path, rng, n=5000, ext="laz")
    parquet_path = write_cloud(tmp_path / "ok.parquet", utm_cloud(rng))
    parquet = parquet_path.read_bytes()
    parquet_path.unlink()
    nan_ply = "ply\nformat ascii 1.0\nelement vertex 10\nproperty double x\n" \
              "property double y\nproperty double z\nend_header\n" + \
              "".join(f"{'nan' if i < 3 else i} {i} {'inf' if i >= 3 else i}\n" for i in range(10))
    empty_las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    empty_las.x = np.zeros(0)
    empty_path = tmp_path / "empty.las"
    empty_las.write(empty_path)
    empty_bytes = empty_path.read_bytes()
    empty_path.unlink()
    pcd_head = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 10\n"
                "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA binary\n").encode()
    return [
        ("scan.xyz", b"1 2 3\n", UnsupportedFormatError, "unknown point-cloud format"),
        ("scan", b"1 2 3\n", UnsupportedFormatError, "no extension"),
        ("magic.las", b"NOPE" + las[4:], CorruptFileError, "not a LAS/LAZ file"),
        ("short.las", las[: len(las) - 30 * 10], CorruptFileError, "header claims 100 points"),
        ("cut.laz", laz[: len(laz) // 2], CorruptFileError, "LAZ chunk table is damaged or missing"),
        ("zero.las", b"", CorruptFileError, "not a LAS/LAZ file"),
        ("empty.las", empty_bytes, EmptyCloudError, "zero points"),
        ("magic.ply", b"plx\n" + _ply_binary(3, 3)[4:], CorruptFileError, "not a PLY file"),
        ("short.ply", _ply_binary(10, 7), CorruptFileError, "claims 10 vertices but the file holds only 7"),
        ("noend.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n",
         CorruptFileError, "no 'end_header'"),
        ("nox.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\n"
         b"property float z\nend_header\n1 2\n", CorruptFileError, "lacks x"),
        ("ascii_short.ply", b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n",
         CorruptFileError, "claims 5 vertices but the file holds only 2"),
        ("zero.ply", _ply_binary(0, 0), EmptyCloudError, "zero points"),
        ("allnan.ply", nan_ply.encode(),
         InvalidCoordinatesError, "all 10 points have NaN or infinite coordinates"),
        ("magic.pcd", b"HELLO world\n", CorruptFileError, "not a PCD file"),
        ("short.pcd", pcd_head + np.zeros((4, 3), np.float32).tobytes(), CorruptFileError,
         "claims 10 points but the file holds only 4"),
        ("magic.parquet", b"PAR0" + parquet[4:], CorruptFileError, "not a Parquet file"),
        ("cut.parquet", parquet[: len(parquet) // 2], CorruptFileError, "cannot read Parquet"),
    ]


def test_malformed_corpus_gives_clear_errors(tmp_path, rng):
    corpus = _corpus(tmp_path, rng)
    assert len(corpus) >= 10
    for name, data, error, message in corpus:
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(error, match=message) as info:
            read_cloud(path)
        text = str(info.value)
        assert text.startswith(str(path) + ": "), text  # names the file
        assert "\n" not in text, text  # one line


def test_points_with_nan_or_inf_are_dropped_counted_and_the_rest_renumbered(tmp_path):
    """4 of 10 points with a NaN or infinite coordinate: the other 6 are read, with their
    attributes, renumbered from 0 (stages address the scan by row), the 4 counted."""
    rows = "".join(f"{'nan' if i < 3 else i} {i} {'inf' if i == 9 else i} {10 * i}\n" for i in range(10))
    path = tmp_path / "nan.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 10\nproperty double x\nproperty double y\n"
                    "property double z\nproperty int intensity\nend_header\n" + rows)
    cloud = read_cloud(path)
    assert len(cloud) == 6 and cloud.meta["dropped_non_finite"] == 4
    assert np.array_equal(cloud.world[:, 1], [3, 4, 5, 6, 7, 8])
    assert np.array_equal(cloud.attributes["intensity"], [30, 40, 50, 60, 70, 80])
    assert np.array_equal(cloud.index, np.arange(6))
    ok = tmp_path / "ok.ply"
    write_cloud(ok, PointCloud(np.eye(3)))
    assert "dropped_non_finite" not in read_cloud(ok).meta


def test_missing_directory_and_unreadable(tmp_path, monkeypatch):
    with pytest.raises(FileAccessError, match="no such file"):
        read_cloud(tmp_path / "absent.laz")
    (tmp_path / "dir.las").mkdir()
    with pytest.raises(FileAccessError, match="is a directory"):
        read_cloud(tmp_path / "dir.las")
    locked = tmp_path / "locked.ply"
    locked.write_bytes(_ply_binary(1, 1))
    real_open = builtins.open

    def deny(file, *args, **kwargs):  # root ignores chmod, so deny the open itself
        if str(file) == str(locked):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", deny)
    with pytest.raises(FileAccessError, match="permission denied"):
        read_cloud(locked)


# ------------------------------------------------ records, CRS and array dimensions (issue 21)

def _raw_records(path) -> tuple[list, list]:
    """(VLRs, EVLRs) as (user_id, record_id, bytes), parsed by laspy independently of zvec."""
    with laspy.open(path) as r:
        header = r.header
        evlrs = header.evlrs or []

    def raw(v):
        data = v.record_data if isinstance(v, laspy.VLR) else v.record_data_bytes()
        return (v.user_id, v.record_id, bytes(data))

    return [raw(v) for v in header.vlrs], [raw(v) for v in evlrs]


def _crs_records(path) -> list:
    vlrs, evlrs = _raw_records(path)
    return [v for v in vlrs + evlrs if v[0] == "LASF_Projection"]


@pytest.fixture(scope="module")
def las_corpus(tmp_path_factory):
    from tests.las_corpus import make_corpus

    return dict((p.name, p) for p, _ in make_corpus(tmp_path_factory.mktemp("corpus")))


@pytest.mark.parametrize("name", ["crs_evlr.laz", "v12_pf1.las", "v14_pf6.las", "array_extra.las"])
def test_crs_records_byte_identical_through_las_and_parquet(tmp_path, las_corpus, name):
    from tests.las_corpus import GEOASCII, GEODOUBLES, GEOKEYS, wkt

    src = las_corpus[name]
    original = _crs_records(src)
    assert original  # every one of these carries CRS records
    cloud = read_cloud(src)
    assert cloud.meta["crs"]["epsg"] == 32633
    raw = {(u, r): d for u, r, d in original}
    if ("LASF_Projection", 34735) in raw:  # laspy reads back what the corpus wrote
        assert raw[("LASF_Projection", 34735)] == GEOKEYS
        assert raw[("LASF_Projection", 34736)] == GEODOUBLES
        assert raw[("LASF_Projection", 34737)] == GEOASCII
    if ("LASF_Projection", 2112) in raw:
        assert raw[("LASF_Projection", 2112)] == wkt()
    ext = src.suffix
    direct = write_cloud(tmp_path / f"direct{ext}", cloud)
    via = write_cloud(tmp_path / f"via{ext}", read_cloud(write_cloud(tmp_path / "c.parquet", cloud)))
    for out in (direct, via):
        assert _crs_records(out) == original
        assert _raw_records(out)[1] == _raw_records(src)[1]  # EVLRs, every byte
        with laspy.open(out) as r:
            assert r.header.global_encoding.wkt == laspy.open(src).header.global_encoding.wkt
            assert r.header.parse_crs().to_epsg() == 32633


def test_every_vlr_and_evlr_kept_but_layout_records(tmp_path, las_corpus):
    src = las_corpus["crs_evlr.laz"]
    vlrs, evlrs = _raw_records(src)
    assert vlrs[-1][:2] == ("laszip encoded", 22204)  # the writer makes its own
    vlrs = vlrs[:-1]
    assert ("ZVEC_TEST", 7, b"level 2, scanned 2026-12-01") in vlrs
    assert [(u, r) for u, r, _ in evlrs] == [("ZVEC_TEST", 1000), ("LASF_Projection", 2112)]
    cloud = read_cloud(src)
    out = write_cloud(tmp_path / "o.laz", cloud.subset(np.arange(0, len(cloud), 2)))
    got = _raw_records(out)
    assert (got[0][:-1], got[1]) == (vlrs, evlrs) and got[0][-1][0] == "laszip encoded"
    # as LAS (uncompressed) the LASzip VLR goes; nothing else does
    out = write_cloud(tmp_path / "o.las", cloud)
    assert _raw_records(out) == (vlrs, evlrs)
    # the extra-bytes VLR is made anew from the dimensions, not copied
    arr = read_cloud(las_corpus["array_extra.las"])
    assert all(v["record_id"] != 4 for v in arr.meta["las"]["vlrs"])


def test_copc_records_are_not_copied(tmp_path, rng):
    path = tmp_path / "c.las"
    header = laspy.LasHeader(version="1.4", point_format=6)
    header.vlrs.append(laspy.VLR("copc", 1, "copc info", bytes(160)))
    header.vlrs.append(laspy.VLR("LASF_Projection", 2112, "OGC WKT", b"GEOGCS[]\0"))
    las = laspy.LasData(header)
    las.x = las.y = las.z = rng.uniform(0, 10, 50)
    las.write(str(path))
    cloud = read_cloud(path)
    assert [(v["user_id"], v["record_id"]) for v in cloud.meta["las"]["vlrs"]] == [("LASF_Projection", 2112)]
    assert "crs" not in cloud.meta  # pyproj cannot read that WKT; the record is still kept
    out = write_cloud(tmp_path / "o.las", cloud)
    assert _raw_records(out)[0] == [("LASF_Projection", 2112, b"GEOGCS[]\0")]


@pytest.mark.parametrize("ext", ["las", "laz", "parquet", "ply", "pcd"])
def test_array_extra_dimensions_round_trip(tmp_path, las_corpus, ext):
    src = las_corpus["array_extra.las"]
    cloud = read_cloud(src)
    with laspy.open(src) as r:
        pts = r.read_points(r.header.point_count)
        reference = {n: np.array(pts[n]) for n in ("Colors", "tilt", "range")}
    assert cloud.attributes["Colors"].shape == (len(cloud), 3)
    assert cloud.attributes["Colors"].dtype == np.uint8
    back = read_cloud(write_cloud(tmp_path / f"o.{ext}", cloud))
    for name, ref in reference.items():
        if ext == "pcd":  # PCD fields of COUNT k come back as name_0 … name_{k-1}
            got = (np.stack([back.attributes[f"{name}_{i}"] for i in range(ref.shape[1])], 1)
                   if ref.ndim == 2 else back.attributes[name])
        else:
            got = back.attributes[name]
        assert got.dtype == ref.dtype and np.array_equal(got, ref), name
    if ext in ("las", "laz"):
        with laspy.open(tmp_path / f"o.{ext}") as r:
            dim = r.header.point_format.dimension_by_name("Colors")
            assert (dim.num_elements, np.dtype(dim.dtype).base) == (3, np.uint8)


def test_ply_and_parquet_carry_the_crs_as_wkt(tmp_path, las_corpus):
    import pyproj

    cloud = read_cloud(las_corpus["v14_pf6.las"])
    ply = write_cloud(tmp_path / "o.ply", cloud)
    header = ply.read_bytes().split(b"end_header")[0].decode()
    line = next(l for l in header.splitlines() if l.startswith("comment crs_wkt "))
    assert pyproj.CRS.from_wkt(line[len("comment crs_wkt "):]).to_epsg() == 32633
    pq_path = write_cloud(tmp_path / "o.parquet", cloud)
    meta = pq.read_schema(pq_path).metadata
    assert pyproj.CRS.from_wkt(meta[b"crs_wkt"].decode()).to_epsg() == 32633
    # a PLY read by zvec keeps the CRS, and a LAS written from it carries it again
    las = write_cloud(tmp_path / "back.las", read_cloud(ply))
    with laspy.open(las) as r:
        assert r.header.parse_crs().to_epsg() == 32633


def test_crs_added_to_las_from_a_cloud_that_only_knows_it(tmp_path, rng):
    import pyproj

    from zvec_core.io._las import crs_doc

    cloud = PointCloud(rng.uniform(0, 10, (100, 3)), origin=[537000.0, 4813000.0, 0.0],
                       meta={"crs": crs_doc(pyproj.CRS.from_epsg(32633))})
    with laspy.open(write_cloud(tmp_path / "o.las", cloud)) as r:
        assert r.header.parse_crs().to_epsg() == 32633
