"""`ftjax predict FEATURES_CSV --model RUN --out OUT.csv|OUT.ply [--rule vote|mean_prob]`: traversability.

Reads a feature CSV (e.g. from `ftjax features`; columns are matched by name to the model's feature list, in
the model's order), scales it with each member's own scaler (folded into the member's first layer), runs the trained ensemble of RUN (every member's
best weights) and writes every input row, in input order, plus `prob` (TR probability under --rule) and `var`
(the members' variance). A .ply output holds x, y, z (float32), prob, var and a red-to-green colour of prob
(uint8 red, green, blue) for point-cloud viewers. Voxel keys are floor(xyz / voxel size); the voxel size is the
model's, and --voxel-size, when given, must equal it.

Rules: vote (the paper's: the fraction of members whose probability is > 0.5) or mean_prob (the reference
code's mean of the members' probabilities). A voxel is traversable when prob > 0.5.

Example: ftjax predict runs/forest_features.csv --model runs/ens --out runs/forest_trav.ply
"""
from __future__ import annotations

import argparse
import json
import math
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ftjax.errors import InputError


def prob_colours(prob) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 (red, green, blue): red at prob 0 (not traversable) through yellow to green at 1."""
    p = np.clip(np.nan_to_num(np.asarray(prob, np.float64)), 0.0, 1.0)
    red = np.round(255 * np.minimum(1.0, 2.0 * (1.0 - p))).astype(np.uint8)
    green = np.round(255 * np.minimum(1.0, 2.0 * p)).astype(np.uint8)
    return red, green, np.zeros_like(red)


def predict_columns(columns, run_dir, rule: str = "vote", voxel_size: float | None = None, source: str = "input"):
    """(prob [N] float32, var [N] float32, metadata) for named columns (x, y, z + the model's features)."""
    from ftjax.io.foresttrav_csv import columns_to_cloud
    from ftjax.models.predict import predict
    from ftjax.train.checkpoint import load_ensemble, scalers_from_meta

    if rule not in ("vote", "mean_prob"):
        raise InputError(f"--rule must be 'vote' or 'mean_prob', got {rule!r}")
    ens, meta = load_ensemble(run_dir)
    vs = float(meta["voxel_size"])
    if voxel_size is not None and not math.isclose(float(voxel_size), vs, rel_tol=0, abs_tol=1e-12):
        raise InputError(f"--voxel-size {voxel_size:g} m differs from the model's voxel size {vs:g} m ({run_dir}); "
                         f"predict data mapped at the model's voxel size, or train a model at {voxel_size:g} m")
    names = list(meta["feature_names"])
    cloud = columns_to_cloud(columns, names, vs, source=source)
    if len(cloud) == 0:
        raise InputError(f"{source}: no rows to predict")
    if not np.all(np.isfinite(cloud.features)):
        bad = [n for j, n in enumerate(names) if not np.all(np.isfinite(cloud.features[:, j]))]
        raise InputError(f"{source}: column(s) {bad} hold NaN/inf; the model needs finite features")
    keys = np.asarray(cloud.keys, np.int32)
    u, first, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = int(np.sort(first[counts > 1])[0])
        raise InputError(f"{source}: {int(np.sum(counts - 1))} rows share a voxel with another row at voxel size "
                         f"{vs:g} m (first at data row {dup + 1}); a feature cloud has one row per voxel")
    scalers = scalers_from_meta(meta)
    mean = np.stack([np.asarray(s.mean_, np.float64) for s in scalers])
    scale = np.stack([np.asarray(s.scale_, np.float64) for s in scalers])
    # each member's scaler folded into its first layer: one shared input for all members
    prob, var = predict(ens, keys, np.asarray(cloud.features, np.float64), rule, scalers=(mean, scale))
    return prob, var, meta


def _run(args: argparse.Namespace) -> int:
    from ftjax.io.foresttrav_csv import read_columns, write_columns
    from ftjax.io.ply import write_ply

    t0 = time.perf_counter()
    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".csv", ".ply"):
        raise InputError(f"{out}: --out must end in .csv or .ply")
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: is a folder; --out names a file")
    columns = read_columns(args.features)
    prob, var, meta = predict_columns(columns, args.model, args.rule, args.voxel_size, source=str(args.features))
    if kind == ".csv":
        cols = OrderedDict(columns)
        cols["prob"] = prob.astype(np.float32)
        cols["var"] = var.astype(np.float32)
        write_columns(out, cols)  # a temporary name, then renamed
    else:
        r, g, b = prob_colours(prob)
        write_ply(out, {"x": columns["x"].astype(np.float32), "y": columns["y"].astype(np.float32),
                        "z": columns["z"].astype(np.float32), "prob": prob.astype(np.float32),
                        "var": var.astype(np.float32), "red": r, "green": g, "blue": b},
                  comments=[f"ftjax predict rule={args.rule} model={args.model}"])
    print(json.dumps({"out": str(out), "rows": int(len(prob)), "rule": args.rule,
                      "traversable": int(np.sum(prob > 0.5)), "members": len(meta["scalers"]),
                      "seconds": round(time.perf_counter() - t0, 3)}))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("predict", help="traversability of a feature CSV with a trained ensemble",
                              description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("features", metavar="FEATURES_CSV", help="feature cloud CSV (x, y, z + the model's features)")
    p.add_argument("--model", required=True, metavar="RUN", help="run folder written by `ftjax train`")
    p.add_argument("--out", required=True, metavar="OUT", help="output .csv (input columns + prob, var) or .ply")
    p.add_argument("--rule", default="vote", choices=["vote", "mean_prob"],
                   help="ensemble rule (default vote: the paper's mean of binary votes)")
    p.add_argument("--voxel-size", type=float, default=None, metavar="M",
                   help="voxel size of the data in m (default: the model's; must match it)")
    p.set_defaults(func=_run)
