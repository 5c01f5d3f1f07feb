"""The order-free visit set of rays: the voxels OHM's line walk passes, each computed on its own slot.

The block prediction (and the `missing_visits` fallback) only need *which* voxels a ray visits and each visit's
enter/exit ranges, not the walk order. `walk_visits` computes them without walking: slot j of ray i holds
candidate c = j + exclude_start[i], where

* c = 0 is the start voxel K0 (enter range 0), and
* c >= 1 is the voxel entered by step event q = c - 1, events numbered axis-major: the D_x face crossings on x,
  then the D_y on y, then the D_z on z (D = |K1 - K0| per axis).

Event (a, k), the k-th crossing on axis a, happens at T_a(k) (`walk._event_time`); the per-axis step counts
after it follow from the merge-rank argument of `walk.py` (one estimate and one exact comparison per other
axis), so its voxel key is K0 + sign * counts. Its exit range is the next crossing after those counts,
min_b T_b(count_b) over the axes not yet at K1, or the ray length once the counts reach D. Every value is
computed with the same rounded operations as `walk.walk_rays`, so the visit set is bit-identical to the
ordered walk's; only the slot order differs (tests/mapping/test_mapping_visits.py). There is no per-ray table
to fill (the ordered merge walk scatters every event to its rank), and any slot range of a ray can be computed
on its own, which is what lets the block walk cut rays into short segment rows. (The miss phase walks its
segment rows in order from a seed instead, `rowwalk.py`: cheaper per visit on CPU.)

The slot of the end voxel K1 (the event with every count at D) is invalid for exclude_end rays, so valid slots
are not a prefix. A ray needs E + 1 - exclude_start slots (E = |K1 - K0|_1), one more than its visit count when
the end voxel is excluded. A batch outside the merge placement's proven envelope takes the ordered walk
(`walk.walk_rays`, same visits) inside a `lax.cond`.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .walk import Walk, _event_time, _geometry, _prepare, _walk_merge, latest_crossing, merge_envelope_ok

_INF = np.inf


def visit_slots_needed_np(key_start, key_end, exclude_start) -> np.ndarray:
    """[N] int64 slots `walk_visits` needs per ray: |K1 - K0|_1 + 1 - exclude_start (at least 1)."""
    d = np.abs(np.asarray(key_end, np.int64) - np.asarray(key_start, np.int64)).sum(axis=-1)
    return np.maximum(d + 1 - np.asarray(exclude_start, np.int64), 1)


def _slots_needed(k0, k1, exclude_start, ray_valid):
    """[N] int32 device twin of `visit_slots_needed_np` (0 for invalid rays); also returns E = |K1 - K0|_1."""
    E = jnp.abs(k1 - k0).sum(axis=-1, dtype=jnp.int32)
    slots = jnp.where(ray_valid, jnp.where(exclude_start & (E == 0), 1, E + 1 - exclude_start.astype(jnp.int32)), 0)
    return slots, E


def end_enter_range(t0, dt, D, ax: int = -1):
    """[N] float64: the range at which the walk enters K1, i.e. its latest face crossing (what the ordered walk
    gives as the exit of its last visit before K1); -inf when K0 == K1. t0, dt: [N, 3] (`walk._geometry`);
    D: [N, 3] int32 |K1 - K0|. ax 0: [3, N] arrays."""
    tl = jnp.where(D > 0, _event_time(t0, dt, jnp.maximum(D - 1, 0)), -_INF)
    return latest_crossing(*((tl[0], tl[1], tl[2]) if ax == 0 else (tl[:, 0], tl[:, 1], tl[:, 2])))


def _tie_min(v0, v1, v2):
    """min with ties to the higher axis, as the walk selects its next step (`walk._select`): bit-identical to
    the walk's choice when the candidates are -0.0 and +0.0."""
    m01 = jnp.where(v0 < v1, v0, v1)
    return jnp.where(m01 < v2, m01, v2)


def _pick(v, a):
    """v [N, 3], a [N, M] axis -> [N, M] v[i, a[i, j]]."""
    return jnp.where(a == 0, v[:, 0:1], jnp.where(a == 1, v[:, 1:2], v[:, 2:3]))


def _visits(start, end, k0, k1, resolution, M, exclude_start, exclude_end, ray_valid, region_dim, check, j0=None):
    length, has_len, t0, dt, sd = _geometry(start, end, k0, resolution, region_dim)
    n = start.shape[0]
    delta = k1 - k0
    D = jnp.abs(delta)
    slots, E = _slots_needed(k0, k1, exclude_start, ray_valid)
    stuck = exclude_start & (E == 0)
    s = exclude_start.astype(jnp.int32)
    x = exclude_end
    walks = ray_valid & ~stuck & (E > 0)
    fast_ok = jnp.all(merge_envelope_ok(t0, dt, delta, sd, has_len, walks))
    if j0 is None:
        fast_ok = fast_ok & ~jnp.any(slots > M)
        overflow = slots > M
        j = jnp.arange(M, dtype=jnp.int32)[None, :]
    else:
        # a segment row: slots j0 .. j0 + M - 1 of its ray (the caller covers every slot of every ray)
        overflow = jnp.zeros(n, bool)
        j = jnp.arange(M, dtype=jnp.int32)[None, :] + j0[:, None]
    c = j + s[:, None]
    q = c - 1
    D0 = D[:, 0:1]
    D01 = D0 + D[:, 1:2]
    a = (q >= D0).astype(jnp.int32) + (q >= D01).astype(jnp.int32)
    k = jnp.maximum(q - jnp.where(a == 0, 0, jnp.where(a == 1, D0, D01)), 0)
    tau = _event_time(_pick(t0, a), _pick(dt, a), k)
    hl = has_len[:, None]
    # 1/dt per ray: the estimate only has to land within the one-comparison bracket, and the envelope's margin
    # (a factor > 500) absorbs the extra rounding of a multiply, so no division per slot
    inv_dt = jnp.where(dt > 0, 1.0 / jnp.where(dt > 0, dt, 1.0), 0.0)
    cnt, nxt, sure = [], [], None
    for b in range(3):
        t0b, dtb, Db = t0[:, b:b + 1], dt[:, b:b + 1], D[:, b:b + 1]
        is_a = a == b
        higher = a < b
        est = jnp.where(hl & (Db > 0), jnp.clip(jnp.round((tau - t0b) * inv_dt[:, b:b + 1]), 0.0,
                                                 Db.astype(jnp.float64)), 0.0)
        est = jnp.where(hl, est.astype(jnp.int32), jnp.where(higher, Db, 0))
        # one crossing time serves both: T_b(est) for the comparison on the other axes, T_a(k + 1) (the next
        # crossing after this event) on the event's own axis
        mb = jnp.where(is_a, k + 1, est)
        tb = _event_time(t0b, dtb, mb)
        p = ~is_a & (est < Db) & ((tb < tau) | ((tb == tau) & higher))
        cb = mb + p.astype(jnp.int32)
        tb1 = _event_time(t0b, dtb, est + 1)
        cnt.append(cb)
        nxt.append(jnp.where(cb < Db, jnp.where(p, tb1, tb), _INF))
        if check:
            # bracket: pred True at est - 1 and False at est + 1 (so the count is est or est + 1)
            tm = _event_time(t0b, dtb, jnp.maximum(est - 1, 0))
            below = (est - 1 < 0) | ((est - 1 < Db) & ((tm < tau) | ((tm == tau) & higher)))
            above = (est + 1 < Db) & ((tb1 < tau) | ((tb1 == tau) & higher))
            ok = (below & ~above) | is_a
            sure = ok if sure is None else sure & ok
    at_end = (cnt[0] == D0) & (cnt[1] == D[:, 1:2]) & (cnt[2] == D[:, 2:3])
    exit_ = jnp.where(at_end, length[:, None], _tie_min(*nxt))
    steps = jnp.stack(cnt, axis=-1)
    keys = k0[:, None, :] + sd[:, None, :] * steps
    enter = tau
    # candidate 0: the start voxel itself
    first = c == 0
    tf = jnp.where(D > 0, t0, _INF)
    t0_first = _tie_min(tf[:, 0], tf[:, 1], tf[:, 2])
    keys = jnp.where(first[..., None], k0[:, None, :], keys)
    enter = jnp.where(first, 0.0, enter)
    exit_ = jnp.where(first, jnp.where((E == 0)[:, None], length[:, None], t0_first[:, None]), exit_)
    at_end = jnp.where(first, (E == 0)[:, None], at_end)
    # OHM's stuck ray (K0 == K1 with ExcludeStartVoxel) stepped off K1 first: its end visit enters at +inf
    st1 = stuck[:, None] & (j == 0)
    keys = jnp.where(st1[..., None], k1[:, None, :], keys)
    enter = jnp.where(st1, _INF, enter)
    exit_ = jnp.where(st1, length[:, None], exit_)
    at_end = at_end | st1
    valid = (j < slots[:, None]) & ~(x[:, None] & at_end)
    if check:
        fast_ok = fast_ok & jnp.all(sure | ~valid | ~walks[:, None])
    # closed form (a reduction over the slots would make XLA recompute every slot in a second loop)
    n_visits = jnp.where(ray_valid, jnp.where(stuck, 1 - x.astype(jnp.int32), E + 1 - s - x.astype(jnp.int32)),
                         0)
    n_visits = (n_visits if j0 is not None else jnp.minimum(n_visits, M)).astype(jnp.int32)
    end_enter = end_enter_range(t0, dt, D)
    w = Walk(keys=jnp.where(valid[..., None], keys, 0), enter=jnp.where(valid, enter, 0.0),
             exit=jnp.where(valid, exit_, 0.0), valid=valid, n_visits=n_visits, overflow=overflow)
    return w, end_enter, fast_ok


def _ordered(start, end, k0, k1, resolution, M, exclude_start, exclude_end, ray_valid, region_dim):
    w, _ = _walk_merge(start, end, k0, k1, resolution, M, exclude_start, exclude_end, ray_valid, region_dim,
                       mode="scan")
    last = jnp.take_along_axis(w.exit, jnp.maximum(w.n_visits - 1, 0)[:, None], axis=1)[:, 0]
    # the ordered walk overflows when its visits exceed M; the order-free one needs up to one slot more
    slots, _ = _slots_needed(k0, k1, exclude_start, ray_valid)
    return dataclasses.replace(w, overflow=w.overflow | (slots > M)), last


def walk_visits_impl(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start,
                     exclude_end, ray_valid=None, region_dim: int = 32, check: bool = False, mode: str = "auto",
                     reduce=None, slot_offset=None):
    """Traceable body of `walk_visits` (for use inside other jitted ops). Returns (Walk, end_enter [N], fast_ok).

    mode "auto": order-free placement where the batch is inside the envelope, else the ordered walk.
    "merge": order-free placement only (right only where fast_ok). "scan": the ordered fallback only.
    reduce: optional function Walk -> per-slot array(s). When given, the result is (reduce(Walk), n_visits,
      overflow, end_enter, fast_ok) and the Walk is never materialised: with ONE per-slot output, XLA computes
      each slot once in a single loop (every extra per-slot output would repeat the whole computation).
    slot_offset: optional [N] int32, with reduce. Row i then holds slots slot_offset[i] .. + max_steps - 1 of its
      ray (a long ray spread over several rows: rows of one short width keep the padding small). The caller
      covers every slot of every ray; there is no ordered fallback (where fast_ok is False the result is
      wrong and the caller must redo the rays unsegmented).
    """
    a = _prepare(start, end, key_start, key_end, exclude_start, exclude_end, ray_valid)
    s, e, k0, k1, exs, exe, rv = a
    args = (s, e, k0, k1, resolution, max_steps, exs, exe, rv, region_dim)
    if slot_offset is not None:
        j0 = jnp.asarray(slot_offset, jnp.int32)
        w, end_enter, ok = _visits(*args, False, j0=j0)
        # reduce's output goes through a cond so that XLA materialises it once: otherwise the whole walk would be
        # fused into each of its consumers (an optimization_barrier does not survive XLA CPU's pipeline)
        out = lax.cond(ok, lambda: reduce(_visits(*args, False, j0=j0)[0]),
                       lambda: jax.tree.map(jnp.zeros_like, reduce(w)))
        return out, w.n_visits, w.overflow, end_enter, ok
    if reduce is not None:
        # only the per-ray envelope test of this call is live (XLA drops its per-slot part); the slots are
        # computed inside the branch, so that they fuse with `reduce` into one loop
        ok = _visits(*args, False)[2]

        def fast():
            w, end_enter, _ = _visits(*args, False)
            return reduce(w), w.n_visits, w.overflow, end_enter

        def ordered():
            wo, last = _ordered(*args)
            return reduce(wo), wo.n_visits, wo.overflow, last
        return lax.cond(ok, fast, ordered) + (ok,)
    if mode == "merge":
        return _visits(*args, check)
    if mode == "scan":
        w, last = _ordered(*args)
        return w, last, jnp.bool_(True)
    w, end_enter, ok = _visits(*args, False)
    w, end_enter = lax.cond(ok, lambda: (w, end_enter), lambda: _ordered(*args))
    return w, end_enter, ok


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim", "check", "mode"))
def walk_visits(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start, exclude_end,
                ray_valid=None, region_dim: int = 32, check: bool = False, mode: str = "auto"):
    """The visits of N rays, in no particular slot order.

    start, end: [N, 3] float64 m; key_start, key_end: [N, 3] int32; resolution: voxel edge m (static);
    max_steps: M slots per ray (static; a ray needs `visit_slots_needed_np`); exclude_start, exclude_end,
    ray_valid: [N] bool. Returns (Walk [N, M] -- the same visits, keys and ranges as `walk.walk_rays`, with
    valid slots anywhere in the row --, end_enter [N] float64 m -- the range at which the walk enters K1,
    meaningful for rays that walk --, fast_ok [] bool -- False when the batch took the ordered fallback).
    """
    return walk_visits_impl(start, end, key_start, key_end, resolution, max_steps, exclude_start, exclude_end,
                            ray_valid, region_dim, check, mode)
