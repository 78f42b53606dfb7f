"""``jaxcomp replay SRC --out DIR``: a bag or a sequence through the delayed link and the live
runtime.

``SRC`` is a ROS 1 ``.bag``, a ROS 2 bag folder (with ``--preset`` or ``--topics``, as
``jaxcomp extract`` reads them) or a ``jaxcomp-sequence/1`` directory. Its frames go through
the emulated link (``--delay-ms``, ``--skip``, ``--jitter-ms``, ``--burst-*``; or a recorded
``--latency-trace``), its odometry through its own channel (``--odom-delay-ms``), and the
runtime's receiver and display (at ``--fps``) predict every display frame. Writes
compensated.mp4, side_by_side.mp4, stats.json and out.bag (``out_bag/`` with ``--ros2``) into
``--out`` and prints a summary. See :mod:`jaxcomp.runtime`.

Example::

    jaxcomp replay run1.bag --preset terrasentia --delay-ms 250 --skip 5 --out replay_out
    jaxcomp replay data/synth-middle --delay-ms 500 --skip 10 --realtime --out rt_out
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``replay`` arguments (types and ranges from
    :class:`jaxcomp.runtime.replay.ReplayConfig`)."""
    from jaxcomp.cli.extract import _ROLES, _Checked, parse_topics
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.runtime.replay import DEPTH_NET_SHORT_SIDE, ReplayConfig

    t = lambda name: arg_type(ReplayConfig, name)  # noqa: E731
    parser.add_argument("source", type=Path, metavar="SRC",
                        help="a ROS 1 .bag, a ROS 2 bag folder or a jaxcomp-sequence/1 folder")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="output folder (compensated.mp4, side_by_side.mp4, stats.json, "
                        "out.bag)")
    parser.add_argument("--preset", type=t("preset"), default=None,
                        help=f"bag topics and camera mount of a robot "
                        f"({', '.join(domain_of(ReplayConfig, 'preset').choices)})")
    parser.add_argument("--topics", nargs="+", default=None, metavar="ROLE=TOPIC",
                        action=_Checked, parse=parse_topics,
                        help=f"bag topics overriding the preset's; roles: {', '.join(_ROLES)}")
    parser.add_argument("--stage", type=t("stage"), default=None,
                        help="a bag's crop stage (its --dynamics group; default unknown)")
    parser.add_argument("--terrain", type=t("terrain"), default=None, metavar="NAME",
                        help="a bag's terrain name (its --dynamics group)")
    parser.add_argument("--fps", type=t("fps"), default=30.0,
                        help="display rate in Hz (default 30)")
    parser.add_argument("--seconds", type=t("seconds"), default=None, metavar="S",
                        help="replay only the first S seconds of the source")
    parser.add_argument("--delay-ms", type=t("delay_ms"), default=250.0,
                        help="one-way delay of the video in ms (default 250)")
    parser.add_argument("--skip", type=t("skip"), default=5,
                        help="frames skipped between sent frames (default 5)")
    parser.add_argument("--jitter-ms", type=t("jitter_ms"), default=0.0,
                        help="latency jitter, standard deviation in ms (default 0)")
    parser.add_argument("--jitter", type=t("jitter"), default="gaussian",
                        help="jitter distribution: gaussian (default) or uniform")
    parser.add_argument("--burst-rate-hz", type=t("burst_rate_hz"), default=0.0,
                        help="drop-out bursts per second (Poisson; default 0: none)")
    parser.add_argument("--burst-mean-s", type=t("burst_mean_s"), default=0.0,
                        help="mean drop-out length in seconds (exponential)")
    parser.add_argument("--reorder", action="store_true",
                        help="let frames overtake each other on the link (default: in order)")
    parser.add_argument("--seed", type=t("seed"), default=0, help="seed of the link")
    parser.add_argument("--odom-delay-ms", type=t("odom_delay_ms"), default=None, metavar="MS",
                        help="delay of the odometry channel in ms (default: --delay-ms; "
                        "odometry is never skipped or lost)")
    parser.add_argument("--latency-trace", metavar="CSV", default=None,
                        help="a recorded link: send_time_s,delay_ms rows (empty delay: lost), "
                        "replacing the emulated delay, jitter and bursts")
    parser.add_argument("--realtime", action="store_true",
                        help="pace against the wall clock and count dropped and late frames "
                        "(default: simulated time, deterministic)")
    parser.add_argument("--depth", default="sensor", metavar="sensor|net|CKPT",
                        help="sensor depth (default), net (Depth Anything V2 Small with random "
                        "weights, for timing) or a depth checkpoint")
    parser.add_argument("--depth-short-side", type=t("depth_short_side"), default=None,
                        metavar="PX",
                        help=f"the depth network's input short side, a multiple of 14 "
                        f"(default {DEPTH_NET_SHORT_SIDE} for net, the checkpoint's own)")
    parser.add_argument("--inpaint", metavar="CKPT|none", default=None,
                        help="hole filler: an inpaint checkpoint, or none for push-pull "
                        "(default: the network shipped in the package, else push-pull)")
    parser.add_argument("--gamma", type=t("gamma"), default=None,
                        help="renderer blending temperature (default: the inpainter's, the "
                        "--dynamics file's, else the pipeline's)")
    parser.add_argument("--mu", type=t("mu"), default=None,
                        help="slip gain mu of the rollout (default 1)")
    parser.add_argument("--eta", type=t("eta"), default=None,
                        help="slip gain eta of the rollout (default 1)")
    parser.add_argument("--dynamics", metavar="JSON", default=None,
                        help="dynamics.json (or a `jaxcomp train dynamics` workdir): mu, eta "
                        "(and gamma) of the source's group; excludes --mu/--eta")
    parser.add_argument("--adapt", action="store_true",
                        help="adapt mu and eta online from the arriving frames")
    parser.add_argument("--ros2", action="store_true",
                        help="write the bag as ROS 2 (out_bag/) instead of ROS 1 (out.bag)")
    parser.add_argument("--bag-images", type=t("bag_images"), default="rgb8",
                        help="rgb8 Image (default) or jpeg CompressedImage in the bag")
    parser.add_argument("--no-bag", action="store_true", help="do not write the bag")
    parser.add_argument("--no-videos", action="store_true", help="do not write the videos")
    parser.add_argument("--no-score", action="store_true",
                        help="do not score the frames against the ground truth (for --realtime "
                        "timing on a small CPU: scoring competes with the display)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Runs the replay; prints the summary."""
    from jaxcomp.errors import UsageError
    from jaxcomp.runtime.replay import ReplayConfig, replay, summary_table

    if args.dynamics is not None and (args.mu is not None or args.eta is not None):
        raise UsageError("--dynamics excludes --mu and --eta (the file gives them)")
    config = ReplayConfig(
        preset=args.preset, topics=args.topics, stage=args.stage, terrain=args.terrain,
        fps=args.fps, seconds=args.seconds,
        delay_ms=args.delay_ms, skip=args.skip, jitter_ms=args.jitter_ms, jitter=args.jitter,
        burst_rate_hz=args.burst_rate_hz, burst_mean_s=args.burst_mean_s,
        reorder=args.reorder, seed=args.seed, odom_delay_ms=args.odom_delay_ms,
        latency_trace=args.latency_trace, realtime=args.realtime, depth=args.depth,
        depth_short_side=args.depth_short_side, inpaint=args.inpaint, gamma=args.gamma,
        mu=1.0 if args.mu is None else args.mu, eta=1.0 if args.eta is None else args.eta,
        dynamics=args.dynamics, adapt=args.adapt, ros2=args.ros2, bag_images=args.bag_images,
        bag=not args.no_bag, videos=not args.no_videos, score=not args.no_score)  # fmt: skip
    stats = replay(config, args.source, args.out, progress=not args.no_progress,
                   log=lambda m: print(m, file=sys.stderr))
    print(summary_table(stats))
    files = ", ".join(str(args.out / f) for f in stats["files"].values())
    print(f"wrote {files}")
    return 0
