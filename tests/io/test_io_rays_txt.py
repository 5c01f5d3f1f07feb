"""Rays text files (the golden-data format)."""
from __future__ import annotations

import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.io.rays_txt import read_rays_txt, write_rays_txt
from ftjax.mapping.rays import RayBatch


def test_round_trip_exact(tmp_path):
    rng = np.random.default_rng(1)
    n = 50
    rays = RayBatch(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 5, rng.uniform(0, 100, n).astype(np.float32),
                    rng.integers(0, 2, n).astype(np.uint8))
    write_rays_txt(tmp_path / "r.txt", rays)
    got = read_rays_txt(tmp_path / "r.txt")
    assert got.rejected == 0
    np.testing.assert_array_equal(got.rays.origins, rays.origins)
    np.testing.assert_array_equal(got.rays.samples, rays.samples)
    np.testing.assert_array_equal(got.rays.intensity, rays.intensity)
    np.testing.assert_array_equal(got.rays.return_number, rays.return_number)


def test_variants_and_nonfinite_rays_rejected(tmp_path):
    p = tmp_path / "r.txt"
    p.write_text("# header comment\n0 0 0 1 1 1 5 0\n\n1,1,1, 2,2,2, 6, 1  # secondary\n0 0 0 nan 1 1 7 0\n"
                 "inf 0 0 1 1 1 7 0\n")
    got = read_rays_txt(p)
    assert len(got.rays) == 2 and got.rejected == 2 and got.rejected_lines == [5, 6]
    np.testing.assert_array_equal(got.rays.origins[1], [1, 1, 1])  # a secondary's origin is taken as written
    np.testing.assert_array_equal(got.rays.return_number, [0, 1])
    q = tmp_path / "six.txt"
    q.write_text("0 0 0 1 2 3\n1 1 1 4 5 6\n")
    got6 = read_rays_txt(q)
    np.testing.assert_array_equal(got6.rays.intensity, [0, 0])
    np.testing.assert_array_equal(got6.rays.return_number, [0, 0])


@pytest.mark.parametrize("text, pattern", [
    ("", "no rays"),
    ("0 0 0 1 1\n", r":1: 5 columns"),
    ("0 0 0 1 1 1 5 0\n0 0 0 1 1 1 5\n", r":2: 7 columns, expected 8"),
    ("0 0 0 1 1 1 5 0\n0 0 0 1 q 1 5 0\n", r":2: column 5 is 'q'"),
    ("0 0 0 1 1 1 nan 0\n", r":1: intensity \(column 7\) is nan"),
    ("0 0 0 1 1 1 5 1.5\n", r":1: return_number \(column 8\) is 1.5"),
    ("0 0 0 1 1 1 5 -1\n", r":1: return_number"),
])
def test_bad_files(tmp_path, text, pattern):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=pattern) as e:
        read_rays_txt(p)
    assert str(p) in str(e.value)


def test_golden_rays(shared):
    got = read_rays_txt(shared("data", "ohm_golden", "rays.txt"))
    assert len(got.rays) == 5243 and got.rejected == 0
    assert int((got.rays.return_number > 0).sum()) == 133
    sec = np.flatnonzero(got.rays.return_number > 0)
    # a secondary ray starts at the primary sample written on the line before it
    np.testing.assert_array_equal(got.rays.origins[sec], got.rays.samples[sec - 1])
