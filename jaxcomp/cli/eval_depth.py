"""``jaxcomp eval depth --data SEQ... --ckpt CKPT [--out results.json]``: the paper's Table I.

Per sequence and stage: AbsRel and delta1 of the network's metric depth against the sequences'
depth, PSNR of reprojections to frame t + K (``--delays K``, one value, default 5) with the
predicted depth, and FPS of the depth forward. See :mod:`jaxcomp.evaluation.depth` for the
protocol and the results.json schema (which records the command line and data in
``provenance``).

The options' domains are those of :class:`jaxcomp.evaluation.DepthEvalConfig`: a bad value is
a usage error (exit 2) while parsing. ``--out``, the sequences and the checkpoint are checked
before the first frame; results.json is written at the end, or not at all.
"""

from __future__ import annotations

import argparse
import sys


class _OneDelay(argparse.Action):
    """``--delays K``: the one horizon of Table I, spelled as in every other command."""

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) != 1:
            parser.error(f"argument {option_string}: Table I takes one delay, got "
                         f"{len(values)} ({' '.join(map(str, values))})")
        setattr(namespace, self.dest, values[0])


class _Formatter(argparse.HelpFormatter):
    """Shows ``--delays K`` as taking one value (it does: :class:`_OneDelay`), not ``K [K ...]``.

    The option reads a list, as every other command's ``--delays`` does, only so that a second
    value is refused in words (Table I has one horizon) rather than as an unrecognised argument.
    """

    def _format_args(self, action, default_metavar):
        if isinstance(action, _OneDelay):
            return self._metavar_formatter(action, default_metavar)(1)[0]
        return super()._format_args(action, default_metavar)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``eval depth`` arguments."""
    from jaxcomp.cli.options import add_progress
    from jaxcomp.domains import arg_type
    from jaxcomp.evaluation.depth import DepthEvalConfig

    t = lambda name: arg_type(DepthEvalConfig, name)  # noqa: E731
    parser.formatter_class = _Formatter
    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="sequence directories (or folders of them)")  # fmt: skip
    parser.add_argument("--ckpt", required=True, metavar="CKPT",
                        help="converted checkpoint or training workdir")
    parser.add_argument("--out", metavar="FILE.json", help="results.json to write")
    parser.add_argument("--delays", dest="delay", nargs="+", type=t("delay"), action=_OneDelay,
                        default=5, metavar="K",
                        help="frames ahead for the reprojection PSNR: one integer >= 1, Table "
                        "I's one horizon (default 5; the old spelling --delay K still works)")
    # The old spelling, kept so that earlier command lines run unchanged.
    parser.add_argument("--delay", dest="delay", type=t("delay"), help=argparse.SUPPRESS)
    parser.add_argument("--stride", type=t("stride"), default=1, metavar="S",
                        help="evaluate every S-th frame (S >= 1, default 1)")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Runs Table I; writes --out at the end."""
    from jaxcomp._io import check_output, write_json
    from jaxcomp.data import resolve_sequences
    from jaxcomp.evaluation.depth import depth_table, format_depth_table

    if args.out:
        check_output(args.out, kind="file", suffixes=(".json",), what="--out")
    resolve_sequences(args.data)
    result = depth_table(args.ckpt, args.data, args.delay, args.stride,
                         progress=not args.no_progress, argv=getattr(args, "_argv", None))
    print(format_depth_table(result["results"], args.delay))
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
