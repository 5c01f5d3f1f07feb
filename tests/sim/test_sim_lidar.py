"""Simulated lidar: analytic ranges, terrain hits, permeable volumes, dual returns, the VLP-16 beam pattern,
determinism."""
import numpy as np
import pytest

from ftjax.sim import VLP16, cast_rays, make_world, plan_path, recording_rays, simulate
from ftjax.sim.lidar import VLP16_LASER_ELEVATIONS
from ftjax.sim.world import CLASS_IDS, custom_world

EXACT = VLP16(range_noise=0.0, dropout=0.0, intensity_noise=0.0, p_dual_volume=0.0, p_dual_edge=0.0)


@pytest.fixture(scope="module")
def rec():
    """A small scene, 5 scans (0.5 s): the same shapes as the bag tests, so one compilation serves both."""
    w = make_world(1, size=(12.0, 12.0))
    return simulate(w, plan_path(w, 1, 0.5), 0.5, seed=1)


def test_trunk_and_rock_hit_at_the_analytic_range():
    w = custom_world([
        dict(shape="cylinder", base=(5.0, 0.0, -0.2), axis=(0, 0, 1), length=8.0, radius=0.2, cls="trunk",
             material="bark"),
        dict(shape="ellipsoid", center=(4.0, 3.0, 0.5), radii=(0.5, 0.5, 0.5), cls="rock", material="rock"),
    ])
    b = np.linspace(-0.19, 0.19, 161)
    o = np.stack([np.zeros_like(b), b, np.ones_like(b)], 1)
    flat = cast_rays(w, o, np.tile([1.0, 0.0, 0.0], (len(b), 1)), EXACT)
    expect = 5.0 - np.sqrt(0.04 - b ** 2)
    assert flat["valid1"].all() and (flat["cls1"] == CLASS_IDS["trunk"]).all()
    np.testing.assert_allclose(flat["r1"], expect, atol=2e-5)
    # a downward-tilted ray: the range grows by |d| / d_x
    d = np.array([1.0, 0.0, -0.1])
    tilt = cast_rays(w, o, np.tile(d, (len(b), 1)), EXACT)
    np.testing.assert_allclose(tilt["r1"], expect * np.linalg.norm(d), atol=2e-5)
    # a sphere: straight at its centre, and off-centre by 0.3 m
    o2 = np.array([[0.0, 3.0, 0.5], [0.0, 3.3, 0.5]])
    rock = cast_rays(w, o2, np.tile([1.0, 0.0, 0.0], (2, 1)), EXACT)
    np.testing.assert_allclose(rock["r1"], [3.5, 4.0 - np.sqrt(0.25 - 0.09)], atol=2e-5)
    assert (rock["cls1"] == CLASS_IDS["rock"]).all()


def test_ground_hits_lie_on_the_terrain_and_are_the_first_crossing():
    w = make_world(7, density=0.0)
    rng = np.random.default_rng(0)
    n = 2000
    el = np.deg2rad(rng.uniform(-60, -3, n))
    az = np.sort(rng.uniform(0, 2 * np.pi, n))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    o = np.tile([1.0, -2.0, w.terrain_height(np.array([1.0, -2.0])) + 1.2], (n, 1))
    res = cast_rays(w, o, d, EXACT)
    hit = res["valid1"]
    assert hit.mean() > 0.99
    p = o[hit] + res["r1"][hit, None] * d[hit]
    np.testing.assert_allclose(p[:, 2], w.terrain_height(p[:, :2]), atol=2e-4)
    # points along each ray before the hit are above the ground
    f = np.linspace(0.0, 0.995, 60)
    before = o[hit, None] + (f[None, :, None] * res["r1"][hit, None, None]) * d[hit, None]
    assert (before[..., 2] > w.terrain_height(before[..., :2]) - 1e-4).all()
    assert (res["cls1"][hit] == CLASS_IDS["ground"]).all()


def test_permeable_volume_pass_fraction_follows_the_density_law():
    lam, radius = 2.0, 0.5
    w = custom_world([
        dict(shape="cylinder", base=(3.0, 0.0, 0.0), axis=(0, 0, 1), length=3.0, radius=radius, cls="grass",
             material="grass", density=lam),
        dict(shape="cylinder", base=(6.0, 0.0, -0.5), axis=(0, 0, 1), length=4.0, radius=1.0, cls="trunk",
             material="bark"),
    ])
    n = 28800
    z = np.linspace(0.5, 2.5, n)
    o = np.stack([np.zeros(n), np.zeros(n), z], 1)
    res = cast_rays(w, o, np.tile([1.0, 0.0, 0.0], (n, 1)), EXACT)
    chord = 2 * radius
    passed = np.mean(res["cls1"] == CLASS_IDS["trunk"])
    p = np.exp(-lam * chord)
    assert abs(passed - p) < 4 * np.sqrt(p * (1 - p) / n), (passed, p)
    inside = res["cls1"] == CLASS_IDS["grass"]
    assert inside.sum() + (res["cls1"] == CLASS_IDS["trunk"]).sum() == n
    depth = res["r1"][inside] - (3.0 - radius)
    assert depth.min() >= -1e-5 and depth.max() <= chord + 1e-5         # hits land inside the volume
    mean = 1 / lam - chord * np.exp(-lam * chord) / (1 - np.exp(-lam * chord))   # truncated exponential
    assert abs(depth.mean() - mean) < 0.01


def test_dual_returns_fraction_order_and_separation(rec):
    pts = rec.points
    sec = pts["secondary"].astype(bool)
    beams = rec.stats["beams_with_echo"]
    frac = sec.sum() / beams
    assert 0.005 < frac < 0.05, frac
    idx = np.flatnonzero(sec)
    # the far echo directly follows its near echo, on the same beam (ring, time)
    assert (pts["ring"][idx] == pts["ring"][idx - 1]).all() and (pts["time"][idx] == pts["time"][idx - 1]).all()
    assert (pts["return_type"][idx] == 2).all() and (pts["return_type"][idx - 1] == 1).all()
    assert (pts["return_type"][~sec & np.isin(np.arange(len(sec)), idx - 1, invert=True)] == 3).all()
    r = np.sqrt(pts["x"].astype(np.float64) ** 2 + pts["y"] ** 2 + pts["z"] ** 2)
    sep = r[idx] - r[idx - 1]
    assert sep.min() >= rec.sensor.dual_min_separation - 0.01
    assert sep.max() <= rec.sensor.dual_max_separation + 0.01
    assert 1.2 < np.median(sep) < 6.0
    # ray view: secondary rays start at their primary sample
    rays = recording_rays(rec)
    np.testing.assert_array_equal(rays.origins[idx], rays.samples[idx - 1])
    assert (rays.return_number[idx] == 1).all() and rays.return_number.sum() == len(idx)


def test_vlp16_rings_azimuth_steps_and_scan_period(rec):
    s = rec.sensor
    pts = rec.points
    x, y, z = (pts[k].astype(np.float64) for k in "xyz")
    el = np.degrees(np.arctan2(z, np.hypot(x, y)))
    table = np.sort(np.asarray(VLP16_LASER_ELEVATIONS, np.float64))
    np.testing.assert_allclose(el, table[pts["ring"]], atol=1e-3)
    assert set(np.unique(pts["ring"])) == set(range(16))
    az = np.degrees(np.arctan2(y, x)) % 360.0
    k = np.floor(pts["time"].astype(np.float64) * s.rate_hz * s.n_azimuth + 0.01)   # laser offsets < 0.63 step
    d = (az - 0.2 * k + 180.0) % 360.0 - 180.0
    assert np.abs(d).max() < 1e-3                        # one firing sequence per 0.2° step
    assert pts["time"].min() >= 0 and pts["time"].max() < 0.1
    np.testing.assert_allclose(np.diff(rec.scan_stamps), 0.1, atol=1e-12)
    assert rec.n_scans == 5
    assert 0 < pts["intensity"].min() + 1 and pts["intensity"].max() <= 255
    # per scan, points are in firing order
    for kk in range(rec.n_scans):
        t = rec.scan(kk)["time"]
        assert (np.diff(t) >= 0).all()


def test_point_classes_are_ground_truth(rec):
    w = rec.world
    rays = recording_rays(rec)
    obj = rec.point_object
    terrain = obj < 0
    s = rays.samples
    # every echo lies on (or, for volumes, inside) the object it is attributed to; noise is 2 mm
    np.testing.assert_allclose(s[terrain, 2], w.terrain_height(s[terrain, :2]), atol=0.02)
    j = obj[~terrain]
    u = np.einsum("nij,nj->ni", w.A[j], s[~terrain] - w.p[j])
    grow = 1.0 + 0.02 / w.edge_radius[j]
    length = 1.0 / np.linalg.norm(w.A[j][:, 2, :], axis=1)
    sphere = np.linalg.norm(u, axis=1) <= grow
    cyl = (np.hypot(u[:, 0], u[:, 1]) <= grow) & (u[:, 2] >= -0.02 / length) & (u[:, 2] <= 1 + 0.02 / length)
    assert np.where(w.kind[j] == 0, sphere, cyl).all()
    # classify() agrees except where a volume overlaps a higher-priority object (shrub or stem inside grass)
    got = w.classify(s, tol=0.02)
    assert np.mean(got == rec.point_class) > 0.9
    assert (got[rec.point_class == CLASS_IDS["trunk"]] == CLASS_IDS["trunk"]).all()


def test_simulation_is_deterministic(rec):
    again = simulate(rec.world, plan_path(rec.world, 1, 0.5), 0.5, seed=1)
    for k in rec.points:
        np.testing.assert_array_equal(rec.points[k], again.points[k])
    other = simulate(rec.world, plan_path(rec.world, 1, 0.5), 0.5, seed=2)
    assert len(other.points["x"]) != len(rec.points["x"]) or not np.array_equal(other.points["x"], rec.points["x"])


def test_intensity_depends_on_material():
    w = custom_world([
        dict(shape="cylinder", base=(4.0, -1.0, -0.2), axis=(0, 0, 1), length=4.0, radius=0.3, cls="trunk",
             material="bark"),
        dict(shape="ellipsoid", center=(4.0, 1.0, 1.0), radii=(0.3, 0.3, 0.3), cls="rock", material="rock"),
    ])
    o = np.tile([0.0, 0.0, 1.0], (2, 1))
    d = np.array([[4.0, -1.0, 0.0], [4.0, 1.0, 0.0]])
    res = cast_rays(w, o, d, EXACT)
    assert res["cls1"].tolist() == [CLASS_IDS["trunk"], CLASS_IDS["rock"]]
    assert res["i1"][1] > 1.5 * res["i1"][0]        # rock (0.50) reflects about twice as much as bark (0.24)
