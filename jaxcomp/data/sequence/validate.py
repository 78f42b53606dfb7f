"""``validate_sequence``: every problem of a sequence directory, images decoded and checked."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2
import numpy as np

from jaxcomp.data.sequence.parse import _load_meta, _parse_commands, _parse_frames
from jaxcomp.data.sequence.schema import SequenceMeta

_PROGRESS_MIN_FRAMES = 200


def _check_image(path: Path, kind: str, frame: int, meta: SequenceMeta, errors: list[str]) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        errors.append(f"{path}: cannot decode {kind} image (frame {frame})")
        return
    if kind == "rgb":
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            ch = 1 if img.ndim == 2 else img.shape[2]
            errors.append(
                f"{path}: rgb image must be 8-bit 3-channel, got {img.dtype} with {ch} channel(s)"
            )
    else:
        if img.dtype != np.uint16 or img.ndim != 2:
            ch = 1 if img.ndim == 2 else img.shape[2]
            errors.append(
                f"{path}: depth image must be 16-bit single channel, got {img.dtype} "
                f"with {ch} channel(s)"
            )
        if path.suffix.lower() != ".png":
            errors.append(f"{path}: depth image must be PNG")
    h, w = img.shape[:2]
    if (w, h) != (meta.width, meta.height):
        errors.append(
            f"{path}: wrong image size {w}x{h} (sequence.json says {meta.width}x{meta.height})"
        )


def _progress(total: int, desc: str, enabled: bool | None):
    from tqdm import tqdm

    if enabled is None:
        enabled = total >= _PROGRESS_MIN_FRAMES and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, leave=False)


def validate_sequence(
    path: str | os.PathLike, check_images: bool = True, progress: bool | None = False
) -> list[str]:
    """Checks a sequence directory and lists every problem found.

    Args:
      path: the sequence directory.
      check_images: also decode every image and check its type and size (slow for long
        sequences; file existence is always checked).
      progress: show a tqdm bar while checking images (None: only for many frames on a TTY).

    Returns:
      One line per problem, each naming the file (and frame); empty when the sequence is valid.
    """
    seq = Path(path)
    errors: list[str] = []
    if not seq.is_dir():
        return [f"{seq}: not a directory" if seq.exists() else f"{seq}: missing sequence directory"]
    meta = _load_meta(seq, errors)
    table = _parse_frames(seq, errors)
    _parse_commands(seq, errors)
    if check_images and meta is not None and table is not None:
        with _progress(len(table.rgb), f"check {seq.name}", progress) as bar:
            for i, (r, d) in enumerate(zip(table.rgb, table.depth, strict=True)):
                _check_image(seq / r, "rgb", i, meta, errors)
                if d:
                    _check_image(seq / d, "depth", i, meta, errors)
                bar.update(1)
    return errors
