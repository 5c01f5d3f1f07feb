"""Per-voxel map layers (OHM semantics, `spec/mapping.md` §1.3) as a struct-of-arrays pytree.

Every array has a leading voxel axis of length C (capacity): the voxels of all allocated storage blocks, block
after block (`slot * block_dim**3 + local index`, x fastest). Unsigned OHM fields are stored as uint32; the
uint16 secondary-sample fields keep their uint16 wrap/truncation semantics in the update rules.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

#: name -> (dtype, trailing shape, cleared value). The order is the export order.
LAYER_SPEC = {
    "occ": (np.float32, (), np.inf),        # occupancy log-odds; +inf = unobserved
    "mean_coord": (np.uint32, (), 0),       # packed 10/10/10-bit sub-voxel mean | bit 31
    "count": (np.uint32, (), 0),            # samples in the voxel mean
    "cov": (np.float32, (6,), 0.0),         # NDT square-root factor S0..S5 (L00, L10, L11, L20, L21, L22)
    "imean": (np.float32, (), 0.0),         # intensity mean
    "icov": (np.float32, (), 0.0),          # OHM intensity "covariance" statistic (not a variance)
    "hit": (np.uint32, (), 0),              # NDT-TM hit count
    "miss": (np.uint32, (), 0),             # NDT-TM miss count
    "trav": (np.float32, (), 0.0),          # traversal: metres of ray inside the voxel
    "sec_m2": (np.float32, (), 0.0),        # secondary-return range Welford M2
    "sec_range_q": (np.uint32, (), 0),      # secondary-return range mean, mm (uint16 semantics)
    "sec_count": (np.uint32, (), 0),        # secondary-return count (uint16 semantics, wraps)
}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Layers:
    """occ/mean_coord/count/imean/icov/hit/miss/trav/sec_*: [C]; cov: [C, 6]. Dtypes as in LAYER_SPEC."""

    occ: jax.Array
    mean_coord: jax.Array
    count: jax.Array
    cov: jax.Array
    imean: jax.Array
    icov: jax.Array
    hit: jax.Array
    miss: jax.Array
    trav: jax.Array
    sec_m2: jax.Array
    sec_range_q: jax.Array
    sec_count: jax.Array

    @property
    def capacity(self) -> int:
        return self.occ.shape[0]

    def replace(self, **kw) -> "Layers":
        return dataclasses.replace(self, **kw)


def empty_layers(capacity: int, xp=jnp) -> Layers:
    """Cleared layers for `capacity` voxels (xp = jnp for device arrays, np for host arrays)."""
    return Layers(**{name: xp.full((capacity,) + shape, fill, dtype=dtype)
                     for name, (dtype, shape, fill) in LAYER_SPEC.items()})


def grow_layers(layers: Layers, capacity: int) -> Layers:
    """Copy into a larger capacity; the new voxels are cleared. Host-side, eager."""
    if capacity < layers.capacity:
        raise ValueError(f"cannot shrink layers from {layers.capacity} to {capacity}")
    out = {}
    for name, (dtype, shape, fill) in LAYER_SPEC.items():
        old = getattr(layers, name)
        pad = jnp.full((capacity - layers.capacity,) + shape, fill, dtype=dtype)
        out[name] = jnp.concatenate([old, pad], axis=0)
    return Layers(**out)
