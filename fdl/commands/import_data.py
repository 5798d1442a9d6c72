"""`fdl import lerobot DIR --out DATA_DIR [--map KEY=FEATURE[a:b] ...]`: a LeRobotDataset v3.0 read
into fdl's dataset layout, so every stage trains on it (docs/training.md)."""

from __future__ import annotations

import argparse
import json


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "import",
        help="read a dataset of another format into fdl's layout (LeRobotDataset v3.0)",
        description="Reads a LeRobotDataset v3.0 directory into a new fdl dataset directory. "
        "--map names, for each thing fdl needs, the feature that holds it (KEY=FEATURE, or "
        "KEY=FEATURE[a:b] for values a..b-1 of each arm's block); keys: images.<camera>, tcp_pos, "
        "tcp_rot, gripper, q, qd, tau, wrench or joint_torques, true_wrench, action_pos, "
        "action_rot, action_gripper. Unmapped keys read fdl's own export layout. Needs the extra "
        "lerobot: pip install -e '.[lerobot]'. The last output line is a JSON summary.",
    )
    parser.add_argument("format", choices=["lerobot"], help="the format of DIR")
    parser.add_argument("source", metavar="DIR", help="the LeRobotDataset's root directory")
    parser.add_argument("--out", required=True, metavar="DATA_DIR", help="the directory to create")
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="KEY=FEATURE[a:b]",
        help="where fdl's KEY is, e.g. wrench=observation.ft or tcp_pos=observation.state[0:3]",
    )
    parser.add_argument(
        "--task", help="the fdl task the episodes are filed under (default: the export's own)"
    )
    parser.add_argument(
        "--image-hz",
        type=float,
        help="the camera rate when the rows repeat frames (default: the export's frame index, "
        "else every row is a frame)",
    )
    parser.add_argument("--image-size", type=int, help="resize every frame to S x S pixels")
    parser.add_argument("--arms", type=int, help="arms per row (default: from the names, else 1)")
    parser.add_argument("--urdf", help="the robot's URDF, to turn joint_torques into the wrench")
    parser.add_argument("--end-link", help="the URDF link the wrench is expressed at")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from fdl.interop.lerobot_import import import_dataset, parse_map

    summary = import_dataset(
        args.source,
        args.out,
        parse_map(args.map),
        task=args.task,
        image_hz=args.image_hz,
        image_size=args.image_size,
        arms=args.arms,
        urdf=args.urdf,
        end_link=args.end_link,
    )
    filled = "".join(f"; {slot}: {what}" for slot, what in summary["filled"].items())
    print(
        f"written: {summary['out']} ({summary['episodes']} episodes of {summary['task']}, "
        f"{summary['control_hz']:g} Hz rows, {summary['image_hz']:g} Hz frames{filled})"
    )
    print(json.dumps(summary))
    return 0
