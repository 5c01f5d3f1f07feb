"""Line walk (spec §5.2): OHM's invariants (hypothesis) and bit equality with ohm_ref.walk_line."""
import importlib.util

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from ftjax.mapping.keys import point_to_key_np
from ftjax.mapping.params import MapParams
from ftjax.mapping.walk import walk_rays, walk_steps_needed_np

P = MapParams()
RES = P.resolution
N_PROP, M_PROP = 32, 64


@pytest.fixture(scope="module")
def ohm_ref(shared):
    path = shared("reference", "ohm_ref.py")
    spec = importlib.util.spec_from_file_location("ohm_ref", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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
