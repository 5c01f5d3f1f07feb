"""A spinning multi-beam lidar (Velodyne VLP-16 by default) cast into a `World` with JAX.

Sensor model (`VLP16`):
* 16 rings, elevations -15°..+15° in 2° steps; `ring` = elevation index (0 = lowest), as the ROS drivers
  number them. Lasers fire in the VLP-16's interleaved order (-15°, +1°, -13°, +3°, ...) 2.304 µs apart, and a
  firing sequence repeats every 1/(10 Hz × 1800) s, one per 0.2° azimuth step; `time` of a point is its firing
  time after the scan stamp (0 .. 0.1 s).
* Range: returns between `min_range` and `max_range` (100 m); Gaussian range noise σ = `range_noise` (2 mm);
  a random dropout rate. Objects closer than `min_range` block the beam but give no point.
* Intensity (0..255 like the VLP-16's calibrated reflectivity): `scale × reflectivity(material) ×
  (0.35 + 0.65 cos incidence) × energy / (1 + (r / falloff_range)²)` + Gaussian noise, rounded; a beam whose
  echo would be below 1 drops out.
* Permeable volumes: each ray draws a free path s ~ Exp(λ) per volume (from a counter-based hash, one uniform
  per beam × volume); it stops inside the volume at entry + s when s is shorter than the chord.
* Dual returns (strongest + last, as nebula's `/velodyne_points_dual`): a beam is *partly blocked* when its first
  echo is inside a permeable volume or its footprint (radius `aperture + divergence/2 × r`) straddles the edge of
  a thin object. Such a beam gives a second, farther echo (the next surface or volume event along the ray) with
  probability `p_dual_volume` / `p_dual_edge` when the two echoes are at least `dual_min_separation` apart. The
  near echo gets return_type 1, the far one return_type 2 and secondary = 1; single echoes return_type 3.

The caster (`cast_scan`) is one jit-compiled function of fixed shapes per world: beams [B] × objects [S], beams
processed in `chunk`-sized blocks; float32 throughout (ranges to 100 m resolve to ~10 µm).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.sim.world import CYLINDER, MATERIAL_IDS, REFLECTIVITY, SPHERE, World

_F = jnp.float32
INF = np.float32(np.inf)

#: VLP-16 laser id -> elevation (deg): the firing order interleaves low and high beams
VLP16_LASER_ELEVATIONS = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)


@dataclass(frozen=True)
class VLP16:
    """Spinning lidar parameters (defaults: Velodyne VLP-16 in dual-return mode).

    laser_elevations_deg: per laser id, in firing order; ring = rank of the elevation.
    n_azimuth: firing sequences per revolution (1800 = 0.2° at 10 Hz); rate_hz: revolutions per second.
    firing_dt: s between lasers of one sequence. Ranges in m, angles in rad unless named _deg.
    """

    laser_elevations_deg: tuple = VLP16_LASER_ELEVATIONS
    n_azimuth: int = 1800
    rate_hz: float = 10.0
    firing_dt: float = 2.304e-6
    min_range: float = 0.4
    max_range: float = 100.0
    range_noise: float = 0.002
    dropout: float = 0.002
    beam_divergence: float = 0.003
    aperture_radius: float = 0.004
    intensity_scale: float = 110.0
    intensity_noise: float = 2.0
    falloff_range: float = 35.0
    dual_min_separation: float = 1.0
    p_dual_volume: float = 0.025
    p_dual_edge: float = 0.5

    @property
    def n_lasers(self) -> int:
        return len(self.laser_elevations_deg)

    @property
    def n_beams(self) -> int:
        return self.n_lasers * self.n_azimuth

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def cast_order(self, block: int = 20) -> np.ndarray:
        """A permutation of the beam table for casting: chunks of `block` azimuths × half the lasers (upper or
        lower elevations), so that each chunk of `block * n_lasers / 2` beams spans a narrow cone."""
        el = np.asarray(self.laser_elevations_deg)
        upper = (el > np.median(el)).astype(np.int64)
        az = np.repeat(np.arange(self.n_azimuth), self.n_lasers)
        half = np.tile(upper, self.n_azimuth)
        key = (az // block) * 2 + half
        return np.argsort(key, kind="stable")

    def beam_table(self):
        """Per beam of one revolution, in firing order (azimuth-major, laser id minor):
        directions [B, 3] float64 (unit, sensor frame), ring [B] uint16, time [B] float64 s after the stamp."""
        el = np.deg2rad(np.asarray(self.laser_elevations_deg, np.float64))
        ring = np.argsort(np.argsort(el)).astype(np.uint16)
        k = np.arange(self.n_azimuth)
        az = 2 * np.pi * k / self.n_azimuth
        az_b = np.repeat(az, self.n_lasers)
        el_b = np.tile(el, self.n_azimuth)
        d = np.stack([np.cos(el_b) * np.cos(az_b), np.cos(el_b) * np.sin(az_b), np.sin(el_b)], axis=1)
        t = (np.repeat(k, self.n_lasers) * (self.period / self.n_azimuth)
             + np.tile(np.arange(self.n_lasers), self.n_azimuth) * self.firing_dt)
        return d, np.tile(ring, self.n_azimuth), t


# -- geometry on the device --------------------------------------------------------------------------------------

_N_CULL = 9


def _cull_bounds(world: World):
    """Per object, `_N_CULL` points along its axis segment [S, N, 3] and one radius [S] such that spheres of that
    radius around the points cover the object (long trunks get tight bounds instead of one huge sphere)."""
    s = world.n_objects
    if s == 0:
        return np.zeros((0, _N_CULL, 3)), np.zeros(0)
    m = np.linalg.inv(world.A)                                   # local -> world linear part, [S, 3, 3]
    cyl = world.kind == CYLINDER
    a = np.where(cyl[:, None], world.p, world.center)
    b = np.where(cyl[:, None], world.p + m[:, :, 2], world.center)
    f = np.linspace(0.0, 1.0, _N_CULL)
    pts = a[:, None] + f[None, :, None] * (b - a)[:, None]
    radial = np.maximum(np.linalg.norm(m[:, :, 0], axis=1), np.linalg.norm(m[:, :, 1], axis=1))
    half_gap = 0.5 * np.linalg.norm(b - a, axis=1) / (_N_CULL - 1)
    rad = np.where(cyl, radial + half_gap, world.bound_radius)
    return pts, rad


def world_geometry(world: World) -> dict:
    """World arrays as float32 JAX arrays. Object index 0 is the terrain; world object j is index j + 1."""
    s = world.n_objects
    pts, rad = _cull_bounds(world)
    cat = lambda first, rest: np.concatenate([np.asarray(first)[None], rest]) if s else np.asarray(first)[None]
    A = world.A if s else np.zeros((0, 3, 3))
    obj = dict(
        At=jnp.asarray(cat(np.eye(3), np.transpose(A, (0, 2, 1))), _F),
        q=jnp.asarray(cat(np.zeros(3), np.einsum("sij,sj->si", A, world.p)), _F),
        A=jnp.asarray(cat(np.eye(3), A), _F),
        p=jnp.asarray(cat(np.zeros(3), world.p), _F),
        kind=jnp.asarray(cat(-1, world.kind), jnp.int32),
        lam=jnp.asarray(cat(0.0, world.density_v), _F),
        edge=jnp.asarray(cat(np.inf, world.edge_radius), _F),
        material=jnp.asarray(cat(MATERIAL_IDS["ground"], world.material), jnp.int32),
        # culling bounds: points along each object's axis, each with a radius covering its stretch of it
        cull_pts=jnp.asarray(cat(np.zeros((_N_CULL, 3)), pts), _F),
        cull_r=jnp.asarray(cat(-np.inf, rad), _F),                  # the terrain is never a candidate
    )
    terr = dict(amp=jnp.asarray(world.terr_amp, _F), freq=jnp.asarray(world.terr_freq, _F),
                phase=jnp.asarray(world.terr_phase, _F), plane=jnp.asarray(world.terr_plane, _F),
                bound=jnp.asarray(world.terrain_bound + 1e-3, _F))
    return dict(obj=obj, terrain=terr)


def _hash_uniform(seed, beam, obj, stream):
    """Counter-based uniforms in [0, 1) (a murmur3 finaliser): a free path per (beam, volume) that does not
    depend on which other objects were culled, and cheap enough for [beams × candidates]."""
    x = (beam.astype(jnp.uint32) * jnp.uint32(0x9E3779B1)) ^ (obj.astype(jnp.uint32) * jnp.uint32(0x85EBCA77))
    x = x ^ (seed + jnp.uint32(stream) * jnp.uint32(0x27D4EB2F))
    for _ in range(1):
        x = x ^ (x >> 16)
        x = x * jnp.uint32(0x85EBCA6B)
        x = x ^ (x >> 13)
        x = x * jnp.uint32(0xC2B2AE35)
        x = x ^ (x >> 16)
    return (x >> 8).astype(_F) * _F(1.0 / (1 << 24))


def _sphere_intervals(lo, ld):
    """Unit sphere. lo, ld: [..., 3] local origin / direction -> t_in, t_out (inf/-inf: miss), m2 (squared
    closest-approach radius)."""
    a = jnp.sum(ld * ld, -1)
    tc = -jnp.sum(lo * ld, -1) / a
    pe = lo + tc[..., None] * ld
    m2 = jnp.sum(pe * pe, -1)
    half = jnp.sqrt(jnp.maximum(1.0 - m2, 0.0) / a)
    hit = m2 < 1.0
    return jnp.where(hit, tc - half, INF), jnp.where(hit, tc + half, -INF), m2


def _cylinder_intervals(lo, ld):
    """Unit capped cylinder (x² + y² <= 1, 0 <= z <= 1): the side interval intersected with the z slab."""
    a = ld[..., 0] ** 2 + ld[..., 1] ** 2
    par = a < 1e-12
    a_s = jnp.where(par, 1.0, a)
    tc = -(lo[..., 0] * ld[..., 0] + lo[..., 1] * ld[..., 1]) / a_s
    px = lo[..., 0] + tc * ld[..., 0]
    py = lo[..., 1] + tc * ld[..., 1]
    m2 = jnp.where(par, lo[..., 0] ** 2 + lo[..., 1] ** 2, px * px + py * py)
    half = jnp.sqrt(jnp.maximum(1.0 - m2, 0.0) / a_s)
    side_in = jnp.where(par, -INF, tc - half)
    side_out = jnp.where(par, INF, tc + half)
    dz = ld[..., 2]
    zpar = jnp.abs(dz) < 1e-12
    dz_s = jnp.where(zpar, 1.0, dz)
    z0 = -lo[..., 2] / dz_s
    z1 = (1.0 - lo[..., 2]) / dz_s
    inside_z = (lo[..., 2] >= 0) & (lo[..., 2] <= 1)
    slab_in = jnp.where(zpar, jnp.where(inside_z, -INF, INF), jnp.minimum(z0, z1))
    slab_out = jnp.where(zpar, jnp.where(inside_z, INF, -INF), jnp.maximum(z0, z1))
    t_in = jnp.maximum(side_in, slab_in)
    t_out = jnp.minimum(side_out, slab_out)
    hit = (m2 < 1.0) & (t_in < t_out)
    return jnp.where(hit, t_in, INF), jnp.where(hit, t_out, -INF), m2


def _terrain_h(terr, x, y):
    ph = x[..., None] * terr["freq"][:, 0] + y[..., None] * terr["freq"][:, 1] + terr["phase"]
    c, sx, sy = terr["plane"][0], terr["plane"][1], terr["plane"][2]
    return c + sx * x + sy * y + jnp.sum(terr["amp"] * jnp.cos(ph), -1)


def _terrain_event(terr, o, d, tmax, n_march=12, n_bisect=6, n_secant=4):
    """First crossing of the ray below the height field. Only the band of t where the ray is within ±bound of
    the terrain's plane part can cross it: march that band uniformly, bisect the first bracket, then polish with
    a few false-position steps (the field is smooth). o, d: [B, 3] -> t [B] (inf: no hit)."""
    c, sx, sy = terr["plane"][0], terr["plane"][1], terr["plane"][2]
    bound = terr["bound"]
    alpha = o[:, 2] - (c + sx * o[:, 0] + sy * o[:, 1])
    beta = d[:, 2] - (sx * d[:, 0] + sy * d[:, 1])
    neg = beta < -1e-9
    pos = beta > 1e-9
    bs = jnp.where(neg | pos, beta, 1.0)
    ta = jnp.where(neg, (alpha - bound) / -bs, 0.0)
    tb = jnp.where(neg, (alpha + bound) / -bs, jnp.where(pos, (bound - alpha) / bs, tmax))
    ta = jnp.maximum(ta, 0.0)
    tb = jnp.minimum(tb, tmax)

    def f(t):
        return o[:, 2] + t * d[:, 2] - _terrain_h(terr, o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1])

    ks = jnp.arange(n_march + 1, dtype=_F) / n_march
    ts = ta[:, None] + (tb - ta)[:, None] * ks[None]               # [B, M+1]
    fs = jax.vmap(f, in_axes=1, out_axes=1)(ts)
    below = fs <= 0
    first = jnp.argmax(below, axis=1)
    found = below.any(axis=1) & (tb > ta)
    hi = jnp.take_along_axis(ts, first[:, None], 1)[:, 0]
    lo = jnp.take_along_axis(ts, jnp.maximum(first - 1, 0)[:, None], 1)[:, 0]
    flo = jnp.take_along_axis(fs, jnp.maximum(first - 1, 0)[:, None], 1)[:, 0]
    fhi = jnp.take_along_axis(fs, first[:, None], 1)[:, 0]

    def bisect(_, st):
        lo_, hi_, flo_, fhi_ = st
        mid = 0.5 * (lo_ + hi_)
        fm = f(mid)
        under = fm <= 0
        return (jnp.where(under, lo_, mid), jnp.where(under, mid, hi_), jnp.where(under, flo_, fm),
                jnp.where(under, fm, fhi_))

    lo, hi, flo, fhi = jax.lax.fori_loop(0, n_bisect, bisect, (lo, hi, flo, fhi))

    def secant(_, st):
        lo_, hi_, flo_, fhi_ = st
        den = flo_ - fhi_
        m = jnp.where(jnp.abs(den) > 0, lo_ + (hi_ - lo_) * flo_ / jnp.where(jnp.abs(den) > 0, den, 1.0),
                      0.5 * (lo_ + hi_))
        m = jnp.clip(m, lo_, hi_)
        fm = f(m)
        under = fm <= 0
        return (jnp.where(under, lo_, m), jnp.where(under, m, hi_), jnp.where(under, flo_, fm),
                jnp.where(under, fm, fhi_))

    lo, hi, flo, fhi = jax.lax.fori_loop(0, n_secant, secant, (lo, hi, flo, fhi))
    den = flo - fhi
    t = jnp.where(jnp.abs(den) > 0, lo + (hi - lo) * flo / jnp.where(jnp.abs(den) > 0, den, 1.0), hi)
    t = jnp.clip(t, lo, hi)
    return jnp.where(found & (first > 0), t, jnp.where(found, ta, INF))


def _terrain_normal(terr, x, y):
    ph = x[..., None] * terr["freq"][:, 0] + y[..., None] * terr["freq"][:, 1] + terr["phase"]
    g = -jnp.sin(ph) * terr["amp"]
    gx = terr["plane"][1] + jnp.sum(g * terr["freq"][:, 0], -1)
    gy = terr["plane"][2] + jnp.sum(g * terr["freq"][:, 1], -1)
    n = jnp.stack([-gx, -gy, jnp.ones_like(gx)], -1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def _cull(obj, o, d, tmax):
    """Cull objects per chunk of beams with a bounding cone. o, d: [n, c, 3]. Returns a score [n, S + 1]
    (-distance of the object, -inf where culled; column 0, the terrain, is always culled: it is cast
    separately) and the number of candidates per chunk [n]."""
    apex = jnp.mean(o, axis=1)                                          # [n, 3]
    spread = jnp.max(jnp.linalg.norm(o - apex[:, None], axis=-1), axis=1)
    axis = jnp.mean(d, axis=1)
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    cos_half = jnp.min(jnp.sum(d * axis[:, None], -1), axis=1)
    half = jnp.arccos(jnp.clip(cos_half, -1.0, 1.0))                    # [n]
    ch, sh = jnp.cos(half)[:, None, None], jnp.sin(half)[:, None, None]
    v = obj["cull_pts"][None] - apex[:, None, None]                    # [n, S, P, 3]
    dist = jnp.sqrt(jnp.sum(v * v, -1))
    rad = obj["cull_r"][None, :, None] + spread[:, None, None] + 1e-3
    dot = jnp.sum(v * axis[:, None, None], -1)
    # angle(v, axis) <= half + asin(rad / dist), in cosines: dot >= dist cos(half + asin x), x = rad / dist
    x = jnp.minimum(rad / jnp.maximum(dist, 1e-9), 1.0)
    cos_lim = ch * jnp.sqrt(1.0 - x * x) - sh * x
    wide = (half > 1.5)[:, None, None]                                # a chunk this wide: keep everything
    hit = ((dist <= rad) | wide | (dot >= dist * cos_lim)) & (dist - rad < tmax)
    mask = jnp.any(hit, axis=2) & (obj["cull_r"][None] > -INF)
    return jnp.where(mask, -jnp.min(dist, axis=2), -INF), jnp.sum(mask, axis=1)


def _select(score, cap):
    """The `cap` nearest candidates per chunk: [m, S + 1] -> object indices [m, cap] (0 = empty slot)."""
    val, idx = jax.lax.top_k(score, cap)
    return jnp.where(val > -INF, idx, 0).astype(jnp.int32)


def _object_events(obj, o, d, cand, beam_idx, seed):
    """First event of every beam on each of its chunk's candidates. o, d: [n, c, 3]; cand: [n, K].
    Returns event, exit, edge margin (m inside the silhouette): [n, c, K]."""
    At = obj["At"][cand]                                               # [n, K, 3, 3]
    q = obj["q"][cand]
    lo = jnp.einsum("ncj,nkji->ncki", o, At) - q[:, None]
    ld = jnp.einsum("ncj,nkji->ncki", d, At)
    s_in, s_out, s_m2 = _sphere_intervals(lo, ld)
    c_in, c_out, c_m2 = _cylinder_intervals(lo, ld)
    sph = (obj["kind"][cand] == SPHERE)[:, None]
    valid = (cand > 0)[:, None]
    t_in = jnp.where(valid, jnp.where(sph, s_in, c_in), INF)
    t_out = jnp.where(valid, jnp.where(sph, s_out, c_out), -INF)
    m2 = jnp.where(sph, s_m2, c_m2)
    margin = obj["edge"][cand][:, None] * (1.0 - jnp.sqrt(jnp.clip(m2, 0.0, 1.0)))
    lam = obj["lam"][cand][:, None]
    perm = lam > 0
    start = jnp.maximum(t_in, 0.0)
    u = _hash_uniform(seed, beam_idx[..., None], cand[:, None, :], 0)
    s = -jnp.log1p(-u) / jnp.where(perm, lam, 1.0)
    ev = jnp.where(perm, jnp.where((t_out > 0) & (s < t_out - start), start + s, INF),
                   jnp.where(t_in > 0, t_in, INF))
    return ev, t_out, margin


def _echoes(geom, sensor: VLP16, o, d, ev, t_out, margin, ids, beam_idx, seed):
    """Pick the echoes of each beam from its events. o, d: [B, 3]; ev, t_out, margin, ids: [B, 1 + K] with
    column 0 = terrain."""
    b = o.shape[0]
    obj = geom["obj"]
    j1 = jnp.argmin(ev, axis=1)
    t1 = jnp.take_along_axis(ev, j1[:, None], 1)[:, 0]
    id1 = jnp.take_along_axis(ids, j1[:, None], 1)[:, 0]
    ev_others = jnp.where(jnp.arange(ev.shape[1])[None] == j1[:, None], INF, ev)
    j2 = jnp.argmin(ev_others, axis=1)
    t2 = jnp.take_along_axis(ev_others, j2[:, None], 1)[:, 0]
    id2 = jnp.take_along_axis(ids, j2[:, None], 1)[:, 0]
    lam1 = obj["lam"][id1]
    perm1 = lam1 > 0
    # per-beam draws from the counter hash (streams 1..): far cheaper on a CPU than threefry for 10 × B
    def uni(stream):
        return _hash_uniform(seed, beam_idx, jnp.uint32(0xFFFF), stream)

    def normal(stream):
        u1, u2 = uni(stream), uni(stream + 100)
        return jnp.sqrt(-2.0 * jnp.log1p(-u1)) * jnp.cos(_F(2 * np.pi) * u2)

    # a second free path inside the same volume competes with the objects behind it
    s2 = -jnp.log1p(-uni(1)) / jnp.where(perm1, lam1, 1.0)
    exit1 = jnp.take_along_axis(t_out, j1[:, None], 1)[:, 0]
    same = perm1 & (t1 + s2 < exit1) & (t1 + s2 < t2)
    t2 = jnp.where(same, t1 + s2, t2)
    id2 = jnp.where(same, id1, id2)
    margin1 = jnp.take_along_axis(margin, j1[:, None], 1)[:, 0]
    footprint = sensor.aperture_radius + 0.5 * sensor.beam_divergence * t1
    edge = (~perm1) & (margin1 < footprint)
    p_dual = jnp.where(perm1, sensor.p_dual_volume, jnp.where(edge, sensor.p_dual_edge, 0.0))
    tmax = _F(sensor.max_range)
    valid1 = (t1 >= sensor.min_range) & (t1 < tmax)
    dual = ((uni(2) < p_dual) & (t2 - t1 >= sensor.dual_min_separation)
            & (t2 < tmax) & valid1)

    def incidence(tid, t, stream):
        """|cos| of the incidence angle on the hit surface (random for leaves and grass inside a volume)."""
        x = o + t[:, None] * d
        A = obj["A"][tid]
        u = jnp.einsum("bij,bj->bi", A, x - obj["p"][tid])
        kind = obj["kind"][tid]
        side = (u[:, 0] ** 2 + u[:, 1] ** 2) > 0.98
        n_loc = jnp.where((kind == SPHERE)[:, None], u,
                          jnp.where(side[:, None], u * jnp.array([1.0, 1.0, 0.0], _F),
                                    jnp.array([0.0, 0.0, 1.0], _F) * jnp.sign(u[:, 2:3] - 0.5)))
        n = jnp.einsum("bji,bj->bi", A, n_loc)   # the normal of |A(x - p)| = 1 is A^T u
        n = jnp.where((tid == 0)[:, None], _terrain_normal(geom["terrain"], x[:, 0], x[:, 1]), n)
        c = jnp.abs(jnp.sum(n * d, -1)) / jnp.maximum(jnp.linalg.norm(n, axis=-1), 1e-12)
        rand = 0.2 + 0.8 * uni(stream)
        return jnp.where(obj["lam"][tid] > 0, rand, c)

    frac = 0.25 + 0.5 * uni(3)
    e1 = jnp.where(dual, frac, 1.0)

    def intensity(tid, t, energy, stream):
        refl = jnp.asarray(REFLECTIVITY, _F)[obj["material"][tid]]
        tt = jnp.where(jnp.isfinite(t), t, 0.0)
        raw = (sensor.intensity_scale * refl * (0.35 + 0.65 * incidence(tid, tt, stream)) * energy
               / (1.0 + (tt / sensor.falloff_range) ** 2))
        noisy = raw + sensor.intensity_noise * normal(stream + 1)
        return jnp.round(jnp.clip(noisy, 0.0, 255.0)), raw

    i1, raw1 = intensity(id1, t1, e1, 4)
    i2, raw2 = intensity(id2, t2, 1.0 - frac, 6)
    keep = uni(8) >= sensor.dropout
    valid1 = valid1 & keep & (raw1 >= 1.0)
    dual = dual & valid1 & (raw2 >= 1.0)
    r1 = t1 + sensor.range_noise * normal(9)
    r2 = t2 + sensor.range_noise * normal(11)
    return dict(r1=r1, r2=r2, i1=i1, i2=i2, id1=id1.astype(jnp.int32), id2=id2.astype(jnp.int32),
                valid1=valid1, dual=dual)


def _cast_group(geom, sensor, o, d, cand, beam_idx, t_ground, seed):
    """Echoes of m chunks with their candidates. o, d: [m, c, 3]; cand: [m, K]; beam_idx, t_ground: [m, c]."""
    m, c, _ = o.shape
    k = cand.shape[1]
    b = m * c
    ev, t_out, margin = _object_events(geom["obj"], o, d, cand, beam_idx, seed)
    full = lambda first, rest: jnp.concatenate([first.reshape(b, 1), rest.reshape(b, k)], axis=1)
    ids = jnp.concatenate([jnp.zeros((b, 1), jnp.int32),
                           jnp.broadcast_to(cand[:, None], (m, c, k)).reshape(b, k)], axis=1)
    inf = jnp.full((b,), INF, _F)
    out = _echoes(geom, sensor, o.reshape(b, 3), d.reshape(b, 3), full(t_ground, ev), full(inf, t_out),
                  full(inf, margin), ids, beam_idx.reshape(b), seed)
    return {n: v.reshape(m, c) for n, v in out.items()}


#: default candidate capacities: (per light chunk, number of heavy chunks, per heavy chunk)
DEFAULT_CAPS = (16, 24, 64)


@partial(jax.jit, static_argnames=("sensor", "chunk", "caps"))
def cast_scan(geom, sensor: VLP16, origins, dirs, seed, chunk: int = 160, caps: tuple = DEFAULT_CAPS):
    """Cast one scan. origins, dirs: [B, 3] float32 (world m; unit), ordered so that each consecutive `chunk`
    of beams points in a narrow cone (the culling groups them); B a multiple of `chunk`. seed: uint32 (free
    paths, noise, dual draws: everything random is a hash of (seed, beam, object, stream)).

    caps = (K_light, H, K_heavy): the H chunks with the most candidate objects are cast against up to K_heavy
    candidates each, the rest against K_light (a few chunks look along the ground through the whole forest;
    most see a handful of objects).

    Returns (echoes, need): echoes = dict of [B] arrays: r1, r2 float32 m (first / second echo range),
    i1, i2 float32 intensity, id1, id2 int32 object (0 = terrain, j + 1 = world object j), valid1 bool (first
    echo reported), dual bool (second echo reported too); need = [2] int32: the most candidates of any chunk
    and of the busiest light chunk. need[0] > K_heavy or need[1] > K_light means candidates were dropped: the
    caller must grow `caps` and cast again (`cast_with_growth`).
    """
    b = origins.shape[0]
    n = b // chunk
    s1 = geom["obj"]["kind"].shape[0]
    k_lo, n_hi, k_hi = min(caps[0], s1), min(caps[1], n), min(caps[2], s1)
    o = origins.reshape(n, chunk, 3)
    d = dirs.reshape(n, chunk, 3)
    score, count = _cull(geom["obj"], o, d, _F(sensor.max_range))
    beam_idx = jnp.arange(b, dtype=jnp.uint32).reshape(n, chunk)
    t_ground = _terrain_event(geom["terrain"], origins, dirs, _F(sensor.max_range)).reshape(n, chunk)
    rank = jnp.argsort(-count)
    parts = [(rank[:n_hi], k_hi)] + ([(rank[n_hi:], k_lo)] if n_hi < n else [])
    out = None
    for idx, k in parts:
        res = _cast_group(geom, sensor, o[idx], d[idx], _select(score[idx], k), beam_idx[idx], t_ground[idx], seed)
        if out is None:
            out = {name: jnp.zeros((n, chunk), v.dtype) for name, v in res.items()}
        out = {name: out[name].at[idx].set(res[name]) for name in out}
    need_lo = count[rank[n_hi]] if n_hi < n else jnp.int32(0)
    return {name: v.reshape(b) for name, v in out.items()}, jnp.stack([jnp.max(count), need_lo]).astype(jnp.int32)


def cast_with_growth(geom, sensor: VLP16, origins, dirs, seed: int, chunk: int = 160,
                     caps: tuple = DEFAULT_CAPS):
    """`cast_scan` with the overflow check: on overflow grows the heavy capacity to the next power of two, or
    doubles the number of heavy chunks, and casts again. Returns (echoes as numpy arrays, caps used)."""
    o = jnp.asarray(origins, _F)
    d = jnp.asarray(dirs, _F)
    n = len(origins) // chunk
    while True:
        out, need = cast_scan(geom, sensor, o, d, jnp.uint32(seed & 0xFFFFFFFF), chunk=chunk, caps=caps)
        need_hi, need_lo = (int(v) for v in np.asarray(need))
        k_lo, n_hi, k_hi = caps
        if need_hi <= k_hi and need_lo <= k_lo:
            return {k: np.asarray(v) for k, v in out.items()}, caps
        if need_hi > k_hi:
            k_hi = int(2 ** np.ceil(np.log2(need_hi)))
        if need_lo > k_lo:
            n_hi = min(n, 2 * n_hi)
        caps = (k_lo, n_hi, k_hi)


def cast_rays(world: World, origins: np.ndarray, dirs: np.ndarray, sensor: VLP16 | None = None, seed: int = 0,
              chunk: int = 64, geom: dict | None = None) -> dict:
    """Host convenience for arbitrary rays (tests, probes). origins, dirs: [N, 3] m / unit world (rays are
    cast in the given order, `chunk` at a time; coherent neighbours cull better).

    Returns numpy arrays [N]: r1, r2 (m; noisy as `sensor` says), i1, i2, valid1, dual, cls1, cls2 (class ids
    of the echoes' objects; ground = 1) and obj1, obj2 (world object index, -1 = terrain).
    """
    from ftjax.sim.world import CLASS_IDS

    sensor = VLP16() if sensor is None else sensor
    geom = world_geometry(world) if geom is None else geom
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = len(o)
    pad = (-n) % chunk
    op = np.concatenate([o, np.repeat(o[-1:], pad, 0)]) if pad else o
    dp = np.concatenate([d, np.repeat(d[-1:], pad, 0)]) if pad else d
    res, _ = cast_with_growth(geom, sensor, op, dp, seed, chunk=chunk, caps=(8, 4, 32))
    res = {k: v[:n] for k, v in res.items()}
    cls_of = np.concatenate([[CLASS_IDS["ground"]], world.cls])
    res["obj1"] = res["id1"] - 1
    res["obj2"] = res["id2"] - 1
    res["cls1"] = cls_of[res["id1"]]
    res["cls2"] = cls_of[res["id2"]]
    return res
