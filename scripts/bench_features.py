"""Benchmark feature extraction and dataset writing; prints one JSON object (measures, never asserts).

The default input is a *synthetic* voxel table (random layer values on a dense random set of voxel keys, as
dense as a real forest map's surface), because features/s depends only on the voxel count, not on the values.
`--map PATH` benchmarks a map saved by ftjax.mapping.save_map instead.

    python scripts/bench_features.py [--voxels 1048576] [--map PATH] [--repeat 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np

import ftjax  # noqa: F401
from ftjax.features import extract_features
from ftjax.io.foresttrav_csv import write_cloud_csv


def synthetic_table(v: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    side = int(np.ceil((v * 1.25) ** (1 / 3)))
    codes = rng.choice(side ** 3, size=v, replace=False)
    keys = np.stack([codes % side, (codes // side) % side, codes // (side * side)], 1).astype(np.int32) - side // 2
    cov = rng.normal(0, 0.02, (v, 6)).astype(np.float32)
    cov[:, [0, 2, 5]] = np.abs(cov[:, [0, 2, 5]])
    count = rng.integers(0, 50, v).astype(np.uint32)
    return {
        "key": keys, "mean_pos": (keys + rng.uniform(0, 1, (v, 3))) * 0.1,
        "occ": rng.uniform(-2, 3.511, v).astype(np.float32), "mean_coord": rng.integers(0, 2**31, v).astype(np.uint32),
        "count": count, "cov": cov, "imean": rng.uniform(0, 100, v).astype(np.float32),
        "icov": rng.uniform(0, 50, v).astype(np.float32), "hit": np.minimum(count, 20).astype(np.uint32),
        "miss": rng.integers(0, 500, v).astype(np.uint32), "trav": rng.uniform(0, 50, v).astype(np.float32),
        "sec_m2": rng.uniform(0, 1, v).astype(np.float32), "sec_range_q": rng.integers(0, 6000, v).astype(np.uint32),
        "sec_count": rng.integers(0, 4, v).astype(np.uint32),
    }


def _best(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=int, default=1 << 20)
    ap.add_argument("--map", default=None)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()

    if args.map:
        from ftjax.mapping.export import load_map, voxel_table
        table, source = voxel_table(load_map(args.map)), f"map {args.map}"
    else:
        table, source = synthetic_table(args.voxels), "synthetic voxel table"
    v = len(table["count"])
    t_plain, cloud = _best(lambda: extract_features(table, min_count=0), args.repeat)
    t_adj, cloud_adj = _best(lambda: extract_features(table, min_count=0, adjacency=True), args.repeat)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "1_scene.csv")
        t_write, _ = _best(lambda: write_cloud_csv(path, cloud), 1)
        size = os.path.getsize(path)
        t_write_adj, _ = _best(lambda: write_cloud_csv(path, cloud_adj), 1)
        t3 = time.perf_counter()
        c3 = extract_features(table, min_count=3)
        write_cloud_csv(path, c3)
        t_build = time.perf_counter() - t3
    print(json.dumps({
        "source": source, "voxels": v, "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "extract_s": round(t_plain, 3), "voxels_per_s": round(v / t_plain),
        "feature_values_per_s": round(v * cloud.features.shape[1] / t_plain),
        "extract_with_adj26_s": round(t_adj, 3), "voxels_per_s_with_adj26": round(v / t_adj),
        "write_csv_s": round(t_write, 3), "csv_mb": round(size / 1e6, 1), "csv_columns": 3 + cloud.features.shape[1],
        "write_csv_with_adj_s": round(t_write_adj, 3),
        "dataset_build_s": round(t_build, 3), "dataset_build_voxels": len(c3),
        "dataset_build_note": "extract (min_count 3, no adj) + write one scene CSV, released column schema",
    }))


if __name__ == "__main__":
    main()
