"""The vocabulary shared by every command: one spelling, one metavar and one kind of help text
per option, and the argument types (:mod:`jaxcomp.domains`' value parsers, one parser per kind
of value), re-exported for the command modules.

:data:`VOCABULARY` names the metavar of each option that more than one command has (docs/cli.md
lists them; tests/cli/test_cli_vocabulary.py walks every parser against it), and
:data:`PATH_METAVARS` the kinds of path an ``--out`` (or another path option) may name.
:func:`add_progress` adds ``--no-progress``, the same in every command.
"""

from __future__ import annotations

import argparse

from jaxcomp.domains import parse_floats, parse_ints, parse_size, size_type

__all__ = ["parse_size", "size_type", "parse_ints", "parse_floats", "VOCABULARY",
           "PATH_METAVARS", "PROGRESS_HELP", "add_progress"]

# option -> its metavar in every command that has it (alternatives: a|b|c).
VOCABULARY: dict[str, str] = {
    "--data": "SEQ",
    "--delays": "K",
    "--dynamics": "FILE",
    "--size": "WxH",
    "--seed": "N",
    "--stride": "S",
    "--seconds": "S",
    "--rate": "HZ",
    "--frames": "N",
    "--delay-ms": "MS",
    "--jitter-ms": "MS",
    "--odom-delay-ms": "MS",
    "--skip": "N",
    "--ckpt": "CKPT",
    "--inpaint": "none|shipped|CKPT",
    "--stage": "STAGE",
    "--terrain": "NAME",
    "--preset": "NAME",
    "--topics": "ROLE=TOPIC",
    "--wheelbase": "M",
    "--track": "M",
    "--attitude-tau": "S",
    "--ground-fallback": "hold|damped",
}

# The kinds of path an option names, by metavar: what the help of such an option speaks of.
PATH_METAVARS: dict[str, str] = {
    "DIR": "a folder",
    "FILE": "a file",
    "FILE.json": "a JSON file",
    "SEQ": "a jaxcomp-sequence/1 folder",
    "CKPT": "a checkpoint (or a training workdir)",
    "WORKDIR": "a training workdir",
    "BAG": "a ROS bag (a .bag file, or a ROS 2 bag folder)",
}

PROGRESS_HELP = ("no progress bars (on a terminal they redraw in place; written to a file or "
                 "a pipe they are a plain line every 10 s)")


def add_progress(parser: argparse.ArgumentParser) -> None:
    """Adds ``--no-progress`` (dest ``no_progress``, default False), the same in every command."""
    parser.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)


def add_force_new(parser: argparse.ArgumentParser, outputs: str = "") -> None:
    """Adds ``--force-new`` (dest ``force_new``) to a training command, the same in each.

    Args:
      parser: the command's parser.
      outputs: the command's own outputs in the workdir beside the common ones, for the help
        (e.g. ``"dynamics.json, dynamics.png, depth/"``).
    """
    removed = ", ".join(x for x in ("config.json, checkpoints/, metrics.jsonl", outputs) if x)
    parser.add_argument("--force-new", dest="force_new", action="store_true",
                        help=f"start afresh: delete the --out workdir's previous run ({removed}) "
                             "instead of resuming it (needed when the settings or the data "
                             "differ from that run's)")
