"""BagWriter -> open_bag round trips in every format, bag_info, and the `ftjax bag-info` command."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ftjax.cli import main
from ftjax.errors import InputError
from ftjax.io.bags import FORMATS, BagWriter, bag_format, bag_info, is_bag, open_bag
from ftjax.io.pointcloud2 import decode_pointcloud2, stamp_to_ns

T0 = 1_700_000_000_000_000_000  # ns


def _name(fmt):
    return "drive.bag" if fmt == "ros1" else "drive"


def _clouds(rng, k=3, n=50):
    out = []
    for i in range(k):
        out.append({"x": rng.normal(size=n).astype(np.float32), "y": rng.normal(size=n).astype(np.float32),
                    "z": rng.normal(size=n).astype(np.float32), "intensity": rng.uniform(0, 255, n).astype(np.float32),
                    "ring": rng.integers(0, 16, n).astype(np.uint16),
                    "time": np.sort(rng.uniform(0, 0.1, n)).astype(np.float32),
                    "return_number": rng.integers(0, 2, n).astype(np.uint8)})
    return out


@pytest.mark.parametrize("fmt", FORMATS)
def test_io_bags_roundtrip_identical(tmp_path, fmt):
    rng = np.random.default_rng(3)
    clouds = _clouds(rng)
    poses = [(rng.normal(size=3), (lambda q: q / np.linalg.norm(q))(rng.normal(size=4))) for _ in clouds]
    path = tmp_path / _name(fmt)
    with BagWriter(path, fmt) as w:
        w.write_tf(T0, [("base_link", "lidar", [0.1, 0.0, 0.5], [0, 0, 0, 1])], static=True)
        for i, (c, (p, q)) in enumerate(zip(clouds, poses)):
            stamp = T0 + i * 100_000_000
            w.write_odometry("/odom", stamp, "odom", "base_link", p, q)
            w.write_tf(stamp, [("odom", "base_link", p, q)])
            w.write_pointcloud2("/points", stamp, "lidar", c, log_ns=stamp + 100_000_000)
            w.write_int8("/collision", stamp, i - 1)
    assert is_bag(path) and bag_format(path) == fmt
    with open_bag(path) as b:
        assert {t: (i.msgtype, i.count) for t, i in b.topics.items()} == {
            "/tf_static": ("tf2_msgs/msg/TFMessage", 1), "/odom": ("nav_msgs/msg/Odometry", 3),
            "/tf": ("tf2_msgs/msg/TFMessage", 3), "/points": ("sensor_msgs/msg/PointCloud2", 3),
            "/collision": ("std_msgs/msg/Int8", 3)}
        assert b.start_ns == T0 and b.end_ns == T0 + 300_000_000
        got = {"/points": [], "/odom": [], "/tf": [], "/tf_static": [], "/collision": []}
        for topic, _, log_ns, msg in b.messages():
            got[topic].append((log_ns, msg))
    for i, (log_ns, msg) in enumerate(got["/points"]):
        assert log_ns == T0 + (i + 1) * 100_000_000
        assert stamp_to_ns(msg.header.stamp) == T0 + i * 100_000_000 and msg.header.frame_id == "lidar"
        d = decode_pointcloud2(msg)
        assert list(d) == list(clouds[i])
        for k, v in clouds[i].items():
            assert d[k].dtype == v.dtype
            np.testing.assert_array_equal(d[k], v)
    for i, (_, msg) in enumerate(got["/odom"]):
        p, q = poses[i]
        assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
        pp = msg.pose.pose
        np.testing.assert_array_equal([pp.position.x, pp.position.y, pp.position.z], p)
        np.testing.assert_array_equal([pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w], q)
        tr = got["/tf"][i][1].transforms[0]
        assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
        assert stamp_to_ns(tr.header.stamp) == T0 + i * 100_000_000
        np.testing.assert_array_equal([tr.transform.translation.x, tr.transform.translation.y,
                                       tr.transform.translation.z], p)
    st = got["/tf_static"][0][1].transforms[0]
    assert (st.header.frame_id, st.child_frame_id, st.transform.translation.z) == ("base_link", "lidar", 0.5)
    assert [m.data for _, m in got["/collision"]] == [-1, 0, 1]


def test_io_bags_writer_refuses_overwrite_and_cleans_up_on_error(tmp_path):
    p = tmp_path / "a.bag"
    with BagWriter(p) as w:
        w.write_int8("/c", T0, 1)
    with pytest.raises(InputError, match="already exists"):
        BagWriter(p)
    with BagWriter(p, overwrite=True) as w:
        w.write_int8("/c", T0, 2)
    with open_bag(p) as b:
        assert [m.data for *_, m in b.messages()] == [2]
    for fmt in FORMATS:
        q = tmp_path / ("half.bag" if fmt == "ros1" else f"half_{fmt}")
        with pytest.raises(RuntimeError):
            with BagWriter(q, fmt) as w:
                w.write_int8("/c", T0, 1)
                raise RuntimeError("simulated failure mid-recording")
        assert not q.exists(), f"{fmt}: a half-written bag was left behind"
    with pytest.raises(InputError, match="out of range"):
        with BagWriter(tmp_path / "b.bag") as w:
            w.write_int8("/c", T0, 300)
    assert not (tmp_path / "b.bag").exists()
    with pytest.raises(InputError, match="unknown format"):
        BagWriter(tmp_path / "c.bag", fmt="ros3")
    with pytest.raises(InputError, match="NaN"):
        with BagWriter(tmp_path / "d.bag") as w:
            w.write_odometry("/odom", T0, "odom", "base", [np.nan, 0, 0], [0, 0, 0, 1])


def test_io_bags_is_bag(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    assert not is_bag(tmp_path / "notes.txt") and not is_bag(tmp_path / "missing.bag") and not is_bag(tmp_path)
    p = tmp_path / "x"
    with BagWriter(p, "ros2-mcap") as w:
        w.write_int8("/c", T0, 1)
    assert is_bag(p) and is_bag(p / "x.mcap")
    with open_bag(p / "x.mcap") as b:  # the storage file of a ROS2 bag opens its folder
        assert b.topics["/c"].count == 1


def _small_bag(tmp_path, fmt="ros1", n_topics=1):
    rng = np.random.default_rng(5)
    path = tmp_path / _name(fmt)
    with BagWriter(path, fmt) as w:
        w.write_tf(T0, [("base_link", "lidar", [0, 0, 1], [0, 0, 0, 1])], static=True)
        for i, c in enumerate(_clouds(rng, k=2, n=20)):
            for j in range(n_topics):
                w.write_pointcloud2(f"/points{j}" if n_topics > 1 else "/points", T0 + i * 10**8, "lidar", c)
    return path


def test_io_bags_bag_info_and_cli(tmp_path, capsys):
    path = _small_bag(tmp_path)
    info = bag_info(path)
    assert info["format"] == "ros1" and info["message_count"] == 3
    assert abs(info["duration_s"] - 0.1) < 1e-12
    assert {t["topic"]: t["count"] for t in info["topics"]} == {"/tf_static": 1, "/points": 2}
    assert info["clouds"]["/points"]["fields"][:3] == ["x:float32", "y:float32", "z:float32"]
    wu = info["would_use"]
    assert wu["topic"] == "/points" and wu["poses"]["source"] == "tf" and wu["poses"]["static"]
    assert wu["poses"]["map_frame"] == "base_link" and wu["dual"] == "fields:return_number" and wu["exclude_origin"]
    assert main(["bag-info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/points" in out and "tf (base_link -> lidar" in out and "exclude_origin = True" in out
    assert main(["bag-info", "--json", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["would_use"]["topic"] == "/points"


def test_io_bags_bag_info_lists_candidates(tmp_path, capsys):
    path = _small_bag(tmp_path, fmt="ros2-sqlite3", n_topics=2)
    info = bag_info(path)
    wu = info["would_use"]
    assert wu["candidates"] == ["/points0", "/points1"] and "choose one" in wu["error"]
    assert set(wu["per_topic"]) == {"/points0", "/points1"}
    assert bag_info(path, topic="/points1")["would_use"]["topic"] == "/points1"
    assert main(["bag-info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "with --topic /points0" in out and "with --topic /points1" in out
    assert main(["bag-info", str(tmp_path / "nope.bag")]) == 2
    assert "no such bag" in capsys.readouterr().err
