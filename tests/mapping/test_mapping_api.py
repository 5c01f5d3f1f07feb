"""The public mapping API: integrate (exact vs the OHM oracle, stats, errors, incremental use), local_window, cull."""
import importlib.util

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.mapping import (LAYER_SPEC, MapParams, RayBatch, cull, integrate, local_window, new_map,
                           voxel_table)
from ftjax.mapping.keys import voxel_centre_np

P = MapParams()
P_A = MapParams(ray_length_max=5.0, exclude_origin=True)   # the golden parameter set A


def small_rays(n, seed=0):
    rng = np.random.default_rng(seed)
    o = np.array([0.02, 0.03, 0.6]) + rng.normal(0, 0.05, (n, 3))
    s = np.stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n), rng.normal(0.0, 0.02, n)], 1)
    ret = (rng.random(n) < 0.15).astype(np.uint8)
    return RayBatch(o, s, rng.uniform(0, 40, n).astype(np.float32), ret)


def _ohm_ref(shared):
    path = shared("reference", "ohm_ref.py")
    spec = importlib.util.spec_from_file_location("ohm_ref", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _golden_rays(shared, n=None):
    d = np.loadtxt(shared("data", "ohm_golden", "rays.txt"))
    if n is not None:
        d = d[:n]
    return RayBatch(d[:, :3], d[:, 3:6], d[:, 6], d[:, 7].astype(np.uint8))


def test_exact_matches_ohm_reference_bit_for_bit(shared):
    ref = _ohm_ref(shared)
    rays = _golden_rays(shared, 700)
    m = integrate(new_map(P_A), rays, "exact", batch_size=256)     # batch boundaries must not matter
    t = voxel_table(m)
    Pr = ref.Params(ray_length_max=5.0, exclude_origin=True)
    pts = np.empty((2 * len(rays), 3))
    pts[0::2], pts[1::2] = rays.origins, rays.samples
    vox = ref.integrate_rays(pts, rays.intensity, rays.return_number, Pr)
    keys = sorted(vox, key=lambda k: (k[2], k[1], k[0]))
    assert [tuple(k) for k in t["key"]] == keys
    V = [vox[k] for k in keys]
    f32 = np.float32
    checks = {"occ": [f32(v["occ"]) for v in V], "mean_coord": [v["coord"] for v in V],
              "count": [v["count"] for v in V], "trav": [v["trav"] for v in V], "imean": [v["imean"] for v in V],
              "icov": [v["icov"] for v in V], "hit": [v["hit"] for v in V], "miss": [v["miss"] for v in V],
              "sec_m2": [v["m2"] for v in V], "sec_range_q": [v["rq"] for v in V],
              "sec_count": [v["scount"] for v in V]}
    for name, want in checks.items():
        want = np.asarray(want).astype(t[name].dtype)
        assert np.array_equal(t[name], want), name
    assert np.array_equal(t["cov"], np.asarray([v["S"] for v in V], np.float32))


@pytest.mark.heavy
def test_exact_matches_golden_csv(shared):
    import csv

    rays = _golden_rays(shared)
    t = voxel_table(integrate(new_map(P_A), rays, "exact"))
    with open(shared("data", "ohm_golden", "golden_A_defaults.csv")) as f:
        rows = list(csv.DictReader(f))
    g = {(int(r["gx"]), int(r["gy"]), int(r["gz"])): r for r in rows}
    ours = {tuple(k): i for i, k in enumerate(t["key"])}
    # OHM's iterator skips 2 secondary-only voxels (spec §7.2); every golden voxel is ours, bit for bit
    assert set(g) <= set(ours) and len(ours) - len(g) == 2
    idx = np.array([ours[k] for k in g])
    cols = {"occ": "occ", "mean_coord": "mean_coord", "count": "mean_count", "trav": "traversal",
            "imean": "int_mean", "icov": "int_cov", "hit": "hit", "miss": "miss", "sec_m2": "sec_m2",
            "sec_range_q": "sec_range_mean_q", "sec_count": "sec_count"}
    for ours_name, col in cols.items():
        want = np.array([float(r[col]) for r in g.values()]).astype(t[ours_name].dtype)
        assert np.array_equal(t[ours_name][idx], want), ours_name
    for j in range(6):
        want = np.array([float(r[f"c{j}"]) for r in g.values()], np.float32)
        assert np.array_equal(t["cov"][idx, j], want)


def test_stats_count_nonfinite_rays():
    o = np.array([[0.0, 0.0, 0.5], [np.nan, 0, 0], [0.0, 0.0, 0.5], [0.1, 0.0, 0.5]])
    s = np.array([[0.5, 0.2, 0.1], [1, 1, 1], [0.3, np.inf, 0.0], [0.6, -0.3, 0.2]])
    m = integrate(new_map(P), RayBatch(o, s, np.ones(4, np.float32), np.zeros(4, np.uint8)))
    st = m.stats
    assert (st.rays_in, st.rejected_nonfinite, st.rejected_outside, st.rays_integrated) == (4, 2, 0, 2)
    assert voxel_table(m)["count"].sum() == 2 and st.batches == 1


@pytest.mark.heavy
def test_stats_count_rejected_rays_and_nothing_outside_is_touched():
    box = (-1.0, -1.0, -0.5, 1.0, 1.0, 1.5)
    p = MapParams(clip_box=box)
    o = np.array([[0.0, 0.0, 0.5], [np.nan, 0, 0], [0.0, 0.0, 0.5], [5.0, 5.0, 0.5], [0.0, 0.0, 0.5]])
    s = np.array([[0.5, 0.2, 0.1], [1, 1, 1], [0.3, np.inf, 0.0], [6.0, 5.0, 0.5], [3.0, 0.1, 0.2]])
    rays = RayBatch(o, s, np.ones(5, np.float32), np.zeros(5, np.uint8))
    m = integrate(new_map(p), rays)
    st = m.stats
    assert (st.rays_in, st.rejected_nonfinite, st.rejected_outside, st.rays_integrated) == (5, 2, 1, 2)
    assert st.clipped == 1                      # the last ray leaves the box: clipped, no hit
    t = voxel_table(m)
    c = voxel_centre_np(t["key"], p)
    assert np.all((c >= np.array(box[:3]) - 0.05) & (c <= np.array(box[3:]) + 0.05))
    assert t["count"].sum() == 1


def test_unknown_ordering_and_bad_batch_are_input_errors():
    m = new_map(P)
    with pytest.raises(InputError, match="ordering"):
        integrate(m, small_rays(4), "sequential")
    with pytest.raises(InputError, match="batch_size"):
        integrate(m, small_rays(4), "batched", batch_size=-1)


def test_a_ray_beyond_the_walk_counters_is_an_input_error_before_any_allocation():
    # 240 km along x at 0.1 m: more face crossings than a walk counts (2^21 - 1). OHM's int16 region keys keep
    # every ray within that for 32-voxel regions; 64-voxel regions double the key range. Nothing is allocated.
    p = MapParams(region_dim=64)
    m = new_map(p, block_capacity=4)
    o = np.array([[0.0, 0.0, 0.5], [-120_000.0, 0.0, 0.5]])
    s = np.array([[1.0, 0.2, 0.1], [120_000.0, 0.0, 0.5]])
    with pytest.raises(InputError, match="ray 1 .* ray_length_max"):
        integrate(m, RayBatch(o, s, np.ones(2, np.float32), np.zeros(2, np.uint8)))
    assert m.num_blocks == 0
    clipped = integrate(new_map(MapParams(region_dim=64, ray_length_max=20.0)),
                        RayBatch(o, s, np.ones(2, np.float32), np.zeros(2, np.uint8)))
    assert clipped.stats.rays_integrated == 2 and clipped.stats.clipped == 1


def test_exact_incremental_calls_equal_one_call_and_no_recompile():
    rays = small_rays(300, seed=1)
    one = voxel_table(integrate(new_map(P), rays, "exact", batch_size=256))
    m = new_map(P)
    m = integrate(m, rays.slice(0, 256), "exact", batch_size=256)
    m = integrate(m, rays.slice(256, 300), "exact", batch_size=256)
    assert m.stats.rays_in == 300
    two = voxel_table(m)
    for name in LAYER_SPEC:
        assert np.array_equal(one[name], two[name]), name
    # same shapes again: nothing new to compile
    m2 = integrate(new_map(P), rays.slice(0, 256), "exact", batch_size=256)
    assert m2.stats.compiles == 0


def test_local_window_and_cull():
    m = integrate(new_map(P), small_rays(400, seed=2))
    full = voxel_table(m)
    centre, half = np.array([0.3, -0.2, 0.1]), np.array([0.6, 0.4, 0.3])
    w = local_window(m, centre, half)
    tw = voxel_table(w)
    c = voxel_centre_np(full["key"], P)
    inside = np.all((c >= centre - half) & (c <= centre + half), axis=1)
    assert np.array_equal(tw["key"], full["key"][inside]) and inside.sum() > 20
    for name in LAYER_SPEC:
        assert np.array_equal(tw[name], full[name][inside]), name
    assert w.num_blocks <= m.num_blocks
    # cull: keep voxels within 0.7 m of the centre, capacity unchanged (no recompilation online)
    k = cull(m, centre, 0.7)
    tk = voxel_table(k)
    near = np.sum((c - centre) ** 2, axis=1) <= 0.49
    assert np.array_equal(tk["key"], full["key"][near])
    assert k.block_capacity == m.block_capacity and k.num_blocks <= m.num_blocks
    # the culled map keeps integrating
    k2 = integrate(k, small_rays(50, seed=3))
    assert k2.stats.rays_in == m.stats.rays_in + 50
