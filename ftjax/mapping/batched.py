"""The `batched` ordering (GPU-like, `spec/mapping.md` §2.5, §9): per batch, all misses, then all hits.

A batch is applied by a few jitted device ops that the host driver (`api.py`) chains:

1. `walk_op` then `miss_op`, once per batch (more for very long rays). `walk_op` reads no map state (the driver
   runs it on a second CPU device when there is one): its rows are *segment rows* (`rowwalk`), each ray's
   visits cut at crossings of its dominant axis into rows of at most 32, each row walked in walk order from a
   merge-rank seed, so one static shape serves every ray length; each visit is mapped to a layer row through
   the chunk's lookup (`blocks.DenseGrid` or `LookupGrid`). `miss_op` applies the misses against the pre-batch
   state, fully parallel: `occ = max(vmin, (occ == inf ? 0 : occ) + Σ δ)` with δ from
   `rules.miss_increment`, `miss += Σ is_miss`, `trav += Σ chord`. Misses never change S, μ or n, so several
   miss ops of a batch are the same as one fused miss phase. The scatter-adds start from the stored value and
   add the increments in ray order, so a voxel that is only missed in a batch gets exactly the sequential
   (OHM CPU) value. Rows whose seed is outside the placement's proven envelope (never seen on real rays) are
   redone with one unseeded row per ray in power-of-two widths: the ordered walk itself.
2. `hit_prep_op` (state-free) then `hit_op` once per batch: the batch's samples sorted by sample voxel (stable,
   so ray order within a voxel), skipping the secondary-sample pass at run time when the batch has none.
   Every sample's *prior* state (mean, covariance, intensity statistics, count) is computed in closed form from
   segmented exclusive prefix sums in voxel-local float64 coordinates:
     mean        mu_k = m0 + Σ_{j<k} (z_j - m0) / c_k                  (unquantised inside the group)
     covariance  c_k P_k = Q0 + Σ_{j<k} c_j/(c_j+1) d_j d_jᵀ,  d_j = z_j - mu_j, Q0 = c0 P0 (or the seed)
     intensity   I_k = I0 + Σ_{j<k} (i_j - I0) / c_k,   c_k cov_k = E0 + Σ_{j<k} (I_j - i_j)²/(c_j+1)
   with c_k = c0 + k (c0 = 0 after a re-initialisation, which can only fire at a group's first sample; see
   below). The NDT-TM hit/miss rule is then evaluated for every sample at once with its own prior covariance
   (one closed-form 3x3 Cholesky per sample), and the group's final state comes from applying OHM's exact
   per-sample rules (`rules.cov_hit`, `intensity_on_hit`, the mean update) to the group's *last* sample with
   its prior state. A voxel hit once in a batch therefore gets exactly OHM's CPU result; for several hits the
   only differences are the unquantised mean within the group (as OHM's GPU kernel 2) and float rounding.
   Occupancy: `min(vmax, base + h + h + ...)` by an in-order scatter-add. Secondary samples: the same
   prior-state construction for Welford (a Chan merge: M2_k = M2_0 + Σy² - (Σy)²/n_k, y = r - mean0) and
   OHM's exact `secondary_add` for the last sample of each voxel.

Sample-voxel traversal: `|z - s| - entry`, where entry is the ray's true entry range into its sample voxel
(the exit of its last walked voxel; the start voxel's exit for a two-voxel ray with exclude-origin; 0 when start
and sample share a voxel). This is the clean version of OHM's stale `last_exit_range` quirk (§4.3), which the
`exact` ordering keeps.

Limitation (documented, spec §9): re-initialisation is evaluated only at a group's first sample. After one hit
the occupancy is at least vmin + h, above the re-initialisation threshold whenever h > reinit_value - vmin
(hit_prob > 0.65 with the defaults); with smaller hit probabilities a mid-group re-initialisation is missed.

Error bits (`MapError`) are sticky: an op that receives a non-zero error, or detects one (a visit whose block is
not in the lookup grid, a walk that needs more than M steps), changes nothing and passes the bits on, so the
host can check once per batch (or chunk) and redo from the first failed op.
"""
from __future__ import annotations

import enum
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import rules
from .blocks import _dense_cell, dense_cells, lookup_rows, lookup_rows_xyz, rows_to_keys
from .keys import voxel_centre
from .layers import Layers
from .params import MapParams, fdiv, no_fma
from .rowwalk import ray_geometry, walk_rows
from .scatter import ADD, SET, scatter_combine
from .visits import end_enter_range, walk_visits_impl
from .walk import _geometry, _per_ray, reduce3

F32 = jnp.float32
F64 = jnp.float64
U32 = jnp.uint32


class MapError(enum.IntFlag):
    NONE = 0
    MISSING_BLOCK = 1      # a visit / sample falls in a block that is not allocated (or not in the grid)
    WALK_OVERFLOW = 2      # a ray needs more visit slots than the op's max_steps
    NDT_OVERFLOW = 4       # more NDT-rule visits than the op's ndt_slots capacity
    NEEDS_ORDERED = 8      # seeded segment rows outside the merge placement's envelope: redo them unseeded


def _ray_length(start, end, ax: int = -1):
    d = end - start
    dx, dy, dz = (d[0], d[1], d[2]) if ax == 0 else (d[..., 0], d[..., 1], d[..., 2])
    l2 = no_fma(dx * dx) + no_fma(dy * dy)
    return jnp.sqrt(l2 + no_fma(dz * dz))


def _start_exit(start, end, key_start, params: MapParams, ax: int = -1):
    """Exit range of the start voxel along the ray (m), for rays whose walk visited nothing. [N, 3] inputs, or
    [3, N] with ax 0."""
    c = voxel_centre(key_start, params)
    d = end - start
    length = _ray_length(start, end, ax)
    half = 0.5 * params.resolution
    bound = jnp.where(d < 0, c - half, c + half)
    t = jnp.where(d != 0, fdiv((bound - start) * _per_ray(length, ax), jnp.where(d != 0, d, 1.0)), jnp.inf)
    return jnp.clip(reduce3(jnp.minimum, t, ax), 0.0, length)


def pack_bits(mask):
    """mask [S] bool (S a multiple of 32) -> [S/32] uint32: bit i % 32 of word i // 32 is mask[i]."""
    bits = mask.reshape(-1, 32).astype(U32) << jnp.arange(32, dtype=U32)
    return jnp.sum(bits, axis=1, dtype=U32)                  # distinct bits: the sum is the OR


def pack_mask(mask):
    """`compact_words`'s input: mask [S] bool (S a multiple of 32) -> (word [S/32] uint32 (`pack_bits`), cnt,
    excl [S/32] int32 (popcounts and their exclusive running sum), total [] int32: the True count)."""
    word = pack_bits(mask)
    cnt = lax.population_count(word).astype(jnp.int32)
    incl = jnp.cumsum(cnt)
    return word, cnt, incl - cnt, incl[-1]


def compact_words(words, size: int):
    """Flat indices [size] int32 of the True entries of a mask, from its `pack_mask` words: ascending, padded
    with S (entries beyond `size` are dropped; the caller checks the count, words[3]).

    For sparse masks: each non-empty word writes its index at its first output slot (the running popcount
    before it) and a running maximum hands every output k its word; a 5-step popcount search finds the bit
    inside the word. The cost is ~S/32 word ops plus ~size, with no prefix sum or scatter over all S entries
    (which cost ~10 ns per entry on CPU), and ~2x faster than a binary search over the running popcounts for
    every output."""
    word, cnt, excl, total = words
    nw = word.shape[0]
    s = nw * 32
    k = jnp.arange(size, dtype=jnp.int32)
    # each non-empty word's first output slot (distinct); the empty words get distinct slots >= size (dropped),
    # so that the scatter's unique-indices promise holds for every index
    wi = jnp.arange(nw, dtype=jnp.int32)
    first = jnp.where(cnt > 0, excl, size + wi)
    owner = jnp.zeros(size, jnp.int32).at[first].set(wi, mode="drop", unique_indices=True)
    w = lax.cummax(owner, axis=0)
    rank = k - excl[w]
    x = word[w]
    pos = jnp.zeros(size, jnp.int32)
    for width in (16, 8, 4, 2, 1):                          # the rank-th set bit of x
        low = lax.population_count(x & np.uint32((1 << width) - 1)).astype(jnp.int32)
        up = rank >= low
        rank = jnp.where(up, rank - low, rank)
        x = jnp.where(up, x >> width, x)
        pos = pos + jnp.where(up, width, 0)
    return jnp.where(k < total, w * 32 + pos, s)


def take_columns(x, idx):
    """x [3, P], idx [N] -> [3, N] contiguous: one gather per axis row (a gather of columns makes XLA build an
    [N, 3] array and transpose it inside every consumer, unvectorised)."""
    return jnp.stack([x[0][idx], x[1][idx], x[2][idx]])


# ----------------------------------------------------------------------------------------------------------------
# 1. miss phase
# ----------------------------------------------------------------------------------------------------------------
NO_VISIT = -1        # walk_op row code: an empty slot
MISSING_ROW = -2     # walk_op row code: a visit whose block is not in the chunk's lookup
NDT_FEW = 4          # miss_op: the NDT rule runs on 1/NDT_FEW of its capacity when the slots needing it fit there
MIN_NDT_FEW = 256    # (and only when that is at least this many slots)


@partial(jax.jit, static_argnames=("params",))
def ray_geometry_op(start, end, key_start, key_end, params: MapParams):
    """`rowwalk.ray_geometry` of a chunk's rays ([3, P] per-axis inputs), once per chunk on the walking device:
    walk_op gathers it per row instead of recomputing it for each of a ray's ~4 rows."""
    return ray_geometry(start, end, key_start, key_end, params.resolution, params.region_dim)


@partial(jax.jit, static_argnames=("params", "max_steps"))
def walk_op(geometry, key_start, key_end, ray_valid, clipped_end, ray, seg_axis, seg_kbeg, seg_kend, grid,
            params: MapParams, max_steps: int):
    """The state-free half of the miss phase: walk one group of segment rows and look up each visit's layer row.

    It reads no layer, so the driver can run it on a second device while `miss_op` applies the previous group
    (and it compiles once for every block capacity).
    The chunk's rays (per-axis arrays first, `walk._geometry`'s ax 0; P = the chunk's padded ray count, put on
    the device once per chunk): geometry: their `ray_geometry_op`; key_start, key_end: [3, P] int32;
    ray_valid, clipped_end: [P] bool.
    The rows (`rowwalk.plan_rows_np`; a ray's rows are consecutive, rays in batch order): ray [N] int32, the
    chunk ray of each row (-1: a padding row); seg_axis, seg_kbeg, seg_kend: [N] int32, the visits of row i
    are those of its ray with seg_axis step count in [seg_kbeg, seg_kend); max_steps: the row width W.
    grid: the chunk's lookup (`DenseGrid` or `LookupGrid` device_args()).
    Returns (rows [N, W] uint32: per slot in walk order, the layer row of the visit (NO_VISIT / MISSING_ROW as
    2^32 - 1 / 2^32 - 2 for an empty slot / a block not in the lookup: out of range of every layer); chord
    [N, W] float32: the visit's exit - enter range in m; bits [] int32: MapError MISSING_BLOCK, WALK_OVERFLOW
    (a row with more than W visits), NEEDS_ORDERED (a seeded row outside the merge placement's envelope: redo
    its ray unseeded)). The walk emits both as one uint64 per step (one output, so XLA computes each step once);
    the transpose to ray order splits them into the two arrays the miss op reads as they are (one pass that
    costs less than the transpose of the packed words alone, ~0.6 against ~0.8 ms per op on one core).
    """
    r = jnp.maximum(ray, 0)
    geometry = tuple(take_columns(g, r) if g.ndim == 2 else g[r] for g in geometry)
    key_start, key_end = take_columns(key_start, r), take_columns(key_end, r)
    ray_valid, clipped_end = ray_valid[r] & (ray >= 0), clipped_end[r]
    bd = int(params.block_dim)

    def row_and_chord(kx, ky, kz, enter, exit_, valid):
        # the walk's only per-slot output, so that XLA computes each step once: the layer row code in the low
        # 32 bits, the float32 chord in the high 32
        rows, _ = lookup_rows_xyz(kx, ky, kz, grid, bd, MISSING_ROW)
        word = lax.bitcast_convert_type(jnp.where(valid, rows, NO_VISIT), U32)
        chord = lax.bitcast_convert_type((exit_ - enter).astype(F32), U32)
        return word.astype(jnp.uint64) | (chord.astype(jnp.uint64) << 32)

    out, overflow, envelope_ok = walk_rows(geometry, key_start, key_end, seg_axis, seg_kbeg, seg_kend, max_steps,
                                           params.exclude_origin, ~clipped_end, ray_valid, row_and_chord)
    # [W, N] uint64 -> [2, N, W] uint32 (the low, row word first): row-major [N, W] is ray order, the adds' order
    split = jnp.transpose(lax.bitcast_convert_type(out, U32), (2, 1, 0))
    rows, chord = split[0], lax.bitcast_convert_type(split[1], F32)
    missing = jnp.any(rows == np.uint32(MISSING_ROW & 0xFFFFFFFF))
    bits = jnp.where(missing, int(MapError.MISSING_BLOCK), 0)
    bits = bits | jnp.where(jnp.any(overflow), int(MapError.WALK_OVERFLOW), 0)
    bits = jnp.where(envelope_ok, bits, int(MapError.NEEDS_ORDERED)).astype(jnp.int32)
    return rows, chord, bits


def sampled_words(C: int) -> int:
    """Words of the `sampled_bits_op` mask of C layer rows."""
    return -(-C // 32)


@partial(jax.jit, static_argnames=("used", "threshold"))
def sampled_bits_op(count, used: int, threshold: int):
    """[ceil(C / 32)] uint32: bit v % 32 of word v // 32 is count[v] >= threshold (the miss op's test for the
    NDT rule), from count [C] uint32 whose rows >= used (static) are all zero.

    The miss op tests every visit; this mask (4 MB at the bench's 33.5 M rows, one 64-byte line per 512-voxel
    block) is read instead of the count layer (134 MB there, one line per 16 voxels): the miss ops of 300k bench
    rays on one core took 0.38 s against 0.42 s. The driver builds the mask once per integrate call and
    `hit_op` keeps it current."""
    C = count.shape[0]
    u = min(used, C)
    n = sampled_words(u)
    x = jnp.zeros(n * 32, U32).at[:u].set(count[:u])
    return jnp.zeros(sampled_words(C), U32).at[:n].set(pack_bits(x >= threshold))


def _sampled(bits, r, C: int):
    """[S] bool: the `sampled_bits_op` bit of layer rows r [S] uint32 (false for r >= C, the layers' rows)."""
    ri = jnp.minimum(r, C - 1)
    return (r < C) & (((bits[ri >> 5] >> (ri & 31)) & 1) != 0)


@partial(jax.jit, static_argnames=("params", "ndt_slots"), donate_argnames=("occ", "miss", "trav"))
def miss_op(occ, miss, trav, count, cov, mean_coord, err, rows, chord, walk_bits, ray, start, end, block_coords,
            sampled, params: MapParams, ndt_slots: int):
    """Apply one group of segment rows' misses (order-free) against the current state (`walk_op` walked them).

    occ, miss, trav: [C] layers (donated, updated); count, cov, mean_coord: [C] read only.
    err: [] int32 sticky MapError bits.
    rows, chord, walk_bits: `walk_op`'s outputs for the N rows; ray [N] int32: the chunk ray of each row;
    start, end: [3, P] float64, the chunk's rays (as given to walk_op).
    block_coords: [B_cap, 3] int32 block coordinate of each storage slot.
    sampled: [ceil(C / 32)] uint32, `sampled_bits_op` of count (with NDT and sample_threshold >= 1; else None).
    ndt_slots: static capacity K for the visits that need the NDT likelihood (voxels with >= sample_threshold
      samples); more sets NDT_OVERFLOW and the host redoes the op with a larger K. When K / NDT_FEW suffice,
      only that many are evaluated.
    Occupancy is clamped at vmin on every visit, as OHM does (the plain misses in the scatter's combiner; the
    NDT increments, <= 0, are added in ray order and their voxels clamped once after, which is the same value:
    increments <= 0 and the clamp are monotone), so a map value is never below vmin.
    Returns (occ, miss, trav, err).
    """
    C = occ.shape[0]
    bd = int(params.block_dim)
    W = rows.shape[1]
    ndt = params.ndt
    # flat [S] slots in ray order (row-major); S = N * W is a multiple of 32 for every op the driver builds
    r, chord = rows.reshape(-1), chord.reshape(-1)
    bits = walk_bits
    # the layers are read here, never inside the walk's loop (there a read of a donated layer made XLA copy the
    # whole layer, and even a read of `count` made the loop ~25 % slower)
    if ndt:
        if params.sample_threshold >= 1:
            # a voxel with samples has been hit, so it is observed: the count alone decides, read from its bit
            need = _sampled(sampled, r, C)
        else:
            need = (r < C) & (occ[jnp.minimum(r, C - 1)] != jnp.inf)
        # the few visits that need the NDT likelihood (forest rays: ~1 % of the slots)
        words = pack_mask(need)
        n_need = words[3]
        bits = bits | jnp.where(n_need > ndt_slots, int(MapError.NDT_OVERFLOW), 0)
        S = r.shape[0]

        def terms(idx):
            # for compacted slots idx [k] (S: none): their layer rows (C: none), prior occupancy and miss count,
            # and NDT increments
            ic = jnp.minimum(idx, S - 1)
            gk = jnp.minimum(r[ic], C - 1).astype(jnp.int32)
            ray_k = jnp.maximum(ray[ic // W], 0)
            keys = rows_to_keys(gk, block_coords, bd, jnp)
            mean_pos = rules.mean_decode(mean_coord[gk], params.resolution) + voxel_centre(keys, params)
            p_occ, p_miss = occ[gk], miss[gk]
            d_k, m_k = rules.miss_increment(p_occ, cov[gk], mean_pos, count[gk],
                                            take_columns(start, ray_k).T, take_columns(end, ray_k).T, params)
            return jnp.where(idx < S, gk, C), p_occ, p_miss, d_k, m_k.astype(U32)

        few = ndt_slots // NDT_FEW
        if few >= MIN_NDT_FEW:
            # the compaction, gathers and rule cost per slot of capacity: when the op's slots needing the rule fit
            # in a quarter of it (the common case), only that quarter is computed; the rest is padding the scatters
            # drop (captured forest op, one core: 6.3 -> 5.4 ms)
            def in_few(words):
                return tuple(jnp.concatenate([x, jnp.full(ndt_slots - few, fill, x.dtype)])
                             for x, fill in zip(terms(compact_words(words, few)), (C, 0, 0, 0, 0)))

            nrow, p_occ, p_miss, d_k, m_k = lax.cond(n_need <= few, in_few,
                                                     lambda w: terms(compact_words(w, ndt_slots)), words)
        else:
            nrow, p_occ, p_miss, d_k, m_k = terms(compact_words(words, ndt_slots))
        prior = (p_occ, p_miss)
    else:
        prior = ()
    err_out = (err | bits).astype(jnp.int32)
    m_val, zero, one, vmin = np.float32(params.miss_value), np.float32(0.0), np.uint32(1), params.vmin

    def apply(occ, miss, trav, prior):
        # Every visit gets the plain miss (an unobserved voxel's first miss sets v = m, as OHM): one scatter over
        # one index array, in ray order, so a voxel only missed gets exactly the sequential (OHM CPU) value. A
        # voxel's visits all need the NDT rule or none do (it depends on the pre-op state only): those voxels are
        # then set back to their prior value and get their NDT increments, in ray order.
        # The barrier keeps the prior-value gathers ahead of the in-place scatters (else XLA copies the layers).
        occ, miss, prior = lax.optimization_barrier((occ, miss, prior))
        # one variadic scatter for all the layers; the chords and rows serve as the combiners' ignored updates
        layers, updates, fns = [occ], [chord], [lambda v, _: jnp.maximum(jnp.where(v == np.inf, zero, v) + m_val,
                                                                         vmin)]
        if params.ndt_tm:
            layers, updates, fns = layers + [miss], updates + [r], fns + [lambda v, _: v + one]
        if params.traversal:
            layers, updates, fns = layers + [trav], updates + [chord], fns + [ADD]
        out = scatter_combine(layers, r, updates, fns)
        occ = out[0]
        miss = out[1] if params.ndt_tm else miss
        trav = out[-1] if params.traversal else trav
        if ndt:
            layers, prior, inc = ((occ, miss), prior, (d_k, m_k)) if params.ndt_tm else \
                ((occ,), prior[:1], (d_k,))
            layers = scatter_combine(layers, nrow, prior, [SET] * len(layers))
            layers = scatter_combine(layers, nrow, inc, [ADD] * len(layers))
            occ, miss = layers if params.ndt_tm else (layers[0], miss)
            occ = occ.at[nrow].apply(lambda v: jnp.maximum(v, vmin), mode="drop")
        return occ, miss, trav

    # a failed op (or one after a failed op) changes nothing
    occ, miss, trav = lax.cond(err_out == 0, apply, lambda o, m, t, _: (o, m, t), occ, miss, trav, prior)
    return occ, miss, trav, err_out


# ----------------------------------------------------------------------------------------------------------------
# 2. hit phase
# ----------------------------------------------------------------------------------------------------------------
def stable_order(keys):
    """(order, keys[order]) of a stable sort of int32 keys >= 0 [H]: one sort of the packed 64-bit
    (key << 32 | index), ~4x faster on CPU than a stable argsort (a two-operand comparator)."""
    h = keys.shape[0]
    packed = (keys.astype(jnp.uint64) << 32) | jnp.arange(h, dtype=jnp.uint64)
    s = jnp.sort(packed)
    return (s & 0xFFFFFFFF).astype(jnp.int32), (s >> 32).astype(keys.dtype)


SEG_SHORT = 8        # hit op: groups of at most this many samples take the shift path of `_seg_excl`


def _shifted(x, j: int, fill):
    """x[i - j] for every row i of x [H, ...] (fill for i < j)."""
    if j >= x.shape[0]:
        return jnp.full_like(x, fill)
    return jnp.concatenate([jnp.full((j,) + x.shape[1:], fill, x.dtype), x[:-j]])


def _segments(keys, active):
    """keys [H] int32 >= 0, sorted (inactive rows last). Returns (last [H] bool: an active row that
    ends its group; seg: (k [H] int32: each row's rank in its group, short [] bool: every active group has at most
    SEG_SHORT rows), for `_seg_excl`).

    Groups are runs of equal keys, so a row's rank is the number of equal keys among the SEG_SHORT - 1 rows
    before it when no group is longer (`short`, the common case: a batch's samples rarely share a voxel more than
    a few times), else it comes from a running maximum of the group starts."""
    h = keys.shape[0]
    idx = jnp.arange(h, dtype=jnp.int32)
    last = active & (keys != jnp.concatenate([keys[1:], jnp.full((1,), -1, keys.dtype)]))
    short = ~jnp.any(active & (keys == _shifted(keys, SEG_SHORT, -1)))
    k_short = sum((keys == _shifted(keys, j, -1)).astype(jnp.int32) for j in range(1, SEG_SHORT))

    def k_long(_):
        first = keys != _shifted(keys, 1, -1)
        return idx - lax.cummax(jnp.where(first, idx, 0), axis=0)

    return last, (lax.cond(short, lambda k: k, k_long, k_short), short)


def _seg_excl(x, seg):
    """Segmented exclusive prefix sum along axis 0 of x [H, ...] float64: Σ_{j<k in the same group} x_j, for the
    groups of `_segments` (seg).

    When every group is short, the sum is taken over the SEG_SHORT - 1 rows before each row, masked by rank and
    added oldest first, i.e. exactly the sequential left-to-right sum, in one fused elementwise kernel. Otherwise
    it is the difference of a running sum at the row and at its group's start (XLA:CPU's cumulative sum is a
    blocked reduce-window, several kernels and a gather; rounding as the difference of two running sums)."""
    k, short = seg
    kb = k.reshape(k.shape + (1,) * (x.ndim - 1))

    def shift_sum(x):
        acc = jnp.zeros_like(x)
        for j in range(SEG_SHORT - 1, 0, -1):
            acc = acc + jnp.where(kb >= j, _shifted(x, j, 0), 0)
        return acc

    def run_sum(x):
        ex = jnp.cumsum(x, axis=0) - x
        return ex - ex[jnp.arange(k.shape[0], dtype=jnp.int32) - k]

    return lax.cond(short, shift_sum, run_sum, x)


def _seg_excl_cols(cols, seg):
    """`_seg_excl` of several [H] / [H, k] arrays as one sum over their stacked columns (fewer kernels; the
    columns are summed independently, so the values are those of separate calls)."""
    x = jnp.concatenate([c.reshape(c.shape[0], -1) for c in cols], axis=1)
    ex = _seg_excl(x, seg)
    out, i = [], 0
    for c in cols:
        w = 1 if c.ndim == 1 else c.shape[1]
        out.append(ex[:, i:i + w].reshape(c.shape))
        i += w
    return out


def _outer6(d):
    """d [..., 3] -> d dᵀ packed (P00, P10, P11, P20, P21, P22)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return jnp.stack([x * x, y * x, y * y, z * x, z * y, z * z], axis=-1)


def _sample_entry(start, end, key_start, key_end, params: MapParams):
    """[H] float64 m: the range at which a ray (that ends in a sample) enters its sample voxel, i.e. the exit of
    its walk's last visit (the walk excludes the sample voxel); the start voxel's exit when exclude-origin
    skipped every visit (a ray to the next voxel); 0 when start and sample share a voxel. [3, H] per-axis
    inputs (XLA CPU vectorises those, not a minor axis of 3)."""
    _, _, t0, dt, _ = _geometry(start, end, key_start, params.resolution, params.region_dim, ax=0)
    D = jnp.abs(key_end - key_start)
    E = reduce3(jnp.add, D, 0)
    walked = E > int(params.exclude_origin)
    fallback = jnp.where(E == 0, 0.0, _start_exit(start, end, key_start, params, ax=0))
    return jnp.where(walked, end_enter_range(t0, dt, D, ax=0), fallback)


def _hits(L: Layers, sampled, ok, h, params: MapParams):
    """h: `hit_prep_op`'s sample arrays, sorted by layer row; sampled: the miss op's count mask (or None).
    Returns (layers, sampled) updated."""
    C = L.occ.shape[0]
    res = params.resolution
    sk = h["row"]
    active = (sk < C) & ok
    last, seg = _segments(sk, active)
    k = seg[0]
    r = jnp.minimum(sk, C - 1)
    st, en, centre, z = h["start"], h["end"], h["centre"], h["z"]
    kf = k.astype(F64)

    v0 = L.occ[r]
    n0 = L.count[r]
    coord0 = L.mean_coord[r]
    m0 = rules.mean_decode(coord0, res)
    reset = (n0 == 0) | ((v0 < params.reinit_value) & (n0 >= params.reinit_count)) if params.ndt else \
        jnp.zeros(n0.shape, bool)
    c0 = jnp.where(reset, 0, n0).astype(F64)
    ck = c0 + kf                                                 # effective count before sample k
    inv_ck = fdiv(1.0, jnp.maximum(ck, 1.0))
    later = k > 0

    # occupancy: base (inf -> 0) then + h per sample in ray order, clamp once (monotone: same as per step)
    base = jnp.where(v0 == jnp.inf, F32(0.0), v0)
    hrow = jnp.where(active, sk, C)
    occ = L.occ.at[hrow].set(base, mode="drop")
    occ = occ.at[hrow].add(jnp.full(base.shape, params.hit_value, F32), mode="drop")
    occ = occ.at[hrow].set(jnp.minimum(occ[r], params.vmax), mode="drop")
    v_prior = jnp.where(later, jnp.minimum(base + kf.astype(F32) * params.hit_value, params.vmax), v0)
    n_prior = jnp.where(later, ck, n0.astype(F64)).astype(U32)

    # mean prior (unquantised inside the group); the prefix sums of each dependency stage are taken together
    tm = params.ndt and params.ndt_tm
    y = z - m0
    if tm:
        it = h["intensity"].astype(F64)
        I0 = L.imean[r].astype(F64)
        ex_y, ex_i = _seg_excl_cols([y, it - I0], seg)
    else:
        ex_y = _seg_excl(y, seg)
    mu = m0 + jnp.where(later[:, None], no_fma(ex_y * inv_ck[:, None]), 0.0)
    mean_pos_prior = mu + centre

    lrow = jnp.where(last, sk, C)
    out = {}
    if params.ndt:
        S0 = L.cov[r]
        d = z - mu
        wgt = fdiv(ck, ck + 1.0)
        if tm:
            # intensity prior
            Ik = I0 + jnp.where(later, ex_i * inv_ck, 0.0)
            dl = Ik - it
            term = jnp.where((k == 0) & (c0 == 0), 0.0, fdiv(dl * dl, ck + 1.0))
            Dx, ex_t = _seg_excl_cols([_outer6(d) * wgt[:, None], term], seg)
        else:
            Dx = _seg_excl(_outer6(d) * wgt[:, None], seg)
        seed = float(params.cov_seed) ** 2
        seedP = jnp.asarray([seed, 0.0, seed, 0.0, 0.0, seed], F64)
        Q0 = jnp.where((c0 == 0)[:, None], seedP, c0[:, None] * rules.packed_from_factor(S0.astype(F64)))
        P = (Q0 + Dx) * inv_ck[:, None]
        S_prior = jnp.where(later[:, None], rules.cholesky_packed(P).astype(F32), S0)
        S_new, _, _ = rules.cov_hit(S_prior, v_prior, en, mean_pos_prior, n_prior, params)
        if tm:
            reset_hm = reset | (v0 == jnp.inf)
            zero = jnp.zeros(n0.shape, U32)
            hi, mi = rules.hit_miss_on_hit(zero, zero, S_prior, v_prior, mean_pos_prior, n_prior, st, en, params)
            hsum, msum = _seg_excl_cols([hi.astype(F64), mi.astype(F64)], seg)
            h_new = jnp.where(reset_hm, 0, L.hit[r]) + (hsum + hi).astype(U32)
            m_new = jnp.where(reset_hm, 0, L.miss[r]) + (msum + mi).astype(U32)
            out["hit"], out["miss"] = h_new, m_new
            E0 = jnp.where(c0 == 0, float(params.init_intensity_cov), c0 * L.icov[r].astype(F64))
            ic_prior = jnp.where(later, ((E0 + ex_t) * inv_ck).astype(F32), L.icov[r])
            im_prior = jnp.where(later, Ik.astype(F32), L.imean[r])
            im, ic = rules.intensity_on_hit(im_prior, ic_prior, v_prior, h["intensity"], n_prior, params)
            out["imean"], out["icov"] = im, ic

    # mean: OHM's per-sample update applied to the last sample from its (unquantised) prior mean
    wl = fdiv(1.0, ck + 1.0)
    mu_new = mu + no_fma((z - mu) * wl[:, None])
    out["mean_coord"] = rules.mean_encode(mu_new, res)
    out["count"] = (ck + 1.0).astype(U32)
    if sampled is not None:
        # the groups' last samples are distinct voxels, so each changes its own bit of a word: adding the bits'
        # differences (mod 2^32) is exact in any order
        was = _sampled(sampled, sk, C).astype(U32)
        now = (out["count"] >= params.sample_threshold).astype(U32)
        word = jnp.where(last, sk >> 5, sampled.shape[0])
        sampled = sampled.at[word].add((now - was) << (sk & 31).astype(U32), mode="drop")
    # each group's last sample sets the per-voxel layers: one variadic scatter (one pass over the indices)
    names = list(out)
    new = dict(zip(names, scatter_combine([getattr(L, n) for n in names], lrow, [out[n] for n in names],
                                          [SET] * len(names))))
    if params.ndt:
        new["cov"] = L.cov.at[lrow].set(S_new, mode="drop")
    if params.traversal:
        new["trav"] = L.trav.at[hrow].add(h["trav"], mode="drop")
    return L.replace(occ=occ, **new), sampled


def _secondaries(sec, ok, sk, rng):
    """sec: the (sec_m2, sec_range_q, sec_count) layers; sk, rng [H]: the secondary samples' layer rows and ranges
    (m), sorted by row (`hit_prep_op`). Returns the layers updated."""
    sec_m2, sec_range_q, sec_count = sec
    C = sec_m2.shape[0]
    active = (sk < C) & ok
    last, seg = _segments(sk, active)
    k = seg[0]
    r = jnp.minimum(sk, C - 1)
    rr = jnp.minimum(rng, (65535 - 1) / 1000.0)
    n0 = sec_count[r].astype(F64)
    q0 = sec_range_q[r]
    mean0 = fdiv(q0.astype(F64), 1000.0)
    m20 = sec_m2[r]
    later = k > 0
    nk = n0 + k.astype(F64)
    inv = fdiv(1.0, jnp.maximum(nk, 1.0))
    y = rr - mean0
    sy, syy = _seg_excl_cols([y, y * y], seg)
    mean_k = mean0 + sy * inv
    m2_k = jnp.where(later, (m20.astype(F64) + syy - sy * sy * inv).astype(F32), m20)
    q_prior = jnp.where(later, mean_k * 1000.0, q0.astype(F64))
    c_prior = jnp.where(later, nk, n0).astype(U32)
    m2, q, cnt = rules.secondary_add(m2_k, q_prior, c_prior, rr)
    lrow = jnp.where(last, sk, C)
    return scatter_combine(sec, lrow, (m2, q, cnt), [SET] * 3)


NO_ROW = np.iinfo(np.int32).max     # hit_prep_op's row of a slot without a sample: sorts last, beyond every layer


@partial(jax.jit, static_argnames=("params",))
def hit_prep_op(ray, start, end, key_start, key_end, has_hit, intensity, sec_key, sec_range, has_sec, grid,
                params: MapParams):
    """The state-free half of the hit phase: look up every sample's layer row, sort the batch's samples by it
    (stable, so in ray order within a voxel) and compute what the hit rules need in that order. A program of its
    own: compiled apart from `hit_op`'s layer updates, the NDT-TM mapper used ~5 % less CPU time than with one
    op doing both (one core, one device, 300k bench rays, measured alternately).

    ray: [H] int32, the batch's chunk rays in order (-1: padding). The chunk's rays, P of them: start, end
    [3, P] float64; key_start, key_end, sec_key [3, P] int32; has_hit, has_sec [P] bool; intensity [P] float32;
    sec_range [P] float64. grid: the chunk's lookup (`DenseGrid` or `LookupGrid` device_args()).
    Returns (prep, bits): prep a dict of [H] arrays sorted by row ("row" int32, NO_ROW without a sample;
    "start", "end" [H, 3] float64 m; "centre", "z" [H, 3] float64: the sample voxel's centre and the sample
    relative to it; "intensity" float32; "trav" float32: the sample voxel's traversal, |end - start| minus the
    ray's entry range into it; with secondary samples, "sec_row" and "sec_range" sorted by their own row and
    "any_sec" []); bits [] int32: MISSING_BLOCK when a sample's block is not in the grid.
    """
    bd = int(params.block_dim)
    r = jnp.maximum(ray, 0)
    soa = [take_columns(x, r) for x in (start, end, key_start, key_end)]      # [3, H]
    start, end, key_end = soa[0].T, soa[1].T, soa[3].T                       # the start keys only feed soa
    sec_key = take_columns(sec_key, r).T
    has_hit, has_sec = has_hit[r] & (ray >= 0), has_sec[r] & (ray >= 0)
    rows_h, found_h = lookup_rows(key_end, grid, bd, NO_ROW)
    bad = jnp.any(has_hit & ~found_h)
    order, sk = stable_order(jnp.where(has_hit, rows_h, NO_ROW))
    st, en, ke = start[order], end[order], key_end[order]
    centre = voxel_centre(ke, params)
    prep = {"row": sk, "start": st, "end": en, "centre": centre, "z": en - centre,   # voxel-local sample, f64
            "intensity": intensity[r][order]}
    if params.traversal:
        trav = _ray_length(soa[0], soa[1], 0) - _sample_entry(*soa, params)
        prep["trav"] = trav[order].astype(F32)
    if params.secondary:
        rows_s, found_s = lookup_rows(sec_key, grid, bd, NO_ROW)
        bad = bad | jnp.any(has_sec & ~found_s)
        any_sec = jnp.any(has_sec)
        # without secondary samples every key is NO_ROW and the stable order is the identity: skip the sort
        keys_s = jnp.where(has_sec, rows_s, NO_ROW)
        order_s, prep["sec_row"] = lax.cond(any_sec, stable_order, lambda k: (jnp.arange(k.shape[0], dtype=jnp.int32),
                                                                                k), keys_s)
        prep["sec_range"] = sec_range[r][order_s]
        prep["any_sec"] = any_sec
    return prep, jnp.where(bad, int(MapError.MISSING_BLOCK), 0).astype(jnp.int32)


@partial(jax.jit, static_argnames=("params",), donate_argnames=("layers", "sampled"))
def hit_op(layers: Layers, sampled, err, prep, prep_bits, params: MapParams):
    """All hits (and secondary samples) of one batch, grouped by voxel: `hit_prep_op`'s (prep, prep_bits) applied
    to the layers, and the count mask `sampled` (`sampled_bits_op`; None without one) kept current.
    Returns (layers, sampled, err)."""
    err_out = (err | prep_bits).astype(jnp.int32)
    ok = err_out == 0
    layers, sampled = _hits(layers, sampled, ok, prep, params)
    if params.secondary:
        # single-return sensors have no secondary samples: skip the ~40 kernels at run time
        sec = (layers.sec_m2, layers.sec_range_q, layers.sec_count)
        sec = lax.cond(prep["any_sec"] & ok, lambda L: _secondaries(L, ok, prep["sec_row"], prep["sec_range"]),
                       lambda L: L, sec)
        layers = layers.replace(sec_m2=sec[0], sec_range_q=sec[1], sec_count=sec[2])
    return layers, sampled, err_out


# ----------------------------------------------------------------------------------------------------------------
# helpers for the driver
# ----------------------------------------------------------------------------------------------------------------
def _walk_blocks(start, end, bkey_start, bkey_end, ray_valid, resolution, max_steps, region_dim):
    w, _, _ = walk_visits_impl(start, end, bkey_start, bkey_end, resolution, max_steps, False, False, ray_valid,
                               region_dim)
    return w


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim"))
def block_walk(start, end, bkey_start, bkey_end, ray_valid, resolution: float, max_steps: int, region_dim: int):
    """The blocks each ray passes, by walking at block resolution (order-free slots).
    Returns (keys [N, M, 3] int32, valid [N, M] bool, overflow [N] bool)."""
    w = _walk_blocks(start, end, bkey_start, bkey_end, ray_valid, resolution, max_steps, region_dim)
    return w.keys, w.valid, w.overflow


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim"), donate_argnames=("touched",))
def mark_blocks(touched, start, end, bkey_start, bkey_end, ray_valid, bmin, gdims, resolution: float,
                max_steps: int, region_dim: int):
    """Mark, in a DenseGrid-shaped bool array, the cells of every block the rays pass (walked at block
    resolution, one row per ray: the fallback of `mark_block_rows`).

    touched: [G] bool (donated); start, end: [N, 3] float64; bkey_start, bkey_end: [N, 3] int32 block keys;
    ray_valid: [N] bool; bmin, gdims: the box ([3] int32).
    Returns (touched, overflow [] bool: a ray with more than max_steps block slots)."""
    G = touched.shape[0]

    def cells(w):
        c, _ = dense_cells(w.keys, bmin, gdims, G)
        return jnp.where(w.valid, c, G)

    c, _, overflow, _, _ = walk_visits_impl(start, end, bkey_start, bkey_end, resolution, max_steps, False, False,
                                            ray_valid, region_dim, reduce=cells)
    return touched.at[c].set(True, mode="drop"), jnp.any(overflow)


@partial(jax.jit, static_argnames=("resolution", "width", "region_dim", "shift"), donate_argnames=("touched",))
def mark_block_rows(touched, start, end, key_start, key_end, ray, axis, kbeg, kend, bmin, gdims, resolution: float,
                    width: int, region_dim: int, shift: int):
    """The cells of every block the rays pass, by the segment-row walk (`rowwalk.walk_rows`) at block
    resolution: about half the work of the order-free placement it replaced (`mark_blocks`, one row per ray, is
    its fallback). start, end [3, P] float64 and key_start, key_end [3, P] int32 voxel keys of a chunk's rays
    (`api._Chunk.on`); ray [N] int32, the chunk ray of each row (-1: padding); axis, kbeg, kend [N] int32:
    `rowwalk.plan_rows_np` of the rays' block keys; resolution: the block edge (m); shift: log2 of the block dim
    (block key = voxel key >> shift). Returns (touched, redo [] bool: a row over its width or a seeded row outside
    the merge envelope; the host then walks the chunk one row per ray)."""
    G = touched.shape[0]
    r = jnp.maximum(ray, 0)
    start, end = take_columns(start, r), take_columns(end, r)
    bks, bke = take_columns(key_start, r) >> shift, take_columns(key_end, r) >> shift
    valid = ray >= 0
    no = jnp.zeros(ray.shape, bool)

    def cell(kx, ky, kz, enter, exit_, ok):
        c, _ = _dense_cell(kx, ky, kz, bmin, gdims, G)
        return jnp.where(ok, c, G)

    cells, overflow, envelope_ok = walk_rows(ray_geometry(start, end, bks, bke, resolution, region_dim), bks, bke,
                                             axis, kbeg, kend, width, no, no, valid, cell)
    redo = jnp.any(overflow) | ~envelope_ok
    return touched.at[cells.reshape(-1)].set(True, mode="drop"), redo


@partial(jax.jit, static_argnames=("params", "max_steps"))
def missing_visits(start, end, key_start, key_end, ray_valid, clipped_end, grid, C, params: MapParams,
                   max_steps: int):
    """Fallback after a MISSING_BLOCK error: the voxel keys [N, M, 3] of visits whose block is not in the grid,
    with a mask [N, M] (rare: only where the block-resolution walk and the voxel walk disagree in a corner)."""
    w, _, _ = walk_visits_impl(start, end, key_start, key_end, params.resolution, max_steps,
                               params.exclude_origin, ~clipped_end, ray_valid, params.region_dim)
    _, found = lookup_rows(w.keys, grid, int(params.block_dim), C)
    return w.keys, w.valid & ~found
