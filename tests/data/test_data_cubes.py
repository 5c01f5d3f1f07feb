"""Cubes (reference rule and voxel-aligned) and cross-validation folds on hand-made scenes."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.data import aligned_cubes, cv_splits, kfold, pool_cubes, reference_cubes, train_val_split
from ftjax.errors import InputError


def literal_reference(coords, edge, min_count):
    """The reference loop, verbatim in behaviour: np.arange corners, per-cube masks, count > min_count."""
    lo_, hi_ = coords.min(0), coords.max(0)
    out = []
    for x in np.arange(lo_[0], hi_[0], edge):
        for y in np.arange(lo_[1], hi_[1], edge):
            for z in np.arange(lo_[2], hi_[2], edge):
                b = [x, y, z, x + float(edge), y + float(edge), z + float(edge)]
                m = ((coords[:, 0] >= b[0]) & (coords[:, 0] < b[3]) & (coords[:, 1] >= b[1]) & (coords[:, 1] < b[4])
                     & (coords[:, 2] >= b[2]) & (coords[:, 2] < b[5]))
                if m.sum() > min_count:
                    out.append((np.array([x, y, z]), np.nonzero(m)[0]))
    return out


def test_hand_made_scene_reference_rule():
    # min corner (0.03, 0.03, 0.03); cube 0 spans [0.03, 3.23); three voxels pin the scene bounds
    pts = [
        [0.03, 0.03, 0.03],          # cube (0,0,0), sets the min corner
        [3.2299999, 0.5, 0.5],       # just inside cube (0,0,0)
        [3.23, 0.5, 0.5],            # exactly on the face: cube (1,0,0)
        [3.5, 0.5, 0.5],             # cube (1,0,0)
        [0.5, 3.5, 0.5],             # cube (0,1,0): alone, rejected with min_count 1
        [6.0, 0.2, 2.0],             # cube (1,0,0); sets the max
    ]
    c = np.array(pts)
    cubes = reference_cubes(c, scene=4, min_count=1)
    assert [cb.indices.tolist() for cb in cubes] == [[0, 1], [2, 3, 5]]
    np.testing.assert_allclose(cubes[0].lo, [0.03, 0.03, 0.03])
    np.testing.assert_allclose(cubes[1].lo, [3.23, 0.03, 0.03])
    np.testing.assert_allclose(cubes[1].hi, [6.43, 3.23, 3.23])
    assert all(cb.scene == 4 for cb in cubes)


def test_threshold_is_strictly_greater():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 3.0, (151, 3))
    a[0] = 0.0  # the min corner
    b = rng.uniform(3.3, 6.3, (150, 3)) * [1, 0, 0] + [0, 1.0, 1.0]
    cubes = reference_cubes(np.concatenate([a, b]))  # paper threshold 150
    assert len(cubes) == 1 and cubes[0].count == 151


@pytest.mark.parametrize("seed", range(5))
def test_reference_rule_matches_literal_loop(seed):
    rng = np.random.default_rng(seed)
    # a 0.1 m voxel scene with random mean offsets, clustered so some cubes pass and some fail
    keys = np.unique(rng.integers(0, 90, (4000, 3)) * [1, 1, 0.3], axis=0).astype(int)
    c = (keys + rng.uniform(0, 1, keys.shape)) * 0.1 + rng.uniform(-50, 50, 3)
    got = reference_cubes(c, min_count=20)
    want = literal_reference(c, 3.2, 20)
    assert len(got) == len(want)
    for g, (lo, idx) in zip(got, want):
        np.testing.assert_allclose(g.lo, lo)
        np.testing.assert_array_equal(g.indices, idx)
    # every voxel in at most one cube
    allidx = np.concatenate([g.indices for g in got])
    assert len(allidx) == len(np.unique(allidx))


def test_flat_and_empty_scenes():
    assert reference_cubes(np.zeros((0, 3))) == []
    assert reference_cubes(np.array([[1.0, 2.0, 3.0]] * 200)) == []  # np.arange(min, min) is empty
    with pytest.raises(InputError):
        reference_cubes(np.array([[np.nan, 0, 0]]))


def test_aligned_cubes_hand_made():
    keys = np.array([[0, 0, 0], [31, 31, 31], [32, 0, 0], [-1, 0, 0], [-32, 5, 5], [63, 1, 1]])
    cubes = aligned_cubes(keys, scene=2, min_count=0)
    got = {tuple(np.round(cb.lo / 0.1).astype(int)): cb.indices.tolist() for cb in cubes}
    assert got == {(-32, 0, 0): [3, 4], (0, 0, 0): [0, 1], (32, 0, 0): [2, 5]}
    assert [tuple(np.round(cb.lo / 0.1).astype(int)) for cb in cubes] == [(-32, 0, 0), (0, 0, 0), (32, 0, 0)]
    np.testing.assert_allclose(cubes[1].hi, [3.2, 3.2, 3.2])
    # anchored at the scene minimum instead of the global grid
    cubes = aligned_cubes(keys, min_count=0, origin=keys.min(0))
    assert sum(cb.count for cb in cubes) == len(keys)
    assert len(aligned_cubes(keys, min_count=2)) == 0


def test_pool_cubes_keeps_scene_ids():
    rng = np.random.default_rng(1)
    scenes = {1: rng.uniform(0, 6.4, (900, 3)), 2: rng.uniform(0, 3.2, (300, 3))}
    cubes = pool_cubes(scenes, min_count=20)
    assert {c.scene for c in cubes} == {1, 2}
    assert [c.scene for c in cubes] == sorted(c.scene for c in cubes)


def test_kfold_semantics():
    folds = kfold(23, 10, seed=5)
    sizes = [len(v) for _, v in folds]
    assert sizes == [3, 3, 3, 2, 2, 2, 2, 2, 2, 2]  # the first n % k folds get one more
    allval = np.concatenate([v for _, v in folds])
    np.testing.assert_array_equal(np.sort(allval), np.arange(23))  # each item validates exactly once
    for tr, va in folds:
        assert len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == 23
        assert np.all(np.diff(tr) > 0) and np.all(np.diff(va) > 0)
    again = kfold(23, 10, seed=5)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(folds, again))
    other = kfold(23, 10, seed=6)
    assert not all(np.array_equal(a[1], b[1]) for a, b in zip(folds, other))
    unshuffled = kfold(23, 10, shuffle=False)
    np.testing.assert_array_equal(unshuffled[0][1], [0, 1, 2])
    with pytest.raises(InputError, match="cannot split"):
        kfold(5, 10)


def test_cv_splits_hold_out_test_scene():
    scenes = np.array([1, 1, 2, 9, 3, 9, 1, 2, 3, 3, 1, 2, 2, 9])
    splits = cv_splits(scenes, test_scenes=(9,), n_splits=3, seed=1)
    test_idx = np.nonzero(scenes == 9)[0]
    seen = []
    for s in splits:
        assert s.test_scenes == (9,)
        assert not np.isin(test_idx, s.train).any() and not np.isin(test_idx, s.val).any()
        seen.append(s.val)
    np.testing.assert_array_equal(np.sort(np.concatenate(seen)), np.nonzero(scenes != 9)[0])


def test_train_val_split():
    tr, va = train_val_split(10, 0.8, seed=3)
    assert len(tr) == 8 and len(va) == 2 and len(np.intersect1d(tr, va)) == 0


def test_fold_data_scaler_on_training_cubes_only():
    from ftjax.data import SceneArrays, cut_scenes, fold_data, transform_np

    rng = np.random.default_rng(4)
    scenes = []
    for sid in (1, 2, 9):
        keys = np.unique(rng.integers(0, 64, (3000, 3)) * [1, 1, 0] + [0, 0, 1] * rng.integers(0, 3, (3000, 1)),
                         axis=0).astype(np.int32)
        coords = (keys + rng.uniform(0, 1, keys.shape)) * 0.1
        feats = rng.normal(sid, 1.0 + sid, (len(keys), 3)).astype(np.float32)
        scenes.append(SceneArrays(sid, coords, keys, feats, rng.integers(0, 2, len(keys)).astype(np.int32),
                                  np.zeros(len(keys), np.int8)))
    cubes = cut_scenes(scenes, min_count=20)
    splits = cv_splits([c.scene for c in cubes], test_scenes=(9,), n_splits=3, seed=0)
    fd = fold_data(scenes, cubes, splits[1])
    by_id = {s.scene: s for s in scenes}
    train_feats = np.concatenate([by_id[cubes[i].scene].features[cubes[i].indices] for i in splits[1].train])
    np.testing.assert_allclose(np.asarray(fd.scaler.mean_), train_feats.astype(np.float64).mean(0), rtol=1e-10)
    assert len(fd.train) == len(splits[1].train) and len(fd.val) == len(splits[1].val)
    assert len(fd.test) == 1 and len(fd.test[0].coords) == len(by_id[9].keys)  # whole, uncut
    np.testing.assert_allclose(fd.test[0].features, transform_np(fd.scaler, by_id[9].features))
    c0 = cubes[splits[1].val[0]]
    np.testing.assert_array_equal(fd.val[0].coords, by_id[c0.scene].keys[c0.indices])


def test_real_sample_cubes_match_reference_counts(shared):
    """spec/learning.md §9: the real 426-voxel sample gives 0 cubes at the paper threshold (150) and six cubes of
    27/147/62/37/27/58 voxels, all traversable-only, at the reference test config's 20."""
    from ftjax.io.foresttrav_csv import read_scene_csv

    lc = read_scene_csv(shared("data", "foresttrav_samples", "lfe_hl_subsample.csv"))
    assert reference_cubes(lc.cloud.coords) == []
    cubes = reference_cubes(lc.cloud.coords, min_count=20)
    assert [c.count for c in cubes] == [27, 147, 62, 37, 27, 58]
    assert all(set(lc.label[c.indices].tolist()) == {1} for c in cubes)
