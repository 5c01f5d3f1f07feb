"""Learning from experience (LfE): the probabilistic collision map (`spec/learning.md` §8.1).

Every recorded robot state is an observation of the voxels around the robot: a *free* state (the robot was there
and moving) observes every voxel of the robot box as traversable, a *collision* state observes every voxel of
the collision box (the front of the robot plus a margin) as non-traversable. Per voxel, a binary Bayes filter
in log-odds form accumulates these observations (reference `ProbTeLabler::occupancyUpdateWithMapPrior`):

    l <- l + logit(p_update) + logit(p_prior) - logit(0.5)          (fixed_map_prior = False, the default)
    l <- l + logit(p_update)                                          (fixed_map_prior = True)

with p_update = te_update (free) or nte_update (collision), and p_prior the voxel's hand-label prior (p_TR for a
hand-labelled traversable voxel, p_NT for a non-traversable one, 0.5 otherwise), **re-added at every update**.
A voxel starts at l = 0, or at logit(p_prior) when it carries a hand label (`hand.py`).

Because p_prior is fixed per voxel, the sum does not depend on the order of the events: the final log-odds is a
function of the per-voxel hit counts (n_free, n_col) and the hand-label state only. That is what makes the map
a scatter-add (`count_experience`) followed by an element-wise formula (`lfe_log_odds`).

Box discretisation (reference `generatePointsInsideRobot`): points from the box minimum to its maximum
*inclusive*, in steps of the map resolution, in the robot frame; each point is moved by the pose `T_map_robot`
and floored to its voxel key `floor(p / resolution)`. Two points of one event may fall into the same voxel, and
then that voxel is updated twice for the event, as in the reference.
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ftjax.errors import InputError
from ftjax.io.rotations import quat_to_matrix

#: voxel keys are packed into one int64 as three 21-bit fields, so |key| < 2**20 (±105 km at 0.1 m)
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
#: capacity buckets for the number of events of one kind (padded to the next power of two from this minimum)
_MIN_EVENT_BUCKET = 64


class TeState(enum.IntEnum):
    """Per-voxel traversability state, numbered as the reference `TeLabel` (files store label + 1)."""

    UNINITIALIZED = 0
    COLLISION = 1  # non-traversable (NTE, class 0)
    FREE = 2  # traversable (TR, class 1)
    UNKNOWN = 3


@dataclass(frozen=True)
class LfeConfig:
    """Collision-map parameters. Boxes are `(xmin, ymin, zmin, xmax, ymax, zmax)` in metres, robot frame.

    Defaults: the boxes and update probabilities of the reference `squash_collision_mapper.yaml` (the config whose
    collision box is the paper's "front of the robot + 0.2 m": the robot box ends at x = 0.2, the collision box
    spans x in [0.2, 0.4]); the paper's hand-label priors p_NT 0.3 / p_TR 0.7; the thresholds the reference code
    effectively uses (0.65 / 0.35, its yaml keys are never read, `spec/learning.md` §8.1). Other configurations of
    the reference are in `LFE_PRESETS`.
    """

    te_update: float = 0.55  # p_update of a free (traversable) observation
    nte_update: float = 0.05  # p_update of a collision (non-traversable) observation
    te_prior_prob: float = 0.7  # hand-label prior of a traversable voxel (paper p_TR)
    nte_prior_prob: float = 0.3  # hand-label prior of a non-traversable voxel (paper p_NT)
    te_threshold: float = 0.65  # state FREE when p >= te_threshold
    nte_threshold: float = 0.35  # state COLLISION when p < nte_threshold
    robot_bbox: tuple = (-0.8, -0.35, -0.5, 0.2, 0.35, 0.8)
    collision_bbox: tuple = (0.2, -0.35, -0.5, 0.4, 0.35, 0.8)
    fixed_map_prior: bool = False  # True: the prior is only the initial value, never re-added
    min_update_interval: float = 0.15  # s; events closer in time than this to the last used one are skipped

    def __post_init__(self):
        for name in ("te_update", "nte_update", "te_prior_prob", "nte_prior_prob", "te_threshold", "nte_threshold"):
            v = getattr(self, name)
            if not 0.0 < float(v) < 1.0:
                raise InputError(f"LfE config: {name} = {v} must lie strictly between 0 and 1")
        for name in ("robot_bbox", "collision_bbox"):
            b = tuple(float(x) for x in getattr(self, name))
            if len(b) != 6 or any(b[i] > b[i + 3] for i in range(3)):
                raise InputError(f"LfE config: {name} = {getattr(self, name)} must be "
                                 "(xmin, ymin, zmin, xmax, ymax, zmax) with min <= max")
            object.__setattr__(self, name, b)
        if self.nte_threshold > self.te_threshold:
            raise InputError(f"LfE config: nte_threshold {self.nte_threshold} > te_threshold {self.te_threshold}")

    def replace(self, **kw) -> "LfeConfig":
        return dataclasses.replace(self, **kw)


#: the reference configurations of `spec/learning.md` §8.2/§8.3 (with their own priors; thresholds 0.65/0.35)
LFE_PRESETS = {
    "paper": LfeConfig(),
    "squash_collision_mapper": LfeConfig(te_prior_prob=0.6, nte_prior_prob=0.3),
    "offline_labeller": LfeConfig(
        te_update=0.55, nte_update=0.35, te_prior_prob=0.6, nte_prior_prob=0.25,
        robot_bbox=(-1.0, -0.35, -2.5, 0.1, 0.35, 0.5), collision_bbox=(-0.3, -0.35, -2.5, 0.35, 0.35, 0.5),
        min_update_interval=0.15),
    "collision_mapper_default": LfeConfig(
        te_update=0.55, nte_update=0.15, te_prior_prob=0.6, nte_prior_prob=0.3,
        robot_bbox=(-1.2, -0.6, -1.0, 0.2, 0.6, 1.2), collision_bbox=(0.0, -0.6, -1.0, 0.6, 0.6, 1.2)),
    "squash_online_lfe_mapping": LfeConfig(
        te_update=0.70, nte_update=0.25, te_prior_prob=0.6, nte_prior_prob=0.3,
        robot_bbox=(-0.8, -0.4, -0.5, 0.2, 0.4, 0.5), collision_bbox=(0.2, -0.4, -0.4, 0.8, 0.4, 0.5)),
}


@dataclass(frozen=True)
class RobotEvents:
    """Recorded robot states (the reference "semantic trajectory"), host numpy.

    times:       [E] float64, s, non-decreasing.
    positions:   [E, 3] float64, m, robot (base_link) origin in the map frame.
    quaternions: [E, 4] float64, (x, y, z, w), robot orientation in the map frame (normalised here).
    states:      [E] int8: 1 = free (traversable), 0 = collision (non-traversable), -1 = skip (not an event).
    """

    times: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    states: np.ndarray

    def __post_init__(self):
        n = len(self.times)
        t = np.ascontiguousarray(self.times, np.float64).reshape(n)
        p = np.ascontiguousarray(self.positions, np.float64).reshape(n, 3)
        q = np.ascontiguousarray(self.quaternions, np.float64).reshape(n, 4)
        s = np.ascontiguousarray(self.states).reshape(n)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise InputError("robot events: times, positions and quaternions must be finite (found NaN/inf)")
        qn = np.linalg.norm(q, axis=1, keepdims=True)
        if n and np.any(qn < 1e-9):
            raise InputError("robot events: a quaternion has zero norm; give (x, y, z, w) unit quaternions")
        if n and np.any(np.diff(t) < 0):
            raise InputError("robot events: times must be non-decreasing (sort the events by time)")
        if not np.all(np.isin(s, (-1, 0, 1))):
            raise InputError(f"robot events: states must be 1 (free), 0 (collision) or -1 (skip); "
                             f"found {sorted(set(np.unique(s).tolist()) - {-1, 0, 1})}")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "quaternions", q / np.where(qn > 0, qn, 1.0))
        object.__setattr__(self, "states", s.astype(np.int8))

    def __len__(self) -> int:
        return len(self.times)

    def take(self, idx) -> "RobotEvents":
        return RobotEvents(self.times[idx], self.positions[idx], self.quaternions[idx], self.states[idx])


def box_points(bbox, resolution: float) -> np.ndarray:
    """Points of a box, min..max inclusive per axis in steps of `resolution` (robot frame).

    bbox: (xmin, ymin, zmin, xmax, ymax, zmax), m. Returns [P, 3] float64, x slowest, z fastest (reference order).
    The reference steps by repeated addition (`x += res`), which can drop the max point to rounding; here the
    count is `floor((max - min) / res + 1e-9) + 1` and the points are `min + i * res`, so a max that is a whole
    number of steps from the min is always included.
    """
    b = np.asarray(bbox, np.float64)
    axes = []
    for a in range(3):
        n = int(np.floor((b[a + 3] - b[a]) / resolution + 1e-9)) + 1
        axes.append(b[a] + resolution * np.arange(n, dtype=np.float64))
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([x.reshape(-1) for x in g], axis=1)


def select_events(events: RobotEvents, min_update_interval: float) -> RobotEvents:
    """The events the offline labeller uses: each at least `min_update_interval` s after the previous used one.

    As in the reference node, the time gate is evaluated before the skip check, so a skipped (-1) state still
    resets the gate; unlike it, the first event is always taken (the reference starts its clock at t = 0, which
    only matters for times below `min_update_interval`). Returns the selected non-skip events.
    """
    keep = np.zeros(len(events), bool)
    last = -np.inf
    for i, t in enumerate(events.times):
        if t - last < min_update_interval:
            continue
        last = t
        keep[i] = events.states[i] >= 0
    return events.take(np.nonzero(keep)[0])


def _bucket(n: int) -> int:
    return max(_MIN_EVENT_BUCKET, 1 << int(np.ceil(np.log2(max(n, 1)))))


def pack_keys(keys):
    """[..., 3] integer voxel keys -> [...] int64 codes, order-preserving in (x, y, z) lexicographic order."""
    k = keys.astype(jnp.int64) + _KEY_OFFSET if isinstance(keys, jax.Array) else keys.astype(np.int64) + _KEY_OFFSET
    return (k[..., 0] << (2 * _KEY_BITS)) | (k[..., 1] << _KEY_BITS) | k[..., 2]


def unpack_keys(codes: np.ndarray) -> np.ndarray:
    """Inverse of `pack_keys` (host): [...] int64 -> [..., 3] int32."""
    codes = np.asarray(codes, np.int64)
    mask = (1 << _KEY_BITS) - 1
    k = np.stack([(codes >> (2 * _KEY_BITS)) & mask, (codes >> _KEY_BITS) & mask, codes & mask], axis=-1)
    return (k - _KEY_OFFSET).astype(np.int32)


@partial(jax.jit, static_argnames=())
def _event_codes(rot, trans, valid, pts, resolution):
    """rot [E,3,3], trans [E,3], valid [E] bool, pts [P,3] (robot frame) -> codes [E, P] int64; -1 if invalid."""
    p = jnp.einsum("eij,pj->epi", rot, pts) + trans[:, None, :]
    keys = jnp.floor(p / resolution).astype(jnp.int64)
    codes = pack_keys(keys)
    return jnp.where(valid[:, None], codes, -1)


def _codes_for(events: RobotEvents, state: int, bbox, resolution: float) -> np.ndarray:
    """Voxel codes of every box point of every event with the given state: [M] int64 (host)."""
    sel = np.nonzero(events.states == state)[0]
    if len(sel) == 0:
        return np.zeros(0, np.int64)
    pts = box_points(bbox, resolution)
    reach = np.abs(events.positions[sel]).max() + np.abs(pts).max() + resolution
    if reach / resolution >= _KEY_OFFSET - 1:
        raise InputError(f"robot events: a position is {reach:.0f} m from the map origin, beyond the "
                         f"{(_KEY_OFFSET - 1) * resolution:.0f} m the voxel-key packing supports; re-centre the map")
    e = len(sel)
    cap = _bucket(e)
    rot = np.tile(np.eye(3), (cap, 1, 1))
    rot[:e] = quat_to_matrix(events.quaternions[sel])
    trans = np.zeros((cap, 3))
    trans[:e] = events.positions[sel]
    valid = np.arange(cap) < e
    codes = np.asarray(_event_codes(rot, trans, valid, pts, np.float64(resolution)))
    return codes[:e].reshape(-1)


def event_voxel_keys(events: RobotEvents, config: LfeConfig, resolution: float):
    """Voxel keys observed by the events, one row per box point (repeats included).

    Returns (free_keys [Mf, 3] int32, collision_keys [Mc, 3] int32). Every event is used: apply `select_events`
    first to honour `min_update_interval`.
    """
    return (unpack_keys(_codes_for(events, 1, config.robot_bbox, resolution)),
            unpack_keys(_codes_for(events, 0, config.collision_bbox, resolution)))


@jax.jit
def _count_sorted(query_sorted, point_codes):
    """query_sorted [V] int64 ascending and unique (padding = int64 max), point_codes [M] -> counts [V] int32."""
    v = query_sorted.shape[0]
    idx = jnp.searchsorted(query_sorted, point_codes, side="left")
    idx_c = jnp.clip(idx, 0, v - 1)
    hit = (idx < v) & (query_sorted[idx_c] == point_codes) & (point_codes >= 0)
    return jax.ops.segment_sum(hit.astype(jnp.int32), idx_c, num_segments=v)


def _count_codes(query_codes: np.ndarray, point_codes: np.ndarray) -> np.ndarray:
    uniq, inv = np.unique(query_codes, return_inverse=True)
    if len(uniq) == 0:
        return np.zeros(len(query_codes), np.int32)
    vcap = _bucket(len(uniq))
    q = np.full(vcap, np.iinfo(np.int64).max, np.int64)
    q[: len(uniq)] = uniq
    mcap = _bucket(len(point_codes))
    pc = np.full(mcap, -1, np.int64)
    pc[: len(point_codes)] = point_codes
    counts = np.asarray(_count_sorted(q, pc))
    return counts[: len(uniq)][inv.reshape(-1)].astype(np.int32)


def count_experience(query_keys: np.ndarray, events: RobotEvents, config: LfeConfig, resolution: float):
    """Per query voxel, how many box points of free / collision events fell into it.

    query_keys: [V, 3] int voxel keys (duplicates allowed). events: the events to use (all of them; see
    `select_events`). Returns (n_free [V] int32, n_col [V] int32).
    """
    qk = np.asarray(query_keys).reshape(-1, 3)
    qc = pack_keys(qk.astype(np.int64))
    n_free = _count_codes(qc, _codes_for(events, 1, config.robot_bbox, resolution))
    n_col = _count_codes(qc, _codes_for(events, 0, config.collision_bbox, resolution))
    return n_free, n_col


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CollisionMap:
    """Every voxel touched by an event (sorted by key).

    keys:  [K, 3] int32 voxel keys.
    n_free: [K] int32, box points of free events in the voxel.
    n_col:  [K] int32, box points of collision events in the voxel.
    """

    keys: np.ndarray
    n_free: np.ndarray
    n_col: np.ndarray


def collision_map(events: RobotEvents, config: LfeConfig, resolution: float) -> CollisionMap:
    """The LfE map on its own voxels (the reference `collision_mapper`: no hand labels, p_prior = 0.5)."""
    fc = _codes_for(events, 1, config.robot_bbox, resolution)
    cc = _codes_for(events, 0, config.collision_bbox, resolution)
    uniq = np.unique(np.concatenate([fc, cc]))
    n_free = np.bincount(np.searchsorted(uniq, fc), minlength=len(uniq)).astype(np.int32)
    n_col = np.bincount(np.searchsorted(uniq, cc), minlength=len(uniq)).astype(np.int32)
    return CollisionMap(unpack_keys(uniq).reshape(-1, 3), n_free, n_col)


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


@partial(jax.jit, static_argnames=("config",))
def lfe_log_odds(n_free, n_col, hand_state, config: LfeConfig):
    """Final collision-map log-odds per voxel (order-free closed form of the sequential update).

    n_free, n_col: [V] int, observation counts (`count_experience`). hand_state: [V] int, 1 = hand-labelled
    traversable, 0 = hand-labelled non-traversable, -1 = no hand label. Returns [V] float64 log-odds of
    traversability; p = sigmoid(l). A voxel with neither hand label nor observation has l = 0 (p = 0.5) and is
    reported unlabelled by `fuse.py`.
    """
    hs = jnp.asarray(hand_state)
    prior = jnp.where(hs == 1, _logit(config.te_prior_prob),
                      jnp.where(hs == 0, _logit(config.nte_prior_prob), 0.0)).astype(jnp.float64)
    nf = jnp.asarray(n_free).astype(jnp.float64)
    nc = jnp.asarray(n_col).astype(jnp.float64)
    per_free = _logit(config.te_update)
    per_col = _logit(config.nte_update)
    if config.fixed_map_prior:
        return prior + nf * per_free + nc * per_col
    # the reference adds logit(p_prior) - logit(0.5) with every update; logit(0.5) = 0
    return prior + nf * (per_free + prior) + nc * (per_col + prior)


def lfe_state(prob, touched, config: LfeConfig):
    """TeState per voxel from its probability: COLLISION if p < nte_threshold, FREE if p >= te_threshold,
    UNKNOWN between, UNINITIALIZED where `touched` is False. prob: [V] float, touched: [V] bool -> [V] int8."""
    p = jnp.asarray(prob)
    s = jnp.where(p < config.nte_threshold, int(TeState.COLLISION),
                  jnp.where(p >= config.te_threshold, int(TeState.FREE), int(TeState.UNKNOWN)))
    return jnp.where(jnp.asarray(touched), s, int(TeState.UNINITIALIZED)).astype(jnp.int8)


def read_semantic_trajectory(path) -> RobotEvents:
    """Read a reference semantic trajectory: `%time x y z qw qx qy qz label` (label -1 skip, 0 collision, 1 free).

    Whitespace- or comma-separated; lines starting with `%` or `#` are comments. Returns RobotEvents.
    """
    from pathlib import Path

    path = Path(path)
    rows = []
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read semantic trajectory ({e.strerror})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s[0] in "%#":
            continue
        tok = s.replace(",", " ").split()
        if len(tok) != 9:
            raise InputError(f"{path}:{lineno}: expected 9 columns 'time x y z qw qx qy qz label', got {len(tok)}")
        try:
            rows.append([float(t) for t in tok])
        except ValueError:
            raise InputError(f"{path}:{lineno}: non-numeric value in {s!r}") from None
    a = np.asarray(rows, np.float64).reshape(-1, 9)
    if len(a) and not np.all(np.isin(a[:, 8], (-1, 0, 1))):
        raise InputError(f"{path}: label column must be -1 (skip), 0 (collision) or 1 (free)")
    try:
        return RobotEvents(a[:, 0], a[:, 1:4], a[:, [5, 6, 7, 4]], a[:, 8].astype(np.int8))
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def write_semantic_trajectory(path, events: RobotEvents) -> None:
    """Write RobotEvents in the reference semantic-trajectory format (see `read_semantic_trajectory`)."""
    from pathlib import Path

    q = events.quaternions
    a = np.column_stack([events.times, events.positions, q[:, 3], q[:, 0], q[:, 1], q[:, 2]])
    lines = ["%time x y z qw qx qy qz label"]
    lines += [" ".join(f"{v:.9g}" for v in row) + f" {int(s)}" for row, s in zip(a, events.states)]
    Path(path).write_text("\n".join(lines) + "\n")
