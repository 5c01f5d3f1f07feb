"""Derived per-voxel features: occupancy probability, permeability, secondary-return statistics, eigen features.

All functions are pure and vectorised over a leading voxel axis V; they take and return float64 (callers cast
to float32 for storage). Definitions follow ForestTrav (`spec/learning.md` §2, `spec/mapping.md` §6.3):

* `occupancy_prob = exp(l)/(1+exp(l))` of the log-odds l, `occupancy = occupancy_prob > 0.5`.
* `permeability = miss/(miss+hit)`, 0 when both are 0 (the C++ exporter's rule; the Python code gave NaN).
* `secondary_sample_range_mean = range_mean_mm/1000`, `..._std_dev = sqrt(m2/count)` (population).
* Eigen features of the NDT covariance P = L·Lᵀ, with L rebuilt from OHM's factor S0..S5 (L00, L10, L11, L20,
  L21, L22), eigenvalues λ0 ≤ λ1 ≤ λ2 and e0 the eigenvector of λ0:
  `ndt_rho = λ0`, `theta = angle(e0, +z)` folded to [0, π/2].

ForestTrav has three mutually inconsistent eigen-feature definitions; `eigen_features(mode=...)` offers each:

| mode | matrix | ev_lin, ev_plan, ev_sph |
|---|---|---|
| `"dataset"` (default) | P = L·Lᵀ (correct) | λ2−λ1, λ1−λ0, λ2 (unnormalised) |
| `"normalised"` | P = L·Lᵀ (correct) | (λ2−λ1)/λ2, (λ1−λ0)/λ2, λ0/λ2 (Lalonde et al.) |
| `"cpp"` | L with L11 and L20 swapped, then L·Lᵀ (`FeatureExtractor.cpp::covFromGlmToEigen`) | normalised by λ2 |
| `"python"` | the six raw factor entries as a symmetric matrix [[xx,xy,xz],[xy,yy,yz],[xz,yz,zz]] (`point_cloud_utils.caluclate_ev_features`) | unnormalised |

`"dataset"` is what the released ForestTrav CSVs contain: on `lfe_hl_subsample.csv` it reproduces `ndt_rho`,
`theta`, `ev_*` to 5e-15 from the stored covariance columns, while the C++ and Python code paths do not (the
data were evidently regenerated from the correct P with the Python formulas). None of these enter `ohm_mr`.
"""
from __future__ import annotations

import numpy as np

EIGEN_MODES = ("dataset", "normalised", "cpp", "python")


def occupancy_prob(log_odds: np.ndarray) -> np.ndarray:
    """[V] log-odds (float32 OHM values; +inf = unobserved) -> [V] float64 probability (NaN for +inf)."""
    v = np.asarray(log_odds, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        e = np.exp(v)
        return e / (1.0 + e)


def occupancy(prob: np.ndarray) -> np.ndarray:
    """[V] probability -> [V] float64 1.0 where occupied (p > 0.5), else 0.0. NaN counts as free."""
    return (np.asarray(prob, dtype=np.float64) > 0.5).astype(np.float64)


def permeability(hit: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """[V] hit and miss counts -> [V] float64 miss/(miss+hit), 0 where both are 0."""
    h = np.asarray(hit, dtype=np.float64)
    m = np.asarray(miss, dtype=np.float64)
    tot = h + m
    return np.divide(m, tot, out=np.zeros_like(tot), where=tot > 0)


def secondary_range_stats(m2: np.ndarray, range_mm: np.ndarray, count: np.ndarray):
    """OHM secondary-sample readout.

    m2: [V] float32 Welford M2 (m²); range_mm: [V] uint range mean (mm); count: [V] uint sample count.
    Returns (range_mean [V] float64 m, range_std [V] float64 m); std is NaN where count is 0 (0/0, as OHM).
    """
    mean = np.asarray(range_mm, dtype=np.float64) / 1000.0
    with np.errstate(divide="ignore", invalid="ignore"):
        std = np.sqrt(np.asarray(m2, dtype=np.float64) / np.asarray(count, dtype=np.float64))
    return mean, std


def factor_matrix(cov: np.ndarray, swap_cpp: bool = False) -> np.ndarray:
    """[V, 6] OHM factor S0..S5 -> [V, 3, 3] float64 lower-triangular L.

    swap_cpp=True reproduces ForestTrav's C++ bug (L11 <- S3, L20 <- S2).
    """
    S = np.asarray(cov, dtype=np.float64)
    L = np.zeros(S.shape[:-1] + (3, 3))
    L[..., 0, 0] = S[..., 0]
    L[..., 1, 0] = S[..., 1]
    L[..., 1, 1] = S[..., 3] if swap_cpp else S[..., 2]
    L[..., 2, 0] = S[..., 2] if swap_cpp else S[..., 3]
    L[..., 2, 1] = S[..., 4]
    L[..., 2, 2] = S[..., 5]
    return L


def covariance_from_factor(cov: np.ndarray) -> np.ndarray:
    """[V, 6] OHM factor S0..S5 -> [V, 3, 3] float64 covariance P = L·Lᵀ (m²)."""
    L = factor_matrix(cov)
    return L @ np.swapaxes(L, -1, -2)


def eigen_features(cov: np.ndarray, mode: str = "dataset") -> dict[str, np.ndarray]:
    """Eigen features of the NDT covariance.

    cov: [V, 6] OHM square-root factor S0..S5 (float32 or float64). mode: one of EIGEN_MODES (module doc).
    Returns {ndt_rho, theta, ev_lin, ev_plan, ev_sph}: [V] float64. theta is in radians, [0, π/2].
    Normalised modes give NaN where λ2 = 0 (an all-zero factor); the exporter writes those as 0.
    """
    if mode not in EIGEN_MODES:
        raise ValueError(f"eigen mode {mode!r} is not one of {EIGEN_MODES}")
    S = np.asarray(cov, dtype=np.float64)
    if mode == "python":
        xx, xy, yy, xz, yz, zz = (S[:, i] for i in range(6))
        M = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)
    else:
        L = factor_matrix(S, swap_cpp=(mode == "cpp"))
        M = L @ np.swapaxes(L, -1, -2)
    if len(M) == 0:
        z = np.zeros(0)
        return dict(ndt_rho=z, theta=z, ev_lin=z, ev_plan=z, ev_sph=z)
    lam, vec = np.linalg.eigh(M)  # ascending eigenvalues; columns are eigenvectors
    l0, l1, l2 = lam[:, 0], lam[:, 1], lam[:, 2]
    # |e0·z| folds the sign ambiguity of an eigenvector, giving the angle in [0, π/2] as both codes do.
    theta = np.arccos(np.clip(np.abs(vec[:, 2, 0]), 0.0, 1.0))
    if mode in ("dataset", "python"):
        lin, plan, sph = l2 - l1, l1 - l0, l2
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            lin, plan, sph = (l2 - l1) / l2, (l1 - l0) / l2, l0 / l2
    return dict(ndt_rho=l0, theta=theta, ev_lin=lin, ev_plan=plan, ev_sph=sph)
