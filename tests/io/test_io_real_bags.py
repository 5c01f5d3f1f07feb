"""The real bags in ../shared/data/real_bags (skipped when absent; see ../shared/data/README.md).

* nebula VLP-16, dual-return mode, static: /velodyne_points as the ROS driver emits it (duplicates, no return
  flag) must give, after merging duplicates and inferring returns from (ring, time), exactly the rays of the
  curated /velodyne_points_dual topic (with its `secondary` flag): ~14.8k points and ~180 secondary a scan.
* Ouster OS1-128, moving: mapping with /odom and with /tf gives identical rays (and the same map).
* ROS1 and ROS2 versions of each bag give identical rays.
"""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.io.bag_source import BagSource
from ftjax.io.bags import bag_info, open_bag
from ftjax.mapping.rays import RayBatch

VLP = ("data", "real_bags", "nebula_vlp16_dual_4scans.bag")
VLP2 = ("data", "real_bags", "nebula_vlp16_dual_4scans_ros2_mcap")
OUSTER = ("data", "real_bags", "ouster_os1_128_3scans_poses.bag")
OUSTER2 = ("data", "real_bags", "ouster_os1_128_3scans_poses_ros2_db3")
FIELDS = ("origins", "samples", "intensity", "return_number", "time")


def _per_scan(src: BagSource) -> list[RayBatch]:
    out = []
    with open_bag(src.path) as b:
        for i, (_, _, _, msg) in enumerate(b.messages([src.topic])):
            out.append(src.cloud_rays(msg, where=f"message {i}"))
    return out


def _rows(r: RayBatch) -> np.ndarray:
    """Rays as sorted rows, to compare two sources as sets."""
    m = np.concatenate([r.time[:, None], r.return_number[:, None], r.origins, r.samples, r.intensity[:, None]], 1)
    return m[np.lexsort(m.T[::-1])]


def _same(a: RayBatch, b: RayBatch):
    assert len(a) == len(b)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


@pytest.mark.parametrize("bag", [VLP, VLP2])
def test_io_real_vlp16_dual_static(shared, bag):
    path = shared(*bag)
    raw = BagSource(path, topic="/velodyne_points")
    cur = BagSource(path, topic="/velodyne_points_dual")
    d = raw.describe()
    assert d["dual"] == "infer" and d["poses"]["static"] and d["poses"]["map_frame"] == "base_link"
    assert d["mapper"]["exclude_origin"] and cur.describe()["dual"] == "fields:secondary"
    raw_scans, cur_scans = _per_scan(raw), _per_scan(cur)
    assert len(raw_scans) == 4
    for r, c in zip(raw_scans, cur_scans):
        n, nsec = len(r), int((r.return_number > 0).sum())
        assert 14_700 <= n <= 14_950 and 150 <= nsec <= 210, (n, nsec)
        # identical rays, in the same canonical order (time, ring, return number)
        _same(r, c)
        sec = r.return_number > 0
        assert np.all(r.origins[~sec] == 0.0)  # static sensor at the identity extrinsic
        # secondaries start at their primary's sample, 1.2-7.3 m behind it (README facts)
        gap = np.linalg.norm(r.samples[sec] - r.origins[sec], axis=1)
        assert 1.1 < gap.min() and gap.max() < 7.4 and 2.5 < np.median(gap) < 3.5
        prim = {tuple(p) for p in r.samples[~sec]}
        assert all(tuple(o) in prim for o in r.origins[sec])
    c = raw.describe()["counts"]
    assert c["duplicates_merged"] == c["points_in"] - c["rays"] and c["duplicates_merged"] > 50_000
    assert c["secondary"] == sum(int((s.return_number > 0).sum()) for s in raw_scans)


def test_io_real_vlp16_ros1_equals_ros2(shared):
    a = BagSource(shared(*VLP), topic="/velodyne_points").all_rays()
    b = BagSource(shared(*VLP2), topic="/velodyne_points").all_rays()
    _same(a, b)


def test_io_real_ouster_odometry_equals_tf(shared):
    path = shared(*OUSTER)
    odom = BagSource(path, extrapolate=0.1)
    tf = BagSource(path, poses="tf", extrapolate=0.1)
    assert odom.describe()["poses"]["source"] == "odometry /odom" and tf.describe()["poses"]["source"] == "tf"
    a, b = odom.all_rays(), tf.all_rays()
    _same(a, b)
    assert len(a) == 107_647 + 107_357 + 107_532 and odom.describe()["dual"] == "none"
    assert not odom.describe()["mapper"]["exclude_origin"]
    # the sensor moves ~0.25 m a scan and is de-skewed: origins change within a scan
    t = a.time - a.time[0]
    first = t < 0.1
    assert np.ptp(a.origins[first, 0]) > 0.2
    # ROS2 (sqlite3) holds the same data
    _same(a, BagSource(shared(*OUSTER2), extrapolate=0.1).all_rays())
    # default: points after the last pose (the third scan runs 0.1 s past it) are dropped and counted
    dflt = BagSource(path)
    n = len(dflt.all_rays())
    assert dflt.describe()["counts"]["outside_poses"] == len(a) - n > 100_000


def test_io_real_ouster_poses_align_scans(shared):
    """Consecutive scans overlap more in the map frame with the bag's poses than without: the poses are applied
    with the right sign and frame."""
    path = shared(*OUSTER)

    def overlap(src):
        vox = [set(map(tuple, np.floor(r.samples / 0.2).astype(np.int64))) for r in _per_scan(src)]
        return np.mean([len(vox[i] & vox[i + 1]) / len(vox[i + 1]) for i in range(2)])

    with_poses = overlap(BagSource(path, extrapolate=0.1))
    without = overlap(BagSource(path, poses="identity"))
    assert with_poses > without + 0.1, (with_poses, without)


def test_io_real_bag_info(shared):
    info = bag_info(shared(*OUSTER2))
    assert info["format"] == "ros2-sqlite3" and abs(info["duration_s"] - 0.19995856) < 1e-9
    assert info["would_use"]["topic"] == "/os_cloud_node/points"
    assert info["would_use"]["poses"]["source"] == "odometry /odom"
    vlp = bag_info(shared(*VLP))
    assert vlp["would_use"]["candidates"] == ["/velodyne_points", "/velodyne_points_dual"]
    assert vlp["would_use"]["per_topic"]["/velodyne_points"]["dual"] == "infer"


def _map(rays: RayBatch, exclude_origin: bool):
    from ftjax.mapping import MapParams, integrate, new_map, voxel_table

    m = integrate(new_map(MapParams(resolution=0.2, ray_length_max=20.0, exclude_origin=exclude_origin)), rays)
    return m, voxel_table(m)


@pytest.mark.heavy
def test_io_real_ouster_maps_equal_with_odometry_and_tf(shared):
    """bag -> ray batches -> map, once with /odom and once with /tf: identical maps (~1-2 min of jit on CPU)."""
    path = shared(*OUSTER)
    maps = []
    for kw in ({}, {"poses": "tf"}):
        src = BagSource(path, extrapolate=0.1, **kw)
        from ftjax.mapping import MapParams, integrate, new_map, voxel_table
        m = new_map(MapParams(resolution=0.2, ray_length_max=20.0,
                              exclude_origin=src.describe()["mapper"]["exclude_origin"]))
        for rays in src.ray_batches(max_rays=65536):  # streamed, as `ftjax map` does
            m = integrate(m, rays)
        maps.append(voxel_table(m))
        assert m.stats.rays_in == 322_536
    a, b = maps
    assert len(a["key"]) > 100_000 and set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.heavy
def test_io_real_vlp16_maps_secondary_returns(shared):
    """The VLP-16 dual bag maps with its static pose: every secondary return lands in the secondary layers."""
    src = BagSource(shared(*VLP), topic="/velodyne_points")
    rays = src.all_rays()
    m, t = _map(rays, src.describe()["mapper"]["exclude_origin"])
    nsec = int((rays.return_number > 0).sum())
    assert m.stats.secondary == nsec and int(t["sec_count"].sum()) == nsec
