"""`ftjax map`: build an NDT-TM map from a PLY cloud + trajectory (as ohmpop does) or from a ROS bag.

    ftjax map CLOUD_PLY TRAJ_TXT --out MAP [--voxels-csv CSV] [map options]
    ftjax map BAG --out MAP [--topic T] [--odom-topic T | --tf-frames A B | --trajectory F] [map options]

The first argument decides: a ROS1 `.bag` file or a ROS2 bag folder (metadata.yaml, .db3/.mcap) is read through
`ftjax.io.bag_source.BagSource`; anything else is a PLY cloud that needs a trajectory text file.

PLY + trajectory follows ohmpop (`ftjax.io.ohmpop`): world-frame points, ray origin = trajectory position at the
point's time, return_number > 0 -> the ray starts at the previous point, and exclude-origin on every ray when
return numbers are present. Points outside the trajectory's time span are rejected and counted (reported in
the summary), not integrated with a made-up origin.

Rays are integrated batch after batch (`--chunk` rays at a time, default 65536), so memory stays bounded for
large clouds and bags. The map is written with `save_map` to MAP (and the per-voxel CSV if asked) only when
everything succeeded. A one-line summary goes to stdout: points, rays, rejected, voxels, time, rays/s.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from ftjax.commands.map_rays import add_map_options, check_output, map_params, voxel_count
from ftjax.errors import InputError

DEFAULT_CHUNK = 1 << 16
# A drive's map starts with room for 4096 blocks of 8^3 voxels (2M voxels, ~130 MB): each capacity doubling
# recompiles the update ops, and the first minutes of a drive would otherwise double it a dozen times
# (`new_map`'s own default, state.DEFAULT_BLOCK_CAPACITY = 64, suits small maps and tests).
DRIVE_BLOCK_CAPACITY = 4096


def _is_bag(path: str) -> bool:
    from ftjax.io.bags import is_bag

    return is_bag(path)


def _bag_source(args):
    from ftjax.io.bag_source import BagSource

    if sum(x is not None for x in (args.odom_topic, args.tf_frames, args.trajectory)) > 1:
        raise InputError("give at most one pose source: --odom-topic, --tf-frames or --trajectory")
    traj = args.trajectory
    if traj is not None:
        from ftjax.io.trajectory import read_trajectory_txt

        traj = read_trajectory_txt(traj)
    return BagSource(args.input, topic=args.topic, odom_topic=args.odom_topic,
                     tf_frames=tuple(args.tf_frames) if args.tf_frames else None, trajectory=traj,
                     extrapolate=args.time_tolerance, progress=not args.no_progress)


def _ply_source(args):
    from ftjax.io.ohmpop import PlyCloudRays

    if args.topic or args.odom_topic or args.tf_frames:
        raise InputError(f"{args.input}: --topic / --odom-topic / --tf-frames are for bags, and this is not a bag "
                         f"(a ROS1 .bag file or a ROS2 bag folder with metadata.yaml)")
    traj = args.traj_txt or args.trajectory
    if args.traj_txt and args.trajectory:
        raise InputError("give the trajectory once: as the second argument or as --trajectory, not both")
    if traj is None:
        raise InputError(f"{args.input}: a PLY cloud needs a trajectory: ftjax map CLOUD_PLY TRAJ_TXT --out MAP "
                         f"(lines `time x y z [qx qy qz qw]`)")
    if not Path(args.input).exists():
        raise InputError(f"{args.input}: no such file or folder")
    return PlyCloudRays(args.input, traj, return_number=args.return_number, extrapolate=args.time_tolerance)


def _source_counts(src, is_bag: bool) -> dict:
    """points read, rejected by the reader (with a breakdown), secondary rays; from either source's counters."""
    if is_bag:
        c = src.counts
        why = {"NaN/Inf": c["nonfinite"], "nearer than min range": c["too_near"],
               "beyond max range": c["too_far"], "outside the poses' time span": c["outside_poses"]}
        return {"points": c["points_in"], "rejected": sum(why.values()), "why": why,
                "merged": c["duplicates_merged"]}
    s = src.stats
    why = {"outside the trajectory's time span": s.rejected_out_of_span, "NaN/Inf": s.rejected_nonfinite,
           "secondary without a previous point": s.rejected_orphan_secondary}
    return {"points": s.points, "rejected": s.rejected, "why": why, "merged": 0}


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    t_start = time.perf_counter()
    if args.chunk < 1:
        raise InputError(f"--chunk {args.chunk}: must be a positive number of rays")
    is_bag = _is_bag(args.input)
    if is_bag and args.traj_txt:
        raise InputError(f"{args.input} is a bag: pass a trajectory file as --trajectory {args.traj_txt}")
    params = map_params(args)  # validate the options and outputs before reading any data
    check_output(args.out)
    for extra in (args.voxels_csv, args.voxels_ply):
        if extra:
            check_output(extra)
    src = _bag_source(args) if is_bag else _ply_source(args)
    if args.verbose:
        d = src.describe()
        print(d if isinstance(d, str) else json.dumps(d, indent=1, default=str), file=sys.stderr)
    # ohmpop sets exclude-origin on every ray whenever return numbers are in use (primary rays included)
    uses_rn = src.describe()["mapper"]["exclude_origin"] if is_bag else src.uses_return_numbers
    if uses_rn:
        params = dataclasses.replace(params, exclude_origin=True)
    from ftjax.mapping import integrate, new_map, save_map, write_voxels_csv, write_voxels_ply

    # the bag source shows its own bar over clouds; for a PLY the bar counts points
    bar = tqdm(total=len(src), unit="pt", disable=args.no_progress or is_bag, desc="map", file=sys.stderr,
               dynamic_ncols=True, leave=False) if not is_bag else None
    if args.block_capacity < 1:
        raise InputError(f"--block-capacity must be at least 1, got {args.block_capacity}")
    m = new_map(params, args.block_capacity)
    n_rays = 0
    t_map = time.perf_counter()
    try:
        for batch in src.ray_batches(args.chunk):
            m = integrate(m, batch, ordering=args.ordering, batch_size=args.batch_size, progress=False)
            n_rays += len(batch)
            if bar is not None:
                bar.update(src.stats.points - bar.n)
    finally:
        if bar is not None:
            bar.close()
    dt_map = time.perf_counter() - t_map

    # each writer goes through a temp file and a rename, so an error leaves no partial output
    save_map(m, args.out)
    if args.voxels_csv:
        write_voxels_csv(m, args.voxels_csv)
    if args.voxels_ply:
        write_voxels_ply(m, args.voxels_ply)

    st = m.stats
    c = _source_counts(src, is_bag)
    why = dict(c["why"])
    why["NaN/Inf"] = why.get("NaN/Inf", 0) + st.rejected_nonfinite
    why["outside the map / clip box"] = st.rejected_outside
    rejected = c["rejected"] + st.rejected_nonfinite + st.rejected_outside
    detail = ", ".join(f"{v} {k}" for k, v in why.items() if v)
    merged = f", {c['merged']} duplicate echoes merged" if c["merged"] else ""
    print(f"map: {c['points']} points, {n_rays} rays, {rejected} rejected{f' ({detail})' if detail else ''}{merged}, "
          f"{st.secondary} secondary, {voxel_count(m)} voxels -> {args.out}"
          f"{''.join(' + ' + str(x) for x in (args.voxels_csv, args.voxels_ply) if x)}; exclude-origin "
          f"{'on' if params.exclude_origin else 'off'}, {args.ordering}; {dt_map:.2f} s mapping, "
          f"{n_rays / max(dt_map, 1e-9):.0f} rays/s, {time.perf_counter() - t_start:.2f} s total")
    first_rej = getattr(getattr(src, "stats", None), "first_rejected", None)
    if first_rej:
        print("map: first rejected: " + ", ".join(f"point {i}: {w}" for i, w in first_rej[:3]), file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("map", help="build an NDT-TM map from a PLY cloud + trajectory or a ROS bag",
                              description="Build an NDT-TM map from a PLY cloud + trajectory (as ohmpop does) "
                                          "or from a ROS bag.",
                              epilog=__doc__.split("\n\n", 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="CLOUD_PLY|BAG", help="PLY cloud (world frame, per-point time) or ROS bag")
    p.add_argument("traj_txt", nargs="?", metavar="TRAJ_TXT", help="trajectory `time x y z [qx qy qz qw]` (PLY)")
    p.add_argument("--out", required=True, metavar="MAP", help="map file written with save_map")
    p.add_argument("--voxels-csv", metavar="VOXELS_CSV", help="also write every voxel's layers as CSV")
    p.add_argument("--voxels-ply", metavar="VOXELS_PLY",
                   help="also write every voxel as a PLY vertex (at its mean) with all layers as properties")
    b = p.add_argument_group("bag input")
    b.add_argument("--topic", help="PointCloud2 topic (default: the only one / the one named in the error)")
    b.add_argument("--odom-topic", metavar="T", help="nav_msgs/Odometry topic giving the sensor poses")
    b.add_argument("--tf-frames", nargs=2, metavar=("A", "B"), help="poses from TF: map frame A, sensor frame B")
    b.add_argument("--trajectory", metavar="F", help="poses from a trajectory text file")
    c = p.add_argument_group("PLY input")
    c.add_argument("--return-number", choices=("file", "auto", "none"), default="file",
                   help="'file': the PLY's return_number field when present (default); 'auto': consecutive points "
                        "with an identical time are returns 2, 3, ...; 'none': all primary")
    p.add_argument("--time-tolerance", type=float, default=0.0, metavar="S",
                   help="accept points up to S seconds outside the poses' time span (extrapolated); others are "
                        "rejected and counted (default 0)")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, metavar="N",
                   help="rays read and integrated at a time (bounds memory; default 65536)")
    p.add_argument("--block-capacity", type=int, default=DRIVE_BLOCK_CAPACITY, metavar="N",
                   help="initial map capacity in storage blocks (it doubles when exceeded, recompiling the "
                        f"update; default {DRIVE_BLOCK_CAPACITY})")
    p.add_argument("-v", "--verbose", action="store_true", help="describe the input before mapping")
    add_map_options(p)
    p.set_defaults(func=_run)
