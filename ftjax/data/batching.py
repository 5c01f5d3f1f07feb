"""Batches of cubes padded to capacity buckets: [B, C] arrays with masks, never truncated.

C is the smallest bucket that holds the largest cube of the batch (`DEFAULT_CAPACITIES`; a 32-voxel reference
cube spans at most 33 indices per axis, 35,937 voxels, which the last bucket holds). A cloud larger than every
bucket (a whole test scene, say) gets the next power of two, so nothing is ever dropped; the number of distinct
C values stays small either way. B is always `batch_size`: a last partial batch is padded with empty cubes
(`cube_valid` False), so the train step compiles once per C.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from ftjax.errors import InputError

#: voxel-capacity buckets for one cube
DEFAULT_CAPACITIES = (1024, 2048, 4096, 8192, 16384, 36864)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CubeBatch:
    """A padded batch of cubes (host numpy or device arrays).

    coords:     [B, C, 3] int32 voxel keys (absolute); padding rows are 0.
    features:   [B, C, F] float32.
    labels:     [B, C] int32, 1 TR / 0 NTE / -1 unlabelled or padding.
    label_obs:  [B, C] int8, 1 = LfE-touched.
    mask:       [B, C] bool, valid voxel rows.
    center2:    [B, 3] int32, doubled rotation centre for augmentation (see `augment.cube_center2`).
    cube_index: [B] int64, index of the cube in the list it came from; -1 for padding cubes.
    cube_valid: [B] bool.
    """

    coords: jax.Array
    features: jax.Array
    labels: jax.Array
    label_obs: jax.Array
    mask: jax.Array
    center2: jax.Array
    cube_index: jax.Array
    cube_valid: jax.Array

    @property
    def capacity(self) -> int:
        return self.coords.shape[1]


def capacity_for(n: int, capacities=DEFAULT_CAPACITIES) -> int:
    """Smallest bucket >= n; beyond the last bucket, the next power of two (never truncate)."""
    for c in capacities:
        if n <= c:
            return int(c)
    return int(1 << int(np.ceil(np.log2(n))))


@dataclass(frozen=True)
class CubeData:
    """One cube's voxels on the host: coords [n, 3] int32, features [n, F] float32, labels [n] int, label_obs [n]
    int, center2 [3] int32 (doubled rotation centre; None: centre of the occupied box)."""

    coords: np.ndarray
    features: np.ndarray
    labels: np.ndarray
    label_obs: np.ndarray
    center2: np.ndarray | None = None


def cube_data(keys, features, labels, label_obs, indices) -> CubeData:
    """Gather one cube's rows (indices [n]) from a scene's arrays (keys [N, 3], features [N, F], labels [N],
    label_obs [N])."""
    idx = np.asarray(indices)
    return CubeData(np.asarray(keys)[idx].astype(np.int32), np.asarray(features)[idx].astype(np.float32),
                    np.asarray(labels)[idx].astype(np.int32), np.asarray(label_obs)[idx].astype(np.int8))


def _center2(c: CubeData) -> np.ndarray:
    if c.center2 is not None:
        q = np.asarray(c.center2, np.int32).copy()
    elif len(c.coords):
        q = (c.coords.min(axis=0) + c.coords.max(axis=0) + 1).astype(np.int32)
    else:
        q = np.zeros(3, np.int32)
    q[1] += (q[0] - q[1]) % 2
    return q


def pad_batch(cubes: list[CubeData], batch_size: int | None = None, capacities=DEFAULT_CAPACITIES,
              indices=None, n_features: int | None = None) -> CubeBatch:
    """Pad cubes into one CubeBatch ([batch_size, C]); C = capacity_for(largest cube). indices: the cubes'
    positions in their source list (for cube_index), default 0..len-1."""
    b = len(cubes) if batch_size is None else int(batch_size)
    if len(cubes) > b:
        raise InputError(f"batching: {len(cubes)} cubes do not fit a batch of {b}")
    if n_features is None:
        if not cubes:
            raise InputError("batching: an empty batch needs n_features")
        n_features = cubes[0].features.shape[1]
    nmax = max([len(c.coords) for c in cubes] + [1])
    cap = capacity_for(nmax, capacities)
    coords = np.zeros((b, cap, 3), np.int32)
    feats = np.zeros((b, cap, n_features), np.float32)
    labels = np.full((b, cap), -1, np.int32)
    obs = np.zeros((b, cap), np.int8)
    mask = np.zeros((b, cap), bool)
    center2 = np.zeros((b, 3), np.int32)
    cidx = np.full(b, -1, np.int64)
    valid = np.zeros(b, bool)
    idx = range(len(cubes)) if indices is None else indices
    for i, (c, j) in enumerate(zip(cubes, idx)):
        n = len(c.coords)
        if c.features.shape[1] != n_features:
            raise InputError(f"batching: cube {j} has {c.features.shape[1]} features, expected {n_features}")
        coords[i, :n] = c.coords
        feats[i, :n] = c.features
        labels[i, :n] = c.labels
        obs[i, :n] = c.label_obs
        mask[i, :n] = True
        center2[i] = _center2(c)
        cidx[i] = j
        valid[i] = True
    return CubeBatch(coords, feats, labels, obs, mask, center2, cidx, valid)


def iterate_batches(cubes: list[CubeData], batch_size: int, seed: int | None = None, shuffle: bool = True,
                    capacities=DEFAULT_CAPACITIES, drop_last: bool = False):
    """Yield CubeBatches over `cubes` (an epoch). shuffle with `seed` (numpy Generator); the last partial batch is
    kept (padded with empty cubes) unless drop_last, as the reference's loaders keep it."""
    if batch_size < 1:
        raise InputError(f"batching: batch_size must be >= 1, got {batch_size}")
    order = np.arange(len(cubes))
    if shuffle:
        order = np.random.default_rng(seed).permutation(len(cubes))
    nf = cubes[0].features.shape[1] if cubes else None
    for s in range(0, len(order), batch_size):
        sel = order[s:s + batch_size]
        if drop_last and len(sel) < batch_size:
            break
        yield pad_batch([cubes[i] for i in sel], batch_size, capacities, indices=sel, n_features=nf)


def augment_cube_batch(key, batch: CubeBatch, config=None) -> CubeBatch:
    """Augment every cube of a batch independently (`augment.augment_batch`), about each cube's `center2`.
    Padding rows stay masked out; features, labels and label_obs stay in their rows."""
    from ftjax.data.augment import PAPER_AUGMENT, augment_batch

    cfg = PAPER_AUGMENT if config is None else config
    coords, _, _, mask = augment_batch(key, batch.coords, batch.features, batch.labels, batch.mask, cfg,
                                       batch.center2)
    return CubeBatch(coords, batch.features, batch.labels, batch.label_obs, mask, batch.center2,
                     batch.cube_index, batch.cube_valid)
