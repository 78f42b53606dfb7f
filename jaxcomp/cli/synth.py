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
              "supersample": "--supersample", "surface": "--surface", "relief_m": "--relief",
              "wheelbase_m": "--wheelbase", "track_m": "--track",
              "wheel_radius_m": "--wheel-radius", "odom_noise_m": "--odom-noise-m",
              "odom_noise_deg": "--odom-noise-deg", "depth_noise": "--depth-noise"}  # fmt: skip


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
    from jaxcomp.cli.options import add_progress, size_type
    from jaxcomp.data.synth import SynthConfig
    from jaxcomp.domains import arg_type, domain_of

    def t(name):
        return arg_type(SynthConfig, name)

    stages = domain_of(SynthConfig, "stage").choices
    parser.add_argument("--stage", required=True, choices=stages, metavar="STAGE",
                        help=f"crop stage of the synthetic world, {', '.join(stages)}")
    parser.add_argument("--frames", type=t("n_frames"), default=48, metavar="N",
                        help="number of frames (default 48)")  # fmt: skip
    parser.add_argument("--size", type=size_type(SynthConfig), default=(320, 180), metavar="WxH",
                        help="image size (default 320x180)")
    parser.add_argument("--rate", type=t("rate_hz"), default=16.0, metavar="HZ",
                        help="frame rate in Hz (default 16)")  # fmt: skip
    parser.add_argument("--mu", type=t("mu"), default=0.9, help="true skid-steer mu (default 0.9)")
    parser.add_argument("--eta", type=t("eta"), default=0.8,
                        help="true skid-steer eta (default 0.8)")  # fmt: skip
    parser.add_argument("--seed", type=t("seed"), default=0, metavar="N",
                        help="seed of world, commands, terrain, >= 0 (default 0)")  # fmt: skip
    parser.add_argument("--turning", action="store_true", help="turn into the headland")
    parser.add_argument("--supersample", type=_supersample, default=1,
                        help="odd anti-aliasing factor (default 1: exact, no AA)")  # fmt: skip
    parser.add_argument("--name", default=None, help="sequence name (default synth-STAGE-sSEED)")
    parser.add_argument("--terrain", type=t("terrain"), default=None, metavar="NAME",
                        help="terrain name written to sequence.json (letters, digits, _ - .), "
                        "the group per-terrain parameters are fitted and looked up by")
    parser.add_argument("--surface", choices=domain_of(SynthConfig, "surface").choices,
                        default="flat", help="the ground: flat (default, the worlds made before "
                        "this option) or uneven (furrows and swells the robot's attitude "
                        "follows)")
    parser.add_argument("--relief", type=t("relief_m"), default=None, metavar="M",
                        help="the uneven ground's RMS height in metres (default 0.03)")
    parser.add_argument("--wheelbase", type=t("wheelbase_m"), default=0.29, metavar="M",
                        help="the robot's wheelbase in metres (default 0.29, TerraSentia's)")
    parser.add_argument("--track", type=t("track_m"), default=0.26, metavar="M",
                        help="the robot's track in metres (default 0.26, TerraSentia's)")
    parser.add_argument("--wheel-radius", type=t("wheel_radius_m"), default=0.086, metavar="M",
                        help="the wheels' radius in metres (default 0.086, TerraSentia's)")
    parser.add_argument("--odom-noise-m", type=t("odom_noise_m"), default=0.0, metavar="M",
                        help="std of the recorded poses' x, y, z noise per frame (default 0; "
                        "about 0.01 for a visual odometry)")
    parser.add_argument("--odom-noise-deg", type=t("odom_noise_deg"), default=0.0,
                        metavar="DEG", help="std of the recorded poses' roll, pitch, yaw noise "
                        "per frame (default 0; about 0.2)")
    parser.add_argument("--depth-noise", type=t("depth_noise"), default=0.0, metavar="FRAC",
                        help="std of the depth's multiplicative noise, a fraction of the depth "
                        "(default 0)")
    parser.add_argument("--out", required=True, metavar="SEQ", help="sequence directory to write")
    parser.add_argument("--bag", default=None, metavar="BAG",
                        help="also write a ROS 1 bag to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Generates the sequence; prints where it went."""
    from jaxcomp.data.synth import SynthConfig, check_synth_outputs, generate_sequence
    from jaxcomp.errors import ConfigError, UsageError

    w, h = args.size
    if args.relief is not None and args.surface != "uneven":
        raise UsageError("--relief is the uneven ground's RMS height (give --surface uneven)")
    relief = {} if args.relief is None else {"relief_m": args.relief}
    try:
        config = SynthConfig(
            stage=args.stage, width=w, height=h, n_frames=args.frames, rate_hz=args.rate,
            mu=args.mu, eta=args.eta, seed=args.seed, turning=args.turning,
            supersample=args.supersample, name=args.name, terrain=args.terrain,
            surface=args.surface, wheelbase_m=args.wheelbase, track_m=args.track,
            wheel_radius_m=args.wheel_radius, odom_noise_m=args.odom_noise_m,
            odom_noise_deg=args.odom_noise_deg, depth_noise=args.depth_noise, **relief,
        )  # fmt: skip
    except ConfigError as e:
        # A check across fields names them; the user typed the options.
        raise UsageError(re.sub(r"\b(\w+)\b", lambda m: _OPTION_OF.get(m[1], m[1]),
                                str(e))) from None  # fmt: skip
    check_synth_outputs(args.out, args.bag, args.overwrite, what=("--out", "--bag"))
    path = generate_sequence(
        config, args.out, bag=args.bag, progress=not args.no_progress, overwrite=args.overwrite
    )
    print(f"wrote {path}: {config.n_frames} frames, {w}x{h}, stage {config.stage}, "
          f"{config.surface} ground"
          + (f"; bag {args.bag}" if args.bag else ""))  # fmt: skip
    return 0
