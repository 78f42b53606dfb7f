"""``jaxcomp ros``: the live ROS 1 node, the runtime of ``jaxcomp replay`` on live topics.

Subscribes to the preset's topics (or ``--topics``), predicts each display frame with the same
graph as ``jaxcomp replay`` and publishes ``/pred/out_img``, ``/pred/orig_img`` (``Image``
rgb8) and ``/pred/odom`` (``Odometry``) at ``--fps`` on ROS time. It takes replay's options
where they apply (the graph's, the topics', ``--fps`` and the emulated ``--delay-ms``,
``--skip`` and ``--odom-delay-ms``, which add to the live link's own delay and default to
none). See :mod:`jaxcomp.runtime.ros`.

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

# Options of `jaxcomp replay` that the node takes as they are (dest names).
_SHARED = ("preset", "topics", "stage", "terrain", "fps", "delay_ms", "skip", "odom_delay_ms",
           "depth", "depth_short_side", "inpaint", "gamma", "mu", "eta", "dynamics", "adapt")
# The link's options: the node adds them to the live link's own delay, none by default.
_LINK_HELP = {
    "delay_ms": "extra emulated one-way delay of the video in ms, on top of the live link's "
                "(default 0: none)",
    "skip": "frames skipped between sent frames by the emulated link (default 0)",
    "odom_delay_ms": "extra emulated delay of the odometry in ms (default: --delay-ms)",
}


def _borrow(parser: argparse.ArgumentParser, dests: tuple[str, ...]) -> None:
    """Adds ``jaxcomp replay``'s own option definitions (types, ranges, help) for ``dests``
    to ``parser``, as argparse's ``parents=`` does, from a scratch replay parser."""
    from jaxcomp.cli import replay

    scratch = argparse.ArgumentParser(add_help=False)
    replay.configure(scratch)
    actions = {a.dest: a for a in scratch._actions}
    for dest in dests:
        action = actions[dest]
        if dest in _LINK_HELP:
            action.default = 0.0 if dest == "delay_ms" else 0 if dest == "skip" else None
            action.help = _LINK_HELP[dest]
        elif action.help:  # live topics, not a bag's
            action.help = action.help.replace("bag topics", "topics").replace("a bag's",
                                                                              "the drive's")
        parser._add_action(action)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``ros`` arguments: replay's where they apply, and the node's own."""
    from jaxcomp.cli.options import parse_size

    _borrow(parser, _SHARED)
    parser.add_argument("--size", type=parse_size, default=None, metavar="WxH",
                        help="compile the graph for this camera size at start-up, before the "
                        "first message (default: when the first camera_info comes)")
    parser.add_argument("--command-window", type=int, default=64, metavar="N",
                        help="commands the rollout's window holds, compiled at start-up "
                        "(default 64: 3 s of horizon at 20 Hz; longer horizons compile again)")
    parser.add_argument("--name", default="jaxcomp_ros",
                        help="the ROS node name (default jaxcomp_ros)")
    parser.add_argument("--stats", type=Path, default=None, metavar="JSON",
                        help="write a summary (counts, latency, graph) here when the node stops")


def run(args: argparse.Namespace) -> int:
    """Runs the node until Ctrl-C (or rosnode kill)."""
    from jaxcomp.errors import ConfigError, UsageError
    from jaxcomp.runtime.ros import run_node

    if args.dynamics is not None and (args.mu is not None or args.eta is not None):
        raise UsageError("--dynamics excludes --mu and --eta (the file gives them)")
    if args.stats is not None:
        from jaxcomp._io import check_output

        check_output(args.stats, "file", what="--stats")
    try:
        config = _config(args)
    except ConfigError as e:  # options that do not fit together: a usage error
        raise UsageError(str(e).removeprefix("ros: ")) from None
    run_node(config, log=lambda m: print(m, file=sys.stderr, flush=True))
    return 0


def _config(args: argparse.Namespace):
    from jaxcomp.runtime.ros import NodeConfig

    return NodeConfig(
        preset=args.preset, topics=args.topics, stage=args.stage, terrain=args.terrain,
        fps=args.fps, delay_ms=args.delay_ms, skip=args.skip, odom_delay_ms=args.odom_delay_ms,
        depth=args.depth, depth_short_side=args.depth_short_side, inpaint=args.inpaint,
        gamma=args.gamma, mu=1.0 if args.mu is None else args.mu,
        eta=1.0 if args.eta is None else args.eta, dynamics=args.dynamics, adapt=args.adapt,
        command_window=args.command_window, size=args.size, name=args.name,
        stats=None if args.stats is None else str(args.stats))  # fmt: skip
