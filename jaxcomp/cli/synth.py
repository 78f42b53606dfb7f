"""``jaxcomp synth``: render a synthetic crop-row drive as a jaxcomp-sequence/1 (and a bag).

Example::

    jaxcomp synth --stage middle --frames 64 --size 320x180 --mu 0.9 --eta 0.8 --seed 1 \\
        --out data/synth-middle [--bag data/synth-middle.bag]

Every numeric option's allowed values come from :class:`jaxcomp.data.synth.SynthConfig`'s
fields, so that a bad value is refused while parsing (exit 2; a check across options, such as
the drive's length, is a usage error too), and both output paths are checked before anything
is rendered.
"""

from __future__ import annotations

import argparse
import re

# SynthConfig field -> the option that sets it.
_OPTION_OF = {"stage": "--stage", "width": "--size", "height": "--size", "n_frames": "--frames",
              "rate_hz": "--rate", "mu": "--mu", "eta": "--eta", "seed": "--seed",
              "supersample": "--supersample"}  # fmt: skip


def _supersample(text: str) -> int:
    """SynthConfig.supersample's domain, and odd."""
    from jaxcomp.data.synth import SynthConfig
    from jaxcomp.domains import arg_type

    s = arg_type(SynthConfig, "supersample")(text)
    if s % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be odd, got {s}")
    return s


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``synth`` arguments."""
    from jaxcomp.cli.options import size_type
    from jaxcomp.data.synth import SynthConfig
    from jaxcomp.domains import arg_type, domain_of

    def t(name):
        return arg_type(SynthConfig, name)

    parser.add_argument("--stage", required=True, choices=domain_of(SynthConfig, "stage").choices)
    parser.add_argument("--frames", type=t("n_frames"), default=48,
                        help="number of frames (default 48)")  # fmt: skip
    parser.add_argument("--size", type=size_type(SynthConfig), default=(320, 180),
                        help="WxH (default 320x180)")
    parser.add_argument("--rate", type=t("rate_hz"), default=16.0,
                        help="frame rate in Hz (default 16)")  # fmt: skip
    parser.add_argument("--mu", type=t("mu"), default=0.9, help="true skid-steer mu (default 0.9)")
    parser.add_argument("--eta", type=t("eta"), default=0.8,
                        help="true skid-steer eta (default 0.8)")  # fmt: skip
    parser.add_argument("--seed", type=t("seed"), default=0,
                        help="seed of world, commands, terrain (>= 0)")  # fmt: skip
    parser.add_argument("--turning", action="store_true", help="turn into the headland")
    parser.add_argument("--supersample", type=_supersample, default=1,
                        help="odd anti-aliasing factor (default 1: exact, no AA)")  # fmt: skip
    parser.add_argument("--name", default=None, help="sequence name (default synth-STAGE-sSEED)")
    parser.add_argument("--terrain", type=t("terrain"), default=None, metavar="NAME",
                        help="terrain name written to sequence.json (letters, digits, _ - .), "
                        "the group per-terrain parameters are fitted and looked up by")
    parser.add_argument("--out", required=True, help="sequence directory to write")
    parser.add_argument("--bag", default=None, help="also write a ROS 1 bag to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generates the sequence; prints where it went."""
    from jaxcomp.data.synth import SynthConfig, check_synth_outputs, generate_sequence
    from jaxcomp.errors import ConfigError, UsageError

    w, h = args.size
    try:
        config = SynthConfig(
            stage=args.stage, width=w, height=h, n_frames=args.frames, rate_hz=args.rate,
            mu=args.mu, eta=args.eta, seed=args.seed, turning=args.turning,
            supersample=args.supersample, name=args.name, terrain=args.terrain,
        )  # fmt: skip
    except ConfigError as e:
        # A check across fields names them; the user typed the options.
        raise UsageError(re.sub(r"\b(\w+)\b", lambda m: _OPTION_OF.get(m[1], m[1]),
                                str(e))) from None  # fmt: skip
    check_synth_outputs(args.out, args.bag, args.overwrite, what=("--out", "--bag"))
    path = generate_sequence(
        config, args.out, bag=args.bag, progress=not args.no_progress, overwrite=args.overwrite
    )
    print(f"wrote {path}: {config.n_frames} frames, {w}x{h}, stage {config.stage}"
          + (f"; bag {args.bag}" if args.bag else ""))  # fmt: skip
    return 0
