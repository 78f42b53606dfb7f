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
    :class:`jaxcomp.apps.replay.ReplayConfig`): the topics', the link's and the graph's of
    :mod:`jaxcomp.cli.runtime_options`, the emulator's and the outputs'."""
    from jaxcomp.apps.replay import ReplayConfig
    from jaxcomp.cli.options import add_progress
    from jaxcomp.cli.runtime_options import add_graph_options, add_link_options, add_topic_options
    from jaxcomp.domains import arg_type

    t = lambda name: arg_type(ReplayConfig, name)  # noqa: E731
    parser.add_argument("source", type=Path, metavar="SRC",
                        help="a ROS 1 .bag, a ROS 2 bag folder or a jaxcomp-sequence/1 folder")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="output folder (compensated.mp4, side_by_side.mp4, stats.json, "
                        "out.bag)")
    add_topic_options(parser, ReplayConfig)
    parser.add_argument("--seconds", type=t("seconds"), default=None, metavar="S",
                        help="replay only the first S seconds of the source")
    add_link_options(parser, ReplayConfig)
    parser.add_argument("--jitter-ms", type=t("jitter_ms"), default=0.0, metavar="MS",
                        help="latency jitter, standard deviation in ms (default 0)")
    parser.add_argument("--jitter", type=t("jitter"), default="gaussian",
                        help="jitter distribution: gaussian (default) or uniform")
    parser.add_argument("--burst-rate-hz", type=t("burst_rate_hz"), default=0.0,
                        help="drop-out bursts per second (Poisson; default 0: none)")
    parser.add_argument("--burst-mean-s", type=t("burst_mean_s"), default=0.0,
                        help="mean drop-out length in seconds (exponential)")
    parser.add_argument("--reorder", action="store_true",
                        help="let frames overtake each other on the link (default: in order)")
    parser.add_argument("--seed", type=t("seed"), default=0, metavar="N",
                        help="seed of the link (default 0)")
    parser.add_argument("--latency-trace", metavar="CSV", default=None,
                        help="a recorded link: send_time_s,delay_ms rows (empty delay: lost), "
                        "replacing the emulated delay, jitter and bursts")
    parser.add_argument("--realtime", action="store_true",
                        help="pace against the wall clock and count dropped and late frames "
                        "(default: simulated time, deterministic)")
    add_graph_options(parser, ReplayConfig)
    parser.add_argument("--ros2", action="store_true",
                        help="write the bag as ROS 2 (out_bag/) instead of ROS 1 (out.bag)")
    parser.add_argument("--bag-images", type=t("bag_images"), default="rgb8",
                        help="rgb8 Image (default) or jpeg CompressedImage in the bag")
    parser.add_argument("--no-bag", action="store_true", help="do not write the bag")
    parser.add_argument("--no-videos", action="store_true", help="do not write the videos")
    parser.add_argument("--no-score", action="store_true",
                        help="do not score the frames against the ground truth (for --realtime "
                        "timing on a small CPU: scoring competes with the display)")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Runs the replay; prints the summary."""
    from jaxcomp.apps.replay import ReplayConfig, replay, summary_table
    from jaxcomp.cli.runtime_options import runtime_kwargs
    from jaxcomp.errors import ConfigError, UsageError

    try:
        config = ReplayConfig(
            **runtime_kwargs(args), seconds=args.seconds, jitter_ms=args.jitter_ms,
            jitter=args.jitter, burst_rate_hz=args.burst_rate_hz,
            burst_mean_s=args.burst_mean_s, reorder=args.reorder, seed=args.seed,
            latency_trace=args.latency_trace, realtime=args.realtime, ros2=args.ros2,
            bag_images=args.bag_images, bag=not args.no_bag, videos=not args.no_videos,
            score=not args.no_score)  # fmt: skip
    except ConfigError as e:  # options that do not fit together (each is checked on its own
        # by its parser): a usage error (exit 2)
        raise UsageError(str(e).removeprefix("replay: ")) from None
    try:
        stats = replay(config, args.source, args.out, progress=not args.no_progress,
                       log=lambda m: print(m, file=sys.stderr))
    except ConfigError as e:
        # Settings that do not fit the stream, found once it is open (--attitude ground on a
        # source without a robot block and no --wheelbase/--track): a usage error (exit 2).
        raise UsageError(str(e).removeprefix("replay: ")) from None
    print(summary_table(stats))
    files = ", ".join(str(args.out / f) for f in stats["files"].values())
    print(f"wrote {files}")
    return 0
