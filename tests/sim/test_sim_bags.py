"""Simulated drive -> ROS1 / ROS2 bags -> read back: identical points, poses, transforms and collision states;
BagSource's de-skewed rays equal the simulator's own rays; the `ftjax simulate` command."""
import numpy as np
import pytest

from ftjax import cli
from ftjax.io.bags import open_bag
from ftjax.io.bag_source import BagSource
from ftjax.io.pointcloud2 import decode_pointcloud2, stamp_to_ns
from ftjax.sim import make_world, plan_path, recording_rays, simulate, write_recording_bag
from ftjax.sim.recording import POINT_FIELDS


@pytest.fixture(scope="module")
def rec():
    w = make_world(1, size=(12.0, 12.0))
    return simulate(w, plan_path(w, 1, 0.5), 0.5, seed=1)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bag_round_trip(rec, tmp_path, fmt):
    path = tmp_path / ("sim.bag" if fmt == "ros1" else "sim_ros2")
    write_recording_bag(rec, path, fmt)
    clouds, odoms, tfs, states = [], [], [], []
    with open_bag(path) as bag:
        assert set(bag.topics) == {"/velodyne_points", "/odom", "/tf", "/collision_state"}
        last = -1
        for topic, _, log_ns, msg in bag.messages():
            assert log_ns >= last
            last = log_ns
            if topic == "/velodyne_points":
                clouds.append((stamp_to_ns(msg.header.stamp), msg.header.frame_id, decode_pointcloud2(msg)))
            elif topic == "/odom":
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                odoms.append((stamp_to_ns(msg.header.stamp), msg.header.frame_id, msg.child_frame_id,
                              [p.x, p.y, p.z], [q.x, q.y, q.z, q.w]))
            elif topic == "/tf":
                tfs.append([(t.header.frame_id, t.child_frame_id, t.transform.rotation.z) for t in msg.transforms])
            else:
                states.append((log_ns, msg.data))
    assert len(clouds) == rec.n_scans
    for k, (stamp, frame, fields) in enumerate(clouds):
        assert stamp == rec.stamp_ns(rec.scan_stamps[k]) and frame == "lidar"
        want = rec.scan(k)
        assert list(fields) == list(POINT_FIELDS)
        for name in POINT_FIELDS:
            assert fields[name].dtype == want[name].dtype
            np.testing.assert_array_equal(fields[name], want[name])
    drv = rec.drive
    assert len(odoms) == len(drv.times)
    np.testing.assert_array_equal([o[0] for o in odoms], rec.stamp_ns(drv.times))
    assert {(o[1], o[2]) for o in odoms} == {("odom", "base_link")}
    np.testing.assert_array_equal(np.array([o[3] for o in odoms]), drv.positions)
    np.testing.assert_array_equal(np.array([o[4] for o in odoms]), drv.quats)
    assert len(tfs) == len(drv.times)
    assert {(a, b) for tf in tfs for a, b, _ in tf} == {("odom", "base_link"), ("base_link", "lidar")}
    np.testing.assert_array_equal([s for _, s in states], drv.states)
    np.testing.assert_array_equal([t for t, _ in states], rec.stamp_ns(drv.state_times))


def test_bag_source_reproduces_the_simulated_rays(rec, tmp_path):
    path = tmp_path / "sim.bag"
    write_recording_bag(rec, path, "ros1")
    src = BagSource(path)
    got = src.all_rays()
    want = recording_rays(rec)
    assert len(got) == len(want)
    np.testing.assert_allclose(got.time - rec.t0_ns * 1e-9, want.time, atol=1e-6)   # absolute vs from start
    np.testing.assert_array_equal(got.return_number, want.return_number)
    np.testing.assert_allclose(got.samples, want.samples, atol=1e-5)
    np.testing.assert_allclose(got.origins, want.origins, atol=1e-5)
    np.testing.assert_array_equal(got.intensity, want.intensity)


def test_write_refuses_to_overwrite_and_leaves_nothing_on_error(rec, tmp_path):
    from ftjax.errors import InputError

    path = tmp_path / "a.bag"
    write_recording_bag(rec, path, "ros1")
    with pytest.raises(InputError):
        write_recording_bag(rec, path, "ros1")
    with pytest.raises(InputError):
        write_recording_bag(rec, tmp_path / "b.bag", "ros3")
    assert not (tmp_path / "b.bag").exists()


def test_simulate_command(tmp_path, capsys):
    out = tmp_path / "runs" / "forest.bag"
    argv = ["simulate", "--seed", "1", "--out", str(out), "--duration", "0.3", "--scene-size", "12", "--quiet"]
    assert cli.main(argv) == 0
    assert out.is_file()
    summary = capsys.readouterr().out
    assert '"scans": 3' in summary
    with open_bag(out) as bag:
        assert bag.topics["/velodyne_points"].count == 3
    assert cli.main(argv) == 2                      # exists: refuses without --overwrite
    assert "already exists" in capsys.readouterr().err
    assert cli.main(argv + ["--overwrite"]) == 0
    assert cli.main(["simulate", "--out", str(tmp_path / "x"), "--scene-size", "2"]) == 2
    assert cli.main(["simulate", "--out", str(tmp_path / "r2"), "--format", "ros2-sqlite3", "--duration", "0.1",
                     "--scene-size", "12", "--seed", "1", "--quiet"]) == 0
    assert (tmp_path / "r2" / "metadata.yaml").is_file()
