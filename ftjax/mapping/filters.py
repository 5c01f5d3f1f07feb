"""OHM's ray filter stage (`ohm/RayFilter.cpp`, `spec/mapping.md` §5.1 and §2.3), vectorised over rays.

Applied in this order, as a map with both filters set would run them:
  1. `goodRayFilter(max_range=1e10)`: a ray with a NaN/Inf endpoint (or longer than 1e10 m) is invalid.
  2. `clipRayFilter(ray_length_max)` when ray_length_max > 0: a longer ray keeps its direction, its end moves
     to `start + (r/|r|)*max` and it is flagged ClippedEnd (its end voxel becomes free, no hit).
  3. `clipBounded(clip_box)` when clip_box is set: the segment is clipped to the box (OHM `Aabb::clipLine`,
     no clamping) and flagged ClippedStart / ClippedEnd. Decision where OHM is odd: OHM keeps a ray that misses
     the box entirely (its clipLine reports "not clipped"); here such a ray is invalid, so nothing outside the
     box is ever touched. A clipped ray with neither end inside the box (floating point at a corner) is
     rejected, as in OHM.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.mapping.params import MapParams, fdiv, no_fma

GOOD_RAY_MAX_RANGE = 1e10  # OccupancyMap's default goodRayFilter range, m


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FilteredRays:
    """start, end: [N, 3] float64, m (after clipping). valid: [N] bool (False: the ray is dropped).
    clipped_end: [N] bool (end moved; the end voxel is walked as free and gets no hit).
    clipped_start: [N] bool (start moved onto the clip box)."""

    start: jax.Array
    end: jax.Array
    valid: jax.Array
    clipped_end: jax.Array
    clipped_start: jax.Array


def _dot3(a, b):
    # OHM's glm::dot: ((x*x + y*y) + z*z), every product rounded.
    s = no_fma(a[..., 0] * b[..., 0]) + no_fma(a[..., 1] * b[..., 1])
    return s + no_fma(a[..., 2] * b[..., 2])


def _contains(box_lo, box_hi, p):
    return jnp.all((p >= box_lo) & (p <= box_hi), axis=-1)


def _clip_box(start, end, lo, hi):
    """OHM Aabb::clipLine (allow_clamp=false) + clipBounded's rejection; see the module docstring."""
    d = end - start
    dd = _dot3(d, d)
    degenerate = dd < 1e-9
    length = jnp.sqrt(dd)
    dirn = fdiv(d, jnp.where(degenerate, 1.0, length)[:, None])
    inv = fdiv(1.0, dirn)
    neg = dirn < 0.0
    near = jnp.where(neg, hi, lo)
    far = jnp.where(neg, lo, hi)
    tn = no_fma((near - start) * inv)
    tf = no_fma((far - start) * inv)
    h0, h1 = tn[:, 0], tf[:, 0]
    miss = (h0 > tf[:, 1]) | (tn[:, 1] > h1)
    h0 = jnp.where((tn[:, 1] > h0) | jnp.isnan(h0), tn[:, 1], h0)
    h1 = jnp.where((tf[:, 1] < h1) | jnp.isnan(h1), tf[:, 1], h1)
    miss = miss | (h0 > tf[:, 2]) | (tn[:, 2] > h1)
    h0 = jnp.where((tn[:, 2] > h0) | jnp.isnan(h0), tn[:, 2], h0)
    h1 = jnp.where((tf[:, 2] < h1) | jnp.isnan(h1), tf[:, 2], h1)
    hit_ok = ~degenerate & ~miss
    cs = hit_ok & (h0 > 0) & (h0 < length)
    ce = hit_ok & (h1 > 0) & (h1 < length)
    new_start = jnp.where(cs[:, None], start + no_fma(dirn * h0[:, None]), start)
    new_end = jnp.where(ce[:, None], start + no_fma(dirn * h1[:, None]), end)
    clipped = cs | ce
    inside = _contains(lo, hi, new_start) | _contains(lo, hi, new_end)
    # Clipped: OHM rejects when neither end is inside. Not clipped: the segment is wholly inside or wholly
    # outside the box; keep it only if inside (OHM would keep it either way).
    valid = jnp.where(clipped, inside, _contains(lo, hi, start))
    return new_start, new_end, valid, cs, ce


def filter_rays(origins, samples, params: MapParams) -> FilteredRays:
    """Run OHM's ray filters over N rays.

    origins, samples: [N, 3] float64, m.  Returns `FilteredRays` ([N] flags, [N, 3] clipped endpoints).
    Jittable (params static); pure jnp.
    """
    start = jnp.asarray(origins, jnp.float64)
    end = jnp.asarray(samples, jnp.float64)
    finite = jnp.all(jnp.isfinite(start), axis=-1) & jnp.all(jnp.isfinite(end), axis=-1)
    r = end - start
    l2 = _dot3(r, r)
    valid = finite & (l2 <= GOOD_RAY_MAX_RANGE * GOOD_RAY_MAX_RANGE)
    clipped_end = jnp.zeros(valid.shape, bool)
    clipped_start = jnp.zeros(valid.shape, bool)
    if params.ray_length_max > 0:
        m = params.ray_length_max
        too_long = valid & (l2 > m * m)
        unit = fdiv(r, jnp.where(too_long, jnp.sqrt(l2), 1.0)[:, None])
        end = jnp.where(too_long[:, None], start + no_fma(unit * m), end)
        clipped_end = clipped_end | too_long
    if params.clip_box is not None:
        lo = jnp.asarray(params.clip_box[:3], jnp.float64)
        hi = jnp.asarray(params.clip_box[3:], jnp.float64)
        s2, e2, ok, cs, ce = _clip_box(start, end, lo, hi)
        start = jnp.where(valid[:, None], s2, start)
        end = jnp.where(valid[:, None], e2, end)
        valid = valid & ok
        clipped_start = clipped_start | (cs & valid)
        clipped_end = clipped_end | (ce & valid)
    # Invalid rays get harmless finite endpoints so downstream key/walk code stays NaN-free.
    start = jnp.where(valid[:, None], start, 0.0)
    end = jnp.where(valid[:, None], end, 0.0)
    return FilteredRays(start=start, end=end, valid=valid, clipped_end=clipped_end & valid,
                        clipped_start=clipped_start & valid)


def filter_rays_np(origins, samples, params: MapParams) -> FilteredRays:
    """Host convenience: `filter_rays` evaluated eagerly, results as numpy arrays."""
    out = filter_rays(np.asarray(origins, np.float64), np.asarray(samples, np.float64), params)
    return jax.tree.map(np.asarray, out)
