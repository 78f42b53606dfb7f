"""``jaxcomp demo``: a delay-compensated clip of the built-in synthetic world (no downloads).

Renders a 30 Hz synthetic crop-row drive, writes it as a ROS 1 bag and replays the bag through
the live runtime (what ``jaxcomp replay`` and ``jaxcomp ros`` run) on the simulated clock: an
emulated slow link (``--skip`` frames dropped, ``--delay-ms`` latency), the receiver, and the
display at 30 Hz. Writes compensated.mp4, side_by_side.mp4 (received (delayed) | compensated |
ground truth), stats.json, demo_grid.png and demo.json into ``--out``, and prints a table of
ours (compensated) against last (the delayed frame) and cs (crop-and-scale) on that drive. See
:mod:`jaxcomp.demo`.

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
    """Adds the ``demo`` arguments (types and ranges from :class:`jaxcomp.demo.DemoConfig`)."""
    from jaxcomp.demo import DEFAULT_SEED, DemoConfig
    from jaxcomp.domains import arg_type
    from jaxcomp.pipeline import DEFAULT_GAMMA

    t = lambda name: arg_type(DemoConfig, name)  # noqa: E731
    parser.add_argument("--stage", default="middle", choices=("early", "middle", "late"),
                        help="crop stage of the synthetic world (default middle)")
    parser.add_argument("--seconds", type=t("seconds"), default=4.0,
                        help="display time to show, in seconds (default 4)")
    parser.add_argument("--size", type=size_type(DemoConfig), default=(320, 180),
                        help="WxH (default 320x180; MS-SSIM needs a short side >= 161)")
    parser.add_argument("--delay-ms", type=t("delay_ms"), default=250.0,
                        help="one-way network delay in ms (default 250)")
    parser.add_argument("--skip", type=t("skip"), default=5,
                        help="frames skipped between sent frames of the 30 Hz stream (default 5)")
    parser.add_argument("--jitter-ms", type=t("jitter_ms"), default=0.0,
                        help="Gaussian latency jitter, standard deviation in ms (default 0)")
    parser.add_argument("--seed", type=t("seed"), default=DEFAULT_SEED,
                        help=f"seed of world, drive and link (default {DEFAULT_SEED})")
    parser.add_argument("--gamma", type=t("gamma"), default=None,
                        help="renderer blending temperature (default: the inpainter's, else the "
                        f"--dynamics file's, else {DEFAULT_GAMMA:g})")
    parser.add_argument("--inpaint", metavar="CKPT|none", default=None,
                        help="hole filler: an inpaint checkpoint (jaxcomp train inpaint), or "
                        "none for push-pull (default: the network shipped in the package, "
                        "else push-pull)")
    parser.add_argument("--mu", type=t("mu"), default=None,
                        help="slip gain mu of the predictor's kinematic model (default 1)")
    parser.add_argument("--eta", type=t("eta"), default=None,
                        help="slip gain eta of the predictor's kinematic model (default 1)")
    parser.add_argument("--dynamics", metavar="FILE",
                        help="dynamics.json (or a `jaxcomp train dynamics` workdir): mu, eta "
                        "(and gamma) from the demo sequence's group, else default; excludes "
                        "--mu/--eta")
    parser.add_argument("--odom-delay-ms", type=t("odom_delay_ms"), default=None, metavar="MS",
                        help="delay of the odometry channel in ms (one message per frame, "
                        "skipped frames too; the rollout starts from the newest that arrived; "
                        "default: --delay-ms)")
    parser.add_argument("--depth", default="sensor", metavar="sensor|CKPT",
                        help="depth of the received frames: the drive's sensor depth (default) "
                        "or a depth checkpoint (jaxcomp train depth)")
    parser.add_argument("--adapt", action="store_true",
                        help="adapt mu, eta online from the arriving frames (jaxcomp.adapt); "
                        "writes adapt.png")
    parser.add_argument("--out", default="demo_out", help="output directory (default demo_out/)")
    parser.add_argument("--keep-sequence", action="store_true",
                        help="keep the synthetic sequence in OUT/sequence and its bag as "
                        "OUT/demo-STAGE-sSEED.bag")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Runs the demo; prints the summary table."""
    from pathlib import Path

    from jaxcomp.demo import DemoConfig, run_demo, summary_table
    from jaxcomp.errors import UsageError

    if args.dynamics is not None and (args.mu is not None or args.eta is not None):
        raise UsageError("--dynamics excludes --mu and --eta (the file gives them)")
    w, h = args.size
    config = DemoConfig(
        stage=args.stage, width=w, height=h, seconds=args.seconds, delay_ms=args.delay_ms,
        skip=args.skip, jitter_ms=args.jitter_ms, seed=args.seed, gamma=args.gamma,
        mu=1.0 if args.mu is None else args.mu, eta=1.0 if args.eta is None else args.eta,
        dynamics=args.dynamics, odom_delay_ms=args.odom_delay_ms, adapt=args.adapt,
        inpaint=args.inpaint, depth=args.depth)  # fmt: skip
    out = Path(args.out)
    seq_dir = out / "sequence" if args.keep_sequence else None
    result = run_demo(config, out, progress=not args.no_progress, sequence_dir=seq_dir,
                      log=lambda m: print(m, file=sys.stderr))  # fmt: skip
    print(summary_table(result))
    print(f"wrote {', '.join(str(out / f) for f in result['files'].values())}")
    return 0
