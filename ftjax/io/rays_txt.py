"""Ray text files: one ray a line, `ox oy oz sx sy sz intensity return_number` (the golden-data format).

* origin and sample in the world frame, m; intensity in sensor units; return_number 0 for a primary return,
  >0 for a secondary one. As in `../shared/data/ohm_golden/rays.txt`, a secondary ray's origin is written in
  the file (it is the primary sample): it is used as given, not recomputed.
* 6 columns (no intensity, no return number: both 0) and 7 columns (no return number) are also accepted.
* separators: whitespace or commas; `#` comments and blank lines are ignored.
* a ray with a NaN/Inf origin or sample is not an error: like OHM's `goodRayFilter` it is rejected and counted
  (`RaysTxt.rejected`, with the first offending lines), so the map is what OHM would build from the file.
  A NaN/Inf intensity, or a return number that is not an integer in [0, 255], is an error naming the line.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.mapping.rays import RayBatch

_SPLIT = re.compile(r"[\s,]+")


@dataclass(frozen=True)
class RaysTxt:
    """What `read_rays_txt` found. rays: the accepted rays in file order; rejected: number of rays dropped for a
    non-finite origin/sample; rejected_lines: up to the first 10 of their line numbers (1-based)."""

    rays: RayBatch
    rejected: int
    rejected_lines: list
    path: str


def _rows(path: str) -> tuple[list[list[str]], list[int]]:
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError as e:
        raise InputError(f"{path}: cannot read the rays file ({e.strerror})") from None
    rows, linenos = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if line:
            rows.append([x for x in _SPLIT.split(line) if x])
            linenos.append(lineno)
    return rows, linenos


def read_rays_txt(path: str | Path) -> RaysTxt:
    """Read a rays text file (format in the module docstring). Raises InputError naming the file and line."""
    path = str(path)
    rows, linenos = _rows(path)
    if not rows:
        raise InputError(f"{path}: no rays (expected lines `ox oy oz sx sy sz intensity return_number`)")
    ncol = len(rows[0])
    if ncol not in (6, 7, 8):
        raise InputError(f"{path}:{linenos[0]}: {ncol} columns; a ray line is `ox oy oz sx sy sz intensity "
                         f"return_number` (8; 6 or 7 when intensity / return number are absent)")
    lens = np.fromiter((len(r) for r in rows), np.int64, len(rows))
    if (lens != ncol).any():
        k = int(np.argmax(lens != ncol))
        raise InputError(f"{path}:{linenos[k]}: {lens[k]} columns, expected {ncol} like line {linenos[0]}")
    try:
        data = np.array([tok for r in rows for tok in r], dtype=np.float64).reshape(len(rows), ncol)
    except ValueError:
        for k, r in enumerate(rows):  # only on error: find the offending line
            for j, tok in enumerate(r):
                try:
                    float(tok)
                except ValueError:
                    raise InputError(f"{path}:{linenos[k]}: column {j + 1} is '{tok}', not a number") from None
        raise
    lines = np.asarray(linenos)
    if ncol >= 7:
        bad = ~np.isfinite(data[:, 6])
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{path}:{linenos[k]}: intensity (column 7) is {rows[k][6]}, not a finite number")
    if ncol == 8:
        rn = data[:, 7]
        bad = ~((rn >= 0) & (rn <= 255) & (rn == np.round(rn)))
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{path}:{linenos[k]}: return_number (column 8) is {rows[k][7]}; it must be an "
                             f"integer 0..255 (0 = primary return)")
    good = np.isfinite(data[:, :6]).all(axis=1)
    rejected_lines = lines[~good][:10].tolist()
    data = data[good]
    n = len(data)
    rays = RayBatch(origins=data[:, 0:3], samples=data[:, 3:6],
                    intensity=data[:, 6].astype(np.float32) if ncol >= 7 else np.zeros(n, np.float32),
                    return_number=data[:, 7].astype(np.uint8) if ncol == 8 else np.zeros(n, np.uint8))
    return RaysTxt(rays, int((~good).sum()), rejected_lines, path)


def write_rays_txt(path: str | Path, rays: RayBatch) -> None:
    """Write rays in the 8-column format (%.17g coordinates round-trip float64 exactly; intensity %.9g)."""
    path = str(path)
    with open(path, "w", encoding="utf-8") as f:
        for i in range(0, len(rays), 1 << 16):
            r = rays.slice(i, i + (1 << 16))
            cols = np.empty((len(r), 8), object)
            cols[:, 0:3] = r.origins
            cols[:, 3:6] = r.samples
            cols[:, 6] = r.intensity
            cols[:, 7] = r.return_number
            np.savetxt(f, cols, fmt=["%.17g"] * 6 + ["%.9g", "%d"])
