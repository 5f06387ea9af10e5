"""PLY in detail: every header error with its exact one-line message and the file named,
elements before the vertices, CRLF headers, the ascii writer, types the writer maps."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.cloud import PointCloud, default_origin
from zvec_core.errors import CorruptFileError
from zvec_core.io import read_cloud, write_cloud
from zvec_core.io._ply import read_ply

XYZ = "property double x\nproperty double y\nproperty double z\n"


def _ply(tmp_path, text: str | bytes, body: bytes = b"", name="t.ply"):
    path = tmp_path / name
    path.write_bytes((text.encode() if isinstance(text, str) else text) + body)
    return path


BAD = [
    ("ply2\nformat ascii 1.0\n", "not a PLY file (expected 'ply' on the first line, found b'ply2\\n')"),
    ("ply\nformat ascii 1.0\nelement vertex 1\n" + XYZ, "PLY header has no 'end_header' line"),
    ("ply\nformat\nend_header\n", "unknown PLY format line 'format'"),
    ("ply\nformat binary_middle_endian 1.0\nend_header\n",
     "unknown PLY format line 'format binary_middle_endian 1.0'"),
    ("ply\nformat ascii 1.0\nelement vertex\nend_header\n", "bad PLY element line 'element vertex'"),
    ("ply\nformat ascii 1.0\nelement vertex many\nend_header\n", "bad PLY element line 'element vertex many'"),
    ("ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "negative element count in 'element vertex -3'"),
    ("ply\nformat ascii 1.0\nproperty float x\nend_header\n", "PLY property before any element"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
     "bad PLY property line 'property quad x'"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n",
     "bad PLY property line 'property float'"),
    ("ply\nelement vertex 0\n" + XYZ + "end_header\n", "PLY header has no 'format' line"),
    ("ply\nformat ascii 1.0\nelement face 0\nproperty float a\nend_header\n", "PLY file has no 'vertex' element"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty double x\nproperty double z\nend_header\n0 0\n",
     "PLY vertex element lacks y"),
    ("ply\nformat ascii 1.0\nelement vertex 1\n" + XYZ + "property list uchar int n\nend_header\n",
     "PLY vertex element has list properties (unsupported)"),
    ("ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int v\nelement vertex 1\n"
     + XYZ + "end_header\n", "PLY element 'face' with list properties precedes the vertices (unsupported)"),
    ("ply\nformat ascii 1.0\nelement camera 2\nproperty float a\nelement vertex 1\n" + XYZ
     + "end_header\n1\n", "PLY body ends inside element 'camera'"),
    ("ply\nformat ascii 1.0\nelement vertex 2\n" + XYZ + "end_header\n1 2 3\n",
     "header claims 2 vertices but the file holds only 1 (truncated?)"),
    ("ply\nformat ascii 1.0\nelement vertex 1\n" + XYZ + "end_header\n1 two 3\n", "bad PLY ascii vertex data"),
    ("ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty double a\nelement vertex 2\n" + XYZ
     + "end_header\n" + "\0" * (8 + 24 + 10), "header claims 2 vertices but the file holds only 1 (truncated?)"),
]


@pytest.mark.parametrize("text,message", BAD, ids=[m[:40] for _, m in BAD])
def test_every_header_error_is_one_line_naming_the_file(tmp_path, text, message):
    path = _ply(tmp_path, text)
    with pytest.raises(CorruptFileError) as info:
        read_ply(path)
    assert info.value.path == str(path)
    assert str(info.value).startswith(f"{path}: {message}") and "\n" not in str(info.value)


def test_a_header_longer_than_a_mebibyte_is_refused(tmp_path):
    comments = "".join(f"comment {'x' * 1000}\n" for _ in range(1100))  # 1.1 MiB of short lines
    with pytest.raises(CorruptFileError, match=r"PLY header longer than 1 MiB \(not a PLY file\?\)$"):
        read_ply(_ply(tmp_path, "ply\nformat ascii 1.0\n" + comments + "end_header\n"))


def test_headers_with_crlf_comments_and_elements_before_the_vertices(tmp_path):
    # a CRLF header with a version-less format line, a comment that is not UTF-8, obj_info,
    # a CRS as WKT, and a scalar element before the vertices: its bytes are skipped
    head = ("ply\r\nformat binary_big_endian\r\ncomment \xff made elsewhere\r\nobj_info scanner 1\r\n"
            "comment crs_wkt PROJCS[\"x\",  UNIT[\"metre\",1]]\r\ncomment crs_wkt ignored\r\n"
            "element camera 2\r\nproperty float a\r\nproperty uchar b\r\n"
            "element vertex 3\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\nproperty short s\r\n"
            "end_header\r\n").encode("latin-1")
    camera = np.array([(1.5, 7), (2.5, 8)], dtype=[("a", ">f4"), ("b", "u1")]).tobytes()
    vertex = np.array([(1, 2, 3, -1), (4, 5, 6, 300), (7, 8, 9.5, 2)],
                      dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("s", ">i2")])
    cloud = read_ply(_ply(tmp_path, head, camera + vertex.tobytes()))
    np.testing.assert_array_equal(cloud.world, [[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])
    np.testing.assert_array_equal(cloud.attributes["s"], [-1, 300, 2])
    assert cloud.attributes["s"].dtype == np.int16 and set(cloud.attributes) == {"s"}
    assert cloud.meta["format"] == "ply" and cloud.meta["ply"] == {"binary": True}
    assert cloud.meta["crs"] == {"wkt": 'PROJCS["x",  UNIT["metre",1]]', "name": None, "epsg": None}
    # the same in ascii, the element before the vertices skipped line by line
    text = ("ply\nformat ascii 1.0\nelement camera 2\nproperty float a\nelement vertex 1\n" + XYZ
            + "property uint big\nend_header\n0.5\n0.25\n1 2 3 4294967295\n")
    cloud = read_ply(_ply(tmp_path, text, name="a.ply"))
    np.testing.assert_array_equal(cloud.world, [[1, 2, 3]])
    assert cloud.attributes["big"][0] == 4294967295 and cloud.meta["ply"] == {"binary": False}


def test_an_empty_ascii_vertex_element_keeps_its_types(tmp_path):
    from zvec_core.io._ply import _read_ascii_vertices, _parse_header

    path = _ply(tmp_path, "ply\nformat ascii 1.0\nelement vertex 0\n" + XYZ + "property uchar c\nend_header\n")
    with open(path, "rb") as f:
        _, elements, _, _ = _parse_header(f, path)
        data = _read_ascii_vertices(f, path, [], elements[0])
    assert {k: (v.shape, v.dtype.str) for k, v in data.items()} == {
        "x": ((0,), "<f8"), "y": ((0,), "<f8"), "z": ((0,), "<f8"), "c": ((0,), "|u1")}


def test_origin_is_whole_metres_below_the_finite_points(tmp_path):
    world = np.array([[500123.75, 4100456.5, 12.25], [500130.0, 4100460.0, 15.0]])
    cloud = read_ply(write_cloud(tmp_path / "o.ply", PointCloud.from_world(world, origin=np.zeros(3))))
    np.testing.assert_array_equal(cloud.origin, default_origin(world))
    np.testing.assert_array_equal(cloud.origin, [500123.0, 4100456.0, 12.0])


def test_ascii_writer_round_trips_exactly(tmp_path, rng):
    from zvec_core.io._ply import write_ply

    world = rng.random((40, 3)) * 100 + [537210.123456789, 4813650.987654321, 100.0]
    attrs = {"intensity": rng.integers(0, 65535, 40).astype(np.uint16),
             "label": rng.integers(-5, 5, 40).astype(np.int32),
             "reflectance": rng.random(40).astype(np.float32),
             "rgb": rng.integers(0, 255, (40, 3)).astype(np.uint8)}
    cloud = PointCloud.from_world(world, origin=default_origin(world), attributes=attrs)
    path = tmp_path / "a.ply"
    write_ply(path, cloud, ascii=True)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "format ascii 1.0" in header and "property uint16" not in header
    assert "property ushort intensity" in header and "property int label" in header
    assert "property uchar rgb_0" in header and "property float reflectance" in header
    back = read_ply(path)
    np.testing.assert_array_equal(back.world, world)  # %.17g: every double exactly
    for name, values in attrs.items():
        assert back.attributes[name].dtype == values.dtype, name
        np.testing.assert_array_equal(back.attributes[name], values, err_msg=name)
    first = path.read_bytes().split(b"end_header\n")[1].split(b"\n")[0].split()
    assert len(first) == 3 + 1 + 1 + 1 + 3 and first[3] == str(attrs["intensity"][0]).encode()


def test_writer_maps_types_ply_lacks(tmp_path):
    world = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    cloud = PointCloud.from_world(world, origin=np.zeros(3), attributes={
        "flag": np.array([True, False]), "count": np.array([2**40, -3], np.int64)})
    path = write_cloud(tmp_path / "t.ply", cloud)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "property uchar flag" in header and "property double count" in header
    back = read_cloud(path)
    np.testing.assert_array_equal(back.attributes["flag"], [1, 0])
    np.testing.assert_array_equal(back.attributes["count"], [2.0**40, -3.0])


def test_las_metadata_rides_in_one_comment_without_evlrs(tmp_path):
    world = np.array([[1.0, 2.0, 3.0]])
    meta = {"las": {"scales": [0.001] * 3, "offsets": [0.0] * 3, "evlrs": [{"big": "x" * 100}]},
            "crs": {"wkt": 'GEOGCS["a b",\n  UNIT["degree",0.1]]', "name": "a b", "epsg": 4326},
            "other": {"not": "kept"}}
    path = write_cloud(tmp_path / "m.ply", PointCloud.from_world(world, origin=np.zeros(3), meta=meta))
    header = path.read_bytes().split(b"end_header")[0].decode()
    zvec = [ln for ln in header.splitlines() if ln.startswith("comment zvec ")]
    assert len(zvec) == 1 and "evlrs" not in zvec[0] and "other" not in zvec[0]
    assert 'comment crs_wkt GEOGCS["a b", UNIT["degree",0.1]]' in header  # one line
    back = read_ply(path)
    assert back.meta["las"] == {"scales": [0.001] * 3, "offsets": [0.0] * 3}
    assert back.meta["crs"] == meta["crs"]  # the zvec comment's, with name and EPSG
