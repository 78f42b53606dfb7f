"""``jaxcomp convert resnet18 PTH --out CKPT``: torchvision ResNet-18 -> inpaint checkpoint.

The encoder of the inpainter takes the file's weights (and BatchNorm statistics); the render
stream's mask-channel weights start at zero and the rest of the network is initialised at
random (``--seed``). The result is an initialisation for training the inpainter, not a
trained filler. The conversion is :func:`jaxcomp.models.convert_resnet.convert_resnet18`.
"""

from __future__ import annotations

import argparse


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 4294967295], got {v}")
    return v


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the command's arguments."""
    parser.add_argument("src", metavar="PTH",
                        help="torchvision resnet18 state dict (e.g. resnet18-f37072fd.pth)")
    parser.add_argument(
        "--out", required=True, metavar="CKPT",
        help="checkpoint directory to write; an existing checkpoint there is replaced once the "
             "new one is complete (a folder of other files is refused)")  # fmt: skip
    parser.add_argument("--config", default="resnet18", metavar="NAME",
                        help="inpaint config; only one with ResNet-18's encoder takes the "
                             "weights: resnet18 (the default)")  # fmt: skip
    parser.add_argument("--depth-input", action="store_true",
                        help="the render stream also takes the render's depth (5th channel)")
    parser.add_argument("--seed", type=_seed, default=0, metavar="N",
                        help="seed of the random initialisation of the decoder (default 0)")


def run(args: argparse.Namespace) -> int:
    """Runs the conversion; returns the exit status."""
    from jaxcomp.models.convert_resnet import convert_resnet18

    config, n = convert_resnet18(args.src, args.out, args.config, args.depth_input, args.seed)
    extra = "mask and depth" if config.depth_input else "mask"
    print(f"wrote {args.out}: inpaint {args.config}, encoder from {args.src} ({n} tensors), "
          f"{extra} channel weights zero, decoder random (seed {args.seed})")
    return 0
