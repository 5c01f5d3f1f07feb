"""Line-walk benchmark: the merge walk (`walk_rays`) against the sequential scan (`walk_rays_scan`), measured
back to back in the same run. Prints one JSON object (measures; never asserts times).

Synthetic rays for N=16384 and each M (step counts uniform in [0.3M, 0.9M], so no overflow), and forest-like
rays (scripts/bench_mapping.py's `forest_rays`, mean length ~7.5 m at 0.1 m) walked in power-of-two step
buckets like the mapper does. Each timing is the median of `--repeats` runs alternating old/new; compile time
is the first call minus the median. The output also says whether both walks gave identical bits.

    python scripts/bench_walk.py --ms 32,64,128,256 --forest-rays 65536 --repeats 5
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return str(os.getloadavg())


def _identical(a, b) -> bool:
    import jax
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype == np.float64:
            x, y = x.view(np.uint64), y.view(np.uint64)
        if not np.array_equal(x, y):
            return False
    return True


def _time_pair(fns, repeats):
    """fns: {name: zero-arg callable returning a jax pytree}. First calls (compile), then alternating repeats."""
    import jax
    first, times, outs = {}, {k: [] for k in fns}, {}
    for k, f in fns.items():
        t = time.perf_counter()
        outs[k] = jax.block_until_ready(f())
        first[k] = time.perf_counter() - t
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return first, med, times, outs


def synthetic(n, M, repeats, seed=0):
    import jax
    from ftjax.mapping.keys import point_to_key_np
    from ftjax.mapping.params import MapParams
    from ftjax.mapping.walk import walk_rays, walk_rays_scan

    p = MapParams()
    rng = np.random.default_rng(seed)
    s = rng.uniform(-20, 20, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.abs(d).sum(axis=1, keepdims=True)  # L1-normalised: ~|d|_1/res face crossings
    e = s + d * p.resolution * rng.uniform(0.3 * M, 0.9 * M, (n, 1))
    ks, _ = point_to_key_np(s, p)
    ke, _ = point_to_key_np(e, p)
    exs = np.zeros(n, bool)
    exe = np.zeros(n, bool)
    args = [jax.device_put(x) for x in (s, e, ks, ke, exs, exe)]
    s_, e_, ks_, ke_, exs_, exe_ = args
    fns = {"scan": lambda: walk_rays_scan(s_, e_, ks_, ke_, p.resolution, M, exs_, exe_),
           "merge": lambda: walk_rays(s_, e_, ks_, ke_, p.resolution, M, exs_, exe_)}
    first, med, times, outs = _time_pair(fns, repeats)
    return {"N": n, "M": M,
            "rays_per_s": {k: n / v for k, v in med.items()},
            "speedup": med["scan"] / med["merge"],
            "compile_s": {k: first[k] - med[k] for k in fns},
            "times_s": times, "identical": _identical(outs["scan"], outs["merge"])}


def forest(n_rays, repeats, chunk=16384, seed=0):
    import jax
    from ftjax.mapping.filters import filter_rays
    from ftjax.mapping.keys import point_to_key_np
    from ftjax.mapping.params import MapParams
    from ftjax.mapping.walk import walk_rays, walk_rays_scan, walk_steps_needed_np

    spec = importlib.util.spec_from_file_location("bench_mapping", Path(__file__).with_name("bench_mapping.py"))
    bm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bm)
    rays = bm.forest_rays(n_rays, seed)
    p = MapParams()
    f = jax.tree.map(np.asarray, jax.jit(filter_rays, static_argnames="params")(rays.origins, rays.samples,
                                                                              params=p))
    start, end = f.start[f.valid], f.end[f.valid]
    ks, _ = point_to_key_np(start, p)
    ke, _ = point_to_key_np(end, p)
    need = walk_steps_needed_np(ks, ke)
    bucket = np.maximum(32, 2 ** np.ceil(np.log2(np.maximum(need, 1))).astype(int))
    groups = []
    for M in np.unique(bucket):
        idx = np.nonzero(bucket == M)[0]
        size = min(chunk, 1 << int(np.ceil(np.log2(len(idx)))))  # power-of-two batch: few shapes, little padding
        for lo in range(0, len(idx), size):
            sel = idx[lo:lo + size]
            sel = np.concatenate([sel, np.repeat(sel[-1:], size - len(sel))])
            groups.append((int(M), [jax.device_put(x) for x in (start[sel], end[sel], ks[sel], ke[sel])]))
    flags = {len(g[1][0]): jax.device_put(np.zeros(len(g[1][0]), bool)) for g in groups}

    def run_all(fn):
        return [fn(s, e, a, b, p.resolution, M, flags[len(s)], flags[len(s)]) for M, (s, e, a, b) in groups]

    fns = {"scan": lambda: run_all(walk_rays_scan), "merge": lambda: run_all(walk_rays)}
    first, med, times, outs = _time_pair(fns, repeats)
    n_walked = len(start)
    return {"rays": n_walked, "mean_length_m": float(np.linalg.norm(end - start, axis=1).mean()),
            "mean_visits": float(need.mean()),
            "buckets": {str(M): int((bucket == M).sum()) for M in np.unique(bucket)},
            "padded_rays_walked": int(sum(len(g[1][0]) for g in groups)),
            "rays_per_s": {k: n_walked / v for k, v in med.items()},
            "speedup": med["scan"] / med["merge"],
            "compile_s": {k: first[k] - med[k] for k in fns},
            "times_s": times, "identical": _identical(outs["scan"], outs["merge"])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--ms", default="32,64,128,256")
    ap.add_argument("--forest-rays", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    import jax

    import ftjax  # noqa: F401

    out = {"device": str(jax.devices()[0]), "uptime_before": _uptime(), "synthetic": [], "forest": None}
    for M in [int(m) for m in a.ms.split(",") if m]:
        out["synthetic"].append(synthetic(a.n, M, a.repeats))
    if a.forest_rays > 0:
        out["forest"] = forest(a.forest_rays, a.repeats)
    out["uptime_after"] = _uptime()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
