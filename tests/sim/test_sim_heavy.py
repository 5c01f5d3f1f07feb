"""The default drive (`ftjax simulate --seed 0`, 20 s, 200 scans): heavy, run with `pytest -m heavy`."""
import numpy as np
import pytest

from ftjax.sim import CLASS_NAMES, make_world, plan_path, recording_rays, simulate


@pytest.mark.heavy
def test_default_drive_statistics():
    w = make_world(0)
    rec = simulate(w, plan_path(w, 0, 20.0), 20.0, seed=0)
    st = rec.stats
    assert st["scans"] == 200
    assert 0.008 <= st["dual_fraction"] <= 0.03           # real VLP-16: 1.2 % of the beams with an echo
    assert st["collisions"] >= 1
    assert {c for _, _, c in rec.drive.collisions} <= {"trunk", "branch", "log", "rock", "bramble"}
    assert (rec.drive.states == 0).any() and (rec.drive.states == 1).sum() > 150
    rays = recording_rays(rec)
    sec = rays.return_number == 1
    sep = np.linalg.norm(rays.samples[sec] - rays.origins[sec], axis=1)
    assert 1.5 < np.median(sep) < 5.0
    counts = np.bincount(rec.point_class, minlength=len(CLASS_NAMES))
    for name in ("ground", "trunk", "canopy", "shrub", "grass", "bramble", "branch", "stem"):
        assert counts[CLASS_NAMES.index(name)] > 100, name
