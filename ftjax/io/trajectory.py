"""Sensor trajectories: reading ohmpop-style trajectory text files and interpolating poses at point times.

File format (`read_trajectory_txt`), one pose a line:

    time x y z [qx qy qz qw]

* separators: whitespace or commas (mixed is fine);
* `#` starts a comment (whole line or the rest of a line); blank lines are ignored;
* an optional header line (the first non-comment line whose first field is not a number), e.g.
  `%time x y z qx qy qz qw` or `time,x,y,z`. When every header name is one ftjax knows (time names:
  time/timestamp/t/gps_time/gpstime/stamp; `x y z`; `qx qy qz qw`, also written `rx ry rz rw` or
  `q.x ...`), columns are taken by name, so a header such as `time x y z qw qx qy qz` is read correctly.
  Otherwise the columns are positional and the header must have as many names as the data has columns;
* units: time in s, positions in m, quaternions `(x, y, z, w)`; without quaternion columns the
  orientation is the identity (ohmpop itself only reads `time x y z`).

Errors (`InputError`) name the file and line: wrong column count, non-numeric or NaN/Inf values, times not
strictly increasing (duplicates included), fewer than 2 poses, zero or non-unit quaternions (norm off by more
than `QUAT_NORM_TOL`; accepted ones are renormalised).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.io.rotations import IDENTITY, quat_normalize, quat_rotate, slerp

#: a quaternion whose norm is further than this from 1 is an error (it is not a rotation, or a column is wrong);
#: closer ones (files printed with few digits) are renormalised
QUAT_NORM_TOL = 1e-3

_TIME_NAMES = ("time", "timestamp", "t", "gps_time", "gpstime", "stamp", "sec", "secs")
_NAME_ALIASES = {
    **{n: "time" for n in _TIME_NAMES},
    "x": "x", "y": "y", "z": "z", "px": "x", "py": "y", "pz": "z",
    "pos_x": "x", "pos_y": "y", "pos_z": "z", "position_x": "x", "position_y": "y", "position_z": "z",
    "qx": "qx", "qy": "qy", "qz": "qz", "qw": "qw", "rx": "qx", "ry": "qy", "rz": "qz", "rw": "qw",
    "q.x": "qx", "q.y": "qy", "q.z": "qz", "q.w": "qw", "q_x": "qx", "q_y": "qy", "q_z": "qz", "q_w": "qw",
    "quat_x": "qx", "quat_y": "qy", "quat_z": "qz", "quat_w": "qw",
    "orientation_x": "qx", "orientation_y": "qy", "orientation_z": "qz", "orientation_w": "qw",
}
_SPLIT = re.compile(r"[\s,]+")


@dataclass(frozen=True)
class Trajectory:
    """A time-stamped sequence of sensor poses in the world (map) frame.

    times:     [T] float64, s, strictly increasing, T >= 2.
    positions: [T, 3] float64, m.
    quats:     [T, 4] float64, unit (x, y, z, w), sensor -> world rotation; identity when the source had none.
    source:    what to call this trajectory in error messages (usually the file path).
    """

    times: np.ndarray
    positions: np.ndarray
    quats: np.ndarray | None = None
    source: str = "trajectory"

    def __post_init__(self):
        t = np.ascontiguousarray(self.times, np.float64).reshape(-1)
        n = len(t)
        p = np.ascontiguousarray(self.positions, np.float64)
        q = (np.tile(IDENTITY, (n, 1)) if self.quats is None
             else np.ascontiguousarray(self.quats, np.float64))
        if p.shape != (n, 3) or q.shape != (n, 4):
            raise InputError(f"{self.source}: trajectory arrays disagree: times {t.shape}, positions {p.shape}, "
                             f"quats {q.shape} (expected [T], [T, 3], [T, 4])")
        if n < 2:
            raise InputError(f"{self.source}: a trajectory needs at least 2 poses to interpolate, got {n}")
        for name, a in (("times", t), ("positions", p), ("quats", q)):
            bad = ~np.isfinite(a).reshape(n, -1).all(axis=1)
            if bad.any():
                raise InputError(f"{self.source}: pose {int(np.argmax(bad))} has a NaN/Inf value in {name}")
        step = np.diff(t)
        if (step <= 0).any():
            i = int(np.argmax(step <= 0)) + 1
            raise InputError(f"{self.source}: times must be strictly increasing, but pose {i} has time {t[i]!r} "
                             f"after {t[i - 1]!r}")
        norm = np.linalg.norm(q, axis=1)
        bad = np.abs(norm - 1.0) > QUAT_NORM_TOL
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{self.source}: pose {i} has a quaternion of norm {norm[i]:.6g}, not a unit "
                             f"quaternion (x, y, z, w); check the column order")
        for name, a in (("times", t), ("positions", p), ("quats", quat_normalize(q))):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.times)

    @property
    def span(self) -> tuple[float, float]:
        """(first time, last time), s."""
        return float(self.times[0]), float(self.times[-1])

    def in_span(self, t: np.ndarray, extrapolate: float = 0.0) -> np.ndarray:
        """t: [N] float64, s -> [N] bool: inside [times[0] - extrapolate, times[-1] + extrapolate]."""
        t = np.asarray(t, np.float64)
        return (t >= self.times[0] - extrapolate) & (t <= self.times[-1] + extrapolate)

    def interpolate(self, t: np.ndarray, source: str = "points", extrapolate: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Poses at times t: positions linearly, orientations by SLERP (shortest arc, normalised).

        t: [N] float64, s. Returns positions [N, 3] float64 m, quats [N, 4] float64 (x, y, z, w).
        `source` names the caller's data in the error. Times more than `extrapolate` seconds outside the
        trajectory's span raise InputError (count, first offender, span); times within that tolerance are
        extrapolated along the first / last segment. A time equal to a pose's time gives exactly that pose.
        """
        t = np.asarray(t, np.float64).reshape(-1)
        if not np.isfinite(t).all():
            i = int(np.argmax(~np.isfinite(t)))
            raise InputError(f"{source}: point {i} has a non-finite time {t[i]!r}")
        ok = self.in_span(t, extrapolate)
        if not ok.all():
            bad = np.flatnonzero(~ok)
            t0, t1 = self.span
            raise InputError(
                f"{source}: {len(bad)} of {len(t)} times lie outside the trajectory {self.source} "
                f"(span {t0!r} .. {t1!r} s, tolerance {extrapolate} s); first is point {bad[0]} at {t[bad[0]]!r} s. "
                f"Use a trajectory that covers the cloud, or drop/reject those points")
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        t0 = self.times[i]
        a = (t - t0) / (self.times[i + 1] - t0)
        p0 = self.positions[i]
        pos = p0 + a[:, None] * (self.positions[i + 1] - p0)
        quat = slerp(self.quats[i], self.quats[i + 1], a)
        return pos, quat

    def transform_points(self, t: np.ndarray, points_sensor: np.ndarray, source: str = "points",
                         extrapolate: float = 0.0) -> np.ndarray:
        """De-skew: each point gets the pose at its own time. t: [N] s, points_sensor: [N, 3] m -> [N, 3] m world."""
        pts = np.asarray(points_sensor, np.float64).reshape(-1, 3)
        pos, quat = self.interpolate(t, source=source, extrapolate=extrapolate)
        return pos + quat_rotate(quat, pts)


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _header_columns(names: list[str], path: str, lineno: int) -> dict[str, int] | None:
    """Column index per canonical name when every header name is known; None for a positional header."""
    canon = [_NAME_ALIASES.get(n.lower().lstrip("%#").strip()) for n in names]
    if any(c is None for c in canon):
        return None
    cols: dict[str, int] = {}
    for j, c in enumerate(canon):
        if c in cols:
            raise InputError(f"{path}:{lineno}: header names column '{c}' twice ({names})")
        cols[c] = j
    missing = [c for c in ("time", "x", "y", "z") if c not in cols]
    if missing:
        raise InputError(f"{path}:{lineno}: header {names} lacks column(s) {missing}; a trajectory needs "
                         f"time x y z [qx qy qz qw]")
    q = [c for c in ("qx", "qy", "qz", "qw") if c in cols]
    if q and len(q) != 4:
        raise InputError(f"{path}:{lineno}: header {names} has quaternion column(s) {q} but not all of "
                         f"qx qy qz qw")
    return cols


def read_trajectory_txt(path: str | Path) -> Trajectory:
    """Read a `time x y z [qx qy qz qw]` trajectory text file (format in the module docstring).

    Returns a Trajectory with source = the path. Raises InputError naming the file and line on bad input.
    """
    path = str(path)
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError as e:
        raise InputError(f"{path}: cannot read the trajectory file ({e.strerror})") from None

    rows: list[list[str]] = []
    linenos: list[int] = []
    header: list[str] | None = None
    header_line = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        toks = [x for x in _SPLIT.split(line) if x]
        if not rows and header is None and not _is_number(toks[0]):
            header, header_line = toks, lineno
            continue
        rows.append(toks)
        linenos.append(lineno)

    if len(rows) < 2:
        raise InputError(f"{path}: a trajectory needs at least 2 poses (lines `time x y z [qx qy qz qw]`), "
                         f"found {len(rows)}")

    cols = _header_columns(header, path, header_line) if header is not None else None
    if cols is not None:
        ncol = len(header)
    elif header is not None:
        ncol = len(header)
        if ncol not in (4, 8):
            raise InputError(f"{path}:{header_line}: header has {ncol} names {header}; expected 4 "
                             f"(time x y z) or 8 (time x y z qx qy qz qw), or use known column names")
    else:
        ncol = len(rows[0])
    if cols is None:
        if ncol not in (4, 8):
            raise InputError(f"{path}:{linenos[0]}: {ncol} columns; a trajectory line is `time x y z` (4) or "
                             f"`time x y z qx qy qz qw` (8)")
        cols = dict(zip(("time", "x", "y", "z", "qx", "qy", "qz", "qw"), range(ncol)))

    lens = np.fromiter((len(r) for r in rows), np.int64, len(rows))
    if (lens != ncol).any():
        k = int(np.argmax(lens != ncol))
        raise InputError(f"{path}:{linenos[k]}: {lens[k]} columns, expected {ncol} like the "
                         f"{'header' if header is not None else 'first line'}")
    flat = [tok for r in rows for tok in r]
    try:
        data = np.array(flat, dtype=np.float64).reshape(len(rows), ncol)
    except ValueError:
        for k, r in enumerate(rows):  # only on error: find the offending line
            for j, tok in enumerate(r):
                if not _is_number(tok):
                    raise InputError(f"{path}:{linenos[k]}: column {j + 1} is '{tok}', not a number") from None
        raise
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(f"{path}:{linenos[k]}: NaN or Inf value in `{' '.join(rows[k])}`")

    t = data[:, cols["time"]]
    step = np.diff(t)
    if (step <= 0).any():
        k = int(np.argmax(step <= 0)) + 1
        what = "repeats" if step[k - 1] == 0 else "goes back from"
        raise InputError(f"{path}:{linenos[k]}: time {rows[k][cols['time']]} {what} the previous pose's time "
                         f"{rows[k - 1][cols['time']]} (line {linenos[k - 1]}); times must be strictly increasing")
    pos = data[:, [cols["x"], cols["y"], cols["z"]]]
    quat = None
    if "qx" in cols:
        quat = data[:, [cols["qx"], cols["qy"], cols["qz"], cols["qw"]]]
        norm = np.linalg.norm(quat, axis=1)
        badq = np.abs(norm - 1.0) > QUAT_NORM_TOL
        if badq.any():
            k = int(np.argmax(badq))
            kind = "a zero quaternion" if norm[k] == 0 else f"a quaternion of norm {norm[k]:.6g}"
            raise InputError(f"{path}:{linenos[k]}: {kind}; orientation columns must be a unit quaternion "
                             f"qx qy qz qw (check the column order, or give a header naming the columns)")
    return Trajectory(t, pos, quat, source=path)


def write_trajectory_txt(path: str | Path, traj: Trajectory, header: bool = True) -> None:
    """Write `time x y z qx qy qz qw` lines (%.17g: float64 round-trips exactly)."""
    data = np.concatenate([traj.times[:, None], traj.positions, traj.quats], axis=1)
    with open(path, "w", encoding="utf-8") as f:
        if header:
            f.write("%time x y z qx qy qz qw\n")
        np.savetxt(f, data, fmt="%.17g")
