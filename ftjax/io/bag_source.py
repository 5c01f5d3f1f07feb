"""A bag as a stream of world-frame ray batches for the mapper: topic discovery, poses, de-skew, dual returns.

    src = BagSource("drive.bag")                       # picks the cloud topic and the pose source
    for rays in src.ray_batches(max_rays=65536):       # RayBatch, time-ordered, world (map) frame
        m = integrate(m, rays, ...)
    src.describe()                                     # what was chosen and counted, exclude_origin advice

Per cloud (one PointCloud2 message in memory at a time, so memory stays bounded by the largest cloud plus one
batch):

1. **Decode** x y z, intensity (0 when absent), ring, the per-point time and any return field (`pointcloud2`).
2. **Per-point time.** The first field named one of `TIME_FIELDS` (`time`, `t`, `timestamp`, `time_offset`,
   `offset_time`, `time_stamp`, `stamp`). Float fields are seconds, integer fields nanoseconds (Ouster `t`, Livox
   `offset_time`). *Relative or absolute*: a cloud's times are absolute when their median is closer to the
   header stamp than to zero (|median - stamp| < |median|), relative to the header stamp otherwise; `time_mode`
   forces either. Without a time field every point has the header stamp (no de-skew).
3. **Range filter** (counted): non-finite x/y/z or time (NaN holes of organised clouds), range < `min_range`
   (default 1 mm: the (0, 0, 0) "no return" placeholder) or > `max_range`.
4. **Duplicate echoes merged** (counted): points equal in x y z (and ring and time, when present) are one echo;
   the ROS velodyne driver emits both blocks of a dual-return pair, so an echo that is both the strongest and the
   last appears twice.
5. **Return numbers** (`dual`): `"auto"` uses an explicit field when the cloud has one (`secondary`: nonzero =
   secondary; `return_number`/`returnnum`: 0 = primary, or 1-based when a cloud's minimum is 1; `return_type`
   alone: the echoes of a beam ranked by range), else infers them from echoes of one beam: points with equal
   (ring, time) are returns of one pulse, ranked by range (nearest = primary, return 0). `"none"` makes every
   point a primary return. A beam is (ring, time); without a ring or time field only explicit fields work, and
   a secondary's primary is then the previous point of the cloud.
6. **Secondary ray origin** = the previous return of the same beam, i.e. the primary for dual returns (OHM's
   `slamio` convention: the origin of a return with return_number > 0 is the previous sample). A secondary whose
   primary was filtered out becomes a primary (counted as `orphan_secondary`).
7. **Poses** at every point's own time (linear + SLERP through `ftjax.io.trajectory`), so a moving, rotating
   sensor is de-skewed: sample_world = R(t) p + T(t), origin = T(t). Points whose time lies outside the poses
   (more than `extrapolate` s) are dropped and counted (`outside_poses="drop"`) or raise (`"error"`); a
   stream in which no point is covered raises. Times are kept as seconds since the bag's first whole second
   (`t_ref_ns`), not since 1970, where float64 would resolve only ~0.2 us (~10 um of motion for a point 20 m from
   a lidar turning at 10 Hz); `RayBatch.time` is absolute again. Absolute times in a float32 field (which
   resolves ~2 minutes at today's epoch) are refused.
8. **Order**: rays sorted by time, then ring, then return number (primary before its secondary); without a ring
   field, by time only, keeping the cloud's order among equal times.

Frames: the map frame is the poses' frame (Odometry `header.frame_id`, or the root of the TF tree), the sensor
frame is the cloud's `header.frame_id`, and an Odometry child frame other than the sensor frame is joined to it
by the TF extrinsic (`ftjax.io.poses`).

exclude_origin: when return numbers are in use, ohmpop ORs `kRfExcludeOrigin` into every ray (primary ones
included) so the sensor's voxel is never cleared; `describe()["mapper"]["exclude_origin"]` is True exactly then,
and the mapper should apply it to every ray of the stream. "In use" = `dual` resolved to an explicit return field,
or to inference (`"infer"`, or `"auto"` when the first non-empty cloud has two echoes of one beam); a
single-return sensor therefore keeps OHM's default (origin voxel cleared).

A stream that yields no ray at all (every cloud empty, all NaN, or no point covered by the poses) raises one
InputError at its end saying which; nothing has been integrated by then.
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ftjax.errors import InputError
from ftjax.io.bags import ODOMETRY, POINTCLOUD2, TFMESSAGE, open_bag
from ftjax.io.pointcloud2 import cloud_size, decode_pointcloud2, field_table, stamp_to_ns
from ftjax.io.rotations import quat_to_matrix
from ftjax.io.poses import SensorPoses, poses_from_odometry, poses_from_tf, poses_from_trajectory, read_tf
from ftjax.io.trajectory import Trajectory, read_trajectory_txt
from ftjax.mapping.rays import RayBatch

#: per-point time fields, in order of preference
TIME_FIELDS = ("time", "t", "timestamp", "time_offset", "offset_time", "time_stamp", "stamp")
#: explicit return fields, in order of preference
RETURN_FIELDS = ("secondary", "return_number", "returnnum", "return_type")
RING_FIELDS = ("ring", "channel", "laser_id", "line")
INTENSITY_FIELDS = ("intensity", "reflectivity", "i")

DUAL_MODES = ("auto", "none", "infer", "fields")
_COUNTERS = ("clouds", "empty_clouds", "points_in", "nonfinite", "too_near", "too_far", "duplicates_merged",
             "outside_poses", "secondary", "orphan_secondary", "rays")


def _pick(names: Sequence[str], options: Sequence[str]) -> str | None:
    low = {n.lower(): n for n in names}
    return next((low[o] for o in options if o in low), None)


def cloud_candidates(bag) -> list[str]:
    return bag.topics_of_type(POINTCLOUD2)


def choose_cloud_topic(bag, topic: str | None) -> str:
    """The cloud topic to use: `topic` (validated), or the only PointCloud2 topic; otherwise InputError listing
    the candidates."""
    if topic is not None:
        info = bag.topics.get(topic)
        if info is None:
            raise InputError(f"{bag.path}: no topic {topic!r}; PointCloud2 topics in the bag: "
                             f"{cloud_candidates(bag) or 'none'} (all topics: {sorted(bag.topics)})")
        if info.msgtype != POINTCLOUD2:
            raise InputError(f"{bag.path}: topic {topic} has type {info.msgtype}, expected {POINTCLOUD2}; "
                             f"PointCloud2 topics: {cloud_candidates(bag) or 'none'}")
        return topic
    cands = cloud_candidates(bag)
    if not cands:
        raise InputError(f"{bag.path}: no {POINTCLOUD2} topic (topics: "
                         f"{', '.join(f'{t.topic} [{t.msgtype}]' for t in bag.topics.values()) or 'none'})")
    if len(cands) > 1:
        lines = "; ".join(f"{t} ({bag.topics[t].count} msgs)" for t in cands)
        raise InputError(f"{bag.path}: {len(cands)} PointCloud2 topics, choose one with topic=... "
                         f"(CLI: --topic): {lines}")
    return cands[0]


def first_cloud(bag, topic: str, max_look: int = 20):
    """(log_ns, msg) of the first non-empty cloud among the first `max_look` on `topic`, else of the first one;
    (None, None) when the topic has no message."""
    first = (None, None)
    for i, (_, _, t, msg) in enumerate(bag.messages([topic])):
        if first[1] is None:
            first = (t, msg)
        if cloud_size(msg) > 0:
            return t, msg
        if i + 1 >= max_look:
            break
    return first


class BagSource:
    """Rays from a bag's PointCloud2 topic with poses from Odometry, TF or a trajectory file.

    path:        ROS1 .bag or ROS2 bag folder.
    topic:       PointCloud2 topic (default: the only one; several -> InputError listing them).
    odom_topic:  nav_msgs/Odometry topic for the poses.
    tf_frames:   (map_frame, sensor_frame) to take poses from TF; either may be None (root of the sensor's tree /
                 the cloud's frame_id).
    trajectory:  a `Trajectory` or a trajectory text file of the sensor frame (ohmpop format).
    poses:       "auto" (trajectory > odom_topic > tf_frames > the only Odometry topic > TF), "odom", "tf",
                 "trajectory", or "identity" (the cloud frame is the map frame: a fixed sensor without TF).
    dual:        "auto" | "none" | "infer" | "fields" (module docstring, step 5).
    min_range, max_range: m; points outside are dropped and counted.
    time_field:  per-point time field name, "auto" (TIME_FIELDS) or None (header stamp only).
    time_mode:   "auto" | "relative" | "absolute" (step 2).
    extrapolate: s; point times this far outside the poses still get a pose (extrapolated along the end segment).
    outside_poses: "drop" (counted) or "error".
    dedupe:      merge duplicate echoes (step 4).
    progress:    show a tqdm bar over the clouds (stderr).
    """

    def __init__(self, path: str | Path, topic: str | None = None, odom_topic: str | None = None,
                 tf_frames: tuple[str | None, str | None] | None = None,
                 trajectory: Trajectory | str | Path | None = None, dual: str = "auto",
                 min_range: float = 1e-3, max_range: float | None = None, poses: str = "auto",
                 time_field: str | None = "auto", time_mode: str = "auto", extrapolate: float = 0.0,
                 outside_poses: str = "drop", dedupe: bool = True, progress: bool = False):
        if dual not in DUAL_MODES:
            raise InputError(f"BagSource: dual={dual!r}; use one of {DUAL_MODES}")
        if time_mode not in ("auto", "relative", "absolute"):
            raise InputError(f"BagSource: time_mode={time_mode!r}; use auto, relative or absolute")
        if outside_poses not in ("drop", "error"):
            raise InputError(f"BagSource: outside_poses={outside_poses!r}; use drop or error")
        if poses not in ("auto", "odom", "tf", "trajectory", "identity"):
            raise InputError(f"BagSource: poses={poses!r}; use auto, odom, tf, trajectory or identity")
        self.path = Path(path)
        self.min_range = float(min_range)
        self.max_range = None if max_range is None else float(max_range)
        self.time_mode = time_mode
        self.extrapolate = float(extrapolate)
        self.outside_poses = outside_poses
        self.dedupe = bool(dedupe)
        self.progress = bool(progress)
        self.counts = dict.fromkeys(_COUNTERS, 0)
        self._time_modes_seen: set[str] = set()

        with open_bag(self.path) as bag:
            self.bag_format = _format_name(self.path)
            # time origin: the bag's first whole second; times are handled as s since it (see SensorPoses)
            self.t_ref_ns = (bag.start_ns // 1_000_000_000) * 1_000_000_000
            self.topic = choose_cloud_topic(bag, topic)
            self.cloud_count = bag.topics[self.topic].count
            log_ns, msg = first_cloud(bag, self.topic)
            if msg is None:
                raise InputError(f"{self.path}: topic {self.topic} has no messages")
            names = [n for n, *_ in field_table(msg)]
            self.fields = names
            for f in ("x", "y", "z"):
                if f not in names:
                    raise InputError(f"{self.path}: {self.topic}: clouds have no '{f}' field (fields: "
                                     f"{' '.join(names)}); ftjax needs x y z")
            self.sensor_frame = msg.header.frame_id.lstrip("/")
            if tf_frames is not None and tf_frames[1]:
                self.sensor_frame = tf_frames[1].lstrip("/")
            self.intensity_field = _pick(names, INTENSITY_FIELDS)
            self.ring_field = _pick(names, RING_FIELDS)
            if time_field == "auto":
                self.time_field = _pick(names, TIME_FIELDS)
            elif time_field is None:
                self.time_field = None
            else:
                if time_field not in names:
                    raise InputError(f"{self.path}: {self.topic}: no time field {time_field!r} (fields: "
                                     f"{' '.join(names)})")
                self.time_field = time_field
            self.return_field = _pick(names, RETURN_FIELDS) if dual in ("auto", "fields") else None
            if dual == "fields" and self.return_field is None:
                raise InputError(f"{self.path}: {self.topic}: dual='fields' but the clouds have none of "
                                 f"{RETURN_FIELDS} (fields: {' '.join(names)})")
            self.dual = self._resolve_dual(dual, msg)
            self.poses = self._make_poses(bag, poses, odom_topic, tf_frames, trajectory)

    # -- set-up -----------------------------------------------------------------------------------------------
    def _resolve_dual(self, dual: str, msg: Any) -> str:
        """'fields:<name>', 'infer' or 'none'. In auto mode without a return field, inference is on only when the
        first non-empty cloud has echoes sharing (ring, time), so a single-return sensor keeps exclude_origin off."""
        if cloud_size(msg) > 0:
            self._decode(msg, "first cloud")  # detects the time mode for describe()
        if self.return_field is not None:
            return f"fields:{self.return_field}"
        if dual == "none":
            return "none"
        beams = self.ring_field is not None and self.time_field is not None
        if dual == "infer":
            if not beams:
                raise InputError(f"{self.path}: {self.topic}: dual='infer' needs ring and time fields to group "
                                 f"echoes by beam (fields: {' '.join(self.fields)})")
            return "infer"
        if not beams or cloud_size(msg) == 0:
            return "none"
        d = self._decode(msg, "first cloud")
        idx = np.flatnonzero(self._valid(d))
        if self.dedupe and len(idx):
            idx = _dedupe(d, idx)
        if len(idx) == 0 or "ring" not in d:
            return "none"
        ids = _row_ids(np.stack([d["ring"][idx], d["time"][idx].view(np.int64)], axis=1))
        return "infer" if len(np.unique(ids)) < len(ids) else "none"

    def _make_poses(self, bag, poses: str, odom_topic, tf_frames, trajectory) -> SensorPoses:
        if poses == "auto":
            if trajectory is not None:
                poses = "trajectory"
            elif odom_topic is not None:
                poses = "odom"
            elif tf_frames is not None:
                poses = "tf"
            else:
                odoms = bag.topics_of_type(ODOMETRY)
                if len(odoms) > 1:
                    raise InputError(f"{bag.path}: {len(odoms)} Odometry topics {odoms}; choose one with "
                                     f"odom_topic=... (CLI: --odom-topic), or use TF")
                if odoms:
                    poses, odom_topic = "odom", odoms[0]
                elif bag.topics_of_type(TFMESSAGE):
                    poses = "tf"
                else:
                    raise InputError(
                        f"{bag.path}: no poses: no {ODOMETRY} topic and no TF (/tf, /tf_static). Give a trajectory "
                        f"file (trajectory=..., CLI --trajectory), or poses='identity' for a fixed sensor whose "
                        f"frame is the map frame")
        if poses == "identity":
            return SensorPoses(self.sensor_frame, self.sensor_frame, (), source="identity", t_ref_ns=self.t_ref_ns)
        if poses == "trajectory":
            if trajectory is None:
                raise InputError("BagSource: poses='trajectory' needs trajectory=<file or Trajectory>")
            traj = trajectory if isinstance(trajectory, Trajectory) else read_trajectory_txt(trajectory)
            return poses_from_trajectory(traj, sensor_frame=self.sensor_frame, map_frame="map",
                                         t_ref_ns=self.t_ref_ns)
        if poses == "odom":
            if odom_topic is None:
                odoms = bag.topics_of_type(ODOMETRY)
                if len(odoms) != 1:
                    raise InputError(f"{bag.path}: poses='odom' but the bag has {len(odoms)} Odometry topics "
                                     f"{odoms}; name one with odom_topic=...")
                odom_topic = odoms[0]
            tf = read_tf(bag, t_ref_ns=self.t_ref_ns) if bag.topics_of_type(TFMESSAGE) else None
            if tf is None:
                from ftjax.io.poses import TfTree
                tf = TfTree({}, {}, {}, source=f"{bag.path}: TF (none)", t_ref_ns=self.t_ref_ns)
            return poses_from_odometry(bag, odom_topic, self.sensor_frame, tf=tf, t_ref_ns=self.t_ref_ns)
        map_frame = tf_frames[0] if tf_frames is not None else None
        return poses_from_tf(bag, self.sensor_frame, map_frame=map_frame, t_ref_ns=self.t_ref_ns)

    # -- per cloud --------------------------------------------------------------------------------------------
    def _decode(self, msg: Any, where: str) -> dict[str, np.ndarray]:
        names = [n for n, *_ in field_table(msg)]
        want = ["x", "y", "z"] + [f for f in (self.intensity_field, self.ring_field, self.time_field,
                                              self.return_field) if f is not None and f in names]
        for f in ("x", "y", "z"):
            if f not in names:
                raise InputError(f"{self.path}: {self.topic} {where}: no '{f}' field (fields: {' '.join(names)})")
        d = decode_pointcloud2(msg, fields=want, where=f"{self.path}: {self.topic} {where}")
        xyz = np.stack([d.pop("x"), d.pop("y"), d.pop("z")], axis=1).astype(np.float64)
        n = len(xyz)
        out = {"xyz": xyz}
        out["intensity"] = (d[self.intensity_field].astype(np.float32) if self.intensity_field in d
                            else np.zeros(n, np.float32))
        if self.ring_field in d:
            out["ring"] = d[self.ring_field].astype(np.int64)
        if self.return_field in d:
            out["ret"] = d[self.return_field].astype(np.int64)
        stamp = stamp_to_ns(msg.header.stamp)
        out["time"] = self._point_times(d.get(self.time_field) if self.time_field else None, stamp, n)
        return out

    def _point_times(self, raw: np.ndarray | None, stamp_ns: int, n: int) -> np.ndarray:
        """[N] float64 s since t_ref_ns."""
        stamp = stamp_ns * 1e-9
        local_stamp = (stamp_ns - self.t_ref_ns) * 1e-9
        if raw is None:
            return np.full(n, local_stamp)
        if raw.ndim > 1:
            raw = raw[:, 0]
        t = raw.astype(np.float64) * (1e-9 if np.issubdtype(raw.dtype, np.integer) else 1.0)
        mode = self.time_mode
        if mode == "auto":
            fin = t[np.isfinite(t)]
            med = float(np.median(fin)) if len(fin) else 0.0
            mode = "absolute" if abs(med - stamp) < abs(med) else "relative"
        self._time_modes_seen.add(mode)
        if mode == "absolute":
            fin = t[np.isfinite(t)]
            if raw.dtype.itemsize < 8 and len(fin) and np.spacing(np.float32(np.abs(fin).max())) > 1e-4:
                raise InputError(
                    f"{self.path}: {self.topic}: per-point time field '{self.time_field}' holds absolute times "
                    f"(~{float(np.median(fin)):.0f} s) as {raw.dtype}, which resolves only "
                    f"{float(np.spacing(np.float32(np.abs(fin).max()))):.3g} s there; de-skewing would be wrong. "
                    f"Use relative times or float64, or time_field=None to use the header stamps")
            return t - self.t_ref_ns * 1e-9
        return local_stamp + t

    def _valid(self, d: dict) -> np.ndarray:
        xyz = d["xyz"]
        fin = np.isfinite(xyz).all(axis=1) & np.isfinite(d["time"])
        r = np.linalg.norm(np.where(fin[:, None], xyz, 0.0), axis=1)
        near = fin & (r < self.min_range)
        far = fin & (r > self.max_range) if self.max_range is not None else np.zeros_like(fin)
        d["range"] = r
        d["_nonfinite"], d["_near"], d["_far"] = int((~fin).sum()), int(near.sum()), int(far.sum())
        return fin & ~near & ~far

    def cloud_rays(self, msg: Any, where: str = "cloud") -> RayBatch:
        """World-frame rays of one PointCloud2 message (updates the counters)."""
        c = self.counts
        c["clouds"] += 1
        n = cloud_size(msg)
        c["points_in"] += n
        if n == 0:
            c["empty_clouds"] += 1
            return _empty_batch()
        d = self._decode(msg, where)
        ok = self._valid(d)
        c["nonfinite"] += d["_nonfinite"]
        c["too_near"] += d["_near"]
        c["too_far"] += d["_far"]
        idx = np.flatnonzero(ok)
        if self.dedupe and len(idx):
            idx = _dedupe(d, idx)
            c["duplicates_merged"] += int(ok.sum()) - len(idx)
        if len(idx) == 0:
            return _empty_batch()
        pts = {k: v[idx] for k, v in d.items() if isinstance(v, np.ndarray)}
        # poses first: points outside the pose span are dropped before returns are paired, so a secondary never
        # points at a dropped primary
        inside = self.poses.in_span(pts["time"], self.extrapolate)
        if not inside.all():
            nout = int((~inside).sum())
            if self.outside_poses == "error":
                t0, t1 = self.poses.span
                ref = self.t_ref_ns * 1e-9
                raise InputError(
                    f"{self.path}: {self.topic} {where}: {nout} of {len(inside)} point times "
                    f"[{ref + pts['time'].min():.6f}, {ref + pts['time'].max():.6f}] s lie outside the poses "
                    f"from {self.poses.source} (span {ref + t0:.6f} .. {ref + t1:.6f} s); use poses that cover "
                    f"the scans, extrapolate=..., or outside_poses='drop'")
            c["outside_poses"] += nout
            pts = {k: v[inside] for k, v in pts.items()}
            if not len(pts["time"]):
                return _empty_batch()
        rn, prev = self._returns(pts)
        c["secondary"] += int((rn > 0).sum())
        # one pose per distinct time: a spinning lidar fires several beams at once, so this is far fewer poses
        ut, inv = np.unique(pts["time"], return_inverse=True)
        inv = inv.reshape(-1)
        # canonical order: time, then beam, then return number, so that the rays do not depend on the order in
        # which a driver packs its firing blocks (one int64 key: inv is the time's rank). Without a ring the
        # cloud's own order is kept within a time: a secondary follows its primary there.
        if "ring" in pts:
            ring = pts["ring"] - pts["ring"].min()
            key = (inv * (int(ring.max()) + 1) + ring) * 256 + np.minimum(rn, 255)
        else:
            key = inv
        order = np.argsort(key, kind="stable")
        inv_o = inv[order]
        pos, quat = self.poses.interpolate(ut, extrapolate=self.extrapolate)
        rot = quat_to_matrix(quat)[inv_o]  # [N, 3, 3]
        xyz = pts["xyz"][order]
        origins = pos[inv_o]
        samples = origins + np.einsum("nij,nj->ni", rot, xyz, optimize=False)
        rn_o = rn[order]
        sec = np.flatnonzero(rn_o > 0)
        if len(sec):
            where_now = np.empty(len(order), np.int64)
            where_now[order] = np.arange(len(order))
            origins[sec] = samples[where_now[prev[order[sec]]]]
        c["rays"] += len(order)
        return RayBatch(origins, samples, pts["intensity"][order], np.minimum(rn_o, 255).astype(np.uint8),
                        self.t_ref_ns * 1e-9 + pts["time"][order])

    def _returns(self, pts: dict) -> tuple[np.ndarray, np.ndarray]:
        """(return_number [N] int64, index of the return each secondary starts from [N] int64, -1 for primaries)."""
        n = len(pts["time"])
        rn = np.zeros(n, np.int64)
        prev = np.full(n, -1, np.int64)
        if self.dual == "none":
            return rn, prev
        has_beams = "ring" in pts and self.time_field is not None
        explicit = self.return_field if self.dual.startswith("fields:") else None
        if explicit is not None and explicit != "return_type":
            v = pts["ret"]
            if explicit == "secondary":
                rn = (v != 0).astype(np.int64)
            else:
                rn = v - 1 if (len(v) and v.min() == 1) else v.copy()
                rn = np.maximum(rn, 0)
        if not has_beams:
            if explicit is None or explicit == "return_type":
                return np.zeros(n, np.int64), prev
            # no beam identity: a secondary starts at the previous point of the cloud (OHM's loader)
            sec = np.flatnonzero(rn > 0)
            ok = sec > 0
            prev[sec[ok]] = sec[ok] - 1
            orphan = sec[~ok]
            rn[orphan] = 0
            self.counts["orphan_secondary"] += len(orphan)
            return rn, prev
        ring, tbits = pts["ring"], pts["time"].view(np.int64)
        if explicit is None or explicit == "return_type":
            # rank the echoes of each beam by range: the nearest is the primary
            order = np.lexsort((pts["range"], tbits, ring))
            rs, ts = ring[order], tbits[order]
            start = np.ones(n, bool)
            start[1:] = (rs[1:] != rs[:-1]) | (ts[1:] != ts[:-1])
            grp_start = np.maximum.accumulate(np.where(start, np.arange(n), 0))
            rank = np.arange(n) - grp_start
            rn[order] = rank
            p = np.full(n, -1, np.int64)
            p[1:] = order[:-1]
            prev[order] = np.where(rank > 0, p, -1)
            return rn, prev
        # explicit return numbers: the origin is the previous return (by return number, then range) of the beam
        order = np.lexsort((pts["range"], rn, tbits, ring))
        rs, ts, rns = ring[order], tbits[order], rn[order]
        same = np.zeros(n, bool)
        same[1:] = (rs[1:] == rs[:-1]) & (ts[1:] == ts[:-1])
        p = np.full(n, -1, np.int64)
        p[1:] = order[:-1]
        has_prev = same & (rns > 0)
        prev[order] = np.where(has_prev, p, -1)
        orphan = order[(rns > 0) & ~same]
        rn[orphan] = 0
        self.counts["orphan_secondary"] += len(orphan)
        return rn, prev

    # -- the stream -------------------------------------------------------------------------------------------
    def ray_batches(self, max_rays: int = 65536, progress: bool | None = None) -> Iterator[RayBatch]:
        """Yield RayBatches of at most `max_rays` rays (all full but the last), in bag order, time-sorted within
        each cloud. Counters restart at every call. Raises InputError at the end when nothing was yielded."""
        if max_rays < 1:
            raise InputError(f"BagSource.ray_batches: max_rays={max_rays}, must be >= 1")
        self.counts = dict.fromkeys(_COUNTERS, 0)
        show = self.progress if progress is None else progress
        pending: list[RayBatch] = []
        npend = 0
        bar = None
        if show:
            from tqdm import tqdm
            bar = tqdm(total=self.cloud_count, desc=f"{self.path.name} {self.topic}", unit="cloud", file=sys.stderr)
        try:
            with open_bag(self.path) as bag:
                for i, (_, _, _, msg) in enumerate(bag.messages([self.topic])):
                    rays = self.cloud_rays(msg, where=f"message {i}")
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(rays=self.counts["rays"], refresh=False)
                    if len(rays) == 0:
                        continue
                    pending.append(rays)
                    npend += len(rays)
                    while npend >= max_rays:
                        allr = RayBatch.concatenate(pending)
                        out, rest = allr.slice(0, max_rays), allr.slice(max_rays, len(allr))
                        pending, npend = ([rest] if len(rest) else []), len(rest)
                        yield out
                if npend:
                    out = RayBatch.concatenate(pending)
                    pending, npend = [], 0
                    yield out
        finally:
            if bar is not None:
                bar.close()
        if self.counts["rays"] == 0:
            raise InputError(self._why_empty())
        if self.counts["empty_clouds"]:
            warnings.warn(f"{self.path}: {self.topic}: {self.counts['empty_clouds']} of {self.counts['clouds']} "
                          f"clouds were empty", stacklevel=2)

    def all_rays(self, max_rays: int = 1 << 62) -> RayBatch:
        """Every ray of the bag in one RayBatch (small bags and tests)."""
        return RayBatch.concatenate(list(self.ray_batches(max_rays=max_rays)))

    def _why_empty(self) -> str:
        c = self.counts
        head = f"{self.path}: topic {self.topic}: no usable point in {c['clouds']} cloud(s)"
        if c["clouds"] == 0:
            return f"{head}: the topic has no messages"
        if c["empty_clouds"] == c["clouds"]:
            return f"{head}: every cloud is empty (height x width = 0); check the driver / topic"
        filt = c["nonfinite"] + c["too_near"] + c["too_far"]
        kept = c["points_in"] - filt - c["duplicates_merged"]
        if kept <= 0:
            return (f"{head}: all {c['points_in']} points are NaN/Inf ({c['nonfinite']}), closer than min_range="
                    f"{self.min_range} m ({c['too_near']}) or beyond max_range={self.max_range} ({c['too_far']})")
        t0, t1 = np.asarray(self.poses.span) + self.t_ref_ns * 1e-9
        return (f"{head}: the poses from {self.poses.source} (span {t0:.6f} .. {t1:.6f} s) cover none of the "
                f"{c['outside_poses']} point times; use poses that cover the scans (or extrapolate=...)")

    def describe(self) -> dict:
        """What this source reads and how (JSON-able); the counters are those of the last ray_batches() run."""
        in_use = self.dual != "none"
        return {
            "bag": str(self.path), "format": self.bag_format, "topic": self.topic, "clouds": self.cloud_count,
            "sensor_frame": self.sensor_frame, "fields": self.fields,
            "intensity_field": self.intensity_field, "ring_field": self.ring_field,
            "time_field": self.time_field, "time_mode": (sorted(self._time_modes_seen) or [self.time_mode]),
            "return_field": self.return_field, "dual": self.dual,
            "poses": self.poses.describe(),
            "filters": {"min_range": self.min_range, "max_range": self.max_range, "dedupe": self.dedupe,
                        "extrapolate_s": self.extrapolate, "outside_poses": self.outside_poses},
            "counts": dict(self.counts),
            "mapper": {
                "return_numbers": in_use,
                "exclude_origin": in_use,
                "why": ("return numbers are in use: like ohmpop, set kRfExcludeOrigin on every ray so the sensor "
                        "voxel is never cleared; secondary rays start at their beam's primary return") if in_use
                       else "single returns: rays start at the sensor, exclude_origin off (ohmpop default)",
            },
        }


def _format_name(path: Path) -> str:
    from ftjax.io.bags import bag_format

    return bag_format(path)


def _empty_batch() -> RayBatch:
    return RayBatch(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros(0, np.uint8),
                    np.zeros(0))


def _row_ids(a: np.ndarray) -> np.ndarray:
    """Row ids of a 2-D int64 array that are equal exactly for equal rows."""
    _, inv = np.unique(np.ascontiguousarray(a).view([("", a.dtype)] * a.shape[1]), return_inverse=True)
    return inv.reshape(-1)


def _mix(h: np.ndarray, v: np.ndarray) -> np.ndarray:
    """One round of a 64-bit multiply-xorshift hash (wrapping uint64 arithmetic)."""
    h = (h ^ v.astype(np.uint64)) * np.uint64(0x9E3779B97F4A7C15)
    return h ^ (h >> np.uint64(29))


def _dedupe(d: dict, idx: np.ndarray) -> np.ndarray:
    """Indices (sorted, first occurrence kept) of the distinct echoes among idx: equal x y z, ring and time.

    Sort by a 64-bit hash of the key, then merge a point into its predecessor only when the full key is equal,
    so a hash collision can at worst leave a duplicate, never merge two different echoes.
    """
    cols = [c for c in d["xyz"][idx].view(np.int64).T]
    if "ring" in d:
        cols.append(d["ring"][idx])
    cols.append(d["time"][idx].view(np.int64))
    h = np.zeros(len(idx), np.uint64)
    with np.errstate(over="ignore"):
        for c in cols:
            h = _mix(h, c.view(np.uint64) if c.dtype == np.int64 else c)
    order = np.argsort(h)  # not stable (faster); the first occurrence is found per group below
    hs = h[order]
    same = hs[1:] == hs[:-1]
    for c in cols:
        cs = c[order]
        same &= cs[1:] == cs[:-1]
    if not same.any():
        return idx
    start = np.flatnonzero(np.concatenate([[True], ~same]))
    keep = np.minimum.reduceat(order, start)  # the earliest index of each group of equal keys
    return idx[np.sort(keep)]
