"""``validate_sequence``: every problem of a sequence directory, images decoded and checked."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from jaxcomp._progress import tqdm
from jaxcomp.data.sequence.parse import _load_meta, _parse_commands, _parse_frames
from jaxcomp.data.sequence.reader import read_image
from jaxcomp.data.sequence.schema import SequenceMeta
from jaxcomp.errors import SequenceError

_PROGRESS_MIN_FRAMES = 200


def _check_image(path: Path, kind: str, frame: int, meta: SequenceMeta, errors: list[str]) -> None:
    try:
        _, img = read_image(path, kind, frame, meta)
    except SequenceError as e:
        errors.append(str(e))
        return
    if kind == "depth" and path.suffix.lower() != ".png":
        errors.append(f"{path}: depth image must be PNG (frame {frame})")


def _progress(total: int, desc: str, enabled: bool | None):
    if enabled is None:
        enabled = total >= _PROGRESS_MIN_FRAMES and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, leave=False)


def validate_sequence(
    path: str | os.PathLike, check_images: bool = True, progress: bool | None = False,
    warnings: list[str] | None = None,
) -> list[str]:
    """Checks a sequence directory and lists every problem found.

    It checks everything the readers and the later stages rely on: the metadata, frames.csv
    (finite, strictly increasing timestamps, finite poses with unit quaternions, finite
    commands, or empty ones where sequence.json says has_commands false, images inside the
    directory), commands.csv when present (at least one row, finite values, sorted times; none
    without commands) and, with ``check_images``, that every image decodes as a
    complete PNG (or JPEG, for colour) of the right type and size.

    Args:
      path: the sequence directory.
      check_images: also decode every image and check its type and size (slow for long
        sequences; file existence is always checked).
      progress: show a tqdm bar while checking images (None: only for many frames on a TTY).
      warnings: if given, lines about valid but unlikely values (a principal point outside the
        image, a depth_scale that cannot store part of depth_range) are appended to it.

    Returns:
      One line per problem, each naming the file (and frame); empty when the sequence is valid.
    """
    seq = Path(path)
    errors: list[str] = []
    if not seq.is_dir():
        return [f"{seq}: not a directory" if seq.exists() else f"{seq}: missing sequence directory"]
    meta = _load_meta(seq, errors, warnings)
    has_commands = meta is None or meta.has_commands
    table = _parse_frames(seq, errors, has_commands)
    _parse_commands(seq, errors, has_commands)
    if check_images and meta is not None and table is not None:
        with _progress(len(table.rgb), f"check {seq.name}", progress) as bar:
            for i, (r, d) in enumerate(zip(table.rgb, table.depth, strict=True)):
                _check_image(seq / r, "rgb", i, meta, errors)
                if d:
                    _check_image(seq / d, "depth", i, meta, errors)
                bar.update(1)
    return errors
