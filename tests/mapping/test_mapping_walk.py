"""Line walk (spec §5.2): OHM's invariants (hypothesis) and bit equality with ohm_ref.walk_line."""

import jax
import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from ftjax.mapping.keys import point_to_key_np
from ftjax.mapping.params import MapParams
from ftjax.mapping.walk import walk_rays, walk_rays_merge, walk_rays_scan, walk_steps_needed_np

P = MapParams()
RES = P.resolution
N_PROP, M_PROP = 32, 64


def _walk(start, end, M, exs, exe, ray_valid=None):
    ks, vs = point_to_key_np(start, P)
    ke, ve = point_to_key_np(end, P)
    w = walk_rays(start, end, ks, ke, RES, M, exs, exe, ray_valid=ray_valid)
    return ks, ke, jax.tree.map(np.asarray, w)


def _random_rays(rng, n):
    s = rng.uniform(-6, 6, (n, 3))
    e = s + rng.normal(size=(n, 3)) * rng.uniform(0, 1.0, (n, 1))
    q = n // 8
    e[:q] = s[:q]                                            # zero length
    e[q:2 * q] = s[q:2 * q] + rng.normal(size=(q, 3)) * 1e-4  # below OHM's length epsilon, often same voxel
    e[2 * q:3 * q, 1:] = s[2 * q:3 * q, 1:]                  # x-aligned
    e[3 * q:4 * q, :2] = s[3 * q:4 * q, :2]                  # z-aligned
    s[4 * q:5 * q] = np.round(s[4 * q:5 * q] / RES) * RES    # starts exactly on voxel faces
    e[5 * q:6 * q] = np.round(e[5 * q:6 * q] / RES) * RES    # ends exactly on voxel faces
    return s, e


def test_walk_bit_equal_to_ohm_ref(ohm_ref):
    ref_p = ohm_ref.Params()
    rng = np.random.default_rng(7)
    n, M = 512, 64
    s, e = _random_rays(rng, n)
    exs = rng.uniform(size=n) < 0.4
    exe = rng.uniform(size=n) < 0.5
    ks, ke, w = _walk(s, e, M, exs, exe)
    assert not w.overflow.any()
    n_bit_exact_rays = 0
    for i in range(n):
        ref = ohm_ref.walk_line(s[i], e[i], tuple(ks[i]), tuple(ke[i]), ref_p, exclude_start=bool(exs[i]),
                                exclude_end=bool(exe[i]))
        k = w.n_visits[i]
        assert w.valid[i, :k].all() and not w.valid[i, k:].any()
        assert [tuple(x) for x in w.keys[i, :k]] == [r[0] for r in ref], i
        r_enter = np.array([r[1] for r in ref], float)
        r_exit = np.array([r[2] for r in ref], float)
        d = e[i] - s[i]
        # ohm_ref's `d @ d` goes through the BLAS dot, which on this machine fuses multiply-adds; OHM (glm::dot)
        # and ftjax round each product. Where the two squared lengths agree the walk must agree bit for bit;
        # otherwise the ranges differ by a few ulp of the length.
        if d @ d == (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]:
            assert np.array_equal(w.enter[i, :k], r_enter), i
            assert np.array_equal(w.exit[i, :k], r_exit), i
            n_bit_exact_rays += 1
        else:
            np.testing.assert_allclose(w.enter[i, :k], r_enter, rtol=0, atol=1e-14)
            np.testing.assert_allclose(w.exit[i, :k], r_exit, rtol=0, atol=1e-14)
    assert n_bit_exact_rays > n // 2


def test_overflow_flag_and_prefix():
    rng = np.random.default_rng(2)
    n = 64
    s = rng.uniform(-3, 3, (n, 3))
    e = s + rng.normal(size=(n, 3)) * 0.6
    exs = np.zeros(n, bool)
    exe = rng.uniform(size=n) < 0.5
    ks, ke, small = _walk(s, e, 8, exs, exe)
    _, _, full = _walk(s, e, 64, exs, exe)
    assert not full.overflow.any()
    needed = walk_steps_needed_np(ks, ke) - exe.astype(int)
    assert np.array_equal(full.n_visits, needed)
    assert np.array_equal(small.overflow, needed > 8)
    assert small.overflow.any() and not small.overflow.all()
    assert np.array_equal(small.n_visits, np.minimum(needed, 8))
    for i in range(n):
        k = small.n_visits[i]
        assert np.array_equal(small.keys[i, :k], full.keys[i, :k])
        assert np.array_equal(small.exit[i, :k], full.exit[i, :k])


def test_invalid_rays_have_no_visits():
    s = np.array([[0.0, 0, 0], [0.0, 0, 0]])
    e = np.array([[50.0, 0, 0], [0.35, 0, 0]])
    _, _, w = _walk(s, e, 8, np.zeros(2, bool), np.zeros(2, bool), ray_valid=np.array([False, True]))
    assert w.n_visits.tolist() == [0, 4] and w.overflow.tolist() == [False, False]


def test_degenerate_rays():
    s = np.array([[0.01, 0.02, 0.03], [0.01, 0.02, 0.03], [0.05, 0.05, 0.05]])
    e = np.array([[0.01, 0.02, 0.03], [0.0105, 0.02, 0.03], [0.15, 0.05, 0.05]])
    _, _, w = _walk(s, e, 4, np.zeros(3, bool), np.zeros(3, bool))
    assert w.n_visits.tolist() == [1, 1, 2]
    assert w.enter[0, 0] == 0.0 and w.exit[0, 0] == 0.0          # zero length
    assert w.exit[1, 0] == 0.0                                    # |d|^2 <= 1e-6: length 0 (OHM epsilon)
    # one full voxel along x from a centre: exits the first voxel at 0.05, ends at 0.1
    assert abs(w.exit[2, 0] - 0.05) < 1e-15 and abs(w.exit[2, 1] - 0.1) < 1e-15


def _segment_hits_box(s, e, lo, hi):
    d = e - s
    t0, t1 = 0.0, 1.0
    for a in range(3):
        if d[a] == 0:
            if s[a] < lo[a] or s[a] > hi[a]:
                return False
            continue
        ta, tb = (lo[a] - s[a]) / d[a], (hi[a] - s[a]) / d[a]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    return t0 <= t1


_coord = st.floats(-8.0, 8.0, allow_nan=False, width=64)


@settings(max_examples=25, deadline=None)
@given(start=hnp.arrays(np.float64, (N_PROP, 3), elements=_coord),
       delta=hnp.arrays(np.float64, (N_PROP, 3), elements=st.floats(-1.0, 1.0, allow_nan=False)),
       axis_mask=hnp.arrays(np.bool_, (N_PROP, 3)))
def test_walk_invariants(start, delta, axis_mask):
    end = start + np.where(axis_mask, 0.0, delta)  # some rays axis-aligned or degenerate
    zeros = np.zeros(N_PROP, bool)
    ks, ke, w = _walk(start, end, M_PROP, zeros, zeros)
    assert not w.overflow.any()
    assert np.array_equal(w.n_visits, walk_steps_needed_np(ks, ke))
    for i in range(N_PROP):
        k = w.n_visits[i]
        keys = w.keys[i, :k].astype(np.int64)
        assert tuple(keys[0]) == tuple(ks[i]) and tuple(keys[-1]) == tuple(ke[i])
        steps = np.abs(np.diff(keys, axis=0)).sum(axis=1)
        assert (steps == 1).all()                                    # 6-connected, one axis by one voxel
        dist = np.abs(keys - ke[i]).sum(axis=1)
        assert (np.diff(dist) < 0).all()                             # strictly approaching K1
        assert (np.diff(w.exit[i, :k]) >= -1e-12).all()
        assert np.array_equal(w.enter[i, 1:k], w.exit[i, :k - 1])
        for g in keys:
            lo = g * RES - 1e-3
            assert _segment_hits_box(start[i], end[i], lo, lo + RES + 2e-3), (i, g)


@settings(max_examples=10, deadline=None)
@given(start=hnp.arrays(np.float64, (N_PROP, 3), elements=_coord),
       delta=hnp.arrays(np.float64, (N_PROP, 3), elements=st.floats(-1.0, 1.0, allow_nan=False)),
       exs=hnp.arrays(np.bool_, (N_PROP,)), exe=hnp.arrays(np.bool_, (N_PROP,)))
def test_walk_exclusions(start, delta, exs, exe):
    end = start + delta
    zeros = np.zeros(N_PROP, bool)
    ks, ke, full = _walk(start, end, M_PROP, zeros, zeros)
    _, _, w = _walk(start, end, M_PROP, exs, exe)
    for i in range(N_PROP):
        lo = 1 if exs[i] else 0
        hi = full.n_visits[i] - (1 if exe[i] else 0)
        if full.n_visits[i] == 1 and exs[i]:
            continue  # OHM steps away from K0 == K1 before the loop; covered by the ohm_ref comparison
        assert np.array_equal(w.keys[i, :w.n_visits[i]], full.keys[i, lo:max(hi, lo)])


# ---------------------------------------------------------------------------------------------------------
# Merge walk (the public walk_rays) against the sequential scan walk, bit for bit
# ---------------------------------------------------------------------------------------------------------
N_EQ, M_EQ = 256, 64
_FIELDS = ("keys", "enter", "exit", "valid", "n_visits", "overflow")


def _assert_walks_identical(a, b, what=""):
    for f in _FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        if x.dtype == np.float64:
            x, y = x.view(np.uint64), y.view(np.uint64)  # bit patterns: -0.0, inf and every last bit count
        bad = np.argwhere(x != y)
        assert bad.size == 0, f"{what} {f} differs at {bad[:3].tolist()}"


def _pad(x, n):
    x = np.asarray(x)
    if len(x) >= n:
        return x[:n]
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)])


def visit_tuples(keys, enter, exit_, valid):
    """One ray's valid visits in slot order, as (key, enter bits, exit bits) tuples (bit-exact comparisons)."""
    return [(tuple(k), a.view(np.uint64).item(), b.view(np.uint64).item())
            for k, a, b, v in zip(keys, enter, exit_, valid) if v]


def padded_case(s, e, exs=None, exe=None, rv=None):
    """N_EQ rays (padded by repeating the last) with their flags (defaults: no exclusions, all valid) and keys.
    Returns (s, e, exs, exe, rv, ks, ke)."""
    n = N_EQ
    s, e = _pad(s, n), _pad(e, n)
    exs = np.zeros(n, bool) if exs is None else _pad(exs, n)
    exe = np.zeros(n, bool) if exe is None else _pad(exe, n)
    rv = np.ones(n, bool) if rv is None else _pad(rv, n)
    return s, e, exs, exe, rv, point_to_key_np(s, P)[0], point_to_key_np(e, P)[0]


def _compare_all(s, e, exs=None, exe=None, rv=None, M=M_EQ, expect_fast=True, what=""):
    """walk_rays (merge), the merge placement with its bracket check, and the scan fallback vs walk_rays_scan."""
    s, e, exs, exe, rv, ks, ke = padded_case(s, e, exs, exe, rv)
    ref = walk_rays_scan(s, e, ks, ke, RES, M, exs, exe, rv)
    _assert_walks_identical(ref, walk_rays(s, e, ks, ke, RES, M, exs, exe, rv), what + " walk_rays")
    merged, ok = walk_rays_merge(s, e, ks, ke, RES, M, exs, exe, rv, check=True, mode="merge")
    if expect_fast:
        assert bool(ok), what + ": the merge placement's envelope or correction bracket failed"
    if bool(ok):
        _assert_walks_identical(ref, merged, what + " merge")
    fallback, _ = walk_rays_merge(s, e, ks, ke, RES, M, exs, exe, rv, mode="scan")
    _assert_walks_identical(ref, fallback, what + " fallback")
    return jax.tree.map(np.asarray, ref)


def _flags(rng, n):
    return rng.uniform(size=n) < 0.4, rng.uniform(size=n) < 0.5, rng.uniform(size=n) < 0.95


NEAR_AND_FAR = (0.0, 1000.0, np.array([-1000.0, 1000.0, -3.0]))
EXCLUSION_PAIRS = ((False, False), (True, True), (True, False), (False, True))


def near_and_far_rays(rng, offsets=NEAR_AND_FAR):
    """N_EQ random rays (`_random_rays`) stretched to up to ~60 visits, shifted by each offset: yields (offset,
    start, end). The caller draws its flags after each yield (the rng order of the tests' cases)."""
    for offset in offsets:
        s, e = _random_rays(rng, N_EQ)
        e = s + (e - s) * 1.4
        yield offset, s + offset, e + offset


def tie_cases(pairs=EXCLUSION_PAIRS):
    """The adversarial tie rays (`_tie_rays`) in slices of N_EQ, each with every (exclude_start, exclude_end)
    pair of `pairs`: yields (label, start, end, exclude_start, exclude_end)."""
    s, e = _tie_rays()
    for lo in range(0, len(s), N_EQ):
        sl = slice(lo, lo + N_EQ)
        n = len(s[sl])
        for exs, exe in pairs:
            yield f"ties {lo} {exs} {exe}", s[sl], e[sl], np.full(n, exs), np.full(n, exe)


def no_length_rays(rng):
    """N_EQ rays below OHM's length epsilon (|d|^2 < 1e-6: no length, every range 0), half of them starting on
    voxel faces or corners (so that tiny rays cross several faces), every fourth of zero length."""
    s = rng.uniform(-3, 3, (N_EQ, 3))
    s[: N_EQ // 2] = np.round(s[: N_EQ // 2] / RES) * RES
    e = s + rng.normal(size=(N_EQ, 3)) * 3e-4
    e[::4] = s[::4]
    return s, e


def test_merge_equals_scan_random_rays_near_and_far():
    rng = np.random.default_rng(11)
    for offset, s, e in near_and_far_rays(rng, (0.0, 1000.0, -1000.0, NEAR_AND_FAR[2])):
        w = _compare_all(s, e, *_flags(rng, N_EQ), what=f"offset {offset}")
        assert w.n_visits.max() > 10 and not w.overflow.any()


def _tie_rays():
    """Adversarial rays: exact ties between axes (45 degree diagonals from voxel centres, corners and faces),
    axis-aligned rays (dt = inf on two axes, |delta| = 0), near-axis rays (huge dt), rays along faces, far
    from the origin and negative."""
    rays = []
    for base in (0.0, 1000.0, -1000.0, -0.35):
        for anchor in (0.05, 0.0, 0.1, 0.0500000000001):  # centre, corner/face, face, just off centre
            c = np.full(3, base + anchor)
            for d in ((1, 1, 0), (1, 1, 1), (-1, -1, -1), (1, -1, 1), (0, 1, 1), (1, 0, -1), (1, 0, 0), (0, 0, -1),
                      (1, 1e-12, 0), (1e-9, 1, 1), (1, 1, 1 + 1e-15), (3, 3, 1), (2, 1, 0)):
                for length in (0.73, 2.0, 0.1):
                    d = np.asarray(d, float)
                    rays.append((c, c + d / np.abs(d).max() * length))
    rays = np.array(rays)
    return rays[:, 0], rays[:, 1]


def test_merge_equals_scan_adversarial_ties():
    for what, s, e, exs, exe in tie_cases(EXCLUSION_PAIRS[:3]):
        _compare_all(s, e, exs=exs, exe=exe, what=what)
    s, e = _tie_rays()
    ks, _ = point_to_key_np(s, P)
    ke, _ = point_to_key_np(e, P)
    assert (walk_steps_needed_np(ks, ke) > 20).any()                # the long diagonals tie on every step


def test_merge_zero_and_subepsilon_lengths_are_all_ties():
    rng = np.random.default_rng(5)
    s, e = no_length_rays(rng)
    ks, _ = point_to_key_np(s, P)
    ke, _ = point_to_key_np(e, P)
    assert (walk_steps_needed_np(ks, ke) > 1).sum() > 20      # face crossings that are all exact ties
    _compare_all(s, e, *_flags(rng, N_EQ), what="no length")


def test_merge_overflow_takes_the_fallback_and_keeps_the_prefix():
    rng = np.random.default_rng(8)
    s = rng.uniform(-3, 3, (N_EQ, 3))
    e = s + rng.normal(size=(N_EQ, 3)) * 0.8
    exs, exe, rv = _flags(rng, N_EQ)
    w = _compare_all(s, e, M=8, exs=exs, exe=exe, rv=rv, expect_fast=False, what="overflow")
    assert w.overflow.any() and not w.overflow.all()


_far = st.floats(-1100.0, 1100.0, allow_nan=False, width=64)
# hypothesis arguments of the walk property tests (here and in test_mapping_visits.py)
RAY_PROPERTY_ARGS = dict(start=hnp.arrays(np.float64, (N_EQ, 3), elements=_far),
                         delta=hnp.arrays(np.float64, (N_EQ, 3), elements=st.floats(-1.8, 1.8, allow_nan=False)),
                         snap=hnp.arrays(np.int8, (N_EQ,), elements=st.integers(0, 3)),
                         exs=hnp.arrays(np.bool_, (N_EQ,)), exe=hnp.arrays(np.bool_, (N_EQ,)))


def snapped_rays(start, delta, snap):
    """snap 1: start on a voxel face grid, 2: start at a centre with a 45-degree diagonal, 3: integer-ish delta.
    Returns (start, end)."""
    start = np.where((snap == 1)[:, None], np.round(start / RES) * RES, start)
    centre = (np.floor(start / RES) + 0.5) * RES
    diag = np.sign(delta) * np.abs(delta).max(axis=1, keepdims=True)
    start = np.where((snap == 2)[:, None], centre, start)
    delta = np.where((snap == 2)[:, None], diag, delta)
    delta = np.where((snap == 3)[:, None], np.round(delta, 1), delta)
    return start, start + delta


@settings(max_examples=10, deadline=None)
@given(**RAY_PROPERTY_ARGS)
def test_merge_equals_scan_property(start, delta, snap, exs, exe):
    start, end = snapped_rays(start, delta, snap)
    _compare_all(start, end, exs=exs, exe=exe, what="property")


# ---------------------------------------------------------------------------------------------------------
# Ray filters (spec §5.1)
# ---------------------------------------------------------------------------------------------------------
from ftjax.mapping.filters import filter_rays  # noqa: E402

_filter = jax.jit(filter_rays, static_argnames="params")


def test_filter_rejects_non_finite_and_clips_length():
    p = MapParams(ray_length_max=5.0)
    o = np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 0, 0], [1, 2, 3], [0, 0, 0]])
    s = np.array([[1.0, 1, 1], [1, 1, 1], [np.inf, 0, 0], [8, -2, 7], [0, 0, 5.0]])
    f = jax.tree.map(np.asarray, _filter(o, s, params=p))
    assert f.valid.tolist() == [True, False, False, True, True]
    assert f.clipped_end.tolist() == [False, False, False, True, False]   # exactly 5 m is not clipped
    r = s[3] - o[3]
    L = np.sqrt((r[0] * r[0] + r[1] * r[1]) + r[2] * r[2])
    assert np.array_equal(f.end[3], o[3] + r / L * 5.0)                   # OHM's operation order, bit for bit
    assert np.array_equal(f.end[0], s[0]) and np.array_equal(f.start[3], o[3])
    assert np.isfinite(f.start).all() and np.isfinite(f.end).all()      # invalid rays get harmless endpoints


def test_filter_clip_box():
    p = MapParams(resolution=0.2, clip_box=(-1.0, -1.0, -1.0, 2.0, 2.0, 2.0))
    o = np.array([[-2.0, 0, 0], [0, 0, 3], [0.5, 0.5, 0.5], [-3, -3, -3], [0.5, 0.5, 0.5], [5, 5, 5], [-2, 0.3, 0.1]])
    s = np.array([[3.0, 0, 0], [0, 0, -2], [1.0, 1.5, 0.2], [-3, -3, 5], [4, 0.5, 0.5], [6, 6, 6], [0.0, 0.3, 0.1]])
    f = jax.tree.map(np.asarray, _filter(o, s, params=p))
    assert f.valid.tolist() == [True, True, True, False, True, False, True]
    assert f.clipped_start.tolist() == [True, True, False, False, False, False, True]
    assert f.clipped_end.tolist() == [True, True, False, False, True, False, False]
    np.testing.assert_allclose(f.start[0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.end[0], [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.start[1], [0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(f.end[1], [0, 0, -1], atol=1e-12)
    assert np.array_equal(f.start[2], o[2]) and np.array_equal(f.end[2], s[2])   # inside: untouched
    np.testing.assert_allclose(f.end[4], [2, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(f.start[6], [-1, 0.3, 0.1], atol=1e-12)
    assert np.array_equal(f.end[6], s[6])
