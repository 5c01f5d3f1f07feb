"""26-neighbourhood lookups and means by voxel key (sort + searchsorted; no hashing, no Python loop over voxels).

ForestTrav's `adj_*` features (`FeatureExtractor::appendFeatureByNeighboorhood`, ADJ26 mode) are, per exported
voxel, the mean over the *exported* voxels among its 26 neighbours of every non-xyz/label feature, or 0 when it
has none. "Exported" means passing the same mean-count threshold, because the C++ code re-runs its per-voxel
extraction (which rejects low counts) on each neighbour.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_BITS = 21
_OFF = 1 << (_BITS - 1)
_KEY_MIN, _KEY_MAX = -_OFF + 1, _OFF - 2  # one voxel of margin so a neighbour step never carries

#: The 26 neighbour offsets, x fastest then y then z (TorchSparse/ForestTrav kernel order, centre removed).
NEIGHBOUR_OFFSETS = np.array([(dx, dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                              if (dx, dy, dz) != (0, 0, 0)], dtype=np.int64)
_OFFSET_INDEX = {tuple(int(a) for a in o): j for j, o in enumerate(NEIGHBOUR_OFFSETS)}


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """[V, 3] int voxel indices -> [V] int64 codes, ordered like (x, y, z) lexicographically.

    Covers |index| < 2^20 (±104 km at 0.1 m, OHM's int16 region range); raises ValueError outside it.
    """
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    if k.size and (k.min() < _KEY_MIN or k.max() > _KEY_MAX):
        raise ValueError(f"voxel indices must lie in [{_KEY_MIN}, {_KEY_MAX}]; got [{k.min()}, {k.max()}]")
    k = k + _OFF
    return (k[:, 0] << (2 * _BITS)) | (k[:, 1] << _BITS) | k[:, 2]


def _sorted_neighbours(keys: np.ndarray):
    """(order, nbr): `order` sorts the rows by packed key; nbr [V, 26] holds, for sorted row i, the *sorted*
    row of each neighbour (NEIGHBOUR_OFFSETS order) or -1."""
    codes = pack_keys(keys)
    order = np.argsort(codes, kind="stable")
    sc = codes[order]
    n = len(sc)
    if n > 1 and np.any(sc[1:] == sc[:-1]):
        raise ValueError("voxel keys are not unique")
    nbr = np.full((n, len(NEIGHBOUR_OFFSETS)), -1, dtype=np.int64)
    if n == 0:
        return order, nbr
    # Codes of one (x, y) column are consecutive in z, so for each of the 9 (dx, dy) offsets one searchsorted
    # (for dz = -1) finds the run that holds dz = -1, 0, +1: 9 searches instead of 26.
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            base = sc + ((dx << (2 * _BITS)) + (dy << _BITS))
            pos = np.searchsorted(sc, base - 1)  # sorted queries keep this cache-friendly
            for dz in (-1, 0, 1):
                p = np.minimum(pos, n - 1)
                hit = sc[p] == base + dz
                if (dx, dy, dz) != (0, 0, 0):
                    nbr[:, _OFFSET_INDEX[(dx, dy, dz)]] = np.where(hit, p, -1)
                pos = pos + hit
    return order, nbr


def neighbour_index(keys: np.ndarray) -> np.ndarray:
    """[V, 3] unique voxel keys -> [V, 26] int64 row of each neighbour (NEIGHBOUR_OFFSETS order), -1 if absent."""
    order, nbr = _sorted_neighbours(keys)
    out = np.full_like(nbr, -1)
    out[order] = np.where(nbr >= 0, order[np.maximum(nbr, 0)], -1)
    return out


@jax.jit
def _neighbour_mean(features, nbr):
    # One gather-accumulate per offset: XLA fuses each into the running sum, so no [V, 26, F] temporary.
    acc = jnp.zeros((nbr.shape[0], features.shape[1]), features.dtype)
    for j in range(nbr.shape[1]):
        idx = nbr[:, j]
        acc = acc + jnp.where((idx >= 0)[:, None], features[jnp.maximum(idx, 0)], 0.0)
    n = (nbr >= 0).sum(axis=1)
    return jnp.where(n[:, None] > 0, acc / jnp.maximum(n, 1)[:, None], 0.0), n


def _bucket(n: int) -> int:
    # a few capacity buckets so that repeated extractions of similar maps reuse one compilation
    return max(256, 1 << int(np.ceil(np.log2(max(n, 1)))))


def neighbour_mean(features: np.ndarray, keys: np.ndarray, chunk: int = 1 << 18):
    """Mean of each feature over the existing 26-neighbours.

    features: [V, F] (float32/float64; averaged in float64 like the C++ exporter); keys: [V, 3] unique voxel
    indices. Returns (mean [V, F] float64, 0 where a voxel has no neighbour; count [V] int neighbours found).
    """
    feats = np.asarray(features, dtype=np.float64)
    v, f = feats.shape
    mean = np.zeros((v, f))
    count = np.zeros(v, dtype=np.int64)
    if v == 0:
        return mean, count
    # Work in key-sorted order: neighbours are then close in memory, which makes the gathers cache-friendly.
    order, nbr = _sorted_neighbours(keys)
    # Padded fixed-size chunks under jit: bounded temporaries, and few shapes, so few compilations.
    cap = _bucket(min(v, chunk))
    fpad = np.zeros((_bucket(v + 1), f))  # rows >= v are never addressed (padding rows carry -1)
    fpad[:v] = feats[order]
    fpad = jnp.asarray(fpad)
    for s in range(0, v, cap):
        e = min(s + cap, v)
        blk = np.full((cap, nbr.shape[1]), -1, dtype=np.int64)
        blk[: e - s] = nbr[s:e]
        m, n = _neighbour_mean(fpad, jnp.asarray(blk))
        mean[order[s:e]] = np.asarray(m)[: e - s]
        count[order[s:e]] = np.asarray(n)[: e - s]
    return mean, count
