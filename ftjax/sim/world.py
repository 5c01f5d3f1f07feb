"""The synthetic forest: terrain, rigid and permeable primitives, their classes, materials and ground truth.

Geometry
--------
* Terrain: an analytic height field `z = h(x, y) = c + s·(x, y) + Σ_k a_k cos(f_k·(x, y) + φ_k)` (m). Smooth,
  cheap to evaluate in a ray march, exact normals; `terrain_bound` = Σ|a_k| bounds its deviation from the plane.
* Every object is an affine image of one of two unit shapes, stored as the world -> local map
  `u = A (x - p)` (A [3, 3], p [3]):
    - SPHERE: |u| <= 1 (ellipsoids: rocks, shrubs, bramble, canopy foliage);
    - CYLINDER: u_x² + u_y² <= 1 and 0 <= u_z <= 1 (capped, any axis: trunks, branches, thin stems, logs, and
      the vertical elliptic grass patches).
  An affine map keeps the ray parameter, so a world ray o + t d (|d| = 1) meets the shape at the same t.
* Each object has a class (`CLASS_NAMES`, traversable or not), a material (`MATERIAL_NAMES`: reflectivity for
  intensity) and a density λ (1/m): 0 = opaque surface (rigid), > 0 = permeable volume in which a ray's free
  path is exponential with mean 1/λ (so a chord of length L is crossed with probability exp(-λ L)).
* `edge_radius` (m) is the object's smallest cross-section radius; beams whose footprint straddles the
  silhouette (thin stems, branch edges) are partly blocked and may give a second echo (see `lidar.py`).

Scene sizes, counts and ranges are in `SceneSpec`; `make_world(seed, density, size)` draws one scene from a
numpy Generator (deterministic for a seed).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ftjax.errors import InputError

# -- class and material tables -----------------------------------------------------------------------------------

#: class id -> name. 0 = free space (no object)
CLASS_NAMES = ("air", "ground", "grass", "shrub", "stem", "canopy", "trunk", "branch", "log", "rock", "bramble")
CLASS_IDS = {n: i for i, n in enumerate(CLASS_NAMES)}
#: class id -> traversable (pliable vegetation, ground and free space: yes; trunks, branches, logs, rocks and
#: dense bramble: no). Index with the result of `World.classify`.
TRAVERSABLE = np.array([True, True, True, True, True, True, False, False, False, False, False])
#: classes a robot collides with (its front box may not enter them)
RIGID_CLASSES = tuple(i for i, t in enumerate(TRAVERSABLE) if not t)

#: material id -> name, and its lidar reflectivity at 905 nm (0..1, diffuse); leaves reflect strongly in the
#: near infrared, bark and dead wood weakly
MATERIAL_NAMES = ("ground", "grass", "leaves", "bark", "wood", "rock")
MATERIAL_IDS = {n: i for i, n in enumerate(MATERIAL_NAMES)}
REFLECTIVITY = np.array([0.30, 0.36, 0.46, 0.24, 0.28, 0.50])

SPHERE, CYLINDER = 0, 1


@dataclass(frozen=True)
class SceneSpec:
    """Counts per 1600 m² (a 40 m × 40 m scene) at density 1, and the size ranges of each kind of object (m).

    Counts scale with scene area × density; densities λ of permeable volumes are in 1/m.
    """

    trunks: float = 36
    trunk_radius: tuple = (0.07, 0.30)
    trunk_height: tuple = (5.0, 12.0)
    branches_per_trunk: tuple = (0, 3)
    branch_height: tuple = (0.5, 3.5)     # fraction of branches below 1 m: overhanging obstacles at robot height
    branch_length: tuple = (1.0, 3.0)
    branch_radius: tuple = (0.025, 0.07)
    canopy_radius: tuple = (1.5, 3.0)
    canopy_density: tuple = (0.6, 1.5)
    stems: float = 70
    stem_radius: tuple = (0.006, 0.02)
    stem_height: tuple = (0.6, 2.2)
    logs: float = 6
    log_radius: tuple = (0.10, 0.25)
    log_length: tuple = (1.5, 4.5)
    rocks: float = 6
    rock_radius: tuple = (0.20, 0.55)
    shrubs: float = 26
    shrub_radius: tuple = (0.35, 0.9)
    shrub_density: tuple = (3.0, 7.0)
    brambles: float = 7
    bramble_radius: tuple = (0.6, 1.4)
    bramble_density: tuple = (14.0, 28.0)
    grass: float = 16
    grass_radius: tuple = (1.0, 3.5)
    grass_height: tuple = (0.15, 0.5)     # tops well below the lidar (0.7 m): the robot drives over grass
    grass_density: tuple = (2.0, 5.0)
    terrain_waves: int = 6
    terrain_amplitude: float = 0.25       # m, rms-ish height of the bumps
    terrain_slope: float = 0.04           # max |grad| of the planar part
    clear_radius: float = 2.5             # m around the start pose kept free of rigid objects


@dataclass(frozen=True)
class World:
    """One synthetic forest scene (host numpy; `lidar.py` moves the arrays to JAX).

    size:        (sx, sy) m; the scene spans x in [-sx/2, sx/2], y in [-sy/2, sy/2] (terrain extends beyond).
    terr_amp:    [K] float64 m; terr_freq [K, 2] float64 rad/m; terr_phase [K] float64 rad;
    terr_plane:  [3] float64: (c, sx, sy): h = c + sx x + sy y + Σ amp cos(freq·xy + phase).
    kind:        [S] int32, SPHERE or CYLINDER.
    A:           [S, 3, 3] float64 world -> unit-shape linear map; p: [S, 3] float64 m, the shape's local origin.
    cls:         [S] int32 class id; material: [S] int32 material id; density: [S] float64 1/m (0 = opaque).
    edge_radius: [S] float64 m, smallest cross-section radius.
    center:      [S, 3] float64 m, bound_radius: [S] float64 m: a bounding sphere of each object.
    start:       [3] float64 (x, y, yaw rad): where the robot starts (kept clear of rigid objects).
    """

    seed: int
    density: float
    size: tuple
    terr_amp: np.ndarray
    terr_freq: np.ndarray
    terr_phase: np.ndarray
    terr_plane: np.ndarray
    kind: np.ndarray
    A: np.ndarray
    p: np.ndarray
    cls: np.ndarray
    material: np.ndarray
    density_v: np.ndarray
    edge_radius: np.ndarray
    center: np.ndarray
    bound_radius: np.ndarray
    start: np.ndarray

    @property
    def n_objects(self) -> int:
        return len(self.kind)

    @property
    def terrain_bound(self) -> float:
        """m: |h - plane| <= this everywhere."""
        return float(np.abs(self.terr_amp).sum())

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        """xy: [..., 2] m -> terrain height [...] m."""
        xy = np.asarray(xy, np.float64)
        c, sx, sy = self.terr_plane
        ph = xy @ self.terr_freq.T + self.terr_phase
        return c + sx * xy[..., 0] + sy * xy[..., 1] + np.cos(ph) @ self.terr_amp

    def terrain_gradient(self, xy: np.ndarray) -> np.ndarray:
        """xy: [..., 2] m -> dh/dxy [..., 2] (dimensionless)."""
        xy = np.asarray(xy, np.float64)
        ph = xy @ self.terr_freq.T + self.terr_phase
        g = -(np.sin(ph) * self.terr_amp) @ self.terr_freq
        return g + self.terr_plane[1:]

    def local_coords(self, points: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """points: [N, 3] m -> unit-shape coordinates [N, S', 3] for objects idx (default all)."""
        idx = np.arange(self.n_objects) if idx is None else np.asarray(idx)
        d = np.asarray(points, np.float64)[:, None, :] - self.p[idx][None]
        return np.einsum("sij,nsj->nsi", self.A[idx], d)

    def inside(self, points: np.ndarray, tol: float = 0.0, idx: np.ndarray | None = None) -> np.ndarray:
        """points: [N, 3] m -> [N, S'] bool: inside object (grown by about `tol` m: points *on* a surface with
        sensor noise count as on it)."""
        idx = np.arange(self.n_objects) if idx is None else np.asarray(idx)
        u = self.local_coords(points, idx)
        er = self.edge_radius[idx]
        grow = 1.0 + tol / er
        sph = np.linalg.norm(u, axis=-1) <= grow
        # a cylinder's u_z unit is its length: the tolerance along the axis is tol / length
        length = 1.0 / np.maximum(np.linalg.norm(self.A[idx][:, 2, :], axis=-1), 1e-12)
        ztol = tol / length
        cyl = (np.hypot(u[..., 0], u[..., 1]) <= grow) & (u[..., 2] >= -ztol) & (u[..., 2] <= 1.0 + ztol)
        return np.where(self.kind[idx] == SPHERE, sph, cyl)

    def classify(self, points: np.ndarray, tol: float = 0.02, chunk: int = 4096) -> np.ndarray:
        """Ground-truth class of points. points: [N, 3] m (world) -> [N] int32 class id (`CLASS_NAMES`).

        Precedence where objects overlap: rigid classes (trunk, branch, log, rock, bramble) first, then the
        terrain (points at or below h + tol are ground), then stems, shrubs, grass, canopy; else air (0).
        """
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), np.int32)
        prio = _CLASS_PRIORITY[self.cls]  # [S]
        for s in range(0, len(pts), chunk):
            q = pts[s:s + chunk]
            best = np.full(len(q), -1, np.int64)
            if self.n_objects:
                ins = self.inside(q, tol)
                score = np.where(ins, prio[None, :], -1)
                j = np.argmax(score, axis=1)
                best = np.where(score[np.arange(len(q)), j] >= 0, j, -1)
            cls = np.where(best >= 0, self.cls[np.maximum(best, 0)], 0)
            ground = q[:, 2] <= self.terrain_height(q[:, :2]) + tol
            rigid = np.isin(cls, RIGID_CLASSES)
            cls = np.where(ground & ~rigid, CLASS_IDS["ground"], cls)
            out[s:s + chunk] = cls
        return out

    def traversable(self, points: np.ndarray, tol: float = 0.02) -> np.ndarray:
        """points: [N, 3] m -> [N] bool ground truth: False inside or on a trunk/branch/log/rock/bramble."""
        return TRAVERSABLE[self.classify(points, tol)]

    def rigid_index(self) -> np.ndarray:
        """Indices of the objects a robot collides with."""
        return np.flatnonzero(np.isin(self.cls, RIGID_CLASSES))

    def with_objects(self, keep: np.ndarray) -> "World":
        """A copy keeping only objects `keep` (bool [S] or indices), for tests and ablations."""
        keep = np.asarray(keep)
        per_obj = ("kind", "A", "p", "cls", "material", "density_v", "edge_radius", "center", "bound_radius")
        return replace(self, **{n: getattr(self, n)[keep] for n in per_obj})


#: classify precedence by class id (higher wins)
_CLASS_PRIORITY = np.zeros(len(CLASS_NAMES), np.int64)
for _rank, _name in enumerate(("canopy", "grass", "shrub", "stem", "bramble", "branch", "rock", "log", "trunk")):
    _CLASS_PRIORITY[CLASS_IDS[_name]] = _rank + 1


# -- building objects --------------------------------------------------------------------------------------------

def _frame(axis: np.ndarray) -> np.ndarray:
    """Two unit vectors e1, e2 orthogonal to unit `axis` -> [2, 3]."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(a, e1)])


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Builder:
    def __init__(self):
        self.rows: list[dict] = []

    def ellipsoid(self, center, radii, yaw, cls, material, density=0.0):
        r = np.asarray(radii, np.float64)
        rot = _yaw_matrix(yaw)  # local axes -> world
        a = np.diag(1.0 / r) @ rot.T
        self.rows.append(dict(kind=SPHERE, A=a, p=np.asarray(center, np.float64), cls=CLASS_IDS[cls],
                              material=MATERIAL_IDS[material], density_v=density, edge_radius=float(r.min()),
                              center=np.asarray(center, np.float64), bound_radius=float(r.max())))

    def cylinder(self, base, axis, length, radius, cls, material, density=0.0, radius2=None, yaw=0.0):
        """Capped cylinder from `base` along unit `axis` for `length`; `radius2` makes it elliptic (vertical
        axis only, major axes rotated by `yaw`)."""
        axis = np.asarray(axis, np.float64)
        axis = axis / np.linalg.norm(axis)
        if radius2 is None:
            e = _frame(axis)
            r1 = r2 = radius
        else:
            rot = _yaw_matrix(yaw)
            e = rot[:, :2].T
            r1, r2 = radius, radius2
        a = np.stack([e[0] / r1, e[1] / r2, axis / length])
        base = np.asarray(base, np.float64)
        half = 0.5 * length
        self.rows.append(dict(kind=CYLINDER, A=a, p=base, cls=CLASS_IDS[cls], material=MATERIAL_IDS[material],
                              density_v=density, edge_radius=float(min(r1, r2)), center=base + half * axis,
                              bound_radius=float(np.hypot(half, max(r1, r2)))))

    def arrays(self) -> dict:
        if not self.rows:
            return dict(kind=np.zeros(0, np.int32), A=np.zeros((0, 3, 3)), p=np.zeros((0, 3)),
                        cls=np.zeros(0, np.int32), material=np.zeros(0, np.int32), density_v=np.zeros(0),
                        edge_radius=np.zeros(0), center=np.zeros((0, 3)), bound_radius=np.zeros(0))
        out = {}
        for k in self.rows[0]:
            dt = np.int32 if k in ("kind", "cls", "material") else np.float64
            out[k] = np.asarray([r[k] for r in self.rows], dt)
        return out


def make_terrain(rng: np.random.Generator, spec: SceneSpec) -> dict:
    k = spec.terrain_waves
    wavelength = rng.uniform(5.0, 30.0, k)
    ang = rng.uniform(0, np.pi, k)
    freq = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    amp = rng.uniform(0.3, 1.0, k) * wavelength / wavelength.mean()
    amp *= spec.terrain_amplitude / np.sqrt(0.5 * np.sum(amp ** 2))
    phase = rng.uniform(0, 2 * np.pi, k)
    slope = rng.uniform(-1, 1, 2) * spec.terrain_slope / np.sqrt(2)
    return dict(terr_amp=amp, terr_freq=freq, terr_phase=phase, terr_plane=np.array([0.0, slope[0], slope[1]]))


def make_world(seed: int = 0, density: float = 1.0, size: tuple = (40.0, 40.0),
               spec: SceneSpec | None = None) -> World:
    """Draw a forest scene. seed: int; density: >= 0 multiplies every object count (0 = bare terrain);
    size: (sx, sy) m. Deterministic for (seed, density, size, spec)."""
    spec = SceneSpec() if spec is None else spec
    if not (np.isfinite(density) and density >= 0):
        raise InputError(f"make_world: density must be a finite number >= 0, got {density!r}")
    sx, sy = (float(v) for v in size)
    if not (sx >= 4 and sy >= 4 and np.isfinite(sx) and np.isfinite(sy)):
        raise InputError(f"make_world: scene size must be at least 4 m × 4 m, got {size!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5F0E57]))
    terr = make_terrain(rng, spec)
    tw = World(seed=int(seed), density=float(density), size=(sx, sy), kind=np.zeros(0, np.int32),
               A=np.zeros((0, 3, 3)), p=np.zeros((0, 3)), cls=np.zeros(0, np.int32), material=np.zeros(0, np.int32),
               density_v=np.zeros(0), edge_radius=np.zeros(0), center=np.zeros((0, 3)), bound_radius=np.zeros(0),
               start=np.zeros(3), **terr)
    h = tw.terrain_height
    start = np.array([-sx / 2 + min(3.0, sx / 4), 0.0, 0.0])
    area = sx * sy / 1600.0

    def count(n):
        return int(rng.poisson(n * area * density))

    def place(clear: float):
        """A random xy in the scene, away from the start when `clear` > 0."""
        for _ in range(50):
            xy = rng.uniform([-sx / 2, -sy / 2], [sx / 2, sy / 2])
            if clear <= 0 or np.hypot(*(xy - start[:2])) > clear:
                return xy
        return xy

    b = _Builder()
    lo_hi = rng.uniform
    # trunks with overhanging branches and a foliage crown
    for _ in range(count(spec.trunks)):
        xy = place(spec.clear_radius + 0.5)
        r = float(np.exp(lo_hi(*np.log(spec.trunk_radius))))
        height = lo_hi(*spec.trunk_height)
        lean = rng.normal(0, 0.04, 2)
        axis = np.array([lean[0], lean[1], 1.0])
        axis /= np.linalg.norm(axis)
        base = np.array([xy[0], xy[1], h(xy) - 0.3])
        b.cylinder(base, axis, height + 0.3, r, "trunk", "bark")
        for _ in range(rng.integers(spec.branches_per_trunk[0], spec.branches_per_trunk[1] + 1)):
            zb = lo_hi(*spec.branch_height)
            az = lo_hi(0, 2 * np.pi)
            droop = lo_hi(-0.35, 0.25)
            bax = np.array([np.cos(az) * np.cos(droop), np.sin(az) * np.cos(droop), np.sin(droop)])
            b.cylinder(base + axis * (0.3 + zb), bax, lo_hi(*spec.branch_length), lo_hi(*spec.branch_radius),
                       "branch", "bark")
        cr = lo_hi(*spec.canopy_radius)
        top = base + axis * (height + 0.3)
        b.ellipsoid(top - np.array([0, 0, 0.3 * cr]), (cr, cr * lo_hi(0.7, 1.0), 0.6 * cr), lo_hi(0, np.pi),
                    "canopy", "leaves", lo_hi(*spec.canopy_density))
    # thin stems (pliable: a robot pushes them over)
    for _ in range(count(spec.stems)):
        xy = place(0.0)
        b.cylinder([xy[0], xy[1], h(xy) - 0.1], [rng.normal(0, 0.05), rng.normal(0, 0.05), 1.0],
                   lo_hi(*spec.stem_height) + 0.1, lo_hi(*spec.stem_radius), "stem", "bark")
    # logs lying on the ground
    for _ in range(count(spec.logs)):
        xy = place(spec.clear_radius + 2.5)
        r = lo_hi(*spec.log_radius)
        length = lo_hi(*spec.log_length)
        yaw = lo_hi(0, np.pi)
        ax = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        mid = np.array([xy[0], xy[1], h(xy) + 0.7 * r])
        b.cylinder(mid - 0.5 * length * ax, ax, length, r, "log", "wood")
    # rocks, partly buried
    for _ in range(count(spec.rocks)):
        xy = place(spec.clear_radius + 0.6)
        r = lo_hi(*spec.rock_radius)
        radii = (r, r * lo_hi(0.6, 1.0), r * lo_hi(0.5, 0.8))
        b.ellipsoid([xy[0], xy[1], h(xy) + 0.2 * radii[2]], radii, lo_hi(0, np.pi), "rock", "rock")
    # permeable vegetation: shrubs (pliable), bramble (dense, not traversable), grass patches
    for _ in range(count(spec.shrubs)):
        xy = place(0.0)
        r = lo_hi(*spec.shrub_radius)
        radii = (r, r * lo_hi(0.7, 1.0), r * lo_hi(0.6, 0.9))
        b.ellipsoid([xy[0], xy[1], h(xy) + 0.7 * radii[2]], radii, lo_hi(0, np.pi), "shrub", "leaves",
                    lo_hi(*spec.shrub_density))
    for _ in range(count(spec.brambles)):
        xy = place(spec.clear_radius + 1.5)
        r = lo_hi(*spec.bramble_radius)
        radii = (r, r * lo_hi(0.6, 1.0), lo_hi(0.5, 0.9))
        b.ellipsoid([xy[0], xy[1], h(xy) + 0.6 * radii[2]], radii, lo_hi(0, np.pi), "bramble", "leaves",
                    lo_hi(*spec.bramble_density))
    for _ in range(count(spec.grass)):
        xy = place(0.0)
        r = lo_hi(*spec.grass_radius)
        z0 = h(xy) - 0.6
        b.cylinder([xy[0], xy[1], z0], [0.0, 0.0, 1.0], 0.6 + lo_hi(*spec.grass_height), r, "grass", "grass",
                   density=lo_hi(*spec.grass_density), radius2=r * lo_hi(0.5, 1.0), yaw=lo_hi(0, np.pi))
    start[2] = 0.0  # facing +x, across the scene
    return replace(tw, start=start, **b.arrays())


def custom_world(objects: list[dict], size: tuple = (20.0, 20.0), terrain: dict | None = None,
                 start=(0.0, 0.0, 0.0)) -> World:
    """A hand-made world for tests: flat terrain at z = 0 unless `terrain` gives the `make_terrain` arrays.

    objects: dicts with "shape" = "ellipsoid" (center, radii, yaw=0) or "cylinder" (base, axis, length, radius,
    radius2=None, yaw=0), and cls, material, density (default 0 = opaque).
    """
    b = _Builder()
    for o in objects:
        o = dict(o)
        shape = o.pop("shape")
        if shape == "ellipsoid":
            b.ellipsoid(o["center"], o["radii"], o.get("yaw", 0.0), o["cls"], o["material"], o.get("density", 0.0))
        elif shape == "cylinder":
            b.cylinder(o["base"], o["axis"], o["length"], o["radius"], o["cls"], o["material"],
                       o.get("density", 0.0), o.get("radius2"), o.get("yaw", 0.0))
        else:
            raise InputError(f"custom_world: unknown shape {shape!r} (use 'ellipsoid' or 'cylinder')")
    terr = terrain or dict(terr_amp=np.zeros(1), terr_freq=np.zeros((1, 2)), terr_phase=np.zeros(1),
                           terr_plane=np.zeros(3))
    return World(seed=-1, density=0.0, size=tuple(float(v) for v in size), start=np.asarray(start, np.float64),
                 **terr, **b.arrays())


def class_table() -> list[tuple[int, str, bool]]:
    """[(class id, name, traversable)] for documentation and dataset metadata."""
    return [(i, n, bool(TRAVERSABLE[i])) for i, n in enumerate(CLASS_NAMES)]
