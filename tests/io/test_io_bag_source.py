"""BagSource on bags the tests write: de-skew of a moving, rotating sensor against ground truth (Odometry, TF
chains with an extrinsic, a trajectory file), per-point time conventions, dual returns, topic discovery,
batching."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.io.bag_source import BagSource
from ftjax.io.bags import BagWriter
from ftjax.io.trajectory import Trajectory

T0_NS = 1_650_000_000_000_000_000
AXIS = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
OMEGA = 2.0  # rad/s about AXIS
VEL = np.array([1.0, 0.5, 0.1])  # m/s
P0 = np.array([2.0, -1.0, 0.3])
# base_link -> lidar extrinsic: 0.4 m forward, 0.6 m up, rolled 0.3 rad about x
EXT_P = np.array([0.4, 0.0, 0.6])
EXT_Q = np.array([np.sin(0.15), 0.0, 0.0, np.cos(0.15)])


def _rodrigues(axis, ang):
    """Rotation matrices [N, 3, 3] about a fixed unit axis (independent of ftjax's quaternion code)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    ang = np.asarray(ang)[:, None, None]
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)


def _quat_axis(axis, ang):
    ang = np.asarray(ang)
    return np.concatenate([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)[:, None]], axis=1)


def _base_pose(t_rel):
    """Ground-truth base_link pose at times t_rel [N] s after T0: (R [N,3,3], p [N,3])."""
    return _rodrigues(AXIS, OMEGA * t_rel), P0 + t_rel[:, None] * VEL


def _ext_matrix():
    return _rodrigues(np.array([1.0, 0, 0]), np.array([0.3]))[0]


def _write_drive(path, fmt="ros1", poses="odom_lidar", time_kind="rel_float", n_clouds=6, n=400, seed=0,
                 pose_until=None):
    """A drive: world points seen from a moving, rotating lidar, each point stored in the lidar frame at its own
    time. Returns the ground-truth world points and sensor positions, in the bag's point order, all clouds."""
    rng = np.random.default_rng(seed)
    truth_pts, truth_org, truth_t = [], [], []
    with BagWriter(path, fmt) as w:
        sensor_is_base = poses in ("odom_lidar", "traj")
        if not sensor_is_base:
            w.write_tf(T0_NS, [("base_link", "lidar", EXT_P, EXT_Q)], static=True)
            if poses == "tf_chain":
                w.write_tf(T0_NS, [("map", "odom", [0.0, 0.0, 0.0], [0, 0, 0, 1])], static=True)
        t_end = n_clouds * 0.1 if pose_until is None else pose_until
        pose_t = np.linspace(0.0, t_end, int(round(t_end / 0.05)) + 1)  # 20 Hz poses
        Rb, pb = _base_pose(pose_t)
        qb = _quat_axis(AXIS, OMEGA * pose_t)
        for k, tk in enumerate(pose_t):
            stamp = T0_NS + int(round(tk * 1e9))
            if poses in ("odom_lidar", "odom_base"):
                w.write_odometry("/odom", stamp, "odom", "lidar" if poses == "odom_lidar" else "base_link",
                                 pb[k], qb[k])
            elif poses in ("tf", "tf_chain"):
                w.write_tf(stamp, [("odom", "base_link", pb[k], qb[k])])
        for i in range(n_clouds):
            stamp_ns = T0_NS + i * 100_000_000
            # times exactly representable as float32 and as whole ns, so every time field stores them exactly
            t_rel_cloud = np.round(np.sort(rng.uniform(0.0, 0.0999, n)).astype(np.float32).astype(np.float64), 9)
            t_rel_cloud = t_rel_cloud.astype(np.float32).astype(np.float64)
            t_rel = i * 0.1 + t_rel_cloud
            world = rng.uniform([-15, -15, -2], [15, 15, 6], size=(n, 3))
            R, p = _base_pose(t_rel)
            if not sensor_is_base:
                Re = _ext_matrix()
                p = p + np.einsum("nij,j->ni", R, EXT_P)
                R = R @ Re
            local = np.einsum("nji,nj->ni", R, world - p)  # R^T (world - p)
            fields = {"x": local[:, 0].astype(np.float32), "y": local[:, 1].astype(np.float32),
                      "z": local[:, 2].astype(np.float32), "intensity": rng.uniform(0, 100, n).astype(np.float32)}
            if time_kind == "rel_float":
                fields["time"] = t_rel_cloud.astype(np.float32)
            elif time_kind == "rel_ns":
                fields["t"] = np.round(t_rel_cloud * 1e9).astype(np.uint32)
            elif time_kind == "abs_float64":
                fields["timestamp"] = (T0_NS // 10**9) + ((T0_NS % 10**9) * 1e-9 + t_rel)
            w.write_pointcloud2("/lidar/points", stamp_ns, "lidar", fields)
            # float32 storage: recompute the truth the reader should reproduce from what was stored
            stored = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float64)
            truth_pts.append(p + np.einsum("nij,nj->ni", R, stored))
            truth_org.append(p)
            truth_t.append(t_rel)
    return np.concatenate(truth_pts), np.concatenate(truth_org), np.concatenate(truth_t)


def _by_time(rays):
    return np.argsort(rays.time, kind="stable")


@pytest.mark.parametrize("poses,fmt", [("odom_lidar", "ros1"), ("odom_base", "ros2-sqlite3"), ("tf", "ros2-mcap"),
                                       ("tf_chain", "ros1")])
def test_io_bag_source_deskews_moving_rotating_sensor(tmp_path, poses, fmt):
    path = tmp_path / ("d.bag" if fmt == "ros1" else "d")
    pts, org, t_rel = _write_drive(path, fmt, poses=poses)
    src = BagSource(path)
    rays = src.all_rays()
    d = src.describe()
    assert d["poses"]["source"] == ("tf" if poses.startswith("tf") else "odometry /odom")
    assert d["poses"]["map_frame"] == {"tf_chain": "map", "tf": "odom"}.get(poses, "odom")
    assert d["time_mode"] == ["relative"] and d["dual"] == "none" and not d["mapper"]["exclude_origin"]
    assert len(rays) == len(pts) and d["counts"]["rays"] == len(pts)
    # rays are time-sorted; the truth is sorted by its own times the same way
    order = np.argsort(t_rel, kind="stable")
    assert np.all(np.diff(rays.time) >= 0)
    np.testing.assert_allclose(rays.time - T0_NS * 1e-9, t_rel[order], atol=2e-6)
    # the truth uses the stored float32 coordinates and times, so what is left is rounding: the reader keeps
    # times as s since the bag's first second, not since 1970 (float64 would leave ~0.2 us, i.e. ~10 um here)
    np.testing.assert_allclose(rays.samples, pts[order], atol=1e-7)
    np.testing.assert_allclose(rays.origins, org[order], atol=1e-7)
    assert (rays.return_number == 0).all()


def test_io_bag_source_deskew_is_needed(tmp_path):
    """The comparison above can fail: without per-point times the same bag is off by decimetres."""
    path = tmp_path / "d.bag"
    pts, _, t_rel = _write_drive(path, poses="odom_lidar")
    rays = BagSource(path, time_field=None).all_rays()
    assert rays.time.min() >= T0_NS * 1e-9
    err = np.linalg.norm(rays.samples[np.argsort(rays.time, kind="stable")] - pts[np.argsort(
        np.floor(t_rel * 10 + 1e-9) / 10, kind="stable")], axis=1)
    assert np.median(err) > 0.05


@pytest.mark.parametrize("time_kind", ["rel_ns", "abs_float64"])
def test_io_bag_source_time_conventions(tmp_path, time_kind):
    base = tmp_path / "a.bag"
    _write_drive(base, poses="odom_lidar", time_kind="rel_float", seed=4)
    other = tmp_path / "b.bag"
    _write_drive(other, poses="odom_lidar", time_kind=time_kind, seed=4)
    a = BagSource(base).all_rays()
    sb = BagSource(other)
    b = sb.all_rays()
    assert sb.describe()["time_field"] == ("t" if time_kind == "rel_ns" else "timestamp")
    assert sb.describe()["time_mode"] == ["relative" if time_kind == "rel_ns" else "absolute"]
    np.testing.assert_allclose(b.time, a.time, atol=2e-6)
    np.testing.assert_allclose(b.samples, a.samples, atol=1e-4)
    # forcing the wrong convention is detectable: absolute times read as relative leave the pose span
    if time_kind == "abs_float64":
        with pytest.raises(InputError, match="cover none"):
            BagSource(other, time_mode="relative").all_rays()


def test_io_bag_source_trajectory_file_and_identity(tmp_path):
    path = tmp_path / "d.bag"
    pts, org, t_rel = _write_drive(path, poses="traj")  # no pose topics at all
    with pytest.raises(InputError, match="no poses"):
        BagSource(path)
    tt = np.linspace(0.0, 0.6, 13)
    traj = Trajectory(T0_NS * 1e-9 + tt, _base_pose(tt)[1], _quat_axis(AXIS, OMEGA * tt), source="truth")
    txt = tmp_path / "traj.txt"
    from ftjax.io.trajectory import write_trajectory_txt
    write_trajectory_txt(txt, traj)
    for t in (traj, txt):
        src = BagSource(path, trajectory=t)
        rays = src.all_rays()
        order = np.argsort(t_rel, kind="stable")
        # the text file stores absolute times with %.17g: ~1e-7 s, i.e. sub-mm at these speeds
        np.testing.assert_allclose(rays.samples, pts[order], atol=1e-3)
        assert src.describe()["poses"]["source"].startswith("trajectory")
    ident = BagSource(path, poses="identity").all_rays()
    assert np.all(ident.origins == 0.0)


def _dual_cloud(rng, n_beams=60, dup_frac=0.7, second_frac=0.2, ring=True):
    """Beams (ring, time) of a dual-return lidar as the velodyne driver packs them: every beam's echo twice when
    strongest == last (exact duplicates), two distinct echoes (near, far) otherwise. Returns the fields, and the
    truth: per distinct echo (xyz, is_secondary, index of its primary among the distinct echoes)."""
    dirs = rng.normal(size=(n_beams, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = rng.uniform(2, 20, n_beams)
    rings = (np.arange(n_beams) % 16).astype(np.uint16)  # distinct within a firing group
    times = (np.arange(n_beams) // 4 * 5.5e-5).astype(np.float32)  # 4 beams fire together
    kind = rng.random(n_beams)
    rows, truth = [], []
    for b in range(n_beams):
        near = dirs[b] * r[b]
        if kind[b] < second_frac:
            far = dirs[b] * (r[b] + rng.uniform(1.2, 7.3))
            rows += [(far, b, 30.0), (near, b, 80.0)]  # drivers do not promise near-first
            truth += [(near, 0, len(truth)), (far, 1, len(truth))]
        elif kind[b] < second_frac + dup_frac:
            rows += [(near, b, 50.0), (near, b, 50.0)]
            truth.append((near, 0, -1))
        else:
            rows.append((near, b, 50.0))
            truth.append((near, 0, -1))
    xyz = np.array([q for q, _, _ in rows]).astype(np.float32)
    beam = np.array([b for _, b, _ in rows])
    fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": np.array([i for *_, i in rows], np.float32)}
    if ring:
        fields["ring"] = rings[beam]
    fields["time"] = times[beam]
    return fields, truth, beam


def _static_bag(path, clouds, fmt="ros1", topic="/velodyne_points"):
    with BagWriter(path, fmt) as w:
        w.write_tf(T0_NS, [("base_link", "velodyne", [0.0, 0.0, 1.0], [0, 0, 0, 1])], static=True)
        for i, c in enumerate(clouds):
            w.write_pointcloud2(topic, T0_NS + i * 100_000_000, "velodyne", c)


def _check_dual(rays, truth):
    sec = rays.return_number > 0
    n_sec = sum(1 for _, s, _ in truth if s)
    assert sec.sum() == n_sec and len(rays) == len(truth)
    # every secondary starts at its primary's sample, which is a primary ray of the same time, earlier in order
    idx = np.flatnonzero(sec)
    for i in idx:
        j = np.flatnonzero((rays.return_number == 0) & np.all(rays.samples == rays.origins[i], axis=1))
        assert len(j) == 1 and j[0] < i and rays.time[j[0]] == rays.time[i]
        assert np.linalg.norm(rays.samples[i] - [0, 0, 1]) > np.linalg.norm(rays.samples[j[0]] - [0, 0, 1])
    assert np.all(rays.origins[~sec] == [0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.sort(rays.samples[~sec][:, 0]),
                               np.sort(np.array([q for q, s, _ in truth if not s], np.float32)[:, 0]) + 0.0)


def test_io_bag_source_dual_inferred_and_duplicates_merged(tmp_path):
    rng = np.random.default_rng(7)
    fields, truth, _ = _dual_cloud(rng)
    path = tmp_path / "v.bag"
    _static_bag(path, [fields])
    src = BagSource(path)
    rays = src.all_rays()
    d = src.describe()
    assert d["dual"] == "infer" and d["mapper"]["exclude_origin"] and d["mapper"]["return_numbers"]
    assert d["counts"]["duplicates_merged"] == len(fields["x"]) - len(truth)
    assert d["counts"]["secondary"] == sum(s for _, s, _ in truth)
    _check_dual(rays, truth)
    # dual="none": duplicates still merged, but every echo is a primary ray from the sensor
    flat = BagSource(path, dual="none").all_rays()
    assert len(flat) == len(truth) and (flat.return_number == 0).all() and np.all(flat.origins == [0, 0, 1])


@pytest.mark.parametrize("field", ["secondary", "return_number", "return_type"])
def test_io_bag_source_dual_explicit_fields(tmp_path, field):
    rng = np.random.default_rng(8)
    fields, truth, beam = _dual_cloud(rng, dup_frac=0.0)
    x = fields["x"].astype(np.float64)
    # mark the farther echo of each two-echo beam
    far = np.zeros(len(x), bool)
    for b in np.unique(beam):
        k = np.flatnonzero(beam == b)
        if len(k) == 2:
            rr = np.linalg.norm(np.stack([fields["x"][k], fields["y"][k], fields["z"][k]], 1), axis=1)
            far[k[np.argmax(rr)]] = True
    if field == "secondary":
        fields["secondary"] = far.astype(np.uint8)
    elif field == "return_number":
        fields["return_number"] = (far + 1).astype(np.uint8)  # 1-based, as some drivers write it
    else:
        fields["return_type"] = np.where(far, 2, 1).astype(np.uint8)  # 1 strongest, 2 last
    path = tmp_path / "v.bag"
    _static_bag(path, [fields])
    src = BagSource(path)
    rays = src.all_rays()
    assert src.describe()["dual"] == f"fields:{field}"
    _check_dual(rays, truth)


def test_io_bag_source_secondary_without_ring_uses_previous_point_and_orphans(tmp_path):
    rng = np.random.default_rng(9)
    n = 10
    xyz = rng.uniform(1, 5, (n, 3)).astype(np.float32)
    rn = np.array([0, 1, 0, 0, 1, 0, 0, 0, 1, 0], np.uint8)
    xyz[6] = np.nan  # its secondary (8) is not right after it anyway; 7 is a primary
    fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "return_number": rn}
    path = tmp_path / "n.bag"
    _static_bag(path, [fields])
    src = BagSource(path)
    rays = src.all_rays()
    c = src.describe()["counts"]
    assert c["nonfinite"] == 1 and len(rays) == 9 and c["secondary"] == 3
    # without per-point times all rays share the stamp, so the cloud order is kept
    valid = np.flatnonzero(np.isfinite(xyz).all(1))
    np.testing.assert_array_equal(rays.samples, xyz[valid].astype(np.float64) + [0, 0, 1])
    for k in (1, 4, 8):
        i = int(np.flatnonzero(valid == k)[0])
        np.testing.assert_array_equal(rays.origins[i], rays.samples[i - 1])
    # with beams, a secondary whose primary was filtered out becomes a primary (counted)
    fields2, truth, beam = _dual_cloud(np.random.default_rng(10), dup_frac=0.0, second_frac=1.0, n_beams=8)
    fields2["secondary"] = np.tile([1, 0], 8).astype(np.uint8)  # far echo first in each pair (see _dual_cloud)
    fields2["x"] = fields2["x"].copy()
    fields2["x"][1] = np.nan  # the near (primary) echo of beam 0
    p2 = tmp_path / "o.bag"
    _static_bag(p2, [fields2])
    s2 = BagSource(p2)
    r2 = s2.all_rays()
    assert s2.describe()["counts"]["orphan_secondary"] == 1 and (r2.return_number > 0).sum() == 7


def test_io_bag_source_topic_discovery(tmp_path):
    rng = np.random.default_rng(11)
    fields, _, _ = _dual_cloud(rng)
    path = tmp_path / "t.bag"
    with BagWriter(path) as w:
        w.write_tf(T0_NS, [("base_link", "velodyne", [0, 0, 1], [0, 0, 0, 1])], static=True)
        w.write_pointcloud2("/a/points", T0_NS, "velodyne", fields)
        w.write_pointcloud2("/b/points", T0_NS, "velodyne", fields)
    with pytest.raises(InputError, match=r"2 PointCloud2 topics.*/a/points \(1 msgs\); /b/points"):
        BagSource(path)
    assert BagSource(path, topic="/b/points").topic == "/b/points"


def test_io_bag_source_batches_bounded_and_complete(tmp_path, capsys):
    path = tmp_path / "d.bag"
    _write_drive(path, poses="odom_lidar", n_clouds=3, n=100)
    src = BagSource(path)
    whole = src.all_rays()
    parts = list(src.ray_batches(max_rays=37, progress=True))
    assert [len(p) for p in parts] == [37] * 8 + [300 - 37 * 8]
    from ftjax.mapping.rays import RayBatch
    cat = RayBatch.concatenate(parts)
    for f in ("origins", "samples", "intensity", "return_number", "time"):
        np.testing.assert_array_equal(getattr(cat, f), getattr(whole, f))
    assert "cloud" in capsys.readouterr().err  # the tqdm bar went to stderr
    with pytest.raises(InputError, match="max_rays"):
        next(src.ray_batches(max_rays=0))


def test_io_bag_source_partial_pose_coverage_drops_and_counts(tmp_path):
    path = tmp_path / "d.bag"
    # poses end at 0.5 s but the last cloud runs to 0.6 s
    pts, _, t_rel = _write_drive(path, poses="odom_lidar", pose_until=0.5)
    src = BagSource(path)
    rays = src.all_rays()
    outside = int((t_rel > 0.5 + 1e-7).sum())
    assert src.describe()["counts"]["outside_poses"] == outside and len(rays) == len(pts) - outside
    with pytest.raises(InputError, match="outside the poses"):
        BagSource(path, outside_poses="error").all_rays()
    # extrapolating along the last pose segment is exact for this constant-velocity drive
    ext = BagSource(path, extrapolate=0.11).all_rays()
    np.testing.assert_allclose(ext.samples, pts[np.argsort(t_rel, kind="stable")], atol=1e-4)


def test_io_bag_source_range_filter_counts(tmp_path):
    xyz = np.array([[1, 0, 0], [0, 0, 0], [np.nan, np.nan, np.nan], [50, 0, 0], [0, 2, 0]], np.float32)
    fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    path = tmp_path / "r.bag"
    _static_bag(path, [fields])
    src = BagSource(path, min_range=0.5, max_range=30.0)
    rays = src.all_rays()
    c = src.describe()["counts"]
    assert (c["nonfinite"], c["too_near"], c["too_far"], c["rays"]) == (1, 1, 1, 2)
    np.testing.assert_array_equal(rays.samples, [[1, 0, 1], [0, 2, 1]])
    np.testing.assert_array_equal(rays.intensity, [0, 0])  # no intensity field: zeros


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 60), n_distinct=st.integers(1, 8), ring=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_io_bag_source_dedupe_property(n, n_distinct, ring, seed):
    """_dedupe keeps exactly the first occurrence of every distinct (x, y, z, ring, time), in cloud order."""
    from ftjax.io.bag_source import _dedupe

    rng = np.random.default_rng(seed)
    base_xyz = rng.normal(size=(n_distinct, 3))
    base_xyz[0] = [0.0, -0.0, 1.0]  # -0.0 and 0.0 differ in bits: not merged with a +0.0 twin
    pick = rng.integers(0, n_distinct, n)
    d = {"xyz": base_xyz[pick].copy(), "time": rng.integers(0, 2, n).astype(np.float64) * 0.5}
    if ring:
        d["ring"] = rng.integers(0, 2, n).astype(np.int64)
    idx = np.arange(n)
    got = _dedupe(d, idx)
    cols = [d["xyz"].view(np.int64)] + ([d["ring"][:, None]] if ring else []) + [d["time"].view(np.int64)[:, None]]
    key = np.concatenate(cols, axis=1)
    seen, want = set(), []
    for i in range(n):
        k = tuple(key[i])
        if k not in seen:
            seen.add(k)
            want.append(i)
    np.testing.assert_array_equal(got, want)
