"""Voxel keys (spec §1.2) against ohm_ref.voxel_key / voxel_centre and OHM's Keys.* expectations."""

import jax
import numpy as np
import pytest

from ftjax.mapping.keys import point_to_key, point_to_key_np, voxel_centre, voxel_centre_np
from ftjax.mapping.params import MapParams

P = MapParams()
_key_jit = jax.jit(lambda p: point_to_key(p, P))
_centre_jit = jax.jit(lambda k: voxel_centre(k, P))


def _boundary_points():
    R = P.region_size
    vals = []
    for k in range(-70, 71):
        v = k * P.resolution
        vals += [v, np.nextafter(v, -np.inf), np.nextafter(v, np.inf)]
    for r in range(-3, 4):
        face = (r - 0.5) * R
        for off in (0.0, 1e-6, -1e-6, 5e-7, -5e-7, 2e-6, -2e-6, 1e-12, -1e-12):
            vals.append(face + off)
        vals += [np.nextafter(face, -np.inf), np.nextafter(face, np.inf)]
    vals = np.array(vals)
    rng = np.random.default_rng(3)
    pts = np.stack([rng.permutation(vals) for _ in range(3)], axis=1)
    return np.concatenate([pts, rng.uniform(-20, 20, (500, 3))])


def test_region_boundary_expectations():
    # OHM Keys.*: region 0 spans [-R/2, R/2): its min is inside, max - eps inside, max in the next region.
    R = P.region_size
    pts = np.array([[-R / 2] * 3, [R / 2 - 1e-9] * 3, [R / 2] * 3, [-R / 2 - 1e-9] * 3, [-0.05, 0.05, -9.65]])
    key, valid = point_to_key_np(pts, P)
    assert valid.all()
    assert key[0].tolist() == [-16, -16, -16]       # region 0, local 0
    assert key[1].tolist() == [15, 15, 15]          # region 0, local 31
    assert key[2].tolist() == [16, 16, 16]          # region 1, local 0
    assert key[3].tolist() == [-17, -17, -17]       # region -1, local 31
    assert key[4].tolist() == [-1, 0, -97]
    # Away from region faces the key is floor(p/res).
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, (2000, 3))
    k, _ = point_to_key_np(p, P)
    near_face = np.abs((p / P.region_size + 0.5) - np.round(p / P.region_size + 0.5)) < 1e-5
    ok = ~near_face.any(axis=1)
    assert np.array_equal(k[ok], np.floor(p[ok] / P.resolution).astype(np.int32))


def test_keys_match_ohm_ref_at_boundaries(ohm_ref):
    ref_p = ohm_ref.Params()
    pts = _boundary_points()
    k_np, v_np = point_to_key_np(pts, P)
    k_j, v_j = (np.asarray(a) for a in _key_jit(pts))
    assert np.array_equal(k_np, k_j) and np.array_equal(v_np, v_j)
    for i, p in enumerate(pts):
        ref = ohm_ref.voxel_key(p, ref_p)
        assert ref is not None and v_np[i]
        assert tuple(k_np[i]) == ref, (p, k_np[i], ref)


def test_epsilon_rule_just_below_region_face():
    # p/R + 0.5 rounds up to the next region while p is below the face: OHM snaps c in [-1e-6, 0) to 0.
    face = 0.5 * P.region_size
    p = np.nextafter(face, 0.0)
    assert np.floor(p / P.region_size + 0.5) == 1.0
    key, valid = point_to_key_np(np.array([[p, p, p]]), P)
    assert valid[0] and key[0, 0] == 16


def test_null_keys():
    pts = np.array([[np.nan, 0, 0], [np.inf, 0, 0], [0, 0, 1e9], [0.0, 0.0, 0.0]])
    for k, v in (point_to_key_np(pts, P), tuple(np.asarray(a) for a in _key_jit(pts))):
        assert v.tolist() == [False, False, False, True]
        assert (k[~v] == 0).all()


def test_voxel_centre_matches_ohm_ref(ohm_ref):
    ref_p = ohm_ref.Params()
    rng = np.random.default_rng(1)
    keys = np.concatenate([rng.integers(-2000, 2000, (400, 3)), np.array([[-16, 15, 16], [-17, 0, -1]])])
    keys = keys.astype(np.int32)
    c_np = voxel_centre_np(keys, P)
    c_j = np.asarray(_centre_jit(keys))
    ref = np.array([ohm_ref.voxel_centre(tuple(k), ref_p) for k in keys])
    assert np.array_equal(c_np, ref)
    assert np.array_equal(c_j, ref)
    # and the centre lies in its own voxel
    k2, _ = point_to_key_np(c_np, P)
    assert np.array_equal(k2, keys)


from hypothesis import given, settings, strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402


@settings(max_examples=30, deadline=None)
@given(hnp.arrays(np.float64, (64, 3), elements=st.floats(-100.0, 100.0, allow_nan=False, width=64)))
def test_keys_property_jit_numpy_and_floor(pts):
    k_np, v_np = point_to_key_np(pts, P)
    k_j, v_j = (np.asarray(a) for a in _key_jit(pts))
    assert np.array_equal(k_np, k_j) and v_np.all() and v_j.all()
    # within one voxel of floor(p/res), exactly floor away from region faces; the centre maps back to the key
    fl = np.floor(pts / P.resolution)
    assert (np.abs(k_np - fl) <= 1).all()
    assert np.array_equal(point_to_key_np(voxel_centre_np(k_np, P), P)[0], k_np)
