"""Feature extraction: an NDT-TM voxel map (or its voxel table) -> a `FeatureCloud` in ForestTrav's schema.

Which voxels: every voxel with `mean count >= min_count` (default 3, ForestTrav's FeatureExtractor; its offline
labeller uses 4, OhmVoxelStatistic 0), optionally cropped to an axis-aligned box on the mean positions.
Coordinates are the decoded voxel means (`spec/mapping.md` §3.3), not voxel centres.

Field mapping (`spec/mapping.md` §6.1): raw layer values go out unchanged, so `ohm_mr` columns equal OHM's
layers bit for bit (float32). Covariance columns use the corrected names: xx=S0, xy=S1, yy=S2, xz=S3, yz=S4,
zz=S5. Derived columns are in `ftjax.features.derived`. The map has no colour: `red`, `green`, `blue` and
`colour_count` are 0.

Non-finite values: ForestTrav's exporter writes NaN/inf as 0, and so does `nonfinite="zero"` (default) for every
derived column (e.g. the secondary-range std of a voxel without secondary returns, 0/0). The occupancy log-odds
is kept exact, including +inf for an unobserved voxel (possible only with min_count=0, for voxels touched by
nothing but secondary returns); the CSV writer writes it as 0 like the reference unless asked to keep it, and
the `adj_*` means use the zeroed value, as the C++ exporter did.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ftjax.features import derived
from ftjax.features.adjacency import neighbour_mean
from ftjax.features.cloud import FeatureCloud
from ftjax.features.sets import ADJ_SOURCE_COLUMNS, COV_COLUMNS, FEATURE_COLUMNS

#: voxel-table fields extraction reads (`ftjax.mapping.voxel_table`)
TABLE_FIELDS = ("key", "mean_pos", "occ", "count", "cov", "imean", "icov", "hit", "miss", "trav", "sec_m2",
                "sec_range_q", "sec_count")


def as_voxel_table(source) -> Mapping[str, np.ndarray]:
    """A voxel table (dict of [V, ...] arrays, see TABLE_FIELDS) from a table or a map object."""
    if isinstance(source, Mapping):
        table = source
    else:
        try:  # late import: table users do not need the mapping core
            from ftjax.mapping import voxel_table
        except ImportError:
            from ftjax.mapping.export import voxel_table
        table = voxel_table(source)
    missing = [f for f in TABLE_FIELDS if f not in table]
    if missing:
        raise KeyError(f"voxel table lacks fields {missing}; it has {sorted(table)}")
    return table


def base_features(table: Mapping[str, np.ndarray], eigen: str = "dataset") -> dict[str, np.ndarray]:
    """Every column of FEATURE_COLUMNS for every row of a voxel table, as float64 (log-odds: float32 values).

    table: see TABLE_FIELDS ([V] layers, cov [V, 6]). eigen: `derived.EIGEN_MODES`. No filtering, no zeroing.
    """
    occ = np.asarray(table["occ"], dtype=np.float32)
    cov = np.asarray(table["cov"], dtype=np.float32)
    hit = np.asarray(table["hit"])
    miss = np.asarray(table["miss"])
    p = derived.occupancy_prob(occ)
    rmean, rstd = derived.secondary_range_stats(table["sec_m2"], table["sec_range_q"], table["sec_count"])
    zeros = np.zeros(len(occ))
    cols = {
        "mean_count": np.asarray(table["count"], dtype=np.float64),
        "occupancy_prob": p,
        "intensity_mean": np.asarray(table["imean"], dtype=np.float32).astype(np.float64),
        "intensity_covariance": np.asarray(table["icov"], dtype=np.float32).astype(np.float64),
        "miss_count": miss.astype(np.float64),
        "hit_count": hit.astype(np.float64),
        "permeability": derived.permeability(hit, miss),
        **{name: cov[:, i].astype(np.float64) for name, i in COV_COLUMNS.items()},
        "traversal": np.asarray(table["trav"], dtype=np.float32).astype(np.float64),
        "secondary_sample_count": np.asarray(table["sec_count"], dtype=np.float64),
        "secondary_sample_range_mean": rmean,
        "secondary_sample_range_std_dev": rstd,
        "red": zeros, "green": zeros, "blue": zeros, "colour_count": zeros,
        **derived.eigen_features(cov, mode=eigen),
        "occupancy_log_probability": occ.astype(np.float64),
        "occupancy": derived.occupancy(p),
    }
    return {n: cols[n] for n in FEATURE_COLUMNS}


def extract_features(source, *, min_count: int = 3, eigen: str = "dataset", adjacency: bool = False,
                     bounds=None, nonfinite: str = "zero") -> FeatureCloud:
    """Feature cloud of a map.

    source: a map (anything `ftjax.mapping.voxel_table` accepts) or a voxel table (dict: key [V,3] int32,
      mean_pos [V,3] float64 m, and the layers of TABLE_FIELDS).
    min_count: export voxels whose mean count is >= this (0 exports every touched voxel).
    eigen: eigen-feature definition (`ftjax.features.derived`, default the released datasets' "dataset").
    adjacency: also append `adj_<name>` for every name of ADJ_SOURCE_COLUMNS: the mean over the exported
      26-neighbours (0 if none). Neighbours are looked up among all exported voxels of the map, also outside
      `bounds`.
    bounds: optional [xmin, ymin, zmin, xmax, ymax, zmax] (m) crop on the mean positions, bounds inclusive.
    nonfinite: "zero" (ForestTrav's exporter) or "keep" (NaN/inf left in the derived columns).
    Returns a FeatureCloud with names FEATURE_COLUMNS (+ adj_* columns), rows in voxel-table order.
    """
    if nonfinite not in ("zero", "keep"):
        raise ValueError(f"nonfinite must be 'zero' or 'keep', not {nonfinite!r}")
    table = as_voxel_table(source)
    count = np.asarray(table["count"])
    rows = np.flatnonzero(count >= min_count)
    sub = {f: np.asarray(table[f])[rows] for f in TABLE_FIELDS}
    cols = base_features(sub, eigen=eigen)
    if nonfinite == "zero":
        for n, c in cols.items():
            if n != "occupancy_log_probability":
                cols[n] = np.where(np.isfinite(c), c, 0.0)
    keys = np.asarray(sub["key"], dtype=np.int32)
    if adjacency:
        src = np.stack([cols[n] for n in ADJ_SOURCE_COLUMNS], axis=1)
        src = np.where(np.isfinite(src), src, 0.0)
        adj, _ = neighbour_mean(src, keys)
        cols.update({f"adj_{n}": adj[:, j] for j, n in enumerate(ADJ_SOURCE_COLUMNS)})
    names = tuple(cols)
    feats = np.empty((len(rows), len(names)), dtype=np.float32)
    for j, n in enumerate(names):
        feats[:, j] = cols[n]
    cloud = FeatureCloud(coords=np.asarray(sub["mean_pos"], dtype=np.float64).reshape(-1, 3),
                         keys=keys.reshape(-1, 3), features=feats, names=names)
    if bounds is not None:
        b = np.asarray(bounds, dtype=np.float64).reshape(6)
        inside = np.all((cloud.coords >= b[:3]) & (cloud.coords <= b[3:]), axis=1)
        cloud = cloud.take(inside)
    return cloud
