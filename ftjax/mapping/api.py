"""The integrate driver: rays in order -> batches -> jitted updates, with allocate / grow-and-redo.

Per chunk of rays (host, vectorised numpy around a few jitted calls):
  1. filter the rays and key their endpoints (`_filter`: `filters.filter_rays`, `keys.point_to_key`);
  2. find the blocks the walks can touch by walking every ray at *block* resolution (`batched.mark_block_rows`),
     plus the sample and secondary-sample blocks; allocate the missing ones (doubling the block capacity when
     needed, logged and counted) and build the chunk's lookup: a dense box of block slots (`DenseGrid`, one
     gather per visit) or, for rays kilometres apart, the compressed `LookupGrid`;
  3. per batch, dispatch the device ops of the ordering (`batched`: `walk_op` + `miss_op` on segment rows,
     then `hit_prep_op` + `hit_op`; `exact`: one `exact_op` = walk + `exact.apply_exact`), chaining a sticky
     error word from op to op and from chunk to chunk;
  4. read a chunk's error words only after the next chunk was dispatched and the one after it went through
     1-2 (a software pipeline: the devices never wait for the host between chunks). If op i failed (a visit in
     a block the block walk did not predict, which only happens where the two walks disagree at a block
     corner; a walk or NDT-slot overflow; segment rows outside the seed's envelope), ops < i are applied and
     ops >= i changed nothing, nor did the next chunk's (they received the error word): allocate what is
     missing (or enlarge the capacity, or re-plan the rays), redo from op i, then the next chunk. Nothing is
     ever dropped silently.

Walk lengths are known on the host, so each ray gets the segment rows it needs (`plan_segments`,
`rowwalk.plan_rows_np`: rows of at most SEG_SLOTS visits, row counts padded to one of SEG_ROW_BUCKETS; a batch
ends early rather than spill a few rows into a second, mostly padded op, and a chunk's last, partial batch is
handed to the next chunk, so that the batches are one greedy pass over the call's rays). The fallback layout
(`plan_grouped`) is one unseeded row per ray in power-of-two widths. The number of distinct shapes compiled is
counted in MapStats.compiles and logged.

Devices: everything that reads no map state (the ray filter, the block walk of 2, `walk_op`) runs on a second
CPU device when JAX has one (`helper_device`; `ftjax.runtime.configure_cpu`, which the CLI calls), so that it
overlaps the map updates on the first. The result is identical with one device (tested), which is what a GPU
uses.
"""
from __future__ import annotations

import logging
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.errors import CapacityError, InputError

from . import batched as B
from .blocks import DenseGrid, build_lookup_grid, lookup_rows, next_pow2, pack_block_coords, unpack_block_keys
from .rays import RayBatch
from .state import VoxelMap, grow_capacity, with_index
from .rowwalk import LAST_ROW, MAX_AXIS_STEPS, plan_rows_np, split_rays_np
from .visits import visit_slots_needed_np

log = logging.getLogger("ftjax.mapping")

ORDERINGS = ("batched", "exact")
DEFAULT_BATCH = {"batched": 4096, "exact": 4096}
CHUNK_RAYS = 1 << 15          # rays filtered / block-walked / allocated together
BLOCK_WALK_BUDGET = 1 << 19   # max N*M block-walk slots of one call
SEG_SLOTS = 32               # visit slots of one segment row (see plan_segments; 48 and 64 were not faster)
# segment rows of an op are padded to one of these (few compiled shapes, at most 1/3 padding); a batch with
# more rows than the largest takes several ops
SEG_ROW_BUCKETS = (2048, 4096, 6144, 8192, 12288, 16384)
SEG_MAX_ROWS = SEG_ROW_BUCKETS[-1]
BLOCK_SEG_SLOTS = 32         # block-walk slots of one segment row (rays pass ~15 blocks: most are one row)
VISIT_BUDGET = 1 << 18        # max N*M visit slots of one miss op (bounds device temporaries)
MIN_STEPS = 16
MIN_ROWS = 256
MIN_VISITS = 1 << 14          # a miss op has at least max(8, MIN_VISITS // M) rows (the long-ray tail is small)
MIN_NDT_SLOTS = 256
NDT_FRACTION = 32             # miss op: room for 1/32 of the slots needing the NDT likelihood (forest rays: <1%;
                              # on overflow the driver redoes the op with 4x the room and keeps it)
# the room each parameter set needed so far in this process: a streamed drive calls integrate once per chunk of
# rays, and relearning the room (a redo, and a compile of the new shape) on every call would cost seconds
_NDT_FRACTION_LEARNT: dict = {}

_SEEN_SIGNATURES: set = set()
USE_HELPER_DEVICE = True


def helper_device(main):
    """The device that walks the rays (`walk_op`, `mark_block_rows`, the ray filter) while `main`, the map's device,
    applies the updates: a second CPU device when JAX has one (`ftjax.runtime.configure_cpu`), else None (all
    on main). XLA:CPU runs one device's ops one after another on one core, so a second device is how the walk
    of the next op overlaps the scatters of this one; a GPU is parallel by itself, and a second GPU would add a
    transfer per op, so GPUs use one device. USE_HELPER_DEVICE = False turns it off."""
    if not USE_HELPER_DEVICE or main.platform != "cpu":
        return None
    others = [d for d in jax.local_devices(backend="cpu") if d != main]
    return others[0] if others else None


def _count_compile(stats_acc: dict, *signature) -> None:
    if signature not in _SEEN_SIGNATURES:
        _SEEN_SIGNATURES.add(signature)
        stats_acc["compiles"] = stats_acc.get("compiles", 0) + 1
        log.info("compiling %s", signature[0] if len(signature) < 2 else signature)


@partial(jax.jit, static_argnames=("params",))
def _filter(origins, samples, params):
    """The ray filters and the keys of the filtered endpoints and of the (unclipped) samples: (start, end [N, 3]
    float64, valid, clipped_end [N] bool, key_start, key_end, sample_key [N, 3] int32, sample_key_ok [N] bool).
    valid includes both endpoint keys being valid."""
    from .filters import filter_rays
    from .keys import point_to_key

    f = filter_rays(origins, samples, params)
    ks, vs = point_to_key(f.start, params)
    ke, ve = point_to_key(f.end, params)
    finite = jnp.all(jnp.isfinite(origins), axis=1) & jnp.all(jnp.isfinite(samples), axis=1)
    sk, vsk = point_to_key(jnp.where(finite[:, None], samples, 0.0), params)
    return f.start, f.end, f.valid & vs & ve, f.clipped_end, ks, ke, sk, vsk


@partial(jax.jit, static_argnames=("params", "max_steps"), donate_argnames=("layers",))
def _exact_op(layers, err, last_exit, start, end, key_start, key_end, ray_valid, clipped_end, has_hit, intensity,
              sec_key, sec_range, has_sec, grid, params, max_steps):
    from .exact import apply_exact
    from .filters import FilteredRays
    from .walk import walk_rays

    C = layers.occ.shape[0]
    bd = int(params.block_dim)
    w = walk_rays(start, end, key_start, key_end, params.resolution, max_steps, params.exclude_origin,
                  ~clipped_end, ray_valid, params.region_dim)
    rows, found = lookup_rows(w.keys, grid, bd, C)
    rows_h, found_h = lookup_rows(key_end, grid, bd, C)
    rows_s, found_s = lookup_rows(sec_key, grid, bd, C)
    miss = jnp.any(w.valid & ~found) | jnp.any(has_hit & ~found_h)
    if params.secondary:
        miss = miss | jnp.any(has_sec & ~found_s)
    bits = jnp.where(miss, int(B.MapError.MISSING_BLOCK), 0) | \
        jnp.where(jnp.any(w.overflow), int(B.MapError.WALK_OVERFLOW), 0)
    err_out = (err | bits).astype(jnp.int32)
    ok = err_out == 0
    filt = FilteredRays(start=start, end=end, valid=ray_valid & ok, clipped_end=clipped_end,
                        clipped_start=jnp.zeros_like(clipped_end))
    visit_idx = jnp.where(w.valid & ok, rows, -1)
    sample_idx = jnp.where(has_hit & ok, rows_h, -1)
    sec_idx = jnp.where(has_sec & ok, rows_s, -1)
    layers, le = apply_exact(layers, filt, w, visit_idx, key_end, sample_idx, intensity,
                             has_sec.astype(jnp.uint8), sec_idx, sec_range, last_exit, params)
    return layers, err_out, jnp.where(ok, le, last_exit)


def _filter_async(rays: RayBatch, params, device):
    """Queue `_filter` of the rays on `device` (power-of-two padded; nothing waits): its device arrays, for
    `_Chunk`. The driver queues a chunk's filter ahead of the previous chunk's walks."""
    n = len(rays)
    npad = next_pow2(n, 1024)
    o = np.zeros((npad, 3))
    s = np.zeros((npad, 3))
    o[:n], s[:n] = rays.origins, rays.samples
    return _filter(*jax.device_put((o, s), device), params)


class _Chunk:
    """Host arrays of one chunk of rays after filtering and keying (rows = the chunk's rays, in order; `first`:
    the index of its first ray in the integrate call, for error messages), and their copies on the devices that
    run the batched ops (`on`), padded to `pad_to` rays so that every chunk of a call has one shape.
    filtered: the rays' `_filter_async` if it was queued already."""

    def __init__(self, rays: RayBatch, params, first: int = 0, device=None, pad_to: int = 0, filtered=None):
        n = len(rays)
        out = jax.device_get(_filter_async(rays, params, device) if filtered is None else filtered)
        start, end, valid, clipped, ks, ke, sec_key, vsec = (a[:n] for a in out)
        self.n = n
        self.first = first
        fo, fs = np.isfinite(rays.origins), np.isfinite(rays.samples)
        finite = fo[:, 0] & fo[:, 1] & fo[:, 2] & fs[:, 0] & fs[:, 1] & fs[:, 2]
        self.start, self.end, self.ks, self.ke = start, end, ks, ke
        self.direction = end - start    # [n, 3] m, the rays as walked (the row plans' bound on visits per row)
        self.valid = valid
        self.clipped = clipped & self.valid
        self.has_hit = self.valid & ~self.clipped
        self.intensity = rays.intensity
        self.finite = finite
        dk = np.abs(self.ke.astype(np.int64) - self.ks)
        dx, dy, dz = dk[:, 0], dk[:, 1], dk[:, 2]      # columns: numpy's minor-axis reductions are slow
        too_long = self.valid & (np.maximum(np.maximum(dx, dy), dz) > MAX_AXIS_STEPS)
        if too_long.any():
            i = int(np.argmax(too_long))
            raise InputError(f"ray {first + i} crosses {int(dk[i].max())} voxel faces on one axis, more than "
                             f"the {MAX_AXIS_STEPS} a walk counts ({MAX_AXIS_STEPS * params.resolution / 1000:.0f} km "
                             "at this resolution): drop it, or set a ray_length_max")
        self.steps = np.where(self.valid, dx + dy + dz + 1, 0)
        # secondary samples: at the voxel of the original (unclipped) secondary point, range of the original ray
        sec = (rays.return_number > 0) & finite if params.secondary else np.zeros(n, bool)
        self.sec_key = sec_key
        sec &= vsec
        if params.clip_box is not None:
            lo, hi = np.asarray(params.clip_box[:3]), np.asarray(params.clip_box[3:])
            sec &= np.all((rays.samples >= lo) & (rays.samples <= hi), axis=1)
        self.has_sec = sec
        d = np.where(finite[:, None], rays.samples - rays.origins, 0.0)
        self.sec_range = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        self.pad_to = max(pad_to, n)
        self.split = None       # [3, n] rowwalk.split_rays_np per ray (the driver's, computed once)
        self.plan = None        # `_row_plan`: the segment rows of every ray (after truncation)
        self._host = None
        self._on: dict = {}

    _PER_RAY = ("start", "end", "direction", "ks", "ke", "valid", "clipped", "has_hit", "intensity", "finite", "steps",
                "sec_key", "has_sec", "sec_range")

    def truncate(self, n: int) -> None:
        """Keep the first n rays only (before the chunk is put on a device): the driver hands the rest to the
        next chunk."""
        assert not self._on and 0 < n <= self.n
        for name in self._PER_RAY:
            setattr(self, name, getattr(self, name)[:n])
        assert self.plan is None
        if self.split is not None:
            self.split = self.split[:, :n]
        self.n = n

    def stats(self) -> dict:
        """The chunk's counts for `VoxelMap.stats`."""
        return dict(rays_integrated=int(self.valid.sum()), rejected_nonfinite=int((~self.finite).sum()),
                    rejected_outside=int((self.finite & ~self.valid).sum()), clipped=int(self.clipped.sum()),
                    secondary=int(self.has_sec.sum()))

    def on(self, device) -> dict:
        """The chunk's rays on `device` (put there once; the ops gather their rows by index): per-axis [3, P]
        start, end (float64), ks, ke, sec_key (int32); [P] valid, clipped, has_hit, has_sec, intensity,
        sec_range. P = pad_to; padding rays are invalid. The walking device's dict also gets "geometry"
        (`batched.ray_geometry_op`) before the chunk's first walk op."""
        if device not in self._on:
            if self._host is None:      # padded once, put on each device
                pad = _padder(self.pad_to)
                self._host = dict(start=_soa(pad(self.start)), end=_soa(pad(self.end)), ks=_soa(pad(self.ks)),
                                  ke=_soa(pad(self.ke)), sec_key=_soa(pad(self.sec_key)),
                                  valid=pad(self.valid, False), clipped=pad(self.clipped, False),
                                  has_hit=pad(self.has_hit, False), has_sec=pad(self.has_sec, False),
                                  intensity=pad(self.intensity), sec_range=pad(self.sec_range))
            self._on[device] = jax.device_put(self._host, device)
        return self._on[device]


class _Lookup:
    """One chunk's block -> slot lookup: the host DenseGrid (None: a LookupGrid over `chunk_keys`), and its
    device arrays on the main device (`grid`) and on the walking device (`walk_grid`); `sig`: their sizes."""

    def __init__(self, dense):
        self.dense = dense
        self.chunk_keys = np.zeros(0, np.int64)
        self.grid = self.walk_grid = None
        self.sig = ()


class _Pending:
    """A chunk's dispatched ops (its batches' op lists, flattened), its lookup, the error word it started from
    (`err0`: the previous chunk's last one) and the error word after each op from op `first` on."""

    def __init__(self, ch: _Chunk, batches: list, lk: _Lookup, err0=np.int32(0)):
        self.ch = ch
        self.ops = [op for b in batches for op in b]
        self.lk = lk
        self.err0 = err0
        self.errs: list = []
        self.first = 0


class _Driver:
    def __init__(self, m: VoxelMap, ordering: str, batch_size: int):
        self.m = m
        self.p = m.params
        self.ordering = ordering
        self.bs = batch_size
        self.acc: dict = {}
        self.layers = m.layers
        self.index = m.index
        self.last_exit = m.last_exit
        # the device of the map; a second device of the same (CPU) backend, if there is one, walks the rays
        self.main = next(iter(m.layers.occ.devices()))
        self.helper = helper_device(self.main)
        self.lk = _Lookup(None)   # the lookup of the chunk whose ops are being dispatched or fixed
        self.block_coords = None
        self.ndt_fraction = _NDT_FRACTION_LEARNT.get(self.p, NDT_FRACTION)
        # block keys are voxel keys >> shift (block_dim is a power of two); a block's edge, m
        self.shift = int(self.p.block_dim).bit_length() - 1
        self.block_edge = self.p.resolution * int(self.p.block_dim)
        # the miss op's count >= sample_threshold mask (`batched.sampled_bits_op`), kept current by the hit op
        self.sampled = None
        if ordering == "batched" and self.p.ndt and self.p.sample_threshold >= 1:
            self.sampled = _cached_sampled(m)
            if self.sampled is None:
                # from the used slots only (a power-of-two bucket of them, so that few sizes compile)
                C = m.layers.count.shape[0]
                used = min(C, next_pow2(max(m.num_blocks, 1)) * m.block_voxels)
                _count_compile(self.acc, "sampled_bits_op", C, used)
                self.sampled = B.sampled_bits_op(m.layers.count, used=used, threshold=int(self.p.sample_threshold))

    def to_walker(self, x):
        """x (an array or a tuple of them) committed to the device that walks: the helper device, if any."""
        return x if self.helper is None else jax.device_put(x, self.helper)

    # ---- allocation -------------------------------------------------------------------------------------
    def predict_chunk(self, ch: _Chunk):
        """The chunk's lookup box, its queued block marks and its sample and secondary-sample blocks: (DenseGrid or
        None, marks or None, extra [K, 3] block keys; for `predict_blocks`). Reads no map state, so it can run
        while earlier chunks are being applied.

        The blocks come from walking each ray at block resolution (`batched.mark_block_rows`), plus the sample and
        secondary-sample blocks. When the box of the chunk's block keys is small enough (`DenseGrid`), the walk
        marks a dense bool grid on the device and the lookup is that box; otherwise (rays kilometres apart) the
        walked keys come back to the host and the lookup is a compressed `LookupGrid`."""
        bks, bke = ch.ks >> self.shift, ch.ke >> self.shift          # [n, 3] block keys of every ray's ends
        extra = np.concatenate([bke[ch.valid], ch.sec_key[ch.has_sec] >> self.shift])
        if not len(extra):      # no valid ray, no secondary sample
            return None, None, extra
        keys = np.concatenate([bks[ch.valid], extra])
        # per column: numpy's axis-0 reduction of an [N, 3] array costs ~20x more
        lo, hi = ([f(keys[:, a]) for a in range(3)] for f in (np.min, np.max))
        dense = DenseGrid.box(np.array(lo), np.array(hi))
        return dense, (None if dense is None else self._mark_segmented(ch, dense, bks, bke)), extra

    def use_chunk(self, dense, packed: np.ndarray) -> "_Lookup":
        """Allocate the chunk's blocks (`predict_chunk`) and build its block -> slot lookup (made current)."""
        self.lk = _Lookup(dense)
        self.ensure_blocks(packed)
        return self.lk

    def predict_blocks(self, ch: _Chunk, dense, marks, extra) -> np.ndarray:
        """Unique packed keys of the blocks the chunk's walks, samples and secondary samples touch (dense, marks,
        extra: `predict_chunk`'s; waits for the marks)."""
        if not len(extra):
            return np.zeros(0, np.int64)
        if dense is not None:
            touched, redos = marks
            # a row over its width or a seed outside the envelope (not seen yet): one row per ray
            t = self._walk_blocks(ch, dense, None) if np.any(jax.device_get(redos)) else np.array(touched)
            t[dense.cells(extra)] = True
            return pack_block_coords(dense.coords(np.flatnonzero(t)))
        walked = self._walk_blocks(ch, None, [])
        return np.unique(np.concatenate(walked + [pack_block_coords(extra)]))

    def _mark_segmented(self, ch, dense, bks, bke):
        """Queue the dense-box block marks from segment rows (`rowwalk.plan_rows_np` of the block keys bks, bke
        [n, 3], at most BLOCK_SEG_SLOTS blocks each) of the chunk's valid rays: (touched [G] bool, redo flags),
        device arrays."""
        ray, axis, kbeg, kend = plan_rows_np(bks, bke, BLOCK_SEG_SLOTS, direction=ch.direction, valid=ch.valid)
        touched = self.to_walker(np.zeros(dense.grid.shape[0], bool))
        w = ch.on(self.helper or self.main)
        redos = []
        for s0 in range(0, len(ray), SEG_MAX_ROWS):
            s1 = s0 + SEG_MAX_ROWS
            n = _seg_rows(len(ray[s0:s1]))
            pad = _padder(n)
            _count_compile(self.acc, "mark_block_rows", n, BLOCK_SEG_SLOTS, touched.shape[0], ch.pad_to)
            touched, redo = B.mark_block_rows(
                touched, w["start"], w["end"], w["ks"], w["ke"], pad(ray[s0:s1].astype(np.int32), -1),
                pad(axis[s0:s1]), pad(kbeg[s0:s1]), pad(kend[s0:s1], LAST_ROW), dense.bmin, dense.gdims,
                self.block_edge, BLOCK_SEG_SLOTS, self.p.region_dim, self.shift)
            redos.append(redo)
        return touched, redos

    def _walk_blocks(self, ch, dense, walked):
        """Block walk of the chunk's valid rays with one row per ray in power-of-two slot buckets (the ordered walk
        as fallback): marks the dense box (walked None; returns the bool grid) or collects packed keys (returns
        the list)."""
        p = self.p
        idx = np.nonzero(ch.valid)[0]
        bks, bke = ch.ks[idx] >> self.shift, ch.ke[idx] >> self.shift
        bsteps = visit_slots_needed_np(bks, bke, False)
        bucket = np.maximum(4, 1 << np.ceil(np.log2(np.maximum(bsteps, 1))).astype(np.int64))
        touched = self.to_walker(np.zeros(dense.grid.shape[0], bool)) if walked is None else None
        for mb in np.unique(bucket):
            g = idx[bucket == mb]
            gb = np.nonzero(bucket == mb)[0]
            nmax = max(1024, BLOCK_WALK_BUDGET // int(mb))
            for s0 in range(0, len(g), nmax):
                rows, brows = g[s0:s0 + nmax], gb[s0:s0 + nmax]
                pad = _padder(next_pow2(len(rows), 1024))
                args = self.to_walker((pad(ch.start[rows]), pad(ch.end[rows]), pad(bks[brows]), pad(bke[brows]),
                                       pad(np.ones(len(rows), bool), False)))
                if walked is None:
                    _count_compile(self.acc, "mark_blocks", len(args[0]), int(mb), touched.shape[0])
                    touched, _ = B.mark_blocks(touched, *args, dense.bmin, dense.gdims, self.block_edge,
                                               int(mb), p.region_dim)
                else:
                    _count_compile(self.acc, "block_walk", len(args[0]), int(mb))
                    keys, valid, _ = B.block_walk(*args, self.block_edge, int(mb), p.region_dim)
                    keys, valid = np.asarray(keys), np.asarray(valid)
                    walked.append(pack_block_coords(keys[valid]))
        return np.array(touched) if walked is None else walked

    def ensure_blocks(self, packed: np.ndarray) -> None:
        """Allocate the blocks in `packed` (unique int64) that are missing, growing capacity as needed, and
        update the chunk's lookup."""
        missing = self.index.missing(packed)
        if len(missing):
            need = self.index.n_blocks + len(missing)
            if need > self.index.capacity:
                # grow 2x at a time: each new capacity recompiles the update ops, but 4x wasted up to 3/4 of
                # a large map's memory (a 10 s simulated drive ran out of 24 GiB at the end)
                cap = next_pow2(need, 2 * self.index.capacity)
                mm = grow_capacity(self.current_map(), cap)
                self.layers, self.index = mm.layers, mm.index
                if self.sampled is not None:      # the new slots' voxels have no samples
                    grow = B.sampled_words(mm.layers.count.shape[0]) - self.sampled.shape[0]
                    self.sampled = jnp.pad(self.sampled, (0, grow))
                self.acc["block_growths"] = self.acc.get("block_growths", 0) + 1
            self.index = self.index.add(missing)
        if self.lk.dense is not None:
            self.lk.dense.grid[self.lk.dense.cells(unpack_block_keys(packed))] = self.index.lookup(packed)
            args = self.lk.dense.device_args()
        else:
            self.lk.chunk_keys = np.union1d(self.lk.chunk_keys, packed)
            coords = unpack_block_keys(self.lk.chunk_keys)
            args = build_lookup_grid(coords, self.index.lookup(self.lk.chunk_keys)).device_args()
        # np.array: a private copy, so a later in-place update of the host grid cannot reach a queued op
        host = tuple(np.array(a) for a in args)
        self.lk.grid = jax.device_put(host, self.main)
        self.lk.walk_grid = self.lk.grid if self.helper is None else jax.device_put(host, self.helper)
        if len(missing) or self.block_coords is None:
            self.block_coords = jax.device_put(np.array(self.index.coords), self.main)
        self.lk.sig = tuple(int(a.shape[0]) for a in args)

    def current_map(self) -> VoxelMap:
        return with_index(self.m, self.index, self.layers).replace(last_exit=self.last_exit)

    # ---- op planning --------------------------------------------------------------------------------------
    def batch_bounds(self, ch: _Chunk) -> list:
        """[(b0, b1)] of the chunk's batches: at most batch_size rays each; for `batched`, also at most one full
        miss op of segment rows (SEG_MAX_ROWS), cut greedily (each batch takes rays while both limits hold, so
        its one miss op is nearly full; cutting 4096-ray batches would leave most of them a second, mostly padded
        op). The driver hands a chunk's last, partial batch to the next chunk (`integrate`), so the boundaries
        are those of one greedy pass over the call's rays."""
        if self.ordering == "exact":
            return [(b0, min(ch.n, b0 + self.bs)) for b0 in range(0, ch.n, self.bs)]
        rows = _row_split(ch)[2]
        bounds, b0 = [], 0
        while b0 < ch.n:
            c = np.cumsum(rows[b0:b0 + self.bs])
            b1 = b0 + max(1, int(np.searchsorted(c, SEG_MAX_ROWS, side="right")))
            bounds.append((b0, b1))
            b0 = b1
        return bounds

    def plan_batch(self, ch: _Chunk, b0: int, b1: int) -> list:
        rows = np.arange(b0, b1)
        if self.ordering == "exact":
            ms = next_pow2(int(ch.steps[rows].max(initial=1)), MIN_STEPS)
            return [("exact", rows, ms)]
        ops = self.plan_segments(ch, b0, b1)
        ops.append(("hit", rows, 0))
        return ops

    def plan_segments(self, ch: _Chunk, b0: int, b1: int) -> list:
        """Miss ops of the segment rows of chunk rays [b0, b1) (`_row_plan`), split at ray boundaries into ops of
        at most SEG_MAX_ROWS rows (a ray with more rows is an op of its own).
        op = ("seg", row -> chunk ray, SEG_SLOTS, (axis, kbeg, kend) per row)."""
        ray, axis, kbeg, kend, first = _row_plan(ch)
        ops = []
        s = b0
        while first[s] < first[b1]:
            # the most rays from s whose rows fit; at least the next ray with rows
            e = min(int(np.searchsorted(first, first[s] + SEG_MAX_ROWS, side="right")) - 1, b1)
            if first[e] == first[s]:
                e = int(np.searchsorted(first, first[s], side="right"))
            r0, r1 = first[s], first[e]
            ops.append(("seg", ray[r0:r1], SEG_SLOTS, (axis[r0:r1], kbeg[r0:r1], kend[r0:r1])))
            s = e
        return ops

    def plan_grouped(self, ch: _Chunk, vrows: np.ndarray) -> list:
        """Miss ops with one row per ray, grouped by power-of-two slot buckets: unseeded rows, i.e. the ordered
        walk, for rays the segment rows cannot take (outside the seed's envelope, or a row overflow)."""
        ops = []
        bucket = np.maximum(MIN_STEPS, 1 << np.ceil(np.log2(np.maximum(ch.steps[vrows], 1))).astype(np.int64))
        for mb in np.unique(bucket):
            g = vrows[bucket == mb]
            nmax = max(MIN_ROWS, VISIT_BUDGET // int(mb))
            for s0 in range(0, len(g), nmax):
                rows = g[s0:s0 + nmax]
                zero = np.zeros(len(rows), np.int32)
                ops.append(("miss", rows, int(mb), (zero, zero, np.full(len(rows), LAST_ROW, np.int32))))
        return ops

    # ---- op execution -------------------------------------------------------------------------------------
    def run_op(self, ch: _Chunk, op, err):
        kind, rows, ms = op[0], op[1], op[2]
        L = self.layers
        C = L.occ.shape[0]
        p = self.p
        if kind in ("miss", "seg"):
            n = _seg_rows(len(rows)) if kind == "seg" else next_pow2(len(rows), max(8, MIN_VISITS // ms))
            axis, kbeg, kend = op[3]
            pad = _padder(n)
            k = max(MIN_NDT_SLOTS, n * ms // self.ndt_fraction)
            ray = pad(rows.astype(np.int32), -1)
            w = ch.on(self.helper or self.main)
            if "geometry" not in w:     # once per chunk and device
                _count_compile(self.acc, "ray_geometry_op", ch.pad_to, p)
                w["geometry"] = B.ray_geometry_op(w["start"], w["end"], w["ks"], w["ke"], params=p)
            _count_compile(self.acc, "walk_op", n, ms, ch.pad_to, self.lk.sig, p)
            walked = B.walk_op(w["geometry"], w["ks"], w["ke"], w["valid"], w["clipped"], ray, pad(axis),
                               pad(kbeg), pad(kend, LAST_ROW), self.lk.walk_grid, params=p, max_steps=ms)
            if self.helper is not None:
                walked = jax.device_put(walked, self.main)
            m = ch.on(self.main)
            _count_compile(self.acc, kind, C, n, ms, k, ch.pad_to, p)
            occ, miss, trav, err = B.miss_op(L.occ, L.miss, L.trav, L.count, L.cov, L.mean_coord, err, *walked,
                                             ray, m["start"], m["end"], self.block_coords, self.sampled, params=p,
                                             ndt_slots=k)
            self.layers = L.replace(occ=occ, miss=miss, trav=trav)
            return err
        if kind == "hit":
            ray = _padder(next_pow2(len(rows), MIN_ROWS))(rows.astype(np.int32), -1)
            m = ch.on(self.main)
            _count_compile(self.acc, "hit_prep_op", len(ray), ch.pad_to, self.lk.sig, p)
            prep = B.hit_prep_op(ray, m["start"], m["end"], m["ks"], m["ke"], m["has_hit"], m["intensity"],
                                 m["sec_key"], m["sec_range"], m["has_sec"], self.lk.grid, params=p)
            _count_compile(self.acc, "hit_op", C, len(ray), p)
            self.layers, self.sampled, err = B.hit_op(L, self.sampled, err, *prep, params=p)
            return err
        # exact
        n = next_pow2(len(rows), MIN_ROWS)
        pad = _padder(n)
        _count_compile(self.acc, "exact_op", C, n, ms, self.lk.sig, p)
        self.layers, err, self.last_exit = _exact_op(
            L, err, self.last_exit, pad(ch.start[rows]), pad(ch.end[rows]), pad(ch.ks[rows]), pad(ch.ke[rows]),
            pad(ch.valid[rows], False), pad(ch.clipped[rows], False), pad(ch.has_hit[rows], False),
            pad(ch.intensity[rows]), pad(ch.sec_key[rows]), pad(ch.sec_range[rows]), pad(ch.has_sec[rows], False),
            self.lk.grid, params=p, max_steps=ms)
        return err

    def dispatch(self, pc: "_Pending", i: int) -> "_Pending":
        """Queue the chunk's ops from op i on, chaining the sticky error word (from the chunk's err0 for i = 0;
        ops before a redo's op i succeeded); nothing waits here."""
        self.lk = pc.lk
        err = pc.err0 if i == 0 else np.int32(0)
        pc.errs = []
        for op in pc.ops[i:]:
            err = self.run_op(pc.ch, op, err)
            pc.errs.append(err)
        pc.first = i
        return pc

    def finish(self, pc: "_Pending", after: "_Pending | None" = None) -> None:
        """Wait for the chunk's error words; while an op failed, make it succeed (`fix`) and redo from it (ops
        before it were applied, ops from it on changed nothing). `after`: the next chunk, already dispatched
        from this chunk's last error word, so none of its ops changed anything either when this chunk failed:
        it is dispatched again after the redo."""
        while True:
            got = np.asarray(jax.device_get(pc.errs))
            bad = np.nonzero(got)[0]
            if len(bad) == 0:
                break
            first = pc.first + int(bad[0])
            self.lk = pc.lk
            new_ops = self.fix(pc.ch, pc.ops[first], int(got[bad[0]]))
            pc.ops[first:first + 1] = new_ops
            self.dispatch(pc, first)
            if after is not None:
                after.err0 = pc.errs[-1]
                self.dispatch(after, 0)

    def fix(self, ch: _Chunk, op, bits: int) -> list:
        """Make a failed op succeed on redo. Returns the op(s) that replace it."""
        kind, rows, ms = op[0], op[1], op[2]
        p = self.p
        self.acc["redos"] = self.acc.get("redos", 0) + 1
        if kind == "seg" and bits & (B.MapError.NEEDS_ORDERED | B.MapError.WALK_OVERFLOW):
            log.info("segment rows outside the seed's envelope or over their width; redoing their rays unseeded")
            return self.plan_grouped(ch, np.unique(rows))
        if bits & B.MapError.NDT_OVERFLOW:
            new = max(1, self.ndt_fraction // 4)
            log.info("NDT visit capacity 1/%d of the slots overflowed; redoing with 1/%d", self.ndt_fraction, new)
            self.ndt_fraction = _NDT_FRACTION_LEARNT[p] = new
            return [op]
        if bits & B.MapError.WALK_OVERFLOW:
            log.warning("walk overflow with max_steps=%d; redoing with %d", ms, 2 * ms)
            return [(kind, rows, 2 * ms) + tuple(op[3:])]
        if bits & B.MapError.MISSING_BLOCK:
            shift = self.shift
            parts = [ch.ke[rows][ch.has_hit[rows]] >> shift, ch.sec_key[rows][ch.has_sec[rows]] >> shift]
            if kind in ("miss", "exact", "seg"):
                if kind == "seg":   # whole rays, one row each
                    rows = np.unique(rows)
                    ms = next_pow2(int(ch.steps[rows].max()), MIN_STEPS)
                n = next_pow2(len(rows), MIN_ROWS)
                pad = _padder(n)
                keys, mask = B.missing_visits(pad(ch.start[rows]), pad(ch.end[rows]), pad(ch.ks[rows]),
                                              pad(ch.ke[rows]), pad(ch.valid[rows], False),
                                              pad(ch.clipped[rows], False), self.lk.grid,
                                              self.layers.occ.shape[0], params=p, max_steps=ms)
                keys, mask = np.asarray(keys), np.asarray(mask)
                parts.append(keys[mask] >> shift)
            packed = np.unique(pack_block_coords(np.concatenate(parts)))
            log.info("redo: %d block(s) the block walk did not predict", len(self.index.missing(packed)))
            self.ensure_blocks(packed)
            return [op]
        raise CapacityError(f"mapping update failed with error bits {B.MapError(bits)!r}")


def _cached_sampled(m: VoxelMap):
    """The count mask a `batched` integrate left on the map it returned (streaming callers integrate many small
    batches; rebuilding the mask from a large map's count layer each call cost more than it saves), or None.
    It is held outside the pytree, so every other function's new map value drops it, and it is used only while
    the map still holds the very count array it was built for (the map's params, and so the threshold, cannot
    change without a new map value)."""
    c = getattr(m, "_sampled_mask", None)
    return c[1] if c is not None and c[0] is m.layers.count else None


def _row_split(ch: _Chunk) -> np.ndarray:
    """[3, n] `rowwalk.split_rays_np` of the chunk's rays for SEG_SLOTS rows (computed once; no rows for invalid
    rays): batch_bounds reads the row counts, `_row_plan` the rest."""
    if ch.split is None:
        ch.split = np.stack(split_rays_np(ch.ks, ch.ke, SEG_SLOTS, ch.direction, valid=ch.valid))
    return ch.split


def _row_plan(ch: _Chunk) -> tuple:
    """The segment rows of all the chunk's rays (`rowwalk.plan_rows_np` of `_row_split`, computed once after the
    driver truncated the chunk): (ray [R] chunk ray of each row, axis, kbeg, kend [R] int32, first [n + 1] int64:
    the first row of each ray, rays in order, so rays [b0, b1) own rows [first[b0], first[b1]))."""
    if ch.plan is None:
        split = _row_split(ch)
        first = np.concatenate([[0], np.cumsum(split[2])])
        ch.plan = plan_rows_np(None, None, SEG_SLOTS, split=tuple(split)) + (first,)
    return ch.plan


def _seg_rows(n: int) -> int:
    """The row bucket of an op with n segment rows (beyond SEG_MAX_ROWS, which only one ray longer than
    SEG_MAX_ROWS * SEG_SLOTS voxels can need, a multiple of it)."""
    for b in SEG_ROW_BUCKETS:
        if b >= n:
            return b
    return -(-n // SEG_MAX_ROWS) * SEG_MAX_ROWS


def _soa(a: np.ndarray) -> np.ndarray:
    """[N, 3] -> contiguous [3, N] (per-axis rows: what the miss op's walk vectorises on CPU)."""
    return np.ascontiguousarray(a.T)


def _padder(n: int):
    def pad(a, fill=0):
        a = np.asarray(a)
        if len(a) == n:
            return a
        return np.concatenate([a, np.full((n - len(a),) + a.shape[1:], fill, a.dtype)])
    return pad


def integrate(m: VoxelMap, rays: RayBatch, ordering: str = "batched", batch_size: int | None = None,
              progress: bool = False) -> VoxelMap:
    """Integrate rays (in order) into the map; returns the new map (the old one's buffers are donated).

    ordering: 'batched' (GPU-like: per batch all misses, then all hits grouped by voxel; the fast default) or
      'exact' (OHM's CPU order, ray by ray; bit-exact with OHM, much slower).
    batch_size: rays per batch (the unit of the batched semantics; default 4096, ohmpop's CPU batch). A
      `batched` batch ends earlier when its rays need more than one miss op of segment rows (~3,900 forest
      rays of ~7.5 m at 0.1 m): boundaries are a deterministic function of the rays.
    progress: show a tqdm bar.
    Rays that are NaN/Inf, outside the clip box or with a null key are dropped and counted in m.stats.
    """
    if ordering not in ORDERINGS:
        raise InputError(f"unknown mapping ordering {ordering!r}; choose one of {', '.join(ORDERINGS)}")
    if not isinstance(rays, RayBatch):
        raise InputError(f"integrate needs a ftjax.mapping.rays.RayBatch, got {type(rays).__name__}")
    n = len(rays)
    bs = int(batch_size or DEFAULT_BATCH[ordering])
    if bs <= 0:
        raise InputError(f"batch_size must be positive, got {batch_size}")
    if n == 0:
        return m
    drv = _Driver(m, ordering, bs)
    stats = dict(rays_in=n, rays_integrated=0, rejected_nonfinite=0, rejected_outside=0, clipped=0, secondary=0,
                 batches=0)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, unit="ray", desc=f"mapping ({ordering})")
    t0 = time.perf_counter()
    chunk = max(CHUNK_RAYS // bs, 1) * bs
    # A software pipeline over chunks: chunk k+1 is filtered, block-walked, planned (state-free work, on the
    # walking device) and its blocks allocated while the devices still apply chunks k and k-1 (so the host's
    # allocation never leaves them idle); it is queued behind chunk k before chunk k-1's error words are read.
    # Its filter was queued while chunk k was prepared, ahead of chunk k's walks, so that only its block marks
    # wait for those.

    def prepare(c0, filtered):
        ch = _Chunk(rays.slice(c0, min(n, c0 + chunk)), drv.p, first=c0, device=drv.helper,
                    pad_to=chunk if ordering == "batched" else 0, filtered=filtered)
        bounds = drv.batch_bounds(ch)
        if c0 + ch.n < n and len(bounds) > 1 and ordering == "batched":
            # the last batch was cut by the chunk's end, not by its limits: it starts the next chunk
            ch.truncate(bounds.pop()[0])
        c1 = c0 + ch.n
        nxt = (c1, _filter_async(rays.slice(c1, min(n, c1 + chunk)), drv.p, drv.helper)) if c1 < n else None
        predicted = drv.predict_chunk(ch)         # its marks queue behind chunk k's walks: plan while they run
        for k, v in ch.stats().items():
            stats[k] += v
        batches = [drv.plan_batch(ch, b0, b1) for b0, b1 in bounds]
        stats["batches"] += len(batches)
        return (ch, batches, drv.use_chunk(predicted[0], drv.predict_blocks(ch, *predicted))), nxt

    pending = None
    ready, nxt = prepare(0, None)
    while ready is not None:
        ch, batches, lk = ready
        # queued behind the previous chunk before its error words are read, chained on its last one
        cur = drv.dispatch(_Pending(ch, batches, lk, pending.errs[-1] if pending else np.int32(0)), 0)
        ready, nxt = prepare(*nxt) if nxt is not None else (None, None)
        if pending is not None:
            drv.finish(pending, after=cur)
            if bar is not None:
                bar.update(pending.ch.n)
        pending = cur
    drv.finish(pending)
    if bar is not None:
        bar.update(pending.ch.n)
    if bar is not None:
        bar.close()
    dt = time.perf_counter() - t0
    acc = drv.acc
    stats.update(block_growths=acc.get("block_growths", 0), redos=acc.get("redos", 0),
                 compiles=acc.get("compiles", 0))
    log.info("integrated %d rays (%s) in %.2f s: %s", n, ordering, dt, stats)
    out = drv.current_map().replace(stats=m.stats.add(**stats))
    if drv.sampled is not None:
        object.__setattr__(out, "_sampled_mask", (out.layers.count, drv.sampled))
    return out

