"""`apply_exact` (OHM CPU ordering, spec §2.3/§2.5) against OHM's golden output and ohm_ref.integrate_rays.

The storage here is a test-local one (sorted unique keys -> 0..V-1); the real block storage belongs to the map
state. Shapes are padded to fixed buckets (rays to 512s, capacity to powers of two) so few jit compiles happen.
"""
import math

import jax
import numpy as np
import pytest

from ftjax.mapping.exact import apply_exact
from ftjax.mapping.filters import filter_rays
from ftjax.mapping.keys import point_to_key_np
from ftjax.mapping.layers import LAYER_SPEC, empty_layers
from ftjax.mapping.params import MapParams
from ftjax.mapping.walk import walk_rays, walk_steps_needed_np

_filter = jax.jit(filter_rays, static_argnames="params")
# Parameter set A (spec §7.2: ohmpop defaults, 5 m clipping, exclude-origin) and B (ForestTrav yaml, no clip).
P_A = MapParams(resolution=0.1, ray_length_max=5.0, exclude_origin=True)
P_B = MapParams(hit_prob=0.7, clamp_max=10.0)
GOLDEN_SHAPES = dict(max_steps=128, n_pad=5632, capacity=65536)  # one walk bucket for the golden file


def _pad_rays(o, s, it, rn, n_pad):
    k = n_pad - len(o)
    nan = np.full((k, 3), np.nan)
    return (np.concatenate([o, nan]), np.concatenate([s, nan]), np.concatenate([it, np.zeros(k, np.float32)]),
            np.concatenate([rn, np.zeros(k, np.uint8)]))


def run_exact(o, s, it, rn, params, max_steps=None, batches=1, n_pad=512, capacity=4096):
    """Test driver: filter, key, walk and index N rays, then apply_exact batch by batch.
    Rays are padded to a multiple of n_pad and the capacity to >= `capacity`, so tests share compilations.
    Returns (keys [V, 3], layers as numpy, last_exit)."""
    n = len(o)
    it = np.asarray(it, np.float32)
    rn = np.asarray(rn, np.uint8)
    bounds = np.linspace(0, n, batches + 1).astype(int)
    prepared, all_keys = [], []
    for b0, b1 in zip(bounds[:-1], bounds[1:]):
        n_b = max(n_pad, int(math.ceil((b1 - b0) / n_pad)) * n_pad)
        bo, bs, bi, br = _pad_rays(o[b0:b1], s[b0:b1], it[b0:b1], rn[b0:b1], n_b)
        filt = jax.tree.map(np.asarray, _filter(bo, bs, params=params))
        ks, vs = point_to_key_np(filt.start, params)
        ke, ve = point_to_key_np(filt.end, params)
        rv = filt.valid & vs & ve
        need = int(walk_steps_needed_np(ks, ke)[rv].max()) if rv.any() else 1
        M = max_steps or 1 << max(3, math.ceil(math.log2(need)))
        w = jax.tree.map(np.asarray, walk_rays(filt.start, filt.end, ks, ke, params.resolution, M,
                                               params.exclude_origin, ~filt.clipped_end, ray_valid=rv,
                                               region_dim=params.region_dim))
        assert not w.overflow.any()
        sk, sv = point_to_key_np(bs, params)
        hit_ok = filt.valid & ve & ~filt.clipped_end
        sec_ok = (br > 0) & sv
        d = bs - bo
        sec_range = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])
        prepared.append((filt, w, ke, hit_ok, sk, sec_ok, bi, br, sec_range))
        all_keys += [w.keys[w.valid], ke[hit_ok], sk[sec_ok]]
    uk = np.unique(np.concatenate(all_keys), axis=0)
    cap = max(capacity, 1 << math.ceil(math.log2(len(uk))))
    lut = {tuple(k): i for i, k in enumerate(uk)}

    def index(keys, mask):
        out = np.full(mask.shape, -1, np.int32)
        out[mask] = [lut[tuple(k)] for k in keys[mask]]
        return out

    layers = empty_layers(cap)
    last_exit = 0.0
    for filt, w, ke, hit_ok, sk, sec_ok, bi, br, sec_range in prepared:
        layers, last_exit = apply_exact(layers, filt, w, index(w.keys, w.valid), ke, index(ke, hit_ok), bi, br,
                                        index(sk, sec_ok), np.where(sec_ok, sec_range, 0.0), last_exit, params)
    layers = jax.tree.map(lambda a: np.asarray(a)[:len(uk)], layers)
    return uk, layers, float(last_exit)


def _ref_arrays(vox, keys):
    def col(name, dtype):
        return np.array([vox[tuple(k)][name] for k in keys], dtype)
    return dict(occ=col("occ", np.float32), mean_coord=col("coord", np.uint32), count=col("count", np.uint32),
                cov=np.array([vox[tuple(k)]["S"] for k in keys], np.float32), imean=col("imean", np.float32),
                icov=col("icov", np.float32), hit=col("hit", np.uint32), miss=col("miss", np.uint32),
                trav=col("trav", np.float32), sec_m2=col("m2", np.float32), sec_range_q=col("rq", np.uint32),
                sec_count=col("scount", np.uint32))


def _ref_params(ohm_ref, p: MapParams):
    return ohm_ref.Params(resolution=p.resolution, hit_prob=p.hit_prob, miss_prob=p.miss_prob, vmin=p.clamp_min,
                          vmax=p.clamp_max, ray_length_max=p.ray_length_max, ndt_tm=p.ndt_tm,
                          exclude_origin=p.exclude_origin)


def _assert_same_as_ref(ohm_ref, o, s, it, rn, p, **kw):
    rays = [x for pair in zip(o, s) for x in pair]
    vox = ohm_ref.integrate_rays(rays, list(np.asarray(it, np.float32)), list(rn), _ref_params(ohm_ref, p))
    keys, L, _ = run_exact(o, s, it, rn, p, **kw)
    assert {tuple(k) for k in keys} == set(vox)
    ref = _ref_arrays(vox, keys)
    for name, want in ref.items():
        got = getattr(L, name)
        same = (got == want) | (np.isnan(got) & np.isnan(want)) if got.dtype.kind == "f" else got == want
        assert same.all(), (name, np.flatnonzero(~same.reshape(len(keys), -1).all(1))[:5])
    return keys, L, ref


def _forest_scene(rng, n_rays, n_poses=5):
    """Rays from a few sensor poses onto a small ground patch, a trunk and a permeable bush, with dual returns
    (dense enough that many voxels collect >= 3 samples, so the NDT miss rule and the hit/miss rule run)."""
    ang = rng.uniform(0, 2 * np.pi, n_poses)
    rad = rng.uniform(1.2, 1.7, n_poses)
    poses = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0.5, 0.8, n_poses)], 1)
    o = poses[rng.integers(0, n_poses, n_rays)]
    kind = rng.uniform(size=n_rays)
    s = np.stack([rng.uniform(-0.5, 0.5, n_rays), rng.uniform(-0.5, 0.5, n_rays),
                  rng.normal(0.0, 0.004, n_rays)], 1)                                  # ground
    trunk = kind < 0.25
    a = rng.uniform(0, 2 * np.pi, trunk.sum())
    s[trunk] = np.stack([0.25 + 0.08 * np.cos(a), 0.25 + 0.08 * np.sin(a), rng.uniform(0, 0.6, len(a))], 1)
    bush = (kind >= 0.25) & (kind < 0.45)
    s[bush] = np.stack([rng.uniform(-0.4, -0.1, bush.sum()), rng.uniform(0.1, 0.4, bush.sum()),
                        rng.uniform(0.0, 0.4, bush.sum())], 1)
    it = rng.uniform(0, 60, n_rays).astype(np.float32)
    rn = np.zeros(n_rays, np.uint8)
    # dual returns: the next ray starts at the previous (bush) sample and continues along the same direction
    dual = np.flatnonzero(bush[:-1] & (rng.uniform(size=n_rays - 1) < 0.4))
    dual = dual[np.diff(np.concatenate([[-2], dual])) > 1]
    d = s[dual] - o[dual]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o[dual + 1], s[dual + 1], rn[dual + 1] = s[dual], s[dual] + d * rng.uniform(0.05, 0.4, (len(dual), 1)), 1
    return o, s, it, rn


# ----------------------------------------------------------------------------------------------------------
def test_golden_A_defaults(shared):
    rays = np.loadtxt(shared("data", "ohm_golden", "rays.txt"))
    o, s, it, rn = rays[:, :3], rays[:, 3:6], rays[:, 6].astype(np.float32), rays[:, 7].astype(np.uint8)
    keys, L, _ = run_exact(o, s, it, rn, P_A, **GOLDEN_SHAPES)
    G = np.genfromtxt(shared("data", "ohm_golden", "golden_A_defaults.csv"), delimiter=",", names=True)
    gk = np.stack([G["gx"], G["gy"], G["gz"]], 1).astype(np.int64)
    lut = {tuple(k): i for i, k in enumerate(keys)}
    gi = np.array([lut.get(tuple(k), -1) for k in gk])
    assert (gi >= 0).all()
    # OHM's iterator skips voxels touched only by the secondary-sample mapper in chunks whose first_valid_index
    # was never set (spec §1.3/§7.2): exactly two such voxels, which we store and OHM does not list.
    extra = np.setdiff1d(np.arange(len(keys)), gi)
    assert len(extra) == 2
    assert (L.occ[extra] == np.inf).all() and (L.count[extra] == 0).all() and (L.sec_count[extra] > 0).all()
    # Tolerance: none. Every layer of every voxel is bit-identical to OHM (float32 compared as float32).
    cols = dict(occ="occ", mean_coord="mean_coord", count="mean_count", trav="traversal", imean="int_mean",
                icov="int_cov", hit="hit", miss="miss", sec_m2="sec_m2", sec_range_q="sec_range_mean_q",
                sec_count="sec_count")
    for name, gname in cols.items():
        got = getattr(L, name)[gi]
        want = G[gname].astype(got.dtype) if got.dtype.kind == "f" else G[gname].astype(np.int64)
        assert np.array_equal(got.astype(want.dtype), want), name
    for k in range(6):
        assert np.array_equal(L.cov[gi, k], G[f"c{k}"].astype(np.float32)), f"c{k}"


def test_param_set_B_random_scene_matches_ohm_ref(ohm_ref):
    # ForestTrav yaml probabilities (hit 0.7, clamp [-2, 10]), no clipping, no exclude-origin.
    rng = np.random.default_rng(11)
    o, s, it, rn = _forest_scene(rng, 700)
    p = P_B
    keys, L, ref = _assert_same_as_ref(ohm_ref, o, s, it, rn, p, max_steps=64)
    assert (L.count >= 3).sum() > 30 and (L.sec_count > 0).sum() > 10 and (L.miss > 0).any()
    assert (L.hit[L.count >= 3] < L.count[L.count >= 3]).any()  # the NDT-TM hit/miss rule declined some hits
    # two batches give the same map (CPU order does not depend on batch boundaries)
    keys2, L2, _ = run_exact(o, s, it, rn, p, max_steps=64, batches=2)
    assert np.array_equal(keys, keys2)
    for name in LAYER_SPEC:
        assert np.array_equal(getattr(L, name), getattr(L2, name)), name


def test_dynamic_scene_reinitialisation_matches_ohm_ref(ohm_ref):
    # A wall at x = 1.0 seen 150 times, removed (rays pass through to x = 2.0 and erode it below lo(0.2)),
    # then put back: its voxels re-initialise covariance and intensity at the next hit (n >= 100, v < -1.386).
    rng = np.random.default_rng(4)
    n1, n2, n3 = 150, 60, 40
    o = np.tile([[0.05, 0.05, 0.05]], (n1 + n2 + n3, 1))
    wall = np.stack([np.full(n1 + n2 + n3, 1.02), rng.uniform(0.0, 0.1, n1 + n2 + n3),
                     rng.uniform(0.0, 0.1, n1 + n2 + n3)], 1)
    s = wall.copy()
    s[n1:n1 + n2, 0] = 2.02
    it = np.concatenate([rng.normal(20, 3, n1), rng.normal(20, 3, n2), rng.normal(50, 3, n3)]).astype(np.float32)
    rn = np.zeros(len(o), np.uint8)
    keys, L, _ = _assert_same_as_ref(ohm_ref, o, s, it, rn, P_B, max_steps=64)
    wall_vox = np.flatnonzero(keys[:, 0] == 10)
    assert len(wall_vox) == 1
    i = wall_vox[0]
    assert L.count[i] < n1 + n3          # the mean count restarted at the re-initialisation
    assert L.count[i] <= n3 and L.hit[i] <= L.count[i]
    assert abs(float(L.imean[i]) - 50) < 5   # intensity statistics restarted too


def test_traversal_through_and_into():
    # OHM Traversal.*: chord of the ray in voxel (0,0,0) = [0, 0.1]^3.
    p = P_B  # traversal does not depend on the probabilities; shares the compilation
    res = p.resolution
    c = 0.05
    rays = [((c, c, -0.25), (c, c, 0.35), res), ((-0.15, -0.15 + 1e-9, c), (0.25, 0.25 + 1e-9, c), res * 2 ** 0.5),
            ((-0.15, -0.15 + 2e-9, -0.15 + 1e-9), (0.25, 0.25 + 2e-9, 0.25 + 1e-9), res * 3 ** 0.5),
            ((c, c, -0.25), (c, c, c), res / 2), ((-0.15, -0.15 + 1e-9, c), (c, c, c), res / 2 * 2 ** 0.5),
            ((-0.15, -0.15 + 2e-9, -0.15 + 1e-9), (c, c, c), res / 2 * 3 ** 0.5)]
    for start, end, chord in rays:
        keys, L, _ = run_exact(np.array([start]), np.array([end]), [1.0], [0], p, max_steps=64)
        i = np.flatnonzero((keys == 0).all(1))[0]
        assert abs(float(L.trav[i]) - chord) < 1e-3, (start, end, float(L.trav[i]), chord)


def test_dual_return_with_exclude_origin():
    # OHM SecondarySample.DualReturnRay / ExcludeOrigin.
    p = P_A  # rays shorter than 5 m: the clipping of set A does not apply; shares the golden compilation
    o = np.array([[0.05, 0.05, 0.05], [1.05, 0.05, 0.05]])
    s = np.array([[1.05, 0.05, 0.05], [2.05, 0.05, 0.05]])
    keys, L, _ = run_exact(o, s, [5.0, 7.0], [0, 1], p, **GOLDEN_SHAPES)
    occ = {k[0]: L.occ[i] for i, k in enumerate(keys)}
    assert 0 not in occ or occ[0] == np.inf
    assert occ[10] == p.hit_value and occ[20] == p.hit_value
    assert all(occ[x] == p.miss_value for x in list(range(1, 10)) + list(range(11, 20)))
    j = np.flatnonzero(keys[:, 0] == 20)[0]
    # |end - start| = 0.99999999999999978 m: OHM truncates the mean to whole mm -> 999
    assert L.sec_count[j] == 1 and L.sec_range_q[j] == int((2.05 - 1.05) * 1000) == 999 and L.sec_m2[j] == 0


def test_clipped_ray_end_is_free_and_plain_occupancy_mode():
    p = MapParams(ndt=False, ndt_tm=False, ray_length_max=0.5)
    o = np.array([[0.05, 0.05, 0.05]] * 3)
    s = np.array([[0.45, 0.05, 0.05], [0.45, 0.05, 0.05], [3.0, 0.05, 0.05]])
    keys, L, _ = run_exact(o, s, [1, 2, 3], [0, 0, 0], p, max_steps=16)
    occ = {k[0]: float(L.occ[i]) for i, k in enumerate(keys)}
    cnt = {k[0]: int(L.count[i]) for i, k in enumerate(keys)}
    m, h = p.miss_value, p.hit_value
    assert occ[4] == float(np.minimum(h + h, p.vmax).astype(np.float32) + m)  # 2 hits, then the clipped pass
    assert cnt[4] == 2
    assert occ[5] == float(m) and cnt[5] == 0                               # clipped end voxel: free, no hit
    assert occ[0] == float(np.float32(np.float32(m + m) + m))
    assert 6 not in occ                                                     # nothing beyond 0.5 m
    assert (L.hit == 0).all() and (L.cov == 0).all()


def test_map_clip_box():
    # OHM Map.ClipBox: res 0.2, box [-1, 2]^3, plain occupancy mapper.
    p = MapParams(resolution=0.2, ndt=False, ndt_tm=False, clip_box=(-1.0, -1.0, -1.0, 2.0, 2.0, 2.0))
    half = 0.1

    def overlaps_box(keys):
        c = (keys + 0.5) * 0.2
        return np.all((c + half >= -1.0) & (c - half <= 2.0), axis=1)

    o = np.array([[-2.0, 0, 0], [0, -2, 0], [0, 0, 3]])
    s = np.array([[3.0, 0, 0], [0, 3, 0], [0, 0, -2]])
    keys, L, _ = run_exact(o, s, [0, 0, 0], [0, 0, 0], p, max_steps=64)
    assert len(keys) > 0 and (L.occ < p.threshold_value).all() and overlaps_box(keys).all()
    keys, L, _ = run_exact(o, np.zeros((3, 3)), [0, 0, 0], [0, 0, 0], p, max_steps=64)
    target = (keys == 0).all(axis=1)
    assert target.sum() == 1 and L.occ[target][0] >= p.threshold_value
    assert (L.occ[~target] < p.threshold_value).all() and overlaps_box(keys).all()


def test_stale_last_exit_traversal_quirk():
    # A ray that walks nothing (start and end in one voxel) adds |z - s| - (previous ray's last exit range) to its
    # sample voxel's traversal, as OHM's RayMapperNdt does (spec §4.3). The carried value crosses batches.
    o = np.array([[0.05, 0.05, 0.05], [3.01, 3.01, 3.01]])
    s = np.array([[1.05, 0.05, 0.05], [3.02, 3.02, 3.03]])
    for batches in (1, 2):
        keys, L, last_exit = run_exact(o, s, [1, 1], [0, 0], P_B, max_steps=64, batches=batches)
        j = np.flatnonzero((keys == 30).all(axis=1))[0]
        d = s[1] - o[1]
        want = np.float32(np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]) - last_exit)
        assert abs(last_exit - 0.95) < 1e-12
        assert L.trav[j] == want and want < 0
