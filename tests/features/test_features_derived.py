"""Derived features against the released sample CSV and against independent float64 constructions."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ftjax.features import derived
from ftjax.features.sets import COV_COLUMNS
from ftjax.io.foresttrav_csv import read_columns


@pytest.fixture(scope="module")
def sample(shared):
    return read_columns(shared("data", "foresttrav_samples", "lfe_hl_subsample.csv"))


def _factor(c):
    return np.stack([c[n] for n in COV_COLUMNS], axis=1)  # S0..S5 by the corrected names


def test_dataset_eigen_mode_reproduces_released_columns(sample):
    ev = derived.eigen_features(_factor(sample), mode="dataset")
    for name in ("ndt_rho", "theta", "ev_lin", "ev_plan", "ev_sph"):
        np.testing.assert_allclose(ev[name], sample[name], rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("mode", ["cpp", "python", "normalised"])
def test_reference_code_variants_do_not_match_released_columns(sample, mode):
    ev = derived.eigen_features(_factor(sample), mode=mode)
    worst = max(np.max(np.abs(ev[n] - sample[n]) / (np.abs(sample[n]) + 1e-6)) for n in ("theta", "ev_lin", "ev_sph"))
    assert worst > 0.1


def test_recomputed_occupancy_prob_permeability_occupancy_match_sample(sample):
    p = derived.occupancy_prob(sample["occupancy_log_probability"])
    # stored occupancy_prob is float32-precision (8-9 digits)
    np.testing.assert_allclose(p, sample["occupancy_prob"], rtol=2e-7, atol=1e-8)
    np.testing.assert_allclose(derived.permeability(sample["hit_count"], sample["miss_count"]),
                               sample["permeability"], rtol=1e-14)
    np.testing.assert_array_equal(derived.occupancy(p), sample["occupancy"])


def test_permeability_zero_when_no_hits_or_misses():
    np.testing.assert_array_equal(derived.permeability(np.array([0, 1, 0]), np.array([0, 3, 2])),
                                  [0.0, 0.75, 1.0])


def test_secondary_range_stats_readout():
    mean, std = derived.secondary_range_stats(np.array([0.0, 0.5], np.float32), np.array([0, 3258]),
                                              np.array([0, 2]))
    np.testing.assert_allclose(mean, [0.0, 3.258])
    assert np.isnan(std[0]) and std[1] == pytest.approx(0.5)


factor = arrays(np.float64, (6,), elements=st.floats(-0.05, 0.05, allow_nan=False))


@settings(max_examples=60, deadline=None)
@given(factor)
def test_eigen_from_P_equals_LLt(s):
    s = s.copy()
    s[[0, 2, 5]] = np.abs(s[[0, 2, 5]]) + 1e-3  # a proper Cholesky factor
    L = np.array([[s[0], 0, 0], [s[1], s[2], 0], [s[3], s[4], s[5]]])
    P = L @ L.T
    lam, vec = np.linalg.eigh(P)
    ev = derived.eigen_features(s[None], mode="dataset")
    assert ev["ndt_rho"][0] == pytest.approx(lam[0], rel=1e-9, abs=1e-15)
    assert ev["ev_sph"][0] == pytest.approx(lam[2], rel=1e-9)
    # theta: angle between the smallest-eigenvalue direction and +z, in [0, pi/2]
    t = ev["theta"][0]
    assert 0.0 <= t <= np.pi / 2 + 1e-12
    e0 = vec[:, 0]
    np.testing.assert_allclose(P @ e0, lam[0] * e0, atol=1e-12)
    assert np.cos(t) == pytest.approx(abs(e0[2]), abs=1e-9)
    nrm = derived.eigen_features(s[None], mode="normalised")
    assert nrm["ev_lin"][0] + nrm["ev_plan"][0] + nrm["ev_sph"][0] == pytest.approx(1.0)


def test_cpp_mode_swaps_L11_and_L20():
    s = np.array([[0.02, 0.001, 0.03, 0.005, 0.002, 0.01]])
    swapped = s[:, [0, 1, 3, 2, 4, 5]]
    a = derived.eigen_features(s, mode="cpp")
    b = derived.eigen_features(swapped, mode="normalised")
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12)


def test_zero_factor_gives_nan_only_in_normalised_modes():
    z = np.zeros((1, 6))
    assert np.isnan(derived.eigen_features(z, mode="normalised")["ev_lin"][0])
    assert derived.eigen_features(z, mode="dataset")["ev_lin"][0] == 0.0
