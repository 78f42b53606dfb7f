"""``jaxcomp eval depth --data SEQ... --ckpt CKPT [--out results.json]``: the paper's Table I.

Per sequence and stage: AbsRel and delta1 of the network's metric depth against the sequences'
depth, PSNR of reprojections to frame t + ``--delay`` with the predicted depth, and FPS of the
depth forward. See :mod:`jaxcomp.evaluation.depth` for the protocol and the results.json
schema (which records the command line and data in ``provenance``).
"""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="sequence directories (or folders of them)")  # fmt: skip
    parser.add_argument("--ckpt", required=True, help="converted checkpoint or training workdir")
    parser.add_argument("--out", help="results.json to write")
    parser.add_argument("--delay", type=int, default=5, help="frames ahead for PSNR (default 5)")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every S-th frame")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from jaxcomp._io import write_json
    from jaxcomp.evaluation.depth import depth_table, format_depth_table

    result = depth_table(args.ckpt, args.data, args.delay, args.stride,
                         progress=not args.no_progress, argv=getattr(args, "_argv", None))
    print(format_depth_table(result["results"], args.delay))
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
