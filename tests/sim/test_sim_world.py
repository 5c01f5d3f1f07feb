"""Scene generator and ground truth: determinism, the density knob, classify() / traversable() of known points."""
import numpy as np
import pytest

from ftjax.errors import InputError
from ftjax.sim.world import CLASS_IDS, CLASS_NAMES, TRAVERSABLE, class_table, custom_world, make_world


def _arrays(w):
    return [w.A, w.p, w.cls, w.material, w.density_v, w.terr_amp, w.terr_freq, w.terr_phase, w.start]


def test_make_world_is_deterministic_per_seed():
    a, b, c = make_world(3, size=(20, 20)), make_world(3, size=(20, 20)), make_world(4, size=(20, 20))
    for x, y in zip(_arrays(a), _arrays(b)):
        np.testing.assert_array_equal(x, y)
    assert a.n_objects != c.n_objects or not np.array_equal(a.p, c.p)


def test_density_knob_scales_object_counts():
    bare = make_world(0, density=0.0, size=(40, 40))
    base = make_world(0, density=1.0, size=(40, 40))
    dense = make_world(0, density=2.5, size=(40, 40))
    assert bare.n_objects == 0
    assert base.n_objects > 100
    assert dense.n_objects > 1.8 * base.n_objects
    # every class the brief asks for is present in the default scene
    present = {CLASS_NAMES[c] for c in np.unique(base.cls)}
    assert {"trunk", "branch", "stem", "log", "rock", "shrub", "bramble", "grass", "canopy"} <= present
    with pytest.raises(InputError):
        make_world(0, density=-1.0)


def test_start_is_clear_of_rigid_objects():
    for seed in range(5):
        w = make_world(seed)
        rigid = w.rigid_index()
        d = np.hypot(*(w.center[rigid, :2] - w.start[:2]).T) - w.bound_radius[rigid]
        # tall trunks have large bounds: check with their axis points instead
        pts = np.stack([np.full(50, w.start[0]) + np.linspace(-0.5, 0.5, 50), np.full(50, w.start[1]),
                        w.terrain_height(np.stack([w.start[0] + np.linspace(-0.5, 0.5, 50),
                                                   np.full(50, w.start[1])], 1)) + 0.3], 1)
        assert w.traversable(pts).all(), f"seed {seed}: start area blocked"
        assert np.isfinite(d).all()


def _known_world():
    return custom_world([
        dict(shape="cylinder", base=(2.0, 0.0, -0.2), axis=(0, 0, 1), length=8.0, radius=0.2, cls="trunk",
             material="bark"),
        dict(shape="ellipsoid", center=(0.0, 3.0, 0.4), radii=(0.6, 0.6, 0.4), cls="shrub", material="leaves",
             density=5.0),
        dict(shape="ellipsoid", center=(0.0, -3.0, 0.5), radii=(1.0, 1.0, 0.6), cls="bramble", material="leaves",
             density=20.0),
        dict(shape="cylinder", base=(-3.0, 0.0, -0.5), axis=(0, 0, 1), length=1.0, radius=1.5, radius2=1.0,
             cls="grass", material="grass", density=3.0),
        dict(shape="ellipsoid", center=(3.0, 3.0, 0.0), radii=(0.4, 0.3, 0.3), cls="rock", material="rock"),
        dict(shape="cylinder", base=(-1.0, -1.0, 0.15), axis=(1, 0, 0), length=2.0, radius=0.15, cls="log",
             material="wood"),
    ])


def test_classify_known_points():
    w = _known_world()
    pts = np.array([
        [2.0, 0.0, 1.0],     # trunk axis
        [2.19, 0.0, 3.0],    # just inside the trunk surface
        [2.25, 0.0, 3.0],    # 5 cm outside the trunk: air (tolerance 2 cm)
        [0.0, 3.0, 0.4],     # shrub centre
        [0.0, -3.0, 0.5],    # bramble
        [-3.0, 0.0, 0.3],    # grass, 0.3 m above the ground
        [-3.0, 0.9, 0.3],    # outside the grass ellipse's minor axis (1.0 m): 0.9 is inside
        [-3.0, 1.2, 0.3],    # outside: air
        [3.0, 3.0, 0.2],     # rock
        [0.0, -1.0, 0.15],   # log
        [5.0, 5.0, 0.0],     # on the ground
        [5.0, 5.0, -0.5],    # below the ground
        [5.0, 5.0, 1.0],     # air
    ])
    expect = ["trunk", "trunk", "air", "shrub", "bramble", "grass", "grass", "air", "rock", "log", "ground",
              "ground", "air"]
    got = [CLASS_NAMES[c] for c in w.classify(pts)]
    assert got == expect
    trav = w.traversable(pts)
    assert list(trav) == [bool(TRAVERSABLE[CLASS_IDS[e]]) for e in expect]
    assert not trav[0] and trav[3] and not trav[4] and trav[5]


def test_classify_rigid_wins_over_vegetation_and_ground():
    w = custom_world([
        dict(shape="ellipsoid", center=(0.0, 0.0, 0.3), radii=(1.0, 1.0, 1.0), cls="shrub", material="leaves",
             density=4.0),
        dict(shape="cylinder", base=(0.0, 0.0, -0.5), axis=(0, 0, 1), length=5.0, radius=0.1, cls="trunk",
             material="bark"),
    ])
    assert CLASS_NAMES[w.classify(np.array([[0.0, 0.0, 0.3]]))[0]] == "trunk"
    assert CLASS_NAMES[w.classify(np.array([[0.0, 0.0, -0.2]]))[0]] == "trunk"   # buried part of a trunk
    assert CLASS_NAMES[w.classify(np.array([[0.5, 0.0, 0.3]]))[0]] == "shrub"


def test_generated_objects_classify_as_themselves():
    w = make_world(2, size=(30, 30))
    trunks = np.flatnonzero(w.cls == CLASS_IDS["trunk"])
    axis_mid = w.p[trunks] + 0.5 * np.linalg.inv(w.A[trunks])[:, :, 2]
    assert (w.classify(axis_mid) == CLASS_IDS["trunk"]).all()
    shrubs = np.flatnonzero(w.cls == CLASS_IDS["shrub"])
    got = w.classify(w.center[shrubs])
    # a shrub centre may sit inside a rigid object or a stem, never in the open
    assert np.mean(got == CLASS_IDS["shrub"]) > 0.7
    assert set(np.unique(got)) <= set(range(len(CLASS_NAMES))) - {0}


def test_class_table_names_and_traversability():
    table = class_table()
    assert [n for _, n, _ in table] == list(CLASS_NAMES)
    nontrav = {n for _, n, t in table if not t}
    assert nontrav == {"trunk", "branch", "log", "rock", "bramble"}
