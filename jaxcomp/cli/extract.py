"""``jaxcomp extract BAG... --out DIR``: ROS 1/2 bags to jaxcomp-sequence/1 directories;
``jaxcomp extract --format tum TUMDIR... --out DIR``: TUM RGB-D directories likewise.

Each bag becomes ``DIR/<bag stem>``. Several bags are extracted in parallel (``--jobs``, one
process per bag) under a progress bar; with one job the bar counts frames instead. See
:mod:`jaxcomp.data.bag` for the sync rules, tolerances and the camera-mount precedence, and
:mod:`jaxcomp.data.tum` for the TUM RGB-D import (each directory becomes ``DIR/<its name>``;
the options that mean the same, ``--sync-tolerance``, ``--odom-max-gap`` for the ground truth,
``--rate``, ``--K``, are shared; the bag-only ones are refused with it).

The options' allowed values come from :class:`jaxcomp.data.bag.ExtractConfig`'s fields (and
its checks of K, the camera mount and the depth range), so that a bad value is refused while
parsing (exit 2); every bag and output path is checked before the first bag is read.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path

from jaxcomp.domains import arg_type, domain_of, setting
from jaxcomp.errors import JaxcompError

_ROLES = ("image", "depth", "camera_info", "odom", "cmd", "tf_static")
# Options that only bags have: dest -> flag (refused with --format tum).
_BAG_ONLY = {"preset": "--preset", "topics": "--topics", "no_depth": "--no-depth",
             "T_base_camera": "--T-base-camera", "ignore_distortion": "--ignore-distortion",
             "jobs": "--jobs", "wheelbase": "--wheelbase", "track": "--track"}
_SYNC_TOLERANCE = {"bag": 0.01, "tum": 0.02}  # the defaults of --sync-tolerance
_DEPTH_RANGE = {"bag": (0.2, 20.0), "tum": (0.2, 10.0)}  # and of --depth-range


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The options of ``jaxcomp extract`` that are not extraction settings.

    Attributes:
      jobs: bags extracted in parallel (None: min(bags, CPUs)).
    """

    jobs: int | None = setting(None, kind="int", ge=1)


class _Checked(argparse.Action):
    """Stores ``parse(values)``; a ConfigError from it is a usage error naming the option."""

    def __init__(self, *args, parse, **kwargs):
        self.parse = parse
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        from jaxcomp.errors import ConfigError

        try:
            setattr(namespace, self.dest, self.parse(values))
        except ConfigError as e:
            raise argparse.ArgumentError(self, str(e)) from None


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the extract arguments."""
    from jaxcomp.data.bag import ExtractConfig

    def t(name):
        return arg_type(ExtractConfig, name)

    def choices(name):
        return domain_of(ExtractConfig, name).choices

    from jaxcomp.cli.options import add_progress
    from jaxcomp.data.tum import CAMERAS

    parser.add_argument("bags", nargs="+", type=Path, metavar="INPUT",
                        help="ROS 1 .bag files and/or ROS 2 bag directories (sqlite3 or mcap); "
                        "with --format tum, TUM RGB-D directories")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="parent directory of the output")
    parser.add_argument("--format", choices=("bag", "tum"), default="bag",
                        help="bag (default) or tum: TUM RGB-D directories (rgb.txt, depth.txt, "
                        "groundtruth.txt), written without commands")
    parser.add_argument("--camera", choices=tuple(CAMERAS), default=None,
                        help="--format tum: the benchmark camera's published calibration "
                        "(fr1 and fr2 images are undistorted on import)")
    parser.add_argument("--preset", choices=choices("preset"), default=None, metavar="NAME",
                        help=f"robot preset: topic names and camera mount "
                        f"({', '.join(choices('preset'))})")
    parser.add_argument("--rate", type=t("rate_hz"), default=None, metavar="HZ",
                        help="keep the frame nearest each tick of an HZ clock (default: all)")
    parser.add_argument("--topics", nargs="+", default=None, metavar="ROLE=TOPIC",
                        action=_Checked, parse=parse_topics,
                        help=f"override topics; roles: {', '.join(_ROLES)}")
    parser.add_argument("--no-depth", action="store_true", help="ignore the depth topic")
    parser.add_argument("--K", nargs="+", default=None, metavar="N", action=_Checked,
                        parse=parse_K,
                        help="intrinsics instead of camera_info (or --camera): fx,fy,cx,cy or "
                        "9 numbers")
    parser.add_argument("--T-base-camera", dest="T_base_camera", nargs="+", default=None,
                        metavar="X", action=_Checked, parse=_T_words,
                        help="camera mount T_base_camera (p_base = T p_cam): a JSON "
                        "file holding a 4x4 list, or 16 numbers row-major; overrides /tf_static")
    parser.add_argument("--ignore-distortion", action="store_true",
                        help="accept a camera_info with non-zero distortion")
    parser.add_argument("--sync-tolerance", type=t("sync_tolerance_s"), default=None,
                        metavar="S",
                        help="max image/depth stamp difference in seconds (default 0.01; 0.02 "
                        "with --format tum)")
    parser.add_argument("--odom-max-gap", type=t("odom_max_gap_s"), default=0.2, metavar="S",
                        help="max gap between odometry (--format tum: ground-truth) samples to "
                        "interpolate across (default 0.2)")
    parser.add_argument("--stage", default="unknown", choices=choices("stage"), metavar="STAGE",
                        help=f"crop stage written to sequence.json, "
                        f"{', '.join(choices('stage'))} (default unknown)")
    parser.add_argument("--terrain", type=t("terrain"), default=None, metavar="NAME",
                        help="terrain name written to sequence.json (letters, digits, _ - .)")
    parser.add_argument("--wheelbase", type=t("wheelbase_m"), default=None, metavar="M",
                        help="the robot's wheelbase [m] for sequence.json's robot block (read "
                        "by --attitude ground; default: the preset's, terrasentia 0.29); with "
                        "--track")
    parser.add_argument("--track", type=t("track_m"), default=None, metavar="M",
                        help="the robot's track [m] (default: the preset's, terrasentia 0.26)")
    parser.add_argument("--depth-range", type=t("depth_range"), nargs=2, default=None,
                        metavar=("MIN", "MAX"), action=_Checked, parse=_depth_range,
                        help="valid depth range in metres (0.2 20; 0.2 10 with --format tum)")
    parser.add_argument("--rgb-format", choices=choices("rgb_format"), default="auto",
                        help="format of the colour images written: auto (the default: jpg "
                        "for JPEG-compressed images, else png), png or jpg")
    parser.add_argument("--jpeg-quality", type=t("jpeg_quality"), default=95,
                        help="JPEG quality 0..100 (default 95)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing sequences")
    parser.add_argument("--jobs", type=arg_type(RunOptions, "jobs"), default=None,
                        help="bags extracted in parallel (default: min(bags, CPUs))")
    add_progress(parser)


def _numbers(words: list[str]) -> list[float]:
    from jaxcomp.errors import ConfigError

    parts = [p for w in words for p in re.split(r"[,\s]+", w.strip("[] ")) if p]
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"expected numbers, got {' '.join(words)[:60]!r}") from None


def parse_K(words: list[str]) -> tuple[tuple[float, ...], ...]:
    """``fx,fy,cx,cy`` or 9 row-major numbers -> 3x3 nested tuple, checked as intrinsics.

    Raises:
      ConfigError: not 4 or 9 finite numbers, or not pinhole intrinsics.
    """
    from jaxcomp.data.bag import intrinsics_matrix
    from jaxcomp.errors import ConfigError

    v = _numbers(words)
    if len(v) == 4:
        fx, fy, cx, cy = v
        v = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    if len(v) != 9:
        raise ConfigError(f"expected fx,fy,cx,cy or 9 numbers, got {len(v)}")
    return tuple(tuple(r) for r in intrinsics_matrix(v, what="").tolist())


def _T_words(words: list[str]):
    """16 numbers -> the checked 4x4; one word that is a file or not numbers -> kept as a JSON
    file's path (read by :func:`parse_T` when the command runs: what a file holds is data)."""
    from jaxcomp.errors import ConfigError

    if len(words) == 1:
        if Path(words[0]).is_file():
            return Path(words[0])
        try:
            _numbers(words)
        except ConfigError:
            return Path(words[0])
    return parse_T(words)


def parse_T(words: list[str] | Path) -> tuple[tuple[float, ...], ...]:
    """A JSON file holding a 4x4 list, or 16 row-major numbers -> 4x4 nested tuple, checked as
    a rigid transform.

    Raises:
      ConfigError: not 16 finite numbers forming a rigid transform.
      JaxcompError: the JSON file is missing or unreadable.
    """
    from jaxcomp.data.bag import rigid_matrix
    from jaxcomp.errors import ConfigError

    if isinstance(words, Path):
        path = words
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise JaxcompError(f"{path}: --T-base-camera: no such file") from None
        except (OSError, ValueError) as e:
            raise JaxcompError(f"{path}: --T-base-camera: cannot read JSON: "
                               f"{str(e)[:80]}") from None  # fmt: skip
        if isinstance(data, dict) and "T_base_camera" in data:
            data = data["T_base_camera"]
        try:
            v = [float(x) for row in data for x in row]
        except (TypeError, ValueError):
            raise JaxcompError(f"{path}: --T-base-camera: expected a 4x4 list") from None
        try:
            return tuple(tuple(r) for r in rigid_matrix(v, what="").tolist())
        except ConfigError as e:
            raise JaxcompError(f"{path}: --T-base-camera: {e}") from None
    v = _numbers(words)
    if len(v) != 16:
        raise ConfigError(f"expected 16 numbers or a JSON file, got {len(v)} numbers")
    return tuple(tuple(r) for r in rigid_matrix(v, what="").tolist())


def parse_topics(words: list[str]):
    """``ROLE=TOPIC`` words -> Topics.

    Raises:
      ConfigError: a word is not ROLE=TOPIC with a known role.
    """
    from jaxcomp.data.bag import Topics
    from jaxcomp.errors import ConfigError

    kw = {}
    for w in words:
        role, sep, topic = w.partition("=")
        if not sep or role not in _ROLES or not topic:
            raise ConfigError(f"expected ROLE=TOPIC with ROLE one of {', '.join(_ROLES)}, "
                              f"got {w[:60]!r}")  # fmt: skip
        kw[role] = topic
    return Topics(**kw)


def _depth_range(values: list[float]) -> tuple[float, float]:
    from jaxcomp.data.bag import ExtractConfig, check_depth_range

    check_depth_range(values, ExtractConfig.depth_scale, what="")
    return tuple(values)


def config_from_args(args: argparse.Namespace):
    """The ExtractConfig the command line describes."""
    from jaxcomp.data.bag import ExtractConfig, Topics

    T = args.T_base_camera
    return ExtractConfig(
        preset=args.preset,
        topics=args.topics or Topics(),
        use_depth=not args.no_depth,
        rate_hz=args.rate,
        K=args.K,
        T_base_camera=parse_T(T) if isinstance(T, Path) else T,
        ignore_distortion=args.ignore_distortion,
        sync_tolerance_s=_or(args.sync_tolerance, _SYNC_TOLERANCE["bag"]),
        odom_max_gap_s=args.odom_max_gap,
        stage=args.stage,
        terrain=args.terrain,
        wheelbase_m=args.wheelbase, track_m=args.track,
        depth_range=tuple(_or(args.depth_range, _DEPTH_RANGE["bag"])),
        rgb_format=args.rgb_format,
        jpeg_quality=args.jpeg_quality,
        overwrite=args.overwrite,
    )


def _or(value, default):
    return default if value is None else value


def tum_config_from_args(args: argparse.Namespace):
    """The TumConfig the command line describes (``--format tum``).

    Raises:
      UsageError: a bag-only option, no ``--K`` or ``--camera``, or a bad ``--depth-range``.
    """
    from jaxcomp.data.tum import TumConfig
    from jaxcomp.errors import ConfigError, UsageError

    given = [flag for dest, flag in _BAG_ONLY.items() if getattr(args, dest) not in (None, False)]
    if given:
        raise UsageError(f"{', '.join(given)}: for bags only, not with --format tum")
    try:
        return TumConfig(
            camera=args.camera, K=args.K, rate_hz=args.rate,
            sync_tolerance_s=_or(args.sync_tolerance, _SYNC_TOLERANCE["tum"]),
            gt_max_gap_s=args.odom_max_gap, stage=args.stage, terrain=args.terrain,
            depth_range=tuple(_or(args.depth_range, _DEPTH_RANGE["tum"])),
            rgb_format=args.rgb_format, jpeg_quality=args.jpeg_quality,
            overwrite=args.overwrite,
        )  # fmt: skip
    except ConfigError as e:
        raise UsageError(str(e)) from None


def run_tum(args: argparse.Namespace) -> int:
    """``--format tum``: imports every directory (all checked first); one line each."""
    from jaxcomp.data.tum import check_tum_paths, extract_tum

    config = tum_config_from_args(args)
    outs = [check_tum_paths(d, args.out, config) for d in args.bags]
    dup = sorted({o.name for o in outs if outs.count(o) > 1})
    if dup:
        raise JaxcompError(f"several directories would write the same sequence: {', '.join(dup)}")
    for d in args.bags:
        extract_tum(d, args.out, config, progress=not args.no_progress, report=print)
    return 0


def run(args: argparse.Namespace) -> int:
    """Extracts every bag; prints one line per output; exit 1 if any bag failed."""
    from jaxcomp._io import check_output
    from jaxcomp.data.bag import bag_stem, check_extract_paths, extract_bags
    from jaxcomp.errors import UsageError

    if args.format == "tum":
        return run_tum(args)
    if args.camera is not None:
        raise UsageError("--camera: for --format tum only (a bag's intrinsics come from "
                         "camera_info or --K)")
    if (args.wheelbase is None) != (args.track is None):
        raise UsageError("give the robot's wheelbase and track together (--wheelbase M "
                         "--track M)")
    config = config_from_args(args)
    # Every input and output is checked before the first bag is read.
    check_output(args.out, "dir", what="--out")
    stems = [bag_stem(b) for b in args.bags]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise JaxcompError(f"several bags would write the same sequence: {', '.join(dup)}")
    for b in args.bags:
        check_extract_paths(b, args.out, config)
    failures = extract_bags(args.bags, args.out, config, jobs=args.jobs,
                            progress=not args.no_progress, report=print)
    for msg in failures:
        print(f"jaxcomp: error: {msg}", file=sys.stderr)
    return 1 if failures else 0
