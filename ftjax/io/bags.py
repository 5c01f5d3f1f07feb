"""ROS bags through `rosbags`: open (ROS1 .bag, ROS2 folders with sqlite3 or mcap storage), write, summarise.

Reading goes through `rosbags.highlevel.AnyReader`, which hands out ROS2-style message classes for both ROS1
and ROS2 bags (`sensor_msgs/msg/PointCloud2`, ...), so the rest of ftjax sees one set of types. Writing uses the
ROS1 Noetic typestore for `.bag` files and ROS2 Humble's for ROS2 folders.

Every failure to open or read a bag (missing path, not a bag, truncated or corrupted file, a message that does not
deserialise) is an `InputError` naming the bag, and the topic where one is involved.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from ftjax.errors import InputError
from ftjax.io.pointcloud2 import encode_pointcloud2, make_header

#: message types ftjax reads
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
INT8 = "std_msgs/msg/Int8"

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")


def _ros2_dir(path: Path) -> Path | None:
    """The ROS2 bag folder for `path` (the folder itself, or the folder of its .db3/.mcap/metadata.yaml)."""
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return path
    if path.is_file() and path.suffix in (".db3", ".mcap", ".yaml") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return None


def is_bag(path: str | Path) -> bool:
    """True for a ROS1 .bag file (by its `#ROSBAG V2.0` magic) or a ROS2 bag folder (metadata.yaml).

    Only looks at the magic bytes / the folder layout; a corrupted bag with the right magic still says True
    (opening it then raises InputError).
    """
    p = Path(path)
    if _ros2_dir(p) is not None:
        return True
    if p.is_file():
        try:
            with open(p, "rb") as f:
                return f.read(13) == b"#ROSBAG V2.0\n"
        except OSError:
            return False
    return False


def bag_format(path: str | Path) -> str:
    """'ros1', 'ros2-sqlite3' or 'ros2-mcap' of an existing bag (InputError when `path` is not a bag)."""
    p = Path(path)
    d = _ros2_dir(p)
    if d is not None:
        text = (d / "metadata.yaml").read_text(errors="replace")
        return "ros2-mcap" if "storage_identifier: mcap" in text else "ros2-sqlite3"
    if is_bag(p):
        return "ros1"
    raise InputError(f"{p}: not a ROS bag (expected a ROS1 .bag file or a ROS2 bag folder with metadata.yaml)")


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its message type and message count."""

    topic: str
    msgtype: str
    count: int


class Bag:
    """An open bag (ROS1 or ROS2). Use as a context manager, or call close().

    .path: the bag; .topics: {topic: TopicInfo}; .start_ns/.end_ns: first/last message log time, ns;
    .messages(topics) yields (topic, msgtype, log_time_ns, message) in log-time order.
    """

    def __init__(self, path: str | Path):
        from rosbags.highlevel import AnyReader

        p = Path(path)
        self.path = p
        if not p.exists():
            raise InputError(f"{p}: no such bag (file or ROS2 folder)")
        d = _ros2_dir(p)
        if d is None and not is_bag(p):
            raise InputError(f"{p}: not a ROS bag (a ROS1 .bag starts with '#ROSBAG V2.0'; a ROS2 bag is a folder "
                             f"with metadata.yaml and .db3 or .mcap storage)")
        self._open_path = d if d is not None else p
        try:
            self._reader = AnyReader([self._open_path])
            self._reader.open()
        except Exception as e:  # rosbags raises its own errors for truncated/corrupted files
            raise InputError(f"{p}: cannot open the bag, it is truncated or corrupted "
                             f"({type(e).__name__}: {e})") from None
        topics: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            old = topics.get(c.topic)
            topics[c.topic] = TopicInfo(c.topic, c.msgtype, (old.count if old else 0) + int(c.msgcount))
        self.topics = topics

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time) if self.message_count else 0

    @property
    def end_ns(self) -> int:
        # rosbags' end_time is one past the last message
        return int(self._reader.end_time) - 1 if self.message_count else 0

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def topics_of_type(self, msgtype: str) -> list[str]:
        return sorted(t.topic for t in self.topics.values() if t.msgtype == msgtype)

    def messages(self, topics: Sequence[str] | None = None, deserialize: bool = True
                 ) -> Iterator[tuple[str, str, int, Any]]:
        """Yield (topic, msgtype, log_time_ns, msg) for the given topics (all when None), in log-time order.

        With deserialize=False, msg is the raw serialized bytes.
        """
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        it = self._reader.messages(connections=conns)
        idx = 0
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as e:
                names = sorted(set(c.topic for c in conns))
                raise InputError(f"{self.path}: reading message {idx} of topic(s) {names} failed; the bag is "
                                 f"truncated or corrupted ({type(e).__name__}: {e})") from None
            idx += 1
            if not deserialize:
                yield conn.topic, conn.msgtype, int(t), raw
                continue
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                raise InputError(f"{self.path}: topic {conn.topic} ({conn.msgtype}): message at {t} ns does not "
                                 f"deserialise; the bag is corrupted ({type(e).__name__}: {e})") from None
            yield conn.topic, conn.msgtype, int(t), msg

    def close(self) -> None:
        r = getattr(self, "_reader", None)
        if r is not None:
            try:
                r.close()
            finally:
                self._reader = None

    def __enter__(self) -> "Bag":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_bag(path: str | Path) -> Bag:
    """Open a ROS1 .bag file or ROS2 bag folder (sqlite3 or mcap; a path to its .db3/.mcap also works)."""
    return Bag(path)


class BagWriter:
    """Write PointCloud2, Odometry, TF and Int8 messages to a new bag.

        with BagWriter("out.bag", fmt="ros1") as w:        # or "ros2-sqlite3" / "ros2-mcap" (a folder)
            w.write_pointcloud2("/points", stamp_ns, "lidar", {"x": x, "y": y, "z": z, "intensity": i})
            w.write_odometry("/odom", stamp_ns, "odom", "base_link", position, quat_xyzw)
            w.write_tf(stamp_ns, [("base_link", "lidar", position, quat_xyzw)], static=True)
            w.write_int8("/collision", stamp_ns, 1)

    Messages are logged at `stamp_ns` unless a `log_ns` is given. The path must not exist (overwrite=True removes
    it first). If the `with` block raises, the partial bag is deleted so that no half-written bag is left.
    Times: integer ns since the epoch (or since the simulation start).
    """

    def __init__(self, path: str | Path, fmt: str = "ros1", overwrite: bool = False, ros2_version: int = 8):
        from rosbags.typesys import Stores, get_typestore

        if fmt not in FORMATS:
            raise InputError(f"BagWriter: unknown format {fmt!r}; use one of {FORMATS}")
        self.path = Path(path)
        self.fmt = fmt
        if self.path.exists() or self.path.is_symlink():
            if not overwrite:
                raise InputError(f"{self.path}: already exists; remove it or pass overwrite=True")
            _remove(self.path)
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self.typestore = _ros1_typestore()
            self._writer = Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.typestore = get_typestore(Stores.ROS2_HUMBLE)
            plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self.path, version=ros2_version, storage_plugin=plugin)
        try:
            self._writer.open()
        except Exception as e:
            raise InputError(f"{self.path}: cannot create the bag ({type(e).__name__}: {e})") from None
        self._conns: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    # -- plumbing ---------------------------------------------------------------------------------------------
    def _conn(self, topic: str, msgtype: str, latching: bool = False):
        c = self._conns.get(topic)
        if c is None:
            if self.fmt == "ros1":
                c = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                                latching=1 if latching else None)
            else:
                kw = {}
                if latching:
                    kw["offered_qos_profiles"] = _transient_local_qos()
                c = self._writer.add_connection(topic, msgtype, typestore=self.typestore, **kw)
            self._conns[topic] = c
        elif c.msgtype != msgtype:
            raise InputError(f"{self.path}: topic {topic} already holds {c.msgtype}, cannot also write {msgtype}")
        return c

    def _header(self, topic: str, stamp_ns: int, frame_id: str):
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return make_header(self.typestore, stamp_ns, frame_id, seq=seq)

    def _write(self, topic: str, msgtype: str, msg: Any, log_ns: int, latching: bool = False) -> None:
        conn = self._conn(topic, msgtype, latching)
        if self.fmt == "ros1":
            raw = self.typestore.serialize_ros1(msg, msgtype)
        else:
            raw = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(log_ns), raw)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _pose(self, position, quat_xyzw):
        ts = self.typestore.types
        p = np.asarray(position, np.float64).reshape(3)
        q = np.asarray(quat_xyzw, np.float64).reshape(4)
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise InputError(f"{self.path}: pose has NaN/Inf values (position {p}, quaternion {q})")
        return p, q, ts

    # -- messages ---------------------------------------------------------------------------------------------
    def write_pointcloud2(self, topic: str, stamp_ns: int, frame_id: str, fields: Mapping[str, np.ndarray],
                          log_ns: int | None = None) -> None:
        """One cloud: fields {name: [N] or [N, count]} (dtypes choose the PointField datatypes; see
        `encode_pointcloud2`), header stamp `stamp_ns` (int ns) and frame `frame_id`."""
        msg = encode_pointcloud2(fields, self._header(topic, stamp_ns, frame_id), typestore=self.typestore)
        self._write(topic, POINTCLOUD2, msg, stamp_ns if log_ns is None else log_ns)

    def write_odometry(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str, position, quat_xyzw,
                       log_ns: int | None = None) -> None:
        """nav_msgs/Odometry: pose of `child_frame_id` in `frame_id`; position [3] m, quat_xyzw [4] (zero twist
        and covariances)."""
        p, q, ts = self._pose(position, quat_xyzw)
        g = ts
        pose = g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        zero3 = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = g[ODOMETRY](
            header=self._header(topic, stamp_ns, frame_id), child_frame_id=str(child_frame_id),
            pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36, np.float64)),
            twist=g["geometry_msgs/msg/TwistWithCovariance"](
                twist=g["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36, np.float64)))
        self._write(topic, ODOMETRY, msg, stamp_ns if log_ns is None else log_ns)

    def write_tf(self, stamp_ns: int, transforms: Sequence[tuple[str, str, Any, Any]], static: bool = False,
                 log_ns: int | None = None) -> None:
        """One tf2_msgs/TFMessage on /tf (or latched /tf_static): transforms [(parent, child, position [3] m,
        quat_xyzw [4])], each the pose of `child` in `parent`, all stamped `stamp_ns`."""
        topic = "/tf_static" if static else "/tf"
        g = self.typestore.types
        items = []
        for parent, child, position, quat in transforms:
            p, q, _ = self._pose(position, quat)
            tr = g["geometry_msgs/msg/Transform"](
                translation=g["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
            # TF messages carry seq 0 in every transform header (tf2 does not number them)
            items.append(g["geometry_msgs/msg/TransformStamped"](
                header=make_header(self.typestore, stamp_ns, parent), child_frame_id=str(child), transform=tr))
        self._write(topic, TFMESSAGE, g[TFMESSAGE](transforms=items), stamp_ns if log_ns is None else log_ns,
                    latching=static)

    def write_int8(self, topic: str, stamp_ns: int, value: int, log_ns: int | None = None) -> None:
        """std_msgs/Int8 (e.g. the simulator's collision state), logged at `stamp_ns` (it has no header)."""
        v = int(value)
        if not -128 <= v <= 127:
            raise InputError(f"{self.path}: {topic}: Int8 value {v} is out of range -128..127")
        self._write(topic, INT8, self.typestore.types[INT8](data=v), stamp_ns if log_ns is None else log_ns)

    # -- lifetime ---------------------------------------------------------------------------------------------
    def close(self) -> None:
        w = getattr(self, "_writer", None)
        if w is not None:
            self._writer = None
            w.close()

    def abort(self) -> None:
        """Close and delete the partial bag."""
        try:
            self.close()
        except Exception:
            pass
        _remove(self.path)

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()


def _ros1_typestore():
    """ROS1 Noetic's types plus tf2_msgs/TFMessage (the store ships geometry_msgs but not tf2_msgs)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    if TFMESSAGE not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", TFMESSAGE))
    return ts


def _transient_local_qos():
    """The QoS that ROS2 tools expect on /tf_static (transient local, keep last 1)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(sec=2147483647, nsec=4294967295)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL, deadline=inf, lifespan=inf,
                liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=inf,
                avoid_ros_namespace_conventions=False)]


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink()


def bag_info(path: str | Path, topic: str | None = None, odom_topic: str | None = None) -> dict:
    """Summary of a bag (JSON-able): format, duration, start/end, every topic with type and count, the
    PointCloud2 topics with their fields and frame, and what ftjax would use (`ftjax.io.bag_source.BagSource`
    with the given topic choices), or why it cannot decide (e.g. several cloud topics: the candidates).

    Keys: bag, format, start_ns, end_ns, duration_s, message_count, topics [{topic, type, count}],
    clouds {topic: {frame_id, fields, points (first non-empty cloud), point_step, height, width}},
    would_use {topic, poses, dual, time_field, time_mode, exclude_origin} or {error, candidates}.
    """
    from ftjax.io.bag_source import BagSource, first_cloud
    from ftjax.io.pointcloud2 import cloud_size, field_table

    with open_bag(path) as bag:
        start, end = bag.start_ns, bag.end_ns
        info = {
            "bag": str(bag.path), "format": bag_format(bag.path), "start_ns": start, "end_ns": end,
            "duration_s": (end - start) * 1e-9,
            "message_count": bag.message_count,
            "topics": [{"topic": t.topic, "type": t.msgtype, "count": t.count}
                       for t in sorted(bag.topics.values(), key=lambda t: t.topic)],
            "clouds": {},
        }
        for t in bag.topics_of_type(POINTCLOUD2):
            _, msg = first_cloud(bag, t)
            if msg is None:
                info["clouds"][t] = {"frame_id": None, "fields": [], "points": 0}
                continue
            info["clouds"][t] = {
                "frame_id": msg.header.frame_id, "points": cloud_size(msg), "height": int(msg.height),
                "width": int(msg.width), "point_step": int(msg.point_step),
                "fields": [f"{n}:{_DT_NAMES.get(d, d)}" + (f"[{c}]" if c > 1 else "")
                           for n, _, d, c in field_table(msg)],
            }
    try:
        src = BagSource(path, topic=topic, odom_topic=odom_topic)
    except Exception as e:  # report why ftjax cannot pick, rather than failing the summary
        if not isinstance(e, InputError):
            raise
        info["would_use"] = {"error": str(e), "candidates": sorted(info["clouds"])}
        if topic is None and len(info["clouds"]) > 1:  # what each candidate would give
            info["would_use"]["per_topic"] = {}
            for t in sorted(info["clouds"]):
                try:
                    info["would_use"]["per_topic"][t] = _plan(BagSource(path, topic=t, odom_topic=odom_topic))
                except InputError as e2:
                    info["would_use"]["per_topic"][t] = {"error": str(e2)}
        return info
    info["would_use"] = _plan(src)
    return info


def _plan(src) -> dict:
    d = src.describe()
    return {"topic": d["topic"], "poses": d["poses"], "dual": d["dual"], "time_field": d["time_field"],
            "time_mode": d["time_mode"], "exclude_origin": d["mapper"]["exclude_origin"]}


_DT_NAMES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32", 7: "float32", 8: "float64"}
