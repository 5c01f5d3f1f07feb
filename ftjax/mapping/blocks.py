"""Block storage bookkeeping on the host: which dense voxel blocks exist and where they live.

The map stores voxels in dense blocks of `block_dim**3` voxels (OHM's chunks, `spec/mapping.md` §1.3, §8),
allocated on demand, so memory follows the observed volume and the extent is unbounded. Block `b` (integer
block coordinate, `b = floor(voxel_key / block_dim)`) lives in storage slot `s`; its voxels are the layer rows
`s * block_dim**3 + lx + ly*block_dim + lz*block_dim**2` (x fastest, as in OHM).

Everything here is vectorised numpy: the index is a sorted array of packed int64 block keys and a parallel array
of slots, looked up with `searchsorted` (no per-voxel or per-block Python loops).

Per batch the device needs a cheap key -> row lookup. `LookupGrid` is a small dense table over the batch's
blocks, compressed per axis (each axis keeps only the block coordinates that occur), so rays 2 km apart cost a
few entries, not a 2 km grid. Its array sizes come from power-of-two buckets to keep compilations few.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# 21 bits per axis: block coordinates in [-2**20, 2**20), i.e. +-1677 km at 0.1 m voxels and 16^3 blocks,
# beyond OHM's own int16 region limit (+-104 km).
_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
BLOCK_COORD_LIMIT = _OFF


def pack_block_coords(b: np.ndarray) -> np.ndarray:
    """b: [..., 3] integer block coords -> [...] int64 keys, ordered lexicographically by (z, y, x)."""
    b = np.asarray(b, np.int64)
    if b.size and (b.min() < -_OFF or b.max() >= _OFF):
        raise OverflowError(f"block coordinate outside +-{_OFF}: the map would span more than ~1600 km")
    u = b + _OFF
    return (u[..., 2] << (2 * _BITS)) | (u[..., 1] << _BITS) | u[..., 0]


def unpack_block_keys(k: np.ndarray) -> np.ndarray:
    """Inverse of pack_block_coords: [...] int64 -> [..., 3] int32."""
    k = np.asarray(k, np.int64)
    x = (k & _MASK) - _OFF
    y = ((k >> _BITS) & _MASK) - _OFF
    z = ((k >> (2 * _BITS)) & _MASK) - _OFF
    return np.stack([x, y, z], axis=-1).astype(np.int32)


def next_pow2(n: int, minimum: int = 1) -> int:
    n = max(int(n), int(minimum), 1)
    return 1 << (n - 1).bit_length()


@dataclass(frozen=True, eq=False)
class BlockIndex:
    """Host index of allocated blocks (immutable; `add` returns a new index).

    sorted_keys:  [B] int64, packed block coords, ascending.
    sorted_slots: [B] int32, the storage slot of each sorted key.
    coords:       [B_cap, 3] int32, block coord of each slot (rows >= n_blocks unused, zero).
    n_blocks:     number of allocated slots (slots are handed out in allocation order and never reused).
    """

    sorted_keys: np.ndarray
    sorted_slots: np.ndarray
    coords: np.ndarray
    n_blocks: int

    # identity semantics: the index is metadata of one map value, never compared by content in a hot path
    __hash__ = object.__hash__

    @staticmethod
    def empty(capacity: int) -> "BlockIndex":
        return BlockIndex(np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((capacity, 3), np.int32), 0)

    @property
    def capacity(self) -> int:
        return self.coords.shape[0]

    def lookup(self, packed: np.ndarray) -> np.ndarray:
        """packed: [K] int64 -> slots [K] int32, -1 where the block is not allocated."""
        packed = np.asarray(packed, np.int64)
        if len(self.sorted_keys) == 0:
            return np.full(packed.shape, -1, np.int32)
        pos = np.searchsorted(self.sorted_keys, packed)
        pos_c = np.minimum(pos, len(self.sorted_keys) - 1)
        found = self.sorted_keys[pos_c] == packed
        return np.where(found, self.sorted_slots[pos_c], -1).astype(np.int32)

    def missing(self, packed_unique: np.ndarray) -> np.ndarray:
        """The keys of `packed_unique` (unique int64) that are not allocated."""
        return packed_unique[self.lookup(packed_unique) < 0]

    def add(self, new_packed: np.ndarray, capacity: int | None = None) -> "BlockIndex":
        """Allocate slots n_blocks.. for `new_packed` (unique, not yet allocated). `capacity` >= needed."""
        new_packed = np.asarray(new_packed, np.int64)
        need = self.n_blocks + len(new_packed)
        cap = self.capacity if capacity is None else int(capacity)
        if need > cap:
            raise ValueError(f"block capacity {cap} < {need} blocks needed")
        coords = np.zeros((cap, 3), np.int32)
        coords[: self.n_blocks] = self.coords[: self.n_blocks]
        coords[self.n_blocks: need] = unpack_block_keys(new_packed)
        slots = np.arange(self.n_blocks, need, dtype=np.int32)
        keys = np.concatenate([self.sorted_keys, new_packed])
        sl = np.concatenate([self.sorted_slots, slots])
        order = np.argsort(keys, kind="stable")
        return BlockIndex(keys[order], sl[order], coords, need)

    def with_capacity(self, capacity: int) -> "BlockIndex":
        coords = np.zeros((capacity, 3), np.int32)
        coords[: self.n_blocks] = self.coords[: self.n_blocks]
        return BlockIndex(self.sorted_keys, self.sorted_slots, coords, self.n_blocks)

    @staticmethod
    def from_coords(coords: np.ndarray, n_blocks: int) -> "BlockIndex":
        """Rebuild from a slot table (e.g. after load_map). coords: [B_cap, 3] int32."""
        coords = np.asarray(coords, np.int32)
        keys = pack_block_coords(coords[:n_blocks])
        order = np.argsort(keys, kind="stable")
        if n_blocks and np.any(np.diff(keys[order]) == 0):
            raise ValueError("duplicate block coordinates in the block table")
        return BlockIndex(keys[order], np.arange(n_blocks, dtype=np.int32)[order], coords.copy(), int(n_blocks))


def blocks_of_keys(keys: np.ndarray, block_dim: int) -> np.ndarray:
    """Voxel keys [..., 3] int -> block coords [..., 3] int64 (floor division: negative keys are normal)."""
    return np.floor_divide(np.asarray(keys, np.int64), block_dim)


@dataclass(frozen=True)
class LookupGrid:
    """Dense, per-axis compressed block -> slot table for one batch (host numpy, shapes bucketed).

    axis_table: [T] int32. For axis a, entry `axis_off[a] + (b_a - axis_min[a])` is the compressed index of block
                coordinate b_a among the distinct coordinates used on that axis, or -1.
    axis_off, axis_min, axis_len: [3] int32 (axis_len = number of table entries of that axis).
    grid:       [G] int32, slot of compressed cell (cx*gy + cy)*gz + cz, or -1 (block not allocated).
    gdims:      [3] int32 = (gx, gy, gz).
    """

    axis_table: np.ndarray
    axis_off: np.ndarray
    axis_min: np.ndarray
    axis_len: np.ndarray
    grid: np.ndarray
    gdims: np.ndarray

    def device_args(self):
        return (self.axis_table, self.axis_off, self.axis_min, self.axis_len, self.grid, self.gdims)


def build_lookup_grid(block_coords: np.ndarray, slots: np.ndarray, table_min: int = 1 << 13,
                      grid_min: int = 1 << 16) -> LookupGrid:
    """block_coords: [K, 3] (unique blocks a batch may touch), slots: [K] int32 (-1 allowed)."""
    block_coords = np.asarray(block_coords, np.int64).reshape(-1, 3)
    k = len(block_coords)
    mins = np.zeros(3, np.int64)
    lens = np.ones(3, np.int64)
    comp = np.zeros((k, 3), np.int64)
    distinct = []
    for a in range(3):
        if k:
            u, inv = np.unique(block_coords[:, a], return_inverse=True)
            mins[a] = u[0]
            lens[a] = u[-1] - u[0] + 1
            comp[:, a] = inv
        else:
            u = np.zeros(1, np.int64)
        distinct.append(u)
    t_size = next_pow2(int(lens.sum()), table_min)
    table = np.full(t_size, -1, np.int32)
    off = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    for a in range(3):
        if k:
            table[off[a] + (distinct[a] - mins[a])] = np.arange(len(distinct[a]), dtype=np.int32)
    gd = np.array([len(d) for d in distinct], np.int64)
    g_size = next_pow2(int(np.prod(gd)), grid_min)
    grid = np.full(g_size, -1, np.int32)
    if k:
        grid[(comp[:, 0] * gd[1] + comp[:, 1]) * gd[2] + comp[:, 2]] = slots
    return LookupGrid(table, off.astype(np.int32), mins.astype(np.int32), lens.astype(np.int32), grid,
                      gd.astype(np.int32))


def rows_to_keys(rows, block_coords, block_dim: int, xp=np):
    """Layer rows [...] -> global voxel keys [..., 3] int32 (the inverse of `lookup_rows`). block_coords:
    [B_cap, 3] int32 block coordinate of each storage slot; xp: numpy (host) or jax.numpy (device)."""
    shift = int(block_dim).bit_length() - 1
    m = block_dim - 1
    rows = rows.astype(xp.int32)
    slot = rows >> (3 * shift)
    local = xp.stack([rows & m, (rows >> shift) & m, (rows >> (2 * shift)) & m], axis=-1)
    return ((block_coords[slot] << shift) + local).astype(xp.int32)


DENSE_GRID_MAX = 1 << 24   # cells (int32 slots: 64 MiB); a chunk whose block box is larger uses LookupGrid


@dataclass(frozen=True)
class DenseGrid:
    """Dense block -> slot table over the box of block coordinates a chunk of rays can touch (host numpy).

    The box of the rays' start and end keys contains every voxel their walks visit (the walk is monotone per
    axis), so one box lookup serves the whole chunk. One gather per visit instead of LookupGrid's four.

    grid:  [G] int32 slot of cell ((bz - bmin_z) * gy + (by - bmin_y)) * gx + (bx - bmin_x), or -1; G is a
           power-of-two bucket >= gx*gy*gz.
    bmin:  [3] int32 the box's lowest block coordinate.  gdims: [3] int32 (gx, gy, gz).
    """

    grid: np.ndarray
    bmin: np.ndarray
    gdims: np.ndarray

    def device_args(self):
        return (self.grid, self.bmin, self.gdims)

    @staticmethod
    def box(block_lo: np.ndarray, block_hi: np.ndarray, grid_min: int = 1 << 20) -> "DenseGrid | None":
        """An all -1 grid over [block_lo, block_hi] (inclusive), or None when it would exceed DENSE_GRID_MAX.
        The array has a power-of-two length of at least grid_min (4 MiB of int32): a drive's chunks then share
        one size (a simulated forest drive's 32k-ray chunks need 2^19 to 2^20 cells), and every size is another
        compile of the update ops."""
        lo = np.asarray(block_lo, np.int64)
        dims = np.asarray(block_hi, np.int64) - lo + 1
        cells = int(np.prod(dims))
        if cells > DENSE_GRID_MAX:
            return None
        return DenseGrid(np.full(next_pow2(cells, grid_min), -1, np.int32), lo.astype(np.int32),
                         dims.astype(np.int32))

    def cells(self, block_coords: np.ndarray) -> np.ndarray:
        """[K, 3] block coords inside the box -> [K] int64 cell indices."""
        r = np.asarray(block_coords, np.int64) - self.bmin
        if np.any((r < 0) | (r >= self.gdims)):
            raise AssertionError("a block outside the chunk's key box: the box must contain every walk")
        gx, gy, _ = (int(v) for v in self.gdims)
        return (r[:, 2] * gy + r[:, 1]) * gx + r[:, 0]

    def coords(self, cells: np.ndarray) -> np.ndarray:
        """Inverse of `cells`: [K] cell indices -> [K, 3] int32 block coords."""
        c = np.asarray(cells, np.int64)
        gx, gy, _ = (int(v) for v in self.gdims)
        x = c % gx
        y = (c // gx) % gy
        z = c // (gx * gy)
        return (np.stack([x, y, z], axis=-1) + self.bmin).astype(np.int32)


def _dense_cell(bx, by, bz, bmin, gdims, size: int):
    import jax.numpy as jnp

    rx, ry, rz = bx - bmin[0], by - bmin[1], bz - bmin[2]
    inside = (rx >= 0) & (rx < gdims[0]) & (ry >= 0) & (ry < gdims[1]) & (rz >= 0) & (rz < gdims[2])
    cell = (rz * gdims[1] + ry) * gdims[0] + rx
    return jnp.where(inside, cell, size).astype(jnp.int32), inside


def dense_cells(block_keys, bmin, gdims, size: int):
    """Device side: block coords [..., 3] int32 -> (cell [...] int32, inside [...] bool) of a DenseGrid box;
    cells outside the box are `size` (a scatter with mode='drop' ignores them)."""
    return _dense_cell(block_keys[..., 0], block_keys[..., 1], block_keys[..., 2], bmin, gdims, size)


def lookup_rows(keys, grid_args, block_dim: int, sentinel: int):
    """Device side (jnp, jit-friendly): voxel keys -> layer rows through a LookupGrid.

    keys: [..., 3] int32 global voxel index. grid_args: LookupGrid.device_args() as device arrays.
    block_dim: static power of two. sentinel: row returned for keys whose block is not in the grid (use the
    layer capacity, so that scatters with mode='drop' ignore it).
    grid_args may also be DenseGrid.device_args() (3 arrays instead of 6).
    Returns (rows [...] int32, found [...] bool).
    """
    return lookup_rows_xyz(keys[..., 0], keys[..., 1], keys[..., 2], grid_args, block_dim, sentinel)


def lookup_rows_xyz(kx, ky, kz, grid_args, block_dim: int, sentinel: int):
    """`lookup_rows` on the three key components (each [...] int32): no stacked [..., 3] array, which would
    split an XLA fusion that computes the keys."""
    import jax.numpy as jnp

    shift = int(block_dim).bit_length() - 1
    # arithmetic shift == floor division for negatives
    b = [jnp.right_shift(k, shift) for k in (kx, ky, kz)]
    lx, ly, lz = (k - jnp.left_shift(bk, shift) for k, bk in zip((kx, ky, kz), b))
    if len(grid_args) == 3:
        grid, bmin, gdims = grid_args
        cell, inside = _dense_cell(*b, bmin, gdims, grid.shape[0])
        slot = grid[jnp.minimum(cell, grid.shape[0] - 1)]
    else:
        table, off, amin, alen, grid, gd = grid_args
        inside = None
        c = []
        for a in range(3):
            rel = b[a] - amin[a]
            ins = (rel >= 0) & (rel < alen[a])
            ca = table[off[a] + jnp.clip(rel, 0, alen[a] - 1)]   # compressed coordinate, -1 if unused
            ins = ins & (ca >= 0)
            inside = ins if inside is None else inside & ins
            c.append(ca)
        cell = (c[0] * gd[1] + c[1]) * gd[2] + c[2]
        slot = grid[jnp.clip(cell, 0, grid.shape[0] - 1)]
    found = inside & (slot >= 0)
    row = ((slot * block_dim + lz) * block_dim + ly) * block_dim + lx
    return jnp.where(found, row, sentinel).astype(jnp.int32), found
