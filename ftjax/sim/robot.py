"""The robot: a ~35 kg tracked vehicle (the paper's DTR) driven through a `World`, with collision events.

Robot frame `base_link`: at the centre of the tracks on the ground, x forward, y left, z up. Dimensions (m, from
the paper's platform and the LfE boxes of the ForestTrav collision mapper, `spec/learning.md` §8.3):
* body x in [-0.7, 0.2], y in [-0.35, 0.35], z in [0, 0.5] (0.9 m × 0.7 m footprint);
* collision box (the space the front is about to enter) x in [0.2, 0.4], y in [-0.35, 0.35], z in [0.08, 0.8]:
  z starts above the ground so that the terrain itself never counts.
* the lidar mount sits on the rotation axis at z = 0.7 m (see `Mount`).

Drive (`drive`): a pure-pursuit controller at `rate` Hz (100) follows the waypoints of `plan_path`; poses follow
the terrain (z = h(x, y), roll and pitch from its normal). Before each step the collision box at the next pose is
tested against the rigid objects (trunks, branches, logs, rocks, bramble). If it would enter one, the robot
stops: a collision state (0) is recorded, the robot stays `stop_time` s, backs off `backoff` m, and continues
with the next waypoint (a planned target) or a detour waypoint to the side (an unplanned hit). Grass, shrubs and
thin stems are driven through. Collision states follow the ForestTrav convention (std_msgs/Int8: 1 = free,
0 = collision) at `state_rate` Hz.

Paths (`plan_path`): waypoints 2.5–4 m apart chosen for clearance from rigid objects, with every
`target_every`-th waypoint (and the first one it can find) placed on a rigid object ahead (a trunk, log, rock or
bramble) so that drives produce both label classes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ftjax.errors import InputError
from ftjax.io.rotations import matrix_to_quat
from ftjax.sim.world import CLASS_IDS, World


@dataclass(frozen=True)
class Robot:
    """Tracked robot geometry (m, base_link frame) and driving limits."""

    body_min: tuple = (-0.7, -0.35, 0.0)
    body_max: tuple = (0.2, 0.35, 0.5)
    collision_min: tuple = (0.2, -0.35, 0.08)
    collision_max: tuple = (0.4, 0.35, 0.8)
    speed: float = 0.6            # m/s cruise
    yaw_rate: float = 0.9         # rad/s max
    rate: float = 100.0           # Hz, control and pose rate
    state_rate: float = 10.0      # Hz, collision state messages
    stop_time: float = 0.5        # s standing at a collision
    backoff: float = 0.6          # m reversed after a collision
    waypoint_tol: float = 0.35    # m

    def collision_points(self, step: float = 0.1) -> np.ndarray:
        """Sample points filling the collision box, [P, 3] m (base_link)."""
        lo, hi = np.asarray(self.collision_min), np.asarray(self.collision_max)
        axes = [np.linspace(lo[i], hi[i], max(2, int(np.ceil((hi[i] - lo[i]) / step)) + 1)) for i in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


@dataclass(frozen=True)
class Path:
    """Waypoints to drive through. xy: [K, 2] m; target: [K] bool (on a rigid object: a planned collision)."""

    start: np.ndarray
    xy: np.ndarray
    target: np.ndarray


@dataclass(frozen=True)
class Drive:
    """The driven trajectory and events.

    times:      [T] float64 s from 0 at `rate`; positions: [T, 3] m (odom = world); quats: [T, 4] (x, y, z, w)
                base_link -> odom; yaw: [T] rad.
    state_times: [C] float64 s; states: [C] int8, 1 = free, 0 = collision (ForestTrav convention).
    collisions: [(time s, world object index, class name)] one per collision event.
    """

    times: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    yaw: np.ndarray
    state_times: np.ndarray
    states: np.ndarray
    collisions: list


def _rigid_near(world: World, xy: np.ndarray, radius: float) -> np.ndarray:
    idx = world.rigid_index()
    if len(idx) == 0:
        return idx
    d = np.hypot(*(world.center[idx, :2] - xy).T) - world.bound_radius[idx]
    return idx[d < radius]


def _segment_clearance(world: World, a: np.ndarray, b: np.ndarray, idx: np.ndarray) -> float:
    """Smallest distance from segment a-b to the bounding circles (xy) of objects idx (negative: crosses one)."""
    if len(idx) == 0:
        return np.inf
    c = world.center[idx, :2]
    ab = b - a
    t = np.clip(((c - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
    d = np.hypot(*(a + t[:, None] * ab - c).T) - world.bound_radius[idx]
    # tall objects (trunks) have bounding spheres far larger than their footprint: use the edge radius there
    tall = world.bound_radius[idx] > 1.5
    d = np.where(tall, np.hypot(*(a + t[:, None] * ab - c).T) - 3 * world.edge_radius[idx] - 0.3, d)
    return float(d.min())


def plan_path(world: World, seed: int = 0, duration: float = 20.0, robot: Robot | None = None,
              target_every: int = 2) -> Path:
    """Waypoints for a drive of `duration` s from `world.start`: mostly around rigid objects, but every
    `target_every`-th one onto a rigid object ahead (at least one per drive) so that collisions happen."""
    robot = Robot() if robot is None else robot
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD21FE]))
    sx, sy = world.size
    margin = min(2.0, sx / 4, sy / 4)
    lo = np.array([-sx / 2 + margin, -sy / 2 + margin])
    hi = np.array([sx / 2 - margin, sy / 2 - margin])
    pos = world.start[:2].copy()
    heading = float(world.start[2])
    length = robot.speed * duration * 1.5 + 4.0  # more than can be driven: the drive stops on time
    rigid = world.rigid_index()
    targetable = rigid[np.isin(world.cls[rigid], [CLASS_IDS[n] for n in ("trunk", "log", "rock", "bramble")])]
    pts, tgt = [], []
    travelled = 0.0
    k = 0
    while travelled < length and len(pts) < 200:
        k += 1
        want_target = (k % target_every == 0) or not any(tgt)
        choice = None
        if want_target and len(targetable):
            # a rigid object 2-6 m ahead within ±70° of the heading, else one 1.5-8 m away within ±110°
            v = world.center[targetable, :2] - pos
            dist = np.hypot(*v.T)
            ang = np.abs((np.arctan2(v[:, 1], v[:, 0]) - heading + np.pi) % (2 * np.pi) - np.pi)
            inside = np.all((world.center[targetable, :2] >= lo) & (world.center[targetable, :2] <= hi), axis=1)
            ok = (dist > 2.0) & (dist < 6.0) & (ang < np.deg2rad(70)) & inside
            if not ok.any():
                ok = (dist > 1.5) & (dist < 8.0) & (ang < np.deg2rad(110)) & inside
            if ok.any():
                j = targetable[rng.choice(np.flatnonzero(ok))]
                choice = (world.center[j, :2].copy(), True)
        if choice is None:
            best, best_score = None, -np.inf
            for _ in range(24):
                step = rng.uniform(2.5, 4.0)
                ang = heading + rng.uniform(-1.0, 1.0)
                cand = pos + step * np.array([np.cos(ang), np.sin(ang)])
                if np.any(cand < lo) or np.any(cand > hi):
                    # turn back into the scene
                    ang = np.arctan2(*(np.clip(cand, lo, hi) * 0.5 - pos)[::-1]) + rng.uniform(-0.5, 0.5)
                    cand = np.clip(pos + step * np.array([np.cos(ang), np.sin(ang)]), lo, hi)
                clear = _segment_clearance(world, pos, cand, _rigid_near(world, pos, 6.0))
                score = min(clear, 1.5) + 0.2 * rng.uniform()
                if score > best_score:
                    best, best_score = cand, score
            choice = (best, False)
        nxt, is_t = choice
        travelled += float(np.hypot(*(nxt - pos)))
        heading = float(np.arctan2(*(nxt - pos)[::-1])) if np.hypot(*(nxt - pos)) > 1e-6 else heading
        pts.append(nxt)
        tgt.append(is_t)
        pos = nxt
    return Path(start=world.start.copy(), xy=np.asarray(pts, np.float64).reshape(-1, 2),
                target=np.asarray(tgt, bool))


def terrain_pose(world: World, xy: np.ndarray, yaw: np.ndarray):
    """Poses resting on the terrain. xy: [N, 2] m, yaw: [N] rad -> positions [N, 3], quats [N, 4] (x, y, z, w)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    z = world.terrain_height(xy)
    g = world.terrain_gradient(xy)
    n = np.stack([-g[:, 0], -g[:, 1], np.ones(len(xy))], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1)
    fwd -= np.sum(fwd * n, 1, keepdims=True) * n
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(n, fwd)
    rot = np.stack([fwd, left, n], axis=2)  # columns: base_link axes in the world
    return np.concatenate([xy, z[:, None]], 1), matrix_to_quat(rot), rot


def _box_hits(world: World, pts_local: np.ndarray, xy: np.ndarray, yaw: float, near: np.ndarray):
    """World object index hit by the robot box points at pose (xy, yaw), or -1."""
    if len(near) == 0:
        return -1
    pos, _, rot = terrain_pose(world, xy[None], np.array([yaw]))
    pts = pts_local @ rot[0].T + pos[0]
    ins = world.inside(pts, 0.0, near)
    hit = ins.any(axis=0)
    return int(near[np.argmax(hit)]) if hit.any() else -1


def drive(world: World, path: Path, duration: float, robot: Robot | None = None) -> Drive:
    """Drive `path` for `duration` s (see the module docstring). Deterministic (no randomness)."""
    robot = Robot() if robot is None else robot
    if not (np.isfinite(duration) and duration > 0):
        raise InputError(f"drive: duration must be a positive number of seconds, got {duration!r}")
    dt = 1.0 / robot.rate
    n = int(round(duration * robot.rate)) + 1
    box = robot.collision_points()
    xy = path.start[:2].astype(np.float64).copy()
    yaw = float(path.start[2])
    wps = [np.asarray(p, np.float64) for p in path.xy]
    tgts = list(path.target)
    xs, yaws = np.zeros((n, 2)), np.zeros(n)
    collisions = []
    mode, mode_until, back_left = "drive", 0.0, 0.0
    hits_on_wp = 0
    state_times, states = [], []
    next_state = 0.0
    in_collision_since = None
    for i in range(n):
        t = i * dt
        xs[i], yaws[i] = xy, yaw
        if t + 1e-9 >= next_state:
            state = 0 if (in_collision_since is not None) else 1
            state_times.append(round(t, 9))
            states.append(state)
            next_state += 1.0 / robot.state_rate
        if mode == "stop":
            if t >= mode_until:
                mode, back_left = "back", robot.backoff
                in_collision_since = None
            continue
        if mode == "back":
            step = min(robot.speed * 0.5 * dt, back_left)
            xy = xy - step * np.array([np.cos(yaw), np.sin(yaw)])
            back_left -= step
            if back_left <= 1e-9:
                mode = "drive"
            continue
        if not wps:
            continue
        v = wps[0] - xy
        dist = float(np.hypot(*v))
        if dist < robot.waypoint_tol:
            wps.pop(0)
            tgts.pop(0)
            hits_on_wp = 0
            continue
        err = (np.arctan2(v[1], v[0]) - yaw + np.pi) % (2 * np.pi) - np.pi
        w = float(np.clip(2.0 * err, -robot.yaw_rate, robot.yaw_rate))
        speed = robot.speed * max(0.0, np.cos(err)) ** 2
        nyaw = yaw + w * dt
        nxy = xy + speed * dt * np.array([np.cos(nyaw), np.sin(nyaw)])
        hit = _box_hits(world, box, nxy, nyaw, _rigid_near(world, nxy, 1.5))
        if hit >= 0:
            collisions.append((t, hit, world_class_name(world, hit)))
            in_collision_since = t
            # a collision is always recorded, even between regular state messages
            if state_times and state_times[-1] != round(t, 9):
                state_times.append(round(t, 9))
                states.append(0)
            elif state_times:
                states[-1] = 0
            mode, mode_until = "stop", t + robot.stop_time
            hits_on_wp += 1
            if tgts[0] or hits_on_wp >= 3:
                wps.pop(0)
                tgts.pop(0)
                hits_on_wp = 0
            else:
                # detour: a waypoint beside the obstacle, on the side the waypoint lies
                c = world.center[hit, :2]
                rel = c - xy
                side = np.sign(np.cos(yaw) * rel[1] - np.sin(yaw) * rel[0]) or 1.0
                lateral = np.array([-np.sin(yaw), np.cos(yaw)]) * -side
                wps.insert(0, xy + 1.2 * lateral + 0.8 * np.array([np.cos(yaw), np.sin(yaw)]))
                tgts.insert(0, False)
            continue
        xy, yaw = nxy, nyaw
    times = np.arange(n) * dt
    pos, quat, _ = terrain_pose(world, xs, yaws)
    return Drive(times=times, positions=pos, quats=quat, yaw=yaws, state_times=np.asarray(state_times),
                 states=np.asarray(states, np.int8), collisions=collisions)


def world_class_name(world: World, j: int) -> str:
    from ftjax.sim.world import CLASS_NAMES

    return CLASS_NAMES[int(world.cls[j])]
