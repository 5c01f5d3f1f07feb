"""Scaler (StandardScaler semantics, npz round trip) and padded batching with capacity buckets."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from ftjax.data import (CubeData, augment_cube_batch, capacity_for, cube_data, fit_scaler, inverse_transform,
                        iterate_batches, load_scaler, pad_batch, save_scaler, transform)
from ftjax.errors import InputError


def test_scaler_population_std_and_constant_feature():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(3, 2, 500), np.full(500, 7.0), rng.uniform(0, 1e4, 500)])
    s = fit_scaler(x)
    np.testing.assert_allclose(np.asarray(s.mean_), x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(s.scale_)[[0, 2]], x.std(0, ddof=0)[[0, 2]], rtol=1e-12)
    assert float(s.scale_[1]) == 1.0  # zero variance -> scale 1, as scikit-learn
    z = np.asarray(transform(s, x))
    assert z.dtype == np.float32
    np.testing.assert_allclose(z[:, [0, 2]].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[:, [0, 2]].std(0), 1, atol=1e-5)
    np.testing.assert_allclose(z[:, 1], 0)
    np.testing.assert_allclose(np.asarray(inverse_transform(s, z)), x, rtol=1e-6, atol=1e-3)


def test_scaler_mask_ignores_padding(tmp_path):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 8, 3))
    m = np.zeros((2, 8), bool)
    m[0, :5] = True
    m[1, :2] = True
    x[~m] = 1e6  # padding garbage must not matter
    s = fit_scaler(x, m)
    ref = x[m]
    np.testing.assert_allclose(np.asarray(s.mean_), ref.mean(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(s.scale_), ref.std(0), rtol=1e-12)
    assert int(s.n_samples_seen) == 7
    p = tmp_path / "scaler_cv_0.npz"
    save_scaler(p, s, ["a", "b", "c"])
    s2, names = load_scaler(p)
    assert names == ["a", "b", "c"]
    np.testing.assert_array_equal(np.asarray(s2.mean_), np.asarray(s.mean_))
    np.testing.assert_array_equal(np.asarray(s2.scale_), np.asarray(s.scale_))
    with pytest.raises(InputError):
        save_scaler(p, s, ["a"])
    with pytest.raises(InputError, match="no valid rows"):
        fit_scaler(x, np.zeros((2, 8), bool))


def test_capacity_buckets_never_truncate():
    assert capacity_for(1) == 1024 and capacity_for(1025) == 2048 and capacity_for(35937) == 36864
    assert capacity_for(40000) == 65536
    assert capacity_for(40, capacities=(8, 16)) == 64


def make_cube(n, f=2, seed=0):
    rng = np.random.default_rng(seed)
    return CubeData(rng.integers(-50, 50, (n, 3)).astype(np.int32), rng.normal(size=(n, f)).astype(np.float32),
                    rng.integers(0, 2, n).astype(np.int32), rng.integers(0, 2, n).astype(np.int8))


def test_pad_batch_and_overflow_to_next_bucket():
    cubes = [make_cube(5, seed=1), make_cube(12, seed=2)]
    b = pad_batch(cubes, batch_size=4, capacities=(8, 16))
    assert b.coords.shape == (4, 16, 3) and b.features.shape == (4, 16, 2)  # 12 > 8: next bucket
    np.testing.assert_array_equal(b.mask.sum(1), [5, 12, 0, 0])
    np.testing.assert_array_equal(b.cube_valid, [True, True, False, False])
    np.testing.assert_array_equal(b.coords[1, :12], cubes[1].coords)
    np.testing.assert_array_equal(b.labels[1, :12], cubes[1].labels)
    assert np.all(b.labels[~b.mask] == -1)
    big = pad_batch([make_cube(40)], capacities=(8, 16))
    assert big.capacity == 64 and big.mask.sum() == 40  # beyond the last bucket: grown, not truncated


def test_iterate_batches_covers_every_cube_once():
    cubes = [make_cube(n, seed=n) for n in (3, 9, 4, 7, 1)]
    seen = []
    for b in iterate_batches(cubes, batch_size=2, seed=0, capacities=(4, 8, 16)):
        assert b.coords.shape[0] == 2
        for i in np.nonzero(b.cube_valid)[0]:
            j = int(b.cube_index[i])
            n = len(cubes[j].coords)
            assert b.mask[i].sum() == n
            np.testing.assert_array_equal(b.features[i, :n], cubes[j].features)
            seen.append(j)
    assert sorted(seen) == list(range(5))


def test_cube_data_gather_and_augment_batch():
    keys = np.arange(30).reshape(10, 3)
    feats = np.arange(20, dtype=float).reshape(10, 2)
    cd = cube_data(keys, feats, np.arange(10) % 2, np.zeros(10), [1, 4, 5])
    np.testing.assert_array_equal(cd.coords, keys[[1, 4, 5]])
    b = pad_batch([cd, make_cube(6)], batch_size=3, capacities=(8,))
    out = augment_cube_batch(jax.random.PRNGKey(0), b)
    m = np.asarray(out.mask)
    assert not m[~b.mask].any()  # padding stays padding
    assert m[0].sum() <= 3
    np.testing.assert_array_equal(np.asarray(out.features), b.features)
