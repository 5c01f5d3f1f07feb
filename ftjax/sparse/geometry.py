"""Kernel maps of a sparse U-Net input, built once per input on device and shared by every ensemble member.

Semantics are TorchSparse v2.0's (`spec/learning.md` §1.3), with coordinates kept *in level units*: a site of
level l (tensor stride s = 2**l) is stored as its absolute voxel index divided by s, so offsets are always
d in {-1, 0, 1}^3 and parity rules stay exact in integers.

* Submanifold 3x3x3 at level 0: `subm[q, k]` is the row of site q + d_k (k = (dz+1)*9 + (dy+1)*3 + (dx+1),
  x fastest, TorchSparse's offset order), or the padding index C_0 when that site is absent.
* Strided 3x3x3, stride 2, level l -> l+1: the coarse sites are every p = x + d (x an active level-l site) whose
  coordinates are all even and not below the batch-wide minimum of the level-l coordinates (TorchSparse's
  `coords_min` filter), de-duplicated; in level-(l+1) units q = p / 2. `down[l][q, k]` is the level-l row of
  2q + d_k. Per axis a site x reaches q = floor(x/2) and ceil(x/2) only, so each input proposes at most 8 sites.
* Transposed 3x3x3, stride 2, level l+1 -> l, on the same pairs with the roles swapped, onto the level-l rows in
  their order (so decoder outputs and encoder skips concatenate row-aligned): a fine site x takes coarse q with
  x = 2q + d_k. Per axis only q = floor(x/2) (d = x mod 2) and, for odd x, q = floor(x/2) + 1 (d = -1) exist,
  so `up[l]` lists 8 slots per fine row: `up_rows[l] [C_l, 8]` (coarse row, or padding C_{l+1}) and
  `up_k[l] [C_l, 8]` (the offset k of that pair).
* The head (transposed, stride 1) is a submanifold conv with the flipped kernel: `subm[:, ::-1]`.

Lookups go through a dense grid per level: every batch element gets its own box (its sites' bounds plus a margin
of two), all boxes of a level share one shape, and row ids are scattered into a flat int32 grid of a static
size (`GeometrySpec.grid_cells`); coordinates are unique per batch element, so the scatter is deterministic
(checked: a duplicate sets `DUPLICATE`). Sites are enumerated in grid order (batch, z, y, x), which is
deterministic on every backend. Row and grid capacities are static; overflow sets sticky error bits and the
host driver grows the spec and redoes, never truncates.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.errors import CapacityError, InputError

#: [27, 3] int32 (dx, dy, dz), TorchSparse v2.0 order: x fastest, then y, then z
OFFSETS = np.array([(dx, dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], np.int32)
MARGIN = 2
#: [8, 3] int32: slot j takes floor(x / 2) + SLOTS[j] per axis (the two coarse sites an axis can reach)
SLOTS = np.array([[(j >> a) & 1 for a in range(3)] for j in range(8)], np.int32)


class GeometryError(enum.IntFlag):
    """Sticky error bits of a Geometry. Bit l (l >= 1): level l has more sites than its row capacity; bit 8 + l:
    level l's boxes do not fit its grid; DUPLICATE: two valid rows of one batch element share a voxel."""

    ROWS = 0xFF
    GRID = 0xFF00
    DUPLICATE = 1 << 16
    BATCH_INDEX = 1 << 17


@dataclass(frozen=True)
class GeometrySpec:
    """Static sizes of a Geometry: `capacities[l]` rows of level l (level 0: the input's padded row count),
    `grid_cells[l]` cells of level l's lookup grid, `num_batches` batch elements (batch ids 0..B-1)."""

    levels: int
    capacities: tuple
    grid_cells: tuple
    num_batches: int = 1

    def __post_init__(self):
        if self.levels < 1 or len(self.capacities) != self.levels or len(self.grid_cells) != self.levels:
            raise ValueError(f"GeometrySpec: {self.levels} levels need as many capacities and grid sizes")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Level:
    """Sites of one level: coords [C_l, 3] int32 in level units, batch [C_l] int32, mask [C_l] bool (valid rows
    first is not required; padding rows have mask False)."""

    coords: jax.Array
    batch: jax.Array
    mask: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Geometry:
    """Kernel maps of every level (see the module docstring). Index C_l in a table of level l means "no site".

    levels:  tuple of L Level.
    subm:    [C_0, 27] int32, level-0 neighbour table.
    down:    tuple of L-1 [C_{l+1}, 27] int32, rows of level l.
    up_rows: tuple of L-1 [C_l, 8] int32, rows of level l+1.
    up_k:    tuple of L-1 [C_l, 8] int32, kernel offsets of those pairs.
    counts:  [L] int32, valid sites per level (may exceed a capacity when `error` is set).
    error:   [] int32, GeometryError bits; 0 = valid.
    """

    levels: tuple
    subm: jax.Array
    down: tuple
    up_rows: tuple
    up_k: tuple
    counts: jax.Array
    error: jax.Array


# ---------------------------------------------------------------------------------------------------------------
# Jitted core
# ---------------------------------------------------------------------------------------------------------------
_BIG = np.int32(1 << 29)


def _batch_bounds(coords, batch, mask, num_batches):
    """Per batch element lo/hi [B, 3] int32 of the valid coords (an empty element gets lo = hi = 0)."""
    b = jnp.where(mask, batch, num_batches)  # padding rows to an extra segment
    lo = jax.ops.segment_min(jnp.where(mask[:, None], coords, _BIG), b, num_batches + 1)[:num_batches]
    hi = jax.ops.segment_max(jnp.where(mask[:, None], coords, -_BIG), b, num_batches + 1)[:num_batches]
    empty = lo[:, 0] > hi[:, 0]
    return jnp.where(empty[:, None], 0, lo), jnp.where(empty[:, None], 0, hi)


def _frame(lo, hi, cells):
    """A grid frame: origin [B, 3], dims [3] (shared), and whether B * prod(dims) fits `cells`."""
    origin = lo - MARGIN
    dims = jnp.max(hi - lo, axis=0) + 2 * MARGIN + 1
    fits = jnp.prod(dims.astype(jnp.float32)) * lo.shape[0] <= cells
    return origin, dims.astype(jnp.int32), fits


def _flat(frame, coords, batch, valid, cells):
    """Flat grid index of coords (level units) of batch element `batch`; `cells` (the spare cell) where not valid
    or when the frame does not fit (results are then flagged, never used)."""
    origin, dims, fits = frame
    loc = coords - origin[jnp.clip(batch, 0, origin.shape[0] - 1)]
    inside = jnp.all((loc >= 0) & (loc < dims), axis=-1)
    idx = ((batch * dims[2] + loc[..., 2]) * dims[1] + loc[..., 1]) * dims[0] + loc[..., 0]
    return jnp.where(valid & inside & fits, idx, cells)


def _scatter_rows(idx, n_rows, cells):
    """Grid [cells + 1] int32 holding each row's id at its cell (-1 elsewhere; the spare cell stays -1)."""
    grid = jnp.full((cells + 1,), -1, jnp.int32).at[idx].set(jnp.arange(n_rows, dtype=jnp.int32))
    return grid.at[cells].set(-1)


def _lookup(grid, frame, coords, batch, valid, cells, pad):
    """Rows at coords (any leading shape) or `pad` where absent."""
    r = grid[_flat(frame, coords, batch, valid, cells)]
    return jnp.where(valid & (r >= 0), r, pad).astype(jnp.int32)


def _coarse_sites(coords, batch, mask, frame_c, cells_c, cap_c, cmin):
    """TorchSparse v2.0's stride-2 output sites of one level: (Level, count)."""
    lo = jnp.floor_divide(coords, 2)
    hi = lo + (coords & 1)                                       # ceil(x / 2)
    cand = jnp.where(jnp.asarray(SLOTS)[None] == 1, hi[:, None, :], lo[:, None, :])      # [C, 8, 3]
    ok = mask[:, None] & jnp.all(2 * cand >= cmin, axis=-1)      # p = 2q >= coords_min (TorchSparse filter)
    bb = jnp.broadcast_to(batch[:, None], ok.shape)
    idx = _flat(frame_c, cand, bb, ok, cells_c).reshape(-1)
    marked = jnp.zeros((cells_c + 1,), jnp.bool_).at[idx].set(True).at[cells_c].set(False)
    count = jnp.sum(marked, dtype=jnp.int32)
    flat = jnp.nonzero(marked, size=cap_c, fill_value=cells_c)[0].astype(jnp.int32)
    valid = jnp.arange(cap_c) < count
    origin, dims, _ = frame_c
    x = flat % dims[0]
    r = flat // dims[0]
    y = r % dims[1]
    r = r // dims[1]
    z = r % dims[2]
    b = jnp.where(valid, r // dims[2], 0).astype(jnp.int32)
    c = jnp.stack([x, y, z], -1).astype(jnp.int32) + origin[b]
    c = jnp.where(valid[:, None], c, 0)
    return Level(c, b, valid), count


def build_geometry_core(coords, batch, mask, spec: GeometrySpec, cmin=None) -> Geometry:
    """All kernel maps of one input (jittable and vmappable; `spec` static).

    coords: [C_0, 3] int32 absolute voxel keys; batch: [C_0] int32 in [0, spec.num_batches); mask: [C_0] bool.
    C_0 must equal spec.capacities[0]. Valid rows must be unique per batch element (checked: DUPLICATE).
    cmin: [3] int32, the level-0 minimum of TorchSparse's `coords_min` filter; default the valid coords' minimum
    (pass a whole scene's minimum to reproduce the whole scene inside a tile). Level l+1's minimum is
    ceil(m_l / 2), which is exactly the minimum of its sites.
    """
    coords = jnp.asarray(coords, jnp.int32)
    batch = jnp.asarray(batch, jnp.int32)
    mask = jnp.asarray(mask, jnp.bool_)
    nb = spec.num_batches
    if coords.shape[0] != spec.capacities[0]:
        raise ValueError(f"build_geometry_core: {coords.shape[0]} rows for capacity {spec.capacities[0]}")
    error = jnp.where(jnp.any(mask & ((batch < 0) | (batch >= nb))), int(GeometryError.BATCH_INDEX), 0)
    mask = mask & (batch >= 0) & (batch < nb)
    lo, hi = _batch_bounds(coords, batch, mask, nb)
    offs = jnp.asarray(OFFSETS)
    if cmin is None:
        cmin = jnp.min(jnp.where(mask[:, None], coords, _BIG), axis=0)
    cmin = jnp.asarray(cmin, jnp.int32)

    levels = [Level(jnp.where(mask[:, None], coords, 0), jnp.where(mask, batch, 0), mask)]
    counts = [jnp.sum(mask, dtype=jnp.int32)]
    frames, grids = [], []
    down, up_rows, up_k = [], [], []
    for l in range(spec.levels):
        lev, cells, cap = levels[l], spec.grid_cells[l], spec.capacities[l]
        frame = _frame(lo, hi, cells)
        error = error | jnp.where(frame[2], 0, 1 << (8 + l))
        idx = _flat(frame, lev.coords, lev.batch, lev.mask, cells)
        grid = _scatter_rows(idx, cap, cells)
        if l == 0:
            dup = jnp.any(lev.mask & (grid[idx] != jnp.arange(cap)))
            error = error | jnp.where(dup & frame[2], int(GeometryError.DUPLICATE), 0)
        frames.append(frame)
        grids.append(grid)
        if l + 1 < spec.levels:
            lo, hi = jnp.floor_divide(lo, 2), -jnp.floor_divide(-hi, 2)
            frame_c = _frame(lo, hi, spec.grid_cells[l + 1])
            nxt, cnt = _coarse_sites(lev.coords, lev.batch, lev.mask, frame_c, spec.grid_cells[l + 1],
                                     spec.capacities[l + 1], cmin)
            error = error | jnp.where(cnt > spec.capacities[l + 1], 1 << (l + 1), 0)
            levels.append(nxt)
            counts.append(cnt)
            cmin = -jnp.floor_divide(-cmin, 2)

    # level-0 submanifold table
    lev0 = levels[0]
    nbr = lev0.coords[:, None, :] + offs[None]
    m0 = jnp.broadcast_to(lev0.mask[:, None], nbr.shape[:2])
    b0 = jnp.broadcast_to(lev0.batch[:, None], nbr.shape[:2])
    subm = _lookup(grids[0], frames[0], nbr, b0, m0, spec.grid_cells[0], spec.capacities[0])

    for l in range(spec.levels - 1):
        fine, coarse = levels[l], levels[l + 1]
        cap_f, cap_c = spec.capacities[l], spec.capacities[l + 1]
        # down: coarse q reads fine 2q + d_k
        p = 2 * coarse.coords[:, None, :] + offs[None]
        mc = jnp.broadcast_to(coarse.mask[:, None], p.shape[:2])
        bc = jnp.broadcast_to(coarse.batch[:, None], p.shape[:2])
        down.append(_lookup(grids[l], frames[l], p, bc, mc, spec.grid_cells[l], cap_f))
        # up: fine x takes coarse floor(x/2) + j per axis, j = 1 only for odd x; d = x - 2q
        sel = jnp.asarray(SLOTS)
        odd = fine.coords & 1
        q = jnp.floor_divide(fine.coords, 2)[:, None, :] + sel[None]
        ok = fine.mask[:, None] & jnp.all((sel[None] == 0) | (odd[:, None, :] == 1), axis=-1)
        d = fine.coords[:, None, :] - 2 * q
        k = (d[..., 2] + 1) * 9 + (d[..., 1] + 1) * 3 + (d[..., 0] + 1)
        bf = jnp.broadcast_to(fine.batch[:, None], ok.shape)
        rows = _lookup(grids[l + 1], frames[l + 1], q, bf, ok, spec.grid_cells[l + 1], cap_c)
        up_rows.append(rows)
        up_k.append(jnp.where(rows < cap_c, k, 0).astype(jnp.int32))
    return Geometry(tuple(levels), subm, tuple(down), tuple(up_rows), tuple(up_k), jnp.stack(counts),
                    error.astype(jnp.int32))


# ---------------------------------------------------------------------------------------------------------------
# Host side: sizes, growth, the driver
# ---------------------------------------------------------------------------------------------------------------
def row_bucket(n: int) -> int:
    """Smallest row bucket >= n: 256, then four buckets per octave (1, 1.25, 1.5, 1.75 times a power of two), so
    padding stays under 25 % of the rows while a size range compiles a few shapes only."""
    n = max(int(n), 1)
    if n <= 256:
        return 256
    step = 1 << (int(np.floor(np.log2(n))) - 2)
    return int(-(-n // step) * step)


def level_counts(coords, batch=None, levels: int = 5, cmin=None) -> list:
    """Host numpy count of the sites of every level under the stride-2 rule (for sizing; the jitted core is
    the reference and flags any overflow). coords [N, 3] int (unique per batch element), batch [N] or None,
    cmin [3] as in `build_geometry_core`."""
    c = np.asarray(coords, np.int64).reshape(-1, 3)
    b = np.zeros(len(c), np.int64) if batch is None else np.asarray(batch, np.int64).reshape(-1)
    counts = [len(c)]
    sel = SLOTS.astype(np.int64)
    for _ in range(levels - 1):
        if len(c) == 0:
            counts.append(0)
            continue
        cmin = c.min(axis=0) if cmin is None else np.asarray(cmin, np.int64)
        lo = np.floor_divide(c, 2)
        cand = (lo[:, None, :] + sel[None] * (c[:, None, :] & 1)).reshape(-1, 3)
        bb = np.repeat(b, 8)
        ok = np.all(2 * cand >= cmin, axis=1)
        cand, bb = cand[ok], bb[ok]
        base = cand.min(axis=0)
        span = cand.max(axis=0) - base + 1
        key = ((bb * span[2] + (cand[:, 2] - base[2])) * span[1] + (cand[:, 1] - base[1])) * span[0] + \
            (cand[:, 0] - base[0])
        _, first = np.unique(key, return_index=True)
        c, b = cand[first], bb[first]
        counts.append(len(c))
        cmin = -np.floor_divide(-cmin, 2)
    return counts


def _pow2(n: float) -> int:
    return int(1 << int(np.ceil(np.log2(max(float(n), 1.0)))))


def grid_cells_for(coords: np.ndarray, batch: np.ndarray | None, levels: int, num_batches: int = 1,
                   slack: int = 0) -> tuple:
    """Grid sizes per level for these coords (host numpy), as the core lays its boxes out; `slack` voxels are
    added to every box edge (for coordinates that move afterwards, e.g. augmentation)."""
    c = np.asarray(coords, np.int64).reshape(-1, 3)
    b = np.zeros(len(c), np.int64) if batch is None else np.asarray(batch, np.int64).reshape(-1)
    if len(c) == 0:
        span = np.zeros(3, np.int64)
    else:
        order = np.argsort(b, kind="stable")
        cb, bb = c[order], b[order]
        starts = np.flatnonzero(np.r_[True, bb[1:] != bb[:-1]])
        span = (np.maximum.reduceat(cb, starts) - np.minimum.reduceat(cb, starts)).max(axis=0)
    span = span + slack
    out = []
    for _ in range(levels):
        out.append(_pow2(num_batches * np.prod((span + 2 * MARGIN + 1).astype(np.float64))))
        span = span // 2 + 1
    return tuple(out)


def spec_for(n_rows: int, levels: int, coords=None, batch=None, num_batches: int = 1, ratio: float = 0.5,
             slack: int = 0, cmin=None) -> GeometrySpec:
    """A first GeometrySpec for an input of n_rows valid rows: level 0 holds row_bucket(n_rows); with coords, the
    coarser levels hold buckets of their site counts (`level_counts`, times `1 + slack / 16` for coordinates that
    move afterwards) and the grids fit the boxes; without, level l+1 gets `ratio` times level l and the grids a
    cube guess. Either way the core flags what does not fit and `grow_spec` enlarges it."""
    caps = [row_bucket(n_rows)]
    if coords is not None:
        counts = level_counts(coords, batch, levels, cmin)
        caps += [row_bucket(int(np.ceil(n * (1.0 + slack / 16.0)))) for n in counts[1:]]
    else:
        for _ in range(levels - 1):
            caps.append(row_bucket(int(np.ceil(caps[-1] * ratio))))
    if coords is None:
        edge = int(np.ceil(n_rows ** (1 / 2))) + 8
        cells = tuple(_pow2(num_batches * (edge // 2 ** l + 2 * MARGIN + 1) ** 3) for l in range(levels))
    else:
        cells = grid_cells_for(coords, batch, levels, num_batches, slack)
    return GeometrySpec(levels, tuple(caps), cells, num_batches)


def grow_spec(spec: GeometrySpec, error: int, counts=None) -> GeometrySpec:
    """The next spec after a Geometry came back with `error`: an overflowed level gets a bucket of 1.5 times its
    capacity, or of its site count when `counts` (the Geometry's, [L] or [E, L]) is given; an overflowed grid
    grows 4x. Raises InputError for errors that growing cannot fix (duplicate voxels, bad batch ids)."""
    error = int(error)
    if error & GeometryError.DUPLICATE:
        raise InputError("sparse input: two rows of one sample share a voxel; ForestTrav clouds hold one row per "
                         "voxel (de-duplicate the cloud, e.g. keep the first row of each voxel key)")
    if error & GeometryError.BATCH_INDEX:
        raise InputError(f"sparse input: batch ids outside [0, {spec.num_batches})")
    caps = list(spec.capacities)
    cells = list(spec.grid_cells)
    need = None if counts is None else np.asarray(counts).reshape(-1, spec.levels).max(axis=0)
    for l in range(spec.levels):
        if error & (1 << l) and l > 0:
            caps[l] = row_bucket(max(caps[l] * 1.5, 0 if need is None else need[l]))
        if error & (1 << (8 + l)):
            cells[l] *= 4
    if max(cells) > (1 << 31) - 2:
        raise CapacityError("sparse input: the lookup grid would exceed 2**31 cells; predict in tiles "
                            "(ftjax.models.predict tiles large scenes)")
    return GeometrySpec(spec.levels, tuple(caps), tuple(cells), spec.num_batches)


@partial(jax.jit, static_argnames=("spec",))
def _build_jit(coords, batch, mask, cmin, spec):
    return build_geometry_core(coords, batch, mask, spec, cmin)


def pad_rows(capacity: int, *arrays):
    """Host: pad each [N, ...] array with zero rows to `capacity` rows; returns the arrays and a [capacity] mask."""
    n = len(arrays[0])
    out = []
    for a in arrays:
        a = np.asarray(a)
        p = np.zeros((capacity,) + a.shape[1:], a.dtype)
        p[:n] = a
        out.append(p)
    mask = np.zeros(capacity, bool)
    mask[:n] = True
    return out, mask


def build_geometry(coords, batch=None, levels: int = 5, spec: GeometrySpec | None = None,
                   max_tries: int = 12, cmin=None):
    """Host driver: the Geometry of one input, grown and redone until nothing overflows.

    coords: [N, 3] int voxel keys; batch: [N] int or None (one sample); cmin: see `build_geometry_core`.
    Returns (Geometry, spec, mask) where the input rows are rows 0..N-1 of level 0 (mask [C_0]).
    """
    coords = np.asarray(coords)
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise InputError(f"sparse input: coords must be [N, 3], got {coords.shape}")
    n = len(coords)
    b = np.zeros(n, np.int32) if batch is None else np.asarray(batch, np.int32)
    nb = int(b.max()) + 1 if n else 1
    if n and cmin is None:
        cmin = coords.min(axis=0)
    cmin = np.zeros(3, np.int32) if cmin is None else np.asarray(cmin, np.int32)
    if spec is None:
        spec = spec_for(n, levels, coords, b, nb, cmin=cmin)
    elif spec.capacities[0] < n:
        raise InputError(f"sparse input: {n} rows exceed the spec's capacity {spec.capacities[0]}")
    (pc, pb), mask = pad_rows(spec.capacities[0], coords.astype(np.int32), b)
    for _ in range(max_tries):
        geom = _build_jit(pc, pb, mask, cmin, spec)
        err = int(geom.error)
        if err == 0:
            return geom, spec, mask
        spec = grow_spec(spec, err, geom.counts)
        if spec.capacities[0] != len(pc):
            raise AssertionError("level 0 never grows")
    raise CapacityError(f"sparse input: geometry still overflows after {max_tries} growths (error {err:#x})")


def compact_rows(mask, capacity: int, *arrays):
    """Valid rows first, in their order, padded with zeros to `capacity` rows (jittable).

    mask: [R] bool; arrays: [R, ...]. Returns (new_mask [capacity], *arrays [capacity, ...], overflow [] bool):
    overflow is True when more than `capacity` rows are valid (the extra rows are then missing: redo larger).
    """
    mask = jnp.asarray(mask, jnp.bool_)
    n = jnp.sum(mask, dtype=jnp.int32)
    idx = jnp.nonzero(mask, size=capacity, fill_value=mask.shape[0])[0]
    new_mask = jnp.arange(capacity) < n
    out = []
    for a in arrays:
        a = jnp.asarray(a)
        ap = jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:], a.dtype)])
        out.append(ap[idx])
    return (new_mask, *out, n > capacity)
