"""``jaxcomp depth --ckpt CKPT IMAGE_OR_SEQ... --out DIR``: predicted depth maps.

Writes ``<name>.npy`` (float32 metres), ``<name>.png`` (16-bit millimetres) and
``<name>_preview.png`` per image or sequence frame; see
:func:`jaxcomp.tasks.depth.predict_depth_files`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="IMAGE_OR_SEQ", help="images or sequences")
    parser.add_argument("--ckpt", required=True, help="converted checkpoint or training workdir")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from jaxcomp.tasks.depth import predict_depth_files

    n, relative = predict_depth_files(args.ckpt, args.inputs, args.out,
                                      progress=not args.no_progress)  # fmt: skip
    what = "relative inverse depth" if relative else "metric depth"
    print(f"wrote {what} for {n} image(s) to {Path(args.out)}")
    return 0
