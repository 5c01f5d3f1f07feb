"""Line-walk benchmark: the merge walk (`walk_rays`) against the sequential scan (`walk_rays_scan`), and the
miss phase's two segment-row layouts (`visits` order-free slots against `rowwalk` seeded ordered rows), measured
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


def _forest_walk_input(n_rays, seed):
    """bench_mapping's forest rays, filtered and keyed: (params, start, end, key_start, key_end)."""
    import jax
    from ftjax.mapping.filters import filter_rays
    from ftjax.mapping.keys import point_to_key_np
    from ftjax.mapping.params import MapParams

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
    return p, start, end, ks, ke


def forest(n_rays, repeats, chunk=16384, seed=0):
    import jax
    from ftjax.mapping.walk import walk_rays, walk_rays_scan, walk_steps_needed_np

    p, start, end, ks, ke = _forest_walk_input(n_rays, seed)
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


def segment_rows(n_rays, repeats, width=32, rows_per_op=16384, seed=0):
    """Forest rays cut into segment rows of `width`, walked in ops of `rows_per_op` rows by both layouts; each
    slot looks its block up in a 2^22-cell table (like the miss op's dense block grid) and emits one u64 mixed
    from the looked-up row, its key and its enter / exit bits. Reports visits/s and whether both layouts
    produced the same multiset of visits."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    from ftjax.mapping.rowwalk import plan_rows_np, ray_geometry, walk_rows
    from ftjax.mapping.visits import visit_slots_needed_np, walk_visits_impl

    p, start, end, ks, ke = _forest_walk_input(n_rays, seed)

    grid = jax.device_put(np.random.default_rng(seed).integers(0, 1 << 16, 1 << 22).astype(np.int32))

    def mix(kx, ky, kz, enter, exit_, valid):
        cell = ((kz >> 3) * 997 + (ky >> 3) * 131 + (kx >> 3)) & ((1 << 22) - 1)
        row = grid[cell] * 512 + (kz & 7) * 64 + (ky & 7) * 8 + (kx & 7)
        h = (kx.astype(jnp.uint64) * 0x9E3779B1) ^ (ky.astype(jnp.uint64) << 21) ^ (kz.astype(jnp.uint64) << 42)
        h = h ^ (row.astype(jnp.uint64) << 7)
        h = h ^ lax.bitcast_convert_type(enter, jnp.uint64) ^ (lax.bitcast_convert_type(exit_, jnp.uint64) >> 1)
        return jnp.where(valid, h, 0)

    @jax.jit
    def seeded(s, e, a, b, axis, kb, kd, rv):
        geo = ray_geometry(s.T, e.T, a.T, b.T, p.resolution, p.region_dim)
        out, over, ok = walk_rows(geo, a.T, b.T, axis, kb, kd, width, jnp.zeros_like(rv), jnp.zeros_like(rv), rv, mix)
        return out.T, ok

    @jax.jit
    def order_free(s, e, a, b, j0, rv):
        def red(w):
            return mix(w.keys[..., 0], w.keys[..., 1], w.keys[..., 2], w.enter, w.exit, w.valid)
        out, _, _, _, ok = walk_visits_impl(s, e, a, b, p.resolution, width, jnp.zeros_like(rv), jnp.zeros_like(rv),
                                            rv, p.region_dim, reduce=red, slot_offset=j0)
        return out, ok

    def ops(ray, extra):
        res = []
        for lo in range(0, len(ray), rows_per_op):
            sel = np.arange(lo, min(len(ray), lo + rows_per_op))
            pad = rows_per_op - len(sel)
            r = np.concatenate([ray[sel], np.zeros(pad, ray.dtype)])
            rv = np.concatenate([np.ones(len(sel), bool), np.zeros(pad, bool)])
            ex = [np.concatenate([x[sel], np.zeros(pad, x.dtype)]) for x in extra]
            res.append([jax.device_put(x) for x in (start[r], end[r], ks[r], ke[r], *ex, rv)])
        return res

    ray_s, axis, kb, kd = plan_rows_np(ks, ke, width)
    slots = visit_slots_needed_np(ks, ke, False)
    nseg = -(-slots // width)
    ray_o = np.repeat(np.arange(len(slots)), nseg)
    j0 = ((np.arange(len(ray_o)) - np.repeat(np.cumsum(nseg) - nseg, nseg)) * width).astype(np.int32)
    ops_s, ops_o = ops(ray_s, [axis, kb, kd]), ops(ray_o, [j0])
    fns = {"order_free_slots": lambda: [order_free(*a) for a in ops_o],
           "seeded_rows": lambda: [seeded(*a) for a in ops_s]}
    first, med, times, outs = _time_pair(fns, repeats)

    def visits(res):
        v = np.concatenate([np.asarray(o).ravel() for o, _ in res])
        return np.sort(v[v != 0])

    visits_total = int(slots.sum())
    return {"rays": len(start), "width": width, "rows_per_op": rows_per_op, "visits": visits_total,
            "rows": {"order_free_slots": len(ray_o), "seeded_rows": len(ray_s)},
            "visits_per_s": {k: visits_total / v for k, v in med.items()},
            "speedup": med["order_free_slots"] / med["seeded_rows"],
            "compile_s": {k: first[k] - med[k] for k in fns}, "times_s": times,
            "envelope_ok": bool(all(bool(ok) for res in outs.values() for _, ok in res)),
            "identical_visits": bool(np.array_equal(visits(outs["order_free_slots"]), visits(outs["seeded_rows"])))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--ms", default="32,64,128,256")
    ap.add_argument("--forest-rays", type=int, default=65536)
    ap.add_argument("--segment-rays", type=int, default=65536, help="forest rays for the segment-row layouts")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    import jax

    import ftjax  # noqa: F401

    out = {"device": str(jax.devices()[0]), "uptime_before": _uptime(), "synthetic": [], "forest": None,
           "segment_rows": None}
    for M in [int(m) for m in a.ms.split(",") if m]:
        out["synthetic"].append(synthetic(a.n, M, a.repeats))
    if a.forest_rays > 0:
        out["forest"] = forest(a.forest_rays, a.repeats)
    if a.segment_rays > 0:
        out["segment_rows"] = segment_rows(a.segment_rays, a.repeats)
    out["uptime_after"] = _uptime()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
