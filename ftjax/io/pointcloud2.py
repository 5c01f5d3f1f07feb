"""sensor_msgs/PointCloud2 <-> numpy, by the message's field table (no per-point Python loops).

Decoding reads every named field with one numpy structured view over the message's bytes: field offsets and
`point_step` give the layout (drivers pad points, e.g. the ROS velodyne driver's 22-byte points), `row_step`
may pad each row of an organised (`height > 1`) cloud, `is_bigendian` selects the byte order, and `count > 1`
gives an `[N, count]` array. Values are returned as stored: NaN holes of organised clouds stay in (the caller
filters and counts them). Works on rosbags message objects (ROS1 or ROS2 types) and on any object with the
same attributes.

Encoding packs a dict of arrays into a message, one field per key in dict order, with the datatype chosen from
each array's dtype and no alignment padding (like the drivers).
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ftjax.errors import InputError

# sensor_msgs/PointField datatype constants -> numpy base type
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8), UINT8: np.dtype(np.uint8), INT16: np.dtype(np.int16), UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32), UINT32: np.dtype(np.uint32), FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
_DTYPE_TO_DATATYPE = {v: k for k, v in DATATYPES.items()}


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) -> integer ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def cloud_size(msg: Any) -> int:
    """Number of points (height * width) of a PointCloud2 message."""
    return int(msg.height) * int(msg.width)


def field_table(msg: Any) -> list[tuple[str, int, int, int]]:
    """[(name, offset, datatype, count)] of a PointCloud2 message."""
    return [(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]


def _structured_dtype(msg: Any, where: str) -> np.dtype:
    order = ">" if bool(msg.is_bigendian) else "<"
    step = int(msg.point_step)
    names, formats, offsets = [], [], []
    for name, off, dt, count in field_table(msg):
        if not name or name in names:  # unnamed padding fields, or a repeated name: keep the first
            continue
        if dt not in DATATYPES:
            raise InputError(f"{where}: field '{name}' has unknown PointField datatype {dt} "
                             f"(valid: 1..8 = INT8..FLOAT64); the message is corrupted or not a PointCloud2")
        base = DATATYPES[dt].newbyteorder(order)
        count = max(count, 1)
        if off < 0 or off + base.itemsize * count > step:
            raise InputError(f"{where}: field '{name}' (offset {off}, {count} x {base.itemsize} bytes) does not fit "
                             f"in point_step {step}; the field table is corrupted")
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(off)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})


def decode_pointcloud2(msg: Any, fields: list[str] | None = None, where: str = "PointCloud2",
                       keep_shape: bool = False) -> dict[str, np.ndarray]:
    """Decode a PointCloud2 into one array per field.

    msg: a sensor_msgs/PointCloud2 (attributes height, width, fields, is_bigendian, point_step, row_step, data).
    fields: names to decode (default: all named fields); a missing name raises InputError.
    where: what to call the message in errors (e.g. "bag.bag /points message 3").
    keep_shape: return [height, width(, count)] arrays instead of flat [N(, count)] (N = height * width,
    row-major, the order of the bytes).
    Returns {name: [N] or [N, count]} arrays in the field's native dtype (native byte order, contiguous).
    """
    h, w, step = int(msg.height), int(msg.width), int(msg.point_step)
    n = h * w
    dt = _structured_dtype(msg, where)
    want = list(dt.names) if fields is None else list(fields)
    missing = [f for f in want if f not in dt.names]
    if missing:
        raise InputError(f"{where}: no field(s) {missing}; the cloud has {list(dt.names)}")
    data = np.frombuffer(msg.data, np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data.view(np.uint8)
    data = data.reshape(-1)
    if n == 0:
        rows = np.zeros((h, w), dt)
    else:
        if step <= 0:
            raise InputError(f"{where}: point_step is {step}; a non-empty cloud needs point_step > 0")
        row_step = int(msg.row_step)
        if row_step == 0 and h == 1:  # some writers leave row_step unset for unorganised clouds
            row_step = w * step
        if row_step < w * step:
            raise InputError(f"{where}: row_step {row_step} < width {w} x point_step {step}; corrupted header")
        need = row_step * (h - 1) + w * step
        if data.size < need:
            raise InputError(f"{where}: {data.size} data bytes, but height {h} x row_step {row_step} needs {need}; "
                             f"the message is truncated")
        # a strided view: rows start every row_step bytes (trailing row padding is skipped), points every
        # point_step bytes; no copy until a field is taken out
        rows = np.ndarray((h, w), dt, buffer=data, strides=(row_step, step))
    out: dict[str, np.ndarray] = {}
    for name in want:
        a = rows[name]
        a = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("="), copy=False))
        if not keep_shape:
            a = a.reshape((n,) + a.shape[2:])
        out[name] = a
    return out


def _datatype_of(name: str, a: np.ndarray) -> tuple[np.ndarray, int]:
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    base = a.dtype.newbyteorder("=")
    if base not in _DTYPE_TO_DATATYPE:
        raise InputError(f"encode_pointcloud2: field '{name}' has dtype {a.dtype}, which PointCloud2 cannot hold "
                         f"(use int8/uint8/int16/uint16/int32/uint32/float32/float64; e.g. cast int64 ring to "
                         f"uint16 and absolute times to float64)")
    return a, _DTYPE_TO_DATATYPE[base]


def encode_pointcloud2(fields: Mapping[str, np.ndarray], header: Any, typestore: Any = None,
                       is_bigendian: bool = False) -> Any:
    """Pack arrays into a PointCloud2 message (unorganised: height 1, width N, no padding, is_dense=False).

    fields: {name: [N] or [N, count] array}, in the order they are laid out; dtypes pick the datatypes
    (float32 x y z intensity, uint16 ring, float32/float64 time, uint8 flags, ...). A key "xyz" with a
    [N, 3] array is split into float32 x, y, z.
    header: a std_msgs/Header of `typestore`, or a (stamp_ns, frame_id) tuple.
    typestore: the rosbags typestore whose message classes to build (default: ROS2 Humble; pass
    ROS1 Noetic's for ROS1 bags, whose Header has `seq`).
    Returns a sensor_msgs/msg/PointCloud2 instance of that typestore.
    """
    from rosbags.typesys import Stores, get_typestore

    ts = typestore if typestore is not None else get_typestore(Stores.ROS2_HUMBLE)
    cols: list[tuple[str, np.ndarray]] = []
    for name, a in fields.items():
        a = np.asarray(a)
        if name == "xyz":
            a = a.reshape(-1, 3).astype(np.float32)
            cols += [("x", a[:, 0]), ("y", a[:, 1]), ("z", a[:, 2])]
        else:
            cols.append((name, a))
    n = len(cols[0][1]) if cols else 0
    order = ">" if is_bigendian else "<"
    names, formats, offsets, table = [], [], [], []
    off = 0
    arrays = []
    for name, a in cols:
        if len(a) != n:
            raise InputError(f"encode_pointcloud2: field '{name}' has {len(a)} points, '{cols[0][0]}' has {n}")
        a, dtc = _datatype_of(name, a)
        count = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
        base = a.dtype.newbyteorder(order)
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(off)
        table.append((name, off, dtc, count))
        arrays.append(a.reshape(n) if count == 1 else a.reshape(n, count))
        off += base.itemsize * count
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
    rec = np.zeros(n, dt)
    for name, a in zip(names, arrays):
        rec[name] = a
    data = rec.view(np.uint8).reshape(-1).copy() if n else np.zeros(0, np.uint8)

    PointField = ts.types["sensor_msgs/msg/PointField"]
    PointCloud2 = ts.types["sensor_msgs/msg/PointCloud2"]
    if isinstance(header, tuple):
        header = make_header(ts, *header)
    return PointCloud2(header=header, height=1, width=n,
                       fields=[PointField(name=nm, offset=o, datatype=d, count=c) for nm, o, d, c in table],
                       is_bigendian=bool(is_bigendian), point_step=off, row_step=off * n, data=data,
                       is_dense=False)


def make_header(typestore: Any, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    """std_msgs/Header of `typestore` (ROS1 types carry `seq`)."""
    Time = typestore.types["builtin_interfaces/msg/Time"]
    Header = typestore.types["std_msgs/msg/Header"]
    stamp_ns = int(stamp_ns)
    stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    if "seq" in Header.__dataclass_fields__:
        return Header(seq=int(seq), stamp=stamp, frame_id=str(frame_id))
    return Header(stamp=stamp, frame_id=str(frame_id))
