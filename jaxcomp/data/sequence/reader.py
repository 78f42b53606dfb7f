"""``load_sequence``: a sequence directory opened lazily (images decoded on access)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from jaxcomp.data.poses import pose_from_tq
from jaxcomp.data.sequence.parse import (
    _load_meta,
    _parse_commands,
    _parse_frames,
    _parse_frames_unchecked,
    _Table,
)
from jaxcomp.data.sequence.schema import SequenceMeta, _summarise
from jaxcomp.errors import SequenceError


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    Attributes:
      index: frame index.
      timestamp: seconds (float64).
      rgb: (H, W, 3) uint8 image.
      depth: (H, W) float32 metres (0 = unknown), or None when the frame has no depth.
      pose: (4, 4) float64 T_world_camera.
      v: forward-velocity command in effect [m/s].
      omega: yaw-rate command in effect [rad/s].
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray | None
    pose: np.ndarray
    v: float
    omega: float


class Sequence:
    """A lazily-read ``jaxcomp-sequence/1`` directory.

    Metadata, timestamps, poses and commands are read on construction; images are decoded only
    when asked for (``rgb(i)``, ``depth(i)``, ``seq[i]``), so long sequences do not fill memory.

    Attributes:
      path: the sequence directory.
      meta: its SequenceMeta.
      timestamps: (N,) float64 seconds.
      poses: (N, 4, 4) float64 T_world_camera.
      frame_commands: (N, 2) float64 (v, omega) in effect at each frame.
      has_depth: whether every frame has a depth image.
    """

    def __init__(
        self,
        path: Path,
        meta: SequenceMeta,
        table: _Table,
        commands: np.ndarray | None,
    ) -> None:
        self.path = path
        self.meta = meta
        self.timestamps = table.timestamps.copy()
        self.poses = pose_from_tq(table.tq[:, :3], table.tq[:, 3:])
        self.frame_commands = table.commands.copy()
        self._rgb = table.rgb
        self._depth = table.depth
        self._commands = commands
        self.has_depth = all(self._depth)

    def __len__(self) -> int:
        return len(self.timestamps)

    def __repr__(self) -> str:
        return (
            f"Sequence({str(self.path)!r}, {len(self)} frames, "
            f"{self.meta.width}x{self.meta.height}, depth={'yes' if self.has_depth else 'no'})"
        )

    def _index(self, i: int) -> int:
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"{self.path}: frame {i} out of range (0..{n - 1})")
        return j

    def rgb_path(self, i: int) -> Path:
        """Path of frame i's colour image."""
        return self.path / self._rgb[self._index(i)]

    def depth_path(self, i: int) -> Path | None:
        """Path of frame i's depth image, or None."""
        p = self._depth[self._index(i)]
        return self.path / p if p else None

    def _check_size(self, img: np.ndarray, path: Path) -> None:
        h, w = img.shape[:2]
        if (w, h) != (self.meta.width, self.meta.height):
            raise SequenceError(
                f"{path}: wrong image size {w}x{h} "
                f"(sequence.json says {self.meta.width}x{self.meta.height})"
            )

    def rgb(self, i: int) -> np.ndarray:
        """Decodes frame i's colour image.

        Returns:
          (H, W, 3) uint8 RGB.

        Raises:
          SequenceError: if the file cannot be decoded or has the wrong size/type.
        """
        path = self.rgb_path(i)
        if not path.is_file():
            raise SequenceError(f"{path}: missing rgb image (frame {self._index(i)})")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SequenceError(f"{path}: cannot decode rgb image (frame {self._index(i)})")
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise SequenceError(f"{path}: rgb image must be 8-bit 3-channel")
        self._check_size(img, path)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth(self, i: int) -> np.ndarray | None:
        """Decodes frame i's depth image.

        Returns:
          (H, W) float32 metres (0 = unknown), or None if the frame has no depth.

        Raises:
          SequenceError: if the file cannot be decoded or is not 16-bit single channel.
        """
        path = self.depth_path(i)
        if path is None:
            return None
        if not path.is_file():
            raise SequenceError(f"{path}: missing depth image (frame {self._index(i)})")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SequenceError(f"{path}: cannot decode depth image (frame {self._index(i)})")
        if img.dtype != np.uint16 or img.ndim != 2:
            raise SequenceError(f"{path}: depth image must be 16-bit single channel")
        self._check_size(img, path)
        return img.astype(np.float32) / np.float32(self.meta.depth_scale)

    def commands(self) -> tuple[np.ndarray, np.ndarray]:
        """Every operator command.

        Returns:
          times: (M,) float64 seconds.
          values: (M, 2) float64 (v, omega). From commands.csv when present, otherwise the
            per-frame commands at the frame timestamps.
        """
        if self._commands is not None:
            return self._commands[:, 0].copy(), self._commands[:, 1:].copy()
        return self.timestamps.copy(), self.frame_commands.copy()

    @property
    def has_commands_file(self) -> bool:
        """Whether the sequence has a commands.csv."""
        return self._commands is not None

    def __getitem__(self, i: int) -> Frame:
        j = self._index(i)
        return Frame(
            index=j,
            timestamp=float(self.timestamps[j]),
            rgb=self.rgb(j),
            depth=self.depth(j),
            pose=self.poses[j].copy(),
            v=float(self.frame_commands[j, 0]),
            omega=float(self.frame_commands[j, 1]),
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


def load_sequence(path: str | os.PathLike, validate: bool = True) -> Sequence:
    """Opens a sequence directory lazily.

    Args:
      path: the sequence directory.
      validate: check metadata, frames.csv, commands.csv and image existence first (images are
        not decoded; run ``validate_sequence`` or ``jaxcomp check`` for that).

    Raises:
      SequenceError: naming the file/frame of the first problem (and how many more there are).
    """
    seq = Path(path)
    errors: list[str] = []
    if not seq.is_dir():
        raise SequenceError(f"{seq}: missing sequence directory")
    meta = _load_meta(seq, errors)
    if validate:
        table = _parse_frames(seq, errors)
    else:
        table = _parse_frames_unchecked(seq, errors)
    commands = _parse_commands(seq, errors)
    if errors or meta is None or table is None:
        raise SequenceError(_summarise(errors))
    return Sequence(seq, meta, table, commands)
