"""Voxel keys: OHM's point -> key quantisation and voxel centres (`spec/mapping.md` §1.2), origin (0, 0, 0).

A key here is OHM's (region, local) pair flattened to one global integer index per axis,
`g = r*dim - dim/2 + q`, int32. For an even region_dim this is `floor(p/res)` except within 1e-6 m of a
region face, where OHM's epsilon rules decide. The jnp functions are jit/vmap friendly; the `_np` twins do the
same arithmetic in numpy float64 for host-side bookkeeping.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ftjax.mapping.params import MapParams, fdiv, no_fma

_EPS = 1e-6          # OHM's region-face epsilon (MapRegion::voxelKey)
_REGION_MAX = 32767  # OHM region coordinates are int16


def point_to_key(p, params: MapParams):
    """OHM `OccupancyMap::voxelKey` for origin 0.

    p: [..., 3] float64, m (world).  Returns (key [..., 3] int32 global voxel index, valid [...] bool).
    valid is False for a null key: a non-finite coordinate, a local index outside [0, dim) after the epsilon
    rules, or a region outside int16. Invalid keys hold 0.
    """
    p = jnp.asarray(p, jnp.float64)
    R = params.region_size
    dim = params.region_dim
    # Divisions and products are pinned to IEEE-as-written (params.fdiv / no_fma), as OHM computes them.
    r = jnp.floor(fdiv(p, R) + 0.5)
    region_min = no_fma(r * R) - 0.5 * R
    c = p - region_min
    c = jnp.where((c >= -_EPS) & (c < 0.0), 0.0, c)
    c = jnp.where((c >= R) & (c - _EPS < R), c - _EPS, c)
    q = jnp.floor(fdiv(c, params.resolution))
    ok = jnp.isfinite(p) & (q >= 0) & (q < dim) & (jnp.abs(r) <= _REGION_MAX)
    valid = jnp.all(ok, axis=-1)
    g = jnp.where(ok, r * dim - dim // 2 + q, 0.0).astype(jnp.int32)
    return jnp.where(valid[..., None], g, 0), valid


def point_to_key_np(p, params: MapParams):
    """numpy twin of `point_to_key`: p [..., 3] float64 -> (key [..., 3] int32, valid [...] bool)."""
    p = np.asarray(p, np.float64)
    R = params.region_size
    dim = params.region_dim
    with np.errstate(invalid="ignore"):
        r = np.floor(p / R + 0.5)
        region_min = r * R - 0.5 * R
        c = p - region_min
        c = np.where((c >= -_EPS) & (c < 0.0), 0.0, c)
        c = np.where((c >= R) & (c - _EPS < R), c - _EPS, c)
        q = np.floor(c / params.resolution)
        ok = np.isfinite(p) & (q >= 0) & (q < dim) & (np.abs(r) <= _REGION_MAX)
    valid = np.all(ok, axis=-1)
    g = np.where(ok, r * dim - dim // 2 + q, 0.0).astype(np.int32)
    return np.where(valid[..., None], g, 0).astype(np.int32), valid


def _region_local(key, dim, xp):
    k = key.astype(xp.int64) + dim // 2
    if dim & (dim - 1) == 0:     # a power of two (the default 32): an arithmetic shift is the floor division,
        shift = dim.bit_length() - 1   # and vectorises where a 64-bit division does not
        return k >> shift, k & (dim - 1)
    r = xp.floor_divide(k, dim)
    return r, k - r * dim


def voxel_centre(key, params: MapParams):
    """OHM `voxelCentre` (same operation order: region coord through float32, then double).

    key: [..., 3] int32 global index -> [..., 3] float64, m.
    """
    key = jnp.asarray(key)
    r, q = _region_local(key, params.region_dim, jnp)
    R = params.region_size
    # Integer-derived products: the contraction barrier needs a data-dependent predicate (see params.no_fma).
    never = key == np.iinfo(np.int32).min
    c = no_fma(r.astype(jnp.float32).astype(jnp.float64) * R, never) - 0.5 * R
    c = c + no_fma(q.astype(jnp.float64) * params.resolution, never)
    return c + 0.5 * params.resolution


def voxel_centre_np(key, params: MapParams):
    """numpy twin of `voxel_centre`: key [..., 3] int -> [..., 3] float64, m."""
    key = np.asarray(key)
    r, q = _region_local(key, params.region_dim, np)
    R = params.region_size
    c = r.astype(np.float32).astype(np.float64) * R - 0.5 * R
    c = c + q.astype(np.float64) * params.resolution
    return c + 0.5 * params.resolution
