"""OHM's line walk on *segment rows*: each ray's visits cut into short rows, every row walked in walk order.

The batched miss phase needs every visit of every ray exactly once, with its enter and exit ranges
(`spec/mapping.md` §5.2), in one static shape for every ray length. Rows of one width W give that. A ray is
cut at the face crossings of its dominant axis A (the axis with the most crossings D_A): row i holds the visits
whose A step count lies in [i K, (i + 1) K). It starts in the voxel entered by A crossing number i K - 1
(0-based; row 0 starts in K0) and ends just before crossing (i + 1) K - 1. `plan_rows_np` picks K per ray so
that a row has at most W visits (checked on the device: a longer row reports overflow). A ray with at most W
slots is one row.

Row i > 0 is *seeded* by the merge-rank placement of `walk.py`: the per-axis step counts at its first event
come from one estimate and one exact comparison per axis. That is exact inside the proven envelope
(`walk.merge_envelope_ok`); every seeded row must be inside it. From the seed the row is walked like
`walk._walk_scan`: step the axis with the smallest next crossing T_b(c_b) = t0_b + dt_b c_b, ties to the
higher axis. A voxel's enter range is its latest crossing, max_b T_b(c_b - 1) (the event that entered it;
ties resolve to the lower axis, the later step). Its exit range is the smallest next crossing, or the ray
length in K1. Unseeded rows (row 0, so every one-row ray) are the ordered walk itself and need no envelope.

The loop carries one int64 per row: three 20-bit step counts, a done bit and the axis whose crossing entered
the current voxel (3: none, the ray's start voxel). Everything else is recomputed from them at each step: the
enter range is that axis's crossing, the same value as the latest crossing (on a tie all tied crossings are
equal), i.e. the previous visit's exit; a seeded row's first voxel was entered by its axis A. One carried
array keeps XLA's loop body small (carried state in several arrays costs one kernel and one copy per array and
step, 2x slower on CPU). Keys and ranges are bit-identical
to the ordered walk's (tests/mapping/test_mapping_rowwalk.py).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from .walk import _event_time, _geometry, _merge_counts, merge_envelope_ok, reduce3

_INF = np.inf
COUNT_BITS = 20
MAX_AXIS_STEPS = (1 << COUNT_BITS) - 1   # crossings per axis a row walk can count (a 100 km ray at 0.1 m)
_DONE = 3 * COUNT_BITS                   # bit of the carried word: the row is finished
_LAST = _DONE + 1                        # 2 bits: the axis that entered the current voxel (3: none)
LAST_ROW = 1 << 30                       # kend of a ray's last row: it ends where the ray does


def split_rays_np(key_start, key_end, width: int, direction=None, valid=None):
    """Per ray [N]: (dominant axis A, A crossings per row K, number of rows), int64; see `plan_rows_np`.
    direction: optional [N, 3] float end - start (m) of the rays as walked, for the tighter bound on K.
    valid: optional [N] bool; a ray that is not valid gets no rows (whatever its keys; its A and K mean nothing)."""
    ks, ke = np.asarray(key_start), np.asarray(key_end)
    # per-column arithmetic: numpy's reductions over a minor axis of 3 (and its fancy indexing of [N, 3] rows)
    # cost ~10x more
    d0, d1, d2 = (np.abs(ke[:, a].astype(np.int64) - ks[:, a]) for a in range(3))
    if valid is not None:
        d0, d1, d2 = (np.where(valid, d, 0) for d in (d0, d1, d2))
    DA = np.maximum(np.maximum(d0, d1), d2)
    assert not len(DA) or DA.max() <= MAX_AXIS_STEPS, "rays beyond MAX_AXIS_STEPS are rejected by the driver"
    A = np.where((d0 >= d1) & (d0 >= d2), 0, np.where(d1 >= d2, 1, 2))      # np.argmax's tie order
    E = d0 + d1 + d2
    r = (E - DA + 2) / np.maximum(DA - 1, 1)
    if direction is not None:
        d = np.asarray(direction, np.float64)
        e0, e1, e2 = np.abs(d[:, 0]), np.abs(d[:, 1]), np.abs(d[:, 2])
        dA = np.where(A == 0, e0, np.where(A == 1, e1, e2))
        rho = (e0 + e1 + e2 - dA) / np.maximum(dA, 1e-300)
        # rho = dt_A / dt_b + dt_A / dt_c exactly; the margin covers the rounding of the walk's crossing ranges
        r = np.minimum(r, np.where(dA > 0, rho * (1.0 + 1e-6) + 1e-6, np.inf))
    K = np.maximum(1, np.floor((width - 2) / (1.0 + r))).astype(np.int64)
    nrows = np.where(E + 1 <= width, 1, DA // K + 1)
    if valid is not None:
        nrows = np.where(valid, nrows, 0)
    return A, K, nrows


def rows_per_ray_np(key_start, key_end, width: int, direction=None) -> np.ndarray:
    """[N] int64: the rows `plan_rows_np` cuts each ray into."""
    return split_rays_np(key_start, key_end, width, direction)[2]


def plan_rows_np(key_start, key_end, width: int, split=None, direction=None, valid=None):
    """Cut rays into rows of at most `width` visits (host numpy).

    key_start, key_end: [N, 3] int voxel keys (or split: their `split_rays_np`, computed once); direction:
    optional [N, 3] end - start (m); valid: optional [N] bool (rays without rows). Returns (ray [R] int64: the
    ray of each row, rows in ray order; axis [R] int32: the ray's dominant axis A; kbeg, kend [R] int32: the row
    holds the visits whose A step count c_A is in [kbeg, kend)).
    K (A crossings per row) bounds a row's visits: a row spans at most K dt_A of range, in which the axis b
    crosses at most K dt_A / dt_b + 1 faces, so a row has at most K (1 + r) + 2 visits with r = dt_A / dt_b +
    dt_A / dt_c = (|d_b| + |d_c|) / |d_A| for the ray's direction d, and K = floor((width - 2) / (1 + r)) keeps
    it within `width` (forest rays fill ~80 % of the slots). Without the direction, r is bounded from the keys,
    dt_A / dt_b = |d_b| / |d_A| < (D_b + 1) / (D_A - 1) (a few % more rows). A ray with at most `width` slots is
    one row.
    """
    A, K, nrows = split_rays_np(key_start, key_end, width, direction, valid) if split is None else split
    ray = np.repeat(np.arange(len(A)), nrows)
    i = np.arange(len(ray)) - np.repeat(np.cumsum(nrows) - nrows, nrows)
    kr = K[ray]
    kbeg = i * kr
    kend = np.where(i == nrows[ray] - 1, LAST_ROW, (i + 1) * kr)
    return ray, A[ray].astype(np.int32), kbeg.astype(np.int32), kend.astype(np.int32)


def ray_geometry(start, end, key_start, key_end, resolution: float, region_dim: int):
    """The part of the row walk's set-up that depends on the ray only (traceable): computed once per ray and
    gathered for each of its rows. start, end: [3, N] float64 m; key_start, key_end: [3, N] int32.
    Returns (length [N] float64, has_len [N] bool, t0, dt [3, N] float64, sd [3, N] int32 (`walk._geometry`),
    envelope [N] bool: the merge placement is exact for seeds on this ray (`walk.merge_envelope_ok`))."""
    length, has_len, t0, dt, sd = _geometry(start, end, key_start, resolution, region_dim, ax=0)
    envelope = merge_envelope_ok(t0, dt, key_end - key_start, sd, has_len, jnp.ones(length.shape, bool), ax=0)
    return length, has_len, t0, dt, sd, envelope


def walk_rows(geometry, key_start, key_end, axis, kbeg, kend, width: int, exclude_start, exclude_end, ray_valid,
              emit):
    """Walk R segment rows (traceable, for use inside jitted ops).

    geometry: `ray_geometry` of each row's ray ([R] / [3, R] per-axis arrays); key_start, key_end: [3, R]
    int32; axis, kbeg, kend: [R] int32 (`plan_rows_np`); exclude_start, exclude_end, ray_valid: [R] bool;
    width: static.
    emit(kx, ky, kz, enter, exit, valid) -> ONE [R] array per step (keys int32, ranges float64 m, valid bool;
    several outputs would make XLA compute the step once per output).
    Returns (out [W, R]: emit's value at each step, slot-major; overflow [R] bool: a valid row with more than
    W visits; ok [] bool: every seeded row is inside the merge placement's envelope -- else the seeds, and so
    those rows, are unreliable and the caller must redo their rays unseeded).
    """
    length, has_len, t0, dt, sd, envelope = geometry
    delta = key_end - key_start
    D = jnp.abs(delta)
    E = reduce3(jnp.add, D, ax=0)
    stuck = exclude_start & (E == 0)     # OHM's ExcludeStartVoxel step off K0 == K1: one visit of K1 entered at inf
    seeded = kbeg > 0
    needs_seed = ray_valid & seeded & (E > 0)
    ok = jnp.all(envelope | ~needs_seed)

    def pick_a(v):
        return jnp.where(axis == 0, v[0], jnp.where(axis == 1, v[1], v[2]))

    tau = _event_time(pick_a(t0), pick_a(dt), jnp.maximum(kbeg - 1, 0))
    # the counts after event (A, kbeg - 1): the merge placement for one event per row
    seed = _merge_counts(tau[:, None], axis[:, None], jnp.maximum(kbeg - 1, 0)[:, None], t0.T, dt.T, D.T, has_len)
    c0 = [jnp.where(seeded, c[:, 0], 0).astype(jnp.int64) for c in seed]
    word = c0[0] | (c0[1] << COUNT_BITS) | (c0[2] << 2 * COUNT_BITS) | \
        jnp.where(ray_valid, 0, 1 << _DONE).astype(jnp.int64) | \
        (jnp.where(seeded, axis, 3).astype(jnp.int64) << _LAST)
    skip_first = ~seeded & exclude_start & ~stuck
    mask = (1 << COUNT_BITS) - 1

    def body(w, j):
        done = ((w >> _DONE) & 1) != 0
        last = ((w >> _LAST) & 3).astype(jnp.int32)
        c = [((w >> (COUNT_BITS * b)) & mask).astype(jnp.int32) for b in range(3)]
        tn = [jnp.where(c[b] < D[b], _event_time(t0[b], dt[b], c[b]), _INF) for b in range(3)]
        at_end = (c[0] == D[0]) & (c[1] == D[1]) & (c[2] == D[2])
        lt01 = tn[0] < tn[1]
        t01 = jnp.where(lt01, tn[0], tn[1])
        lt2 = t01 < tn[2]
        step = jnp.where(lt2, jnp.where(lt01, 0, 1), 2)          # ties to the higher axis, as `walk._select`
        exit_ = jnp.where(at_end, length, jnp.where(lt2, t01, tn[2]))

        def pick(v):
            return jnp.where(last == 0, v[0], jnp.where(last == 1, v[1], v[2]))

        enter = jnp.where(last == 3, 0.0, _event_time(pick(t0), pick(dt), jnp.maximum(pick(c) - 1, 0)))
        enter = jnp.where(stuck & (j == 0), _INF, enter)
        valid = ~done & ~(exclude_end & at_end) & ~((j == 0) & skip_first)
        out = emit(key_start[0] + sd[0] * c[0], key_start[1] + sd[1] * c[1], key_start[2] + sd[2] * c[2], enter,
                   exit_, valid)
        c_a = pick_a(c)
        finish = done | at_end | ((step == axis) & (c_a + 1 >= kend))
        stepped = (w + jnp.left_shift(jnp.int64(1), (COUNT_BITS * step).astype(jnp.int64))) & ~(3 << _LAST) | \
            (step.astype(jnp.int64) << _LAST)
        w = jnp.where(finish, w | (1 << _DONE), stepped)
        return w, out

    w, out = lax.scan(body, word, jnp.arange(width, dtype=jnp.int32))
    return out, (((w >> _DONE) & 1) == 0) & ray_valid, ok

