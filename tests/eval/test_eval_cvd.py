"""Column vegetation density against a direct, loop-based reading of the paper / ForestTrav script."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftjax.eval import column_density, scene_cvd, voxel_cvd


def brute_cvd(keys, n=10, double_count=False):
    """Per column: walk up from the lowest voxel, count present voxels among the first n (ground included)."""
    present = {tuple(k) for k in keys}
    cols = {}
    for x, y, z in present:
        cols.setdefault((x, y), []).append(z)
    out = {}
    for c, zs in cols.items():
        g = min(zs)
        cnt = sum((c[0], c[1], z) in present for z in range(g, g + n))
        out[c] = (cnt + (1 if double_count else 0)) / n
    return out


def test_known_column():
    # one column: ground at z=0, voxels at 0, 1, 5, 9 (inside 1 m) and 10, 30 (outside)
    keys = np.array([[0, 0, z] for z in (0, 1, 5, 9, 10, 30)] + [[1, 0, 4]])
    cd = column_density(keys)
    d = dict(zip(map(tuple, cd.columns), cd.density))
    assert d[(0, 0)] == pytest.approx(0.4) and d[(1, 0)] == pytest.approx(0.1)
    assert scene_cvd(keys) == pytest.approx(0.25)
    assert scene_cvd(keys, reference_double_count=True) == pytest.approx(0.35)
    np.testing.assert_allclose(voxel_cvd(keys), [0.4] * 6 + [0.1])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-3, 3), st.integers(-3, 3), st.integers(-15, 15)), min_size=1,
                max_size=80), st.booleans())
def test_matches_brute_force(pts, dc):
    keys = np.array(pts)
    want = brute_cvd(keys, double_count=dc)
    cd = column_density(keys, reference_double_count=dc)
    got = dict(zip(map(tuple, cd.columns), cd.density))
    assert got.keys() == want.keys()
    for c in want:
        assert got[c] == pytest.approx(want[c])
    d = np.array(list(got.values()))
    assert (d >= (0.2 if dc else 0.1) - 1e-12).all() and (d <= (1.1 if dc else 1.0) + 1e-12).all()


def test_coords_mask_and_sample(shared):
    from ftjax.io.foresttrav_csv import read_columns
    c = read_columns(shared("data", "foresttrav_samples", "legacy_gt_map_crop.csv"))
    xyz = np.stack([c["x"], c["y"], c["z"]], 1)
    keys = np.floor_divide(xyz, 0.1).astype(int)
    want = brute_cvd(keys)
    assert scene_cvd(coords=xyz) == pytest.approx(np.mean(list(want.values())))
    occ = c["occupancy_log_probability"] > 0.5  # this legacy column holds probabilities (learning.md §9)
    v = voxel_cvd(coords=xyz, mask=occ)
    assert np.isnan(v[~occ]).all() and np.isfinite(v[occ]).all()
    assert 0 < scene_cvd(coords=xyz, height=0.5) <= 1
    with pytest.raises(ValueError):
        column_density(keys, coords=xyz)
