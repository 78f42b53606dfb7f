"""``jaxcomp convert depth SRC --out CKPT``: Depth Anything V2 weights -> jaxcomp checkpoint.

The options' ranges are the fields of :class:`jaxcomp.models.convert_depth.ConvertDepthConfig`
(checked while parsing, before the weights are read); the conversion is
:func:`jaxcomp.models.convert_depth.convert_depth_weights`.
"""

from __future__ import annotations

import argparse
import sys


def _layers_type(cls):
    """``--intermediate-layers 2,5,8,11``: comma-separated ints, checked as ``cls`` checks them."""
    from jaxcomp.cli.options import parse_ints
    from jaxcomp.errors import ConfigError

    def parse(text: str) -> tuple[int, ...]:
        layers = parse_ints(text)
        try:
            cls(intermediate_layers=layers)
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix("intermediate_layers ")) \
                from None
        return layers

    return parse


def configure(parser: argparse.ArgumentParser) -> None:
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.models.convert_depth import ConvertDepthConfig

    t = lambda name: arg_type(ConvertDepthConfig, name)  # noqa: E731
    dom = lambda name: domain_of(ConvertDepthConfig, name).describe()  # noqa: E731
    parser.add_argument(
        "src", metavar="SRC",
        help="official/DeCompTeleop .pth, transformers model.safetensors, or an HF model dir",
    )
    parser.add_argument(
        "--out", required=True, metavar="CKPT",
        help="checkpoint directory to write; an existing checkpoint there is replaced once the "
             "new one is complete (a folder of other files is refused)")  # fmt: skip
    parser.add_argument(
        "--max-depth",
        type=t("max_depth"),
        default=None,
        help=f"metric range in metres, {dom('max_depth')} (default: HF config, else 80 for "
             "*vkitti*, else 20)",
    )
    parser.add_argument(
        "--relative",
        action="store_true",
        help="build the relative head (ReLU, relative inverse depth; never metric)",
    )
    parser.add_argument("--num-heads", type=t("num_heads"), default=None,
                        help=f"attention heads, {dom('num_heads')} (only for non-official widths)")
    parser.add_argument(
        "--intermediate-layers",
        type=_layers_type(ConvertDepthConfig),
        default=None,
        help="the 4 0-based blocks fed to the head, e.g. 2,5,8,11 (default: per official "
             "variant)",
    )
    parser.add_argument(
        "--interpolate-offset",
        type=t("interpolate_offset"),
        default=None,
        help=f"position-embedding resize offset, {dom('interpolate_offset')} (default 0.1 for "
             ".pth as DINOv2, 0 for HF)",
    )  # fmt: skip
    parser.add_argument("--input-size", type=t("input_size"), default=518,
                        help=f"preprocessing short side, {dom('input_size')} (default 518)")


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
