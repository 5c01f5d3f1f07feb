"""How far the fast `batched` ordering is from OHM's sequential `exact` one: prints one JSON object.

For each data set, both orderings integrate the same rays; per layer it reports the share of voxels whose
value is bit-identical (over the union of the two voxel sets) and the largest relative difference
|a - b| / max(|a|, |b|) over the voxels both have (the mean is compared as decoded positions, in metres).

    python scripts/compare_orderings.py                   # golden rays (parameter set A) + 20k synthetic rays
    python scripts/compare_orderings.py --synthetic-rays 50000 --batch-size 2048
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO.parent / "shared" / "data" / "ohm_golden" / "rays.txt"


def compare_tables(a: dict, b: dict) -> dict:
    from ftjax.mapping import LAYER_SPEC
    from ftjax.mapping.blocks import pack_block_coords

    ka, kb = pack_block_coords(a["key"]), pack_block_coords(b["key"])
    common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    union = len(np.union1d(ka, kb))
    out = {"voxels_exact": int(len(ka)), "voxels_batched": int(len(kb)), "voxels_common": int(len(common))}
    layers = {}

    def one(x, y):
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        same = (x == y) | (np.isnan(x) & np.isnan(y))
        with np.errstate(invalid="ignore", divide="ignore"):
            den = np.maximum(np.abs(x), np.abs(y))
            rel = np.where(same, 0.0, np.abs(x - y) / np.where(den > 0, den, 1.0))
        rel = np.where(np.isnan(rel), np.inf, rel)
        ad = np.where(same, 0.0, np.abs(x - y))
        return {"identical_share": float(same.sum() / max(union, 1)),
                "max_rel_diff": float(rel.max()) if len(rel) else 0.0,
                "max_abs_diff": float(np.nan_to_num(ad, nan=np.inf).max()) if len(ad) else 0.0}

    for name in LAYER_SPEC:
        if name == "cov":
            for j in range(6):
                layers[f"cov{j}"] = one(a["cov"][ia, j], b["cov"][ib, j])
        elif name == "mean_coord":
            d = one(a[name][ia], b[name][ib])
            d["max_abs_diff_mean_pos_m"] = float(np.abs(a["mean_pos"][ia] - b["mean_pos"][ib]).max()) \
                if len(ia) else 0.0
            del d["max_rel_diff"], d["max_abs_diff"]
            layers[name] = d
        else:
            layers[name] = one(a[name][ia], b[name][ib])
    out["layers"] = layers
    return out


def run_pair(rays, params, batch_size):
    import jax

    from ftjax.mapping import integrate, new_map, voxel_table

    res = {}
    tabs = {}
    for ordering in ("exact", "batched"):
        t0 = time.perf_counter()
        m = integrate(new_map(params), rays, ordering, batch_size=batch_size)
        jax.block_until_ready(m.layers.occ)
        res[f"{ordering}_seconds_incl_compile"] = time.perf_counter() - t0
        tabs[ordering] = voxel_table(m)
    res.update(compare_tables(tabs["exact"], tabs["batched"]))
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synthetic-rays", type=int, default=20_000)
    ap.add_argument("--batch-size", type=int, default=None, help="batched ordering batch (default 4096)")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO / "scripts"))
    import ftjax  # noqa: F401
    from bench_mapping import forest_rays

    from ftjax.mapping import MapParams, RayBatch

    out = {"batch_size": a.batch_size or 4096, "load_average": os.getloadavg(), "datasets": {}}
    if GOLDEN.exists():
        d = np.loadtxt(GOLDEN)
        rays = RayBatch(d[:, :3], d[:, 3:6], d[:, 6], d[:, 7].astype(np.uint8))
        pa = MapParams(ray_length_max=5.0, exclude_origin=True)
        out["datasets"]["golden_set_A"] = dict(rays=len(rays), **run_pair(rays, pa, a.batch_size))
    else:
        out["datasets"]["golden_set_A"] = f"skipped: {GOLDEN} is absent"
    if a.synthetic_rays > 0:
        rays = forest_rays(a.synthetic_rays, seed=1)
        out["datasets"]["synthetic_forest"] = dict(rays=len(rays), params="MapParams() defaults (NDT-TM)",
                                                   **run_pair(rays, MapParams(), a.batch_size))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
