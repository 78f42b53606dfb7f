"""``jaxcomp convert depth SRC --out CKPT``: Depth Anything V2 weights -> jaxcomp checkpoint."""

from __future__ import annotations

import argparse
import sys


def _layers(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "src",
        help="official/DeCompTeleop .pth, transformers model.safetensors, or an HF model dir",
    )
    parser.add_argument("--out", required=True, help="checkpoint directory to write")
    parser.add_argument(
        "--max-depth",
        type=float,
        default=None,
        help="metric range in metres (default: HF config, else 80 for *vkitti*, else 20)",
    )
    parser.add_argument(
        "--relative",
        action="store_true",
        help="build the relative head (ReLU, relative inverse depth; never metric)",
    )
    parser.add_argument("--num-heads", type=int, default=None, help="only for non-official widths")
    parser.add_argument(
        "--intermediate-layers",
        type=_layers,
        default=None,
        help="0-based blocks fed to the head, e.g. 2,5,8,11 (default: per official variant)",
    )
    parser.add_argument(
        "--interpolate-offset",
        type=float,
        default=None,
        help="position-embedding resize offset (default 0.1 for .pth as DINOv2, 0 for HF)",
    )
    parser.add_argument("--input-size", type=int, default=518, help="preprocessing short side")


def run(args: argparse.Namespace) -> int:
    from jaxcomp.models.convert_depth import conversion_summary, convert_depth_weights

    convert_depth_weights(
        args.src,
        args.out,
        max_depth=args.max_depth,
        relative=args.relative,
        num_heads=args.num_heads,
        intermediate_layers=args.intermediate_layers,
        interpolate_offset=args.interpolate_offset,
        input_size=args.input_size,
    )
    line, note = conversion_summary(args.out)
    if note:
        print(f"jaxcomp: warning: {note}", file=sys.stderr)
    print(f"wrote {args.out}: {line}")
    return 0
