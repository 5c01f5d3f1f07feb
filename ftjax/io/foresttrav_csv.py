"""ForestTrav dataset CSVs: the released per-scene format, the legacy class-split format, and scene folders.

Released format (`spec/learning.md` §3.1): one CSV per scene, comma-separated, one header line, one row per
voxel, 34 columns (`ftjax.features.RELEASED_COLUMNS`), always addressed *by name*: extra columns (e.g. `adj_*`)
are kept, missing ones are reported by name when someone asks for them. Files live in folders such as
`lfe_hl_v0.1/{id}_{scene_timestamp}.csv` (`scene_files`).

Legacy format (`read_legacy_dataset`): a folder with `semantic_cloud_class_1.csv` (NTE -> label 0) and
`semantic_cloud_class_2.csv` (TR -> label 1), written by ForestTrav's offline labeller; their `label` column is
the raw TeLabel (1 collision, 2 free, 3 unknown), kept here as `te_label`. CloudCompare exports of such clouds
use space-separated names (`mean count`, `cov xx`, `R`); `canonical_column_name` maps them to the released
names. No column is "repaired": `spec/learning.md` §9 lists legacy files whose columns are mislabelled.

Reading is numpy's C parser (`np.loadtxt`), values as float64. Writing formats each column with the shortest of
`%d`, `%.9g`, `%.12g`, `%.15g`, `%.17g` that reads back to the identical value (float32 columns: `%.9g`, which is
exact for float32), through one C-level `%` per block of rows, so a read-write round trip is lossless. Non-finite
values are written as 0 by default, as ForestTrav's exporter does (`nonfinite="keep"` writes nan/inf). Files are
written to a temporary name and renamed, so an error never leaves half a file.
"""
from __future__ import annotations

import io
import os
import re
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ftjax.errors import InputError
from ftjax.features.cloud import FeatureCloud
from ftjax.features.sets import FEATURE_COLUMNS, LABEL_COLUMNS, RELEASED_COLUMNS

#: The ForestTrav scenes by id (`spec/learning.md` §3.1); 9 is the held-out test scene.
SCENES = OrderedDict([
    (1, "2021_12_14_00_02_12Z"), (2, "2021_12_14_00_14_53Z"), (3, "2021_12_13_23_51_33Z"),
    (4, "2021_12_13_23_42_55Z"), (5, "2021_10_28_03_54_49Z"), (6, "2021_10_28_04_03_11Z"),
    (7, "2021_10_28_04_13_12Z"), (8, "2021_11_18_00_23_24Z"), (9, "2022_02_14_23_47_33Z"),
])
TRAIN_SCENES = (1, 2, 3, 4, 5, 6, 7, 8)
TEST_SCENES = (9,)
SCENES_WITHOUT_NTE = (4, 5)

COORD_COLUMNS = ("x", "y", "z")
LEGACY_FILES = (("semantic_cloud_class_1.csv", 0), ("semantic_cloud_class_2.csv", 1))

_LEGACY_NAMES = {
    "R": "red", "G": "green", "B": "blue",
    **{f"cov_{a}": f"covariance_{a}_sqrt" for a in ("xx", "xy", "xz", "yy", "yz", "zz")},
}
_SCENE_RE = re.compile(r"^(\d+)_(.+)\.csv$")


def canonical_column_name(name: str) -> str:
    """A legacy/CloudCompare column name -> the released name ('mean count' -> 'mean_count', 'cov xx' ->
    'covariance_xx_sqrt', 'R' -> 'red', 'adj cov xx' -> 'adj_covariance_xx_sqrt'). Released names pass through."""
    n = name.strip().replace(" ", "_")
    prefix = ""
    if n.startswith("adj_"):
        prefix, n = "adj_", n[4:]
    return prefix + _LEGACY_NAMES.get(n, n)


# ----------------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------------
def read_columns(path, *, canonical_names: bool = False, required=COORD_COLUMNS) -> "OrderedDict[str, np.ndarray]":
    """Every column of a ForestTrav-style CSV, by header name, in file order.

    path: CSV with one header line (comma-separated names) and numeric rows.
    canonical_names: map legacy names through `canonical_column_name`.
    required: names that must be present (InputError naming the file and the missing names otherwise).
    Returns name -> [V] float64.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, "r", encoding="utf-8-sig", newline="") as fh:
        header = fh.readline()
        body = fh.read()
    if not header.strip():
        raise InputError(f"{path}: line 1: empty header; a ForestTrav CSV starts with a line of column names "
                         f"such as {','.join(RELEASED_COLUMNS[:6])},...")
    names = [h.strip().strip('"').strip("'") for h in header.rstrip("\r\n").split(",")]
    if canonical_names:
        names = [canonical_column_name(n) for n in names]
    if any(n == "" for n in names):
        raise InputError(f"{path}: line 1: empty column name at position {names.index('') + 1}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{path}: line 1: duplicate column names {dup}; every column must be unique")
    try:
        if body.strip():
            data = np.loadtxt(io.StringIO(body), delimiter=",", dtype=np.float64, ndmin=2)
        else:
            data = np.zeros((0, len(names)))
    except ValueError as e:
        # loadtxt counts rows from the first data line; the file line is that + 2 (header is line 1)
        raise InputError(f"{path}: {e} (data rows start at line 2; every row needs {len(names)} numeric "
                         f"fields matching the header)") from None
    if data.shape[1] != len(names):
        raise InputError(f"{path}: the header names {len(names)} columns but the rows have {data.shape[1]} "
                         f"fields; fix the header or the rows")
    missing = [r for r in required if r not in names]
    if missing:
        raise InputError(f"{path}: line 1: missing column(s) {missing}; the file has {names}. A released ForestTrav "
                         f"CSV has {list(RELEASED_COLUMNS)} (legacy CloudCompare exports: use canonical_names=True "
                         f"or read_legacy_dataset)")
    return OrderedDict((n, np.ascontiguousarray(data[:, j])) for j, n in enumerate(names))


@dataclass(frozen=True)
class LabelledCloud:
    """A scene: features plus ForestTrav's per-voxel labels.

    cloud: FeatureCloud (coords = the file's x, y, z; keys = floor(xyz / voxel_size)).
    label: [V] int32, 0 NTE, 1 TR, -1 unlabelled. label_prob: [V] float32 TR probability, -1 unlabelled.
    label_obs: [V] int32, 1 = touched by LfE, 0 = hand label only. extra: other columns of the file, float64.
    """

    cloud: FeatureCloud
    label: np.ndarray
    label_prob: np.ndarray
    label_obs: np.ndarray
    extra: Mapping[str, np.ndarray]
    source: str = ""


def voxel_keys(coords: np.ndarray, voxel_size: float) -> np.ndarray:
    """[V, 3] float64 positions (m) -> [V, 3] int32 indices floor(p / voxel_size), as ForestTrav quantises."""
    return np.floor_divide(np.asarray(coords, dtype=np.float64), voxel_size).astype(np.int32)


def columns_to_cloud(columns: Mapping[str, np.ndarray], names=None, voxel_size: float = 0.1,
                     source: str = "") -> FeatureCloud:
    """FeatureCloud from named columns (x, y, z + features).

    names: feature columns to take, in that order (default: every column but x, y, z and the label columns).
    """
    if names is None:
        names = [n for n in columns if n not in COORD_COLUMNS + LABEL_COLUMNS + ("te_label",)]
    missing = [n for n in list(COORD_COLUMNS) + list(names) if n not in columns]
    if missing:
        raise InputError(f"{source or 'columns'}: missing column(s) {missing} needed for the requested features; "
                         f"available: {list(columns)}")
    coords = np.stack([np.asarray(columns[c], dtype=np.float64) for c in COORD_COLUMNS], axis=1)
    v = len(coords)
    feats = np.empty((v, len(names)), dtype=np.float32)
    for j, n in enumerate(names):
        feats[:, j] = columns[n]
    return FeatureCloud(coords=coords, keys=voxel_keys(coords, voxel_size), features=feats, names=tuple(names))


def _labelled(columns, path, features, voxel_size, require_labels) -> LabelledCloud:
    if require_labels:
        missing = [c for c in LABEL_COLUMNS if c not in columns]
        if missing:
            raise InputError(f"{path}: missing label column(s) {missing}; a labelled ForestTrav scene needs "
                             f"{list(LABEL_COLUMNS)} (pass require_labels=False for an unlabelled cloud)")
    cloud = columns_to_cloud(columns, features, voxel_size, source=str(path))
    v = len(cloud)
    label = np.asarray(columns.get("label", np.full(v, -1.0)))
    if not np.all(np.isin(label, (-1, 0, 1))):
        bad = np.unique(label[~np.isin(label, (-1, 0, 1))])[:5]
        raise InputError(f"{path}: column 'label' has values {bad.tolist()}; released labels are 0 (NTE), "
                         f"1 (TR) or -1 (unlabelled). Legacy TeLabels 1/2/3: use read_legacy_dataset")
    used = set(COORD_COLUMNS) | set(LABEL_COLUMNS) | set(cloud.names)
    return LabelledCloud(
        cloud=cloud, label=label.astype(np.int32),
        label_prob=np.asarray(columns.get("label_prob", np.full(v, -1.0)), dtype=np.float32),
        label_obs=np.asarray(columns.get("label_obs", np.zeros(v)), dtype=np.int32),
        extra=OrderedDict((k, c) for k, c in columns.items() if k not in used), source=str(path))


def read_scene_csv(path, *, features=None, voxel_size: float = 0.1, require_labels: bool = True) -> LabelledCloud:
    """A released-format scene CSV -> LabelledCloud.

    features: feature columns to load, in order (e.g. `feature_set("ohm_mr")`); default every feature column
      of the file. Missing ones raise InputError naming them.
    require_labels: a file without label/label_prob/label_obs is an error (False: label -1, prob -1, obs 0).
    """
    columns = read_columns(path)
    return _labelled(columns, path, features, voxel_size, require_labels)


def read_legacy_dataset(directory, *, features=None, voxel_size: float = 0.1) -> LabelledCloud:
    """A legacy labeller folder (semantic_cloud_class_1.csv -> label 0, ..._2.csv -> label 1) -> LabelledCloud.

    The files' own `label` (TeLabel 1/2/3) is kept as extra column `te_label`; `label_obs` is 1 where the TeLabel
    is decided (1 or 2, i.e. the robot's LfE moved the voxel past a threshold), 0 for hand-label-only voxels
    (TeLabel 3), following ForestTrav's own HL/LfE statistics. Column names are canonicalised.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: not a directory; a legacy dataset is a folder holding "
                         f"{[f for f, _ in LEGACY_FILES]}")
    parts = []
    for fname, cls in LEGACY_FILES:
        p = directory / fname
        if not p.is_file():
            raise InputError(f"{p}: missing; a legacy dataset folder needs both {[f for f, _ in LEGACY_FILES]}")
        cols = read_columns(p, canonical_names=True)
        v = len(cols["x"])
        te = cols.pop("label", np.full(v, 3.0))
        cols["te_label"] = te
        cols["label"] = np.full(v, float(cls))
        cols.setdefault("label_prob", np.full(v, -1.0))
        cols["label_obs"] = np.isin(te, (1, 2)).astype(np.float64)
        parts.append((p, cols))
    (p0, c0), (p1, c1) = parts
    if list(c0) != list(c1):
        raise InputError(f"{p1}: columns differ from {p0}: {sorted(set(c0) ^ set(c1))}; both class files must "
                         f"come from one export")
    merged = OrderedDict((k, np.concatenate([c0[k], c1[k]])) for k in c0)
    return _labelled(merged, directory, features, voxel_size, require_labels=True)


def scene_files(root) -> list[tuple[int, str, Path]]:
    """Scene CSVs of a dataset folder such as `lfe_hl_v0.1/`: [(id, timestamp, path)] sorted by id.

    Files are named `{id}_{timestamp}.csv`; the id may have several digits. Other files are ignored.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: not a directory; expected a dataset folder of {{id}}_{{timestamp}}.csv files")
    out = []
    for p in root.iterdir():
        m = _SCENE_RE.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), m.group(2), p))
    return sorted(out)


def scene_path(root, scene_id: int, timestamp: str | None = None) -> Path:
    """`root/{id}_{timestamp}.csv`; the timestamp defaults to ForestTrav's for that id (`SCENES`)."""
    if timestamp is None:
        if scene_id not in SCENES:
            raise InputError(f"scene id {scene_id} is not a ForestTrav scene {list(SCENES)}; give its timestamp")
        timestamp = SCENES[scene_id]
    return Path(root) / f"{scene_id}_{timestamp}.csv"


# ----------------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------------
_FLOAT_FORMATS = ("%.9g", "%.12g", "%.15g", "%.17g")


def _format_block(fmt_row: str, block: np.ndarray) -> str:
    return (fmt_row * len(block)) % tuple(block.ravel().tolist())


def _column_format(col: np.ndarray) -> str:
    if col.dtype.kind in "iub":
        return "%d"
    if col.size == 0:
        return "%.9g"
    finite = np.isfinite(col)
    vals = col[finite].astype(np.float64)
    if vals.size and np.all(vals == np.round(vals)) and np.max(np.abs(vals)) < 2.0 ** 53:
        return "%d" if np.all(finite) else "%.17g"  # %d cannot print nan/inf
    if col.dtype == np.float32:
        return "%.9g"
    for fmt in _FLOAT_FORMATS[:-1]:
        # a cheap test on a few values rejects a too-short format before the full-column check
        for part in (vals[:256], vals):
            back = np.array(_format_block(fmt + "\n", part).split(), dtype=np.float64)
            if not np.array_equal(back, part):
                break
        else:
            return fmt
    return _FLOAT_FORMATS[-1]


def write_columns(path, columns: Mapping[str, np.ndarray], *, nonfinite: str = "zero",
                  block_rows: int = 16384) -> Path:
    """Write named [V] columns as a CSV (header + rows), losslessly (see module doc). Returns the path.

    nonfinite: "zero" (NaN/inf written as 0, ForestTrav's rule) or "keep".
    """
    if nonfinite not in ("zero", "keep"):
        raise ValueError(f"nonfinite must be 'zero' or 'keep', not {nonfinite!r}")
    path = Path(path)
    names = list(columns)
    cols = []
    for n in names:
        if "," in n or "\n" in n:
            raise InputError(f"{path}: column name {n!r} contains a comma or newline")
        c = np.asarray(columns[n])
        if c.ndim != 1:
            raise InputError(f"{path}: column {n!r} must be 1-D, got shape {c.shape}")
        if c.dtype.kind == "f" and nonfinite == "zero":
            c = np.where(np.isfinite(c), c, c.dtype.type(0))
        cols.append(c)
    lengths = {len(c) for c in cols}
    if len(lengths) > 1:
        raise InputError(f"{path}: columns have different lengths {sorted(lengths)}")
    fmt_row = ",".join(_column_format(c) for c in cols) + "\n"
    v = lengths.pop() if lengths else 0
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(names) + "\n")
            for s in range(0, v, block_rows):
                block = np.stack([c[s:s + block_rows].astype(np.float64) for c in cols], axis=1)
                fh.write(_format_block(fmt_row, block))
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return path


def released_order(names) -> list[str]:
    """Column order for writing: the released schema's columns that are present, then the others in order."""
    names = list(names)
    first = [n for n in RELEASED_COLUMNS if n in names]
    return first + [n for n in names if n not in first]


def cloud_columns(cloud: FeatureCloud, labels: Mapping[str, np.ndarray] | None = None,
                  names=None) -> "OrderedDict[str, np.ndarray]":
    """x, y, z + (label columns) + features as named columns. names=None: all features, released order."""
    cols = OrderedDict((c, cloud.coords[:, i]) for i, c in enumerate(COORD_COLUMNS))
    for k, c in (labels or {}).items():
        cols[k] = np.asarray(c)
    for n in (cloud.names if names is None else names):
        cols[n] = cloud.column(n)
    if names is None:
        cols = OrderedDict((n, cols[n]) for n in released_order(cols))
    return cols


def write_cloud_csv(path, cloud: FeatureCloud, *, labels: Mapping[str, np.ndarray] | None = None, names=None,
                    nonfinite: str = "zero") -> Path:
    """Write a FeatureCloud (+ optional label columns) as a ForestTrav CSV.

    names=None writes every feature in the released column order (extras such as adj_* after them);
    names=[...] writes x, y, z + exactly those columns in that order (e.g. one feature set).
    """
    return write_columns(path, cloud_columns(cloud, labels, names), nonfinite=nonfinite)


def write_scene_csv(path, scene: LabelledCloud, *, nonfinite: str = "zero") -> Path:
    """Write a LabelledCloud in the released format (34 columns when all features are present)."""
    labels = OrderedDict(label=scene.label, label_prob=scene.label_prob, label_obs=scene.label_obs)
    cols = cloud_columns(scene.cloud, labels)
    for k, c in scene.extra.items():
        cols[k] = c
    return write_columns(path, OrderedDict((n, cols[n]) for n in released_order(cols)), nonfinite=nonfinite)


__all__ = [
    "SCENES", "TRAIN_SCENES", "TEST_SCENES", "SCENES_WITHOUT_NTE", "LabelledCloud", "canonical_column_name",
    "read_columns", "columns_to_cloud", "read_scene_csv", "read_legacy_dataset", "scene_files", "scene_path",
    "voxel_keys", "write_columns", "write_cloud_csv", "write_scene_csv", "cloud_columns", "released_order",
    "FEATURE_COLUMNS",
]
