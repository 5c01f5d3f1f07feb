"""PLY cloud + trajectory -> rays, following ohmpop (`ohmpopcpu cloud.ply traj.txt --ndt=tm`) conventions.

So that a user gets the same map from the same files as with OHM's `ohmpop`:

* points are in the world frame; a point's ray starts at the trajectory **position** interpolated linearly at
  the point's time (ohmpop uses positions only; the trajectory's orientations do not enter);
* a point with return_number > 0 is a secondary return: its ray starts at the **previous point** of the file
  (OHM `SlamCloudLoader`), whatever that point's return number;
* when return numbers are in use, every ray (primary too) is integrated with exclude-origin
  (`OhmAppCpu::processBatch`); `PlyCloudRays.uses_return_numbers` tells the caller to set that;
* rays go to the mapper in file order.

PLY fields (names case-insensitive; the first alias present wins):
  x, y, z (required, world frame, m);
  time: gps_time, gpstime, internal_time, internaltime, offset_time, offsettime, timestamp, time (OHM's list),
    then `t` (required, s, same clock as the trajectory);
  intensity (optional, 0 when absent);
  return number: returnnumber, return_number, returnnum, return_num (OHM's list), then `returns`. Any
    numeric type; a value > 0 means a secondary return. (OHM scales a float-typed return number by 255 before
    rounding; either way only "> 0" matters.)

Decisions where ohmpop is silent or unsafe (documented, tested):
* a point outside the trajectory's time span (beyond `extrapolate` seconds) is **rejected and counted**, not
  given a stale origin as ohmpop's streaming loader does; if every point is rejected that is an InputError;
* a point with a NaN/Inf coordinate or time is rejected and counted (OHM's `goodRayFilter` drops NaN rays);
* a secondary return with no previous point (the first point of the file) is rejected and counted;
* `return_number="auto"` numbers consecutive points with identical timestamps 0, 1, 2, ... (ohmpop
  `--return_number auto`); `"none"` ignores the field; `"file"` (default) uses the field when present.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ftjax.errors import InputError
from ftjax.io.ply import read_ply, read_ply_header
from ftjax.io.trajectory import Trajectory, read_trajectory_txt
from ftjax.mapping.rays import RayBatch

TIME_FIELDS = ("gps_time", "gpstime", "internal_time", "internaltime", "offset_time", "offsettime", "timestamp",
               "time", "t")
RETURN_NUMBER_FIELDS = ("returnnumber", "return_number", "returnnum", "return_num", "returns")
INTENSITY_FIELDS = ("intensity",)
DEFAULT_BATCH = 1 << 16


@dataclass
class RayStats:
    """Counts over the points converted so far (mutable: updated batch by batch)."""

    points: int = 0
    rays: int = 0
    secondary: int = 0
    rejected_out_of_span: int = 0
    rejected_nonfinite: int = 0
    rejected_orphan_secondary: int = 0
    first_rejected: list = field(default_factory=list)  # (point index, reason), at most 10

    @property
    def rejected(self) -> int:
        return self.rejected_out_of_span + self.rejected_nonfinite + self.rejected_orphan_secondary

    def as_dict(self) -> dict:
        return {"points": self.points, "rays": self.rays, "secondary": self.secondary, "rejected": self.rejected,
                "rejected_out_of_span": self.rejected_out_of_span, "rejected_nonfinite": self.rejected_nonfinite,
                "rejected_orphan_secondary": self.rejected_orphan_secondary}


def _find_field(names: tuple, present: list[str]) -> str | None:
    lower = {p.lower(): p for p in present}
    return next((lower[n] for n in names if n in lower), None)


def auto_return_numbers(times: np.ndarray, prev_time: float | None = None, prev_rn: int = 0) -> np.ndarray:
    """Return numbers from repeated timestamps: the k-th consecutive point with the same time gets k (0-based),
    capped at 255. times: [N] float64; prev_time / prev_rn carry the run across batch boundaries -> [N] uint8."""
    t = np.asarray(times, np.float64)
    n = len(t)
    if n == 0:
        return np.zeros(0, np.uint8)
    prev = np.concatenate([[np.nan if prev_time is None else prev_time], t[:-1]])
    same = t == prev
    idx = np.arange(n)
    start = np.maximum.accumulate(np.where(same, -1, idx))
    rn = np.where(start >= 0, idx - start, prev_rn + 1 + idx)
    return np.minimum(rn, 255).astype(np.uint8)


def points_to_rays(points: np.ndarray, times: np.ndarray, intensity: np.ndarray | None,
                   return_number: np.ndarray | None, traj: Trajectory, prev_point: np.ndarray | None = None,
                   extrapolate: float = 0.0, stats: RayStats | None = None, index_offset: int = 0) -> RayBatch:
    """Rays for a block of world-frame points in file order (ohmpop conventions, module docstring).

    points: [N, 3] float64 m; times: [N] float64 s; intensity: [N] or None; return_number: [N] or None;
    prev_point: [3] the point just before this block in the file (None at the file's start), for a secondary
    return at index 0. Rejected points are dropped and counted in `stats` (point indices offset by
    `index_offset`). Returns the accepted rays with `time` set.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    t = np.asarray(times, np.float64).reshape(-1)
    n = len(pts)
    inten = np.zeros(n, np.float32) if intensity is None else np.asarray(intensity, np.float32).reshape(n)
    rn = (np.zeros(n, np.uint8) if return_number is None
          else np.minimum(np.round(np.nan_to_num(np.asarray(return_number, np.float64), nan=0.0)), 255)
          .clip(0).astype(np.uint8).reshape(n))
    stats = RayStats() if stats is None else stats

    finite_t = np.isfinite(t)
    in_span = finite_t & traj.in_span(np.where(finite_t, t, traj.times[0]), extrapolate)
    origins = np.empty_like(pts)
    pos, _ = traj.interpolate(np.where(in_span, t, traj.times[0]), extrapolate=extrapolate)
    origins[:] = pos
    secondary = rn > 0
    if secondary.any():
        before = np.concatenate([np.full((1, 3), np.nan) if prev_point is None
                                 else np.asarray(prev_point, np.float64).reshape(1, 3), pts[:-1]])
        origins[secondary] = before[secondary]
    orphan = secondary & ~np.isfinite(origins).all(axis=1) & (np.arange(n) == 0) & (prev_point is None)
    nonfinite = ~orphan & ~(finite_t & np.isfinite(pts).all(axis=1) & np.isfinite(origins).all(axis=1))
    out_of_span = finite_t & ~in_span & ~orphan & ~nonfinite
    keep = ~(orphan | nonfinite | out_of_span)

    stats.points += n
    stats.rays += int(keep.sum())
    stats.secondary += int((keep & secondary).sum())
    stats.rejected_out_of_span += int(out_of_span.sum())
    stats.rejected_nonfinite += int(nonfinite.sum())
    stats.rejected_orphan_secondary += int(orphan.sum())
    if len(stats.first_rejected) < 10 and not keep.all():
        for i in np.flatnonzero(~keep)[:10 - len(stats.first_rejected)]:
            why = ("outside the trajectory's time span" if out_of_span[i] else
                   "secondary return with no previous point" if orphan[i] else "NaN/Inf coordinate or time")
            stats.first_rejected.append((index_offset + int(i), why))
    return RayBatch(origins[keep], pts[keep], inten[keep], rn[keep], t[keep])


class PlyCloudRays:
    """Stream a PLY cloud + trajectory as ray batches (bounded memory: binary PLYs are memory-mapped and read
    slice by slice).

    cloud: PLY path; trajectory: a Trajectory or a trajectory text path; return_number: 'file' | 'auto' | 'none';
    extrapolate: s of tolerance beyond the trajectory's span. Field and header errors are raised here, before
    any map work. `stats` accumulates as `ray_batches` is consumed.
    """

    def __init__(self, cloud: str | Path, trajectory: Trajectory | str | Path, return_number: str = "file",
                 extrapolate: float = 0.0):
        self.path = str(cloud)
        if return_number not in ("file", "auto", "none"):
            raise InputError(f"return_number must be 'file', 'auto' or 'none', got {return_number!r}")
        self.traj = trajectory if isinstance(trajectory, Trajectory) else read_trajectory_txt(trajectory)
        self.header = read_ply_header(self.path)
        self.vertices = read_ply(self.path)
        names = list(self.vertices.dtype.names)
        missing = [c for c in "xyz" if _find_field((c,), names) is None]
        if missing:
            raise InputError(f"{self.path}: PLY vertex has no field(s) {missing} (fields: {names}); points need "
                             f"x, y, z in the world frame")
        self.xyz = [_find_field((c,), names) for c in "xyz"]
        self.time_field = _find_field(TIME_FIELDS, names)
        if self.time_field is None:
            raise InputError(f"{self.path}: PLY vertex has no time field (fields: {names}); ohmpop needs a per-point "
                             f"time, one of {list(TIME_FIELDS)}, on the trajectory's clock")
        self.intensity_field = _find_field(INTENSITY_FIELDS, names)
        rn_field = _find_field(RETURN_NUMBER_FIELDS, names)
        self.return_number_mode = return_number
        self.return_number_field = rn_field if return_number == "file" else None
        self.extrapolate = float(extrapolate)
        self.stats = RayStats()
        self.time_range = self._time_range()
        t0, t1 = self.traj.span
        lo, hi = self.time_range
        if len(self) and (np.isnan(lo) or hi < t0 - self.extrapolate or lo > t1 + self.extrapolate):
            raise InputError(f"{self.path}: none of its {len(self)} points could be used: their times "
                             f"('{self.time_field}') span {lo!r} .. {hi!r} s, the trajectory {self.traj.source} "
                             f"{t0!r} .. {t1!r} s; check that the cloud and the trajectory share a clock")

    def _time_range(self) -> tuple[float, float]:
        """(min, max) finite point time, s, in one pass over the time column (NaN, NaN if none)."""
        lo, hi = np.inf, -np.inf
        for start in range(0, len(self.vertices), 1 << 20):
            t = np.asarray(self.vertices[self.time_field][start:start + (1 << 20)], np.float64)
            t = t[np.isfinite(t)]
            if len(t):
                lo, hi = min(lo, float(t.min())), max(hi, float(t.max()))
        return (lo, hi) if lo <= hi else (float("nan"), float("nan"))

    def __len__(self) -> int:
        return len(self.vertices)

    @property
    def uses_return_numbers(self) -> bool:
        """True when rays carry return numbers: ohmpop then sets exclude-origin on every ray."""
        return self.return_number_field is not None or self.return_number_mode == "auto"

    def describe(self) -> str:
        t0, t1 = self.traj.span
        rn = (f"return numbers from '{self.return_number_field}'" if self.return_number_field else
              "return numbers from repeated timestamps" if self.return_number_mode == "auto" else "no return numbers")
        return (f"{self.path}: {len(self)} points ({self.header.format}), time '{self.time_field}' "
                f"{self.time_range[0]:.6f} .. {self.time_range[1]:.6f} s, "
                f"intensity {repr(self.intensity_field) if self.intensity_field else 'absent'}, {rn}; "
                f"trajectory {self.traj.source}: {len(self.traj)} poses over {t0:.6f} .. {t1:.6f} s")

    def ray_batches(self, max_rays: int = DEFAULT_BATCH) -> Iterator[RayBatch]:
        """Yield RayBatch of at most max_rays rays, in file order; updates self.stats. Raises InputError at
        the end if no point at all could be used."""
        v = self.vertices
        prev_point = None
        prev_t, prev_rn = None, 0
        for start in range(0, len(v), max_rays):
            block = np.asarray(v[start:start + max_rays])  # reads this slice only
            pts = np.stack([block[c].astype(np.float64) for c in self.xyz], axis=1)
            t = block[self.time_field].astype(np.float64)
            inten = block[self.intensity_field] if self.intensity_field else None
            if self.return_number_mode == "auto":
                rn = auto_return_numbers(t, prev_t, prev_rn)
                prev_t, prev_rn = float(t[-1]), int(rn[-1])
            elif self.return_number_field:
                rn = block[self.return_number_field]
            else:
                rn = None
            rays = points_to_rays(pts, t, inten, rn, self.traj, prev_point, self.extrapolate, self.stats, start)
            prev_point = pts[-1]
            if len(rays):
                yield rays
        if self.stats.points and not self.stats.rays:
            t0, t1 = self.traj.span
            raise InputError(f"{self.path}: none of its {self.stats.points} points could be used "
                             f"({self.stats.rejected_out_of_span} outside the trajectory {self.traj.source}'s time "
                             f"span {t0!r} .. {t1!r} s, {self.stats.rejected_nonfinite} NaN/Inf, "
                             f"{self.stats.rejected_orphan_secondary} orphan secondary); check that the cloud "
                             f"and the trajectory share a clock")
