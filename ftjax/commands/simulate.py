"""`ftjax simulate`: drive the simulated robot through a synthetic forest and write a ROS bag.

    ftjax simulate --seed 0 --out runs/forest.bag                     # ROS1, 20 s
    ftjax simulate --seed 3 --out runs/forest_ros2 --format ros2-mcap --duration 10 --density 1.5

The bag holds /velodyne_points (PointCloud2, dual returns), /odom, /tf and /collision_state (Int8: 1 free,
0 collision); see `ftjax.sim.recording`. The default 20 s drive casts 200 scans of 28,800 beams (about 3.6 M
points, an 88 MB ROS1 bag). Measured on the project's 2-core CPU while shared (load average ~5): 43 s wall,
32 s CPU, of which ~5.5 s is the one-off jit compilation; `scripts/bench_sim.py` measures it on yours.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ftjax.errors import InputError

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")


def _size(text: str) -> tuple[float, float]:
    """'40' or '40x30' (m) -> (sx, sy)."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"--scene-size: expected a size in m like 40 or 40x30, got {text!r}") from None
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or min(vals) < 4:
        raise InputError(f"--scene-size: expected one or two sizes of at least 4 m (40 or 40x30), got {text!r}")
    return vals[0], vals[1]


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="simulate a robot drive through a synthetic forest into a ROS bag",
                              description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="random seed of the scene, path and sensor noise (0)")
    p.add_argument("--out", required=True, help="output bag: a .bag file (ros1) or a folder (ros2-*)")
    p.add_argument("--duration", type=float, default=20.0, help="drive length in s (20)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="bag format (default: ros1 for a .bag path, else ros2-mcap)")
    p.add_argument("--density", type=float, default=1.0, help="object density multiplier (1.0; 0 = bare ground)")
    p.add_argument("--scene-size", default="40", help="scene size in m, '40' or '40x30' (40)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from ftjax.sim.recording import simulate_bag

    out = Path(args.out)
    fmt = args.format or ("ros1" if out.suffix == ".bag" else "ros2-mcap")
    if not (args.duration > 0 and args.duration < 1e5):
        raise InputError(f"--duration: expected a positive number of seconds, got {args.duration}")
    if args.duration < 0.1:
        raise InputError(f"--duration: at least one lidar revolution (0.1 s) is needed, got {args.duration}")
    if out.exists() and not args.overwrite:
        raise InputError(f"{out}: already exists; pass --overwrite to replace it or choose another --out")
    t0 = time.perf_counter()
    rec = simulate_bag(out, seed=args.seed, duration=args.duration, fmt=fmt, density=args.density,
                       size=_size(args.scene_size), overwrite=args.overwrite, progress=not args.quiet)
    summary = dict(out=str(out), format=fmt, seed=args.seed, duration_s=args.duration, **rec.stats,
                   collision_classes=sorted({c for _, _, c in rec.drive.collisions}),
                   wall_s=round(time.perf_counter() - t0, 2))
    print(json.dumps(summary))
    return 0
