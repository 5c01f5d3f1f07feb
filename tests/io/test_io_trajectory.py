"""Trajectory reading, interpolation (linear + SLERP) and the quaternion helpers."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ftjax.errors import InputError
from ftjax.io.rotations import (matrix_to_quat, quat_conjugate, quat_multiply, quat_normalize, quat_rotate,
                                quat_to_matrix, slerp)
from ftjax.io.trajectory import Trajectory, read_trajectory_txt, write_trajectory_txt


def _axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([np.sin(angle / 2) * axis, [np.cos(angle / 2)]])


def _slerp_by_power(q0, q1, a):
    """Independent SLERP: q0 ⊗ (q0* ⊗ q1)^a via the axis-angle of the relative rotation."""
    rel = quat_multiply(quat_conjugate(q0), q1)
    if rel[3] < 0:
        rel = -rel  # shortest arc
    ang = 2 * np.arctan2(np.linalg.norm(rel[:3]), rel[3])
    if ang < 1e-12:
        return q0
    return quat_multiply(q0, _axis_angle(rel[:3], a * ang))


def _rodrigues(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


unit = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)


@settings(max_examples=60, deadline=None)
@given(unit, unit, st.floats(0, 1))
def test_slerp_matches_power_formula(a, b, alpha):
    q0, q1 = quat_normalize(np.array(a)), quat_normalize(np.array(b))
    got = slerp(q0, q1, alpha)
    ref = _slerp_by_power(q0, q1, alpha)
    # q and -q are the same rotation: compare rotation matrices
    np.testing.assert_allclose(quat_to_matrix(got), quat_to_matrix(ref), atol=1e-9)
    assert abs(np.linalg.norm(got) - 1) < 1e-12


def test_slerp_endpoints_shortest_arc_and_constant_speed():
    q0 = _axis_angle([0, 0, 1], 0.0)
    q1 = -_axis_angle([0, 0, 1], np.pi / 2)  # same rotation as +90°, opposite hemisphere
    mid = slerp(q0, q1, 0.5)
    np.testing.assert_allclose(quat_to_matrix(mid), _rodrigues([0, 0, 1], np.pi / 4), atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(slerp(q0, q1, 1.0)), quat_to_matrix(q1), atol=1e-12)
    al = np.linspace(0, 1, 7)
    qs = slerp(np.tile(q0, (7, 1)), np.tile(q1, (7, 1)), al)
    ang = 2 * np.arctan2(np.linalg.norm(qs[:, :3], axis=1), np.abs(qs[:, 3]))
    np.testing.assert_allclose(ang, al * np.pi / 2, atol=1e-12)
    # nearly identical rotations: the lerp fallback stays unit and between the two
    q2 = _axis_angle([1, 0, 0], 1e-12)
    assert abs(np.linalg.norm(slerp(q0, q2, 0.3)) - 1) < 1e-15


def test_rotation_helpers_against_rodrigues():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(20, 3))
    angles = rng.uniform(-np.pi, np.pi, 20)
    q = np.stack([_axis_angle(a, t) for a, t in zip(axes, angles)])
    R = np.stack([_rodrigues(a, t) for a, t in zip(axes, angles)])
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    v = rng.normal(size=(20, 3))
    np.testing.assert_allclose(quat_rotate(q, v), np.einsum("nij,nj->ni", R, v), atol=1e-12)
    # composition: rotate by b then a == rotate by a⊗b
    qb = q[::-1]
    np.testing.assert_allclose(quat_rotate(quat_multiply(q, qb), v), quat_rotate(q, quat_rotate(qb, v)), atol=1e-12)
    back = matrix_to_quat(R)
    np.testing.assert_allclose(quat_to_matrix(back), R, atol=1e-12)
    assert (back[:, 3] >= 0).all()


def _traj():
    t = np.array([0.0, 1.0, 3.0])
    p = np.array([[0.0, 0, 0], [1, 2, 3], [1, 2, 7]])
    q = np.stack([_axis_angle([0, 0, 1], 0), _axis_angle([0, 0, 1], np.pi / 2), _axis_angle([1, 0, 0], 0.4)])
    return Trajectory(t, p, q, source="unit")


def test_interpolate_positions_and_orientation():
    tr = _traj()
    t = np.array([0.0, 0.25, 1.0, 2.0, 3.0])
    pos, quat = tr.interpolate(t)
    np.testing.assert_allclose(pos, [[0, 0, 0], [0.25, 0.5, 0.75], [1, 2, 3], [1, 2, 5], [1, 2, 7]], atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(quat[1]), _rodrigues([0, 0, 1], np.pi / 8), atol=1e-12)
    np.testing.assert_array_equal(quat[2], tr.quats[1])  # a pose's own time gives that pose exactly
    np.testing.assert_array_equal(quat[4], tr.quats[2])
    world = tr.transform_points(np.array([1.0, 0.25]), np.array([[1.0, 0, 0], [1.0, 0, 0]]))
    np.testing.assert_allclose(world[0], [1, 3, 3], atol=1e-12)
    np.testing.assert_allclose(world[1], [0.25 + np.cos(np.pi / 8), 0.5 + np.sin(np.pi / 8), 0.75], atol=1e-12)


def test_interpolate_outside_span_errors_or_extrapolates():
    tr = _traj()
    with pytest.raises(InputError, match=r"cloud.ply: 2 of 3 times lie outside the trajectory unit.*span 0.0 \.\. 3.0"):
        tr.interpolate(np.array([-0.5, 1.0, 3.2]), source="cloud.ply")
    pos, _ = tr.interpolate(np.array([-0.1, 3.1]), extrapolate=0.2)
    np.testing.assert_allclose(pos, [[-0.1, -0.2, -0.3], [1, 2, 7.2]], atol=1e-12)
    with pytest.raises(InputError, match="non-finite"):
        tr.interpolate(np.array([np.nan]))
    assert tr.in_span(np.array([-1, 0, 3, 4])).tolist() == [False, True, True, False]


def test_trajectory_constructor_validates():
    with pytest.raises(InputError, match="at least 2"):
        Trajectory(np.array([0.0]), np.zeros((1, 3)))
    with pytest.raises(InputError, match="strictly increasing.*pose 2"):
        Trajectory(np.array([0.0, 1, 1]), np.zeros((3, 3)))
    with pytest.raises(InputError, match="norm"):
        Trajectory(np.array([0.0, 1]), np.zeros((2, 3)), np.zeros((2, 4)))
    tr = Trajectory(np.array([0.0, 1]), np.zeros((2, 3)))
    np.testing.assert_array_equal(tr.quats, [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_read_formats(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("%time x y z qx qy qz qw\n# comment\n0 0 0 0 0 0 0 1\n\n1.5 1 2 3 0 0 0.7071068 0.7071068 # end\n")
    tr = read_trajectory_txt(f)
    assert tr.source == str(f) and len(tr) == 2
    np.testing.assert_allclose(tr.positions[1], [1, 2, 3])
    assert abs(np.linalg.norm(tr.quats[1]) - 1) < 1e-15  # renormalised
    f2 = tmp_path / "b.csv"
    f2.write_text("time,x,y,z\n0,0,0,0\n1,1,1,1\n2,2,2,2\n")
    tr2 = read_trajectory_txt(f2)
    np.testing.assert_array_equal(tr2.times, [0, 1, 2])
    np.testing.assert_array_equal(tr2.quats[:, 3], 1)
    f3 = tmp_path / "c.txt"  # no header, whitespace
    f3.write_text("10 0 0 0\n11\t1 0 0\n")
    assert read_trajectory_txt(f3).span == (10.0, 11.0)
    f4 = tmp_path / "d.txt"  # header by name with a different quaternion order
    f4.write_text("timestamp x y z qw qx qy qz\n0 0 0 0 1 0 0 0\n1 0 0 0 0 0 0 1\n")
    tr4 = read_trajectory_txt(f4)
    np.testing.assert_allclose(tr4.quats, [[0, 0, 0, 1], [0, 0, 1, 0]])


def test_write_read_round_trip(tmp_path):
    tr = _traj()
    write_trajectory_txt(tmp_path / "t.txt", tr)
    back = read_trajectory_txt(tmp_path / "t.txt")
    np.testing.assert_array_equal(back.times, tr.times)
    np.testing.assert_array_equal(back.positions, tr.positions)
    np.testing.assert_allclose(back.quats, tr.quats, atol=1e-16)


@pytest.mark.parametrize("text, pattern", [
    ("0 0 0 0\n1 1 1\n", r":2: 3 columns, expected 4"),
    ("0 0 0\n1 1 1\n", r":1: 3 columns; a trajectory line is"),
    ("0 0 0 0\n1 1 x 1\n", r":2: column 3 is 'x', not a number"),
    ("0 0 0 0\n1 1 nan 1\n", r":2: NaN or Inf"),
    ("0 0 0 0\n1 1 inf 1\n", r":2: NaN or Inf"),
    ("0 0 0 0\n2 1 1 1\n1 1 1 1\n", r":3: time 1 goes back from .* \(line 2\)"),
    ("time x y z\n0 0 0 0\n0 1 1 1\n", r":3: time 0 repeats"),
    ("# only one\n0 0 0 0\n", r"at least 2 poses.*found 1"),
    ("", r"at least 2 poses.*found 0"),
    ("0 0 0 0 0 0 0 0\n1 0 0 0 0 0 0 1\n", r":1: a zero quaternion"),
    ("0 0 0 0 0 0 0 2\n1 0 0 0 0 0 0 1\n", r":1: a quaternion of norm 2"),
    ("time x y qw\n0 0 0 0\n1 1 1 1\n", r"lacks column\(s\) \['z'\]"),
    ("time x y z roll pitch yaw\n0 0 0 0 0 0 0\n1 1 1 1 0 0 0\n", r"header has 7 names"),
])
def test_read_errors_name_file_and_line(tmp_path, text, pattern):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(InputError, match=pattern) as e:
        read_trajectory_txt(f)
    assert str(f) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_trajectory_txt(tmp_path / "nope.txt")
