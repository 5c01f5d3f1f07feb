"""The order-free visit set (`visits.walk_visits`) against the ordered scan walk: same visits, bit for bit."""

import jax
import numpy as np
from hypothesis import given, settings

from ftjax.mapping.keys import point_to_key_np
from ftjax.mapping.params import MapParams
from ftjax.mapping.visits import visit_slots_needed_np, walk_visits
from ftjax.mapping.walk import walk_rays_scan

from test_mapping_walk import (RAY_PROPERTY_ARGS, N_EQ, _flags, near_and_far_rays, no_length_rays, padded_case,
                               snapped_rays, tie_cases, visit_tuples)

P = MapParams()
RES = P.resolution
M = 64


def _visit_rows(keys, enter, exit_, valid):
    """One ray's valid visits, sorted (the order-free slots hold them in no particular order)."""
    return sorted(visit_tuples(keys, enter, exit_, valid))


def _check(s, e, exs=None, exe=None, rv=None, m=M, expect_fast=True, what=""):
    s, e, exs, exe, rv, ks, ke = padded_case(s, e, exs, exe, rv)
    ref = jax.tree.map(np.asarray, walk_rays_scan(s, e, ks, ke, RES, m, exs, exe, rv))
    results = {}
    for mode in ("merge", "scan", "auto"):
        w, end_enter, ok = walk_visits(s, e, ks, ke, RES, m, exs, exe, rv, check=(mode == "merge"), mode=mode)
        results[mode] = (jax.tree.map(np.asarray, w), np.asarray(end_enter), bool(ok))
    if expect_fast:
        assert results["merge"][2], what + ": envelope or bracket check failed"
    need = visit_slots_needed_np(ks, ke, exs)
    for mode, (w, end_enter, ok) in results.items():
        if mode == "merge" and not ok:
            continue
        over = np.where(rv, need, 0) > m
        assert np.array_equal(w.overflow, over | ref.overflow), f"{what} {mode} overflow"
        assert np.array_equal(w.n_visits[~over], ref.n_visits[~over]), f"{what} {mode} n_visits"
        for i in np.nonzero(~over)[0]:
            got = _visit_rows(w.keys[i], w.enter[i], w.exit[i], w.valid[i])
            exp = _visit_rows(ref.keys[i], ref.enter[i], ref.exit[i], ref.valid[i])
            assert got == exp, f"{what} {mode}: ray {i} visits differ"
            # end_enter is the exit of the last visit before K1 when the end voxel is excluded
            if exe[i] and rv[i] and ref.n_visits[i] > 0:
                last = ref.exit[i, ref.n_visits[i] - 1]
                assert end_enter[i].view(np.uint64) == last.view(np.uint64), f"{what} {mode}: end_enter {i}"
    return ref


def test_visits_equal_scan_random_rays_near_and_far():
    rng = np.random.default_rng(21)
    for offset, s, e in near_and_far_rays(rng):
        ref = _check(s, e, *_flags(rng, N_EQ), what=f"offset {offset}")
        assert ref.n_visits.max() > 10


def test_visits_equal_scan_adversarial_ties():
    for what, s, e, exs, exe in tie_cases():
        _check(s, e, exs=exs, exe=exe, what=what)


def test_visits_zero_length_rays():
    rng = np.random.default_rng(6)
    s, e = no_length_rays(rng)
    _check(s, e, *_flags(rng, N_EQ), what="no length")


def test_visits_overflow_falls_back_and_flags():
    rng = np.random.default_rng(9)
    s = rng.uniform(-3, 3, (N_EQ, 3))
    e = s + rng.normal(size=(N_EQ, 3)) * 0.8
    exs, exe, rv = _flags(rng, N_EQ)
    ks, _ = point_to_key_np(s, P)
    ke, _ = point_to_key_np(e, P)
    w, _, ok = walk_visits(s, e, ks, ke, RES, 8, exs, exe, rv)
    assert not bool(ok) and np.asarray(w.overflow).any()
    _check(s, e, exs, exe, rv, m=8, expect_fast=False, what="overflow")


@settings(max_examples=8, deadline=None)
@given(**RAY_PROPERTY_ARGS)
def test_visits_equal_scan_property(start, delta, snap, exs, exe):
    start, end = snapped_rays(start, delta, snap)
    _check(start, end, exs=exs, exe=exe, what="property")
