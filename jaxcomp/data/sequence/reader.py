"""``load_sequence``: a sequence directory opened lazily (images decoded on access)."""

from __future__ import annotations

import contextlib
import os
import zlib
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

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def image_kind(data: bytes) -> str | None:
    """"png" or "jpeg" from an image file's first bytes (not its name), else None."""
    if data.startswith(_PNG_MAGIC):
        return "png"
    if data.startswith(_JPEG_MAGIC):
        return "jpeg"
    return None


@contextlib.contextmanager
def quiet_cv2():
    """OpenCV's own logging silenced for the block: it prints a broken PNG header to stderr
    itself, beside the one error line jaxcomp prints for it."""
    old = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(old)


def png_intact(data) -> bool:
    """Whether PNG bytes are whole: every chunk present up to IEND, and each chunk's CRC right.

    libpng reports a damaged chunk with ``fprintf`` to the process's stderr (``libpng error:
    IDAT: incorrect data check``), past OpenCV's logging, beside the one line jaxcomp prints;
    a damaged file is told here first and never handed to it. (Redirecting file descriptor 2
    around the decode instead loses what other threads write meanwhile, and concurrent
    decodes can leave it pointing at /dev/null.) A stream damaged under correct CRCs, which
    a copy or a transfer does not make, can still make libpng print.
    """
    mv = memoryview(data).cast("B")
    n, off = len(mv), len(_PNG_MAGIC)
    while off + 12 <= n:
        length = int.from_bytes(mv[off:off + 4], "big")
        end = off + 8 + length
        if end + 4 > n:
            return False
        if zlib.crc32(mv[off + 4:end]) != int.from_bytes(mv[end:end + 4], "big"):
            return False
        if bytes(mv[off + 4:off + 8]) == b"IEND":
            return True
        off = end + 4
    return False


def imdecode(data, flags: int) -> np.ndarray | None:
    """``cv2.imdecode`` of PNG or JPEG bytes (or a uint8 array of them), quietly: None for
    bytes that are not an image or are damaged, with nothing printed by OpenCV or libpng."""
    buf = np.frombuffer(data, np.uint8) if isinstance(data, bytes | bytearray | memoryview) \
        else np.asarray(data, np.uint8)
    if bytes(buf[:8]) == _PNG_MAGIC and not png_intact(buf):
        return None
    with quiet_cv2():
        return cv2.imdecode(buf, flags)


def decode_image(data: bytes) -> np.ndarray | None:
    """Decodes PNG or JPEG bytes as stored (cv2.IMREAD_UNCHANGED: BGR order, 8 or 16 bits).

    Returns:
      The (H, W) or (H, W, C) image, or None when the bytes are not a PNG or JPEG image or are
      truncated or corrupt.
    """
    if image_kind(data) is None:
        return None
    return imdecode(data, cv2.IMREAD_UNCHANGED)


def image_problem(img: np.ndarray, kind: str, meta: SequenceMeta) -> str | None:
    """Why a decoded image cannot be a frame's ``kind`` ("rgb" or "depth") image, or None.

    An rgb image is 8-bit with 3 channels, a depth image 16-bit with one; both are
    meta.width x meta.height.
    """
    ch = 1 if img.ndim == 2 else img.shape[2]
    if kind == "rgb" and (img.dtype != np.uint8 or ch != 3):
        return f"rgb image must be 8-bit 3-channel, got {img.dtype} with {ch} channel(s)"
    if kind == "depth" and (img.dtype != np.uint16 or img.ndim != 2):
        return f"depth image must be 16-bit single channel, got {img.dtype} with {ch} channel(s)"
    h, w = img.shape[:2]
    if (w, h) != (meta.width, meta.height):
        return f"wrong image size {w}x{h} (sequence.json says {meta.width}x{meta.height})"
    return None


def read_image(path: Path, kind: str, frame: int, meta: SequenceMeta) -> tuple[bytes, np.ndarray]:
    """Reads and decodes one frame image and checks it (:func:`image_problem`).

    Returns:
      (the file's bytes, the decoded image as stored: BGR (H, W, 3) uint8 or (H, W) uint16).

    Raises:
      SequenceError: naming the file and the frame, if it is missing, unreadable, undecodable,
        or of the wrong type or size.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SequenceError(f"{path}: missing {kind} image (frame {frame})") from None
    except OSError as e:
        raise SequenceError(f"{path}: cannot read {kind} image (frame {frame}): "
                            f"{e.strerror or e}") from None  # fmt: skip
    img = decode_image(data)
    if img is None:
        formats = "PNG or JPEG" if kind == "rgb" else "PNG"
        raise SequenceError(f"{path}: cannot decode {kind} image (frame {frame}): not a "
                            f"complete {formats} file")  # fmt: skip
    why = image_problem(img, kind, meta)
    if why is not None:
        raise SequenceError(f"{path}: {why} (frame {frame})")
    return data, img


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    Attributes:
      index: frame index.
      timestamp: seconds (float64).
      rgb: (H, W, 3) uint8 image.
      depth: (H, W) float32 metres (0 = unknown), or None when the frame has no depth.
      pose: (4, 4) float64 T_world_camera.
      v: forward-velocity command in effect [m/s] (NaN in a sequence without commands).
      omega: yaw-rate command in effect [rad/s] (NaN in a sequence without commands).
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
      frame_commands: (N, 2) float64 (v, omega) in effect at each frame (NaN without
        commands).
      has_depth: whether every frame has a depth image.
      has_commands: False when sequence.json says ``"has_commands": false`` (the sequence
        records no operator commands: :meth:`commands` is empty).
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
        self.has_commands = bool(meta.has_commands)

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

    def rgb(self, i: int) -> np.ndarray:
        """Decodes frame i's colour image.

        Returns:
          (H, W, 3) uint8 RGB.

        Raises:
          SequenceError: if the file is missing or cannot be decoded or has the wrong size/type.
        """
        _, img = read_image(self.rgb_path(i), "rgb", self._index(i), self.meta)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth(self, i: int) -> np.ndarray | None:
        """Decodes frame i's depth image.

        Returns:
          (H, W) float32 metres (0 = unknown), or None if the frame has no depth.

        Raises:
          SequenceError: if the file is missing or cannot be decoded, is not 16-bit single
            channel or has the wrong size.
        """
        path = self.depth_path(i)
        if path is None:
            return None
        _, img = read_image(path, "depth", self._index(i), self.meta)
        return img.astype(np.float32) / np.float32(self.meta.depth_scale)

    def commands(self) -> tuple[np.ndarray, np.ndarray]:
        """Every operator command.

        Returns:
          times: (M,) float64 seconds.
          values: (M, 2) float64 (v, omega). From commands.csv when present, otherwise the
            per-frame commands at the frame timestamps; M = 0 in a sequence without commands
            (``has_commands`` False).
        """
        if not self.has_commands:
            return np.zeros(0, np.float64), np.zeros((0, 2), np.float64)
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
    has_commands = meta is None or meta.has_commands
    if validate:
        table = _parse_frames(seq, errors, has_commands)
    else:
        table = _parse_frames_unchecked(seq, errors, has_commands)
    commands = _parse_commands(seq, errors, has_commands)
    if errors or meta is None or table is None:
        raise SequenceError(_summarise(errors))
    return Sequence(seq, meta, table, commands)
