"""Sparse U-Net benchmark on simulated forest local maps: prints ONE JSON object (progress goes to stderr).

    python scripts/bench_unet.py            # full run (about 10 min on a 2-core CPU, scene cached)
    python scripts/bench_unet.py --quick    # smoke check: 10x10x2 map, small layer, 1-member train step
    pip install -e .[bench]                 # torch 2.13.0 (CPU) + spconv 2.3.8 for the peer rows

What it measures (every timed row after warm-up; no timed row ever comes from a cache):

* The scene: a simulated forest drive (`ftjax.sim`: make_world, plan_path, simulate), mapped at 0.1 m
  (`ftjax.data.synthetic.map_rays`), `extract_features(min_count=3)` (the dataset's), ohm_mr columns, labels =
  the world's ground truth. Built once in a subprocess and cached as an .npz under --cache-dir keyed by its
  parameters (`scene.cached` says which); the features are standardised over the scene.
* Local maps cropped around the drive's middle pose: 10x10x2 m and 20x20x5 m (z from 0.5 m below the pose).
  Per map: the 10-member ensemble (UNet5LMCD, c=12, eval mode, members as `member_axis()` runs them, the
  other way timed beside it, one shared geometry), timed as ONE pass
  = host arrays -> device + build_geometry_core (the geometry is built once per map and shared by the members;
  its time is inside the pass and also reported alone) + ensemble_probs; one member's forward (geometry
  prebuilt); voxels per level; FLOPs; compile counts (jax.monitoring backend compiles) for warm-up and timed.
* Cold start: a fresh process without any persistent compilation cache: imports, init, geometry, first pass.
* References in one process, interleaved in rounds: one submanifold 3x3x3 layer 32->32 on ~50k voxels of the
  same map (ftjax conv_table im2col, segment_sum and weight_first, conv_submanifold, fwd and fwd+bwd; spconv
  SubMConv3d with 1 torch thread, checked numerically against ftjax), dense 3D conv over the bounding grid (XLA conv_general_dilated, torch
  conv3d), and the U-Net's first two layers sparse vs dense.
* Training: ftjax.train's E-member step (augment, compact, geometry, fwd+bwd, Adam) on 3.2 m cubes of the same
  map, 1 member at batch 64 and the 10-member step at a batch that fits memory and time; each in a
  fresh process.
* Machine facts: versions, devices, cores, load average before/after, a 2048^3 f32 matmul probe before/after,
  peak RSS (VmHWM) of this process and of the children.

On a shared machine, repeats stop at --budget seconds per part (never below 3 passes per map); read differences
under ~1.5x between runs as noise, compare rows of one run.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: bump when the scene recipe below changes (invalidates cached scenes)
SCENE_RECIPE = 1
#: the dense reference conv runs only on bounding grids up to this many cells (memory and minutes)
MAX_DENSE_CELLS = 4_000_000


def log(*a) -> None:
    print(f"[bench_unet {time.strftime('%H:%M:%S')}]", *a, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------- the scene --
def scene_params(args) -> dict:
    return {"recipe": SCENE_RECIPE, "seed": int(args.seed), "duration_s": float(args.scene_duration),
            "world_size_m": [float(args.world_size)] * 2, "density": float(args.density), "resolution_m": 0.1,
            "min_count": 3, "feature_set": "ohm_mr", "ray_stride": 1}


def scene_cache_path(cache_dir: Path, params: dict) -> Path:
    h = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    return cache_dir / f"scene_{h}.npz"


def build_scene_file(params: dict, out: Path) -> dict:
    """Simulate a drive through a forest, map it (NDT-TM at 0.1 m), extract the ohm_mr features, label the voxels
    with the world's ground truth (as the synthetic dataset's hand labels, without flips), and save the cloud.
    Runs in its own process (see `load_or_build_scene`)."""
    import ftjax  # noqa: F401
    from ftjax.data.synthetic import SyntheticConfig, map_rays, simulate_hand_labels, simulate_scene
    from ftjax.features import extract_features, feature_set
    from ftjax.sim import make_world, plan_path

    cfg = SyntheticConfig(resolution=params["resolution_m"], duration=params["duration_s"],
                          size=tuple(params["world_size_m"]), density=params["density"],
                          min_count=params["min_count"], ray_stride=params["ray_stride"])
    seed = params["seed"]
    tm = {}
    t0 = time.perf_counter()
    world = make_world(seed=seed, density=cfg.density, size=cfg.size)
    path = plan_path(world, seed=seed, duration=cfg.duration)
    drv, rays = simulate_scene(world, path, cfg, seed)
    tm["simulate_s"] = time.perf_counter() - t0
    log(f"scene: simulated {len(rays):,} rays in {tm['simulate_s']:.1f} s; mapping")
    t0 = time.perf_counter()
    m = map_rays(rays, cfg.resolution)
    tm["map_s"] = time.perf_counter() - t0
    log(f"scene: mapped in {tm['map_s']:.1f} s")
    t0 = time.perf_counter()
    cloud = extract_features(m, min_count=cfg.min_count)
    del m
    x = cloud.select(feature_set(params["feature_set"]))
    tm["features_s"] = time.perf_counter() - t0
    labels = simulate_hand_labels(world, cloud.coords, np.random.default_rng(seed), 1.0, 0.0)
    pos = np.asarray(drv.positions, np.float64)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, keys=np.asarray(cloud.keys, np.int32), coords=np.asarray(cloud.coords, np.float64),
                        features=np.asarray(x.features, np.float32), labels=labels.astype(np.int8),
                        drive_positions=pos, names=np.asarray(x.names),
                        meta=json.dumps({"params": params, "n_rays": int(len(rays)), "seconds": tm,
                                         "n_voxels": int(len(cloud))}))
    tmp.replace(out)
    return tm


def load_or_build_scene(args) -> tuple[dict, dict]:
    """The scene's feature cloud, from the cache when it is there, else built in a subprocess (so that the
    mapper's memory and compiles do not enter this process's peak RSS and compile counts; the subprocess uses
    the CLI's persistent compilation cache, FTJAX_CACHE_DIR)."""
    params = scene_params(args)
    cache_dir = Path(args.cache_dir).expanduser()
    path = scene_cache_path(cache_dir, params)
    info = {"params": params, "cache_file": str(path)}
    if path.exists() and not args.rebuild_scene:
        info["cached"] = True
    else:
        log(f"scene: not cached, building {path} (simulate + map + features: minutes, once)")
        t0 = time.perf_counter()
        env = dict(os.environ)
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--_build-scene", str(path),
                            "--_params", json.dumps(params)], env=env)
        if r.returncode != 0:
            raise SystemExit(f"bench_unet: building the scene failed (exit {r.returncode})")
        info["cached"] = False
        info["build_wall_s"] = round(time.perf_counter() - t0, 1)
    z = np.load(path)
    scene = {k: z[k] for k in ("keys", "coords", "features", "labels", "drive_positions", "names")}
    meta = json.loads(str(z["meta"]))
    info.update(n_voxels=meta["n_voxels"], n_rays=meta["n_rays"],
                build_seconds={k: round(v, 1) for k, v in meta["seconds"].items()})
    return scene, info


def _child_build_scene(argv) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--_build-scene", dest="out")
    ap.add_argument("--_params", dest="params")
    a = ap.parse_args(argv)
    from ftjax.runtime import configure_cpu

    configure_cpu()
    where = os.environ.get("FTJAX_CACHE_DIR", str(Path.home() / ".cache" / "ftjax" / "jax"))
    if where.lower() not in ("", "0", "off", "none"):
        import jax

        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    build_scene_file(json.loads(a.params), Path(a.out))


# ------------------------------------------------------------------------------------------------ measuring --
class CompileCounter:
    """XLA backend compiles (count and seconds) from jax.monitoring, per named phase."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        self.seconds = 0.0
        self.phases = {}
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, event, duration, **kw):
        if event == self.EVENT:
            self.count += 1
            self.seconds += float(duration)

    def mark(self):
        return (self.count, self.seconds)

    def since(self, m):
        return {"compiles": self.count - m[0], "compile_s": round(self.seconds - m[1], 2)}


def stats_ms(ts) -> dict:
    a = np.asarray(ts, np.float64) * 1e3
    return {"median": round(float(np.median(a)), 2), "min": round(float(a.min()), 2), "n": int(len(a))}


def timed(fn, repeats: int, warmup: int = 1):
    """[seconds] of `repeats` calls of fn() (each blocks on its result) after `warmup` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def interleaved(contenders: dict, rounds: int, reps: int, budget_s: float | None = None,
                min_rounds: int = 2) -> dict:
    """Run every contender `reps` times per round, `rounds` rounds, in turn (so a busy spell of the shared
    machine hits all of them alike). contenders: name -> (setup or None, fn). Each fn has been warmed up.
    budget_s: stop after the round that passes it (but run at least min_rounds rounds)."""
    out = {k: [] for k in contenders}
    t0 = time.perf_counter()
    for r in range(rounds):
        if budget_s is not None and r >= min_rounds and time.perf_counter() - t0 > budget_s:
            break
        for name, (setup, fn, *own) in contenders.items():
            if setup is not None:
                setup()
            for _ in range(own[0] if own else reps):
                t = time.perf_counter()
                fn()
                out[name].append(time.perf_counter() - t)
    return out


def _status_kib(field: str):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def peak_rss_mib(who=resource.RUSAGE_SELF) -> float:
    """Peak resident memory, MiB: this process's VmHWM (reset at exec, unlike getrusage's ru_maxrss, which a
    child started by fork + exec inherits from its parent), or getrusage for the children."""
    if who == resource.RUSAGE_SELF:
        kib = _status_kib("VmHWM")
        if kib is not None:
            return round(kib / 1024.0, 1)
    return round(resource.getrusage(who).ru_maxrss / 1024.0, 1)


def rss_mib() -> float:
    kib = _status_kib("VmRSS")
    return round((kib or 0) / 1024.0, 1)


def loadavg() -> list:
    return [round(v, 2) for v in os.getloadavg()]


def matmul_probe(n: int = 2048, repeats: int = 5) -> dict:
    """f32 n^3 matmul in jax (jit, warm): GFLOP/s of the best and the median call."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    ts = timed(lambda: f(a, b).block_until_ready(), repeats, warmup=1)
    fl = 2.0 * n ** 3
    return {"n": n, "gflops_best": round(fl / min(ts) / 1e9, 1), "gflops_median": round(fl / np.median(ts) / 1e9, 1)}


def machine_facts() -> dict:
    import platform

    import jax
    import jaxlib

    out = {"python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
           "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
           "cpu_count": os.cpu_count(),
           "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "x64_enabled": bool(jax.config.jax_enable_x64)}
    for mod in ("flax", "optax", "numpy", "torch", "spconv", "cumm"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:
            out[mod] = None
    try:
        with open("/proc/cpuinfo") as f:
            names = [l.split(":", 1)[1].strip() for l in f if l.startswith("model name")]
        out["cpu_model"] = names[0] if names else None
    except OSError:
        pass
    try:
        import psutil

        vm = psutil.virtual_memory()
        out["mem_total_gib"] = round(vm.total / 2 ** 30, 1)
        out["mem_available_gib_start"] = round(vm.available / 2 ** 30, 1)
    except Exception:
        pass
    return out


# ---------------------------------------------------------------------------------------------- maps, crops --
def scaled_features(scene) -> np.ndarray:
    """The scene's ohm_mr features standardised over the whole scene (population std, 1 for constant columns),
    as a fold's scaler would; float32."""
    x = scene["features"].astype(np.float64)
    mu = x.mean(0)
    sd = x.std(0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    return ((x - mu) / sd).astype(np.float32)


def crop_box(scene, pose_m, half_xy_m: float, z_below_m: float, z_above_m: float, res: float = 0.1) -> np.ndarray:
    """Rows of the voxels whose key lies in the box [pose ± half_xy] × [pose_z - z_below, pose_z + z_above)."""
    k = scene["keys"]
    c = np.floor(np.asarray(pose_m) / res).astype(np.int64)
    h = int(round(half_xy_m / res))
    zb, za = int(round(z_below_m / res)), int(round(z_above_m / res))
    sel = (np.all((k[:, :2] >= c[:2] - h) & (k[:, :2] < c[:2] + h), axis=1)
           & (k[:, 2] >= c[2] - zb) & (k[:, 2] < c[2] + za))
    return np.flatnonzero(sel)


def nearest_rows(scene, pose_m, n: int, z_below_m: float = 0.5, z_above_m: float = 4.5, res: float = 0.1):
    """The n voxels nearest the pose in xy (Chebyshev, in key units) within the z band: a compact crop (all of
    the band when it holds fewer)."""
    k = scene["keys"].astype(np.int64)
    c = np.floor(np.asarray(pose_m) / res).astype(np.int64)
    band = np.flatnonzero((k[:, 2] >= c[2] - round(z_below_m / res)) & (k[:, 2] < c[2] + round(z_above_m / res)))
    d = np.max(np.abs(k[band, :2] - c[:2]), axis=1)
    order = band[np.argsort(d, kind="stable")]
    return np.sort(order[:n])


def grid_of(keys) -> dict:
    k = np.asarray(keys, np.int64)
    dims = (k.max(0) - k.min(0) + 1).tolist()
    return {"dims": dims, "cells": int(np.prod(dims)), "occupancy": round(len(k) / float(np.prod(dims)), 4)}


# ------------------------------------------------------------------------------------------ ftjax calls ----
class Api:
    """The ftjax calls the benchmark makes, in one place."""

    def __init__(self):
        import ftjax.models.ensemble as ens_mod
        import ftjax.sparse as sparse
        from ftjax.models import UNetConfig, count_params

        self.sparse = sparse
        self.ens_mod = ens_mod
        self.UNetConfig = UNetConfig
        self.count_params = count_params

    def init_ensemble(self, cfg, members: int, seed: int = 0):
        return self.ens_mod.init_ensemble(cfg, members=members, seed=seed)

    def forward_first_arg(self, ens):
        return ens.cfg

    def build_geometry(self, keys, levels: int):
        geom, spec, _ = self.sparse.build_geometry(np.asarray(keys, np.int32), None, levels)
        return geom, spec

    def geometry_fn(self, spec):
        import jax

        core = self.sparse.build_geometry_core
        return jax.jit(lambda c, b, m: core(c, b, m, spec))

    def conv(self, x, table, w, form):
        if form == "submanifold":   # im2col with the submanifold map's symmetric backward pass
            return self.sparse.conv_submanifold(x, table, w, "im2col")
        return self.sparse.conv_table(x, table, w, form)


def pad_input(capacity: int, keys, feats):
    n = len(keys)
    pc = np.zeros((capacity, 3), np.int32)
    pc[:n] = keys
    px = np.zeros((capacity, feats.shape[1]), np.float32)
    px[:n] = feats
    pb = np.zeros(capacity, np.int32)
    pm = np.zeros(capacity, bool)
    pm[:n] = True
    return pc, pb, pm, px


def unet_flops(api, cfg, geom) -> dict:
    """Per member and pass: useful GFLOP (2 · valid pairs · C_in · C_out, summed over the layers) and the GEMM
    GFLOP the layers execute in the forms the model picks (`ftjax.sparse.conv`: im2col GEMMs over the output
    capacity rows × 27 C_in; weight_first / segment_sum GEMMs over the input capacity rows × 27 C_out)."""
    from ftjax.models.unet import layer_channels

    ch = layer_channels(cfg)
    L = cfg.levels
    caps = [int(lv.mask.shape[0]) for lv in geom.levels]
    masks = [np.asarray(lv.mask) for lv in geom.levels]
    useful = executed = 0.0

    def pairs(table, out_mask, pad):
        t = np.asarray(table)
        return int(((t < pad) & out_mask[:, None]).sum())

    def gemm(n_in, n_out, a, b, pairs_form=False):
        form = cfg.conv_form
        if pairs_form:
            form = "im2col" if form == "im2col" else "weight_first"
        elif form == "auto":
            form = "im2col" if a <= b else "weight_first"
        return 2.0 * (n_out if form == "im2col" else n_in + 1) * 27 * a * b

    a, b = ch["encoder"][0]
    useful += 2.0 * pairs(geom.subm, masks[0], caps[0]) * a * b
    executed += gemm(caps[0], caps[0], a, b)
    for l in range(1, L):
        a, b = ch["encoder"][l]
        useful += 2.0 * pairs(geom.down[l - 1], masks[l], caps[l - 1]) * a * b
        executed += gemm(caps[l - 1], caps[l], a, b)
    for i in range(L - 1):
        lvl = L - 2 - i
        a, b = ch["decoder"][i]
        useful += 2.0 * pairs(geom.up_rows[lvl], masks[lvl], caps[lvl + 1]) * a * b
        executed += gemm(caps[lvl + 1], caps[lvl], a, b, pairs_form=True)
    a, b = ch["head"]
    useful += 2.0 * pairs(geom.subm, masks[0], caps[0]) * a * b
    executed += gemm(caps[0], caps[0], a, b)
    return {"useful_gflop": round(useful / 1e9, 3), "executed_gemm_gflop": round(executed / 1e9, 3),
            "subm_neighbours_per_voxel": round(pairs(geom.subm, masks[0], caps[0]) / max(1, masks[0].sum()), 2)}


# --------------------------------------------------------------------------------------------- the U-Net ----
def bench_map(api, ens, name: str, keys, feats, repeats: int, counter: CompileCounter,
              budget_s: float | None = None) -> dict:
    """Ensemble forward (eval mode, members mapped or vmapped by `member_axis()`, the other way timed beside it,
    geometry shared) and one member's forward on one local map."""
    import jax
    import jax.numpy as jnp

    cfg = ens.cfg
    n = len(keys)
    res = {"voxels": int(n), "grid": grid_of(keys)}
    m = counter.mark()
    t0 = time.perf_counter()
    geom, spec = api.build_geometry(keys, cfg.levels)          # host driver: buckets, grows on overflow
    res["geometry_driver_first_s"] = round(time.perf_counter() - t0, 3)
    res["spec"] = {"capacities": list(spec.capacities), "grid_cells": list(spec.grid_cells)}
    counts = np.asarray(geom.counts).tolist()
    res["voxels_per_level"] = [int(c) for c in counts]
    res["flops_per_member"] = unet_flops(api, cfg, geom)
    pc, pb, pm, px = pad_input(spec.capacities[0], keys, feats)
    geom_fn = api.geometry_fn(spec)
    probs_fn = api.ens_mod.ensemble_probs

    def full_pass():
        # the timed pass: host arrays -> device, geometry (once per map, shared by all members), 10 members
        g = geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm))
        p = probs_fn(ens, g, jnp.asarray(px))
        return p.block_until_ready()

    t0 = time.perf_counter()
    p_first = full_pass()
    res["first_pass_incl_compile_s"] = round(time.perf_counter() - t0, 3)
    assert p_first.shape == (ens_members(ens), spec.capacities[0]), p_first.shape
    pf = np.asarray(p_first)[:, :n]
    res["probs_finite"] = bool(np.isfinite(pf).all())
    res["warmup"] = counter.since(m)

    gdev = geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm))
    xdev = jnp.asarray(px)
    jax.block_until_ready(gdev)
    first = api.forward_first_arg(ens)
    fwd = api.ens_mod.forward

    @jax.jit
    def member_probs(params, stats, g, x):
        logits, _ = fwd(first, params, stats, g, x, False)
        return jax.nn.softmax(logits.astype(jnp.float32), axis=-1)[:, 1]

    p0 = jax.tree.map(lambda a: a[0], ens.params)
    s0 = jax.tree.map(lambda a: a[0], ens.stats)
    t0 = time.perf_counter()
    q = member_probs(p0, s0, gdev, xdev).block_until_ready()
    res["member1_first_call_incl_compile_s"] = round(time.perf_counter() - t0, 3)
    res["member1_vs_ensemble_member0_max_abs_diff"] = float(np.max(np.abs(np.asarray(q)[:n] - pf[0])))
    m = counter.mark()
    from ftjax.models.ensemble import _ensemble_probs, member_axis

    axis = member_axis()
    other = "vmap" if axis == "map" else "map"
    res["member_axis"] = axis

    def other_pass():
        g = geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm))
        return _ensemble_probs(ens.cfg, ens.params, ens.stats, g, jnp.asarray(px), other).block_until_ready()

    other_pass()  # compile outside the timed rounds
    rounds = interleaved({
        "ensemble_incl_geometry": (None, full_pass),
        f"ensemble_{other}_incl_geometry": (None, other_pass),
        "geometry": (None, lambda: jax.block_until_ready(
            geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm)))),
        "member1": (None, lambda: member_probs(p0, s0, gdev, xdev).block_until_ready()),
    }, rounds=repeats, reps=1, budget_s=budget_s, min_rounds=min(3, repeats))
    res["timed"] = counter.since(m)
    for k, v in rounds.items():
        res[f"{k}_ms"] = stats_ms(v)
    e = ens_members(ens)
    med, mn = np.median(rounds["ensemble_incl_geometry"]), min(rounds["ensemble_incl_geometry"])
    res["hz_median"] = round(1.0 / med, 3)
    res["hz_best"] = round(1.0 / mn, 3)
    res["member1_x10_ms_median"] = round(10 * 1e3 * float(np.median(rounds["member1"])), 1)
    excl = max(1e-6, float(med - np.median(rounds["geometry"])))
    res["ensemble_excl_geometry_ms_median_derived"] = round(1e3 * excl, 1)
    gf = res["flops_per_member"]["useful_gflop"] * e
    res["ensemble_useful_gflops_per_s_median"] = round(gf / excl, 1)
    log(f"{name}: {n} voxels, ensemble {res['ensemble_incl_geometry_ms']}, member1 {res['member1_ms']}")
    return res


def ens_members(ens) -> int:
    import jax

    return int(jax.tree.leaves(ens.params)[0].shape[0])


# ------------------------------------------------------------------------------------- one layer, peers ----
def torch_threads(n: int):
    import torch

    def set_():
        torch.set_num_threads(n)
    return set_


def bench_layer(api, keys, c: int, rounds: int, reps: int, counter: CompileCounter, dense: bool,
                bwd: bool = True, label: str = "", budget_s: float | None = None) -> dict:
    """One submanifold 3x3x3 conv C -> C on these voxels: ftjax's conv_table (every form of
    ftjax.sparse.conv.FORMS: im2col, segment_sum, weight_first; fwd and fwd+bwd; neighbour table prebuilt, its build time reported apart), spconv SubMConv3d (1 torch thread;
    cached and fresh rulebook; fwd+bwd), the dense XLA conv over the bounding grid, torch's dense conv3d; checked
    against each other on the same weights."""
    import jax
    import jax.numpy as jnp

    n = len(keys)
    out = {"voxels": n, "channels": c, "grid": grid_of(keys)}
    rng = np.random.default_rng(0)
    x_np = rng.standard_normal((n, c)).astype(np.float32)
    w_np = (rng.uniform(-1, 1, (27, c, c)) / np.sqrt(27 * c)).astype(np.float32)
    g_np = rng.standard_normal((n, c)).astype(np.float32)

    geom, spec = api.build_geometry(keys, 1)
    cap = spec.capacities[0]
    pc, pb, pm, px = pad_input(cap, keys, x_np)
    table = geom.subm
    pairs = int((np.asarray(table)[:n] < cap).sum())
    out["capacity_rows"] = cap
    out["valid_pairs"] = pairs
    out["neighbours_per_voxel"] = round(pairs / n, 2)
    useful = 2.0 * pairs * c * c
    out["useful_gflop_fwd"] = round(useful / 1e9, 3)
    out["padded27_gflop_fwd"] = round(2.0 * cap * 27 * c * c / 1e9, 3)
    x = jnp.asarray(px)
    w = jnp.asarray(w_np)
    gpad = np.zeros((cap, c), np.float32)
    gpad[:n] = g_np
    g = jnp.asarray(gpad)
    geom_fn = api.geometry_fn(spec)

    contenders = {}
    results = {}
    m = counter.mark()
    from ftjax.sparse.conv import FORMS

    forms = [f for f in FORMS if f != "auto"] + ["submanifold"]
    out["forms"] = forms
    for form in forms:
        f = jax.jit(lambda x, w, t, form=form: api.conv(x, t, w, form))
        y = np.asarray(f(x, w, table))[:n]
        results[form] = y
        contenders[f"ftjax_{form}_fwd"] = (None, lambda f=f: f(x, w, table).block_until_ready())
        if bwd:
            vjp = jax.jit(lambda x, w, t, g, form=form: jax.grad(
                lambda x, w: jnp.sum(api.conv(x, t, w, form) * g), argnums=(0, 1))(x, w))
            dx, dw = vjp(x, w, table, g)
            results[form + "_grad"] = (np.asarray(dx)[:n], np.asarray(dw))
            contenders[f"ftjax_{form}_fwd_bwd"] = (None, lambda v=vjp: jax.block_until_ready(v(x, w, table, g)))
    contenders["ftjax_neighbour_table_build"] = (None, lambda: jax.block_until_ready(
        geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm)).subm))
    geom_fn(jnp.asarray(pc), jnp.asarray(pb), jnp.asarray(pm)).subm.block_until_ready()
    ref = results["im2col"]
    scale = float(np.max(np.abs(ref)))
    out["check"] = {}
    for form in forms:
        if form == "im2col":
            continue
        out["check"][f"{form}_vs_im2col_max_rel"] = float(np.max(np.abs(results[form] - ref)) / scale)
        if bwd:
            a, b = results["im2col_grad"], results[form + "_grad"]
            out["check"][f"{form}_vs_im2col_grad_max_rel"] = max(
                float(np.max(np.abs(a[i] - b[i])) / np.max(np.abs(a[i]))) for i in range(2))

    # spconv ------------------------------------------------------------------------------------------------
    sp = spconv_layer(keys, x_np, w_np, g_np, ref, results.get("im2col_grad"), out, bwd)
    if sp is not None:
        contenders.update(sp)

    # dense over the bounding grid -----------------------------------------------------------------------------
    cells = grid_of(keys)["cells"]
    if dense and cells <= MAX_DENSE_CELLS:
        contenders.update(dense_layer(keys, x_np, w_np, ref, out, c, c))
    elif dense:
        out["dense"] = f"skipped: bounding grid of {cells:,} cells > {MAX_DENSE_CELLS:,}"
    out["warmup"] = counter.since(m)
    m = counter.mark()
    times = interleaved(contenders, rounds, reps, budget_s=budget_s, min_rounds=min(2, rounds))
    out["timed"] = counter.since(m)
    rows = {}
    for k, v in times.items():
        r = stats_ms(v)
        sec = r["median"] / 1e3
        if k.startswith("dense"):
            r["dense_gflops_per_s"] = round(out["dense"]["gflop_fwd"] / sec, 1)
        elif k.endswith("_fwd_bwd"):
            r["useful_gflops_per_s"] = round(3 * useful / sec / 1e9, 1)
        elif k.endswith("_fwd"):
            r["useful_gflops_per_s"] = round(useful / sec / 1e9, 1)
        rows[k] = r
    out["ms"] = rows
    log(f"layer{label}: " + ", ".join(f"{k} {v['median']}" for k, v in rows.items()))
    return out


def spconv_layer(keys, x_np, w_np, g_np, ref, ref_grad, out, bwd):
    """spconv 2.3.8 SubMConv3d contenders (1 torch thread: with 2 its CPU results are wrong), checked against
    ftjax's im2col on the same voxels and weights. Returns {} entries for `interleaved`, or None."""
    try:
        import torch
        import spconv.pytorch as sps
        import spconv.pytorch.ops as spops
    except Exception as e:  # noqa: BLE001
        out["spconv"] = f"not installed (pip install -e .[bench]): {type(e).__name__}"
        return None
    spops.get_current_stream = lambda: 0    # its CPU backward calls torch.cuda.current_stream() otherwise
    torch.set_num_threads(1)
    n, c = x_np.shape
    k = np.asarray(keys, np.int64)
    lo = k.min(0)
    idx = np.concatenate([np.zeros((n, 1), np.int64), k - lo], 1).astype(np.int32)   # (batch, x, y, z)
    shape = (k.max(0) - lo + 1).tolist()
    conv = sps.SubMConv3d(c, c, 3, bias=False, indice_key="subm0")
    # ftjax W[k] with k = (dz+1)*9 + (dy+1)*3 + (dx+1) -> spconv [C_out, dx, dy, dz, C_in] (out[i] sums
    # W[a,b,c] x[i + (a-1, b-1, c-1)] over the index columns)
    wsp = np.ascontiguousarray(w_np.reshape(3, 3, 3, c, c).transpose(4, 2, 1, 0, 3))
    conv.weight.data = torch.from_numpy(wsp)
    conv.eval()
    feats = torch.from_numpy(x_np)
    ind = torch.from_numpy(idx)
    with torch.no_grad():
        t = sps.SparseConvTensor(feats, ind, shape, 1)
        y = conv(t)
    ysp = y.features.numpy()
    # spconv keeps the input order for a submanifold conv
    scale = float(np.max(np.abs(ref)))
    out["check"]["spconv_vs_ftjax_im2col_max_rel"] = float(np.max(np.abs(ysp - ref)) / scale)
    cached = y.indice_dict

    def fwd_cached():
        with torch.no_grad():
            tt = sps.SparseConvTensor(feats, ind, shape, 1, indice_dict=cached)
            conv(tt).features.sum()

    def fwd_fresh():
        with torch.no_grad():
            conv(sps.SparseConvTensor(feats, ind, shape, 1)).features.sum()

    gt = torch.from_numpy(g_np)
    fb_state = {}

    def fwd_bwd():
        f = feats.clone().requires_grad_(True)
        conv.weight.grad = None
        tt = sps.SparseConvTensor(f, ind, shape, 1, indice_dict=cached)
        yy = conv(tt)
        yy.features.backward(gt)
        fb_state["dx"], fb_state["dw"] = f.grad, conv.weight.grad

    ents = {"spconv_1thr_cached_rulebook_fwd": (torch_threads(1), fwd_cached),
            "spconv_1thr_incl_rulebook_fwd": (torch_threads(1), fwd_fresh)}
    if bwd:
        try:
            fwd_bwd()
            dx = fb_state["dx"].numpy()
            # back to ftjax's layout [27, C_in, C_out]
            dw = fb_state["dw"].numpy().transpose(3, 2, 1, 4, 0).reshape(27, c, c)
            if ref_grad is not None:
                out["check"]["spconv_vs_ftjax_grad_max_rel"] = max(
                    float(np.max(np.abs(dx - ref_grad[0])) / np.max(np.abs(ref_grad[0]))),
                    float(np.max(np.abs(dw - ref_grad[1])) / np.max(np.abs(ref_grad[1]))))
            ents["spconv_1thr_cached_rulebook_fwd_bwd"] = (torch_threads(1), fwd_bwd)
        except Exception as e:  # noqa: BLE001
            out["spconv_bwd_error"] = f"{type(e).__name__}: {e}"[:300]
    for _, (s, f) in ents.items():
        s()
        f()
    out["spconv"] = {"version": __import__("spconv").__version__, "torch": torch.__version__, "threads": 1,
                     "patched": "spconv.pytorch.ops.get_current_stream = lambda: 0 (CPU backward)"}
    return ents


def dense_layer(keys, x_np, w_np, ref, out, cin, cout, stride: int = 1, prefix: str = "dense"):
    """Dense 3x3x3 conv over the bounding grid (input zero off the voxels): XLA conv_general_dilated, and torch
    conv3d (oneDNN, 2 threads) when torch is there. For stride 1 the output at the voxels equals the
    submanifold conv (checked)."""
    import jax
    import jax.numpy as jnp

    k = np.asarray(keys, np.int64)
    lo = k.min(0)
    loc = k - lo
    dims = (loc.max(0) + 1).tolist()
    grid = np.zeros([1] + dims + [cin], np.float32)
    grid[0, loc[:, 0], loc[:, 1], loc[:, 2]] = x_np
    w5 = w_np.reshape(3, 3, 3, cin, cout).transpose(2, 1, 0, 3, 4)      # [dx, dy, dz, C_in, C_out] = DHWIO
    gj = jnp.asarray(grid)
    wj = jnp.asarray(np.ascontiguousarray(w5))
    pad = "SAME" if stride == 1 else [(1, 1)] * 3
    f = jax.jit(lambda a, b: jax.lax.conv_general_dilated(a, b, (stride,) * 3, pad,
                                                          dimension_numbers=("NDHWC", "DHWIO", "NDHWC")))
    y = f(gj, wj).block_until_ready()
    info = {"grid_dims": dims, "cells": int(np.prod(dims)), "gflop_fwd": round(
        2.0 * np.prod([-(-d // stride) for d in dims]) * 27 * cin * cout / 1e9, 3)}
    if stride == 1 and ref is not None:
        yv = np.asarray(y)[0, loc[:, 0], loc[:, 1], loc[:, 2]]
        info["xla_dense_vs_sparse_max_rel"] = float(np.max(np.abs(yv - ref)) / np.max(np.abs(ref)))
    ents = {f"{prefix}_xla_conv3d_fwd": (None, lambda: f(gj, wj).block_until_ready(), 1)}
    try:
        import torch

        tg = torch.from_numpy(np.ascontiguousarray(grid[0].transpose(3, 0, 1, 2))[None])   # [1, C, X, Y, Z]
        tw = torch.from_numpy(np.ascontiguousarray(w5.transpose(4, 3, 0, 1, 2)))           # [C_out, C_in, 3,3,3]
        torch.set_num_threads(2)
        with torch.no_grad():
            yt = torch.nn.functional.conv3d(tg, tw, stride=stride, padding=1)
        info["torch_dense_vs_xla_dense_max_rel"] = float(
            np.max(np.abs(yt[0].numpy().transpose(1, 2, 3, 0) - np.asarray(y)[0])) / np.max(np.abs(np.asarray(y))))

        def tfwd():
            with torch.no_grad():
                torch.nn.functional.conv3d(tg, tw, stride=stride, padding=1).sum()
        ents[f"{prefix}_torch_conv3d_2thr_fwd"] = (torch_threads(2), tfwd, 1)
    except ImportError:
        pass
    out[prefix] = info
    return ents


def bench_first_layers(api, ens_cfg, keys, feats, rounds, reps, counter) -> dict:
    """The U-Net's first two layers (submanifold F -> c; stride-2 c -> 2c) on the 10x10x2 map: ftjax sparse
    (the form the model uses, "auto") against the same layers dense over the bounding grid."""
    import jax
    import jax.numpy as jnp
    from ftjax.models.unet import layer_channels

    ch = layer_channels(ens_cfg)
    (f0, c0), (_, c1) = ch["encoder"][0], ch["encoder"][1]
    n = len(keys)
    geom, spec = api.build_geometry(keys, ens_cfg.levels)
    pc, pb, pm, px = pad_input(spec.capacities[0], keys, feats)
    rng = np.random.default_rng(1)
    w0 = (rng.uniform(-1, 1, (27, f0, c0)) / np.sqrt(27 * f0)).astype(np.float32)
    w1 = (rng.uniform(-1, 1, (27, c0, c1)) / np.sqrt(27 * c0)).astype(np.float32)
    x = jnp.asarray(px)
    h_np = rng.standard_normal((spec.capacities[0], c0)).astype(np.float32) * pm[:, None]
    h = jnp.asarray(h_np)
    l0 = jax.jit(lambda x, w, t: api.conv(x, t, w, ens_cfg.conv_form))
    l1 = jax.jit(lambda x, w, t: api.conv(x, t, w, ens_cfg.conv_form))
    m = counter.mark()
    y0 = np.asarray(l0(x, jnp.asarray(w0), geom.subm))[:n]
    l1(h, jnp.asarray(w1), geom.down[0]).block_until_ready()
    out = {"voxels": n, "layer0": f"subm {f0}->{c0}", "layer1": f"stride-2 {c0}->{c1}",
           "level1_voxels": int(np.asarray(geom.counts)[1])}
    ents = {"sparse_layer0_fwd": (None, lambda: l0(x, jnp.asarray(w0), geom.subm).block_until_ready()),
            "sparse_layer1_fwd": (None, lambda: l1(h, jnp.asarray(w1), geom.down[0]).block_until_ready())}
    ents.update(dense_layer(keys, feats, w0, y0, out, f0, c0, 1, "dense_layer0"))
    ents.update(dense_layer(keys, h_np[:n], w1, None, out, c0, c1, 2, "dense_layer1"))
    out["warmup"] = counter.since(m)
    times = interleaved(ents, rounds, reps)
    out["ms"] = {k: stats_ms(v) for k, v in times.items()}
    log("first layers: " + ", ".join(f"{k} {v['median']}" for k, v in out["ms"].items()))
    return out


# ------------------------------------------------------------------------------------------------ training ---
def _train_child(spec_json: str) -> None:
    """Train-step throughput in a fresh process (its own peak RSS; an out-of-memory kill ends only it).
    Prints one JSON line."""
    a = json.loads(spec_json)
    from ftjax.runtime import configure_cpu

    configure_cpu()
    import jax

    import ftjax  # noqa: F401
    counter = CompileCounter()
    scene = dict(np.load(a["scene"]))
    feats = scaled_features(scene)
    out = {"members": a["members"], "batch_cubes": a["batch"]}
    from ftjax.data.batching import cube_data, pad_batch
    from ftjax.data.cubes import reference_cubes

    cubes = reference_cubes(scene["coords"])
    obs = np.zeros(len(feats), np.int8)
    labels = scene["labels"].astype(np.int32)
    datas = [cube_data(scene["keys"], feats, labels, obs, c.indices) for c in cubes]
    sizes = np.array([c.count for c in cubes])
    out["scene_cubes"] = {"rule": "reference (3.2 m, > 150 voxels)", "count": len(cubes),
                          "voxels_median": int(np.median(sizes)), "voxels_max": int(sizes.max())}
    E, B = a["members"], a["batch"]
    order = np.random.default_rng(0).permutation(len(datas))
    batches = []
    for e in range(E):
        pick = [datas[order[(e * B + i) % len(datas)]] for i in range(B)]
        batches.append(pad_batch(pick, B))
    out["cube_capacity"] = int(batches[0].capacity)
    out["rows_per_member_step"] = int(max(b.mask.sum() for b in batches))
    out["rss_before_mib"] = rss_mib()
    step, desc = _ftjax_train_step(a, batches)
    out["impl"] = desc
    m = counter.mark()
    t0 = time.perf_counter()
    loss = step()
    out["first_step_incl_compile_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    step()
    out["second_step_s"] = round(time.perf_counter() - t0, 2)
    out["warmup"] = counter.since(m)
    if hasattr(step, "state"):
        out["trainer_spec_grows"] = step.state.get("grows")
    m = counter.mark()
    ts = timed(step, a["steps"], warmup=0)
    loss = step()
    out["timed"] = counter.since(m)
    out["step_ms"] = stats_ms(ts)
    med, mn = float(np.median(ts)), min(ts)
    out["cubes_per_s_median"] = round(B / med, 2)           # dataset progress (every member sees B cubes a step)
    out["cubes_per_s_best"] = round(B / mn, 2)
    out["member_cubes_per_s_median"] = round(E * B / med, 2)
    out["loss_finite"] = bool(np.all(np.isfinite(np.asarray(loss))))
    out["peak_rss_mib"] = peak_rss_mib()
    print(json.dumps(out), flush=True)


def _ftjax_train_step(a, batches):
    """The project's E-member step (ftjax.train.loop.Trainer.train_step: augmentation, compaction, geometry,
    fwd+bwd, Adam, all members in one jit)."""
    from ftjax.models import UNetConfig
    from ftjax.train.config import TrainConfig
    from ftjax.train.loop import Trainer, init_train_state

    E, B = a["members"], a["batch"]
    cfg = TrainConfig(model=UNetConfig(**a["model"]), members=E, batch_size=B,
                      n_splits=max(2, E))
    state = {"ts": init_train_state(cfg, list(range(E)))}
    tr = Trainer(cfg)

    def step():
        ts, loss, w = tr.train_step(state["ts"], batches)
        state["ts"] = ts
        state["grows"] = getattr(tr, "grows", None)
        return loss

    step.state = state

    return step, "ftjax.train.loop.Trainer.train_step (augmentation on, members by member_axis())"


def run_train_child(scene_path: Path, members: int, batch: int, steps: int, model: dict, timeout: float) -> dict:
    spec = json.dumps({"scene": str(scene_path), "members": members, "batch": batch, "steps": steps,
                       "model": model})
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--_train", spec], capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"members": members, "batch_cubes": batch, "error": f"timed out after {timeout:.0f} s"}
    wall = round(time.perf_counter() - t0, 1)
    lines = [l for l in r.stdout.splitlines() if l.startswith("{")]
    if r.returncode != 0 or not lines:
        return {"members": members, "batch_cubes": batch, "error": f"exit {r.returncode}",
                "stderr_tail": r.stderr[-800:]}
    d = json.loads(lines[-1])
    d["process_wall_s"] = wall
    return d


# ---------------------------------------------------------------------------------------------- cold start ---
def _cold_child(path: str) -> None:
    """First ensemble pass in a fresh process without a persistent compilation cache. Prints one JSON line."""
    t_proc = time.perf_counter()
    from ftjax.runtime import configure_cpu

    configure_cpu()
    import jax
    import jax.numpy as jnp

    import ftjax  # noqa: F401
    counter = CompileCounter()
    assert not jax.config.jax_compilation_cache_dir, "persistent cache must be off"
    api = Api()
    t_import = time.perf_counter() - t_proc
    z = np.load(path)
    keys, feats = z["keys"], z["features"]
    cfg = api.UNetConfig(**json.loads(str(z["model"])))
    t0 = time.perf_counter()
    ens = api.init_ensemble(cfg, int(z["members"]), 0)
    jax.block_until_ready(ens.params)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    geom, spec = api.build_geometry(keys, cfg.levels)
    jax.block_until_ready(geom.subm)
    t_geom = time.perf_counter() - t0
    pc, pb, pm, px = pad_input(spec.capacities[0], keys, feats)
    t0 = time.perf_counter()
    api.ens_mod.ensemble_probs(ens, geom, jnp.asarray(px)).block_until_ready()
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    g, _ = api.build_geometry(keys, cfg.levels)                 # the same (now compiled) host driver
    api.ens_mod.ensemble_probs(ens, g, jnp.asarray(px)).block_until_ready()
    t_second = time.perf_counter() - t0
    print(json.dumps({
        "import_s": round(t_import, 2), "init_ensemble_s": round(t_init, 2),
        "geometry_first_s": round(t_geom, 2), "ensemble_first_call_s": round(t_first, 2),
        "first_result_s": round(t_init + t_geom + t_first, 2),
        "process_to_first_result_s": round(time.perf_counter() - t_proc - t_second, 2),
        "second_pass_s": round(t_second, 3), "compiles": counter.count,
        "compile_s": round(counter.seconds, 2), "peak_rss_mib": peak_rss_mib()}), flush=True)


def run_cold_child(keys, feats, cfg_dict, members, tmpdir: Path, timeout: float) -> dict:
    p = tmpdir / "cold_map.npz"
    np.savez(p, keys=keys, features=feats, model=json.dumps(cfg_dict), members=members)
    env = dict(os.environ)
    env["FTJAX_CACHE_DIR"] = "off"
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--_cold", str(p)], capture_output=True,
                           text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [l for l in r.stdout.splitlines() if l.startswith("{")]
    if r.returncode != 0 or not lines:
        return {"error": f"exit {r.returncode}", "stderr_tail": r.stderr[-800:]}
    d = json.loads(lines[-1])
    d["process_wall_s"] = round(time.perf_counter() - t0, 2)
    d["persistent_cache"] = "off (FTJAX_CACHE_DIR=off, no jax_compilation_cache_dir)"
    return d


# ---------------------------------------------------------------------------------------------------- main ---
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke check: fewer repeats, smaller layer and batches")
    ap.add_argument("--cache-dir", default=os.environ.get("FTJAX_BENCH_CACHE", "~/.cache/ftjax/bench"),
                    help="where the simulated scene's feature cloud is cached")
    ap.add_argument("--seed", type=int, default=1, help="world / drive seed")
    ap.add_argument("--scene-duration", type=float, default=30.0, help="simulated drive, s")
    ap.add_argument("--world-size", type=float, default=24.0, help="square world side, m")
    ap.add_argument("--density", type=float, default=5.0,
                    help="forest object density factor (make_world); 5 gives ~21k voxels in the 10x10x2 m map")
    ap.add_argument("--rebuild-scene", action="store_true")
    ap.add_argument("--scene-only", action="store_true", help="build/load the scene cache and stop")
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument("--channels", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=None, help="timed passes per map (default 7, quick 3)")
    ap.add_argument("--layer-voxels", type=int, default=None, help="single-layer benchmark size (default 50000)")
    ap.add_argument("--train-batch", type=int, default=None, help="cubes per member step (default 64)")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: maps,cold,layer,first,train")
    ap.add_argument("--cpu-devices", type=int, default=None,
                    help="JAX CPU devices (default: as the CLI, ftjax.runtime.configure_cpu(); sets "
                         "FTJAX_CPU_DEVICES for this process and its children)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds of timed repeats per part (default 150, quick 30): the shared box's speed "
                         "varies, so repeats stop early (never below 3 for the maps)")
    return ap.parse_args(argv)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--_build-scene":
        _child_build_scene(argv)
        return
    if argv and argv[0] == "--_train":
        _train_child(argv[1])
        return
    if argv and argv[0] == "--_cold":
        _cold_child(argv[1])
        return
    args = parse_args(argv)
    t_start = time.perf_counter()
    load_start = loadavg()
    if args.scene_only:
        scene, info = load_or_build_scene(args)
        print(json.dumps({"scene": info}))
        return
    if args.cpu_devices:
        os.environ["FTJAX_CPU_DEVICES"] = str(int(args.cpu_devices))
    from ftjax.runtime import configure_cpu

    configured = configure_cpu()         # as the CLI: CPU devices, vector width (no persistent cache here)
    import jax

    import ftjax  # noqa: F401
    counter = CompileCounter()
    skip = set(s for s in args.skip.split(",") if s)
    quick = args.quick
    repeats = args.repeats or (3 if quick else 7)
    layer_n = args.layer_voxels or (12000 if quick else 50000)
    train_b = args.train_batch or (4 if quick else 64)
    args.budget = args.budget or (30.0 if quick else 150.0)
    res = {"bench": "unet", "mode": "quick" if quick else "full", "started": time.strftime("%Y-%m-%d %H:%M:%S"),
           "machine": machine_facts(), "configure_cpu_applied": configured,
           "persistent_compilation_cache": False, "load_average_start": load_start}
    log(f"machine: {res['machine'].get('cpu_model')}, load {load_start}")
    res["matmul_probe_start"] = matmul_probe()
    log(f"matmul probe {res['matmul_probe_start']}")

    scene, info = load_or_build_scene(args)
    res["scene"] = info
    feats_all = scaled_features(scene)
    pos = scene["drive_positions"]
    pose = pos[len(pos) // 2]
    res["pose_m"] = [round(float(v), 3) for v in pose]
    maps = {"10x10x2": crop_box(scene, pose, 5.0, 0.5, 1.5), "20x20x5": crop_box(scene, pose, 10.0, 0.5, 4.5)}
    bench_maps = ["10x10x2"] if quick else ["10x10x2", "20x20x5"]
    res["maps"] = {"crop": "keys in [pose ± half] (x, y) × [pose_z - 0.5 m, pose_z + height - 0.5 m); pose = "
                           "the drive's middle pose", "voxels": {k: int(len(v)) for k, v in maps.items()}}
    log(f"scene {'cached' if info['cached'] else 'built'}: {info['n_voxels']} voxels; maps "
        f"{res['maps']['voxels']}")

    api = Api()
    cfg = api.UNetConfig(levels=5, channels=args.channels, skip="s3", in_features=feats_all.shape[1], classes=2)
    cfg_dict = cfg.to_dict()
    res["model"] = dict(cfg_dict, name=getattr(cfg, "name", "UNet5LMCD"), params=int(api.count_params(cfg)),
                        members=args.members, mode="eval (running BatchNorm statistics), softmax[:, 1]")
    if "maps" not in skip:
        m = counter.mark()
        t0 = time.perf_counter()
        ens = api.init_ensemble(cfg, args.members, 0)
        jax.block_until_ready(ens.params)
        res["model"]["init_s"] = round(time.perf_counter() - t0, 2)
        res["model"]["init_compiles"] = counter.since(m)
        res["ensemble"] = {}
        for name in bench_maps:
            rows = maps[name]
            r = bench_map(api, ens, name, scene["keys"][rows], feats_all[rows], repeats, counter,
                          budget_s=args.budget * (0.35 if name == "10x10x2" else 0.6))
            r["load_average_after"] = loadavg()
            res["ensemble"][name] = r
            res[f"ensemble{args.members}_hz_{name}"] = r["hz_median"]
            res[f"ensemble{args.members}_hz_best_{name}"] = r["hz_best"]
            res[f"ensemble{args.members}_ms_{name}"] = r["ensemble_incl_geometry_ms"]
            res[f"member1_ms_{name}"] = r["member1_ms"]
            res[f"voxels_{name}"] = r["voxels"]
            res[f"voxels_per_level_{name}"] = r["voxels_per_level"]
        for name in maps:
            if name not in bench_maps:
                res[f"ensemble{args.members}_hz_{name}"] = None
                res[f"ensemble{args.members}_note_{name}"] = "skipped in --quick"
        res["ensemble_timing_note"] = (
            "ensemble*_hz = 1 / median of the timed pass: host arrays to device, build_geometry_core (once per "
            "map, shared by all members; spec fixed after the host driver's first build) and the vmapped "
            "ensemble_probs, blocked on the result; *_best from the fastest pass. member1_ms excludes the "
            "geometry (prebuilt). Passes interleaved with the geometry-only and member-only rows.")

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        if quick and "cold" not in skip:
            res["cold_start_10x10x2"] = "skipped in --quick (run without --quick)"
        elif "cold" not in skip:
            log("cold start: fresh process, no persistent compilation cache")
            rows = maps["10x10x2"]
            res["cold_start_10x10x2"] = run_cold_child(scene["keys"][rows], feats_all[rows], cfg_dict,
                                                       args.members, Path(tmp), timeout=300)
            log(f"cold start {res['cold_start_10x10x2']}")

    if "layer" not in skip:
        rows = nearest_rows(scene, pose, layer_n, 0.5, 4.5)     # within the 20x20x5 m map's z band
        log(f"single layer: {len(rows)} voxels, 32 -> 32")
        res["layer_subm3_32"] = bench_layer(api, scene["keys"][rows], 32, rounds=2 if quick else 3,
                                            reps=1 if quick else 2, counter=counter, dense=True,
                                            budget_s=args.budget * 0.3)
        res["layer_subm3_32"]["load_average_after"] = loadavg()
    if "first" not in skip:
        rows = maps["10x10x2"]
        res["first_layers_10x10x2"] = bench_first_layers(api, cfg, scene["keys"][rows], feats_all[rows],
                                                         2 if quick else 3, 1 if quick else 2, counter)
        res["first_layers_10x10x2"]["load_average_after"] = loadavg()

    if "train" not in skip:
        path = Path(info["cache_file"])
        steps = 2 if quick else 3
        r1 = run_train_child(path, 1, train_b, steps, cfg_dict, timeout=480)
        r1["load_average_after"] = loadavg()
        log(f"train 1 member: {r1.get('step_ms')} {r1.get('error', '')}")
        res["train_member1"] = r1
        res["train_cubes_per_s"] = r1.get("cubes_per_s_median")
        if quick:
            res["train_ensemble"] = "skipped in --quick (run without --quick)"
        elif "step_ms" in r1:
            # the ensemble step's batch: 64 (as the one-member step) unless memory or time says less
            b10 = train_b
            est = {}
            try:
                import psutil

                avail = psutil.virtual_memory().available / 2 ** 20
                per = max(1.0, r1["peak_rss_mib"] - r1["rss_before_mib"])
                est["available_mib"] = round(avail)
                est["mib_per_member_at_batch"] = round(per)
            except ImportError:
                avail, per = None, None
            step1 = r1["step_ms"]["median"] / 1e3
            est["step1_s"] = round(step1, 2)
            max_step = args.budget / 4          # warm-up, 2 timed, compile: fit the budget

            def fits(b):
                t_ok = args.members * step1 * b / train_b <= max_step
                m_ok = avail is None or r1["rss_before_mib"] + args.members * per * b / train_b <= 0.6 * avail
                return t_ok and m_ok
            est["batch_64_fits_time"] = bool(args.members * step1 <= max_step)
            est["batch_64_fits_memory"] = bool(avail is None or r1["rss_before_mib"] + args.members * per
                                               <= 0.6 * avail)
            est["rule"] = (f"largest of {train_b}, {train_b // 2}, ... whose estimated step (members × one-member "
                           f"step × b/{train_b}) is <= {max_step:.0f} s and estimated RSS <= 0.6 × available")
            while b10 > 1 and not fits(b10):
                b10 //= 2
            est["batch_chosen"] = b10
            res["train_ensemble_batch_choice"] = est
            r10 = run_train_child(path, args.members, b10, 2, cfg_dict, timeout=600)
            r10["load_average_after"] = loadavg()
            log(f"train {args.members} members: {r10.get('step_ms')} {r10.get('error', '')}")
            res["train_ensemble"] = r10
            res[f"train_cubes_per_s_ensemble{args.members}"] = r10.get("cubes_per_s_median")
            res[f"train_member_cubes_per_s_ensemble{args.members}"] = r10.get("member_cubes_per_s_median")
        res["train_note"] = ("cubes/s = batch cubes / median step time (fwd+bwd+Adam, train mode); for the "
                             "ensemble step every member takes its own batch of that many cubes, so "
                             "member_cubes_per_s = members × cubes_per_s. Each runs in a fresh process "
                             "(its compile is in first_step_incl_compile_s).")

    res["matmul_probe_end"] = matmul_probe()
    res["load_average_end"] = loadavg()
    res["peak_rss_mib"] = peak_rss_mib()
    kids = [v.get("peak_rss_mib") for v in (res.get("train_member1"), res.get("train_ensemble"),
                                             res.get("cold_start_10x10x2")) if isinstance(v, dict)]
    res["peak_rss_children_mib"] = max([k for k in kids if k is not None], default=None)   # their own VmHWM
    res["compiles_total"] = {"count": counter.count, "seconds": round(counter.seconds, 1)}
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    text = json.dumps(res)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(text, flush=True)


if __name__ == "__main__":
    main()
