"""The `exact` ordering: OHM's CPU mapper, rays strictly one after another (`spec/mapping.md` §2.3, §2.5).

For ray i (in order, across batches too): the misses of all its walked voxels (its sample voxel excluded unless
the ray was clipped), then its hit on the sample voxel, then ray i+1. After the batch, the secondary-sample
mapper (§4.4) runs over the batch's secondary returns (return_number > 0) at the voxel of the *unclipped*
secondary point. The secondary layers are disjoint from everything the main mapper reads, so doing them after
the batch instead of interleaved gives identical values.

Final signature (for the map-state driver):

    apply_exact(layers, filt, walk, visit_idx, sample_key, sample_idx, intensity, return_number,
                sec_idx, sec_range, last_exit0, params) -> (layers, last_exit)

    layers:        `Layers` of capacity C (any storage order; only linear indices are used here).
    filt:          `FilteredRays` of the batch ([N] rays, after `filter_rays`).
    walk:          `Walk` of the filtered rays, [N, M] slots, walked with exclude_start = params.exclude_origin
                   and exclude_end = ~filt.clipped_end (and ray_valid = filt.valid & both keys non-null).
    visit_idx:     [N, M] int32 linear index of walk.keys[i, j] into layers, -1 = padding / not stored.
    sample_key:    [N, 3] int32 key of filt.end (the sample voxel; its centre is needed for the mean).
    sample_idx:    [N] int32 linear index of the sample voxel, -1 = no hit (invalid ray, null key, clipped end).
    intensity:     [N] float32.  return_number: [N] uint8.
    sec_idx:       [N] int32 linear index of the voxel of the ray's *original* (unclipped) sample, -1 = none;
                   only read where return_number > 0.
    sec_range:     [N] float64, m, length of the original (unclipped) ray, for the secondary statistics.
    last_exit0:    float64 scalar, the OHM traversal quirk state carried from the previous batch (0 at start).
    params:        `MapParams` (static).
    Returns the updated layers and the carried `last_exit` (float64 scalar).

OHM quirk kept on purpose: the hit's traversal adds `|z - s| - last_exit`, where last_exit is the exit range
of the last voxel walked by *any earlier* ray if this ray walked nothing (start and end in one voxel, or a
2-voxel ray with exclude-origin). It can be negative. The golden data contains it.

Implementation: one `lax.scan` over rays; each step gathers the ray's M visited voxels, applies the miss rule
to all of them at once (one ray never visits a voxel twice, so the per-ray scatter has no duplicates), then
the single hit. Invalid slots scatter out of bounds and are dropped.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from ftjax.mapping import rules
from ftjax.mapping.filters import FilteredRays
from ftjax.mapping.keys import voxel_centre
from ftjax.mapping.layers import Layers
from ftjax.mapping.params import MapParams, no_fma
from ftjax.mapping.walk import Walk

F32 = jnp.float32
F64 = jnp.float64


def _ray_length(start, end):
    d = end - start
    l2 = no_fma(d[..., 0] * d[..., 0]) + no_fma(d[..., 1] * d[..., 1])
    return jnp.sqrt(l2 + no_fma(d[..., 2] * d[..., 2]))


def _read(L: Layers, names, idx, pred):
    """Gather `names` of L at idx as a separate computation (a `lax.cond`, which XLA never fuses).

    If the gathers were fused into the following scatters, every layer written in one step while another reads
    it would need a full copy per ray (cost O(capacity) instead of O(M)). `optimization_barrier` does not help:
    XLA:CPU strips it before fusion. `pred` is any runtime bool; both branches read the same rows.
    """
    def get(L):
        return tuple(getattr(L, n)[idx] for n in names)
    return lax.cond(pred, get, get, L)


def _set(arr, idx, val):
    # Out-of-range indices (padding mapped to C) are dropped; a ray's indices are distinct.
    return arr.at[idx].set(val, mode="drop")


def _ray_step(params: MapParams, L: Layers, last_exit, ray):
    (start, end, keys, enter, exit_, n_walked, vidx, skey, sidx, it, do_hit) = ray
    C = L.occ.shape[0]
    ok = vidx >= 0
    gi = jnp.where(ok, vidx, 0)
    si = jnp.where(ok, vidx, C)

    # ---- misses of the walked voxels (all distinct) ----
    # All reads happen before any write, in a separate computation (see _read).
    occ, count, coord, cov, miss0, trav0 = _read(L, ("occ", "count", "mean_coord", "cov", "miss", "trav"), gi,
                                                 do_hit)
    if params.ndt:
        mean_pos = rules.mean_decode(coord, params.resolution) + voxel_centre(keys, params)
        occ_new, is_miss = rules.miss_update(occ, cov, mean_pos, count, start[None, :], end[None, :], params)
    else:
        occ_new, is_miss = rules.occupancy_miss(occ, params), jnp.ones(occ.shape, bool)
    L = L.replace(occ=_set(L.occ, si, occ_new))
    if params.ndt_tm:
        L = L.replace(miss=_set(L.miss, si, miss0 + is_miss.astype(jnp.uint32)))
    if params.traversal:
        L = L.replace(trav=_set(L.trav, si, rules.traversal_add(trav0, enter, exit_)))
    # OHM's last_exit_range: the exit of the last voxel this ray walked, else the previous ray's (quirk).
    last_walked = exit_[jnp.maximum(n_walked - 1, 0)]
    last_exit = jnp.where(n_walked > 0, last_walked, last_exit)

    # ---- hit on the sample voxel ----
    hi = jnp.where(do_hit, sidx, 0)
    hs = jnp.where(do_hit, sidx, C)
    occ0, count0, coord0, cov0, hit0, miss0, imean0, icov0, trav0 = _read(
        L, ("occ", "count", "mean_coord", "cov", "hit", "miss", "imean", "icov", "trav"), hi, do_hit)
    centre = voxel_centre(skey, params)
    if params.ndt:
        mean_pos = rules.mean_decode(coord0, params.resolution) + centre
        if params.ndt_tm:
            h_new, m_new = rules.hit_miss_on_hit(hit0, miss0, cov0, occ0, mean_pos, count0, start, end, params)
            im, ic = rules.intensity_on_hit(imean0, icov0, occ0, it, count0, params)
            L = L.replace(hit=_set(L.hit, hs, h_new), miss=_set(L.miss, hs, m_new),
                          imean=_set(L.imean, hs, im), icov=_set(L.icov, hs, ic))
        S, adjusted, reset = rules.cov_hit(cov0, occ0, end, mean_pos, count0, params)
        occ1 = jnp.where(adjusted == jnp.inf, adjusted, jnp.minimum(params.vmax, adjusted))
        n_eff = jnp.where(reset, jnp.uint32(0), count0)
        L = L.replace(cov=_set(L.cov, hs, S))
    else:
        occ1 = rules.occupancy_hit(occ0, params)
        n_eff = count0
    coord1 = rules.mean_update(coord0, n_eff, end - centre, params.resolution)
    L = L.replace(occ=_set(L.occ, hs, occ1), mean_coord=_set(L.mean_coord, hs, coord1),
                  count=_set(L.count, hs, n_eff + jnp.uint32(1)))
    if params.traversal:
        L = L.replace(trav=_set(L.trav, hs, trav0 + (_ray_length(start, end) - last_exit).astype(F32)))
    return L, last_exit


def _secondary_step(L: Layers, sec):
    idx, rng, do = sec
    C = L.occ.shape[0]
    gi = jnp.where(do, idx, 0)
    si = jnp.where(do, idx, C)
    m2, rq, cnt = _read(L, ("sec_m2", "sec_range_q", "sec_count"), gi, do)
    m2, rq, cnt = rules.secondary_add(m2, rq, cnt, rng)
    return L.replace(sec_m2=_set(L.sec_m2, si, m2), sec_range_q=_set(L.sec_range_q, si, rq),
                     sec_count=_set(L.sec_count, si, cnt))


@partial(jax.jit, static_argnames=("params",), donate_argnames=("layers",))
def apply_exact(layers: Layers, filt: FilteredRays, walk: Walk, visit_idx, sample_key, sample_idx, intensity,
                return_number, sec_idx, sec_range, last_exit0, params: MapParams):
    """Integrate one batch in OHM CPU order. See the module docstring for every argument's shape and meaning.

    `layers` is donated (updated in place on the device); keep using the returned one.
    """
    visit_idx = jnp.where(walk.valid, jnp.asarray(visit_idx, jnp.int32), -1)
    sample_idx = jnp.asarray(sample_idx, jnp.int32)
    do_hit = filt.valid & ~filt.clipped_end & (sample_idx >= 0)
    n_walked = jnp.where(filt.valid, walk.n_visits, 0)
    rays = (filt.start, filt.end, walk.keys, walk.enter, walk.exit, n_walked, visit_idx,
            jnp.asarray(sample_key, jnp.int32),
            sample_idx, jnp.asarray(intensity, F32), do_hit)

    def body(carry, ray):
        L, last_exit = carry
        return _ray_step(params, L, last_exit, ray), None

    (layers, last_exit), _ = lax.scan(body, (layers, jnp.asarray(last_exit0, F64)), rays)

    if params.secondary:
        sec_idx = jnp.asarray(sec_idx, jnp.int32)
        do_sec = (jnp.asarray(return_number) > 0) & (sec_idx >= 0)
        layers, _ = lax.scan(lambda L, s: (_secondary_step(L, s), None), layers,
                             (sec_idx, jnp.asarray(sec_range, F64), do_sec))
    return layers, last_exit
