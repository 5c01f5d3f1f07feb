"""PLY header parsing, reading (ascii, binary little/big endian, memory-mapped) and writing."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.io.ply import read_ply, read_ply_header, write_ply


def _fields(n=7, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "x": rng.normal(size=n), "y": rng.normal(size=n).astype(np.float32), "z": rng.normal(size=n),
        "time": 1.7e9 + np.sort(rng.uniform(0, 1, n)), "intensity": rng.uniform(0, 255, n).astype(np.float32),
        "return_number": rng.integers(0, 3, n).astype(np.uint8), "ring": rng.integers(-5, 5, n).astype(np.int16),
        "idx": np.arange(n, dtype=np.uint32), "big": np.arange(n, dtype=np.int64) - 3,
    }


@pytest.mark.parametrize("binary, big_endian", [(True, False), (True, True), (False, False)])
def test_write_read_round_trip(tmp_path, binary, big_endian):
    f = _fields()
    p = tmp_path / "c.ply"
    write_ply(p, f, binary=binary, big_endian=big_endian, comments=["made by a test"])
    hdr = read_ply_header(p)
    assert hdr.format == ("ascii" if not binary else "binary_big_endian" if big_endian else "binary_little_endian")
    assert hdr.comments == ["made by a test"]
    v = read_ply(p)
    assert list(v.dtype.names) == list(f)
    for k, a in f.items():
        assert v[k].dtype.kind == a.dtype.kind and v[k].dtype.itemsize == a.dtype.itemsize, k
        np.testing.assert_array_equal(np.asarray(v[k]), a, err_msg=k)  # exact, float64 included
    if binary:
        assert isinstance(v, np.memmap)
        np.testing.assert_array_equal(read_ply(p, mmap=False)["x"], f["x"])
    assert not (tmp_path / "c.ply.tmp").exists()


def test_handwritten_ascii_and_big_endian_bytes(tmp_path):
    # written by hand, independent of write_ply: type aliases, CRLF, an element before and after vertex
    p = tmp_path / "a.ply"
    p.write_bytes(b"ply\r\nformat ascii 1.0\r\ncomment hi\r\nelement camera 1\r\nproperty float fov\r\n"
                  b"element vertex 2\r\nproperty float32 x\r\nproperty double y\r\nproperty uchar z\r\n"
                  b"element face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
                  b"45.5\r\n1.5 2.25 3\r\n-1 1e-3 255\r\n3 0 1 2\r\n")
    v = read_ply(p)
    np.testing.assert_array_equal(v["x"], np.array([1.5, -1], np.float32))
    np.testing.assert_array_equal(v["y"], [2.25, 1e-3])
    np.testing.assert_array_equal(v["z"], [3, 255])
    assert v["z"].dtype == np.uint8
    q = tmp_path / "b.ply"
    body = np.array([(1.0, 7), (-2.5, 9)], dtype=[("x", ">f8"), ("t", ">u2")]).tobytes()
    assert body[:8] == b"\x3f\xf0" + b"\x00" * 6  # 1.0 big-endian, so the file really is big-endian
    q.write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty ushort t\n"
                  b"end_header\n" + body)
    w = read_ply(q)
    np.testing.assert_array_equal(w["x"], [1.0, -2.5])
    np.testing.assert_array_equal(w["t"], [7, 9])


def test_binary_list_element_before_vertex_is_walked(tmp_path):
    p = tmp_path / "l.ply"
    face = (np.array([3], "<u1").tobytes() + np.array([0, 1, 2], "<i4").tobytes()
            + np.array([1], "<u1").tobytes() + np.array([5], "<i4").tobytes())
    verts = np.array([(1.0, 2.0), (3.0, 4.0)], dtype=[("x", "<f4"), ("y", "<f4")]).tobytes()
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
                  b"element vertex 2\nproperty float x\nproperty float y\nend_header\n" + face + verts)
    v = read_ply(p)
    np.testing.assert_array_equal(v["x"], [1, 3])
    np.testing.assert_array_equal(v["y"], [2, 4])


def test_empty_cloud(tmp_path):
    write_ply(tmp_path / "e.ply", {"x": np.zeros(0), "y": np.zeros(0)})
    assert len(read_ply(tmp_path / "e.ply")) == 0
    write_ply(tmp_path / "ea.ply", {"x": np.zeros(0)}, binary=False)
    assert len(read_ply(tmp_path / "ea.ply")) == 0


@pytest.mark.parametrize("data, pattern", [
    (b"plx\n", "not a PLY file"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
    (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "header line 2: unknown PLY format"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n1\n", "unsupported property"),
    (b"ply\nformat ascii 1.0\nelement vertex one\nend_header\n", "malformed"),
    (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "'property' before any 'element'"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n1 1\n", "twice"),
    (b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n", "no 'format' line"),
    (b"ply\nformat ascii 1.0\nbogus 1\nend_header\n", "unknown PLY header keyword 'bogus'"),
    (b"ply\nformat ascii 1.0\nelement face 1\nproperty float x\nend_header\n1\n", "no 'vertex' element"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int i\nend_header\n1 1\n", "list properties"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nend_header\n1 2\n3 4\n",
     "truncated: .* 3 'vertex' lines .* only 2"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3\n",
     r":8: 1 values, the header declares 2"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3 abc\n",
     r":8: property 'y' is 'abc'"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty double x\nend_header\n" + b"\0" * 20,
     r"truncated: the header declares 3 'vertex' records of 8 bytes but the file holds only 2"),
])
def test_bad_files_raise_input_error(tmp_path, data, pattern):
    p = tmp_path / "bad.ply"
    p.write_bytes(data)
    with pytest.raises(InputError, match=pattern) as e:
        read_ply(p)
    assert str(p) in str(e.value)


def test_writer_rejects_bad_fields(tmp_path):
    with pytest.raises(InputError, match="different lengths"):
        write_ply(tmp_path / "w.ply", {"x": np.zeros(2), "y": np.zeros(3)})
    with pytest.raises(InputError, match="1-D"):
        write_ply(tmp_path / "w.ply", {"x": np.zeros((2, 3))})
    with pytest.raises(InputError, match="cannot store"):
        write_ply(tmp_path / "w.ply", {"x": np.zeros(2, np.complex64)})
    assert not (tmp_path / "w.ply").exists()
    with pytest.raises(InputError, match="cannot read"):
        read_ply(tmp_path / "missing.ply")
