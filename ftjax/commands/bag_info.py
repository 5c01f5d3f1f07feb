"""`ftjax bag-info BAG`: topics, types, counts, duration, and which topics and poses ftjax would use."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bag-info", help="summarise a ROS1/ROS2 bag and say what ftjax would read from it",
        description="Summarise a ROS1 .bag or ROS2 bag folder (sqlite3/mcap): topics, message types and counts, "
                    "duration, the PointCloud2 topics' fields, and which cloud topic, pose source and dual-return "
                    "handling `ftjax map` would use.")
    p.add_argument("bag", help="ROS1 .bag file or ROS2 bag folder")
    p.add_argument("--topic", default=None, help="PointCloud2 topic to plan for (default: the only one)")
    p.add_argument("--odom-topic", default=None, help="nav_msgs/Odometry topic for the poses")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def format_info(info: dict) -> str:
    """Human-readable text of `ftjax.io.bags.bag_info`'s dict."""
    lines = [f"bag:      {info['bag']}",
             f"format:   {info['format']}",
             f"duration: {info['duration_s']:.3f} s  (start {_sec(info['start_ns'])} s, "
             f"end {_sec(info['end_ns'])} s, {info['message_count']} messages)",
             "topics:"]
    w = max([len(t["topic"]) for t in info["topics"]] + [5])
    for t in info["topics"]:
        lines.append(f"  {t['topic']:<{w}}  {t['count']:>7}  {t['type']}")
    for topic, c in info["clouds"].items():
        lines.append(f"cloud {topic}: frame {c['frame_id']!r}, {c['points']} points in the first non-empty message, "
                     f"fields {' '.join(c['fields'])}")
    wu = info["would_use"]

    def plan(d: dict, indent: str) -> list[str]:
        if "error" in d:
            return [f"{indent}cannot use: {d['error']}"]
        p = d["poses"]
        how = " -> ".join(p["chain"]) or "identity"
        span = "static" if p["static"] else f"{p['span_s'][0]:.6f} .. {p['span_s'][1]:.6f} s"
        out = [f"{indent}cloud topic:    {d['topic']}",
               f"{indent}poses:          {p['source']} ({how}; map frame {p['map_frame']!r}, {span})",
               f"{indent}per-point time: {d['time_field'] or 'none (header stamp)'} ({', '.join(d['time_mode'])})",
               f"{indent}dual returns:   {d['dual']}; mapper exclude_origin = {d['exclude_origin']}"]
        out += [f"{indent}note: {n}" for n in p.get("notes", [])]
        return out

    lines.append("ftjax would use:")
    if "error" in wu:
        lines.append(f"  nothing by default: {wu['error']}")
        for t, d in wu.get("per_topic", {}).items():
            lines.append(f"  with --topic {t}:")
            lines += plan(d, "    ")
    else:
        lines += plan(wu, "  ")
    return "\n".join(lines)


def _sec(ns: int) -> str:
    """Integer ns as exact decimal seconds (float64 would round the last digits of an epoch time)."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def run(args: argparse.Namespace) -> int:
    from ftjax.io.bags import bag_info

    info = bag_info(args.bag, topic=args.topic, odom_topic=args.odom_topic)
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return 0
