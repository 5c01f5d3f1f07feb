"""OHM's per-voxel update rules as elementwise jnp functions (`spec/mapping.md` §2.2, §3.2-§3.4, §4.1-§4.4).

Every function takes one voxel's state and one ray and broadcasts over any leading axes (no vmap needed):
scalars per voxel are `[...]`, the covariance factor is `[..., 6]`, positions are `[..., 3]`. Precision is
OHM's CPU path (as `../shared/reference/ohm_ref.py`): float64 where OHM computes in double (geometry, NDT
likelihoods, the covariance QR), float32 where OHM stores or computes in float (occupancy, intensity, factor,
traversal, secondary m2). Products that feed an add and all divisions go through `params.no_fma` / `fdiv` so
XLA's contraction and reciprocal rewrites cannot change a bit.

Layer dtypes follow `ftjax.mapping.layers.LAYER_SPEC` (uint32 counts; uint16 secondary fields held in uint32).

Closed forms for an order-free batched hit phase (spec §9), all with k the per-voxel sample index:
  * occupancy after k hits from v0 (no miss in between): `min(vmax, base + k*h)` up to float rounding, with
    base = 0 for an unobserved voxel (+inf) and v0 otherwise; the sequential rule adds h and clamps each time.
  * mean (no quantisation): prefix sums of samples; OHM re-quantises after every sample (`mean_update`).
  * covariance: with d_k = z_k - mu_k (mu_k the running mean before sample k) and P_k = L_k L_k^T,
        (k+1) P_{k+1} = k P_k + k/(k+1) d_k d_k^T     =>     N P_N = n0 P_n0 + sum_{k=n0}^{N-1} k/(k+1) d_k d_k^T,
    then `cholesky_packed` (P_1 = seed^2 I at the first sample or after a re-initialisation).
  * intensity: with e_k = k c_k (c the stored "cov"), e_{k+1} = e_k + delta_k^2/(k+1), delta_k = mean_k - i_k,
    and mean_{k+1} = (k mean_k + i_k)/(k+1); at a reset (k = 0) mean = i, c = initial_intensity_cov.
  * secondary samples: Welford; a Chan merge of (n_a, mean_a, M2_a) and (n_b, mean_b, M2_b) is
    n = n_a+n_b, mean = mean_a + (mean_b-mean_a) n_b/n, M2 = M2_a + M2_b + (mean_b-mean_a)^2 n_a n_b/n, but OHM
    truncates the stored mean to whole mm after every sample (`secondary_add`), so bit parity needs the scan.
  * re-initialisation can only fire on a group's first sample when h > -vmin + reinit_value (spec §9).
  * the NDT-TM hit/miss rule (`hit_miss_on_hit`) needs the covariance before each sample: sequential.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ftjax.mapping.params import MapParams, fdiv, no_fma, stack_columns

F32 = jnp.float32
F64 = jnp.float64
_INF32 = np.float32(np.inf)


def _f32(x):
    return jnp.asarray(x).astype(F32)


def _dot3(a, b):
    """((a0*b0 + a1*b1) + a2*b2), each product rounded (OHM's glm::dot)."""
    s = no_fma(a[..., 0] * b[..., 0]) + no_fma(a[..., 1] * b[..., 1])
    return s + no_fma(a[..., 2] * b[..., 2])


def _needs_reinit(occ, count, params: MapParams):
    """OHM's covariance/intensity re-initialisation test: n == 0, or a free voxel (v < thr) with n >= count."""
    return (count == 0) | ((occ < params.reinit_value) & (count >= params.reinit_count))


# ---------------------------------------------------------------------------------------------------------
# Plain occupancy mapper (§2.2)
# ---------------------------------------------------------------------------------------------------------
def occupancy_miss(occ, params: MapParams):
    """occ [...] float32 -> float32: `(occ==inf ? m : occ+m)`, then max with vmin (a miss never clamps at vmax)."""
    occ = _f32(occ)
    v = jnp.where(occ == _INF32, params.miss_value, occ + params.miss_value)
    return jnp.maximum(v, params.vmin)


def occupancy_hit(occ, params: MapParams):
    """occ [...] float32 -> float32: `(occ==inf ? h : occ+h)`, then min with vmax (a hit never clamps at vmin)."""
    occ = _f32(occ)
    v = jnp.where(occ == _INF32, params.hit_value, occ + params.hit_value)
    return jnp.minimum(v, params.vmax)


# ---------------------------------------------------------------------------------------------------------
# Voxel mean (§3.3): 10 bits per axis
# ---------------------------------------------------------------------------------------------------------
def mean_decode(coord, res: float):
    """coord [...] uint32 packed -> local offset [..., 3] float64, m, in [-res/2, res/2] (bit 31 ignored)."""
    coord = jnp.asarray(coord).astype(jnp.uint32)
    q = jnp.stack([(coord >> (10 * a)) & 1023 for a in range(3)], axis=-1)
    mres = res / 1023.0
    # never: coord is loaded data; keeps q*mres rounded before "- res/2" (see params.no_fma).
    never = (coord == np.uint32(0x7FFFFFFF))[..., None]
    return no_fma(q.astype(F64) * mres, never) - 0.5 * res


def mean_encode(local, res: float):
    """local [..., 3] float64, m -> packed uint32 (`q = floor((u + res/2)/(res/1023) + 0.5)` clamped, | bit 31)."""
    local = jnp.asarray(local, F64)
    mres = res / 1023.0
    q = jnp.floor(fdiv(local + 0.5 * res, mres) + 0.5)
    q = jnp.clip(q, 0, 1023).astype(jnp.uint32)
    return q[..., 0] | (q[..., 1] << 10) | (q[..., 2] << 20) | np.uint32(1 << 31)


def mean_update(coord, count, local, res: float):
    """One sample into the quantised mean: m <- m + (local - m)/(count+1), re-encoded.

    coord [...] uint32, count [...] uint32 (samples before this one, 0 after a reset), local [..., 3] float64
    (sample minus voxel centre, m) -> new coord [...] uint32. The caller sets the count to count+1.
    """
    m = mean_decode(coord, res)
    w = fdiv(1.0, jnp.asarray(count).astype(F64) + 1.0)[..., None]
    return mean_encode(m + no_fma((jnp.asarray(local, F64) - m) * w), res)


# ---------------------------------------------------------------------------------------------------------
# NDT likelihoods (§3.4) and the miss rule
# ---------------------------------------------------------------------------------------------------------
def _solve_lower(S, y):
    """x = L^-1 y for L = [[S0,0,0],[S1,S2,0],[S3,S4,S5]]; S [..., 6] float64, y [..., 3] float64."""
    x0 = fdiv(y[..., 0], S[..., 0])
    x1 = fdiv(y[..., 1] - no_fma(S[..., 1] * x0), S[..., 2])
    x2 = fdiv((y[..., 2] - no_fma(S[..., 3] * x0)) - no_fma(S[..., 4] * x1), S[..., 5])
    return jnp.stack([x0, x1, x2], axis=-1)


def sample_likelihoods(cov, sensor, sample, mean_pos, params: MapParams):
    """(p_V, p_Z) of §3.4, float64 [...]: the Gaussian's density at the ray line's densest point x_ML, and
    the sensor-noise likelihood that x_ML is the ray's own sample. NaN where the factor is singular.

    cov [..., 6] float32 factor S; sensor, sample, mean_pos [..., 3] float64, m.
    """
    S = jnp.asarray(cov).astype(F64)
    sensor = jnp.asarray(sensor, F64)
    sample = jnp.asarray(sample, F64)
    mean_pos = jnp.asarray(mean_pos, F64)
    ray = sample - sensor
    l = fdiv(ray, jnp.sqrt(_dot3(ray, ray))[..., None])
    a = _solve_lower(S, l)
    b = _solve_lower(S, sensor - mean_pos)
    t = fdiv(-_dot3(a, b), _dot3(a, a))
    x_ml = no_fma(l * t[..., None]) + sensor
    z = _solve_lower(S, x_ml - mean_pos)
    p_voxel = jnp.where(jnp.all(jnp.isfinite(z), axis=-1), jnp.exp(-0.5 * _dot3(z, z)), jnp.nan)
    var = float(params.sensor_var)
    dd = x_ml - sample
    p_sample = jnp.where(jnp.all(jnp.isfinite(dd), axis=-1), jnp.exp(fdiv(-0.5 * _dot3(dd, dd), var)), jnp.nan)
    return p_voxel, p_sample


def _ndt_miss_log(occ, cov, mean_pos, count, start, end, params: MapParams):
    """(increment float32 [...] (<= 0, -inf possible, 0 for NaN), is_miss [...] bool, plain [...] bool)."""
    occ = _f32(occ)
    count = jnp.asarray(count)
    plain = (occ == _INF32) | (count < params.sample_threshold)
    pv, ps = sample_likelihoods(cov, start, end, mean_pos, params)
    sf = 0.5 * float(params.adaptation)
    prod = no_fma(pv * (1.0 - ps))
    pu = 0.5 - no_fma(sf * prod)
    lo = _f32(jnp.log(fdiv(pu, 1.0 - pu)))
    inc = jnp.where(pu != pu, F32(0.0), jnp.where((pu > 0.0) & (pu < 1.0), lo, F32(-np.inf)))
    is_miss = plain | (prod < sf)
    return jnp.where(plain, params.miss_value, inc), is_miss, plain


def miss_update(occ, cov, mean_pos, count, start, end, params: MapParams):
    """Sequential miss of a voxel the ray s->z passes through (`calculateMissNdt` + clamp), NDT or plain.

    occ [...] float32, cov [..., 6] float32, mean_pos [..., 3] float64 (centre + decoded mean, m),
    count [...] uint32, start/end [..., 3] float64 (the ray, m). Returns (occ_new [...] float32, is_miss [...]
    bool). With params.ndt False this is `occupancy_miss` and is_miss is True.
    """
    occ = _f32(occ)
    if not params.ndt:
        return occupancy_miss(occ, params), jnp.ones(occ.shape, bool)
    inc, is_miss, plain = _ndt_miss_log(occ, cov, mean_pos, count, start, end, params)
    adjusted = jnp.where(occ == _INF32, params.miss_value, occ + inc)
    return jnp.where(adjusted == _INF32, adjusted, jnp.maximum(params.vmin, adjusted)), is_miss


def miss_increment(occ, cov, mean_pos, count, start, end, params: MapParams):
    """Unclamped log-odds increment of one miss (float32 [...], <= 0, may be -inf) and is_miss, for an
    order-free batched miss phase: with all of a batch's misses against the pre-batch state,
    `occ_new = max(vmin, (occ == inf ? 0 : occ) + sum(delta))` equals the sequential result up to float
    rounding of the sum (increments <= 0 and the clamp at vmin are monotone). For an unobserved voxel (or
    one with fewer than sample_threshold samples) delta = miss_value.
    """
    occ = _f32(occ)
    if not params.ndt:
        return jnp.full(occ.shape, params.miss_value, F32), jnp.ones(occ.shape, bool)
    inc, is_miss, _ = _ndt_miss_log(occ, cov, mean_pos, count, start, end, params)
    return inc, is_miss


# ---------------------------------------------------------------------------------------------------------
# NDT-TM hit rules (§4.1, §4.2)
# ---------------------------------------------------------------------------------------------------------
def hit_miss_on_hit(hit, miss, cov, occ, mean_pos, count, start, end, params: MapParams):
    """`calculateHitMissUpdateOnHit` with the *old* S, mean, count and occupancy of the sample voxel.

    hit, miss, count [...] uint32; cov [..., 6] float32; occ [...] float32; mean_pos, start, end [..., 3]
    float64. Returns (hit_new, miss_new) uint32. A reset (unobserved, n == 0, or re-initialisation) gives
    (1, 0): pass-throughs counted before a voxel's first sample are discarded.
    """
    occ = _f32(occ)
    count = jnp.asarray(count)
    hit = jnp.asarray(hit).astype(jnp.uint32)
    miss = jnp.asarray(miss).astype(jnp.uint32)
    reset = (occ == _INF32) | _needs_reinit(occ, count, params)
    pv, ps = sample_likelihoods(cov, start, end, mean_pos, params)
    prod = no_fma(pv * ps)
    eta = 0.5 * float(params.adaptation)
    enough = count >= params.sample_threshold
    inc_hit = ~enough | (prod >= eta)
    inc_miss = enough & (prod < eta) & (pv >= eta)
    hit_new = jnp.where(reset, np.uint32(1), hit + inc_hit.astype(jnp.uint32))
    miss_new = jnp.where(reset, np.uint32(0), miss + inc_miss.astype(jnp.uint32))
    return hit_new, miss_new


def intensity_on_hit(imean, icov, occ, intensity, count, params: MapParams):
    """`calculateIntensityUpdateOnHit` in float32: mean <- w(n mean + i), cov <- w(n cov + w delta^2), w=1/(n+1),
    delta = mean_old - i (OHM's statistic, *not* the variance). Reset (n == 0 or re-initialisation):
    (i, initial_intensity_cov). All [...] float32 except count [...] uint32. Returns (imean, icov) float32.
    """
    imean = _f32(imean)
    icov = _f32(icov)
    occ = _f32(occ)
    it = _f32(intensity)
    count = jnp.asarray(count)
    reset = _needs_reinit(occ, count, params)
    n = count.astype(F32)
    w = fdiv(F32(1.0), n + F32(1.0))
    delta = imean - it
    new_mean = no_fma(w * (no_fma(n * imean) + it))
    new_cov = no_fma(w * (no_fma(n * icov) + no_fma(no_fma(w * delta) * delta)))
    return (jnp.where(reset, it, new_mean),
            jnp.where(reset, params.init_intensity_cov, new_cov))


# ---------------------------------------------------------------------------------------------------------
# Covariance (§3.2)
# ---------------------------------------------------------------------------------------------------------
_FIRST = (0, 1, 3)


def _packed_dot(A, j, k):
    d = no_fma(A[6 + k] * A[6 + j])
    for i in range(min(j, k) + 1):
        d = d + no_fma(A[_FIRST[j] + i] * A[_FIRST[k] + i])
    return d


def cov_hit(cov, occ, sample, mean_pos, count, params: MapParams):
    """`calculateHitWithCovariance`: one sample z into the square-root factor (OHM's 4x3 modified
    Gram-Schmidt in double, stored as float) and the un-clamped occupancy after the hit.

    cov [..., 6] float32 S; occ [...] float32; sample, mean_pos [..., 3] float64 (m; mean_pos = centre +
    decoded old mean); count [...] uint32 (samples before this one).
    Returns (cov_new [..., 6] float32, occ_adjusted [...] float32 (`occ==inf ? h : occ+h`, clamp it with
    vmax yourself), reset [...] bool (S re-seeded; the mean count restarts at 0)).
    """
    cov = _f32(cov)
    occ = _f32(occ)
    count = jnp.asarray(count)
    reset = _needs_reinit(occ, count, params)
    seed = params.cov_seed
    seed6 = jnp.asarray(np.array([seed, 0, seed, 0, 0, seed], np.float32))
    S = jnp.where(reset[..., None], seed6, cov)
    n = jnp.where(reset, 0, count).astype(F64)
    adjusted = jnp.where(occ == _INF32, params.hit_value, params.hit_value + occ)
    d = jnp.where(reset[..., None], 0.0, jnp.asarray(sample, F64) - jnp.asarray(mean_pos, F64))
    w = fdiv(1.0, n + 1.0)
    sc1 = jnp.where(n > 0, jnp.sqrt(no_fma(n * w)), 1.0)
    sc2 = no_fma(w * jnp.sqrt(n))
    S64 = S.astype(F64)
    A = [no_fma(sc1 * S64[..., i]) for i in range(6)] + [no_fma(sc2 * d[..., i]) for i in range(3)]
    out = [S[..., i] for i in range(6)]
    for k in range(3):
        ind1 = (k * (k + 3)) >> 1
        indk = ind1 - k
        ak = jnp.sqrt(_packed_dot(A, k, k))
        out[ind1] = _f32(ak)
        pos = ak > 0
        aki = fdiv(1.0, jnp.where(pos, ak, 1.0))
        for j in range(k + 1, 3):
            indj = (j * (j + 1)) >> 1
            c = no_fma(_packed_dot(A, j, k) * aki)
            out[indj + k] = jnp.where(pos, _f32(c), out[indj + k])
            c = no_fma(c * aki)
            A[j + 6] = jnp.where(pos, A[j + 6] - no_fma(c * A[k + 6]), A[j + 6])
            for l in range(k + 1):
                A[indj + l] = jnp.where(pos, A[indj + l] - no_fma(c * A[indk + l]), A[indj + l])
    return stack_columns(out), adjusted, reset


def cholesky_packed(P6):
    """Closed-form 3x3 Cholesky. P6 [..., 6] = (P00, P10, P11, P20, P21, P22) -> S6 [..., 6] (L00, L10, L11,
    L20, L21, L22), lower with a positive diagonal (OHM's S order). Same dtype as P6; NaN if not positive."""
    P6 = jnp.asarray(P6)
    s0 = jnp.sqrt(P6[..., 0])
    s1 = fdiv(P6[..., 1], s0)
    s2 = jnp.sqrt(P6[..., 2] - no_fma(s1 * s1))
    s3 = fdiv(P6[..., 3], s0)
    s4 = fdiv(P6[..., 4] - no_fma(s3 * s1), s2)
    s5 = jnp.sqrt((P6[..., 5] - no_fma(s3 * s3)) - no_fma(s4 * s4))
    return jnp.stack([s0, s1, s2, s3, s4, s5], axis=-1)


def packed_from_factor(S6):
    """S6 [..., 6] (L00, L10, L11, L20, L21, L22) -> P6 = L L^T packed as (P00, P10, P11, P20, P21, P22)."""
    S = jnp.asarray(S6)
    s0, s1, s2, s3, s4, s5 = (S[..., i] for i in range(6))
    return jnp.stack([s0 * s0, s1 * s0, no_fma(s1 * s1) + no_fma(s2 * s2), s3 * s0,
                      no_fma(s3 * s1) + no_fma(s4 * s2),
                      (no_fma(s3 * s3) + no_fma(s4 * s4)) + no_fma(s5 * s5)], axis=-1)


# ---------------------------------------------------------------------------------------------------------
# Traversal (§4.3) and secondary samples (§4.4)
# ---------------------------------------------------------------------------------------------------------
def traversal_add(trav, enter, exit_):
    """trav [...] float32 + float32(exit - enter) (metres of ray in the voxel; enter/exit float64)."""
    return _f32(trav) + _f32(jnp.asarray(exit_, F64) - jnp.asarray(enter, F64))


def secondary_add(m2, range_q, count, rng):
    """`addSecondarySample`: Welford with the mean stored as truncated whole mm in uint16.

    m2 [...] float32; range_q, count [...] uint32 holding uint16 values; rng [...] float64, m (secondary ray
    length). Returns (m2 float32, range_q uint32 (< 2^16), count uint32 (wraps at 2^16)).
    """
    rng = jnp.minimum(jnp.asarray(rng, F64), (65535 - 1) / 1000.0)
    mean = fdiv(jnp.asarray(range_q).astype(F64), 1000.0)
    count = (jnp.asarray(count).astype(jnp.uint32) + 1) & 0xFFFF
    delta = rng - mean
    mean = mean + fdiv(delta, count.astype(F64))
    range_q = (no_fma(mean * 1000.0).astype(jnp.int64) & 0xFFFF).astype(jnp.uint32)
    delta2 = rng - mean
    m2 = _f32(m2) + _f32(no_fma(delta * delta2))
    return m2, range_q, count


def secondary_stats(m2, range_q, count):
    """Readout: (range_mean m = range_q/1000, std = sqrt(m2/count) (population; 0 when count == 0))."""
    c = jnp.asarray(count).astype(F64)
    std = jnp.where(c > 0, jnp.sqrt(fdiv(jnp.asarray(m2).astype(F64), jnp.where(c > 0, c, 1.0))), 0.0)
    return fdiv(jnp.asarray(range_q).astype(F64), 1000.0), std
