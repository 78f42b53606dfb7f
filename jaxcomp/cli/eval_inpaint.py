"""``jaxcomp eval inpaint --data SEQ... --ckpt WORKDIR [WORKDIR...] [--out results.json]``.

The paper's Table II: Telea, push-pull and each trained filler on the graph's renders of the
sequences at the recorded poses of t + k (``--delays``, default 5 10), with PSNR, MS-SSIM,
hole-only PSNR and the fill's FPS. See :mod:`jaxcomp.evaluation.inpaint` for the protocol and
the results.json schema. Options' domains are :class:`~jaxcomp.evaluation.inpaint.
InpaintEvalConfig`'s; ``--out``, the sequences and the checkpoints are checked before the first
frame, and results.json is written at the end, or not at all.
"""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``eval inpaint`` arguments."""
    from jaxcomp.cli.options import add_progress, parse_size
    from jaxcomp.domains import arg_type
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig

    t = lambda name: arg_type(InpaintEvalConfig, name)  # noqa: E731
    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="held-out sequence directories (or folders of them), with depth")
    parser.add_argument("--ckpt", nargs="+", required=True, metavar="CKPT",
                        help="inpaint checkpoints or training workdirs (one row each)")
    parser.add_argument("--delays", nargs="+", type=t("delays"), default=[5, 10], metavar="K",
                        help="frames ahead, integers >= 1 (default 5 10)")
    parser.add_argument("--stride", type=t("stride"), default=1, metavar="S",
                        help="evaluate every S-th frame (S >= 1, default 1)")
    parser.add_argument("--gamma", type=t("gamma"),
                        help="render temperature of the baselines (default: the graph's, 1e-5; "
                             "each model renders at the gamma it was trained with)")
    parser.add_argument("--size", type=parse_size, metavar="WxH",
                        help="evaluate at WxH (frames resized; default: the sequences' size)")
    parser.add_argument("--out", metavar="FILE.json", help="results.json to write")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Runs Table II; writes --out at the end."""
    from jaxcomp._io import check_output, write_json
    from jaxcomp.errors import ConfigError, UsageError
    from jaxcomp.evaluation.inpaint import (
        InpaintEvalConfig,
        format_inpaint_table,
        inpaint_table,
    )

    if args.out:
        check_output(args.out, kind="file", suffixes=(".json",), what="--out")
    try:
        config = InpaintEvalConfig(delays=tuple(args.delays), stride=args.stride,
                                   gamma=args.gamma, size=args.size)
    except ConfigError as e:
        raise UsageError(str(e).removeprefix("eval inpaint: ")) from None
    result = inpaint_table(args.data, args.ckpt, config, progress=not args.no_progress,
                           argv=getattr(args, "_argv", None))
    print(format_inpaint_table(result["results"]))
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
