"""A simulated drive: lidar scans, poses, mount transforms and collision states; bags and rays from it.

Frames and topics of a written bag (all stamps integer ns from `Recording.t0_ns`):
* `/velodyne_points` sensor_msgs/PointCloud2, frame `lidar`, one per revolution (10 Hz), header stamp = the
  revolution's start, logged at its end. Fields as nebula's `/velodyne_points_dual`: x y z (float32 m, in the
  lidar frame at each point's firing time, not de-skewed), intensity (float32 0..255), ring (uint16, 0 = lowest
  beam), time (float32 s after the stamp), return_type (uint8: 1 strongest, 2 last, 3 both) and secondary
  (uint8, 1 = the farther echo of a beam with two distinct echoes; it directly follows its nearer echo).
* `/odom` nav_msgs/Odometry at 100 Hz: `odom` -> `base_link` (the robot on the ground, x forward).
* `/tf` at 100 Hz: `odom` -> `base_link` and `base_link` -> `lidar` (the rotating mount: 0.7 m up, lidar tilted
  45°, turning about base_link z at 2 Hz). The mount turns at a constant rate, so SLERP between two messages
  reproduces it exactly.
* `/collision_state` std_msgs/Int8 at 10 Hz and at each collision: 1 = free, 0 = collision (ForestTrav).

A point's world position is `T_odom_base(t) · T_base_lidar(t) · p` with t = stamp + time, poses interpolated
linearly / by SLERP between the 100 Hz messages: `recording_rays` does exactly that, and the simulator casts each
beam from the same interpolated pose, so a reader that de-skews this way reproduces the simulated rays.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.io.rotations import quat_multiply, quat_rotate
from ftjax.io.trajectory import Trajectory
from ftjax.mapping.rays import RayBatch
from ftjax.sim.lidar import DEFAULT_CAPS, VLP16, cast_with_growth, world_geometry
from ftjax.sim.robot import Drive, Path as DrivePath, Robot, drive as run_drive, plan_path
from ftjax.sim.world import CLASS_IDS, World, make_world

#: default stamp of the first message: 2023-11-14T22:13:20Z, so that bags look like real recordings
DEFAULT_T0_NS = 1_700_000_000 * 1_000_000_000
POINT_FIELDS = ("x", "y", "z", "intensity", "ring", "time", "return_type", "secondary")


@dataclass(frozen=True)
class Mount:
    """The rotating lidar mount: base_link -> lidar. The lidar centre sits on the mount axis (base_link z) at
    `height` m; its spin axis is tilted `tilt_deg` from vertical; the mount turns at `rate_hz` about z."""

    height: float = 0.7
    tilt_deg: float = 45.0
    rate_hz: float = 2.0
    phase: float = 0.0

    def pose(self, t: np.ndarray):
        """t: [N] s -> positions [N, 3] m and quats [N, 4] (x, y, z, w) of the lidar in base_link."""
        t = np.asarray(t, np.float64).reshape(-1)
        yaw = 2 * np.pi * self.rate_hz * t + self.phase
        qz = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
        tilt = np.deg2rad(self.tilt_deg)
        qy = np.array([0.0, np.sin(tilt / 2), 0.0, np.cos(tilt / 2)])
        pos = np.tile([0.0, 0.0, self.height], (len(t), 1))
        return pos, quat_multiply(qz, qy)


@dataclass(frozen=True)
class Recording:
    """Everything a simulated drive produced (host numpy).

    scan_stamps: [S] float64 s since the start; scan_offsets: [S + 1] int64: scan k's points are
    [offsets[k], offsets[k + 1]).
    points: {field: [N]} in bag order (see the module docstring for fields and dtypes).
    point_class: [N] uint8 ground-truth class of the surface or volume each echo came from (`CLASS_NAMES`);
    point_object: [N] int32 world object index (-1 = terrain).
    drive: the robot's poses (100 Hz) and collision states. t0_ns: stamp of time 0.
    """

    world: World
    sensor: VLP16
    mount: Mount
    robot: Robot
    seed: int
    scan_stamps: np.ndarray
    scan_offsets: np.ndarray
    points: dict
    point_class: np.ndarray
    point_object: np.ndarray
    drive: Drive
    t0_ns: int = DEFAULT_T0_NS
    topics: dict = field(default_factory=lambda: dict(points="/velodyne_points", odom="/odom",
                                                      collision="/collision_state"))
    frames: dict = field(default_factory=lambda: dict(odom="odom", base="base_link", lidar="lidar"))
    stats: dict = field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return len(self.scan_stamps)

    def scan(self, k: int) -> dict:
        """Fields of scan k, {name: [n_k]}."""
        a, b = self.scan_offsets[k], self.scan_offsets[k + 1]
        return {n: v[a:b] for n, v in self.points.items()}

    def stamp_ns(self, t: np.ndarray) -> np.ndarray:
        """Seconds since the start -> integer ns stamps."""
        return self.t0_ns + np.round(np.asarray(t, np.float64) * 1e9).astype(np.int64)

    def base_trajectory(self) -> Trajectory:
        """odom -> base_link as a Trajectory (time s since start)."""
        return Trajectory(self.drive.times, self.drive.positions, self.drive.quats, source="simulated drive")

    def sensor_poses(self, t: np.ndarray, traj: Trajectory | None = None):
        """Lidar pose in odom at times t [N] s -> positions [N, 3] m, quats [N, 4]."""
        traj = self.base_trajectory() if traj is None else traj
        pb, qb = traj.interpolate(t, source="simulated points")
        pm, qm = self.mount.pose(t)
        return pb + quat_rotate(qb, pm), quat_multiply(qb, qm)

    def point_times(self) -> np.ndarray:
        """[N] float64 s since the start: scan stamp + the point's (float32) time field."""
        counts = np.diff(self.scan_offsets)
        return np.repeat(self.scan_stamps, counts) + self.points["time"].astype(np.float64)


def simulate(world: World, path: DrivePath, duration: float, sensor: VLP16 | None = None, mount: Mount | None = None,
             robot: Robot | None = None, seed: int = 0, progress: bool = False) -> Recording:
    """Drive `path` for `duration` s and scan the world every revolution.

    Returns a Recording with floor(duration × rate) scans. Deterministic for its arguments.
    """
    sensor = VLP16() if sensor is None else sensor
    mount = Mount() if mount is None else mount
    robot = Robot() if robot is None else robot
    if not (np.isfinite(duration) and duration >= sensor.period):
        raise InputError(f"simulate: duration must be at least one lidar revolution ({sensor.period} s), "
                         f"got {duration!r}")
    t_start = _time.perf_counter()
    drv = run_drive(world, path, duration, robot)
    t_drive = _time.perf_counter() - t_start
    traj = Trajectory(drv.times, drv.positions, drv.quats, source="simulated drive")
    dirs_s, ring, tau64 = sensor.beam_table()
    tau = tau64.astype(np.float32)            # the time field as stored; poses use exactly these values
    order = sensor.cast_order()
    chunk = 20 * sensor.n_lasers // 2          # one cast_order group: 20 azimuths × half the lasers
    if sensor.n_azimuth % 20 or sensor.n_lasers % 2:
        order, chunk = np.arange(sensor.n_beams), 64
        pad = (-sensor.n_beams) % chunk
    else:
        pad = 0
    geom = world_geometry(world)
    n_scans = int(np.floor(duration * sensor.rate_hz + 1e-9))
    stamps = np.arange(n_scans) * sensor.period
    cls_of = np.concatenate([[CLASS_IDS["ground"]], world.cls]).astype(np.uint8)
    chunks, classes, objects, offsets = [], [], [], [0]
    caps = DEFAULT_CAPS
    rec0 = Recording(world=world, sensor=sensor, mount=mount, robot=robot, seed=seed, scan_stamps=stamps,
                     scan_offsets=np.zeros(1, np.int64), points={}, point_class=np.zeros(0, np.uint8),
                     point_object=np.zeros(0, np.int32), drive=drv)
    n_dual = n_valid = 0
    t_cast = 0.0
    it = range(n_scans)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="simulate", unit="scan")
    for k in it:
        t = stamps[k] + tau.astype(np.float64)
        pos, quat = rec0.sensor_poses(t, traj)
        dw = quat_rotate(quat, dirs_s)
        o_c, d_c = pos[order], dw[order]
        if pad:
            o_c = np.concatenate([o_c, np.repeat(o_c[-1:], pad, 0)])
            d_c = np.concatenate([d_c, np.repeat(d_c[-1:], pad, 0)])
        t0 = _time.perf_counter()
        scan_seed = int(np.random.SeedSequence([int(seed), k, 0x11DA4]).generate_state(1)[0])
        echo_c, caps = cast_with_growth(geom, sensor, o_c, d_c, scan_seed, chunk=chunk, caps=caps)
        t_cast += _time.perf_counter() - t0
        echo = {}
        for name, v in echo_c.items():
            full = np.empty(sensor.n_beams, v.dtype)
            full[order] = v[:sensor.n_beams]
            echo[name] = full
        v1, dual = echo["valid1"], echo["dual"]
        keep = np.stack([v1, dual], 1).reshape(-1)        # near echo, then its far echo, beam after beam
        r = np.stack([echo["r1"], echo["r2"]], 1).reshape(-1)[keep]
        beam = np.repeat(np.arange(sensor.n_beams), 2)[keep]
        is_far = np.tile([False, True], sensor.n_beams)[keep]
        xyz = (r[:, None].astype(np.float64) * dirs_s[beam]).astype(np.float32)
        rt = np.where(is_far, 2, np.where(dual[beam], 1, 3)).astype(np.uint8)
        pts = dict(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2],
                   intensity=np.stack([echo["i1"], echo["i2"]], 1).reshape(-1)[keep].astype(np.float32),
                   ring=ring[beam].astype(np.uint16), time=tau[beam], return_type=rt,
                   secondary=is_far.astype(np.uint8))
        ids = np.stack([echo["id1"], echo["id2"]], 1).reshape(-1)[keep]
        chunks.append(pts)
        classes.append(cls_of[ids])
        objects.append((ids - 1).astype(np.int32))
        offsets.append(offsets[-1] + len(r))
        n_dual += int(dual.sum())
        n_valid += int(v1.sum())
    points = {n: (np.concatenate([c[n] for c in chunks]) if chunks else np.zeros(0)) for n in POINT_FIELDS}
    stats = dict(scans=n_scans, beams_per_scan=sensor.n_beams, points=int(offsets[-1]),
                 beams_with_echo=n_valid, beams_dual=n_dual,
                 # as the real VLP-16 figure (1.2 %): beams with two distinct echoes among beams with an echo
                 dual_fraction=n_dual / max(1, n_valid),
                 dual_fraction_all_beams=n_dual / max(1, n_scans * sensor.n_beams),
                 collisions=len(drv.collisions), cast_s=round(t_cast, 3), drive_s=round(t_drive, 3),
                 total_s=round(_time.perf_counter() - t_start, 3), candidate_caps=list(caps))
    return Recording(world=world, sensor=sensor, mount=mount, robot=robot, seed=seed, scan_stamps=stamps,
                     scan_offsets=np.asarray(offsets, np.int64), points=points,
                     point_class=np.concatenate(classes) if classes else np.zeros(0, np.uint8),
                     point_object=np.concatenate(objects) if objects else np.zeros(0, np.int32), drive=drv,
                     stats=stats)


def recording_rays(rec: Recording, scans: slice | None = None) -> RayBatch:
    """World-frame rays of a recording without a bag: primary rays from the lidar position at each point's time,
    secondary echoes from their nearer echo (return_number 1). Times are s since the start."""
    sl = slice(None) if scans is None else scans
    ks = range(rec.n_scans)[sl]
    if len(ks) == 0:
        return RayBatch.concatenate([])
    a, b = rec.scan_offsets[ks[0]], rec.scan_offsets[ks[-1] + 1]
    t = rec.point_times()[a:b]
    pos, quat = rec.sensor_poses(t)
    p = rec.points
    local = np.stack([p["x"][a:b], p["y"][a:b], p["z"][a:b]], 1).astype(np.float64)
    samples = pos + quat_rotate(quat, local)
    sec = p["secondary"][a:b].astype(bool)
    origins = pos.copy()
    idx = np.flatnonzero(sec)
    origins[idx] = samples[idx - 1]
    return RayBatch(origins, samples, p["intensity"][a:b], sec.astype(np.uint8), t)


def write_recording_bag(rec: Recording, path: str | Path, fmt: str = "ros1", overwrite: bool = False) -> Path:
    """Write the recording as a ROS1 `.bag` or a ROS2 bag folder (fmt "ros2-sqlite3" / "ros2-mcap"), messages in
    log-time order. Nothing is left behind if writing fails."""
    from ftjax.io.bags import BagWriter

    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    fr, tp = rec.frames, rec.topics
    drv = rec.drive
    pose_ns = rec.stamp_ns(drv.times)
    mpos, mquat = rec.mount.pose(drv.times)
    scan_ns = rec.stamp_ns(rec.scan_stamps)
    scan_log = rec.stamp_ns(rec.scan_stamps + rec.sensor.period)
    state_ns = rec.stamp_ns(drv.state_times)
    # (log time, order within equal times, kind, index)
    events = ([(int(n), 0, "pose", i) for i, n in enumerate(pose_ns)]
              + [(int(n), 1, "state", i) for i, n in enumerate(state_ns)]
              + [(int(n), 2, "scan", i) for i, n in enumerate(scan_log)])
    events.sort()
    with BagWriter(path, fmt=fmt, overwrite=overwrite) as w:
        for log_ns, _, kind, i in events:
            if kind == "pose":
                w.write_odometry(tp["odom"], log_ns, fr["odom"], fr["base"], drv.positions[i], drv.quats[i])
                w.write_tf(log_ns, [(fr["odom"], fr["base"], drv.positions[i], drv.quats[i]),
                                    (fr["base"], fr["lidar"], mpos[i], mquat[i])])
            elif kind == "state":
                w.write_int8(tp["collision"], log_ns, int(drv.states[i]))
            else:
                w.write_pointcloud2(tp["points"], int(scan_ns[i]), fr["lidar"], rec.scan(i), log_ns=log_ns)
    return path


def simulate_bag(path: str | Path, seed: int = 0, duration: float = 20.0, fmt: str = "ros1", density: float = 1.0,
                 size: tuple = (40.0, 40.0), overwrite: bool = False, progress: bool = False,
                 sensor: VLP16 | None = None) -> Recording:
    """make_world -> plan_path -> simulate -> write_recording_bag, all from `seed`. Returns the Recording."""
    world = make_world(seed, density, size)
    path_ = plan_path(world, seed, duration)
    rec = simulate(world, path_, duration, sensor=sensor, seed=seed, progress=progress)
    t0 = _time.perf_counter()
    write_recording_bag(rec, path, fmt, overwrite=overwrite)
    rec.stats["write_s"] = round(_time.perf_counter() - t0, 3)
    return rec
