"""LAS/LAZ in detail: exact coordinates and origin per axis, what the metadata says, records
read from the file's own bytes (odd ids, descriptions, records too large to carry), the
writer's defaults and limits, and how values are fitted into LAS dimensions."""

from __future__ import annotations

import struct

import laspy
import numpy as np
import pytest

from zvec_core.cloud import PointCloud
from zvec_core.errors import CorruptFileError, InputError
from zvec_core.io._las import (_fit_dimension, _short, claimed_points, crs_label, read_las,
                               write_las)


def _las(path, n=20, *, version="1.4", fmt=6, scales=(0.01, 0.001, 0.0001),
         offsets=(500000.5, 4100000.25, 10.125), vlrs=(), evlrs=(), seed=0, compress=False):
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales, header.offsets = np.array(scales), np.array(offsets)
    for v in vlrs:
        header.vlrs.append(v)
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    las.X = rng.integers(-5000, 90000, n)
    las.Y = rng.integers(10000, 20000, n)
    las.Z = rng.integers(-300, 300, n)
    las.intensity = rng.integers(0, 60000, n)
    if evlrs:
        from laspy.vlrs.vlrlist import VLRList

        las.evlrs = VLRList(list(evlrs))
    las.write(str(path), do_compress=compress)
    return laspy.read(str(path))


def test_coordinates_and_origin_exact_per_axis(tmp_path):
    ref = _las(tmp_path / "a.las")
    cloud = read_las(tmp_path / "a.las")
    world = np.stack([np.asarray(ref.X) * 0.01 + 500000.5, np.asarray(ref.Y) * 0.001 + 4100000.25,
                      np.asarray(ref.Z) * 0.0001 + 10.125], axis=1)
    np.testing.assert_array_equal(cloud.origin, np.floor(world.min(axis=0)))
    np.testing.assert_allclose(cloud.world, world, rtol=0, atol=1e-9)
    assert cloud.xyz.dtype == np.float64 and (cloud.xyz.min(axis=0) >= 0).all()
    las = cloud.meta["las"]
    assert (las["version"], las["point_format"], las["scales"], las["offsets"]) == (
        "1.4", 6, [0.01, 0.001, 0.0001], [500000.5, 4100000.25, 10.125])
    assert cloud.meta["format"] == "las" and "dropped_records" not in las


def test_zero_points_take_the_offsets_as_origin(tmp_path):
    _las(tmp_path / "z.las", n=0)
    cloud = read_las(tmp_path / "z.las")
    assert cloud.xyz.shape == (0, 3)
    np.testing.assert_array_equal(cloud.origin, [500000.0, 4100000.0, 10.0])


@pytest.mark.parametrize("name,compress,fmt", [("c.laz", True, "laz"), ("C.LAZ", True, "laz"),
                                               ("u.las", False, "las")])
def test_the_format_is_what_the_points_are(tmp_path, name, compress, fmt):
    """LAZ read as LAZ (the extension in any case); the writer compresses by extension."""
    _las(tmp_path / name, compress=compress)
    assert read_las(tmp_path / name).meta["format"] == fmt
    out = tmp_path / ("w" + name)
    write_las(out, read_las(tmp_path / name))
    assert laspy.open(str(out)).header.are_points_compressed == name.lower().endswith(".laz")


def test_truncated_and_bad_signature_messages(tmp_path):
    _las(tmp_path / "t.las", n=10)
    data = (tmp_path / "t.las").read_bytes()
    (tmp_path / "t.las").write_bytes(data[: len(data) - 2 * 30 - 12])  # 7.6 of 10 records (30 bytes)
    with pytest.raises(CorruptFileError) as info:
        read_las(tmp_path / "t.las")
    assert info.value.problem == "header claims 10 points but the file holds only 7 (truncated?)"
    header = laspy.open(str(tmp_path / "t.las")).header
    with pytest.raises(CorruptFileError, match=r"holds only 7 \(truncated\?\)$"):
        claimed_points(tmp_path / "t.las", header)
    (tmp_path / "m.las").write_bytes(b"LASX" + data[4:])
    with pytest.raises(CorruptFileError) as info:
        read_las(tmp_path / "m.las")
    assert info.value.problem == "not a LAS/LAZ file (expected signature 'LASF', found b'LASX')"
    assert info.value.path == str(tmp_path / "m.las")


def test_a_damaged_laz_chunk_table_is_refused_before_lazrs_aborts(tmp_path):
    """lazrs aborts the process (no exception) on a chunk table claiming 2^32 chunks."""
    _las(tmp_path / "d.laz", n=5000, compress=True)
    data = bytearray((tmp_path / "d.laz").read_bytes())
    data[-3000:] = b"\xff" * 3000
    (tmp_path / "d.laz").write_bytes(bytes(data))
    with pytest.raises(CorruptFileError) as info:
        read_las(tmp_path / "d.laz")
    assert info.value.problem == "LAZ chunk table is damaged or missing (truncated?)"
    off = laspy.open(str(tmp_path / "d.laz")).header.offset_to_point_data
    for table in (-2, 10**12, off):  # before the points, beyond the file, on itself
        struct.pack_into("<q", data, off, table)
        (tmp_path / "d.laz").write_bytes(bytes(data))
        with pytest.raises(CorruptFileError, match="chunk table is damaged"):
            read_las(tmp_path / "d.laz")


def test_a_damaged_laz_body_names_laspys_problem(tmp_path):
    _las(tmp_path / "b.laz", n=5000, compress=True)
    data = bytearray((tmp_path / "b.laz").read_bytes())
    off = laspy.open(str(tmp_path / "b.laz")).header.offset_to_point_data
    data[off:off + 8] = b"\xff" * 8  # the chunk table's offset: -1, "scan the chunks"
    data[off + 8:off + 4000] = bytes(range(256)) * 15 + bytes(range(112))
    (tmp_path / "b.laz").write_bytes(bytes(data))
    with pytest.raises(CorruptFileError) as info:
        read_las(tmp_path / "b.laz")
    assert info.value.problem.startswith("cannot read LAS/LAZ data (") and "(None)" not in info.value.problem


def _record(user, rid, payload, description=""):
    return laspy.VLR(user_id=user, record_id=rid, description=description, record_data=payload)


def test_records_are_read_from_the_files_own_bytes(tmp_path):
    vlr = _record("zvec_test", 40000, b"\x01\x02", "hello")  # a record id above 32767
    evlr = _record("zvec_e", 50000, b"evlr bytes", "described")
    _las(tmp_path / "r.las", vlrs=[vlr], evlrs=[evlr])
    meta = read_las(tmp_path / "r.las").meta["las"]
    mine = [v for v in meta["vlrs"] if v["user_id"] == "zvec_test"]
    assert mine == [{"user_id": "zvec_test", "record_id": 40000, "description": "hello", "data": "AQI="}]
    ev = [v for v in meta["evlrs"] if v["user_id"] == "zvec_e"]
    assert len(ev) == 1 and ev[0]["record_id"] == 50000 and ev[0]["data"] == "ZXZsciBieXRlcw=="


def test_a_record_longer_than_the_file_is_dropped_and_named(tmp_path):
    # a VLR header whose length field claims more bytes than the file holds: left out, named,
    # and the records after it still found where the header's count says they end
    a = _record("first", 1, b"A" * 10)
    _las(tmp_path / "v.las", vlrs=[a])
    raw = bytearray((tmp_path / "v.las").read_bytes())
    header_size = struct.unpack_from("<H", raw, 94)[0]
    struct.pack_into("<H", raw, header_size + 2 + 16 + 2, 60000)  # record length after header
    (tmp_path / "v.las").write_bytes(bytes(raw))
    from zvec_core.io._las import _read_records

    vlrs, evlrs, dropped = _read_records(tmp_path / "v.las")
    assert dropped == ["first/1"] and not [v for v in vlrs if v["user_id"] == "first"]


def test_an_evlr_too_large_to_carry_is_dropped_and_the_next_one_kept(tmp_path, monkeypatch):
    import zvec_core.io._las as L

    monkeypatch.setattr(L, "_MAX_KEPT_RECORD", 1000)
    _las(tmp_path / "e.las", evlrs=[_record("big", 7, b"x" * 5000), _record("small", 8, b"kept")])
    meta = read_las(tmp_path / "e.las").meta["las"]
    assert meta["dropped_records"] == ["big/7"]
    assert [(e["user_id"], e["record_id"]) for e in meta["evlrs"]] == [("small", 8)]


def test_crs_labels():
    assert crs_label({}) is None and crs_label({"crs": None}) is None
    assert crs_label({"crs": {"wkt": "w", "name": "WGS 84 / UTM zone 33N", "epsg": 32633}}) == \
        "EPSG:32633 (WGS 84 / UTM zone 33N)"
    assert crs_label({"crs": {"wkt": "w", "name": "local grid", "epsg": None}}) == "local grid"
    assert crs_label({"crs": {"wkt": "w", "name": None, "epsg": None}}) == "WKT"


def test_crs_parsed_with_name_and_epsg(tmp_path):
    import pyproj

    cloud = PointCloud(np.zeros((3, 3)), origin=[500000.0, 4100000.0, 0.0],
                       meta={"crs": {"wkt": pyproj.CRS.from_epsg(32633).to_wkt()}})
    write_las(tmp_path / "c.las", cloud)
    crs = read_las(tmp_path / "c.las").meta["crs"]
    assert crs["epsg"] == 32633 and crs["name"] == "WGS 84 / UTM zone 33N" and "UTM" in crs["wkt"]
    assert "crs" not in read_las(_las_path(tmp_path)).meta


def _las_path(tmp_path):
    _las(tmp_path / "plain.las")
    return tmp_path / "plain.las"


@pytest.mark.parametrize("attrs,fmt", [({}, 6), ({"red": 1, "green": 2, "blue": 3}, 7),
                                       ({"red": 1, "green": 2, "blue": 3, "nir": 4}, 8),
                                       ({"nir": 4}, 6)])
def test_writer_defaults_for_a_cloud_not_read_from_las(tmp_path, attrs, fmt):
    n = 4
    cloud = PointCloud(np.arange(12.0).reshape(n, 3) / 7, origin=[100.0, 200.0, 5.0],
                       attributes={k: np.full(n, v, np.uint16) for k, v in attrs.items()})
    write_las(tmp_path / "d.las", cloud)
    las = laspy.read(str(tmp_path / "d.las"))
    assert las.header.point_format.id == fmt and str(las.header.version) == "1.4"
    np.testing.assert_array_equal(las.header.scales, [0.001] * 3)
    np.testing.assert_array_equal(las.header.offsets, [100.0, 200.0, 5.0])
    np.testing.assert_allclose(np.c_[las.x, las.y, las.z], cloud.world, atol=5e-4)


def test_writer_keeps_the_global_encoding_and_records_it_was_given(tmp_path):
    cloud = read_las(_las_path(tmp_path))
    cloud.meta["las"]["global_encoding"] = 1  # GPS time is standard GPS time
    cloud.meta["las"]["vlrs"].append({"user_id": "u", "record_id": 3, "data": "AQ=="})  # no description
    write_las(tmp_path / "g.las", cloud)
    las = laspy.read(str(tmp_path / "g.las"))
    assert las.header.global_encoding.value & 1 == 1
    assert [(v.user_id, v.record_id, v.description) for v in las.header.vlrs if v.user_id == "u"] == [("u", 3, "")]
    del cloud.meta["las"]["global_encoding"]
    write_las(tmp_path / "h.las", cloud)
    assert laspy.read(str(tmp_path / "h.las")).header.global_encoding.value & 1 == 0


def test_evlrs_need_las_1_4(tmp_path):
    _las(tmp_path / "e.las", evlrs=[_record("ev", 1, b"data")])
    cloud = read_las(tmp_path / "e.las")
    cloud.meta["las"]["version"], cloud.meta["las"]["point_format"] = "1.2", 1
    write_las(tmp_path / "old.las", cloud)
    las = laspy.read(str(tmp_path / "old.las"))
    assert str(las.header.version) == "1.2" and not las.evlrs
    assert read_las(tmp_path / "old.las").meta["las"]["evlrs"] == []


def test_coordinates_at_the_int32_limits(tmp_path):
    top, bottom = np.iinfo(np.int32).max, np.iinfo(np.int32).min
    meta = {"las": {"point_format": 6, "scales": [1.0, 1.0, 1.0], "offsets": [0.0, 0.0, 0.0]}}
    fits = PointCloud(np.array([[top, bottom, 0.0]]), meta=meta)
    write_las(tmp_path / "ok.las", fits)
    las = laspy.read(str(tmp_path / "ok.las"))
    assert (las.X[0], las.Y[0]) == (top, bottom)
    for bad in ([[top + 1.0, 0, 0]], [[0, bottom - 1.0, 0]]):
        with pytest.raises(InputError) as info:
            write_las(tmp_path / "no.las", PointCloud(np.array(bad), meta=meta))
        assert info.value.problem == ("coordinates do not fit LAS int32 storage with scale [1.0, 1.0, 1.0] "
                                      "and offset [0.0, 0.0, 0.0]")
        assert not (tmp_path / "no.las").exists()


def test_values_are_fitted_into_las_dimensions():
    las0 = laspy.LasData(laspy.LasHeader(point_format=0, version="1.2"))
    las6 = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    v = np.array([-3.0, 2.5, 3.5, 7.0, 40.0, np.nan, 300.0])
    # a 3-bit field of format 0 and a 4-bit one of format 6: rounded half to even, clipped
    np.testing.assert_array_equal(_fit_dimension(las0, "return_number", v), [0, 2, 4, 7, 7, 0, 7])
    np.testing.assert_array_equal(_fit_dimension(las6, "return_number", v), [0, 2, 4, 7, 15, 0, 15])
    np.testing.assert_array_equal(_fit_dimension(las0, "classification", v), [0, 2, 4, 7, 31, 0, 31])
    out = _fit_dimension(las6, "intensity", v)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, [0, 2, 4, 7, 40, 0, 300])
    np.testing.assert_array_equal(_fit_dimension(las6, "user_data", np.array([-1, 256, 255, 1], np.int64)),
                                  [0, 255, 255, 1])
    np.testing.assert_array_equal(_fit_dimension(las6, "scan_angle", np.array([-40000, 40000, 1])),
                                  [-32768, 32767, 1])
    same = np.array([1, 2], np.uint16)
    assert _fit_dimension(las6, "intensity", same) is same  # nothing to convert
    gps = _fit_dimension(las6, "gps_time", np.array([1.5, 2.25], np.float32))
    assert gps.dtype == np.float64 and list(gps) == [1.5, 2.25]
    flags = _fit_dimension(las6, "synthetic", np.array([0, 1, 5, -2]))
    np.testing.assert_array_equal(flags, [0, 1, 1, 0])  # one bit


def test_short_error_text():
    assert _short(ValueError("first line\nsecond")) == "first line"
    assert _short(ValueError("   ")) == "ValueError" and _short(KeyError()) == "KeyError"
    assert _short(ValueError("x" * 300)) == "x" * 200


def test_chunk_table_header_checks(tmp_path):
    from zvec_core.io._las import _check_chunk_table, _extra_type

    _las(tmp_path / "k.laz", n=3000, compress=True)
    good = bytearray((tmp_path / "k.laz").read_bytes())
    header = laspy.open(str(tmp_path / "k.laz")).header
    off = header.offset_to_point_data
    table = struct.unpack_from("<q", good, off)[0]
    _check_chunk_table(tmp_path / "k.laz", header)  # a sound file passes
    for version, chunks in ((5, 1), (0, 0), (0, 2**32 - 1), (0, 3001)):
        bad = bytearray(good)
        struct.pack_into("<II", bad, table, version, chunks)
        (tmp_path / "b.laz").write_bytes(bytes(bad))
        with pytest.raises(CorruptFileError, match="chunk table is damaged"):
            read_las(tmp_path / "b.laz")
    (tmp_path / "cut.laz").write_bytes(bytes(good[:off + 4]))  # not even the table's offset
    with pytest.raises(CorruptFileError, match="chunk table is damaged"):
        read_las(tmp_path / "cut.laz")
    _las(tmp_path / "none.laz", n=0, compress=True)  # no points: no chunk to check, an empty cloud
    assert read_las(tmp_path / "none.laz").xyz.shape == (0, 3)
    _las(tmp_path / "one.laz", n=1, compress=True)  # one point, one chunk: as many chunks as points
    assert len(read_las(tmp_path / "one.laz").xyz) == 1
    assert _extra_type(np.array([True, False])) == "u1" and _extra_type(np.zeros((2, 3), np.int16)) == "3i2"


def test_header_only_las_holds_zero_points(tmp_path):
    _las(tmp_path / "h.las", n=10)
    off = laspy.open(str(tmp_path / "h.las")).header.offset_to_point_data
    (tmp_path / "h.las").write_bytes((tmp_path / "h.las").read_bytes()[:off])
    with pytest.raises(CorruptFileError) as info:
        read_las(tmp_path / "h.las")
    assert info.value.problem == "header claims 10 points but the file holds only 0 (truncated?)"


def test_bit_fields_already_of_their_type_are_clipped_too():
    las0 = laspy.LasData(laspy.LasHeader(point_format=0, version="1.2"))
    out = _fit_dimension(las0, "return_number", np.array([1, 7, 8, 40], np.uint8))
    assert out.dtype == np.uint8 and list(out) == [1, 7, 7, 7]
    assert _fit_dimension(las0, "return_number", np.array([2.0])).dtype == np.uint8


def test_a_vlr_description_is_written_back(tmp_path):
    cloud = read_las(_las_path(tmp_path))
    cloud.meta["las"]["vlrs"].append({"user_id": "u", "record_id": 4, "description": "kept", "data": "AQ=="})
    write_las(tmp_path / "w.las", cloud)
    las = laspy.read(str(tmp_path / "w.las"))
    assert [v.description for v in las.header.vlrs if v.user_id == "u"] == ["kept"]
