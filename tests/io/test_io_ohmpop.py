"""PLY cloud + trajectory -> rays with ohmpop conventions."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.io.ohmpop import PlyCloudRays, auto_return_numbers
from ftjax.io.ply import write_ply
from ftjax.io.trajectory import Trajectory
from ftjax.mapping.rays import RayBatch


def _traj_file(tmp_path, quats=True):
    # sensor moves (t, 2t, 1) over t in [0, 8]; orientations spin about z (they must NOT affect ohmpop origins)
    p = tmp_path / "traj.txt"
    lines = ["%time x y z qx qy qz qw"] if quats else ["time x y z"]
    for t in [0.0, 2.0, 4.0, 8.0]:
        q = f" 0 0 {np.sin(t / 4):.17g} {np.cos(t / 4):.17g}" if quats else ""
        lines.append(f"{t} {t} {2 * t} 1{q}")
    p.write_text("\n".join(lines) + "\n")
    return p


def _cloud(tmp_path, times, rn=None, binary=True, name="cloud.ply", xyz=None, time_name="time"):
    n = len(times)
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(n, 3)) * 4 if xyz is None else xyz
    xyz[:, 2] = xyz[:, 2].astype(np.float32)  # z is stored as float32 below: a float field of another width
    f = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2].astype(np.float32), time_name: np.asarray(times, float),
         "intensity": np.arange(n, dtype=np.float32)}
    if rn is not None:
        f["return_number"] = np.asarray(rn, np.uint8)
    p = tmp_path / name
    write_ply(p, f, binary=binary)
    return p, xyz


@pytest.mark.parametrize("binary", [True, False])
def test_origins_are_interpolated_positions(tmp_path, binary):
    times = np.array([0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0])
    ply, xyz = _cloud(tmp_path, times, binary=binary)
    src = PlyCloudRays(ply, _traj_file(tmp_path))
    assert not src.uses_return_numbers
    rays = RayBatch.concatenate(list(src.ray_batches()))
    # the trajectory is linear in t, so the interpolated positions are (t, 2t, 1), exact at these dyadic times
    np.testing.assert_array_equal(rays.origins, np.stack([times, 2 * times, np.ones_like(times)], 1))
    np.testing.assert_array_equal(rays.samples[:, :2], xyz[:, :2])
    np.testing.assert_array_equal(rays.samples[:, 2], xyz[:, 2].astype(np.float32))
    np.testing.assert_array_equal(rays.time, times)
    np.testing.assert_array_equal(rays.intensity, np.arange(7))
    assert src.stats.rays == 7 and src.stats.rejected == 0
    assert "7 points" in src.describe()


def test_secondary_returns_start_at_previous_point_across_batches(tmp_path):
    times = np.array([1.0, 1.0, 2.0, 3.0, 3.0, 3.0, 4.0])
    rn = np.array([0, 1, 0, 0, 1, 2, 0])
    ply, xyz = _cloud(tmp_path, times, rn)
    src = PlyCloudRays(ply, _traj_file(tmp_path))
    assert src.uses_return_numbers  # -> exclude-origin on every ray, as ohmpop does
    batches = list(src.ray_batches(max_rays=3))  # secondary at index 4 = second of batch 2: boundary at 3
    assert [len(b) for b in batches] == [3, 3, 1]
    rays = RayBatch.concatenate(batches)
    exp = np.stack([times, 2 * times, np.ones(7)], 1)
    exp[rn > 0] = xyz[np.flatnonzero(rn > 0) - 1]
    np.testing.assert_array_equal(rays.origins, exp)
    np.testing.assert_array_equal(rays.return_number, rn)
    assert src.stats.secondary == 3
    # boundary exactly before a secondary: batch of 4 puts index 4 first in batch 2
    src2 = PlyCloudRays(ply, _traj_file(tmp_path))
    rays2 = RayBatch.concatenate(list(src2.ray_batches(max_rays=4)))
    np.testing.assert_array_equal(rays2.origins, exp)
    # return numbers ignored on request
    src3 = PlyCloudRays(ply, _traj_file(tmp_path), return_number="none")
    assert not src3.uses_return_numbers
    r3 = RayBatch.concatenate(list(src3.ray_batches()))
    np.testing.assert_array_equal(r3.origins, np.stack([times, 2 * times, np.ones(7)], 1))


def test_auto_return_numbers(tmp_path):
    t = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(auto_return_numbers(t), [0, 1, 2, 0, 1, 0])
    np.testing.assert_array_equal(auto_return_numbers(t[3:], prev_time=2.0, prev_rn=0), [1, 2, 0])
    ply, xyz = _cloud(tmp_path, t)
    src = PlyCloudRays(ply, _traj_file(tmp_path), return_number="auto")
    rays = RayBatch.concatenate(list(src.ray_batches(max_rays=4)))
    np.testing.assert_array_equal(rays.return_number, [0, 1, 2, 0, 1, 0])
    np.testing.assert_array_equal(rays.origins[1], xyz[0])
    np.testing.assert_array_equal(rays.origins[4], xyz[3])


def test_rejections_are_counted(tmp_path):
    times = np.array([-1.0, 0.0, 4.0, np.nan, 9.0, 5.0, 5.0])
    rn = np.array([1, 0, 0, 0, 0, 0, 1])
    xyz = np.random.default_rng(0).normal(size=(7, 3))
    xyz[5, 1] = np.inf  # the primary is bad; its secondary then starts at a non-finite point too
    ply, _ = _cloud(tmp_path, times, rn, xyz=xyz)
    src = PlyCloudRays(ply, _traj_file(tmp_path))
    rays = RayBatch.concatenate(list(src.ray_batches()))
    s = src.stats
    assert (s.points, s.rays) == (7, 2)
    assert s.rejected_orphan_secondary == 1          # index 0: a secondary with no previous point
    assert s.rejected_out_of_span == 1               # index 4: t = 9 > 8
    assert s.rejected_nonfinite == 3                 # index 3 (time NaN), 5 (y inf), 6 (origin = point 5)
    assert [i for i, _ in s.first_rejected] == [0, 3, 4, 5, 6]
    np.testing.assert_array_equal(rays.time, [0.0, 4.0])
    # a small tolerance admits t = 9 by extrapolating the last segment
    src2 = PlyCloudRays(ply, _traj_file(tmp_path), extrapolate=1.5)
    r2 = RayBatch.concatenate(list(src2.ray_batches()))
    np.testing.assert_array_equal(r2.origins[-1], [9.0, 18.0, 1.0])


def test_all_points_outside_span_is_an_error(tmp_path):
    ply, _ = _cloud(tmp_path, np.array([100.0, 101.0]))
    with pytest.raises(InputError, match=r"none of its 2 points could be used: their times \('time'\) span 100.0 "
                                         r"\.\. 101.0 s.*0.0 \.\. 8.0 s; check that the cloud and the trajectory"):
        PlyCloudRays(ply, _traj_file(tmp_path))  # found up front, before any map work
    # the time range overlaps the trajectory but no single point is inside: found at the end of the stream
    ply2, _ = _cloud(tmp_path, np.array([-1.0, 9.0]), name="c2.ply")
    src = PlyCloudRays(ply2, _traj_file(tmp_path))
    with pytest.raises(InputError, match="none of its 2 points could be used .2 outside.*share a clock"):
        list(src.ray_batches())


def test_field_aliases_and_missing_fields(tmp_path):
    ply, _ = _cloud(tmp_path, np.array([1.0, 2.0]), time_name="GPS_Time")
    src = PlyCloudRays(ply, Trajectory(np.array([0.0, 8]), np.zeros((2, 3))))
    assert src.time_field == "GPS_Time" and src.intensity_field == "intensity"
    assert len(RayBatch.concatenate(list(src.ray_batches()))) == 2
    p = tmp_path / "nt.ply"
    write_ply(p, {"x": np.zeros(2), "y": np.zeros(2), "z": np.zeros(2)})
    with pytest.raises(InputError, match="no time field"):
        PlyCloudRays(p, _traj_file(tmp_path))
    q = tmp_path / "nz.ply"
    write_ply(q, {"x": np.zeros(2), "y": np.zeros(2), "time": np.zeros(2)})
    with pytest.raises(InputError, match=r"no field\(s\) \['z'\]"):
        PlyCloudRays(q, _traj_file(tmp_path))
    with pytest.raises(InputError, match="return_number must be"):
        PlyCloudRays(ply, _traj_file(tmp_path), return_number="yes")
