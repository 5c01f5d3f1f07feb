"""`ftjax dataset`: build a synthetic ForestTrav dataset (simulate, map, label, write the released format).

Writes DIR/lfe_hl_v0.1/{id}_{timestamp}.csv for scenes 1..N (released 34-column schema, labelled voxels only)
and DIR/dataset.json (seed, configuration, per-scene label counts and timings; the last scene is the held-out
test scene). Labels fuse learning from experience (the simulated drive's free poses and collisions) with
simulated hand labels (ground truth, flipped at --hl-error-rate on a --hl-fraction of the voxels).

Example: ftjax dataset --scenes 9 --seed 0 --out data/synthetic
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ftjax.errors import InputError


def _run(args: argparse.Namespace) -> int:
    from ftjax.data.synthetic import SYNTHETIC_LFE, SyntheticConfig, build_dataset, dataset_dir

    out = Path(args.out)
    if args.scenes < 1:
        raise InputError(f"--scenes must be at least 1, got {args.scenes}")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; --out names the dataset folder")
    cfg = SyntheticConfig(resolution=args.resolution, duration=args.duration, size=tuple(args.size),
                          density=args.density, hl_fraction=args.hl_fraction, hl_error_rate=args.hl_error_rate,
                          min_count=args.min_count, keep_unlabelled=args.keep_unlabelled, ray_stride=args.ray_stride,
                          lfe=SYNTHETIC_LFE.replace(min_update_interval=args.min_update_interval))
    folder = dataset_dir(out, cfg.resolution)
    if folder.is_dir() and any(folder.iterdir()) and not args.overwrite:
        raise InputError(f"{folder}: already holds files; choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)

    def progress(sid):
        if not args.quiet:
            print(f"scene {sid}/{args.scenes} ...", file=sys.stderr, flush=True)

    man = build_dataset(out, args.scenes, args.seed, cfg, progress=progress)
    if not args.quiet:
        for s in man["scenes"]:
            print(f"  {folder.name}/{s['file']}: {s['labelled']} labelled voxels ({s['tr']} TR, {s['nte']} NTE, "
                  f"{s['lfe_touched']} LfE), {s['collisions']} collisions", file=sys.stderr)
    print(json.dumps({"out": str(out), "folder": man["folder"], "scenes": len(man["scenes"]),
                      "test_scenes": man["test_scenes"], "seconds": man["seconds"]}))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("dataset", help="build a synthetic ForestTrav dataset (simulate, map, label, write)",
                              description=__doc__.splitlines()[0],
                              epilog=__doc__.split("\n\n", 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, required=True, metavar="N", help="number of scenes (ids 1..N)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="dataset seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (created)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="drive length per scene (default 60)")
    p.add_argument("--size", type=float, nargs=2, default=(24.0, 24.0), metavar=("SX", "SY"),
                   help="world size in m (default 24 24)")
    p.add_argument("--density", type=float, default=1.0, help="vegetation/object density factor (default 1)")
    p.add_argument("--resolution", type=float, default=0.1, metavar="M", help="voxel size (default 0.1)")
    p.add_argument("--hl-fraction", type=float, default=1.0, metavar="F",
                   help="fraction of voxels with a simulated hand label (default 1)")
    p.add_argument("--hl-error-rate", type=float, default=0.02, metavar="P",
                   help="probability a simulated hand label is wrong (default 0.02)")
    p.add_argument("--min-count", type=int, default=3, metavar="N",
                   help="export voxels with at least N samples (default 3, ForestTrav's FeatureExtractor)")
    p.add_argument("--min-update-interval", type=float, default=0.15, metavar="S",
                   help="LfE: at most one free (and one collision) event per S seconds (default 0.15)")
    p.add_argument("--ray-stride", type=int, default=1, metavar="K",
                   help="map every K-th simulated ray only, for quick sparse datasets (default 1: all)")
    p.add_argument("--keep-unlabelled", action="store_true",
                   help="also write voxels without any label (label -1), unlike the released lfe_hl files")
    p.add_argument("--overwrite", action="store_true", help="write into a dataset folder that already has files")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the JSON summary")
    p.set_defaults(func=_run)
