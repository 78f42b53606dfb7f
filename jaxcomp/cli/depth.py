"""``jaxcomp depth --ckpt CKPT IMAGE_OR_SEQ... --out DIR``: predicted depth maps.

Writes ``<name>.npy`` (float32 metres), ``<name>.png`` (16-bit millimetres) and
``<name>_preview.png`` per image or sequence frame; see
:func:`jaxcomp.tasks.depth.predict_depth_files`. Every input and ``--out`` are checked before
the model is loaded, and ``--out`` is written whole or not at all.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    from jaxcomp.cli.options import add_progress

    parser.add_argument("inputs", nargs="+", metavar="IMAGE_OR_SEQ",
                        help="images or sequence directories; outputs mirror their layout "
                             "(OUT/<image stem>.*, OUT/<sequence>/<frame>.*)")  # fmt: skip
    parser.add_argument("--ckpt", required=True, metavar="CKPT",
                        help="converted checkpoint or training workdir")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory, written whole or not at all; it must be new or "
                             "empty unless --overwrite")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a non-empty --out (only once the new one is complete)")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    from jaxcomp.tasks.depth import predict_depth_files

    n, relative = predict_depth_files(args.ckpt, args.inputs, args.out, overwrite=args.overwrite,
                                      progress=not args.no_progress)  # fmt: skip
    what = "relative inverse depth" if relative else "metric depth"
    print(f"wrote {what} for {n} image(s) to {Path(args.out)}")
    return 0
