"""Synthetic dataset pieces: drive -> LfE events, simulated hand labels, labelling a simulated scene."""
from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest

from ftjax.data.synthetic import (SYNTHETIC_LFE, SyntheticConfig, drive_events, label_cloud, scene_timestamp,
                                  simulate_hand_labels)
from ftjax.errors import InputError
from ftjax.labels import box_points


def fake_drive():
    times = np.arange(101) / 100.0
    pos = np.column_stack([times, np.zeros(101), np.zeros(101)])
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (101, 1))
    st_t = np.round(np.arange(11) / 10.0, 9)
    st = np.ones(11, np.int8)
    st[5:8] = 0  # collision from t = 0.5 to 0.8
    return SimpleNamespace(times=times, positions=pos, quats=quats, state_times=st_t, states=st)


def test_drive_events_free_gated_and_collisions_kept():
    e = drive_events(fake_drive(), 0.15)
    free_t = e.times[e.states == 1]
    col_t = e.times[e.states == 0]
    np.testing.assert_allclose(col_t, [0.5, 0.7])  # 0.5, 0.6 (too close), 0.7
    # free poses only outside [0.5, 0.8), one per 0.15 s
    assert np.all((free_t < 0.5) | (free_t >= 0.8))
    assert np.all(np.diff(free_t) >= 0.15 - 1e-9)
    np.testing.assert_allclose(free_t[:4], [0.0, 0.15, 0.30, 0.45])
    # collision poses are the poses at the collision-state times
    np.testing.assert_allclose(e.positions[e.states == 0][:, 0], [0.5, 0.7])
    assert np.all(np.diff(e.times) >= 0)


class FakeWorld:
    def traversable(self, pts):
        return pts[:, 0] < 1.0


def test_simulated_hand_labels():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 2, 20000), np.zeros(20000), np.zeros(20000)])
    truth = (pts[:, 0] < 1.0).astype(np.int8)
    exact = simulate_hand_labels(FakeWorld(), pts, np.random.default_rng(1), 1.0, 0.0)
    np.testing.assert_array_equal(exact, truth)
    flipped = simulate_hand_labels(FakeWorld(), pts, np.random.default_rng(1), 1.0, 1.0)
    np.testing.assert_array_equal(flipped, 1 - truth)
    part = simulate_hand_labels(FakeWorld(), pts, np.random.default_rng(2), 0.3, 0.1)
    lab = part >= 0
    assert abs(lab.mean() - 0.3) < 0.02
    assert abs((part[lab] != truth[lab]).mean() - 0.1) < 0.02
    with pytest.raises(InputError):
        SyntheticConfig(hl_error_rate=2.0)


def test_scene_timestamp_format():
    ts = scene_timestamp(5, 3)
    assert re.fullmatch(r"\d{4}_\d\d_\d\d_\d\d_\d\d_\d\dZ", ts)
    assert ts == scene_timestamp(5, 3) and ts != scene_timestamp(5, 4)


def test_label_simulated_drive():
    """A real simulated drive with a collision: the voxels of the collision box at the collision pose are
    labelled non-traversable by LfE, and the voxels under the robot's free poses traversable."""
    from ftjax.sim.robot import drive, plan_path
    from ftjax.sim.world import make_world

    world = make_world(seed=3, size=(12.0, 12.0))
    drv = drive(world, plan_path(world, seed=3, duration=8.0), 8.0)
    assert drv.collisions, "this seed's short drive is chosen to contain a collision"
    cfg = SyntheticConfig(hl_fraction=0.0, lfe=SYNTHETIC_LFE)
    ev = drive_events(drv, cfg.lfe.min_update_interval)
    i = int(np.nonzero(ev.states == 0)[0][0])
    # the voxel keys of the collision box at that pose, and of the robot box at the first free pose
    from ftjax.io.rotations import quat_to_matrix

    def keys_of(box, j):
        r = quat_to_matrix(ev.quaternions[j])
        return np.floor((box_points(box, 0.1) @ r.T + ev.positions[j]) / 0.1).astype(np.int32)

    col_keys = np.unique(keys_of(cfg.lfe.collision_bbox, i), axis=0)
    free_keys = np.unique(keys_of(cfg.lfe.robot_bbox, 0), axis=0)
    free_keys = free_keys[~(free_keys[:, None, :] == col_keys[None]).all(-1).any(1)]
    keys = np.concatenate([col_keys, free_keys, [[1000, 1000, 1000]]])
    cloud = SimpleNamespace(keys=keys, coords=(keys + 0.5) * 0.1)
    lab = label_cloud(cloud, world, drv, cfg, np.random.default_rng(0))
    nc = len(col_keys)
    assert np.all(lab.label_obs[:-1] == 1) and lab.label[-1] == -1
    assert np.all(lab.n_col[:nc] > 0)
    # collision voxels never passed through by the robot afterwards are NTE
    pure = lab.n_free[:nc] == 0
    assert pure.any() and np.all(lab.label[:nc][pure] == 0)
    assert np.all(lab.label[nc:-1][lab.n_col[nc:-1] == 0] == 1)
