"""Mapping throughput benchmark: prints one JSON object (measures; never asserts times).

Forest-like rays: a sensor moving along a path at 0.7 m height, rays to the ground plane, to tree trunks
(vertical cylinders) and to random vegetation points, with log-normal lengths of mean ~7.5 m at 0.1 m voxels.
For each configuration (occupancy-only = ndt False, full NDT-TM) and ordering, the map is integrated once to
compile (warm-up on the same rays) and then timed on a fresh map (pre-sized: --block-capacity, allocated before
the clock starts): --repeat times for `batched` (rays_per_s from the fastest run, rays_per_s_median beside it:
this machine's speed drifts by up to ±25 % within minutes), once for `exact`. `memory_probe_ns` (before and
after the runs) is the machine's random-access speed then, the resource the mapper is bound by. JAX gets two
CPU devices (`ftjax.runtime.configure_cpu`, as the CLI) unless --cpu-devices says otherwise.

    python scripts/bench_mapping.py --rays 300000 --orderings batched,exact --exact-rays 20000
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import time

import numpy as np


def forest_rays(n: int, seed: int = 0, free_length: float = 10.5, rays_per_pose: int = 2000):
    """n forest-like rays (RayBatch), deterministic for a seed. free_length: mean of the log-normal length of
    rays that hit no trunk or ground; with the ground cut and the trunk hits the mean ray is ~7.5 m."""
    from ftjax.mapping import RayBatch

    rng = np.random.default_rng(seed)
    n_pose = max(1, n // rays_per_pose)
    # sensor path: a slow wiggly drive along x
    s = np.linspace(0.0, 0.05 * n_pose, n_pose)
    poses = np.stack([s, 1.5 * np.sin(s / 3.0), np.full(n_pose, 0.7)], axis=1)
    origin = np.repeat(poses, rays_per_pose, axis=0)[:n]
    origin = np.concatenate([origin, np.repeat(poses[-1:], n - len(origin), axis=0)])
    trunks = np.stack([rng.uniform(-10, 10 + 0.05 * n_pose, 300), rng.uniform(-12, 12, 300)], axis=1)
    radius = 0.15
    sigma = 0.5
    mu = np.log(free_length) - 0.5 * sigma ** 2
    length = rng.lognormal(mu, sigma, n)
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(np.radians(-10), np.radians(15), n)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    end = origin + d * length[:, None]
    # ground plane z = 0: cut rays that would go below it
    down = end[:, 2] < 0
    t = origin[down, 2] / -d[down, 2]
    end[down] = origin[down] + d[down] * t[:, None]
    # a quarter of the rays hit the nearest trunk's surface
    kind = rng.random(n)
    tr = kind < 0.25
    idx = np.nonzero(tr)[0]
    if len(idx):
        o2 = origin[idx, :2]
        dist = np.linalg.norm(trunks[None, :, :] - o2[:, None, :], axis=2)
        dist[dist < 1.0] = np.inf
        near = np.argsort(dist, axis=1)[:, :8]
        pick = near[np.arange(len(idx)), rng.integers(0, 8, len(idx))]
        c = trunks[pick]
        ang = np.arctan2(o2[:, 1] - c[:, 1], o2[:, 0] - c[:, 0]) + rng.normal(0, 0.6, len(idx))
        p = np.stack([c[:, 0] + radius * np.cos(ang), c[:, 1] + radius * np.sin(ang),
                      rng.uniform(0.0, 3.0, len(idx))], axis=1)
        end[idx] = p
    end += rng.normal(0, 0.01, end.shape)
    intensity = rng.uniform(5, 60, n).astype(np.float32)
    ret = np.zeros(n, np.uint8)
    return RayBatch(origin, end, intensity, ret)


def memory_probe_ns(n_words: int = 1 << 26, n_access: int = 1 << 22, seed: int = 0) -> float:
    """The machine's random-access speed now: ns per read-modify-write of a random uint32 in a 256 MB array
    (numpy gather + scatter; fastest of three). The mapper's updates are this kind of access, so the probe,
    taken before and after the timed runs, tells a slow phase of a shared machine from a slower mapper."""
    rng = np.random.default_rng(seed)
    a = np.zeros(n_words, np.uint32)
    idx = rng.integers(0, n_words, n_access)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        a[idx] = a[idx] + np.uint32(1)
        best = min(best, time.perf_counter() - t0)
    return best / n_access * 1e9


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(n_rays: int, orderings, exact_rays: int, batch_size: int | None, seed: int, block_capacity: int,
        cpu_devices: int | None, repeat: int):
    import ftjax.runtime

    ftjax.runtime.configure_cpu(cpu_devices)
    import jax

    from ftjax.mapping import MapParams, integrate, new_map
    from ftjax.mapping.api import helper_device

    rays_all = forest_rays(n_rays, seed)
    lengths = np.linalg.norm(rays_all.samples - rays_all.origins, axis=1)
    out = {"block_capacity": block_capacity, "rays": n_rays, "mean_length_m": float(lengths.mean()), "resolution": 0.1,
           "device": str(jax.devices()[0]), "walk_device": str(helper_device(jax.devices()[0])),
           "load_average": os.getloadavg(), "memory_probe_ns": {"before": memory_probe_ns()}, "results": []}
    for ndt in (False, True):
        params = MapParams(ndt=ndt, ndt_tm=ndt)
        for ordering in orderings:
            n = n_rays if ordering == "batched" else min(n_rays, exact_rays)
            rays = rays_all.slice(0, n)
            # warm-up on the same rays (compiles every shape bucket they need), then the timed run
            t0 = time.perf_counter()
            m = integrate(new_map(params, block_capacity), rays, ordering=ordering, batch_size=batch_size)
            jax.block_until_ready(m.layers.occ)
            t_first = time.perf_counter() - t0
            compiles = m.stats.compiles
            del m
            times = []
            runs = repeat if ordering == "batched" else 1
            for _ in range(runs):
                # the pre-sized map is allocated (and its pages touched) before the clock starts
                m0 = new_map(params, block_capacity)
                jax.block_until_ready(m0.layers)
                t0 = time.perf_counter()
                m = integrate(m0, rays, ordering=ordering, batch_size=batch_size)
                jax.block_until_ready(m.layers.occ)
                times.append(time.perf_counter() - t0)
                if len(times) < runs:
                    del m
            t = min(times)
            rec = {"config": "ndt_tm" if ndt else "occupancy", "ordering": ordering, "rays": n,
                   "seconds": t, "rays_per_s": n / t, "rays_per_s_median": n / float(np.median(times)),
                   "timed_runs": len(times), "warmup_seconds_incl_compile": t_first,
                   "compiles_warmup": compiles, "compiles_timed_run": m.stats.compiles,
                   "blocks": m.num_blocks, "block_growths": m.stats.block_growths, "redos": m.stats.redos,
                   "peak_rss_mib": _rss_mib()}
            try:
                ms = jax.devices()[0].memory_stats()
                if ms:
                    rec["device_peak_bytes"] = ms.get("peak_bytes_in_use")
            except Exception:  # noqa: BLE001 - CPU backends have no memory stats
                pass
            out["results"].append(rec)
            del m
    out["memory_probe_ns"]["after"] = memory_probe_ns()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=300_000)
    ap.add_argument("--orderings", default="batched,exact")
    ap.add_argument("--exact-rays", type=int, default=20_000, help="rays for the (slow) exact ordering")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--block-capacity", type=int, default=65536,
                    help="initial block slots (pre-sized so that the timed run does not recompile for growth)")
    ap.add_argument("--cpu-devices", type=int, default=None,
                    help="CPU devices for JAX (default: ftjax.runtime.configure_cpu, 2 on a multi-core machine; 1 "
                         "maps on one device, without the walk on a second one)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="timed runs of the batched ordering (rays_per_s: the fastest; this machine's speed drifts)")
    a = ap.parse_args()
    res = run(a.rays, a.orderings.split(","), a.exact_rays, a.batch_size, a.seed, a.block_capacity, a.cpu_devices,
              a.repeat)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
