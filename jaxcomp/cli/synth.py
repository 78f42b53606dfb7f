"""``jaxcomp synth``: render a synthetic crop-row drive as a jaxcomp-sequence/1 (and a bag).

Example::

    jaxcomp synth --stage middle --frames 64 --size 320x180 --mu 0.9 --eta 0.8 --seed 1 \\
        --out data/synth-middle [--bag data/synth-middle.bag]
"""

from __future__ import annotations

import argparse


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH (e.g. 320x180), got {text!r}") from None
    if w < 2 or h < 2:
        raise argparse.ArgumentTypeError(f"size must be at least 2x2, got {text!r}")
    return w, h


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``synth`` arguments."""
    parser.add_argument("--stage", required=True, choices=("early", "middle", "late"))
    parser.add_argument("--frames", type=int, default=48, help="number of frames (default 48)")
    parser.add_argument("--size", type=_size, default=(320, 180), help="WxH (default 320x180)")
    parser.add_argument("--rate", type=float, default=16.0, help="frame rate in Hz (default 16)")
    parser.add_argument("--mu", type=float, default=0.9, help="true skid-steer mu (default 0.9)")
    parser.add_argument("--eta", type=float, default=0.8, help="true skid-steer eta (default 0.8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of world, commands, terrain")
    parser.add_argument("--turning", action="store_true", help="turn into the headland")
    parser.add_argument("--supersample", type=int, default=1,
                        help="odd anti-aliasing factor (default 1: exact, no AA)")  # fmt: skip
    parser.add_argument("--name", default=None, help="sequence name (default synth-STAGE-sSEED)")
    parser.add_argument("--out", required=True, help="sequence directory to write")
    parser.add_argument("--bag", default=None, help="also write a ROS 1 bag to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generates the sequence; prints where it went."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence
    from jaxcomp.errors import JaxcompError

    w, h = args.size
    try:
        config = SynthConfig(
            stage=args.stage, width=w, height=h, n_frames=args.frames, rate_hz=args.rate,
            mu=args.mu, eta=args.eta, seed=args.seed, turning=args.turning,
            supersample=args.supersample, name=args.name,
        )  # fmt: skip
    except ValueError as e:
        raise JaxcompError(f"synth: {e}") from None
    if config.supersample < 1 or config.supersample % 2 == 0:
        raise JaxcompError(f"synth: --supersample must be odd and >= 1, got {args.supersample}")
    path = generate_sequence(
        config, args.out, bag=args.bag, progress=not args.no_progress, overwrite=args.overwrite
    )
    print(f"wrote {path}: {config.n_frames} frames, {w}x{h}, stage {config.stage}"
          + (f"; bag {args.bag}" if args.bag else ""))  # fmt: skip
    return 0
