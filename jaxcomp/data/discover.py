"""Finding ``jaxcomp-sequence/1`` directories from the paths a user names on the command line."""

from __future__ import annotations

import os
from collections.abc import Sequence as SequenceT
from pathlib import Path

from jaxcomp.errors import SequenceError


def resolve_sequences(paths: SequenceT[str | os.PathLike]) -> list[Path]:
    """Sequence directories: each path itself, or the sequences directly inside it.

    Args:
      paths: sequence directories, or directories holding sequence directories.

    Returns:
      The sequence directories, in the given order (folders expanded in sorted order).

    Raises:
      SequenceError: a path is missing or holds no sequence.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "sequence.json").is_file():
            out.append(p)
            continue
        if not p.is_dir():
            raise SequenceError(f"{p}: missing sequence directory")
        inner = sorted(q for q in p.iterdir() if (q / "sequence.json").is_file())
        if not inner:
            raise SequenceError(f"{p}: no sequence.json in it or in its sub-directories")
        out.extend(inner)
    return out
