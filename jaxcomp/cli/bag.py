"""``jaxcomp bag SEQ --out BAG``: a jaxcomp-sequence/1 directory back out as a ROS 1/2 bag.

The sequence and the output path are checked before anything is written; the bag is written
under a temporary name and renamed at the end, and every image is decoded and checked against
sequence.json as it is packed, so a corrupt sequence gives an error and no bag.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from jaxcomp.errors import SequenceError, UsageError


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the bag arguments."""
    parser.add_argument("sequence", type=Path, metavar="SEQ", help="jaxcomp-sequence/1 directory")
    parser.add_argument("--out", required=True, type=Path, metavar="BAG",
                        help="output: a .bag file (ROS 1) or a bag directory (--ros2)")
    parser.add_argument("--ros2", action="store_true", help="write a ROS 2 bag")
    parser.add_argument("--storage", choices=["sqlite3", "mcap"], default=None,
                        help="ROS 2 storage plugin (default sqlite3)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing bag")


def run(args: argparse.Namespace) -> int:
    """Writes the bag and prints its path."""
    from jaxcomp.data.bag import check_bag_output, write_bag

    if args.storage is not None and not args.ros2:
        raise UsageError("--storage applies to ROS 2 bags only (add --ros2)")
    if not args.sequence.is_dir():
        what = "not a folder" if args.sequence.exists() else "no such sequence folder"
        raise SequenceError(f"{args.sequence}: {what}")
    check_bag_output(args.out, args.ros2, args.overwrite, what="--out")
    out = write_bag(args.sequence, args.out, ros2=args.ros2, storage=args.storage or "sqlite3",
                    overwrite=args.overwrite)  # fmt: skip
    print(out)
    return 0
