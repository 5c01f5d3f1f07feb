"""LfE collision map: hand-computed cases and a sequential reference loop (the reference's update, event by event)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ftjax.errors import InputError
from ftjax.labels import (LFE_PRESETS, LfeConfig, RobotEvents, TeState, box_points, collision_map,
                          count_experience, fuse_counts, fuse_labels, lfe_log_odds, read_semantic_trajectory,
                          select_events, write_semantic_trajectory)

RES = 0.1
ID = [0.0, 0.0, 0.0, 1.0]
# a 3 x 2 x 1-point box: x in {0, .1, .2}, y in {0, .1}, z = 0; at pose (0.05, 0.05, 0.05) every point is a
# voxel centre, so the keys are x 0..2, y 0..1, z 0 with no rounding ambiguity
SMALL = (0.0, 0.0, 0.0, 0.2, 0.1, 0.0)
CFG = LfeConfig(robot_bbox=SMALL, collision_bbox=SMALL)


def sig(l):
    return 1.0 / (1.0 + np.exp(-l))


def logit(p):
    return np.log(p / (1 - p))


def ev(poses, states, quats=None, times=None):
    n = len(poses)
    return RobotEvents(np.arange(n, dtype=float) if times is None else times, poses,
                       [ID] * n if quats is None else quats, states)


def as_dict(cm):
    return {tuple(k): (int(f), int(c)) for k, f, c in zip(cm.keys, cm.n_free, cm.n_col)}


def test_box_points_inclusive():
    p = box_points(SMALL, RES)
    assert p.shape == (6, 3)
    np.testing.assert_allclose(np.unique(p[:, 0]), [0.0, 0.1, 0.2])
    # the default boxes: robot x -0.8..0.2 (11), y -0.35..0.35 (8), z -0.5..0.8 (14); collision x 0.2..0.4 (3)
    assert len(box_points(LfeConfig().robot_bbox, RES)) == 11 * 8 * 14
    assert len(box_points(LfeConfig().collision_bbox, RES)) == 3 * 8 * 14


def test_one_free_pose():
    cm = collision_map(ev([[0.05, 0.05, 0.05]], [1]), CFG, RES)
    assert as_dict(cm) == {(x, y, 0): (1, 0) for x in range(3) for y in range(2)}
    lab = fuse_counts(cm.n_free, cm.n_col, np.full(6, -1), CFG)
    np.testing.assert_allclose(lab.label_prob, 0.55, rtol=1e-12)
    assert np.all(lab.label == 1) and np.all(lab.label_obs == 1)
    assert np.all(lab.state == TeState.UNKNOWN)  # 0.35 <= 0.55 < 0.65


def test_one_collision():
    cm = collision_map(ev([[0.05, 0.05, 0.05]], [0]), CFG, RES)
    assert as_dict(cm) == {(x, y, 0): (0, 1) for x in range(3) for y in range(2)}
    lab = fuse_counts(cm.n_free, cm.n_col, np.full(6, -1), CFG)
    np.testing.assert_allclose(lab.label_prob, 0.05, rtol=1e-12)
    assert np.all(lab.label == 0) and np.all(lab.state == TeState.COLLISION)


def test_rotated_pose_quarter_turn():
    s = np.sqrt(0.5)
    cm = collision_map(ev([[0.05, 0.05, 0.05]], [1], quats=[[0, 0, s, s]]), CFG, RES)
    # yaw +90 deg: (x, y) -> (-y, x): x' in {0.05, -0.05} -> keys {0, -1}; y' in {.05, .15, .25} -> {0, 1, 2}
    assert set(as_dict(cm)) == {(x, y, 0) for x in (-1, 0) for y in range(3)}


def test_overlapping_boxes():
    # two free poses 0.1 m apart in x, and one collision at the second pose
    cm = collision_map(ev([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.15, 0.05, 0.05]], [1, 1, 0]), CFG, RES)
    d = as_dict(cm)
    assert d[(0, 0, 0)] == (1, 0) and d[(1, 1, 0)] == (2, 1) and d[(3, 0, 0)] == (1, 1)
    lab = fuse_counts(cm.n_free, cm.n_col, np.full(len(cm.n_free), -1), CFG)
    p = dict(zip(map(tuple, cm.keys), lab.label_prob))
    # hand computation: x=1,2: two free + one collision: 0.55^2 0.05 / (0.55^2 0.05 + 0.45^2 0.95)
    want = 0.55 ** 2 * 0.05 / (0.55 ** 2 * 0.05 + 0.45 ** 2 * 0.95)
    np.testing.assert_allclose(p[(1, 0, 0)], want, rtol=1e-12)
    # x=3: one free + one collision
    np.testing.assert_allclose(p[(3, 1, 0)], 0.55 * 0.05 / (0.55 * 0.05 + 0.45 * 0.95), rtol=1e-12)
    np.testing.assert_allclose(p[(0, 1, 0)], 0.55, rtol=1e-12)


def test_same_voxel_twice_in_one_event():
    # yaw 45 deg: a 4 x 4 grid of points 0.1 m apart lands on a finer diagonal lattice, so some voxels receive
    # two points of the same event and are updated twice (reference behaviour)
    s = np.sin(np.pi / 8)
    c = np.cos(np.pi / 8)
    box = (0.0, 0.0, 0.0, 0.3, 0.3, 0.0)
    cfg = LfeConfig(robot_bbox=box, collision_bbox=box)
    t = np.array([0.013, 0.027, 0.05])  # off the voxel faces, so float rounding cannot move a point
    cm = collision_map(ev([t], [1], quats=[[0, 0, s, c]]), cfg, RES)
    assert int(cm.n_free.sum()) == 16 and len(cm.keys) < 16
    pts = box_points(box, RES)
    yaw = np.pi / 4
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    world = np.column_stack([pts[:, :2] @ rot.T, pts[:, 2]]) + t
    u, n = np.unique(np.floor(world / RES).astype(int), axis=0, return_counts=True)
    assert n.max() == 2
    assert as_dict(cm) == {tuple(k): (int(m), 0) for k, m in zip(u, n)}


def test_priors_reapplied_every_update():
    # voxel A: hand TR + 1 collision; B: hand NTE + 2 free; C: hand TR only; D: nothing
    hs = np.array([1, 0, 1, -1])
    nf = np.array([0, 2, 0, 0])
    nc = np.array([1, 0, 0, 0])
    lab = fuse_counts(nf, nc, hs, CFG)
    a = 0.7 * 0.7 * 0.05 / (0.7 * 0.7 * 0.05 + 0.3 * 0.3 * 0.95)  # prior, then (update + prior)
    b = 0.3 ** 3 * 0.55 ** 2 / (0.3 ** 3 * 0.55 ** 2 + 0.7 ** 3 * 0.45 ** 2)
    np.testing.assert_allclose(lab.label_prob, [a, b, 0.7, -1.0], rtol=1e-12)
    np.testing.assert_array_equal(lab.label, [0, 0, 1, -1])
    np.testing.assert_array_equal(lab.label_obs, [1, 1, 0, 0])
    np.testing.assert_array_equal(lab.state, [TeState.COLLISION, TeState.COLLISION, TeState.UNKNOWN,
                                              TeState.UNINITIALIZED])
    fixed = fuse_counts(nf, nc, hs, CFG.replace(fixed_map_prior=True))
    a_fixed = 0.7 * 0.05 / (0.7 * 0.05 + 0.3 * 0.95)
    b_fixed = 0.3 * 0.55 ** 2 / (0.3 * 0.55 ** 2 + 0.7 * 0.45 ** 2)
    np.testing.assert_allclose(fixed.label_prob, [a_fixed, b_fixed, 0.7, -1.0], rtol=1e-12)


def sequential_reference(events, hand, cfg, res):
    """The reference's per-event, per-point update on a dict (ProbTeLabler semantics)."""
    lmap = {}
    for k, s in hand.items():
        lmap[k] = logit(cfg.te_prior_prob if s == 1 else cfg.nte_prior_prob)
    for t, p, q, s in zip(events.times, events.positions, events.quaternions, events.states):
        if s < 0:
            continue
        box = cfg.robot_bbox if s == 1 else cfg.collision_bbox
        x, y, z, w = q
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        for pt in box_points(box, res):
            key = tuple(int(v) for v in np.floor((r @ pt + p) / res))
            prior = 0.0
            if key in hand:
                prior = logit(cfg.te_prior_prob if hand[key] == 1 else cfg.nte_prior_prob)
            upd = logit(cfg.te_update if s == 1 else cfg.nte_update)
            if cfg.fixed_map_prior:
                prior = 0.0
            lmap[key] = lmap.get(key, 0.0) + upd + prior
    return lmap


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.booleans())
def test_matches_sequential_reference(seed, fixed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 6))
    pos = rng.uniform(-0.5, 0.5, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    states = rng.integers(-1, 2, n)
    box_f = (-0.3, -0.2, -0.1, 0.1, 0.2, 0.1)
    box_c = (0.1, -0.2, -0.1, 0.3, 0.2, 0.1)
    cfg = LfeConfig(robot_bbox=box_f, collision_bbox=box_c, fixed_map_prior=fixed)
    events = RobotEvents(np.arange(n, dtype=float), pos, q, states)
    cm = collision_map(events, cfg, RES)
    hand = {tuple(k): int(rng.integers(0, 2)) for k in cm.keys[rng.random(len(cm.keys)) < 0.3]}
    hand[(50, 50, 50)] = 1  # a hand label the robot never touched
    keys = np.concatenate([cm.keys, [[50, 50, 50]]])
    hs = np.array([hand.get(tuple(k), -1) for k in keys])
    nf, nc = count_experience(keys, events, cfg, RES)
    l = np.asarray(lfe_log_odds(nf, nc, hs, cfg))
    ref = sequential_reference(events, hand, cfg, RES)
    want = np.array([ref[tuple(k)] for k in keys])
    np.testing.assert_allclose(l, want, rtol=1e-12, atol=1e-12)


def test_select_events_min_interval():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.31, 0.5, 0.7])
    s = np.array([1, 1, -1, 1, 0, 1, 0])
    e = RobotEvents(t, np.zeros((7, 3)), [ID] * 7, s)
    sel = select_events(e, 0.15)
    # 0.0 taken; 0.2 passes the gate but is a skip (and resets it); 0.3/0.31 too close to 0.2; 0.5, 0.7 taken
    np.testing.assert_allclose(sel.times, [0.0, 0.5, 0.7])
    np.testing.assert_array_equal(sel.states, [1, 1, 0])


def test_fuse_labels_applies_min_interval():
    e = ev([[0.05, 0.05, 0.05]] * 3, [1, 1, 1], times=np.array([0.0, 0.05, 0.2]))
    keys = np.array([[0, 0, 0], [9, 9, 9]])
    lab = fuse_labels(keys, RES, CFG, events=e)
    np.testing.assert_array_equal(lab.n_free, [2, 0])
    np.testing.assert_allclose(lab.label_prob, [sig(2 * logit(0.55)), -1.0], rtol=1e-12)
    np.testing.assert_array_equal(lab.label, [1, -1])


def test_events_validation():
    with pytest.raises(InputError, match="non-decreasing"):
        RobotEvents([1.0, 0.0], np.zeros((2, 3)), [ID, ID], [1, 1])
    with pytest.raises(InputError, match="states"):
        RobotEvents([0.0], np.zeros((1, 3)), [ID], [2])
    with pytest.raises(InputError, match="finite"):
        RobotEvents([0.0], [[np.nan, 0, 0]], [ID], [1])
    with pytest.raises(InputError, match="between 0 and 1"):
        LfeConfig(te_update=1.0)


def test_semantic_trajectory_roundtrip(tmp_path):
    s = np.sqrt(0.5)
    e = RobotEvents([0.0, 0.5], [[1, 2, 3], [4, 5, 6]], [[0, 0, s, s], ID], [0, -1])
    p = tmp_path / "traj.txt"
    write_semantic_trajectory(p, e)
    assert p.read_text().startswith("%time x y z qw qx qy qz label")
    r = read_semantic_trajectory(p)
    np.testing.assert_allclose(r.positions, e.positions)
    np.testing.assert_allclose(r.quaternions, e.quaternions, atol=1e-8)
    np.testing.assert_array_equal(r.states, [0, -1])
    (tmp_path / "bad.txt").write_text("0 1 2 3 1 0 0 0 5\n")
    with pytest.raises(InputError, match="bad.txt"):
        read_semantic_trajectory(tmp_path / "bad.txt")


def test_presets_are_valid():
    assert LFE_PRESETS["paper"] == LfeConfig()
    assert LFE_PRESETS["offline_labeller"].nte_prior_prob == 0.25
