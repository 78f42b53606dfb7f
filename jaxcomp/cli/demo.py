"""``jaxcomp demo``: a delay-compensated clip of the built-in synthetic world (no downloads).

Renders a 30 Hz synthetic crop-row drive, writes it as a ROS 1 bag and replays the bag through
the live runtime (what ``jaxcomp replay`` and ``jaxcomp ros`` run) on the simulated clock: an
emulated slow link (``--skip`` frames dropped, ``--delay-ms`` latency), the receiver, and the
display at 30 Hz. Writes compensated.mp4, side_by_side.mp4 (received (delayed) | compensated |
ground truth), stats.json, demo_grid.png and demo.json into ``--out``, and prints a table of
ours (compensated) against last (the delayed frame) and cs (crop-and-scale) on that drive. See
:mod:`jaxcomp.apps.demo`.

``--dynamics FILE`` takes mu, eta (and gamma, unless ``--gamma`` is given) from a
``jaxcomp train dynamics`` result; ``--odom-delay-ms MS`` is the odometry channel's latency
(default: the video's); ``--adapt`` adapts mu and eta online from the arriving frames (and
writes adapt.png); ``--inpaint`` and ``--depth`` take learned weights.

Example::

    jaxcomp demo --stage middle --seconds 4 --size 320x180 --delay-ms 250 --skip 5 --out demo_out
    jaxcomp demo --adapt --odom-delay-ms 50 --out demo_adapt
"""

from __future__ import annotations

import argparse
import sys

from jaxcomp.cli.options import size_type


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``demo`` arguments (types and ranges from
    :class:`jaxcomp.apps.demo.DemoConfig`): the link's and the graph's of
    :mod:`jaxcomp.cli.runtime_options` (no ``--fps``: the display runs at 30 Hz; no ``--depth
    net``) and the demo's own."""
    from jaxcomp.apps.demo import DEFAULT_SEED, DemoConfig
    from jaxcomp.cli.options import add_progress
    from jaxcomp.cli.runtime_options import add_graph_options, add_link_options
    from jaxcomp.domains import arg_type

    t = lambda name: arg_type(DemoConfig, name)  # noqa: E731
    parser.add_argument("--stage", default="middle", choices=("early", "middle", "late"),
                        metavar="STAGE", help="crop stage of the synthetic world: early, "
                        "middle (default) or late")
    parser.add_argument("--seconds", type=t("seconds"), default=4.0, metavar="S",
                        help="display time to show, in seconds (default 4)")
    parser.add_argument("--size", type=size_type(DemoConfig), default=(320, 180), metavar="WxH",
                        help="image size (default 320x180; MS-SSIM needs a short side >= 161)")
    add_link_options(parser, DemoConfig, fps=None, help_texts={
        "skip": "frames skipped between sent frames of the 30 Hz stream (default 5)"})
    parser.add_argument("--jitter-ms", type=t("jitter_ms"), default=0.0, metavar="MS",
                        help="Gaussian latency jitter, standard deviation in ms (default 0)")
    parser.add_argument("--seed", type=t("seed"), default=DEFAULT_SEED, metavar="N",
                        help=f"seed of world, drive and link (default {DEFAULT_SEED})")
    add_graph_options(parser, DemoConfig, depth_net=False, help_texts={
        "adapt": "adapt mu, eta online from the arriving frames (jaxcomp.adapt); writes "
                 "adapt.png"})
    parser.add_argument("--out", default="demo_out", metavar="DIR",
                        help="output directory (default demo_out/)")
    parser.add_argument("--keep-sequence", action="store_true",
                        help="keep the synthetic sequence in OUT/sequence and its bag as "
                        "OUT/demo-STAGE-sSEED.bag")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Runs the demo; prints the summary table."""
    from pathlib import Path

    from jaxcomp.apps.demo import DemoConfig, run_demo, summary_table
    from jaxcomp.cli.runtime_options import runtime_kwargs

    shared = runtime_kwargs(args)  # --dynamics with --mu/--eta: refused before any work
    w, h = args.size
    config = DemoConfig(**shared, stage=args.stage, width=w, height=h, seconds=args.seconds,
                        jitter_ms=args.jitter_ms, seed=args.seed)
    out = Path(args.out)
    seq_dir = out / "sequence" if args.keep_sequence else None
    result = run_demo(config, out, progress=not args.no_progress, sequence_dir=seq_dir,
                      log=lambda m: print(m, file=sys.stderr))  # fmt: skip
    print(summary_table(result))
    print(f"wrote {', '.join(str(out / f) for f in result['files'].values())}")
    return 0
