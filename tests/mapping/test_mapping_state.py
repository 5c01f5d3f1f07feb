"""Block storage: packed keys, the host block index, the per-batch lookup grid, map creation and growth."""
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftjax.mapping import MapParams, map_nbytes, new_map
from ftjax.mapping.blocks import (BLOCK_COORD_LIMIT, BlockIndex, build_lookup_grid, lookup_rows,
                                  pack_block_coords, unpack_block_keys)
from ftjax.mapping.state import grow_capacity, with_index

coord = st.integers(-BLOCK_COORD_LIMIT, BLOCK_COORD_LIMIT - 1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=50))
def test_pack_roundtrip_and_order(cs):
    c = np.array(cs, np.int64)
    k = pack_block_coords(c)
    assert np.array_equal(unpack_block_keys(k), c)
    # packed order == lexicographic (z, y, x)
    assert np.array_equal(np.argsort(k, kind="stable"), np.lexsort((c[:, 0], c[:, 1], c[:, 2])))


def test_pack_rejects_out_of_range():
    with pytest.raises(OverflowError):
        pack_block_coords(np.array([[BLOCK_COORD_LIMIT, 0, 0]]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(-40, 40), st.integers(-40, 40), st.integers(-5, 5)), min_size=1,
                max_size=80, unique=True), st.integers(1, 4))
def test_block_index_add_and_lookup(cs, parts):
    c = np.array(cs, np.int64)
    idx = BlockIndex.empty(len(c))
    ref = {}
    for chunk in np.array_split(np.arange(len(c)), parts):
        keys = pack_block_coords(c[chunk])
        new = idx.missing(np.unique(keys))
        for kk in new:
            ref[int(kk)] = len(ref)
        idx = idx.add(new)
    probe = np.concatenate([pack_block_coords(c), pack_block_coords(c + np.array([0, 0, 100]))])
    got = idx.lookup(probe)
    want = np.array([ref.get(int(k), -1) for k in probe])
    assert np.array_equal(got, want)
    assert idx.n_blocks == len(c)
    # slot table agrees with the index, and rebuilding from it gives the same lookups
    assert np.array_equal(pack_block_coords(idx.coords[idx.lookup(pack_block_coords(c))]), pack_block_coords(c))
    again = BlockIndex.from_coords(idx.coords, idx.n_blocks)
    assert np.array_equal(again.lookup(probe), got)


def test_lookup_rows_matches_host_arithmetic():
    rng = np.random.default_rng(1)
    bd = 16
    # far-apart clusters (unbounded extent: +-1 km at 0.1 m is +-625 blocks)
    blocks = np.concatenate([rng.integers(-3, 3, (30, 3)), rng.integers(620, 626, (30, 3)) * [1, -1, 1]])
    blocks = np.unique(blocks, axis=0)
    slots = rng.permutation(len(blocks)).astype(np.int32)
    slots[::7] = -1                                   # some blocks in the batch set but not allocated
    g = build_lookup_grid(blocks, slots)
    # keys inside the blocks, plus keys in blocks outside the grid
    pick = rng.integers(0, len(blocks), 500)
    keys = blocks[pick] * bd + rng.integers(0, bd, (500, 3))
    keys = np.concatenate([keys, (blocks[:20] + [0, 0, 50]) * bd]).astype(np.int32)
    C = 1 << 20
    rows, found = lookup_rows(jnp.asarray(keys), tuple(jnp.asarray(a) for a in g.device_args()), bd, C)
    rows, found = np.asarray(rows), np.asarray(found)
    b = np.floor_divide(keys, bd)
    loc = keys - b * bd
    lut = {tuple(bb): s for bb, s in zip(blocks, slots)}
    want_slot = np.array([lut.get(tuple(bb), -1) for bb in b])
    want = want_slot * bd ** 3 + loc[:, 0] + loc[:, 1] * bd + loc[:, 2] * bd * bd
    assert np.array_equal(found, want_slot >= 0)
    assert np.array_equal(rows[found], want[found])
    assert np.all(rows[~found] == C)


def test_new_map_grow_keeps_content():
    p = MapParams(block_dim=16)  # the layout arithmetic below is written for 16³ blocks
    m = new_map(p, block_capacity=2)
    assert m.num_blocks == 0 and m.block_capacity == 2
    assert map_nbytes(m) == 2 * 16 ** 3 * 68
    idx = m.index.add(pack_block_coords(np.array([[0, 0, 0], [-1, 5, 2]])))
    occ = m.layers.occ.at[5].set(1.5).at[4096 + 7].set(-0.25)
    m = with_index(m, idx, m.layers.replace(occ=occ))
    g = grow_capacity(m, 8)
    assert g.block_capacity == 8 and g.num_blocks == 2 and g.stats.block_growths == 1
    assert g.layers.occ.shape[0] == 8 * 4096
    assert float(g.layers.occ[5]) == 1.5 and float(g.layers.occ[4096 + 7]) == -0.25
    assert np.all(np.isinf(np.asarray(g.layers.occ[2 * 4096:])))
    assert np.array_equal(g.index.lookup(pack_block_coords(np.array([[-1, 5, 2]]))), [1])


def test_new_map_rejects_non_power_of_two_blocks():
    with pytest.raises(ValueError, match="power of two"):
        new_map(MapParams(block_dim=12))


def test_dense_grid_lookup_equals_the_compressed_grid_and_inverts():
    from ftjax.mapping.blocks import DenseGrid, rows_to_keys

    rng = np.random.default_rng(2)
    bd = 8
    blocks = np.unique(rng.integers(-40, -30, (80, 3)) * [1, -1, 1], axis=0)
    slots = rng.permutation(len(blocks)).astype(np.int32)
    slots[::5] = -1
    dense = DenseGrid.box(blocks.min(axis=0), blocks.max(axis=0))
    assert np.array_equal(dense.coords(dense.cells(blocks)), blocks)
    dense.grid[dense.cells(blocks)] = slots
    comp = build_lookup_grid(blocks, slots)
    keys = blocks[rng.integers(0, len(blocks), 400)] * bd + rng.integers(0, bd, (400, 3))
    keys = np.concatenate([keys, (blocks[:10] + [0, 30, 0]) * bd]).astype(np.int32)   # outside the box
    C = 1 << 16
    got = [np.asarray(a) for a in lookup_rows(jnp.asarray(keys), tuple(jnp.asarray(a) for a in
                                                                        dense.device_args()), bd, C)]
    want = [np.asarray(a) for a in lookup_rows(jnp.asarray(keys), tuple(jnp.asarray(a) for a in
                                                                         comp.device_args()), bd, C)]
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert got[1].sum() > 200 and not got[1][-10:].any()
    # rows map back to their keys (the miss op recovers NDT voxel keys this way)
    coords = np.zeros((C // bd ** 3, 3), np.int32)
    coords[slots[slots >= 0]] = blocks[slots >= 0]
    back = np.asarray(rows_to_keys(jnp.asarray(got[0][got[1]]), jnp.asarray(coords), bd, jnp))
    assert np.array_equal(rows_to_keys(got[0][got[1]], coords, bd), back)   # the host twin
    assert np.array_equal(back, keys[got[1]])
