"""``jaxcomp bench``: time the whole compensation graph (``compensate``) and its stages.

Compiles ``compensate`` once per size (ahead of time; the compile time is reported), then times
it and each stage (depth network or sensor-depth fill, with the sky's connectivity fill, the
rasterizer alone, the hole filler; and the ground memory of ``--attitude ground``: its update
per received frame, and the display stage with it against ``hold``, unless ``--no-ground``)
over ``--repeats`` interleaved calls: median, p95, FPS, each
stage's share and the ratio of ``compensate`` to the rasterizer alone. Prints a table; ``--out``
also writes the JSON with its provenance (commit, command line, CPU model and vector extensions,
jax devices). See :mod:`jaxcomp.apps.bench`.

Example::

    jaxcomp bench --size 1280x720 --repeats 10 --out eval/results/bench_graph.json
    jaxcomp bench --depth net --size 320x180 832x468 --depth-short-side 280
    jaxcomp bench --device gpu --frames 3
"""

from __future__ import annotations

import argparse
import sys

from jaxcomp.cli.options import parse_size


def _size(text: str) -> tuple[int, int]:
    """``--size`` WxH, each side at least :data:`jaxcomp.apps.bench.MIN_SIDE`."""
    from jaxcomp.apps.bench import MAX_SIDE, MIN_SIDE

    w, h = parse_size(text)
    for side, value in (("width", w), ("height", h)):
        if not MIN_SIDE <= value <= MAX_SIDE:
            raise argparse.ArgumentTypeError(f"{side} must be an integer in [{MIN_SIDE}, "
                                             f"{MAX_SIDE}], got {value}")
    return w, h


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``bench`` arguments (ranges from :class:`jaxcomp.apps.bench.BenchConfig`)."""
    from jaxcomp.apps.bench import DEFAULT_SIZES, BenchConfig
    from jaxcomp.cli.options import add_progress
    from jaxcomp.domains import arg_type
    from jaxcomp.graph import GraphSpec

    t = lambda name: arg_type(BenchConfig, name)  # noqa: E731
    sizes = " ".join(f"{w}x{h}" for w, h in DEFAULT_SIZES)
    parser.add_argument("--size", nargs="+", type=_size, default=None, metavar="WxH",
                        help=f"image sizes (default {sizes})")
    parser.add_argument("--depth", default="sensor", metavar="sensor|net|CKPT",
                        help="depth source: the synthetic sensor depth and the default fill "
                        "policy (default), 'net' (Depth Anything V2 ViT-S with random weights) "
                        "or a depth checkpoint")
    parser.add_argument("--depth-short-side", type=arg_type(GraphSpec, "depth_short_side"),
                        default=None, metavar="PX", help="the depth network's input short side, "
                        "a multiple of 14 (default: the model's own, 518 for 'net'; DAv2 "
                        "resizes every input to it)")
    parser.add_argument("--inpaint", default=None, metavar="none|shipped|CKPT",
                        help="hole filler: none for push-pull (the default), shipped for the "
                        "package's network, or an inpaint checkpoint")
    parser.add_argument("--frames", type=t("frames"), default=1, metavar="N",
                        help="future frames per compensate call (default 1)")
    parser.add_argument("--repeats", type=t("repeats"), default=10, metavar="N",
                        help="timed calls of each function after one warm-up (default 10)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "gpu"),
                        help="where the arrays live (default cpu; gpu is refused without one)")
    parser.add_argument("--no-ground", action="store_true",
                        help="do not time the ground memory of --attitude ground (its update "
                        "per received frame, and the display with it against hold)")
    parser.add_argument("--out", metavar="FILE.json", help="also write the results here")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark; prints the table (and writes ``--out``)."""
    from jaxcomp._io import check_output, provenance, write_json
    from jaxcomp.apps.bench import DEFAULT_SIZES, BenchConfig, format_table, run_bench
    from jaxcomp.errors import ConfigError, UsageError
    from jaxcomp.graph import GraphSpec

    if args.out:  # refused before the minutes of work
        check_output(args.out, "file", suffixes=(".json",), what="--out")
    argv = getattr(args, "_argv", None) or ["jaxcomp", *sys.argv[1:]]
    prov = provenance(argv)  # at the start: the code that runs
    try:
        spec = GraphSpec(depth=args.depth, depth_short_side=args.depth_short_side,
                         inpaint=args.inpaint)
    except ConfigError as e:  # options that do not fit together: a usage error (exit 2)
        raise UsageError(str(e).removeprefix("graph: ")) from None
    config = BenchConfig(sizes=tuple(args.size) if args.size else DEFAULT_SIZES, graph=spec,
                         frames=args.frames, repeats=args.repeats, device=args.device,
                         ground=not args.no_ground)
    result = run_bench(config, progress=not args.no_progress)
    print(format_table(result))
    if args.out:
        result["provenance"] = prov
        write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0
