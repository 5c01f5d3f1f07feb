"""Poses of the sensor frame in the map frame, from a bag's Odometry topic, its TF tree, or a trajectory file.

Frame conventions (ROS REP 105 words):

* **sensor frame** = the cloud's `header.frame_id`: the points are expressed in it.
* **map frame** = the frame the poses are given in: the Odometry's `header.frame_id`, or with TF the root of the
  tree that holds the sensor frame (e.g. `odom` for `odom -> base_link -> os_sensor`), or a frame you name.
* **extrinsic**: when the Odometry's `child_frame_id` is not the sensor frame (e.g. it tracks `base_link`), the
  transform from that child to the sensor frame comes from TF (/tf_static usually; /tf also works).

A pose is a chain of links from the map frame down to the sensor frame; each link is static (one transform) or
dynamic (a `Trajectory`: linear position + SLERP in `ftjax.io.trajectory`, the only interpolation in ftjax).
A chain of static links only is a constant pose: a static sensor with nothing but /tf_static works, at any time.
Links are composed per point, so every point of a moving, rotating sensor gets the pose at its own time.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ftjax.errors import InputError
from ftjax.io.pointcloud2 import stamp_to_ns
from ftjax.io.rotations import IDENTITY, quat_conjugate, quat_multiply, quat_normalize, quat_rotate
from ftjax.io.trajectory import Trajectory

NS = 1e-9


@dataclass(frozen=True)
class Link:
    """One parent -> child transform: pose of `child` in `parent`.

    Either static (`position` [3] m, `quat` [4] xyzw) or dynamic (`trajectory`). `inverse` walks the link upward
    (child -> parent), which a path between two frames in different branches of the tree needs.
    """

    parent: str
    child: str
    position: np.ndarray | None = None
    quat: np.ndarray | None = None
    trajectory: Trajectory | None = None
    inverse: bool = False

    @property
    def static(self) -> bool:
        return self.trajectory is None

    def at(self, t: np.ndarray, extrapolate: float) -> tuple[np.ndarray, np.ndarray]:
        """(positions [N, 3] or [3], quats [N, 4] or [4]) of this link at times t [N] s."""
        if self.trajectory is None:
            p, q = self.position, self.quat
        else:
            p, q = self.trajectory.interpolate(t, source=f"TF/pose {self.parent} -> {self.child}",
                                               extrapolate=extrapolate)
        if self.inverse:
            qi = quat_conjugate(q)
            return -quat_rotate(qi, p), qi
        return p, q


@dataclass(frozen=True)
class SensorPoses:
    """Pose of `sensor_frame` in `map_frame` as a function of time: a chain of links, composed left to right.

    source: where the poses come from (e.g. "odometry /odom", "tf", "trajectory file path"), for messages.
    t_ref_ns: the time origin, ns: every time this object takes or returns is in seconds since it. Bags stamp in
    ns since the epoch, where a float64 second count has only ~0.2 us resolution; seconds since a recent origin
    keep interpolation weights exact to far below that.
    """

    map_frame: str
    sensor_frame: str
    links: tuple[Link, ...]
    source: str = "poses"
    notes: tuple[str, ...] = field(default=())
    t_ref_ns: int = 0

    @property
    def static(self) -> bool:
        return all(lk.static for lk in self.links)

    @property
    def span(self) -> tuple[float, float]:
        """(first, last) time in s where every dynamic link has poses; (-inf, inf) for a static chain."""
        t0, t1 = -np.inf, np.inf
        for lk in self.links:
            if lk.trajectory is not None:
                a, b = lk.trajectory.span
                t0, t1 = max(t0, a), min(t1, b)
        return float(t0), float(t1)

    def in_span(self, t: np.ndarray, extrapolate: float = 0.0) -> np.ndarray:
        """t: [N] s -> [N] bool, inside the span widened by `extrapolate` s at each end."""
        t = np.asarray(t, np.float64)
        ok = np.ones(t.shape, bool)
        for lk in self.links:
            if lk.trajectory is not None:
                ok &= lk.trajectory.in_span(t, extrapolate)
        return ok

    def interpolate(self, t: np.ndarray, extrapolate: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Sensor poses at times t [N] float64 s -> (positions [N, 3] m, quats [N, 4] xyzw), map frame.

        Raises InputError for times outside the span (more than `extrapolate` s beyond it).
        """
        t = np.asarray(t, np.float64).reshape(-1)
        n = len(t)
        pos = np.zeros((n, 3))
        quat = np.tile(IDENTITY, (n, 1))
        for lk in self.links:
            p, q = lk.at(t, extrapolate)
            pos = pos + quat_rotate(quat, np.broadcast_to(p, (n, 3)))
            quat = quat_normalize(quat_multiply(quat, np.broadcast_to(q, (n, 4))))
        return pos, quat

    def describe(self) -> dict:
        t0, t1 = self.span
        ref = self.t_ref_ns * 1e-9
        return {"source": self.source, "map_frame": self.map_frame, "sensor_frame": self.sensor_frame,
                "static": self.static, "span_s": None if self.static else [ref + t0, ref + t1],
                "chain": [f"{lk.child} -> {lk.parent}" if lk.inverse else f"{lk.parent} -> {lk.child}"
                          for lk in self.links],
                "notes": list(self.notes)}


def _vec(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], np.float64)


def _quat(q) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], np.float64)


def _trajectory(times_ns: Sequence[int], pos: Sequence[np.ndarray], quat: Sequence[np.ndarray], source: str,
                t_ref_ns: int = 0) -> Trajectory:
    """A Trajectory from possibly unsorted, possibly repeated stamps (a repeated stamp keeps its last pose)."""
    t = np.asarray(times_ns, np.int64)
    p = np.asarray(pos, np.float64).reshape(-1, 3)
    q = np.asarray(quat, np.float64).reshape(-1, 4)
    order = np.argsort(t, kind="stable")
    t, p, q = t[order], p[order], q[order]
    keep = np.ones(len(t), bool)
    keep[:-1] = t[1:] != t[:-1]
    t, p, q = t[keep], p[keep], q[keep]
    if len(t) < 2:
        raise InputError(f"{source}: only {len(t)} distinct pose time(s); interpolating the sensor pose needs at "
                         f"least 2 (or a static transform on /tf_static)")
    norm = np.linalg.norm(q, axis=1)
    if (norm == 0).any():
        raise InputError(f"{source}: pose at {t[int(np.argmax(norm == 0))]} ns has a zero quaternion")
    return Trajectory((t - t_ref_ns) * NS, p, quat_normalize(q), source=source)


# -- TF ---------------------------------------------------------------------------------------------------------

@dataclass
class TfTree:
    """Transforms from a bag's TF topics: static edges (one transform) and dynamic edges (time series).

    static:  {(parent, child): (position [3], quat [4])}
    dynamic: {(parent, child): Trajectory}
    parent_of: {child: parent}; TF is a tree, so every frame has at most one parent.
    """

    static: dict
    dynamic: dict
    parent_of: dict
    source: str = "tf"
    t_ref_ns: int = 0

    @property
    def frames(self) -> set[str]:
        return set(self.parent_of) | set(self.parent_of.values())

    def ancestors(self, frame: str) -> list[str]:
        """[frame, parent, grandparent, ..., root]."""
        out = [frame]
        while out[-1] in self.parent_of:
            nxt = self.parent_of[out[-1]]
            if nxt in out:
                raise InputError(f"{self.source}: TF frames form a loop through {nxt!r}: {out + [nxt]}")
            out.append(nxt)
        return out

    def root(self, frame: str) -> str:
        return self.ancestors(frame)[-1]

    def _link(self, parent: str, child: str, inverse: bool) -> Link:
        if (parent, child) in self.dynamic:
            return Link(parent, child, trajectory=self.dynamic[(parent, child)], inverse=inverse)
        p, q = self.static[(parent, child)]
        return Link(parent, child, position=p, quat=q, inverse=inverse)

    def chain(self, target: str, frame: str) -> tuple[Link, ...]:
        """Links giving the pose of `frame` in `target` (through their common ancestor)."""
        known = self.frames
        for f, what in ((target, "target"), (frame, "source")):
            if f not in known:
                raise InputError(f"{self.source}: frame {f!r} ({what}) is not in the TF tree; known frames: "
                                 f"{sorted(known)}")
        up_f = self.ancestors(frame)
        up_t = self.ancestors(target)
        common = next((a for a in up_f if a in up_t), None)
        if common is None:
            raise InputError(f"{self.source}: frames {target!r} and {frame!r} are not connected in TF "
                             f"(roots {up_t[-1]!r} and {up_f[-1]!r}); publish the missing transform")
        # target -> common walks up (inverted links), common -> frame walks down
        links = [self._link(self.parent_of[c], c, True) for c in up_t[: up_t.index(common)]]
        down = up_f[: up_f.index(common)][::-1]
        links += [self._link(self.parent_of[c], c, False) for c in down]
        return tuple(links)


def _is_static_topic(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


def read_tf(bag: Any, topics: Sequence[str] | None = None, t_ref_ns: int = 0) -> TfTree:
    """Collect the TF tree of an open `ftjax.io.bags.Bag` from its tf2_msgs/TFMessage topics.

    topics: TF topics to read (default: every TFMessage topic; those ending in `tf_static` are static).
    Dynamic edges become Trajectories keyed by the transforms' header stamps (s since `t_ref_ns`).
    """
    from ftjax.io.bags import TFMESSAGE

    if topics is None:
        topics = bag.topics_of_type(TFMESSAGE)
    src = f"{bag.path}: TF ({', '.join(topics) or 'no TF topics'})"
    static: dict = {}
    series: dict = {}
    parent_of: dict = {}
    for topic, _, _, msg in bag.messages(list(topics)):
        is_static = _is_static_topic(topic)
        for tr in msg.transforms:
            parent = tr.header.frame_id.lstrip("/")
            child = tr.child_frame_id.lstrip("/")
            if not parent or not child:
                raise InputError(f"{bag.path}: {topic}: a transform has an empty frame id "
                                 f"(parent {parent!r}, child {child!r})")
            if parent_of.get(child, parent) != parent:
                raise InputError(f"{bag.path}: {topic}: frame {child!r} has two parents in TF "
                                 f"({parent_of[child]!r} and {parent!r}); TF must be a tree")
            parent_of[child] = parent
            p, q = _vec(tr.transform.translation), _quat(tr.transform.rotation)
            if not (np.isfinite(p).all() and np.isfinite(q).all()) or np.linalg.norm(q) == 0:
                raise InputError(f"{bag.path}: {topic}: transform {parent} -> {child} at "
                                 f"{stamp_to_ns(tr.header.stamp)} ns has NaN/Inf or a zero quaternion")
            if is_static:
                static[(parent, child)] = (p, quat_normalize(q))
            else:
                s = series.setdefault((parent, child), ([], [], []))
                s[0].append(stamp_to_ns(tr.header.stamp))
                s[1].append(p)
                s[2].append(q)
    both = set(static) & set(series)
    if both:
        raise InputError(f"{bag.path}: transform(s) {sorted(both)} are on both /tf and /tf_static; "
                         f"a frame must be either static or dynamic")
    dynamic = {k: _trajectory(*v, source=f"{bag.path}: /tf {k[0]} -> {k[1]}", t_ref_ns=t_ref_ns)
               for k, v in series.items()}
    return TfTree(static, dynamic, parent_of, source=src, t_ref_ns=t_ref_ns)


def poses_from_tf(bag: Any, sensor_frame: str, map_frame: str | None = None, tf: TfTree | None = None,
                  t_ref_ns: int = 0) -> SensorPoses:
    """Sensor poses from TF: the chain from `map_frame` (default: the root of the sensor's tree) to the sensor.
    Times in s since `t_ref_ns` (that of `tf` when given)."""
    tf = read_tf(bag, t_ref_ns=t_ref_ns) if tf is None else tf
    if not tf.parent_of:
        raise InputError(f"{bag.path}: no TF transforms (topics /tf, /tf_static); give the poses another way "
                         f"(an Odometry topic or a trajectory file)")
    sensor_frame = sensor_frame.lstrip("/")
    if sensor_frame not in tf.frames:
        raise InputError(f"{bag.path}: the cloud's frame {sensor_frame!r} is not in the TF tree (frames: "
                         f"{sorted(tf.frames)}); publish its transform or use an Odometry topic / trajectory file")
    target = tf.root(sensor_frame) if map_frame is None else map_frame.lstrip("/")
    links = tf.chain(target, sensor_frame)
    return SensorPoses(target, sensor_frame, links, source="tf", t_ref_ns=tf.t_ref_ns)


def poses_from_odometry(bag: Any, topic: str, sensor_frame: str, tf: TfTree | None = None, t_ref_ns: int = 0
                        ) -> SensorPoses:
    """Sensor poses from nav_msgs/Odometry on `topic` (pose of child_frame_id in header.frame_id, at the header
    stamps), followed by the TF extrinsic child_frame_id -> sensor_frame when they differ. Times in s since
    `t_ref_ns` (a given `tf` must use the same origin)."""
    if tf is not None and tf.t_ref_ns != t_ref_ns:
        raise ValueError("poses_from_odometry: tf was read with another time origin")
    from ftjax.io.bags import ODOMETRY

    info = bag.topics.get(topic)
    if info is None:
        raise InputError(f"{bag.path}: no topic {topic!r}; Odometry topics in the bag: "
                         f"{bag.topics_of_type(ODOMETRY) or 'none'}")
    if info.msgtype != ODOMETRY:
        raise InputError(f"{bag.path}: topic {topic} has type {info.msgtype}, expected {ODOMETRY}")
    times, pos, quat = [], [], []
    frames, children = set(), set()
    for _, _, _, msg in bag.messages([topic]):
        times.append(stamp_to_ns(msg.header.stamp))
        pos.append(_vec(msg.pose.pose.position))
        quat.append(_quat(msg.pose.pose.orientation))
        frames.add(msg.header.frame_id.lstrip("/"))
        children.add(msg.child_frame_id.lstrip("/"))
    if not times:
        raise InputError(f"{bag.path}: Odometry topic {topic} has no messages")
    if len(frames) > 1 or len(children) > 1:
        raise InputError(f"{bag.path}: {topic}: Odometry frames change within the bag (frame_id {sorted(frames)}, "
                         f"child_frame_id {sorted(children)}); ftjax needs one pair")
    frame, child = frames.pop() or "odom", children.pop()
    p = np.asarray(pos)
    q = np.asarray(quat)
    bad = ~(np.isfinite(p).all(1) & np.isfinite(q).all(1))
    if bad.any():
        raise InputError(f"{bag.path}: {topic}: Odometry message {int(np.argmax(bad))} has a NaN/Inf pose")
    traj = _trajectory(times, p, q, source=f"{bag.path}: Odometry {topic}", t_ref_ns=t_ref_ns)
    links = [Link(frame, child or sensor_frame, trajectory=traj)]
    notes = []
    sensor_frame = sensor_frame.lstrip("/")
    if child and child != sensor_frame:
        tf = read_tf(bag, t_ref_ns=t_ref_ns) if tf is None else tf
        if child not in tf.frames or sensor_frame not in tf.frames:
            raise InputError(f"{bag.path}: {topic} tracks frame {child!r} but the cloud is in {sensor_frame!r}, "
                             f"and TF has no path between them (frames: {sorted(tf.frames) or 'none'}); publish "
                             f"the sensor extrinsic on /tf_static")
        links += list(tf.chain(child, sensor_frame))
        notes.append(f"extrinsic {child} -> {sensor_frame} from TF")
    elif not child:
        notes.append(f"{topic} has an empty child_frame_id: taken as the sensor frame {sensor_frame!r}")
    return SensorPoses(frame, sensor_frame, tuple(links), source=f"odometry {topic}", notes=tuple(notes),
                       t_ref_ns=t_ref_ns)


def poses_from_trajectory(traj: Trajectory, sensor_frame: str = "sensor", map_frame: str = "map",
                          extrinsic: tuple[Sequence[float], Sequence[float]] | None = None, t_ref_ns: int = 0
                          ) -> SensorPoses:
    """Sensor poses from a Trajectory (e.g. `read_trajectory_txt`, times in s): the trajectory is the sensor's
    pose, or the pose of a body frame followed by `extrinsic` = (position [3], quat_xyzw [4]) body -> sensor."""
    if t_ref_ns:
        traj = Trajectory(traj.times - t_ref_ns * NS, traj.positions, traj.quats, source=traj.source)
    links = [Link(map_frame, sensor_frame, trajectory=traj)]
    if extrinsic is not None:
        p = np.asarray(extrinsic[0], np.float64).reshape(3)
        q = quat_normalize(np.asarray(extrinsic[1], np.float64).reshape(4))
        links = [Link(map_frame, "body", trajectory=traj), Link("body", sensor_frame, position=p, quat=q)]
    return SensorPoses(map_frame, sensor_frame, tuple(links), source=f"trajectory {traj.source}",
                       t_ref_ns=t_ref_ns)
