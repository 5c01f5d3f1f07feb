"""Benchmark bag ingestion; prints one JSON object.

* decode: `decode_pointcloud2` throughput (points/s) on the real bags' clouds (../shared/data/real_bags, when
  present) and on a synthetic 100k-point cloud; best of `--repeat`.
* bag_to_rays: `BagSource` end to end (read, deserialise, decode, filter, dual returns, de-skew) on the real
  bags, points/s and the real-time factor (recording duration / processing time; > 1 is faster than real time).
* sim_drive: a simulated drive (`ftjax.sim.simulate_bag`, `--duration` s, default 60) written to a bag, then
  bag -> ray batches -> map (`ftjax.mapping.integrate`, streamed): real-time factors of bag -> rays and of
  bag -> map. The first mapping pass includes jit compilation (reported as `compiles`); `--warm` adds a second
  pass over the same bag into a fresh map, which reuses the compiled shapes.

    python scripts/bench_bags.py [--duration 60] [--fmt ros1] [--no-map] [--warm] [--repeat 5]

It measures; it asserts nothing about times.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import ftjax  # noqa: F401  (x64)
import ftjax.runtime
from ftjax.io.bag_source import BagSource
from ftjax.io.bags import POINTCLOUD2, open_bag
from ftjax.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2

ftjax.runtime.configure_cpu()    # as the CLI: the walks run on a second CPU device

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_bags"
REAL_BAGS = {
    "vlp16_dual_raw": ("nebula_vlp16_dual_4scans.bag", {"topic": "/velodyne_points"}),
    "ouster_os1_128": ("ouster_os1_128_3scans_poses.bag", {"extrapolate": 0.1}),
}


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_decode(repeat: int) -> dict:
    out = {}
    rng = np.random.default_rng(0)
    n = 100_000
    synth = encode_pointcloud2({"x": rng.normal(size=n).astype(np.float32), "y": rng.normal(size=n).astype(np.float32),
                                "z": rng.normal(size=n).astype(np.float32),
                                "intensity": rng.uniform(0, 255, n).astype(np.float32),
                                "ring": rng.integers(0, 128, n).astype(np.uint16),
                                "time": rng.uniform(0, 0.1, n).astype(np.float32)}, (0, "lidar"))
    msgs = {"synthetic_100k_22B": [synth]}
    for name, (fname, kw) in REAL_BAGS.items():
        p = REAL / fname
        if p.exists():
            with open_bag(p) as b:
                topic = kw.get("topic") or b.topics_of_type(POINTCLOUD2)[0]
                msgs[name] = [m for *_, m in b.messages([topic])]
    for name, ms in msgs.items():
        pts = sum(int(m.width) * int(m.height) for m in ms)
        dt = _best(lambda: [decode_pointcloud2(m) for m in ms], repeat)
        out[name] = {"clouds": len(ms), "points": pts, "seconds": round(dt, 6), "points_per_s": round(pts / dt)}
    return out


def _recording_duration(src: BagSource, rays_time: np.ndarray) -> float:
    """From the first to the last point time (s): what a live sensor would take to produce these rays."""
    return float(rays_time.max() - rays_time.min()) if len(rays_time) else 0.0


def bench_bag_to_rays(repeat: int) -> dict:
    out = {}
    for name, (fname, kw) in REAL_BAGS.items():
        p = REAL / fname
        if not p.exists():
            out[name] = {"skipped": f"{p} absent"}
            continue
        src = BagSource(p, **kw)
        holder = {}
        dt = _best(lambda: holder.__setitem__("r", src.all_rays()), repeat)
        r = holder["r"]
        dur = _recording_duration(src, r.time)
        c = src.describe()["counts"]
        out[name] = {"points_in": c["points_in"], "rays": len(r), "seconds": round(dt, 4),
                     "points_per_s": round(c["points_in"] / dt), "recording_s": round(dur, 4),
                     "rtf": round(dur / dt, 2)}
    return out


def _map_pass(path: Path, params) -> dict:
    from ftjax.mapping import integrate, new_map

    from ftjax.commands.map import DRIVE_BLOCK_CAPACITY

    src = BagSource(path)
    t0 = time.perf_counter()
    m = new_map(params, DRIVE_BLOCK_CAPACITY)   # as `ftjax map` starts a drive's map
    tmin, tmax, n = np.inf, -np.inf, 0
    t_rays = 0.0
    t_prev = time.perf_counter()
    for rays in src.ray_batches(max_rays=65536):
        t_rays += time.perf_counter() - t_prev
        tmin, tmax, n = min(tmin, rays.time.min()), max(tmax, rays.time.max()), n + len(rays)
        m = integrate(m, rays)
        t_prev = time.perf_counter()
    import jax

    jax.block_until_ready(m.layers.occ)
    total = time.perf_counter() - t0
    dur = tmax - tmin
    return {"rays": n, "recording_s": round(dur, 3), "bag_to_rays_s": round(t_rays, 3),
            "bag_to_map_s": round(total, 3), "rtf_bag_to_rays": round(dur / t_rays, 2),
            "rtf_bag_to_map": round(dur / total, 3), "compiles": int(m.stats.compiles),
            "block_growths": int(m.stats.block_growths), "exclude_origin": params.exclude_origin,
            "counts": src.describe()["counts"]}


def bench_sim_drive(duration: float, fmt: str, do_map: bool, warm: bool) -> dict:
    try:
        from ftjax.sim import simulate_bag
    except ImportError as e:
        return {"skipped": f"ftjax.sim.simulate_bag unavailable ({e})"}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / ("drive.bag" if fmt == "ros1" else "drive")
        t0 = time.perf_counter()
        rec = simulate_bag(path, seed=0, duration=duration, fmt=fmt)
        sim_s = time.perf_counter() - t0
        out = {"duration_s": duration, "fmt": fmt, "simulate_s": round(sim_s, 2),
               "points": int(rec.stats.get("points", 0)),
               "bag_bytes": sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir()))}
        src = BagSource(path)
        t0 = time.perf_counter()
        n = sum(len(r) for r in src.ray_batches(max_rays=65536))
        dt = time.perf_counter() - t0
        out["bag_to_rays"] = {"rays": n, "seconds": round(dt, 3), "rtf": round(duration / dt, 2),
                              "points_per_s": round(src.describe()["counts"]["points_in"] / dt)}
        if do_map:
            from ftjax.mapping import MapParams

            ex = src.describe()["mapper"]["exclude_origin"]
            params = MapParams(resolution=0.1, ray_length_max=20.0, exclude_origin=ex)
            out["bag_to_map_cold"] = _map_pass(path, params)
            if warm:
                out["bag_to_map_warm"] = _map_pass(path, params)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated drive, s")
    ap.add_argument("--fmt", default="ros1", choices=["ros1", "ros2-sqlite3", "ros2-mcap"])
    ap.add_argument("--no-map", action="store_true", help="skip bag -> map")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulated drive")
    ap.add_argument("--warm", action="store_true", help="a second, compiled, bag -> map pass")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)
    import jax

    res = {"bench": "bags", "device": str(jax.devices()[0]), "platform": jax.devices()[0].platform,
           "decode": bench_decode(a.repeat), "bag_to_rays": bench_bag_to_rays(max(1, a.repeat // 2))}
    if not a.no_sim:
        res["sim_drive"] = bench_sim_drive(a.duration, a.fmt, not a.no_map, a.warm)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
