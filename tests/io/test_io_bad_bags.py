"""Every bad-bag case gives one InputError that names the bag and says what is wrong (and the CLI exits 2)."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from ftjax.cli import main
from ftjax.errors import InputError
from ftjax.io.bag_source import BagSource
from ftjax.io.bags import FORMATS, BagWriter

T0 = 1_600_000_000_000_000_000


def _cloud(n=40, seed=0, nan=False):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(1, 10, (n, 3)).astype(np.float32)
    if nan:
        xyz[:] = np.nan
    return {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": np.ones(n, np.float32),
            "time": np.linspace(0, 0.09, n).astype(np.float32)}


def _bag(path, fmt="ros1", clouds=3, odom=True, tf=False, odom_span=(0.0, 0.3), cloud=_cloud):
    with BagWriter(path, fmt) as w:
        if tf:
            w.write_tf(T0, [("base_link", "lidar", [0, 0, 1], [0, 0, 0, 1])], static=True)
        if odom:
            for t in np.linspace(*odom_span, 4):
                w.write_odometry("/odom", T0 + int(t * 1e9), "odom", "lidar", [t, 0, 0], [0, 0, 0, 1])
        for i in range(clouds):
            w.write_pointcloud2("/points", T0 + i * 100_000_000, "lidar", cloud(seed=i) if callable(cloud) else cloud)
    return path


def _err(path, **kw):
    with pytest.raises(InputError) as e:
        BagSource(path, **kw).all_rays()
    msg = str(e.value)
    assert str(path) in msg or "BagSource" in msg, msg
    assert "\n" not in msg.strip() and "Traceback" not in msg
    return msg


def test_io_bad_missing_topic(tmp_path):
    p = _bag(tmp_path / "a.bag")
    msg = _err(p, topic="/velodyne_points")
    assert "no topic '/velodyne_points'" in msg and "/points" in msg
    assert "no topic '/odometry'" in _err(p, odom_topic="/odometry")


def test_io_bad_wrong_type(tmp_path):
    p = _bag(tmp_path / "a.bag")
    msg = _err(p, topic="/odom")
    assert "has type nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2" in msg
    assert "expected nav_msgs/msg/Odometry" in _err(p, odom_topic="/points")
    q = tmp_path / "noclouds.bag"
    with BagWriter(q) as w:
        w.write_int8("/collision", T0, 1)
    assert "no sensor_msgs/msg/PointCloud2 topic" in _err(q)
    # a cloud without x y z
    r = tmp_path / "noxyz.bag"
    with BagWriter(r) as w:
        w.write_odometry("/odom", T0, "odom", "lidar", [0, 0, 0], [0, 0, 0, 1])
        w.write_pointcloud2("/points", T0, "lidar", {"range": np.ones(3, np.float32)})
    assert "no 'x' field" in _err(r)


def test_io_bad_no_poses(tmp_path):
    p = _bag(tmp_path / "a.bag", odom=False)
    msg = _err(p)
    assert "no poses" in msg and "trajectory" in msg
    # TF present but not connected to the cloud's frame
    q = tmp_path / "b.bag"
    with BagWriter(q) as w:
        w.write_tf(T0, [("base_link", "camera", [0, 0, 1], [0, 0, 0, 1])], static=True)
        w.write_pointcloud2("/points", T0, "lidar", _cloud())
    assert "'lidar' is not in the TF tree" in _err(q)
    # one odometry message cannot be interpolated
    r = tmp_path / "c.bag"
    _bag(r, odom_span=(0.0, 0.0))
    assert "only 1 distinct pose time" in _err(r)


def test_io_bad_poses_do_not_cover_scans(tmp_path):
    p = _bag(tmp_path / "a.bag", odom_span=(5.0, 6.0))
    msg = _err(p)
    assert "cover none" in msg and "/odom" in msg
    msg = _err(p, outside_poses="error")
    assert "outside the poses" in msg and "message 0" in msg


@pytest.mark.parametrize("fmt", FORMATS)
def test_io_bad_truncated_or_corrupted(tmp_path, fmt):
    good = _bag(tmp_path / ("g.bag" if fmt == "ros1" else "g"), fmt=fmt, clouds=6)
    storage = good if fmt == "ros1" else next(f for f in good.iterdir() if f.suffix in (".db3", ".mcap"))
    size = storage.stat().st_size
    # truncated to half
    bad = tmp_path / ("t.bag" if fmt == "ros1" else "t")
    if fmt == "ros1":
        shutil.copy(good, bad)
        os.truncate(bad, size // 2)
    else:
        shutil.copytree(good, bad)
        os.truncate(bad / storage.name, size // 2)
    assert "truncated or corrupted" in _err(bad)
    # the storage file replaced by garbage
    bad2 = tmp_path / ("c.bag" if fmt == "ros1" else "c")
    if fmt == "ros1":
        bad2.write_bytes(b"#ROSBAG V2.0\n" + os.urandom(2000))
    else:
        shutil.copytree(good, bad2)
        (bad2 / storage.name).write_bytes(os.urandom(2000))
    assert "truncated or corrupted" in _err(bad2)
    # a file that is no bag at all
    junk = tmp_path / "junk.bag"
    junk.write_bytes(os.urandom(100))
    assert "not a ROS bag" in _err(junk)
    assert "no such bag" in _err(tmp_path / "missing.bag")


def test_io_bad_random_corruption_never_escapes_as_other_errors(tmp_path):
    """Flipping bytes anywhere in a bag either still reads (payload bytes have no checksum) or is an InputError."""
    good = _bag(tmp_path / "g.bag", clouds=4)
    data = good.read_bytes()
    rng = np.random.default_rng(0)
    errors = 0
    for k in range(25):
        b = bytearray(data)
        pos = int(rng.integers(0, len(b) - 4))
        b[pos:pos + 4] = rng.integers(0, 256, 4).astype(np.uint8).tobytes()
        p = tmp_path / f"z{k}.bag"
        p.write_bytes(bytes(b))
        try:
            BagSource(p).all_rays()
        except InputError:
            errors += 1
    assert errors > 0  # some of those flips hit headers/lengths


def test_io_bad_empty_clouds(tmp_path):
    empty = {"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32), "z": np.zeros(0, np.float32)}
    p = _bag(tmp_path / "a.bag", cloud=empty)
    msg = _err(p)
    assert "every cloud is empty" in msg and "3 cloud(s)" in msg
    # one empty cloud among good ones is counted and warned about, not fatal
    q = tmp_path / "b.bag"
    with BagWriter(q) as w:
        for t in np.linspace(0, 0.3, 4):
            w.write_odometry("/odom", T0 + int(t * 1e9), "odom", "lidar", [t, 0, 0], [0, 0, 0, 1])
        w.write_pointcloud2("/points", T0, "lidar", empty)
        w.write_pointcloud2("/points", T0 + 10**8, "lidar", _cloud())
    src = BagSource(q)
    with pytest.warns(UserWarning, match="1 of 2 clouds were empty"):
        rays = src.all_rays()
    assert len(rays) == 40 and src.describe()["counts"]["empty_clouds"] == 1


def test_io_bad_all_nan_clouds(tmp_path):
    p = _bag(tmp_path / "a.bag", cloud=lambda seed: _cloud(seed=seed, nan=True))
    msg = _err(p)
    assert "all 120 points are NaN/Inf (120)" in msg


def test_io_bad_float32_absolute_times(tmp_path):
    """Absolute epoch times in a float32 field resolve ~128 s: refused rather than mis-de-skewed."""
    def cloud(seed):
        c = _cloud(seed=seed)
        c["time"] = (T0 * 1e-9 + c["time"].astype(np.float64)).astype(np.float32)
        return c

    p = _bag(tmp_path / "a.bag", cloud=cloud)
    msg = _err(p)
    assert "absolute times" in msg and "float32" in msg
    assert len(BagSource(p, time_field=None).all_rays()) == 120


def test_io_bad_cli_reports_one_message(tmp_path, capsys):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    assert main(["bag-info", str(junk)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ftjax bag-info: error:") and "truncated or corrupted" in err and "Traceback" not in err
