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
  probability `p_dual_volume` / `p_dual_edge` × min(1, (separation - dual_min_separation) / dual_ramp) when
  the two echoes are `dual_min_separation` to `dual_max_separation` apart (closer echoes merge into one; a
  farther one is too weak after the split). The
  near echo gets return_type 1, the far one return_type 2 and secondary = 1; single echoes return_type 3.

The caster (`cast_scan`) is one jit-compiled function of fixed shapes: beams [B] in chunks of 160 that point
in a narrow cone; per chunk the objects whose bounds meet the cone are culled to a fixed number of candidates
(capacity tiers; overflow is detected and the scan recast with larger tiers, never silently dropped); the
object table is padded to a size bucket; sensor numbers are traced, not static. float32 throughout (ranges to
100 m resolve to ~10 µm).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.sim.world import CYLINDER, MATERIAL_IDS, REFLECTIVITY, SPHERE, World

_F = jnp.float32
INF = np.float32(np.inf)

#: VLP-16 laser id -> elevation (deg): the firing order interleaves low and high beams
VLP16_LASER_ELEVATIONS = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)


class CastParams(NamedTuple):
    """The sensor numbers the caster uses, as traced float32 scalars (changing them does not recompile)."""

    min_range: jax.Array
    max_range: jax.Array
    range_noise: jax.Array
    dropout: jax.Array
    beam_divergence: jax.Array
    aperture_radius: jax.Array
    intensity_scale: jax.Array
    intensity_noise: jax.Array
    falloff_range: jax.Array
    dual_min_separation: jax.Array
    dual_max_separation: jax.Array
    dual_ramp: jax.Array
    p_dual_volume: jax.Array
    p_dual_edge: jax.Array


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
    min_range: float = 0.3
    max_range: float = 100.0
    range_noise: float = 0.002
    dropout: float = 0.002
    beam_divergence: float = 0.003
    aperture_radius: float = 0.006
    intensity_scale: float = 135.0
    intensity_noise: float = 2.0
    falloff_range: float = 35.0
    dual_min_separation: float = 1.2
    dual_max_separation: float = 15.0
    dual_ramp: float = 0.8
    p_dual_volume: float = 1.0
    p_dual_edge: float = 1.0

    def cast_params(self) -> CastParams:
        return CastParams(**{f: jnp.asarray(getattr(self, f), _F) for f in CastParams._fields})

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


#: object-table sizes (terrain slot included) are padded up to one of these, so that worlds of similar size
#: share one compilation of the caster
TERRAIN_WAVES = 6
OBJECT_BUCKETS = (32, 64, 128, 256, 384, 512, 768, 1024, 1536, 2048, 3072, 4096)


def world_geometry(world: World) -> dict:
    """World arrays as float32 JAX arrays. Object index 0 is the terrain; world object j is index j + 1; the
    table is padded with never-hit objects up to an `OBJECT_BUCKETS` size."""
    s = world.n_objects
    pts, rad = _cull_bounds(world)
    size = next((b for b in OBJECT_BUCKETS if b >= s + 1), s + 1)
    pad = size - 1 - s

    def cat(first, rest):
        first = np.asarray(first, np.float64)
        rest = np.asarray(rest, np.float64).reshape((s,) + first.shape)
        filler = np.broadcast_to(first, (pad,) + first.shape)
        return np.concatenate([first[None], rest, filler])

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
    # terrain waves padded with zero-amplitude ones to a fixed count (one compilation for all worlds)
    kw = max(TERRAIN_WAVES, len(world.terr_amp))
    padw = kw - len(world.terr_amp)
    terr = dict(amp=jnp.asarray(np.concatenate([world.terr_amp, np.zeros(padw)]), _F),
                freq=jnp.asarray(np.concatenate([world.terr_freq, np.zeros((padw, 2))]), _F),
                phase=jnp.asarray(np.concatenate([world.terr_phase, np.zeros(padw)]), _F),
                plane=jnp.asarray(world.terr_plane, _F),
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


def _sincos(x):
    """sin and cos of float32 x by quadrant reduction and short polynomials (|error| < 1e-6 for |x| < 1e4).
    XLA's CPU cos is a scalar call (~10 ns); this is a few vectorised multiply-adds, and the terrain march
    evaluates millions of them per scan."""
    k = jnp.round(x * _F(2.0 / np.pi))
    r = (x - k * _F(1.5707963705062866)) - k * _F(-4.371139000186243e-08)   # Cody-Waite: pi/2 = hi + lo
    r2 = r * r
    sin_r = r * (1.0 + r2 * (-1.0 / 6 + r2 * (1.0 / 120 + r2 * (-1.0 / 5040 + r2 * (1.0 / 362880)))))
    cos_r = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24 + r2 * (-1.0 / 720 + r2 * (1.0 / 40320 - r2 * (1.0 / 3628800)))))
    q = k.astype(jnp.int32) & 3
    sin_x = jnp.where(q == 0, sin_r, jnp.where(q == 1, cos_r, jnp.where(q == 2, -sin_r, -cos_r)))
    cos_x = jnp.where(q == 0, cos_r, jnp.where(q == 1, -sin_r, jnp.where(q == 2, -cos_r, sin_r)))
    return sin_x, cos_x


def _cos(x):
    return _sincos(x)[1]


def _terrain_h(terr, x, y):
    ph = x[..., None] * terr["freq"][:, 0] + y[..., None] * terr["freq"][:, 1] + terr["phase"]
    c, sx, sy = terr["plane"][0], terr["plane"][1], terr["plane"][2]
    return c + sx * x + sy * y + jnp.sum(terr["amp"] * _cos(ph), -1)


def _terrain_event(terr, o, d, tmax, n_march=12, n_bisect=4, n_secant=3):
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
    # the march is uniform in t, so each wave's cosine follows cos(x + (j+1)δ) = 2 cos δ cos(x + jδ) - cos(x + (j-1)δ)
    fx, fy = terr["freq"][:, 0], terr["freq"][:, 1]
    p0 = o[:, 0:1] * fx + o[:, 1:2] * fy + terr["phase"]           # [B, W]
    q = d[:, 0:1] * fx + d[:, 1:2] * fy
    step = ((tb - ta) / n_march)[:, None]
    x0 = p0 + q * ta[:, None]
    c_prev, c_cur, two_cos = _cos(x0), _cos(x0 + q * step), 2.0 * _cos(q * step)
    waves = [c_prev, c_cur]
    for _ in range(n_march - 1):
        c_prev, c_cur = c_cur, two_cos * c_cur - c_prev
        waves.append(c_cur)
    wsum = jnp.stack(waves, axis=1) @ terr["amp"]                   # [B, M+1]
    plane = c + sx * (o[:, 0:1] + ts * d[:, 0:1]) + sy * (o[:, 1:2] + ts * d[:, 1:2])
    fs = o[:, 2:3] + ts * d[:, 2:3] - plane - wsum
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

    st = (lo, hi, flo, fhi)
    for i in range(n_bisect):   # unrolled: XLA fuses the whole refinement into a few loops over the beams
        st = bisect(i, st)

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

    for i in range(n_secant):
        st = secant(i, st)
    lo, hi, flo, fhi = st
    den = flo - fhi
    t = jnp.where(jnp.abs(den) > 0, lo + (hi - lo) * flo / jnp.where(jnp.abs(den) > 0, den, 1.0), hi)
    t = jnp.clip(t, lo, hi)
    return jnp.where(found & (first > 0), t, jnp.where(found, ta, INF))


@jax.jit
def terrain_ranges(terr, origins, dirs, tmax):
    """Range of each ray to the terrain: [B] float32 m (inf: no hit). A separate executable: traced inside the
    caster, XLA's fusion of the march with its consumers cost about twice as much CPU time."""
    return _terrain_event(terr, origins, dirs, tmax)


def _terrain_normal(terr, x, y):
    ph = x[..., None] * terr["freq"][:, 0] + y[..., None] * terr["freq"][:, 1] + terr["phase"]
    g = -_sincos(ph)[0] * terr["amp"]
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


def _first_two(ev, t_out, margin, ids):
    """Reduce events [B, 1 + K] (column 0 = terrain) to the two nearest: t1, id1, t2, id2, exit1 (where the
    ray leaves the first object), margin1 (m inside its silhouette), all [B]."""
    j1 = jnp.argmin(ev, axis=1)
    pick = lambda a, j: jnp.take_along_axis(a, j[:, None], 1)[:, 0]
    ev_others = jnp.where(jnp.arange(ev.shape[1])[None] == j1[:, None], INF, ev)
    j2 = jnp.argmin(ev_others, axis=1)
    return dict(t1=pick(ev, j1), id1=pick(ids, j1), t2=pick(ev_others, j2), id2=pick(ids, j2),
                exit1=pick(t_out, j1), margin1=pick(margin, j1))


def _echoes(geom, sensor: CastParams, o, d, near, beam_idx, seed):
    """Turn the two nearest events of each beam (`_first_two`, [B] arrays) into reported echoes."""
    b = o.shape[0]
    obj = geom["obj"]
    t1, id1, t2, id2 = near["t1"], near["id1"], near["t2"], near["id2"]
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
    exit1 = near["exit1"]
    same = perm1 & (t1 + s2 < exit1) & (t1 + s2 < t2)
    t2 = jnp.where(same, t1 + s2, t2)
    id2 = jnp.where(same, id1, id2)
    margin1 = near["margin1"]
    footprint = sensor.aperture_radius + 0.5 * sensor.beam_divergence * t1
    edge = (~perm1) & (margin1 < footprint)
    p_dual = jnp.where(perm1, sensor.p_dual_volume, jnp.where(edge, sensor.p_dual_edge, 0.0))
    tmax = sensor.max_range
    valid1 = (t1 >= sensor.min_range) & (t1 < tmax)
    # echoes just past the minimum separation are hard to tell apart: ramp the chance up over `dual_ramp` m
    sep = t2 - t1
    p_dual = p_dual * jnp.clip((sep - sensor.dual_min_separation) / sensor.dual_ramp, 0.0, 1.0)
    dual = ((uni(2) < p_dual) & (sep >= sensor.dual_min_separation) & (sep <= sensor.dual_max_separation)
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


def _near_group(geom, o, d, cand, beam_idx, t_ground, seed):
    """The two nearest events of the beams of m chunks with their candidates. o, d: [m, c, 3]; cand: [m, K];
    beam_idx, t_ground: [m, c]. Returns `_first_two`'s dict of [m, c] arrays."""
    m, c, _ = o.shape
    k = cand.shape[1]
    b = m * c
    ev, t_out, margin = jax.lax.optimization_barrier(_object_events(geom["obj"], o, d, cand, beam_idx, seed))
    full = lambda first, rest: jnp.concatenate([first.reshape(b, 1), rest.reshape(b, k)], axis=1)
    ids = jnp.concatenate([jnp.zeros((b, 1), jnp.int32),
                           jnp.broadcast_to(cand[:, None], (m, c, k)).reshape(b, k)], axis=1)
    inf = jnp.full((b,), INF, _F)
    out = _first_two(full(t_ground, ev), full(inf, t_out), full(inf, margin), ids)
    return {n: v.reshape(m, c) for n, v in out.items()}


#: default candidate capacities: ((chunks, candidates each), ...) for the busiest chunks first, then the
#: candidates of every remaining chunk. Most chunks see one or two objects; the few looking along the ground
#: through the whole forest see dozens.
DEFAULT_CAPS = ((24, 64), (48, 16), 6)


def _tiers(caps, n, s1):
    """Static (start, stop, K) row ranges of the chunks sorted by candidate count, busiest first."""
    out, start = [], 0
    for h, k in caps[:-1]:
        stop = min(n, start + h)
        if stop > start:
            out.append((start, stop, min(k, s1)))
        start = stop
    if start < n:
        out.append((start, n, min(caps[-1], s1)))
    return out


@partial(jax.jit, static_argnames=("chunk", "caps"))
def cast_scan(geom, sensor: CastParams, origins, dirs, seed, t_ground=None, chunk: int = 160,
              caps: tuple = DEFAULT_CAPS):
    """Cast one scan. origins, dirs: [B, 3] float32 (world m; unit), ordered so that each consecutive `chunk`
    of beams points in a narrow cone (the culling groups them); B a multiple of `chunk`. seed: uint32 (free
    paths, noise, dual draws: everything random is a hash of (seed, beam, object, stream)). t_ground: [B]
    `terrain_ranges` of the rays, when computed beforehand (faster on a CPU: see there).

    caps (see DEFAULT_CAPS): chunks are sorted by their number of candidate objects and cast in tiers, the
    busiest `caps[0][0]` against up to `caps[0][1]` candidates each, and so on; the rest against `caps[-1]`.

    Returns (echoes, need): echoes = dict of [B] arrays: r1, r2 float32 m (first / second echo range),
    i1, i2 float32 intensity, id1, id2 int32 object (0 = terrain, j + 1 = world object j), valid1 bool (first
    echo reported), dual bool (second echo reported too); need = [tiers] int32, the most candidates of any
    chunk in each tier. need[i] > that tier's K means candidates were dropped: the caller must grow `caps`
    and cast again (`cast_with_growth`).
    """
    b = origins.shape[0]
    n = b // chunk
    s1 = geom["obj"]["kind"].shape[0]
    o = origins.reshape(n, chunk, 3)
    d = dirs.reshape(n, chunk, 3)
    score, count = _cull(geom["obj"], o, d, sensor.max_range)
    beam_idx = jnp.arange(b, dtype=jnp.uint32).reshape(n, chunk)
    if t_ground is None:
        t_ground = _terrain_event(geom["terrain"], origins, dirs, sensor.max_range)
    t_ground = t_ground.reshape(n, chunk)
    rank = jnp.argsort(-count)
    near, need = None, []
    for start, stop, k in _tiers(caps, n, s1):
        idx = rank[start:stop]
        res = _near_group(geom, o[idx], d[idx], _select(score[idx], k), beam_idx[idx], t_ground[idx], seed)
        if near is None:
            near = {name: jnp.zeros((n, chunk), v.dtype) for name, v in res.items()}
        near = {name: near[name].at[idx].set(res[name]) for name in near}
        need.append(count[rank[start]])
    near = {name: v.reshape(b) for name, v in near.items()}
    out = _echoes(geom, sensor, origins, dirs, near, beam_idx.reshape(b), seed)
    return out, jnp.stack(need).astype(jnp.int32)


def cast_with_growth(geom, sensor: VLP16, origins, dirs, seed: int, chunk: int = 160,
                     caps: tuple = DEFAULT_CAPS):
    """`cast_scan` with the overflow check. When a tier overflowed, the busiest tier gets a larger capacity
    (next power of two) or the tier above a lower one takes twice as many chunks; then it casts again.
    Returns (echoes as numpy arrays, caps used: pass them to the next scan to keep one compilation)."""
    o = jnp.asarray(origins, _F)
    d = jnp.asarray(dirs, _F)
    params = sensor.cast_params()
    t_ground = terrain_ranges(geom["terrain"], o, d, params.max_range)
    n = len(origins) // chunk
    s1 = int(geom["obj"]["kind"].shape[0])
    while True:
        out, need = cast_scan(geom, params, o, d, jnp.uint32(seed & 0xFFFFFFFF), t_ground, chunk=chunk, caps=caps)
        need = [int(v) for v in np.asarray(need)]
        tiers = _tiers(caps, n, s1)
        over = [i for i, (t, nd) in enumerate(zip(tiers, need)) if nd > t[2]]
        if not over:
            return {k: np.asarray(v) for k, v in out.items()}, caps
        heavy = [list(hk) for hk in caps[:-1]]
        for i in over:
            if i == 0:
                heavy[0][1] = int(2 ** np.ceil(np.log2(need[0])))
            else:
                heavy[i - 1][0] = min(n, 2 * heavy[i - 1][0])
        caps = tuple(tuple(hk) for hk in heavy) + (caps[-1],)


def cast_rays(world: World, origins: np.ndarray, dirs: np.ndarray, sensor: VLP16 | None = None, seed: int = 0,
              block: int | None = None, geom: dict | None = None) -> dict:
    """Host convenience for arbitrary rays (tests, probes). origins, dirs: [N, 3] m / unit world. Rays are cast
    in the given order, 160 at a time (give neighbouring rays similar directions: they are culled together),
    padded to a multiple of `block` rays (default: one scan's beams, so that it shares `simulate`'s compiled
    caster).

    Returns numpy arrays [N]: r1, r2 (m; noisy as `sensor` says), i1, i2, valid1, dual, cls1, cls2 (class ids
    of the echoes' objects; ground = 1) and obj1, obj2 (world object index, -1 = terrain).
    """
    from ftjax.sim.world import CLASS_IDS

    sensor = VLP16() if sensor is None else sensor
    geom = world_geometry(world) if geom is None else geom
    block = sensor.n_beams if block is None else int(block)
    chunk = 160 if block % 160 == 0 else 1
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = len(o)
    res = {}
    for s0 in range(0, n, block):
        ob, db = o[s0:s0 + block], d[s0:s0 + block]
        pad = block - len(ob)
        if pad:
            ob = np.concatenate([ob, np.repeat(ob[-1:], pad, 0)])
            db = np.concatenate([db, np.repeat(db[-1:], pad, 0)])
        part, _ = cast_with_growth(geom, sensor, ob, db, seed + s0, chunk=chunk)
        for k, v in part.items():
            res.setdefault(k, []).append(v[:block - pad])
    res = {k: np.concatenate(v) for k, v in res.items()}
    cls_of = np.concatenate([[CLASS_IDS["ground"]], world.cls])
    res["obj1"] = res["id1"] - 1
    res["obj2"] = res["id2"] - 1
    res["cls1"] = cls_of[res["id1"]]
    res["cls2"] = cls_of[res["id2"]]
    return res
