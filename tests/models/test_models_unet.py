"""The U-Net and ensemble: parameter counts, row-order and padding invariance, vmap = loop, the combine rules and
tiled prediction equal to one pass."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftjax.models import UNetConfig, combine, count_params, ensemble_probs, forward, init_ensemble
from ftjax.models.predict import member_probs, predict
from ftjax.sparse import build_geometry
from ftjax.sparse.geometry import pad_rows

SMALL = UNetConfig(levels=3, channels=4)


@pytest.mark.parametrize("cfg, n", [
    (UNetConfig(), 2_068_812), (UNetConfig(channels=16), 3_674_256), (UNetConfig(skip="s4", channels=16), 3_675_120),
    (UNetConfig(skip="s0", channels=16), 2_358_032), (UNetConfig(channels=8), 921_288),
    (UNetConfig(levels=4, channels=12), 489_540), (UNetConfig(levels=4, channels=16), 866_992),
    (UNetConfig(levels=3, channels=8), 49_208), (UNetConfig(levels=3, channels=16), 188_272),
])
def test_parameter_counts_match_the_reference_classes(cfg, n):
    assert count_params(cfg) == n


def test_initialised_parameters_have_the_counted_size():
    ens = init_ensemble(UNetConfig(levels=4, channels=8), members=1)
    assert sum(a.size for a in jax.tree.leaves(ens.params)) == count_params(UNetConfig(levels=4, channels=8))
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(ens.params))


def surface(rng, n_xy=40, lo=(-13, 5, -3)):
    """A rough ground sheet with some vertical stalks: unique int keys."""
    g = np.stack(np.meshgrid(np.arange(n_xy), np.arange(n_xy), indexing="ij"), -1).reshape(-1, 2)
    z = (g[:, 0] // 6 + rng.integers(0, 2, len(g)))
    pts = [np.column_stack([g, z])]
    for s in rng.choice(len(g), 15, replace=False):
        h = rng.integers(3, 9)
        pts.append(np.column_stack([np.repeat(g[s:s + 1], h, 0), z[s] + 1 + np.arange(h)]))
    k = np.unique(np.concatenate(pts), axis=0) + np.asarray(lo)
    return k.astype(np.int32)


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(5)
    keys = surface(rng)
    feats = rng.normal(size=(len(keys), SMALL.in_features)).astype(np.float32)
    return keys, feats


@pytest.fixture(scope="module")
def ens():
    e = init_ensemble(SMALL, members=3, seed=1)
    # non-trivial running statistics, so eval mode is exercised with values other than 0 / 1
    stats = jax.tree.map(lambda a: a + 0.3 * jnp.abs(jnp.sin(jnp.arange(a.size, dtype=jnp.float32).reshape(a.shape))),
                         e.stats)
    return type(e)(e.params, stats, e.cfg)


def test_row_order_and_padding_do_not_change_logits(cloud, ens):
    keys, feats = cloud
    p = member_probs(ens, keys, feats)
    perm = np.random.default_rng(0).permutation(len(keys))
    p2 = member_probs(ens, keys[perm], feats[perm])
    np.testing.assert_allclose(p2, p[:, perm], rtol=1e-5, atol=1e-6)
    # garbage in the padding rows and a bigger capacity
    geom, spec, mask = build_geometry(keys, levels=SMALL.levels)
    (x,), _ = pad_rows(spec.capacities[0], feats)
    x[len(keys):] = 1e3
    q = np.asarray(ensemble_probs(ens, geom, x))[:, :len(keys)]
    np.testing.assert_allclose(q, p, rtol=1e-6, atol=1e-6)


def test_train_mode_statistics_ignore_padding(cloud, ens):
    keys, feats = cloud
    geom, spec, mask = build_geometry(keys, levels=SMALL.levels)
    (x,), _ = pad_rows(spec.capacities[0], feats)
    params = jax.tree.map(lambda a: a[0], ens.params)
    stats = jax.tree.map(lambda a: a[0], ens.stats)
    la, sa = forward(SMALL, params, stats, geom, jnp.asarray(x), train=True)
    x[len(keys):] = -7.0
    lb, sb = forward(SMALL, params, stats, geom, jnp.asarray(x), train=True)
    np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    for a, b in zip(jax.tree.leaves(sa), jax.tree.leaves(sb)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(la)[len(keys):] == 0)


@pytest.mark.parametrize("axis", ["vmap", "map"])
def test_vmapped_members_equal_each_member_alone(cloud, ens, axis, monkeypatch):
    monkeypatch.setenv("FTJAX_MEMBER_AXIS", axis)
    keys, feats = cloud
    p = member_probs(ens, keys, feats)
    for i in range(ens.members):
        np.testing.assert_allclose(member_probs(ens.member(i), keys, feats)[0], p[i], rtol=1e-5, atol=1e-6)


def test_member_initialisation_does_not_depend_on_ensemble_size():
    a = init_ensemble(SMALL, members=1, seed=4)
    b = init_ensemble(SMALL, members=3, seed=4)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x)[0], np.asarray(y)[0])
        if x.ndim == 4:  # kernels [E, 27, C_in, C_out] differ between members (BatchNorm starts at 1 / 0)
            assert not np.array_equal(np.asarray(y)[0], np.asarray(y)[1])


def test_combine_rules():
    p = np.array([[0.9, 0.2, 0.6], [0.7, 0.4, 0.4], [0.2, 0.1, 0.55]], np.float32)
    prob, var = combine(p, "vote")
    np.testing.assert_allclose(prob, [2 / 3, 0, 2 / 3])
    np.testing.assert_allclose(var, p.var(0), rtol=1e-6)
    prob, _ = combine(p, "mean_prob")
    np.testing.assert_allclose(prob, p.mean(0), rtol=1e-6)


def test_tiles_equal_one_pass(ens):
    """A 48 x 24 cloud cut into 2 tiles of 24 voxels: every core voxel gets the one-pass value."""
    rng = np.random.default_rng(9)
    keys = surface(rng, n_xy=48, lo=(-40, -7, 2))
    keys = keys[keys[:, 1] < -7 + 24]
    feats = rng.normal(size=(len(keys), SMALL.in_features)).astype(np.float32)
    whole, wvar = predict(ens, keys, feats, rule="mean_prob")
    tiled, tvar = predict(ens, keys, feats, rule="mean_prob", tile=24)
    np.testing.assert_allclose(tiled, whole, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(tvar, wvar, rtol=1e-4, atol=1e-7)
    # a halo below the dependency radius does change voxels near tile edges (the test can fail)
    short, _ = predict(ens, keys, feats, rule="mean_prob", tile=24, halo=2)
    assert np.abs(short - whole).max() > 2e-5  # 4x the equality tolerance above


def test_folded_scalers_equal_scaling_each_member(cloud, ens):
    keys, _ = cloud
    rng = np.random.default_rng(2)
    raw = rng.normal(size=(len(keys), SMALL.in_features)) * 300 + 1000   # counts-like magnitudes
    mean = raw.mean(0) + rng.normal(size=(ens.members, SMALL.in_features)) * 20
    scale = raw.std(0) * (1 + 0.1 * rng.random((ens.members, SMALL.in_features)))
    scaled = ((raw[None] - mean[:, None]) / scale[:, None]).astype(np.float32)
    a, av = predict(ens, keys, scaled, rule="mean_prob")
    b, bv = predict(ens, keys, raw, rule="mean_prob", scalers=(mean, scale))
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(bv, av, rtol=1e-3, atol=1e-8)
