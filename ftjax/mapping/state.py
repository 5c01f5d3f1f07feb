"""The voxel map value: block-stored layers, the block table and the run statistics.

`VoxelMap` is a frozen dataclass registered as a pytree. Its data are device arrays (the `Layers` of all
allocated blocks, the block table); its metadata are the `MapParams`, the host-side `BlockIndex` (sorted packed
block keys for vectorised lookups) and the `MapStats` of the run so far. Every operation returns a new map;
the integrate driver donates the old layer buffers to the jitted update, so a map that has been integrated
into must not be used again (as with any donated JAX buffer).

Note for jax transforms: the host index is compared by identity, so jitting a function that takes a VoxelMap
recompiles for every new map value; the mapping code jits over `Layers` instead.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .blocks import BlockIndex
from .layers import Layers, empty_layers

log = logging.getLogger("ftjax.mapping")

DEFAULT_BLOCK_CAPACITY = 64


@dataclass(frozen=True)
class MapStats:
    """Counters of everything integrate() did to this map (all totals since new_map).

    rays_in:              rays handed to integrate().
    rays_integrated:      rays that were walked and/or hit (passed the filters).
    rejected_nonfinite:   rays dropped for a NaN/Inf origin or sample.
    rejected_outside:     rays dropped because they miss the clip box, or an end point key is null.
    clipped:              rays shortened by ray_length_max or the clip box (their end voxel is free, no hit).
    secondary:            secondary returns added to the secondary-sample layers.
    batches:              update batches applied (redos not counted).
    block_growths:        times the block capacity grew (each one recompiles the update).
    redos:                batches redone after a sticky error bit (missing block / walk overflow).
    compiles:             new static shape signatures the driver compiled (process-wide jit cache misses).
    """

    rays_in: int = 0
    rays_integrated: int = 0
    rejected_nonfinite: int = 0
    rejected_outside: int = 0
    clipped: int = 0
    secondary: int = 0
    batches: int = 0
    block_growths: int = 0
    redos: int = 0
    compiles: int = 0

    def add(self, **kw) -> "MapStats":
        return dataclasses.replace(self, **{k: getattr(self, k) + int(v) for k, v in kw.items()})

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class VoxelMap:
    """An OHM-style NDT-TM voxel map with unbounded extent.

    layers:       Layers with C = block_capacity * block_dim**3 rows (slot-major, x fastest inside a block).
    block_coords: [B_cap, 3] int32 block coordinate of each slot (rows >= n_blocks unused).
    n_blocks:     [] int32 number of allocated blocks.
    params:       MapParams (static).
    index:        BlockIndex, the host mirror of the block table (static; identity-compared).
    stats:        MapStats (static).
    last_exit:    [] float64, OHM's traversal quirk state carried between rays by the `exact` ordering (§4.3).
    """

    layers: Layers
    block_coords: jax.Array
    n_blocks: jax.Array
    params: object = field(metadata=dict(static=True))
    index: BlockIndex = field(metadata=dict(static=True))
    stats: MapStats = field(default_factory=MapStats, metadata=dict(static=True))
    last_exit: jax.Array = field(default_factory=lambda: jnp.asarray(0.0, jnp.float64))

    @property
    def block_dim(self) -> int:
        return int(self.params.block_dim)

    @property
    def block_voxels(self) -> int:
        return self.block_dim ** 3

    @property
    def block_capacity(self) -> int:
        return self.index.capacity

    @property
    def num_blocks(self) -> int:
        return self.index.n_blocks

    def replace(self, **kw) -> "VoxelMap":
        return dataclasses.replace(self, **kw)


def new_map(params=None, block_capacity: int = DEFAULT_BLOCK_CAPACITY) -> VoxelMap:
    """An empty map. block_capacity: initial number of block slots (grows by doubling when exceeded)."""
    from .params import MapParams

    params = MapParams() if params is None else params
    bd = int(params.block_dim)
    if bd <= 0 or bd & (bd - 1):
        raise ValueError(f"MapParams.block_dim must be a power of two, got {bd}")
    cap = max(1, int(block_capacity))
    index = BlockIndex.empty(cap)
    return VoxelMap(empty_layers(cap * bd ** 3), jnp.asarray(index.coords), jnp.asarray(0, jnp.int32),
                    params, index)


def with_index(m: VoxelMap, index: BlockIndex, layers: Layers | None = None, stats: MapStats | None = None
               ) -> VoxelMap:
    """A map value with a new block table (and optionally new layers / stats)."""
    return m.replace(layers=m.layers if layers is None else layers, block_coords=jnp.asarray(index.coords),
                     n_blocks=jnp.asarray(index.n_blocks, jnp.int32), index=index,
                     stats=m.stats if stats is None else stats)


def grow_capacity(m: VoxelMap, capacity: int) -> VoxelMap:
    """Copy into `capacity` block slots (new voxels cleared). Eager; logged and counted in stats."""
    from .layers import grow_layers

    if capacity <= m.block_capacity:
        return m
    log.info("growing block capacity %d -> %d blocks (%.1f MiB of layers)", m.block_capacity, capacity,
             capacity * m.block_voxels * _bytes_per_voxel() / 2 ** 20)
    layers = grow_layers(m.layers, capacity * m.block_voxels)
    return with_index(m, m.index.with_capacity(capacity), layers, m.stats.add(block_growths=1))


def _bytes_per_voxel() -> int:
    from .layers import LAYER_SPEC

    return sum(np.dtype(d).itemsize * int(np.prod(s, dtype=np.int64)) for d, s, _ in LAYER_SPEC.values())


def map_nbytes(m: VoxelMap) -> int:
    """Bytes of device layer storage (∝ allocated blocks, i.e. the observed volume)."""
    return m.block_capacity * m.block_voxels * _bytes_per_voxel()
