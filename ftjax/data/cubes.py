"""Training cubes ("patches", `spec/learning.md` §3.3): a scene cut into 3.2 m (32-voxel) cubes.

Two rules:

* `reference_cubes`: the reference `generate_evenly_spaced_patches`. The grid origin is the scene's minimum
  corner (of the voxel mean positions, not aligned to the voxel grid); cube corners are `np.arange(min, max,
  edge)` per axis (x outer, then y, then z: the reference order); a voxel belongs to the cube whose
  `lo <= xyz < lo + edge` by its mean position; a cube is kept when it holds **more than** `min_count` voxels.
  Because the origin is not on the voxel grid, a cube covers 32 or 33 voxel indices per axis.
* `aligned_cubes`: cubes of `nvoxel` voxel indices on the voxel grid itself (`floor((key - origin) / nvoxel)`),
  origin at the global voxel index 0 by default, so that each cube spans exactly 32 indices and every cube
  corner is a multiple of 32 (and of the U-Net's coarsest stride 16).

Voxels in rejected cubes are dropped from training, as in the reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ftjax.errors import InputError

#: the paper's values: 32 voxels of 0.1 m, keep cubes with more than 150 voxels
CUBE_EDGE_M = 3.2
CUBE_NVOXEL = 32
MIN_CUBE_COUNT = 150


@dataclass(frozen=True)
class Cube:
    """One cube of one scene.

    scene:   int, the scene id it was cut from.
    lo, hi:  [3] float64, m, its bounds (lo <= xyz < hi); for aligned cubes the voxel-face bounds.
    indices: [n] int64, rows of the scene's voxel arrays inside it, ascending.
    """

    scene: int
    lo: np.ndarray
    hi: np.ndarray
    indices: np.ndarray

    @property
    def count(self) -> int:
        return len(self.indices)


def _check_coords(coords, name="coords") -> np.ndarray:
    c = np.asarray(coords, np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InputError(f"cubes: {name} must have shape [N, 3], got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise InputError(f"cubes: {name} contains NaN/inf")
    return c


def reference_cubes(coords: np.ndarray, scene: int = 0, edge: float = CUBE_EDGE_M,
                    min_count: int = MIN_CUBE_COUNT) -> list[Cube]:
    """Cubes by the reference rule.

    coords: [N, 3] float64, m, voxel mean positions of one scene. Returns the kept cubes (count > min_count) in
    the reference order. Each voxel is in at most one cube (the reference tests every cube independently, so a
    voxel within float rounding of a shared face could in principle be in two there; here it goes to the cube
    with the larger corner).
    """
    c = _check_coords(coords)
    if len(c) == 0:
        return []
    cmin, cmax = c.min(axis=0), c.max(axis=0)
    los = [np.arange(cmin[a], cmax[a], edge) for a in range(3)]
    if any(len(lo) == 0 for lo in los):  # a flat scene: np.arange(min, min) is empty, as in the reference
        return []
    cell = np.empty((len(c), 3), np.int64)
    inside = np.ones(len(c), bool)
    for a in range(3):
        i = np.searchsorted(los[a], c[:, a], side="right") - 1  # the largest lo <= x
        ok = (i >= 0)
        ic = np.clip(i, 0, len(los[a]) - 1)
        ok &= c[:, a] < los[a][ic] + float(edge)  # the reference's bound is lo + edge, computed the same way
        cell[:, a] = ic
        inside &= ok
    shape = tuple(len(lo) for lo in los)
    flat = np.ravel_multi_index(cell.T, shape)  # x slowest, z fastest: the reference's loop order
    flat = np.where(inside, flat, -1)
    order = np.argsort(flat, kind="stable")
    sorted_flat = flat[order]
    uniq, start, counts = np.unique(sorted_flat, return_index=True, return_counts=True)
    cubes = []
    for u, s, n in zip(uniq, start, counts):
        if u < 0 or n <= min_count:
            continue
        ix = np.unravel_index(u, shape)
        lo = np.array([los[a][ix[a]] for a in range(3)])
        cubes.append(Cube(int(scene), lo, lo + float(edge), np.sort(order[s:s + n]).astype(np.int64)))
    return cubes


def aligned_cubes(keys: np.ndarray, scene: int = 0, resolution: float = 0.1, nvoxel: int = CUBE_NVOXEL,
                  min_count: int = MIN_CUBE_COUNT, origin=(0, 0, 0)) -> list[Cube]:
    """Voxel-aligned cubes: cube index `floor((key - origin) / nvoxel)` per axis.

    keys: [N, 3] int voxel keys (unique per voxel) of one scene. origin: [3] int voxel index of a cube corner
    (default the global index 0; pass the scene's minimum key for a grid anchored at the scene). Returns the
    kept cubes (count > min_count), ordered by cube index (x slowest, z fastest).
    """
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3:
        raise InputError(f"cubes: keys must have shape [N, 3], got {k.shape}")
    if len(k) == 0:
        return []
    k = k.astype(np.int64) - np.asarray(origin, np.int64)
    cell = np.floor_divide(k, nvoxel)
    uniq, inv, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cubes = []
    for j, (cc, s, n) in enumerate(zip(uniq, starts, counts)):
        if n <= min_count:
            continue
        lo_key = cc * nvoxel + np.asarray(origin, np.int64)
        cubes.append(Cube(int(scene), lo_key * resolution, (lo_key + nvoxel) * resolution,
                          np.sort(order[s:s + n]).astype(np.int64)))
    return cubes


def pool_cubes(scenes: dict, rule: str = "reference", **kw) -> list[Cube]:
    """Cut every scene and pool the cubes into one list (scene by scene, in the order of `scenes`).

    scenes: {scene_id: coords [N, 3] float64 m} for rule "reference", or {scene_id: keys [N, 3] int} for rule
    "aligned". kw go to the rule's function.
    """
    out = []
    for sid, arr in scenes.items():
        if rule == "reference":
            out += reference_cubes(arr, scene=sid, **kw)
        elif rule == "aligned":
            out += aligned_cubes(arr, scene=sid, **kw)
        else:
            raise InputError(f"cubes: unknown rule {rule!r}; use 'reference' or 'aligned'")
    return out
