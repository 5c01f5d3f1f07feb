"""Benchmark `ftjax simulate`: world + path + drive + lidar casting + bag writing. Prints one JSON object.

    python scripts/bench_sim.py [--duration 20] [--seed 0] [--format ros1] [--density 1.0]

Reports wall and CPU seconds (CPU = all threads; on a shared machine wall time depends on the load, so both
are given), the first scan (which includes the jit compilation) apart from the rest, and the load average.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", default="ros1")
    ap.add_argument("--density", type=float, default=1.0)
    args = ap.parse_args()

    import jax

    import ftjax  # noqa: F401
    from ftjax.sim import make_world, plan_path, simulate, write_recording_bag

    load0 = os.getloadavg()[0]
    w0, c0 = time.perf_counter(), time.process_time()
    world = make_world(args.seed, args.density)
    path = plan_path(world, args.seed, args.duration)
    first = simulate(world, path, 0.1, seed=args.seed)           # one scan: compiles the caster
    w1, c1 = time.perf_counter(), time.process_time()
    rec = simulate(world, path, args.duration, seed=args.seed)
    w2, c2 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / ("bench.bag" if args.format == "ros1" else "bench_ros2")
        write_recording_bag(rec, out, args.format)
        size = sum(f.stat().st_size for f in ([out] if out.is_file() else out.rglob("*")) if f.is_file())
    w3, c3 = time.perf_counter(), time.process_time()
    print(json.dumps(dict(
        bench="simulate", backend=jax.default_backend(), cpu_count=os.cpu_count(), loadavg_start=round(load0, 2),
        loadavg_end=round(os.getloadavg()[0], 2), duration_s=args.duration, seed=args.seed, format=args.format,
        objects=int(world.n_objects), scans=rec.n_scans, beams_per_scan=rec.sensor.n_beams,
        points=int(rec.stats["points"]), dual_fraction=round(rec.stats["dual_fraction"], 5),
        collisions=rec.stats["collisions"], first_scan_with_compile_wall_s=round(w1 - w0, 3),
        first_scan_with_compile_cpu_s=round(c1 - c0, 3), simulate_wall_s=round(w2 - w1, 3),
        simulate_cpu_s=round(c2 - c1, 3), per_scan_wall_ms=round(1e3 * (w2 - w1) / max(1, rec.n_scans), 2),
        per_scan_cpu_ms=round(1e3 * (c2 - c1) / max(1, rec.n_scans), 2), write_wall_s=round(w3 - w2, 3),
        bag_mb=round(size / 1e6, 1), total_wall_s=round(w3 - w0, 3), total_cpu_s=round(c3 - c0, 3),
        candidate_caps=rec.stats["candidate_caps"], first_scan_points=int(first.stats["points"]))))


if __name__ == "__main__":
    main()
