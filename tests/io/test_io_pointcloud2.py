"""PointCloud2 <-> numpy: checked against a per-point `struct` reference decoder, layouts real drivers use
(padded points, padded rows, organised clouds with NaN holes, big-endian), and a hypothesis round trip."""
from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftjax.errors import InputError
from ftjax.io.pointcloud2 import DATATYPES, decode_pointcloud2, encode_pointcloud2, field_table

_STRUCT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def _msg(fields, height, width, point_step, row_step, data, big=False):
    """A duck-typed PointCloud2: fields [(name, offset, datatype, count)]."""
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0), frame_id="lidar"),
        height=height, width=width, fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c)
                                            for n, o, d, c in fields],
        is_bigendian=big, point_step=point_step, row_step=row_step, data=np.frombuffer(bytes(data), np.uint8),
        is_dense=False)


def _reference_decode(msg):
    """Independent, slow decoder: struct.unpack_from per point and field."""
    order = ">" if msg.is_bigendian else "<"
    buf = bytes(msg.data)
    out = {}
    for name, off, dt, count in field_table(msg):
        vals = []
        for r in range(msg.height):
            for c in range(msg.width):
                base = r * msg.row_step + c * msg.point_step + off
                v = struct.unpack_from(order + _STRUCT[dt] * count, buf, base)
                vals.append(v[0] if count == 1 else v)
        out[name] = np.array(vals, dtype=DATATYPES[dt])
    return out


def _pack(fields, rows, point_step, row_step, big=False):
    """Bytes of an organised cloud: rows = list of rows of {name: value} (with struct, for the tests)."""
    order = ">" if big else "<"
    out = bytearray(row_step * len(rows))
    for r, row in enumerate(rows):
        for c, pt in enumerate(row):
            for name, off, dt, count in fields:
                v = pt[name]
                v = v if isinstance(v, (tuple, list)) else (v,)
                struct.pack_into(order + _STRUCT[dt] * count, out, r * row_step + c * point_step + off, *v)
    return out


def test_io_pc2_velodyne_layout_matches_reference():
    # ROS velodyne driver layout: 22-byte points, ring uint16 at 16, time float32 at 18
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("ring", 16, 4, 1),
              ("time", 18, 7, 1)]
    rng = np.random.default_rng(0)
    pts = [{"x": float(a), "y": float(b), "z": float(c), "intensity": float(i), "ring": int(r), "time": float(t)}
           for a, b, c, i, r, t in zip(rng.normal(size=7), rng.normal(size=7), rng.normal(size=7),
                                       rng.uniform(0, 255, 7), rng.integers(0, 16, 7), rng.uniform(0, 0.1, 7))]
    msg = _msg(fields, 1, 7, 22, 22 * 7, _pack(fields, [pts], 22, 22 * 7))
    got = decode_pointcloud2(msg)
    ref = _reference_decode(msg)
    assert list(got) == [f[0] for f in fields]
    for k in ref:
        assert got[k].dtype == ref[k].dtype
        np.testing.assert_array_equal(got[k], ref[k])


def test_io_pc2_organised_padded_rows_nan_holes_bigendian():
    # organised 3 x 4 cloud, 4 bytes of padding between fields, 8 bytes at the end of each row, big-endian,
    # a float64 field and a count=3 field; NaN holes must survive
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("t", 16, 8, 1), ("rgb3", 24, 2, 3),
              ("label", 28, 3, 1)]
    step, h, w = 32, 3, 4
    row_step = w * step + 8
    rng = np.random.default_rng(1)
    rows = []
    for r in range(h):
        row = []
        for c in range(w):
            hole = (r, c) in {(0, 1), (2, 3)}
            row.append({"x": float("nan") if hole else float(rng.normal()), "y": float(rng.normal()),
                        "z": float(rng.normal()), "t": float(rng.uniform(1e9, 2e9)),
                        "rgb3": tuple(int(v) for v in rng.integers(0, 256, 3)), "label": int(rng.integers(-900, 900))})
        rows.append(row)
    msg = _msg(fields, h, w, step, row_step, _pack(fields, rows, step, row_step, big=True), big=True)
    got = decode_pointcloud2(msg)
    ref = _reference_decode(msg)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k])
        assert got[k].dtype.isnative
    assert got["rgb3"].shape == (12, 3)
    assert np.isnan(got["x"]).sum() == 2 and np.isnan(got["x"][[1, 11]]).all()
    shaped = decode_pointcloud2(msg, keep_shape=True)
    assert shaped["x"].shape == (3, 4) and shaped["rgb3"].shape == (3, 4, 3)
    np.testing.assert_array_equal(shaped["t"].reshape(-1), ref["t"])


def test_io_pc2_encode_roundtrip_all_dtypes_and_exact_bytes():
    rng = np.random.default_rng(2)
    n = 9
    fields = {
        "x": rng.normal(size=n).astype(np.float32), "y": rng.normal(size=n).astype(np.float32),
        "z": rng.normal(size=n).astype(np.float32), "i8": rng.integers(-128, 127, n).astype(np.int8),
        "u8": rng.integers(0, 255, n).astype(np.uint8), "i16": rng.integers(-3e4, 3e4, n).astype(np.int16),
        "ring": rng.integers(0, 128, n).astype(np.uint16), "i32": rng.integers(-2e9, 2e9, n).astype(np.int32),
        "t": rng.integers(0, 1e8, n).astype(np.uint32), "time": rng.uniform(1e9, 2e9, n),
        "vec": rng.normal(size=(n, 2)).astype(np.float32), "flag": rng.random(n) > 0.5,
    }
    msg = encode_pointcloud2(fields, (1_500_000_000_123_456_789, "lidar"))
    assert msg.header.frame_id == "lidar" and msg.header.stamp.nanosec == 123_456_789
    assert msg.point_step == 12 + 1 + 1 + 2 + 2 + 4 + 4 + 8 + 8 + 1 and msg.width == n and msg.height == 1
    types = {f.name: f.datatype for f in msg.fields}
    assert types == {"x": 7, "y": 7, "z": 7, "i8": 1, "u8": 2, "i16": 3, "ring": 4, "i32": 5, "t": 6, "time": 8,
                     "vec": 7, "flag": 2}
    got = decode_pointcloud2(msg)
    ref = _reference_decode(msg)
    for k, v in fields.items():
        np.testing.assert_array_equal(got[k], v.astype(np.uint8) if v.dtype == bool else v)
        np.testing.assert_array_equal(got[k], ref[k])
    # encoding what was decoded reproduces the bytes exactly
    again = encode_pointcloud2(got, msg.header)
    assert bytes(again.data) == bytes(msg.data)


def test_io_pc2_xyz_key_and_empty_cloud():
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3)
    msg = encode_pointcloud2({"xyz": xyz, "intensity": np.ones(4, np.float32)}, (0, "f"))
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
    d = decode_pointcloud2(msg)
    np.testing.assert_array_equal(np.stack([d["x"], d["y"], d["z"]], 1), xyz.astype(np.float32))
    empty = encode_pointcloud2({"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32),
                                "z": np.zeros(0, np.float32)}, (0, "f"))
    assert empty.width == 0 and len(empty.data) == 0
    d = decode_pointcloud2(empty)
    assert d["x"].shape == (0,) and d["x"].dtype == np.float32


def test_io_pc2_big_endian_encode_decode():
    v = np.array([1.5, -2.25, 3e7], np.float64)
    r = np.array([1, 300, 65000], np.uint16)
    msg = encode_pointcloud2({"v": v, "r": r}, (0, "f"), is_bigendian=True)
    assert msg.is_bigendian
    assert bytes(msg.data[:8]) == struct.pack(">d", 1.5)
    d = decode_pointcloud2(msg)
    np.testing.assert_array_equal(d["v"], v)
    np.testing.assert_array_equal(d["r"], r)


@pytest.mark.parametrize("case", ["missing", "truncated", "datatype", "offset", "rowstep"])
def test_io_pc2_errors_are_input_errors(case):
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
    data = np.zeros(12 * 5, np.uint8)
    kw = dict(fields=fields, height=1, width=5, point_step=12, row_step=60, data=data)
    want = None
    if case == "missing":
        want = "no field"
    elif case == "truncated":
        kw["data"] = data[:50]
        want = "truncated"
    elif case == "datatype":
        kw["fields"] = fields[:2] + [("z", 8, 11, 1)]
        want = "datatype 11"
    elif case == "offset":
        kw["fields"] = fields[:2] + [("z", 10, 7, 1)]
        want = "does not fit"
    elif case == "rowstep":
        kw["row_step"] = 30
        want = "row_step"
    msg = _msg(**kw)
    with pytest.raises(InputError, match=want):
        decode_pointcloud2(msg, fields=["x", "y", "z", "w"] if case == "missing" else None, where="cloud 7")


def test_io_pc2_encode_rejects_int64():
    with pytest.raises(InputError, match="int64"):
        encode_pointcloud2({"x": np.zeros(3, np.int64)}, (0, "f"))


_DT = st.sampled_from([np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64])


@settings(max_examples=40, deadline=None)
@given(dtypes=st.lists(_DT, min_size=1, max_size=6), n=st.integers(0, 20), counts=st.lists(st.integers(1, 3),
       min_size=6, max_size=6), big=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_io_pc2_roundtrip_property(dtypes, n, counts, big, seed):
    rng = np.random.default_rng(seed)
    fields = {}
    for j, dt in enumerate(dtypes):
        shape = (n,) if counts[j] == 1 else (n, counts[j])
        if np.issubdtype(dt, np.integer):
            info = np.iinfo(dt)
            a = rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=np.int64).astype(dt)
        else:
            a = rng.normal(size=shape).astype(dt) * 1e3
        fields[f"f{j}"] = a
    msg = encode_pointcloud2(fields, (5, "f"), is_bigendian=big)
    got = decode_pointcloud2(msg)
    for k, v in fields.items():
        assert got[k].dtype == v.dtype
        np.testing.assert_array_equal(got[k], v)
    if n and n <= 5:
        ref = _reference_decode(msg)
        for k in fields:
            np.testing.assert_array_equal(got[k], ref[k])
