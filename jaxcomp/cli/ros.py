"""``jaxcomp ros``: the live ROS 1 node, the runtime of ``jaxcomp replay`` on live topics.

Subscribes to the preset's topics (or ``--topics``), predicts each display frame with the same
graph as ``jaxcomp replay`` and publishes ``/pred/out_img``, ``/pred/orig_img`` (``Image``
rgb8) and ``/pred/odom`` (``Odometry``) at ``--fps`` on ROS time. It takes replay's options
where they apply (the graph's, the topics', ``--fps`` and the emulated ``--delay-ms``,
``--skip`` and ``--odom-delay-ms``, which add to the live link's own delay and default to
none). See :mod:`jaxcomp.apps.ros`.

ROS 1 is Debian's (``apt-get install ros-core python3-rospy python3-sensor-msgs
python3-nav-msgs python3-geometry-msgs``), for the system Python 3; a virtual environment finds
it in /usr/lib/python3/dist-packages.

Example (a bag on simulated time)::

    roscore &
    rosparam set /use_sim_time true
    jaxcomp ros --preset terrasentia --size 832x468 &
    rosbag play --clock run1.bag
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# The link's options: the node adds them to the live link's own delay, none by default.
_LINK_HELP = {
    "delay_ms": "extra emulated one-way delay of the video in ms, on top of the live link's "
                "(default 0: none)",
    "skip": "frames skipped between sent frames by the emulated link (default 0)",
    "odom_delay_ms": "extra emulated delay of the odometry in ms (default: --delay-ms)",
}


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``ros`` arguments: replay's where they apply (the topics', the link's, with no
    emulated delay by default, and the graph's of :mod:`jaxcomp.cli.runtime_options`), and the
    node's own."""
    from jaxcomp.apps.replay import ReplayConfig
    from jaxcomp.cli.options import parse_size
    from jaxcomp.cli.runtime_options import add_graph_options, add_link_options, add_topic_options

    # NodeConfig checks its topic and link fields as ReplayConfig (NodeConfig.link_settings),
    # so the options parse with replay's types and ranges.
    add_topic_options(parser, ReplayConfig, live=True)
    add_link_options(parser, ReplayConfig, delay_ms=0.0, skip=0, help_texts=_LINK_HELP)
    add_graph_options(parser, ReplayConfig)
    parser.add_argument("--size", type=parse_size, default=None, metavar="WxH",
                        help="compile the graph for this camera size at start-up, before the "
                        "first message (default: when the first camera_info comes)")
    parser.add_argument("--command-window", type=int, default=64, metavar="N",
                        help="commands the rollout's window holds, compiled at start-up "
                        "(default 64: 3 s of horizon at 20 Hz; longer horizons compile again)")
    parser.add_argument("--name", default="jaxcomp_ros",
                        help="the ROS node name (default jaxcomp_ros)")
    parser.add_argument("--stats", type=Path, default=None, metavar="FILE.json",
                        help="write a summary (counts, latency, graph) here when the node stops")


def run(args: argparse.Namespace) -> int:
    """Runs the node until Ctrl-C (or rosnode kill)."""
    from jaxcomp.apps.ros import NodeConfig, run_node
    from jaxcomp.cli.runtime_options import runtime_kwargs
    from jaxcomp.errors import ConfigError, UsageError

    shared = runtime_kwargs(args)  # --dynamics with --mu/--eta: refused before anything else
    if args.stats is not None:
        from jaxcomp._io import check_output

        check_output(args.stats, "file", what="--stats")
    try:
        config = NodeConfig(**shared, command_window=args.command_window, size=args.size,
                            name=args.name, stats=None if args.stats is None else str(args.stats))
    except ConfigError as e:  # options that do not fit together: a usage error
        raise UsageError(str(e).removeprefix("ros: ")) from None
    run_node(config, log=lambda m: print(m, file=sys.stderr, flush=True))
    return 0
