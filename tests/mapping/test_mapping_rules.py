"""OHM per-voxel rules (spec §2.2, §3.2-§3.5, §4.1-§4.4, §7.1) and agreement with ohm_ref voxel by voxel."""
import inspect
import types
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftjax.mapping import rules
from ftjax.mapping.params import MapParams

f32 = np.float32
P = MapParams()


def _jit(fn):
    statics = [n for n in ("params", "res") if n in inspect.signature(fn).parameters]
    return jax.jit(fn, static_argnames=statics)


# Jitted rules: eager dispatch would compile every primitive separately (slow on a shared CPU).
J = types.SimpleNamespace(**{n: _jit(getattr(rules, n)) for n in (
    "occupancy_miss", "occupancy_hit", "miss_update", "miss_increment", "cov_hit", "intensity_on_hit",
    "hit_miss_on_hit", "mean_decode", "mean_encode", "mean_update", "secondary_add", "secondary_stats",
    "cholesky_packed", "packed_from_factor")})


def _seq(fn, v0, n):
    out, v = [], jnp.float32(v0)
    for _ in range(n):
        v = fn(v)
        out.append(float(v))
    return np.array(out, np.float32)


def test_worked_miss_and_hit_sequences():
    misses = _seq(lambda v: J.occupancy_miss(v, P), np.inf, 11)
    expect = np.array([-0.200670779, -0.401341558, -0.602012336, -0.802683115, -1.00335383, -1.20402455,
                       -1.40469527, -1.60536599, -1.80603671, -2.0, -2.0], np.float32)
    assert np.array_equal(misses, expect)
    hits = _seq(lambda v: J.occupancy_hit(v, P), np.inf, 3)
    assert np.array_equal(hits, np.array([2.19722438, 3.51099992, 3.51099992], np.float32))
    p7 = MapParams(hit_prob=0.7, clamp_max=10.0)
    hits7 = _seq(lambda v: J.occupancy_hit(v, p7), np.inf, 13)
    assert hits7[0] == f32(0.847297847) and hits7[1] == f32(1.69459569) and hits7[10] == f32(9.32027531)
    assert hits7[11] == hits7[12] == f32(10.0)
    # a miss never clamps at vmax, a hit never clamps at vmin
    assert float(J.occupancy_miss(f32(5.0), P)) == float(f32(5.0) + P.miss_value)
    assert float(J.occupancy_hit(f32(-3.0), P)) == float(f32(-3.0) + P.hit_value)
    # the NDT miss rule is the plain miss below sample_threshold, with the same clamp
    cov = np.zeros(6, np.float32)
    v = jnp.float32(np.inf)
    out = []
    for _ in range(11):
        v, is_miss = J.miss_update(v, cov, np.zeros(3), np.uint32(2), np.zeros(3), np.ones(3), P)
        assert bool(is_miss)
        out.append(float(v))
    assert np.array_equal(np.array(out, np.float32), expect)
    # and on hits the NDT occupancy is (inf ? h : v + h) before the vmax clamp
    _, adj, _ = J.cov_hit(cov, f32(np.inf), np.zeros(3), np.zeros(3), np.uint32(0), P)
    assert float(adj) == float(P.hit_value)


def _hit_chain(params, samples, intensities, centre):
    S = np.zeros(6, np.float32)
    occ, coord, n = f32(np.inf), np.uint32(0), np.uint32(0)
    imean, icov = f32(0), f32(0)
    rows = []
    for z, it in zip(samples, intensities):
        mean = np.asarray(J.mean_decode(coord, params.resolution)) + centre
        imean, icov = (f32(x) for x in J.intensity_on_hit(imean, icov, occ, f32(it), n, params))
        S, adj, reset = J.cov_hit(S, occ, z, mean, n, params)
        S = np.asarray(S)
        occ = f32(min(float(adj), float(params.vmax)))
        n_eff = np.uint32(0) if bool(reset) else n
        coord = np.uint32(J.mean_update(coord, n_eff, z - centre, params.resolution))
        n = np.uint32(n_eff + 1)
        rows.append((S.copy(), imean, icov, occ, n))
    return rows


def test_worked_four_samples_section_3_5():
    centre = np.array([0.05, 0.05, 0.05])
    local = np.array([[0.01, 0.02, -0.03], [-0.02, 0, 0.01], [0.03, -0.01, 0], [0, 0.04, 0.02]])
    rows = _hit_chain(P, centre + local, [10, 30, 20, 25], centre)
    expect_S = [[0.01, 0, 0.01, 0, 0, 0.01],
                [0.01659197, 0.009041989, 0.008254981, -0.01807514, -0.004393911, 0.01015881],
                [0.0213608, -0.002614302, 0.01349678, -0.005708059, -0.01427269, 0.00924643],
                [0.01871833, -0.004658386, 0.01927676, -0.006649846, 0.0009896427, 0.01815952]]
    expect_int = [(10, 1), (20, 100.5), (20, 67), (21.25, 51.8125)]
    expect_occ = [2.197224, 3.511, 3.511, 3.511]
    for (S, im, ic, occ, n), eS, (eim, eic), eocc in zip(rows, expect_S, expect_int, expect_occ):
        np.testing.assert_allclose(S, eS, rtol=2e-6, atol=2e-10)   # the table prints 7 significant digits
        assert im == f32(eim) and ic == f32(eic)
        assert abs(float(occ) - eocc) < 1e-6
    assert rows[-1][4] == 4
    # Row 4 against the closed form of §3.2/§9: N P_N = P_1 + sum_k k/(k+1) d_k d_k^T, d_k taken about the
    # running *quantised* mean, then one Cholesky (float32 rounding of the stored factor only).
    z = centre + local
    coord, acc = np.uint32(0), (0.1 * 0.1) ** 2 * np.eye(3)
    for k in range(4):
        mu = np.asarray(J.mean_decode(coord, 0.1)) + centre
        if k:
            d = z[k] - mu
            acc = acc + k / (k + 1) * np.outer(d, d)
        coord = np.uint32(J.mean_update(coord, np.uint32(k), z[k] - centre, 0.1))
    P_closed = acc / 4
    S_closed = np.asarray(J.cholesky_packed(jnp.asarray(P_closed[[0, 1, 1, 2, 2, 2], [0, 0, 1, 0, 1, 2]])))
    assert np.abs(S_closed - rows[-1][0]).max() < 5e-9
    # about the exact mean instead, the gap is the size of the mean quantisation step (0.1 mm)
    P_exact = np.cov(z.T, bias=True) + (0.1 * 0.1) ** 2 * np.eye(3) / 4
    S_exact = np.asarray(J.cholesky_packed(P_exact[[0, 1, 1, 2, 2, 2], [0, 0, 1, 0, 1, 2]]))
    assert np.abs(S_exact - rows[-1][0]).max() < 1e-4


def test_reinitialisation_resets_covariance_and_intensity_not_occupancy():
    S_old = np.array([0.03, 0.001, 0.02, 0.002, 0.003, 0.025], np.float32)
    z = np.array([0.06, 0.04, 0.05])
    mean = np.array([0.05, 0.05, 0.05])
    occ = f32(-1.9)  # free, below lo(0.2) = -1.386
    S, adj, reset = J.cov_hit(S_old, occ, z, mean, np.uint32(100), P)
    assert bool(reset)
    assert np.array_equal(np.asarray(S), np.array([P.cov_seed, 0, P.cov_seed, 0, 0, P.cov_seed], np.float32))
    assert float(adj) == float(occ + P.hit_value)                       # occupancy keeps its history
    im, ic = J.intensity_on_hit(f32(40.0), f32(3.0), occ, f32(7.0), np.uint32(100), P)
    assert float(im) == 7.0 and float(ic) == 1.0
    h, m = J.hit_miss_on_hit(np.uint32(50), np.uint32(60), S_old, occ, mean, np.uint32(100),
                                 np.zeros(3), z, P)
    assert (int(h), int(m)) == (1, 0)
    # no reset with 99 samples, or when the voxel is not free enough
    for n, v in ((99, -1.9), (100, -1.0)):
        _, _, reset = J.cov_hit(S_old, f32(v), z, mean, np.uint32(n), P)
        assert not bool(reset)
    # the mean restarts too: count 0 makes the sample the new mean
    coord = J.mean_update(np.uint32(0xFFFFFFFF), np.uint32(0), z - mean, 0.1)
    np.testing.assert_allclose(np.asarray(J.mean_decode(coord, 0.1)), z - mean, atol=0.1 / 1023)


@partial(jax.jit, static_argnames="params")
def _build_voxel(samples, centre, params):
    def body(carry, z):
        S, occ, coord, n = carry
        mean = J.mean_decode(coord, params.resolution) + centre
        S, adj, reset = J.cov_hit(S, occ, z, mean, n, params)
        n_eff = jnp.where(reset, jnp.uint32(0), n)
        coord = J.mean_update(coord, n_eff, z - centre, params.resolution)
        occ = jnp.minimum(adj, params.vmax)
        return (S, occ, coord, n_eff + 1), None
    init = (jnp.zeros(6, jnp.float32), jnp.float32(np.inf), jnp.uint32(0), jnp.uint32(0))
    return jax.lax.scan(body, init, samples)[0]


_MISS_P = MapParams(resolution=2.0, hit_prob=0.55, miss_prob=0.45, adaptation_rate=1.0, sensor_noise=0.05)


def _ndt_miss_probabilities(samples, rays):
    """OHM testNdtMiss: fill voxel (0,0,0) of a 2 m map with `samples`, then for each test ray the probability
    of the occupancy *change* of one miss from the same initial state."""
    p = _MISS_P
    centre = np.array([1.0, 1.0, 1.0])
    S, occ, coord, n = _build_voxel(samples, centre, p)
    assert int(n) == len(samples)
    mean = np.asarray(J.mean_decode(coord, 2.0)) + centre
    s = np.array([r[0] for r in rays], float)
    e = np.array([r[1] for r in rays], float)
    k = len(rays)
    args = (jnp.broadcast_to(occ, (k,)), jnp.broadcast_to(S, (k, 6)), np.broadcast_to(mean, (k, 3)),
            jnp.broadcast_to(n, (k,)), s, e)
    new, _ = J.miss_update(*args, p)
    dv = np.asarray(new) - np.asarray(args[0])
    # the increment used by the batched miss phase agrees with the sequential rule
    inc, _ = J.miss_increment(*args, p)
    assert np.array_equal(np.maximum(p.vmin, np.asarray(args[0]) + np.asarray(inc)), np.asarray(new))
    return 1 - 1 / (1 + np.exp(dv.astype(np.float64)))


def _check(rays, prob):
    for (_, _, want, tol), got in zip(rays, prob):
        assert abs(got - want) <= tol, (got, want)


class _OhmRng:
    """OHM's test sample generator: libstdc++ `std::default_random_engine` (minstd_rand0) feeding
    `uniform_real_distribution<double>` (generate_canonical with two 31-bit draws), so the voxel is filled with
    the same samples OHM's Ndt.* tests use."""

    def __init__(self, seed=1153297050):
        self.x = seed % 2147483647 or 1

    def _next(self):
        self.x = (16807 * self.x) % 2147483647
        return self.x

    def uniform(self, a, b):
        r = 2147483646.0
        u = (float(self._next() - 1) + float(self._next() - 1) * r) / (r * r)
        return (b - a) * min(u, np.nextafter(1.0, 0.0)) + a


def test_ndt_miss_planar():
    # OHM Ndt.MissPlanar: res 2, hit 0.55, miss 0.45, a = 1, sigma_s 0.05, 10000 samples on z = 1 in voxel 0.
    g = _OhmRng()
    samples = np.array([(g.uniform(0.01, 1.99), g.uniform(0.01, 1.99), 1.0) for _ in range(10000)])
    # (start, end, expected, tolerance of spec §7.1); measured here: 0.00403, 0.00403, 0.5, 0.49986, 0.5, 0.2462
    rays = [((1, 1, 5), (1, 1, -5), 0.004, 0.001), ((1, 1, -5), (1, 1, 5), 0.004, 0.001),
            ((-5, 1, 0.25), (5, 1, 0.25), 0.5, 0.001), ((1, 5, 1.01), (1, -5, 1.01), 0.5, 0.001),
            ((-5, 1, 2), (5, 1, 1), 0.5, 0.001), ((-5, 1, 2), (5, 1, 0.5), 0.23, 0.02)]
    _check(rays, _ndt_miss_probabilities(samples, rays))


def test_ndt_miss_cylindrical_and_spherical():
    # OHM Ndt.MissCylindrical / MissSpherical (map origin -1 there; here everything is shifted by +1 instead),
    # tolerances of spec §7.1. Measured here: cylinder 0.00403, 0.00403, 0.4341, 0.4989, 0.3079, 0.4334, 0.4969;
    # sphere 0.00403, 0.00403, 0.4750, 0.49994.
    r = 0.3
    g = _OhmRng()
    cyl = []
    for _ in range(10000):
        x, y, z = g.uniform(-0.99, 0.99), g.uniform(-0.99, 0.99), g.uniform(-0.99, 0.99)
        lxy = np.sqrt(x * x + y * y)
        if lxy > 1e-6:
            rad = g.uniform(r - 0.05, r + 0.05)
            x, y = rad * x / lxy, rad * y / lxy
        cyl.append((x, y, z))
    g = _OhmRng()
    sph = []
    for _ in range(10000):
        v = np.zeros(3)
        while v @ v < 1e-6:
            v = np.array([g.uniform(-0.99, 0.99) for _ in range(3)])
        sph.append(v / np.linalg.norm(v) * g.uniform(r - 0.05, r + 0.05))

    def sh(*v):
        return tuple(np.array(v, float) + 1.0)
    down = [(sh(0, 0, 5), sh(0, 0, -5), 0.004, 0.001), (sh(0, 0, -5), sh(0, 0, 5), 0.004, 0.001)]
    cyl_rays = down + [(sh(r, r, 5), sh(r, r, -5), 0.425, 0.01),
                       (sh(1.5 * r, 1.5 * r, -5), sh(2 * r, 2 * r, 5), 0.499, 0.001),
                       (sh(2, -r, 0), sh(-2, -r, 0), 0.312, 0.005), (sh(2, -r, 0.85), sh(-2, -r, 0.85), 0.436, 0.003),
                       (sh(2, 2 * r, 0.85), sh(-2, 2 * r, 0.85), 0.497, 0.001)]
    _check(cyl_rays, _ndt_miss_probabilities(np.array(cyl) + 1.0, cyl_rays))
    sph_rays = down + [(sh(r, r, 5), sh(r, r, -5), 0.469, 0.006),
                       (sh(1.5 * r, 1.5 * r, -5), sh(2 * r, 2 * r, 5), 0.5, 0.001)]
    _check(sph_rays, _ndt_miss_probabilities(np.array(sph) + 1.0, sph_rays))


def test_miss_increment_unobserved_and_clamp():
    inc, is_miss = J.miss_increment(np.full(3, np.inf, np.float32), np.zeros((3, 6), np.float32),
                                        np.zeros((3, 3)), np.zeros(3, np.uint32), np.zeros((3, 3)), np.ones((3, 3)), P)
    assert (np.asarray(inc) == P.miss_value).all() and np.asarray(is_miss).all()


def test_secondary_sample_stats():
    # OHM SecondarySample.Stats: ranges 1.0, 0.9, ..., 0.1 into one voxel.
    m2, rq, cnt = jnp.float32(0), jnp.uint32(0), jnp.uint32(0)
    ranges = [1.0 - 0.1 * i for i in range(10)]
    for r in ranges:
        m2, rq, cnt = J.secondary_add(m2, rq, cnt, r)
    mean, std = (float(x) for x in J.secondary_stats(m2, rq, cnt))
    assert int(cnt) == 10 and int(rq) == 549
    assert abs(mean - 0.549) < 1e-12 and abs(mean - np.mean(ranges)) < 0.01
    assert abs(std - 0.2866) < 5e-4 and abs(std - np.std(ranges)) < 0.01
    # uint16 count wraps, the mean is capped at 65.534 m
    _, rq, cnt = J.secondary_add(jnp.float32(0), jnp.uint32(0), jnp.uint32(65535), 100.0)
    assert int(cnt) == 0


def test_cholesky_round_trip():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(50, 3, 3))
    Pm = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(3)
    P6 = Pm[:, [0, 1, 1, 2, 2, 2], [0, 0, 1, 0, 1, 2]]
    S6 = np.asarray(J.cholesky_packed(P6))
    Lnp = np.linalg.cholesky(Pm)
    np.testing.assert_allclose(S6, Lnp[:, [0, 1, 1, 2, 2, 2], [0, 0, 1, 0, 1, 2]], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(J.packed_from_factor(S6)), P6, rtol=1e-10, atol=1e-12)


def test_rules_match_ohm_ref(ohm_ref):
    """Random voxel histories: every rule equals ohm_ref's (bit-exact float32 / exact counts)."""
    ref_p = ohm_ref.Params()
    rng = np.random.default_rng(0)
    n = 120
    centre = np.array([0.05, 0.05, 0.05])
    S = np.zeros((n, 6), np.float32)
    occ = np.full(n, np.inf, np.float32)
    cnt = np.zeros(n, np.uint32)
    coord = np.zeros(n, np.uint32)
    imean = np.zeros(n, np.float32)
    icov = np.zeros(n, np.float32)
    H = np.zeros(n, np.uint32)
    M = np.zeros(n, np.uint32)
    f_cov = partial(J.cov_hit, params=P)
    f_miss = partial(J.miss_update, params=P)
    f_hm = partial(J.hit_miss_on_hit, params=P)
    f_int = partial(J.intensity_on_hit, params=P)
    f_mu = partial(J.mean_update, res=0.1)
    f_dec = partial(J.mean_decode, res=0.1)
    for it in range(6):
        z = centre + rng.uniform(-0.05, 0.05, (n, 3)) * rng.uniform(0.1, 1, (n, 1))
        s = z + rng.normal(size=(n, 3)) * 2
        inten = rng.uniform(0, 50, n).astype(np.float32)
        mean = np.asarray(f_dec(coord)) + centre
        Sj, adj, reset = (np.asarray(v) for v in f_cov(S, occ, z, mean, cnt))
        hj, mj = (np.asarray(v) for v in f_hm(H, M, S, occ, mean, cnt, s, z))
        ij, cj = (np.asarray(v) for v in f_int(imean, icov, occ, inten, cnt))
        cnt_eff = np.where(reset, 0, cnt).astype(np.uint32)
        coordj = np.asarray(f_mu(coord, cnt_eff, z - centre))
        for i in range(n):
            mref = ohm_ref.sub_voxel_decode(int(coord[i]), 0.1) + centre
            assert np.array_equal(mref, mean[i])
            Sr, ar, rr = ohm_ref.ndt_hit_cov(list(S[i]), occ[i], z[i], mref, int(cnt[i]), ref_p)
            assert np.array_equal(np.array(Sr, np.float32), Sj[i]) and ar == adj[i] and rr == reset[i]
            assert ohm_ref.hitmiss_on_hit(int(H[i]), int(M[i]), list(S[i]), occ[i], mref, int(cnt[i]), s[i], z[i],
                                          ref_p) == (hj[i], mj[i])
            assert ohm_ref.intensity_on_hit(imean[i], icov[i], occ[i], inten[i], int(cnt[i]), ref_p) == (ij[i], cj[i])
            assert ohm_ref.sub_voxel_update(int(coord[i]), int(cnt_eff[i]), z[i] - centre, 0.1) == coordj[i]
        S, H, M, imean, icov, coord = Sj, hj, mj, ij, cj, coordj
        occ = np.minimum(adj, P.vmax).astype(np.float32)
        cnt = cnt_eff + np.uint32(1)
        mean = np.asarray(f_dec(coord)) + centre
        s2 = centre + rng.normal(size=(n, 3))
        e2 = centre + rng.normal(size=(n, 3)) * rng.uniform(0, 1, (n, 1))
        oj, mj2 = (np.asarray(v) for v in f_miss(occ, S, mean, cnt, s2, e2))
        for i in range(n):
            assert ohm_ref.ndt_miss(occ[i], list(S[i]), mean[i], int(cnt[i]), s2[i], e2[i], ref_p) == (oj[i], mj2[i])
        if it % 3 == 2:
            occ = oj
    # secondary samples
    m2, rq, sc = np.zeros(n, np.float32), np.zeros(n, np.uint32), np.zeros(n, np.uint32)
    for _ in range(5):
        r = rng.uniform(0, 3, n)
        m2j, rqj, scj = (np.asarray(v) for v in J.secondary_add(m2, rq, sc, r))
        for i in range(n):
            assert ohm_ref.secondary_add(m2[i], int(rq[i]), int(sc[i]), r[i]) == (m2j[i], rqj[i], scj[i])
        m2, rq, sc = m2j, rqj, scj
