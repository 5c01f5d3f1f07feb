"""OHM's line walk (`LineWalkCompute.h::walkLineVoxels`, `spec/mapping.md` §5.2), vectorised over rays.

A `lax.scan` over the visit slot index, each step advancing every ray's DDA by one voxel, in float64 on world
coordinates exactly like OHM's CPU walk: crossing times `t0_a + dt_a*|steps_a|` (no accumulation), ties going
to the higher axis, and key-driven termination (the walk always ends in K1 after |Δ|₁ steps). Products are
rounded before they are added and divisions are true divisions (`params.no_fma` / `fdiv`), so XLA's
contraction and reciprocal rewrites cannot change a bit.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ftjax.mapping.params import fdiv, no_fma

_INF = np.inf


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Walk:
    """Voxels visited by each ray, in walk order; slot j < n_visits[i] is real (a prefix of the M slots).

    keys: [N, M, 3] int32 global voxel index (0 in padding).
    enter, exit: [N, M] float64, m along the ray from `start` (OHM's enter/exit ranges; padding 0).
    valid: [N, M] bool.  n_visits: [N] int32.
    overflow: [N] bool, True if the ray needed more than M visits; the visits present are then only a prefix
      and the caller must redo the batch with a larger M.
    """

    keys: jax.Array
    enter: jax.Array
    exit: jax.Array
    valid: jax.Array
    n_visits: jax.Array
    overflow: jax.Array


def walk_steps_needed_np(key_start, key_end) -> np.ndarray:
    """[N, 3] int keys -> [N] int64 visit count before exclusions, |Δx|+|Δy|+|Δz|+1 (choose M buckets with it)."""
    d = np.abs(np.asarray(key_end, np.int64) - np.asarray(key_start, np.int64))
    return d.sum(axis=-1) + 1


def _centre(key, resolution, region_dim):
    # Same arithmetic as keys.voxel_centre, inlined to take the static scalars directly.
    k = key.astype(jnp.int64) + region_dim // 2
    r = jnp.floor_divide(k, region_dim)
    q = k - r * region_dim
    R = region_dim * resolution
    never = key == np.iinfo(np.int32).min  # data-dependent barrier predicate (params.no_fma)
    c = no_fma(r.astype(jnp.float32).astype(jnp.float64) * R, never) - 0.5 * R
    c = c + no_fma(q.astype(jnp.float64) * resolution, never)
    return c + 0.5 * resolution


def _select(tn):
    """Axis with the smallest next crossing; ties go to the higher axis (OHM's `<` chain). tn: [N, 3]."""
    ax01 = jnp.where(tn[:, 0] < tn[:, 1], 0, 1)
    t01 = jnp.where(ax01 == 0, tn[:, 0], tn[:, 1])
    return jnp.where(t01 < tn[:, 2], ax01, 2).astype(jnp.int32)


@partial(jax.jit, static_argnames=("resolution", "max_steps", "region_dim"))
def walk_rays(start, end, key_start, key_end, resolution: float, max_steps: int, exclude_start, exclude_end,
              ray_valid=None, region_dim: int = 32) -> Walk:
    """Walk N rays through the voxel grid.

    start, end: [N, 3] float64, m.  key_start, key_end: [N, 3] int32 (their keys, `keys.point_to_key`).
    resolution: voxel edge, m (static).  max_steps: M visit slots per ray (static).
    exclude_start, exclude_end: [N] bool (OHM ExcludeStartVoxel / ExcludeEndVoxel).
    ray_valid: optional [N] bool; invalid rays get no visits and never overflow (e.g. a null endpoint key).
    region_dim: OHM region edge in voxels (static), only for the start-voxel centre's operation order.
    Returns a `Walk` with [N, M] visit slots.
    """
    start = jnp.asarray(start, jnp.float64)
    end = jnp.asarray(end, jnp.float64)
    k0 = jnp.asarray(key_start, jnp.int32)
    k1 = jnp.asarray(key_end, jnp.int32)
    n = start.shape[0]
    exclude_start = jnp.broadcast_to(jnp.asarray(exclude_start, bool), (n,))
    exclude_end = jnp.broadcast_to(jnp.asarray(exclude_end, bool), (n,))
    ray_valid = jnp.ones((n,), bool) if ray_valid is None else jnp.asarray(ray_valid, bool)

    d = end - start
    l2 = no_fma(d[:, 0] * d[:, 0]) + no_fma(d[:, 1] * d[:, 1])
    l2 = l2 + no_fma(d[:, 2] * d[:, 2])
    has_len = l2 > 1e-6  # OHM's epsilon is on the squared length
    length = jnp.where(has_len, jnp.sqrt(l2), 0.0)
    neg = d < 0.0
    safe_len = jnp.where(has_len, length, 1.0)
    dirn = fdiv(d, safe_len[:, None])
    inv = jnp.where(has_len[:, None], fdiv(1.0, dirn), 0.0)  # ±inf on a zero component, as OHM

    # Barrier: XLA would otherwise fold the centre's "+ res/2" into the box's "± res/2" (one rounding less).
    c0 = no_fma(_centre(k0, resolution, region_dim), k0 == np.iinfo(np.int32).min)
    half = 0.5 * resolution
    vlo = c0 - half
    vhi = c0 + half
    bound = jnp.where(neg, vlo, vhi)
    shift = jnp.where(neg, -resolution, resolution)
    bound1 = jnp.where(neg, vlo + shift, vhi + shift)
    t0 = no_fma((bound - start) * inv)
    t1 = no_fma((bound1 - start) * inv)
    dt = jnp.where(t1 != _INF, t1 - t0, t1)
    sd = jnp.where(neg, -1, 1).astype(jnp.int32)

    # OHM tracks `remaining` (= K1 - current), `stepped` (= current - K0) and sticky per-axis "exhausted" bits;
    # all follow from `cur`. The sticky bits differ from "remaining == 0" only after the ExcludeStartVoxel step
    # of a ray with K0 == K1 (OHM steps off K1 and then never loops): `stuck` covers that case.
    stuck = exclude_start & jnp.all(k0 == k1, axis=-1)
    tnext = jnp.where(k1 != k0, t0, _INF)
    axes = jnp.arange(3, dtype=jnp.int32)[None, :]

    def pick(v, axis):
        return jnp.where(axis == 0, v[:, 0], jnp.where(axis == 1, v[:, 1], v[:, 2]))

    def step(cur, tnext, axis, do):
        onehot = (axes == axis[:, None]) & do[:, None]
        cur = cur + jnp.where(onehot, sd, 0)
        k = jnp.abs(cur - k0).astype(jnp.float64)
        tn_new = jnp.where(cur != k1, t0 + no_fma(dt * k), _INF)
        tnext = jnp.where(onehot, tn_new, tnext)
        return cur, tnext, jnp.where(do, _select(tnext), axis)

    axis = _select(tnext)
    # ExcludeStartVoxel: one step without a visit (OHM steps even when K0 == K1).
    do0 = exclude_start & ray_valid
    last = jnp.where(do0, pick(tnext, axis), 0.0)
    cur, tnext, axis = step(k0, tnext, axis, do0)
    walking = ray_valid & ~stuck
    end_pending = ray_valid & ~exclude_end

    def body(carry, _):
        cur, tnext, axis, last, end_pending = carry
        in_loop = walking & jnp.any(cur != k1, axis=-1)
        t_ax = pick(tnext, axis)
        emit_end = ~in_loop & end_pending
        key_out = jnp.where(in_loop[:, None], cur, jnp.where(emit_end[:, None], k1, 0))
        exit_ = jnp.where(in_loop, t_ax, jnp.where(emit_end, length, 0.0))
        valid = in_loop | emit_end
        enter = jnp.where(valid, last, 0.0)
        last = jnp.where(in_loop, t_ax, last)
        cur, tnext, axis = step(cur, tnext, axis, in_loop)
        return (cur, tnext, axis, last, end_pending & ~emit_end), (key_out, enter, exit_, valid)

    carry, (keys, enter, exit_, valid) = lax.scan(body, (cur, tnext, axis, last, end_pending), None,
                                                  length=max_steps)
    cur, tnext, axis, last, end_pending = carry
    overflow = (walking & jnp.any(cur != k1, axis=-1)) | end_pending
    valid = jnp.swapaxes(valid, 0, 1)
    return Walk(keys=jnp.swapaxes(keys, 0, 1), enter=jnp.swapaxes(enter, 0, 1), exit=jnp.swapaxes(exit_, 0, 1),
                valid=valid, n_visits=valid.sum(axis=1).astype(jnp.int32), overflow=overflow)
