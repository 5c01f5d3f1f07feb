"""`ftjax features MAP --out CLOUD_CSV [--set KEY] [--min-count 3] [--adj]`: a saved map -> a feature-cloud CSV.

Output columns (by design):
* without --set: x, y, z and every feature of the released ForestTrav schema in its column order (28 columns;
  `ftjax.features.FEATURE_COLUMNS` reordered by `RELEASED_COLUMNS`). A map has no labels, so label, label_prob
  and label_obs are not written; `read_scene_csv(path, require_labels=False)` reads the file back.
  RGB (red, green, blue, colour_count) is 0: the map has no colour.
* with --set KEY: x, y, z and exactly that feature set's columns in model-input order (e.g. `ohm_mr`, 13).
* --adj appends the 26-neighbour means `adj_*` (ForestTrav's ADJ26 export) after the other columns.
Non-finite values are written as 0 (ForestTrav's exporter) unless --keep-nonfinite.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ftjax.errors import InputError


def register(subparsers) -> None:
    p = subparsers.add_parser("features", help="extract a ForestTrav feature cloud (CSV) from a saved map",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", metavar="MAP", help="map file written by ftjax.mapping.save_map")
    p.add_argument("--out", required=True, metavar="CLOUD_CSV", help="output CSV path")
    p.add_argument("--set", dest="feature_set", default=None, metavar="KEY",
                   help="write only x,y,z + this feature set's columns (e.g. ohm_mr, ftm, ndt, occ)")
    p.add_argument("--min-count", type=int, default=3, help="export voxels with mean count >= this (default 3)")
    p.add_argument("--adj", action="store_true", help="append the 26-neighbour means adj_*")
    p.add_argument("--eigen", default="dataset", choices=["dataset", "normalised", "cpp", "python"],
                   help="eigen-feature definition (default: as in the released datasets)")
    p.add_argument("--bounds", type=float, nargs=6, default=None,
                   metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="keep voxels whose mean position lies in this box (m)")
    p.add_argument("--keep-nonfinite", action="store_true", help="write nan/inf instead of 0")
    p.set_defaults(func=run)


def export_features(source, out, *, feature_set_key=None, min_count=3, adjacency=False, eigen="dataset",
                    bounds=None, keep_nonfinite=False) -> tuple[Path, int]:
    """Extract features of a map / voxel table and write the CSV. Returns (path, number of voxels)."""
    from ftjax.features import extract_features, feature_set
    from ftjax.io.foresttrav_csv import write_cloud_csv

    names = None
    if feature_set_key is not None:
        try:
            names = list(feature_set(feature_set_key))
        except KeyError as e:
            raise InputError(f"--set {feature_set_key}: {e.args[0]}") from None
    if min_count < 0:
        raise InputError(f"--min-count {min_count}: must be >= 0")
    cloud = extract_features(source, min_count=min_count, eigen=eigen, adjacency=adjacency, bounds=bounds,
                             nonfinite="keep" if keep_nonfinite else "zero")
    if names is not None and adjacency:
        names += [n for n in cloud.names if n.startswith("adj_")]
    path = write_cloud_csv(out, cloud, names=names, nonfinite="keep" if keep_nonfinite else "zero")
    return path, len(cloud)


def run(args) -> int:
    map_path = Path(args.map)
    if not map_path.exists():
        raise InputError(f"{map_path}: no such map file; write one with `ftjax map` or ftjax.mapping.save_map")
    try:
        from ftjax.mapping import load_map
    except ImportError:
        from ftjax.mapping.export import load_map

    t0 = time.perf_counter()
    m = load_map(map_path)
    path, n = export_features(m, args.out, feature_set_key=args.feature_set, min_count=args.min_count,
                              adjacency=args.adj, eigen=args.eigen, bounds=args.bounds,
                              keep_nonfinite=args.keep_nonfinite)
    print(f"wrote {n} voxels to {path} in {time.perf_counter() - t0:.2f} s")
    return 0
