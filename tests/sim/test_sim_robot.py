"""Robot drive: collisions with rigid objects (and not with pliable vegetation), states, generated paths."""
import numpy as np

from ftjax.sim.robot import Path, Robot, drive, plan_path
from ftjax.sim.world import CLASS_IDS, custom_world, make_world


def _straight(x_goal=8.0):
    return Path(start=np.array([0.0, 0.0, 0.0]), xy=np.array([[x_goal, 0.0]]), target=np.array([False]))


def _front_box_world(robot, d):
    """World points of the collision box at each pose."""
    pts = robot.collision_points()
    from ftjax.io.rotations import quat_rotate
    return quat_rotate(d.quats[:, None, :], pts[None]) + d.positions[:, None, :]


def test_driving_into_a_trunk_collides_and_never_enters_it():
    w = custom_world([dict(shape="cylinder", base=(3.0, 0.05, -0.2), axis=(0, 0, 1), length=6.0, radius=0.25,
                           cls="trunk", material="bark")])
    robot = Robot()
    d = drive(w, _straight(), 8.0, robot)
    assert len(d.collisions) >= 1
    t0, obj, name = d.collisions[0]
    assert name == "trunk" and obj == 0
    # the robot's front (x = 0.4 m) stopped at the trunk surface (x = 2.75), within one control step
    i = int(round(t0 * robot.rate))
    assert abs(d.positions[i, 0] + 0.4 - 2.75) < 0.02
    # states: 1 before, 0 at the collision, then 1 again once the robot backs off
    st_t, st = d.state_times, d.states
    assert st[0] == 1 and (st == 0).any()
    assert st[np.searchsorted(st_t, t0)] == 0
    assert st[-1] == 1
    # no pose ever had its front box inside the trunk
    box = _front_box_world(robot, d).reshape(-1, 3)
    assert not w.inside(box, 0.0).any()


def test_driving_through_grass_shrub_and_stems_is_free():
    w = custom_world([
        dict(shape="cylinder", base=(3.0, 0.0, -0.5), axis=(0, 0, 1), length=1.2, radius=1.5, cls="grass",
             material="grass", density=3.0),
        dict(shape="ellipsoid", center=(5.5, 0.0, 0.4), radii=(0.7, 0.7, 0.5), cls="shrub", material="leaves",
             density=5.0),
        dict(shape="cylinder", base=(6.5, 0.1, -0.1), axis=(0, 0, 1), length=1.5, radius=0.01, cls="stem",
             material="bark"),
    ])
    d = drive(w, _straight(8.0), 16.0)
    assert d.collisions == []
    assert (d.states == 1).all()
    assert d.positions[:, 0].max() > 7.5     # it drove through all of them
    inside_grass = (np.hypot(d.positions[:, 0] - 3.0, d.positions[:, 1]) < 1.5).sum()
    assert inside_grass > 100


def test_bramble_and_log_stop_the_robot():
    for obj in (dict(shape="ellipsoid", center=(3.0, 0.0, 0.5), radii=(0.8, 1.0, 0.6), cls="bramble",
                     material="leaves", density=20.0),
                dict(shape="cylinder", base=(3.0, -2.0, 0.15), axis=(0, 1, 0), length=4.0, radius=0.2, cls="log",
                     material="wood")):
        d = drive(custom_world([obj]), _straight(), 8.0)
        assert d.collisions and d.collisions[0][2] == obj["cls"]


def test_poses_follow_the_terrain_and_are_unit_quaternions():
    w = make_world(1, density=0.0)
    p = plan_path(w, 1, 5.0)
    d = drive(w, p, 5.0)
    np.testing.assert_allclose(d.positions[:, 2], w.terrain_height(d.positions[:, :2]), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d.quats, axis=1), 1.0, atol=1e-12)
    assert np.all(np.diff(d.times) > 0) and len(d.times) == 501
    speed = np.linalg.norm(np.diff(d.positions, axis=0), axis=1) * 100.0
    assert speed.max() < Robot().speed * 1.2


def test_generated_drives_have_both_collision_and_free_states():
    n_coll = []
    for seed in range(3):
        w = make_world(seed)
        d = drive(w, plan_path(w, seed, 20.0), 20.0)
        n_coll.append(len(d.collisions))
        assert (d.states == 1).sum() > 100
        rigid = {CLASS_IDS[n] for n in ("trunk", "branch", "log", "rock", "bramble")}
        assert all(w.cls[o] in rigid for _, o, _ in d.collisions)
    assert min(n_coll) >= 1 and sum(n_coll) >= 4, n_coll


def test_plan_path_is_deterministic():
    w = make_world(5)
    a, b = plan_path(w, 5, 20.0), plan_path(w, 5, 20.0)
    np.testing.assert_array_equal(a.xy, b.xy)
    assert a.target.any() and (~a.target).any()
