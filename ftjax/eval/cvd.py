"""Column vegetation density (CVD), the paper's scene-density proxy (`spec/learning.md` §6.3, paper §IV).

For every x-y column of voxels that holds at least one voxel, the ground is its lowest voxel; the column's
density is the number of voxels present among the ground voxel and the voxels above it up to `height`
(`n = round(height / voxel_size)` voxels including the ground; 10 at 0.1 m and 1 m) divided by n. So it lies in
[1/n, 1]. The scene CVD is the mean over columns; `voxel_cvd` gives each voxel its column's density (the paper
associates every voxel, also those above 1 m, with its column's value).

ForestTrav's script (`scripts/data_set_quantification.py`) counts the ground voxel twice, giving (1 + count)/n
with a maximum of 1.1; `reference_double_count=True` reproduces that. ftjax follows the paper by default. The
script also walks only a grid of int(extent / 0.1) columns starting at the scene minimum, which can miss the
last row/column of the bounds; ftjax uses every occupied column.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ColumnDensity:
    """Per-column result. columns: [C, 2] int64 (ix, iy) voxel indices; ground: [C] int64 iz of the lowest
    voxel; count: [C] int64 voxels within the window; density: [C] float64; voxel_column: [V] int64 column row
    of every input voxel (-1 for voxels excluded by the mask)."""

    columns: np.ndarray
    ground: np.ndarray
    count: np.ndarray
    density: np.ndarray
    voxel_column: np.ndarray


def _as_keys(keys=None, coords=None, voxel_size=0.1):
    if (keys is None) == (coords is None):
        raise ValueError("give exactly one of keys ([V,3] voxel indices) or coords ([V,3] m)")
    if keys is None:
        keys = np.floor_divide(np.asarray(coords, dtype=np.float64), voxel_size)
    return np.asarray(keys).astype(np.int64).reshape(-1, 3)


def column_density(keys=None, *, coords=None, voxel_size: float = 0.1, height: float = 1.0, mask=None,
                   reference_double_count: bool = False) -> ColumnDensity:
    """CVD per column.

    keys: [V, 3] int voxel indices, or coords: [V, 3] float64 m (quantised as floor(p / voxel_size)).
    height: window above and including the ground voxel, m. mask: optional [V] bool, the voxels that count as
    measured (default all); unmasked voxels are ignored entirely, also for the ground. Duplicate voxels count once.
    """
    k = _as_keys(keys, coords, voxel_size)
    v = len(k)
    n = int(round(height / voxel_size))
    if n < 1:
        raise ValueError(f"height {height} m is less than one voxel of {voxel_size} m")
    sel = np.ones(v, bool) if mask is None else np.asarray(mask, bool).reshape(v)
    voxel_column = np.full(v, -1, dtype=np.int64)
    ks = k[sel]
    if len(ks) == 0:
        e = np.zeros(0, np.int64)
        return ColumnDensity(np.zeros((0, 2), np.int64), e, e, np.zeros(0), voxel_column)
    uk, inv = np.unique(ks, axis=0, return_inverse=True)  # sorted by (ix, iy, iz)
    inv = inv.reshape(-1)
    col_keys, col_of = np.unique(uk[:, :2], axis=0, return_inverse=True)
    col_of = col_of.reshape(-1)
    ground = np.full(len(col_keys), np.iinfo(np.int64).max)
    np.minimum.at(ground, col_of, uk[:, 2])
    inside = (uk[:, 2] - ground[col_of]) < n
    count = np.bincount(col_of[inside], minlength=len(col_keys)).astype(np.int64)
    density = (count + (1 if reference_double_count else 0)) / float(n)
    voxel_column[np.flatnonzero(sel)] = col_of[inv]
    return ColumnDensity(col_keys, ground, count, density, voxel_column)


def voxel_cvd(keys=None, **kw) -> np.ndarray:
    """[V] float64: the CVD of each voxel's column (NaN for voxels excluded by `mask`). Arguments as
    `column_density`."""
    cd = column_density(keys, **kw)
    out = np.full(len(cd.voxel_column), np.nan)
    ok = cd.voxel_column >= 0
    out[ok] = cd.density[cd.voxel_column[ok]]
    return out


def scene_cvd(keys=None, **kw) -> float:
    """The scene's CVD: mean column density (NaN for an empty scene). Arguments as `column_density`."""
    d = column_density(keys, **kw).density
    return float(d.mean()) if len(d) else float("nan")
