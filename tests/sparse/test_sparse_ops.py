"""Sparse kernel maps and convolutions against dense `lax.conv_general_dilated` references and a direct numpy
reading of TorchSparse v2.0's stride-2 site rule.

Inputs: random sparse sites (negative coordinates included) in a small box, embedded in a dense grid whose
origin is even in absolute voxel units (so dense stride-2 windows sit where TorchSparse's do). The dense
references run in float64 on the float32 inputs; the sparse ops run in float32. Tolerance: |sparse - dense| <=
2e-5 * (1 + |dense|), a few float32 ulps of sums of at most 27 * C_in terms of size ~1.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.sparse import (OFFSETS, GeometrySpec, build_geometry, build_geometry_core, compact_rows, conv_pairs,
                          conv_submanifold, conv_table, masked_batch_norm, spec_for)

TOL = 2e-5
DN = ("NDHWC", "DHWIO", "NDHWC")


def close(a, b, tol=TOL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    err = np.abs(a - b) / (1.0 + np.abs(b))
    assert err.max() <= tol, f"max scaled error {err.max():.3g} > {tol}"


def random_sites(rng, n, lo=(-7, -6, -5), size=(14, 12, 10)):
    cells = np.array(list(itertools.product(*[range(l, l + s) for l, s in zip(lo, size)])), np.int32)
    return cells[np.sort(rng.choice(len(cells), n, replace=False))]


def dense_kernel(w):
    """[27, Ci, Co] (k = (dz+1)9 + (dy+1)3 + dx+1) -> [3, 3, 3, Ci, Co] indexed [dx+1, dy+1, dz+1]."""
    k = np.zeros((3, 3, 3) + w.shape[1:], np.float64)
    for i, (dx, dy, dz) in enumerate(OFFSETS):
        k[dx + 1, dy + 1, dz + 1] = w[i]
    return k


class Dense:
    """Sites embedded in a dense grid with an even origin."""

    def __init__(self, coords, feats):
        self.origin = (np.floor_divide(coords.min(0), 4) * 4 - 4).astype(np.int64)
        self.shape = tuple(int(s) for s in ((coords.max(0) - self.origin) // 4 * 4 + 8))
        self.grid = np.zeros((1,) + self.shape + (feats.shape[1],), np.float64)
        loc = coords - self.origin
        self.grid[0, loc[:, 0], loc[:, 1], loc[:, 2]] = feats

    def at(self, out, coords, origin):
        loc = coords - origin
        return np.asarray(out)[0, loc[:, 0], loc[:, 1], loc[:, 2]]


def conv_same(grid, k):
    return jax.lax.conv_general_dilated(jnp.asarray(grid), jnp.asarray(k), (1, 1, 1), [(1, 1)] * 3,
                                        dimension_numbers=DN)


def conv_down(grid, k):
    return jax.lax.conv_general_dilated(jnp.asarray(grid), jnp.asarray(k), (2, 2, 2), [(1, 1)] * 3,
                                        dimension_numbers=DN)


def torchsparse_sites(coords, batch):
    """TorchSparse v2.0 downsample (kernel 3, stride 2) in level units, read directly: every x + d with all
    coordinates even and >= the batch-wide minimum, unique; returned as a set of (b, q)."""
    cmin = coords.min(0)
    out = set()
    for x, b in zip(coords, batch):
        for d in OFFSETS:
            p = x + d
            if np.all(p % 2 == 0) and np.all(p >= cmin):
                out.add((int(b),) + tuple(int(v) for v in p // 2))
    return out


def level_set(level):
    m = np.asarray(level.mask)
    c, b = np.asarray(level.coords)[m], np.asarray(level.batch)[m]
    return {(int(bb),) + tuple(int(v) for v in cc) for bb, cc in zip(b, c)}


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(7)
    coords = random_sites(rng, 500)
    geom, spec, mask = build_geometry(coords, levels=3)
    n = len(coords)
    cap = spec.capacities[0]
    return rng, coords, geom, spec, mask, n, cap


def test_strided_sites_follow_torchsparse_rule_every_level_and_batch():
    rng = np.random.default_rng(3)
    a = random_sites(rng, 300)
    b = random_sites(rng, 200, lo=(20, -30, 3), size=(9, 11, 7))  # a second sample elsewhere (its own min)
    coords = np.concatenate([a, b])
    batch = np.r_[np.zeros(len(a)), np.ones(len(b))].astype(np.int32)
    geom, spec, _ = build_geometry(coords, batch, levels=4)
    c, bt = coords.copy(), batch.copy()
    for l in range(1, 4):
        expect = torchsparse_sites(c, bt)
        got = level_set(geom.levels[l])
        assert got == expect, f"level {l}: {len(got ^ expect)} sites differ"
        arr = np.array(sorted(expect))
        bt, c = arr[:, 0].astype(np.int32), arr[:, 1:].astype(np.int32)
    assert int(geom.error) == 0
    # the minimum is batch-wide (TorchSparse's quirk): alone, sample b loses its sites below its own minimum
    geom_b, _, _ = build_geometry(b, levels=2)
    in_batch = {s[1:] for s in level_set(geom.levels[1]) if s[0] == 1}
    alone = {s[1:] for s in level_set(geom_b.levels[1])}
    assert alone < in_batch and alone == {s[1:] for s in torchsparse_sites(b, np.ones(len(b), int))}


def layer_case(case, cin, cout):
    """Random features x [n, cin] (and zero-padded to the capacity, xp), weights w [27, cin, cout], and the dense
    embedding of x."""
    rng, coords, geom, spec, mask, n, cap = case
    x = rng.normal(size=(n, cin)).astype(np.float32)
    w = (rng.normal(size=(27, cin, cout)) / 10).astype(np.float32)
    xp = np.zeros((cap, cin), np.float32)
    xp[:n] = x
    return x, w, xp, Dense(coords, x)


@pytest.mark.parametrize("form", ["im2col", "segment_sum", "weight_first"])
def test_submanifold_and_head_equal_dense(case, form):
    rng, coords, geom, spec, mask, n, cap = case
    x, w, xp, d = layer_case(case, 5, 7)
    out = conv_table(jnp.asarray(xp), geom.subm, jnp.asarray(w), form)
    ref = d.at(conv_same(d.grid, dense_kernel(w.astype(np.float64))), coords, d.origin)
    close(np.asarray(out)[:n], ref)
    # head: transposed stride 1 = submanifold with the flipped kernel, out[x] = sum_k in[x - d_k] W[k]
    head = conv_table(jnp.asarray(xp), geom.subm[:, ::-1], jnp.asarray(w), form)
    ref_h = d.at(conv_same(d.grid, dense_kernel(w.astype(np.float64))[::-1, ::-1, ::-1]), coords, d.origin)
    close(np.asarray(head)[:n], ref_h)


@pytest.mark.parametrize("form", ["im2col", "segment_sum", "weight_first"])
def test_strided_and_transposed_equal_dense(case, form):
    rng, coords, geom, spec, mask, n, cap = case
    cin, cout = 4, 6
    x, w, xp, d = layer_case(case, cin, cout)
    lev1 = geom.levels[1]
    m1 = np.asarray(lev1.mask)
    c1 = np.asarray(lev1.coords)[m1]
    down = conv_table(jnp.asarray(xp), geom.down[0], jnp.asarray(w), form)
    ref = d.at(conv_down(d.grid, dense_kernel(w.astype(np.float64))), c1, d.origin // 2)
    close(np.asarray(down)[m1], ref)

    # transposed: coarse [n1, cout] -> fine [n, cin] with W_T [27, cout, cin]; dense reference is the transpose
    # (VJP) of the dense strided conv with W[k] = W_T[k]^T
    wt = (rng.normal(size=(27, cout, cin)) / 10).astype(np.float32)
    y = rng.normal(size=(int(m1.sum()), cout)).astype(np.float32)
    yp = np.zeros((spec.capacities[1], cout), np.float32)
    yp[m1] = y
    up = conv_pairs(jnp.asarray(yp), geom.up_rows[0], geom.up_k[0], jnp.asarray(wt), form)
    kd = dense_kernel(np.transpose(wt, (0, 2, 1)).astype(np.float64))
    _, vjp = jax.vjp(lambda g: conv_down(g, kd), jnp.asarray(d.grid))
    ycoarse = np.zeros(conv_down(d.grid, kd).shape)
    loc = c1 - d.origin // 2
    ycoarse[0, loc[:, 0], loc[:, 1], loc[:, 2]] = y
    (gfine,) = vjp(jnp.asarray(ycoarse))
    close(np.asarray(up)[:n], d.at(gfine, coords, d.origin))


def test_gradients_equal_dense(case):
    """d/dx and d/dW of sum(r * conv(x, W)) for submanifold, strided and transposed against the dense ops."""
    rng, coords, geom, spec, mask, n, cap = case
    cin, cout = 3, 4
    x, w, xp, d = layer_case(case, cin, cout)
    m1 = np.asarray(geom.levels[1].mask)
    c1 = np.asarray(geom.levels[1].coords)[m1]
    r0 = rng.normal(size=(n, cout))
    r1 = rng.normal(size=(int(m1.sum()), cout))

    def dense_loss(grid, k, op, r, cs, origin):
        out = op(grid, dense_kernel_j(k))
        loc = cs - origin
        return jnp.sum(out[0, loc[:, 0], loc[:, 1], loc[:, 2]] * r)

    def dense_kernel_j(w27):
        k = jnp.zeros((3, 3, 3) + w27.shape[1:], w27.dtype)
        for i, (dx, dy, dz) in enumerate(OFFSETS):
            k = k.at[dx + 1, dy + 1, dz + 1].set(w27[i])
        return k

    for form in ("im2col", "segment_sum", "weight_first", "submanifold"):
        def sp_loss_sub(xx, ww):
            if form == "submanifold":  # im2col with the symmetric custom backward pass
                return jnp.sum(conv_submanifold(xx, geom.subm, ww, "im2col")[:n] * r0)
            return jnp.sum(conv_table(xx, geom.subm, ww, form)[:n] * r0)

        def sp_loss_down(xx, ww):
            f = "im2col" if form == "submanifold" else form
            return jnp.sum(conv_table(xx, geom.down[0], ww, f)[jnp.asarray(np.flatnonzero(m1))] * r1)

        for sp, op, r, cs, org in ((sp_loss_sub, conv_same, r0, coords, d.origin),
                                   (sp_loss_down, conv_down, r1, c1, d.origin // 2)):
            gx, gw = jax.grad(sp, argnums=(0, 1))(jnp.asarray(xp), jnp.asarray(w))
            rgx, rgw = jax.grad(dense_loss, argnums=(0, 1))(jnp.asarray(d.grid), jnp.asarray(w, jnp.float64), op,
                                                             r, cs, org)
            close(np.asarray(gx)[:n], d.at(rgx, coords, d.origin), 1e-4)
            close(gw, rgw, 1e-4)
            assert np.all(np.asarray(gx)[n:] == 0)  # padding rows receive no gradient

    # transposed: gradients of the pair form equal those of the 27-column im2col layout, and the transposed op is
    # the adjoint of the strided op: <up(y), x> == <y, down(x)> for W_T[k] = W[k]^T
    y = np.zeros((spec.capacities[1], cout), np.float32)
    y[m1] = rng.normal(size=(int(m1.sum()), cout))
    wt = jnp.asarray(np.transpose(w, (0, 2, 1)))
    lhs = jnp.vdot(conv_pairs(jnp.asarray(y), geom.up_rows[0], geom.up_k[0], wt)[:n], xp[:n])
    rhs = jnp.vdot(jnp.asarray(y)[m1], conv_table(jnp.asarray(xp), geom.down[0], jnp.asarray(w))[m1])
    np.testing.assert_allclose(float(lhs), float(rhs), rtol=1e-5)
    g1 = jax.grad(lambda yy, ww: jnp.sum(conv_pairs(yy, geom.up_rows[0], geom.up_k[0], ww, "segment_sum")[:n]
                                         * x), argnums=(0, 1))(jnp.asarray(y), wt)
    g2 = jax.grad(lambda yy, ww: jnp.sum(conv_pairs(yy, geom.up_rows[0], geom.up_k[0], ww, "im2col")[:n]
                                         * x), argnums=(0, 1))(jnp.asarray(y), wt)
    for a, b in zip(g1, g2):
        close(a, b)


def test_padding_rows_never_change_results(case):
    rng, coords, geom, spec, mask, n, cap = case
    x = rng.normal(size=(cap, 3)).astype(np.float32)
    w = jnp.asarray(rng.normal(size=(27, 3, 5)).astype(np.float32))
    junk = x.copy()
    junk[n:] = 1e6 * rng.normal(size=(cap - n, 3))
    for form in ("im2col", "segment_sum", "weight_first"):
        for table in (geom.subm, geom.down[0]):
            a = conv_table(jnp.asarray(x), table, w, form)
            b = conv_table(jnp.asarray(junk), table, w, form)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a larger capacity (more padding) gives the same tables on the valid rows and the same sites
    big = GeometrySpec(3, (cap * 2,) + tuple(c * 2 for c in spec.capacities[1:]), spec.grid_cells)
    pc = np.zeros((cap * 2, 3), np.int32)
    pc[:n] = coords
    pc[n:] = 99  # padding coordinates are ignored
    g2 = build_geometry_core(pc, np.zeros(cap * 2, np.int32), np.arange(cap * 2) < n, big)
    assert int(g2.error) == 0
    assert level_set(g2.levels[1]) == level_set(geom.levels[1])
    xb = np.zeros((cap * 2, 3), np.float32)
    xb[:n] = x[:n]
    np.testing.assert_allclose(np.asarray(conv_table(jnp.asarray(xb), g2.subm, w))[:n],
                               np.asarray(conv_table(jnp.asarray(x), geom.subm, w))[:n], rtol=1e-6, atol=1e-6)


def test_overflow_grows_and_redoes():
    rng = np.random.default_rng(11)
    coords = random_sites(rng, 600)
    good = spec_for(600, 3, coords)
    tiny = GeometrySpec(3, (1024, 16, 8), (2048,) + good.grid_cells[1:])  # level 1/2 rows, level-0 grid too small
    geom, spec, _ = build_geometry(coords, levels=3, spec=tiny)
    assert int(geom.error) == 0 and spec.capacities[1] > tiny.capacities[1] and spec.grid_cells[0] > 2048
    ref, _, _ = build_geometry(coords, levels=3)
    assert level_set(geom.levels[2]) == level_set(ref.levels[2])
    # the core flags what it cannot hold
    (pc, ), m = [np.zeros((tiny.capacities[0], 3), np.int32)], np.zeros(tiny.capacities[0], bool)
    pc[:600], m[:600] = coords, True
    g = build_geometry_core(pc, np.zeros(len(pc), np.int32), m, tiny)
    assert int(g.error) != 0


def test_duplicate_voxels_are_an_input_error():
    c = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0]], np.int32)
    with pytest.raises(InputError, match="share a voxel"):
        build_geometry(c, levels=2)


def test_compact_rows_keeps_order_and_flags_overflow():
    mask = np.array([0, 1, 1, 0, 1, 0], bool)
    a = np.arange(6) * 10
    m, b, over = compact_rows(mask, 4, a)
    np.testing.assert_array_equal(np.asarray(m), [1, 1, 1, 0])
    np.testing.assert_array_equal(np.asarray(b), [10, 20, 40, 0])
    assert not bool(over)
    assert bool(compact_rows(mask, 2, a)[-1])


def test_batch_norm_masked_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 3)).astype(np.float32)
    mask = np.array([1] * 7 + [0] * 3, bool)
    x[~mask] = 1e4
    y, m, v = masked_batch_norm(jnp.asarray(x), jnp.asarray(mask), jnp.ones(3, jnp.float32),
                                jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32), jnp.ones(3, jnp.float32),
                                train=True)
    xv = x[mask].astype(np.float64)
    ref = (xv - xv.mean(0)) / np.sqrt(xv.var(0) + 1e-5)
    close(np.asarray(y)[mask], ref)
    assert np.all(np.asarray(y)[~mask] == 0)
    close(m, 0.1 * xv.mean(0))
    close(v, 0.9 + 0.1 * xv.var(0, ddof=1))  # PyTorch: the running variance is unbiased
