"""Augmentation properties: grid alignment, bijectivity, labels follow voxels, four quarter turns = identity."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ftjax.data import (PAPER_AUGMENT, REFERENCE_AUGMENT, AugmentConfig, Transform, apply_transform, augment,
                        augment_batch, cube_center2, draw_transform, rotate_quarter)
from ftjax.data.augment import fix_parity
from ftjax.errors import InputError

C = 64  # one capacity for every test: one compilation
RES = 0.1


def random_cube(seed, n=None):
    rng = np.random.default_rng(seed)
    origin = rng.integers(-500, 500, 3)
    n = int(rng.integers(1, C + 1)) if n is None else n
    flat = rng.choice(12 ** 3, size=n, replace=False)
    k = np.stack(np.unravel_index(flat, (12, 12, 12)), axis=1) + origin
    coords = np.zeros((C, 3), np.int32)
    coords[:n] = k
    mask = np.zeros(C, bool)
    mask[:n] = True
    feats = np.zeros((C, 4), np.float32)
    feats[:, :3] = coords  # features remember where the voxel was
    feats[:, 3] = np.arange(C)
    labels = (coords[:, 0] + 2 * coords[:, 1] + 3 * coords[:, 2]) % 2  # label is a function of the voxel
    return coords, feats, labels.astype(np.int32), mask


def float_reference(coords, tf, center2):
    """Independent metric reference: rotate/mirror/translate voxel *centres* in metres with float matrices."""
    c = (coords.astype(np.float64) + 0.5) * RES
    p = np.asarray(center2, np.float64) / 2.0 * RES
    a = int(tf.turns) * np.pi / 2
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = (c[:, :2] - p[:2]) @ r.T + p[:2]
    if bool(tf.mirror_x):
        xy[:, 0] = 2 * p[0] - xy[:, 0]
    if bool(tf.mirror_y):
        xy[:, 1] = 2 * p[1] - xy[:, 1]
    xy += np.asarray(tf.shift, np.float64) * RES
    return np.column_stack([xy, c[:, 2]])


def test_four_quarter_turns_are_identity():
    coords, _, _, mask = random_cube(1)
    q = cube_center2(jnp.asarray(coords), jnp.asarray(mask))
    c = jnp.asarray(coords)
    for _ in range(4):
        c = rotate_quarter(c, 1, q)
        assert not np.array_equal(np.asarray(c)[mask], coords[mask]) or _ == 3
    np.testing.assert_array_equal(np.asarray(c), coords)
    for t in range(4):  # t turns, then 4 - t turns
        np.testing.assert_array_equal(np.asarray(rotate_quarter(rotate_quarter(jnp.asarray(coords), t, q), 4 - t, q)),
                                      coords)


def test_full_aligned_cube_maps_onto_itself():
    lo = np.array([32, -64, 0])
    g = np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1).reshape(-1, 3) + lo
    q = jnp.asarray(2 * lo + 32, jnp.int32)
    want = set(map(tuple, g))
    for t in range(4):
        r = np.asarray(rotate_quarter(jnp.asarray(g, jnp.int32), t, q))
        assert set(map(tuple, r)) == want
    # an aligned cube's centre (on a voxel corner, both even) satisfies the parity rule unchanged
    np.testing.assert_array_equal(np.asarray(fix_parity(q)), np.asarray(q))


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(0, 2 ** 31 - 1), st.sampled_from(["paper", "reference"]))
def test_transform_properties(cube_seed, key_seed, which):
    cfg = (PAPER_AUGMENT if which == "paper" else REFERENCE_AUGMENT).replace(prune_chance=0.0)
    coords, feats, labels, mask = random_cube(cube_seed)
    key = jax.random.PRNGKey(key_seed)
    out_c, out_f, out_l, out_m = (np.asarray(a) for a in augment(key, coords, feats, labels, mask, cfg))
    # no pruning: the voxel count is preserved and features/labels are untouched in their rows
    np.testing.assert_array_equal(out_m, mask)
    np.testing.assert_array_equal(out_f, feats)
    np.testing.assert_array_equal(out_l, labels)
    # distinct voxels stay distinct (the transform is a bijection of the grid)
    assert len(np.unique(out_c[mask], axis=0)) == mask.sum()
    # rebuild the drawn transform the way `augment` does and compare with the metric reference
    _, k_tf = jax.random.split(key)
    tf = draw_transform(k_tf, cfg)
    q = np.zeros(3, np.int32) if cfg.center == "origin" else np.asarray(cube_center2(coords, mask))
    np.testing.assert_array_equal(out_c, np.asarray(apply_transform(jnp.asarray(coords), tf, jnp.asarray(q))))
    ref = float_reference(coords[mask], tf, q)
    # grid alignment: every transformed voxel centre is exactly a voxel centre, the one of the output key
    frac = ref / RES - 0.5
    np.testing.assert_allclose(frac, np.round(frac), atol=1e-6)
    np.testing.assert_array_equal(np.round(frac).astype(np.int64), out_c[mask])
    # labels follow voxels: the row that now sits at key k' is the one whose source voxel maps to k' in the
    # metric reference, so it carries that voxel's label and features
    dst = np.round(frac).astype(np.int64)
    moved = {tuple(k): (l, tuple(f[:3])) for k, l, f in zip(out_c[mask], out_l[mask], out_f[mask])}
    for src, d, lab in zip(coords[mask], dst, labels[mask]):
        assert moved[tuple(d)] == (lab, tuple(np.float32(src)))


def test_mixed_parity_centre_is_fixed():
    # a cube whose occupied box centre is a corner in x and a centre in y: quarter turns would leave the grid
    coords = np.zeros((C, 3), np.int32)
    coords[:2] = [[0, 0, 0], [1, 2, 0]]  # kmin+kmax+1 = (2, 3, 1): mixed parity
    mask = np.zeros(C, bool)
    mask[:2] = True
    q = np.asarray(cube_center2(coords, mask))
    assert (q[0] - q[1]) % 2 == 0
    tf = Transform(jnp.int32(1), jnp.bool_(False), jnp.bool_(False), jnp.zeros(2, jnp.int32))
    ref = float_reference(coords[:2], tf, q)
    np.testing.assert_allclose(ref / RES - 0.5, np.round(ref / RES - 0.5), atol=1e-9)


def test_pruning_rate_and_determinism():
    coords, feats, labels, mask = random_cube(3, n=C)
    cfg = PAPER_AUGMENT
    keys = jax.random.split(jax.random.PRNGKey(0), 128)
    b = lambda a: jnp.broadcast_to(a, (128,) + a.shape)
    oc, of, ol, om = augment_batch(keys[0], b(coords), b(feats), b(labels), b(mask), cfg)
    kept = float(np.asarray(om).mean())
    # 128 * 64 Bernoulli(0.95): sd of the mean ~0.0024
    assert abs(kept - 0.95) < 0.012
    again = augment_batch(keys[0], b(coords), b(feats), b(labels), b(mask), cfg)
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(oc))
    # pruning only ever clears the mask; the coordinates of pruned rows are still transformed (they are padding)
    assert not np.any(np.asarray(om) & ~b(mask))


def test_draw_distribution_paper():
    keys = jax.random.split(jax.random.PRNGKey(7), 4000)
    tf = jax.vmap(lambda k: draw_transform(k, PAPER_AUGMENT))(keys)
    turns = np.bincount(np.asarray(tf.turns), minlength=4) / 4000
    np.testing.assert_allclose(turns, 0.25, atol=0.03)  # all four quarter turns, uniform
    shift = np.asarray(tf.shift)
    moved = np.any(shift != 0, axis=1)
    assert abs(moved.mean() - 0.5) < 0.03
    assert set(np.unique(np.abs(shift[moved]))) == set(range(1, 11))
    assert abs(np.asarray(tf.mirror_x).mean() - 0.5) < 0.03


def test_draw_distribution_reference():
    keys = jax.random.split(jax.random.PRNGKey(8), 4000)
    tf = jax.vmap(lambda k: draw_transform(k, REFERENCE_AUGMENT))(keys)
    turns = np.asarray(tf.turns)
    assert 1 not in set(turns.tolist())  # the reference never draws the +90 deg turn
    shift = np.asarray(tf.shift)
    assert set(np.unique(shift).tolist()) == set(range(-5, 5))


def test_config_validation():
    with pytest.raises(InputError):
        AugmentConfig(prune_chance=1.5)
    with pytest.raises(InputError):
        AugmentConfig(center="corner")
