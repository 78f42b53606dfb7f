"""``jaxcomp check SEQ...``: validate jaxcomp-sequence/1 directories.

Prints ``OK <path>: N frames, WxH, depth yes/no, commands M`` for each valid sequence (M is the
number of rows of commands.csv, 0 when it is absent, ``none`` for a sequence whose
sequence.json says ``"has_commands": false``) or one line per problem, and exits 1 if any
sequence has a problem. A valid but unlikely value (a principal point outside the image, a
depth_scale that cannot store part of depth_range) prints one ``jaxcomp: warning:`` line on
stderr and does not change the exit status.
"""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``check`` arguments."""
    from jaxcomp.cli.options import add_progress

    parser.add_argument("sequences", nargs="+", metavar="SEQ", help="sequence directories")
    parser.add_argument(
        "--no-images",
        action="store_true",
        help="skip decoding images (file existence is still checked)",
    )
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Validates each sequence; returns 0 if all are valid, else 1."""
    from jaxcomp.data.sequence import load_sequence, validate_sequence

    status = 0
    for path in args.sequences:
        warnings: list[str] = []
        errors = validate_sequence(
            path, check_images=not args.no_images,
            progress=None if not args.no_progress else False, warnings=warnings,
        )  # fmt: skip
        for line in warnings:
            print(f"jaxcomp: warning: {line}", file=sys.stderr)
        if errors:
            status = 1
            for line in errors:
                print(line)
            print(f"FAIL {path}: {len(errors)} problem{'s' * (len(errors) > 1)}", file=sys.stderr)
            continue
        seq = load_sequence(path, validate=False)
        n_cmd = len(seq.commands()[0]) if seq.has_commands_file else 0
        print(
            f"OK {path}: {len(seq)} frames, {seq.meta.width}x{seq.meta.height}, "
            f"depth {'yes' if seq.has_depth else 'no'}, "
            f"commands {n_cmd if seq.has_commands else 'none (has_commands false)'}"
        )
    return status
