"""``SequenceWriter``: writes a ``jaxcomp-sequence/1`` directory atomically."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import staged_dir, write_json
from jaxcomp.data.poses import pose_to_tq
from jaxcomp.data.sequence.schema import (
    COMMANDS_HEADER,
    FRAMES_HEADER,
    SequenceMeta,
    _meta_from_json,
    _summarise,
    rigid_problem,
)
from jaxcomp.errors import SequenceError


def _fmt(x: float) -> str:
    """Shortest string that parses back to the same float64 (Python's repr)."""
    return repr(float(x))


class SequenceWriter:
    """Writes a ``jaxcomp-sequence/1`` directory atomically.

    Frames go into a hidden ``.<name>.partial-XXXX`` folder next to the target
    (:func:`jaxcomp._io.staged_dir`); ``close()`` writes the CSV and JSON files and renames the
    folder to ``<path>`` (with the usual permissions under the umask), so a killed writer never
    leaves something that looks like a complete sequence. Used as a context manager, an
    exception inside the ``with`` block removes the partial folder.

    Depth is stored as round(depth * depth_scale) in a 16-bit PNG; non-finite, non-positive and
    unrepresentable (> 65535 / depth_scale) depths are stored as 0 (unknown).

    A sequence whose ``meta.has_commands`` is False has no commands: its frames are added with
    ``v = omega = None`` (written as empty cells) and :meth:`add_command` refuses.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        meta: SequenceMeta,
        rgb_format: str = "png",
        jpeg_quality: int = 95,
        overwrite: bool = False,
    ) -> None:
        """Creates the partial directory.

        Args:
          path: the final sequence directory.
          meta: its metadata; images must be meta.width x meta.height.
          rgb_format: "png" (lossless) or "jpg".
          jpeg_quality: 0..100, for rgb_format "jpg".
          overwrite: replace an existing ``path`` on close.

        Raises:
          SequenceError: if ``path`` exists and overwrite is False, or arguments are invalid.
          JaxcompError: if ``path`` is a file or lies under one or in a folder that cannot be
            written.
        """
        self.path = Path(path)
        self.meta = meta
        if rgb_format not in ("png", "jpg"):
            raise SequenceError(f"{self.path}: rgb_format must be png or jpg, not {rgb_format!r}")
        if not 0 <= int(jpeg_quality) <= 100:
            raise SequenceError(f"{self.path}: jpeg_quality must be in 0..100, got {jpeg_quality}")
        errors: list[str] = []
        _meta_from_json(meta.to_json(), f"{self.path} (metadata)", errors)
        if errors:
            raise SequenceError(_summarise(errors))
        if self.path.exists() and not overwrite:
            raise SequenceError(f"{self.path}: already exists (use overwrite)")
        self.rgb_format = rgb_format
        self.jpeg_quality = int(jpeg_quality)
        self._frames = None
        self._closed = False
        self._stage = staged_dir(self.path, replace=overwrite)
        self._tmp = self._stage.__enter__()
        try:
            (self._tmp / "rgb").mkdir()
            (self._tmp / "depth").mkdir()
            self._frames = open(self._tmp / "frames.csv", "w", newline="")  # noqa: SIM115
            self._frames_csv = csv.writer(self._frames, lineterminator="\n")
            self._frames_csv.writerow(FRAMES_HEADER)
            interrupts.point("writer")
        except BaseException:
            self.abort()
            raise
        self._commands: list[tuple[float, float, float]] = []
        self._n = 0
        self._last_t = -math.inf
        self._any_depth = False

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __len__(self) -> int:
        return self._n

    def _require_open(self) -> None:
        if self._closed:
            raise SequenceError(f"{self.path}: writer is closed")

    def add_frame(
        self,
        timestamp: float,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        T_world_camera: np.ndarray,
        v: float | None,
        omega: float | None,
    ) -> int:
        """Writes one frame's images and appends its row.

        Args:
          timestamp: seconds; must be after the previous frame's.
          rgb: (H, W, 3) uint8 RGB.
          depth: (H, W) float metres (0/NaN = unknown), or None.
          T_world_camera: (4, 4) float camera-to-world pose (rotation within 1e-4 of orthonormal,
            last row [0, 0, 0, 1]).
          v: forward-velocity command in effect [m/s]; None (and ``omega`` None) exactly when
            ``meta.has_commands`` is False.
          omega: yaw-rate command in effect [rad/s].

        Returns:
          The frame's index.

        Raises:
          SequenceError: naming the frame, for a bad timestamp, image or pose.
        """
        self._require_open()
        i = self._n
        where = f"{self.path}: frame {i}"
        ts = float(timestamp)
        if not math.isfinite(ts):
            raise SequenceError(f"{where}: timestamp is not finite ({ts!r})")
        if ts <= self._last_t:
            raise SequenceError(
                f"{where}: non-monotonic timestamp {ts!r} (not after {self._last_t!r})"
            )
        H, W = self.meta.height, self.meta.width
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (H, W, 3):
            raise SequenceError(
                f"{where}: rgb must be uint8 ({H}, {W}, 3), got {rgb.dtype} {rgb.shape}"
            )
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise SequenceError(f"{where}: pose must be a finite 4x4 matrix")
        why = rigid_problem(T)
        if why is not None:
            raise SequenceError(f"{where}: pose {why}")
        if not self.meta.has_commands:
            if v is not None or omega is not None:
                raise SequenceError(f"{where}: command (v, omega) = ({v}, {omega}) given, but "
                                    "the sequence has no commands (has_commands false)")
            cmd = ["", ""]
        else:
            if v is None or omega is None:
                raise SequenceError(f"{where}: no command (v, omega) given; a sequence without "
                                    "commands has has_commands false in its metadata")
            v, omega = float(v), float(omega)
            if not (math.isfinite(v) and math.isfinite(omega)):
                raise SequenceError(f"{where}: command (v, omega) = ({v}, {omega}) is not finite")
            cmd = [_fmt(v), _fmt(omega)]
        rgb_rel = f"rgb/{i:06d}.{self.rgb_format}"
        bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.rgb_format == "jpg" else []
        if not cv2.imwrite(str(self._tmp / rgb_rel), bgr, params):
            raise SequenceError(f"{self._tmp / rgb_rel}: cannot write image")
        depth_rel = ""
        if depth is not None:
            d = np.asarray(depth, dtype=np.float64)
            if d.shape != (H, W):
                raise SequenceError(f"{where}: depth must be ({H}, {W}), got {d.shape}")
            with np.errstate(invalid="ignore"):
                q = np.round(d * self.meta.depth_scale)
                q = np.where(np.isfinite(q) & (q > 0) & (q <= 65535), q, 0)
            depth_rel = f"depth/{i:06d}.png"
            if not cv2.imwrite(str(self._tmp / depth_rel), q.astype(np.uint16)):
                raise SequenceError(f"{self._tmp / depth_rel}: cannot write image")
            self._any_depth = True
        t, quat = pose_to_tq(T)
        self._frames_csv.writerow(
            [str(i), _fmt(ts), rgb_rel, depth_rel, *map(_fmt, t), *map(_fmt, quat), *cmd]
        )  # fmt: skip
        self._last_t = ts
        self._n += 1
        return i

    def add_command(self, timestamp: float, v: float, omega: float) -> None:
        """Records one operator command (written to commands.csv on close).

        Args:
          timestamp: seconds; must not be before the previous command's.
          v: forward velocity [m/s].
          omega: yaw rate [rad/s].
        """
        self._require_open()
        if not self.meta.has_commands:
            raise SequenceError(f"{self.path}: the sequence has no commands (has_commands false)")
        row = (float(timestamp), float(v), float(omega))
        if not all(map(math.isfinite, row)):
            raise SequenceError(f"{self.path}: command {row} is not finite")
        if self._commands and row[0] < self._commands[-1][0]:
            raise SequenceError(
                f"{self.path}: command timestamp {row[0]!r} before the previous "
                f"{self._commands[-1][0]!r}"
            )
        self._commands.append(row)

    def close(self, finish: Callable[[Path], object] | None = None) -> Path:
        """Finishes the sequence and renames it into place.

        Args:
          finish: called with the complete sequence's partial folder just before it is
            renamed into place (e.g. to write a bag from it); if it raises, nothing is renamed
            and the partial folder is removed.

        Returns:
          The final sequence directory.

        Raises:
          SequenceError: if no frame was written (the partial directory is removed).
        """
        if self._closed:
            return self.path
        try:
            if self._n == 0:
                raise SequenceError(f"{self.path}: no frames written")
            self._frames.close()
            if not self._any_depth:
                (self._tmp / "depth").rmdir()
            if self._commands:
                with open(self._tmp / "commands.csv", "w", newline="") as f:
                    w = csv.writer(f, lineterminator="\n")
                    w.writerow(COMMANDS_HEADER)
                    for row in self._commands:
                        w.writerow([_fmt(x) for x in row])
            # sequence.json last: its presence marks the directory's files as complete.
            write_json(self._tmp / "sequence.json", self.meta.to_json())
            if finish is not None:
                finish(self._tmp)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._stage.__exit__(None, None, None)  # the rename into place
        return self.path

    def abort(self) -> None:
        """Discards everything written so far (removes the partial directory)."""
        if self._closed:
            return
        self._closed = True
        if self._frames is not None and not self._frames.closed:
            try:
                self._frames.close()
            except OSError:  # its last rows cannot be flushed (a full disk): removed below
                pass
        # staged_dir removes its folder when the block ends with an exception.
        why = SequenceError(f"{self.path}: writing aborted")
        self._stage.__exit__(type(why), why, None)
