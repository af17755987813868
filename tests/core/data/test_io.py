"""core.data.io: cloud formats round trips, hand-made files, sniffing, bad input, meshes."""

from __future__ import annotations

import os
import stat
import struct
import time

import numpy as np
import pytest
import trimesh
from shapespace.core.data import io
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError

from tests.conftest import shared_path

ENCODINGS = [
    ("ply", "binary"),
    ("ply", "ascii"),
    ("pcd", "ascii"),
    ("pcd", "binary"),
    ("pcd", "binary_compressed"),
    ("xyz", None),
    ("txt", None),
    ("npy", None),
]


@pytest.fixture
def points(rng):
    return rng.normal(scale=0.1, size=(257, 3))


@pytest.mark.parametrize("fmt,encoding", ENCODINGS)
def test_round_trip_bytes_and_sniffing(points, fmt, encoding):
    data = io.cloud_to_bytes(points, fmt, encoding)
    # lossless float64 in every format, by explicit format, by name and by content
    np.testing.assert_array_equal(io.parse_cloud(data, fmt=fmt), points)
    np.testing.assert_array_equal(io.parse_cloud(data, filename=f"a/b/cloud.{fmt}"), points)
    np.testing.assert_array_equal(io.parse_cloud(data), points)
    expected = {"txt": "xyz"}.get(fmt, fmt)
    assert io.sniff_format(data) == expected


@pytest.mark.parametrize("fmt,encoding", ENCODINGS)
def test_round_trip_files_atomic(tmp_path, points, fmt, encoding):
    path = tmp_path / "sub" / f"cloud.{fmt}"
    io.write_cloud(path, points, encoding=encoding)
    np.testing.assert_array_equal(io.read_cloud(path), points)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp files left


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "x.txt"
    io.atomic_write_text(path, "old")

    with pytest.raises(TypeError):
        io.atomic_write_bytes(path, object())  # type: ignore[arg-type]
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_mode_follows_umask(tmp_path, points, umask, mode):
    old = os.umask(umask)
    try:
        written = [io.atomic_write_text(tmp_path / "a.json", "{}"),
                   io.atomic_write_bytes(tmp_path / "sub" / "b.bin", b"x"),
                   io.write_cloud(tmp_path / "c.ply", points)]
        io.atomic_write_text(tmp_path / "a.json", "{} ")  # replacing keeps the umask's mode
    finally:
        os.umask(old)
    for path in written:
        assert stat.S_IMODE(path.stat().st_mode) == mode, path


# ------------------------------------------------------------------ hand-made files


def test_ply_big_endian_float_with_extra_properties():
    pts = np.array([[1.5, -2.0, 3.25], [0.0, 4.0, -1.0]])
    header = (
        b"ply\nformat binary_big_endian 1.0\ncomment by hand\nelement vertex 2\n"
        b"property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
        b"element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = b"".join(struct.pack(">fffB", *p, 7) for p in pts)
    np.testing.assert_array_equal(io.parse_cloud(header + body), pts)


def test_ply_ascii_with_elements_before_vertex():
    data = (
        b"ply\nformat ascii 1.0\nelement camera 1\nproperty float f\nelement vertex 2\n"
        b"property double z\nproperty double y\nproperty double x\nend_header\n"
        b"9\n3 2 1\n6 5 4\n"
    )
    np.testing.assert_array_equal(io.parse_cloud(data), [[1, 2, 3], [4, 5, 6]])


def test_mesh_ply_read_as_cloud_gives_vertices():
    box = trimesh.creation.box(extents=(1, 2, 3))
    data = box.export(file_type="ply")
    np.testing.assert_allclose(io.parse_cloud(data), box.vertices)


def test_mesh_ply_with_many_faces_read_as_cloud():
    # faces after the vertices (the common mesh layout) are skipped quickly, in both encodings
    sphere = trimesh.creation.icosphere(subdivisions=5)
    for encoding in ("binary", "ascii"):
        data = sphere.export(file_type="ply", encoding=encoding)
        np.testing.assert_allclose(io.parse_cloud(data), sphere.vertices, atol=1e-7)


def test_lzf_decompress_hand_encoded_tokens():
    # literal "ab", then a back reference of length 6 at distance 2 (overlapping copy)
    block = bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1])
    assert io.lzf_decompress(block, 8) == b"abababab"
    # long back reference: length 7 + extra byte 5 + 2 = 14, distance 3
    block = bytes([2]) + b"xyz" + bytes([(7 << 5) | 0, 5, 2])
    assert io.lzf_decompress(block, 17) == b"xyz" * 5 + b"xy"
    # offsets above 255 use the low 5 bits of the control byte: distance 300
    lit = bytes(range(256)) + bytes(range(44))
    tokens = b"".join(bytes([31]) + lit[i : i + 32] for i in range(0, 288, 32))
    tokens += bytes([11]) + lit[288:300]
    block = tokens + bytes([(1 << 5) | (299 >> 8), 299 & 0xFF])
    assert io.lzf_decompress(block, 303) == lit + lit[:3]
    with pytest.raises(InvalidInputError):
        io.lzf_decompress(bytes([(1 << 5), 9]), 3)  # reference before the start
    with pytest.raises(InvalidInputError):
        io.lzf_decompress(bytes([5]) + b"ab", 6)  # truncated literal


def test_lzf_compress_round_trip(rng):
    for data in [b"", b"a", b"aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa" * 20, rng.bytes(5000),
                 np.round(rng.normal(size=3000), 2).tobytes()]:
        comp = io.lzf_compress(data)
        assert io.lzf_decompress(comp, len(data)) == data
    assert len(io.lzf_compress(b"abc" * 1000)) < 100


def test_lzf_declared_size_is_capped_before_decoding():
    # 2**25 bytes claimed for a 7-byte block: rejected at once, nothing allocated
    block = bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1])
    t = time.perf_counter()
    with pytest.raises(InvalidInputError, match="more than"):
        io.lzf_decompress(block, 1 << 25)
    with pytest.raises(InvalidInputError, match="more than"):
        io.lzf_decompress(block, 1 << 32)
    assert time.perf_counter() - t < 0.5
    with pytest.raises(InvalidInputError):
        io.lzf_decompress(block, 7)  # decodes to more than declared
    with pytest.raises(InvalidInputError):
        io.lzf_decompress(block, 9)  # decodes to less than declared
    with pytest.raises(InvalidInputError):
        io.lzf_decompress(block, 0)
    # the densest real block (long back references, ~88x) is within the cap
    data = b"\0" * 2_000_000
    comp = io.lzf_compress(data)
    assert len(data) / len(comp) > 80
    assert io.lzf_decompress(comp, len(data)) == data


def test_pcd_binary_compressed_huge_declared_size_rejected():
    n = 1 << 21  # 2M points x 12 bytes declared, a 100-byte body
    header = (
        b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        b"WIDTH %d\nHEIGHT 1\nPOINTS %d\nDATA binary_compressed\n" % (n, n)
    )
    data = header + struct.pack("<II", 100, 12 * n) + bytes(100)
    with pytest.raises(InvalidInputError, match="more than"):
        io.parse_cloud(data)


def test_pcd_binary_compressed_by_hand():
    # Two points (1, 2, 3) and (1, 2, 3) as float32; PCL stores x x y y z z (per field).
    f = lambda v: struct.pack("<f", v)  # noqa: E731
    block = b""
    for v in (1.0, 2.0, 3.0):
        block += bytes([3]) + f(v)  # literal run of the 4 bytes
        block += bytes([(2 << 5) | 0, 3])  # copy 4 bytes from distance 4
    header = (
        b"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
        b"SIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
        b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary_compressed\n"
    )
    data = header + struct.pack("<II", len(block), 24) + block
    np.testing.assert_array_equal(io.parse_cloud(data), [[1, 2, 3], [1, 2, 3]])
    # header lies about the uncompressed size
    bad = header + struct.pack("<II", len(block), 25) + block
    with pytest.raises(InvalidInputError):
        io.parse_cloud(bad)
    with pytest.raises(InvalidInputError):
        io.parse_cloud(header + struct.pack("<II", len(block) + 10, 24) + block)


def test_pcd_binary_with_rgb_padding_and_counts():
    # x y z rgb _ normal(3), as PCL's PointXYZRGBNormal layouts do
    header = (
        b"VERSION .7\nFIELDS x y z rgb _ normal\nSIZE 4 4 4 4 1 4\nTYPE F F F U U F\n"
        b"COUNT 1 1 1 1 4 3\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    )
    rows = [(0.5, 1.0, -2.0), (3.0, 4.0, 5.0)]
    body = b"".join(struct.pack("<fffI4x3f", *p, 0xFF00FF, 0, 0, 1) for p in rows)
    np.testing.assert_array_equal(io.parse_cloud(header + body), rows)


def test_pcd_binary_compressed_multi_count_fields():
    n = 3
    xyz = np.arange(9, dtype="<f4").reshape(3, 3)
    normals = -np.ones((n, 3), dtype="<f4")
    # structure of arrays: all x, all y, all z, then all normals (3 per point)
    raw = xyz[:, 0].tobytes() + xyz[:, 1].tobytes() + xyz[:, 2].tobytes() + normals.tobytes()
    comp = io.lzf_compress(raw)
    header = (
        b"FIELDS x y z normal\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 3\n"
        b"WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary_compressed\n"
    )
    data = header + struct.pack("<II", len(comp), len(raw)) + comp
    np.testing.assert_array_equal(io.parse_cloud(data, filename="a.pcd"), xyz)


def test_pcd_binary_compressed_padding_fields_left_out():
    # PCL's writer skips "_" padding fields in the compressed planes
    xyz = np.array([[1, 2, 3], [4, 5, 6]], dtype="<f4")
    raw = np.ascontiguousarray(xyz.T).tobytes()
    comp = io.lzf_compress(raw)
    header = (
        b"FIELDS x y z _\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 4\n"
        b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary_compressed\n"
    )
    data = header + struct.pack("<II", len(comp), len(raw)) + comp
    np.testing.assert_array_equal(io.parse_cloud(data), xyz)


def test_pcd_organised_with_nan_points_dropped_and_noted():
    data = (
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        b"WIDTH 2\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n"
        b"1 2 3\nnan nan nan\n4 5 6\nnan nan nan\n"
    )
    pts, notes = io.parse_cloud_with_notes(data)
    np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])
    assert notes and "dropped 2" in notes[0]
    all_nan = data.replace(b"1 2 3", b"nan 0 0").replace(b"4 5 6", b"0 inf 0")
    with pytest.raises(InvalidInputError):
        io.parse_cloud(all_nan)


def test_text_variants():
    text = b"# scan\nx,y,z,intensity\n1,2,3,0.5\n4,5,6,0.7\n"
    np.testing.assert_array_equal(io.parse_cloud(text), [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(io.parse_cloud(b"1 2 3\r\n4\t5 6\r\n", "p.txt"),
                                  [[1, 2, 3], [4, 5, 6]])


def test_npy_structured_xyz():
    arr = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("i", "u1")])
    arr["x"], arr["y"], arr["z"] = [1, 2], [3, 4], [5, 6]
    import io as pyio

    buf = pyio.BytesIO()
    np.save(buf, arr)
    np.testing.assert_array_equal(io.parse_cloud(buf.getvalue()), [[1, 3, 5], [2, 4, 6]])


# ------------------------------------------------------------------ bad input


def _npy(arr) -> bytes:
    import io as pyio

    buf = pyio.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    return buf.getvalue()


@pytest.mark.parametrize(
    "data,kwargs,error",
    [
        (b"", {}, InvalidInputError),
        (b"   \n\n", {"filename": "a.xyz"}, InvalidInputError),
        (bytes(range(256)) * 4, {}, UnsupportedFormatError),  # garbage, sniffed as text
        (bytes(range(256)) * 4, {"filename": "a.ply"}, InvalidInputError),
        (bytes(range(256)) * 4, {"filename": "a.pcd"}, InvalidInputError),
        (bytes(range(256)) * 4, {"filename": "a.npy"}, InvalidInputError),
        (b"1 2 3\n", {"fmt": "obj"}, UnsupportedFormatError),
        (b"1 2 3\n", {"filename": "cloud.las"}, UnsupportedFormatError),
        (b"1 2 3\n4 5\n", {}, InvalidInputError),  # ragged
        (b"1 2\n4 5\n", {}, InvalidInputError),  # two columns
        (b"1 2 nan\n", {}, InvalidInputError),
        (b"1 2 inf\n", {}, InvalidInputError),
        (b"1 2 three\n4 5 6\n", {}, InvalidInputError),
        (b"# only a comment\n", {}, InvalidInputError),
        (_npy(np.zeros((4, 2))), {}, InvalidInputError),
        (_npy(np.zeros((0, 3))), {}, InvalidInputError),
        (_npy(np.array([[1, 2, np.nan]])), {}, InvalidInputError),
        (_npy(np.array([[1, 2, 3]], dtype=object)), {}, InvalidInputError),  # needs pickle
        (_npy(np.array([["a", "b", "c"]])), {}, InvalidInputError),
        # header lies: 1000 vertices claimed, 1 present
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n" + struct.pack("<fff", 1, 2, 3),
         {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n1 2 3\n", {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         b"end_header\n1 2\n", {}, InvalidInputError),  # no z
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n", {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n1 2 nan\n", {}, InvalidInputError),
        (b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n1 2 3\n", {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\n"
         b"HEIGHT 1\nPOINTS 5\nDATA binary\n" + b"\0" * 12, {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nPOINTS 1\nDATA ascii\n1 2\n",
         {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\n"
         b"DATA zstd\n", {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\n"
         b"DATA ascii\n1 2 3\n", {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
         b"POINTS 99999999999\nDATA binary\n", {}, InvalidInputError),
        (b"VERSION .7\nFIELDS x y z\nPOINTS 1\n", {}, InvalidInputError),  # no DATA
        # ragged ASCII PLY rows (trimesh gives an object array), a bad vertex count
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n1 2\n3 4 5 6\n", {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex --2\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n1 2 3\n", {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nproperty float y\n"
         b"property float z\nend_header\n1 2 3\n", {}, InvalidInputError),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n" + struct.pack("<ff", 1, 2),
         {}, InvalidInputError),
        (b"ply\nformat ascii 1.0\ncomment \xff\nelement vertex 1\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n1 2 3\n", {}, InvalidInputError),
        # a PCD field with more values per point than any descriptor (numpy cannot hold it)
        (b"VERSION .7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 3333333333 1 1\n"
         b"WIDTH 1\nPOINTS 1\nDATA binary\n" + b"\0" * 24, {}, InvalidInputError),
    ],
)
def test_bad_clouds(data, kwargs, error):
    with pytest.raises(error):
        io.parse_cloud(data, **kwargs)


def test_bad_points_to_write(tmp_path):
    for bad in [np.zeros((0, 3)), np.zeros((3, 2)), np.array([[np.nan, 0, 0]])]:
        with pytest.raises(InvalidInputError):
            io.cloud_to_bytes(bad)
    with pytest.raises(UnsupportedFormatError):
        io.write_cloud(tmp_path / "noext", np.zeros((2, 3)))
    with pytest.raises(UnsupportedFormatError):
        io.cloud_to_bytes(np.zeros((2, 3)), "pcd", encoding="zip")
    with pytest.raises(InvalidInputError):
        io.read_cloud(tmp_path / "missing.ply")


# ------------------------------------------------------------------ meshes


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_load_mesh_formats(tmp_path, ext):
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    path = tmp_path / f"box.{ext}"
    box.export(path)
    mesh = io.load_mesh(path)
    assert isinstance(mesh, trimesh.Trimesh)
    np.testing.assert_allclose(mesh.bounds, box.bounds, atol=1e-6)
    assert mesh.area == pytest.approx(box.area, rel=1e-6)


def test_load_mesh_scene_is_concatenated(tmp_path):
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.icosphere(subdivisions=1)
    b.apply_translation([5, 0, 0])
    path = tmp_path / "scene.glb"
    trimesh.Scene([a, b]).export(path)
    mesh = io.load_mesh(path)
    assert len(mesh.faces) == len(a.faces) + len(b.faces)
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -1, -1], [6, 1, 1]], atol=1e-6)


def test_load_mesh_errors(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(UnsupportedFormatError):
        io.load_mesh(tmp_path / "a.xyz")
    (tmp_path / "empty.obj").write_bytes(b"")
    with pytest.raises(InvalidInputError):
        io.load_mesh(tmp_path / "empty.obj")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(InvalidInputError):
        io.load_mesh(tmp_path / "points.obj")
    for ext in ["stl", "ply", "glb", "off"]:
        (tmp_path / f"junk.{ext}").write_bytes(bytes(range(256)) * 3)
        with pytest.raises(InvalidInputError):
            io.load_mesh(tmp_path / f"junk.{ext}")
    with pytest.raises(InvalidInputError):
        io.load_mesh(tmp_path / "missing.stl")


def test_load_real_scan():
    mesh = io.load_mesh(shared_path("data", "ycb", "mug_025.ply"))
    assert len(mesh.faces) > 1000 and not mesh.is_watertight
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)  # canonical frame: bottom at z=0
