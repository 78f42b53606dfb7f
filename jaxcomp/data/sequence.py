"""The ``jaxcomp-sequence/1`` on-disk format: metadata, a lazy reader, a validator and a writer.

Layout of a sequence directory::

    <seq>/sequence.json      metadata (see SequenceMeta)
    <seq>/frames.csv         index,timestamp,rgb,depth,tx,ty,tz,qx,qy,qz,qw,v,omega
    <seq>/rgb/000000.png     8-bit RGB, PNG or JPEG
    <seq>/depth/000000.png   16-bit single channel; metres = value / depth_scale; 0 = unknown
    <seq>/commands.csv       optional: timestamp,v,omega for every operator command

* ``timestamp`` is seconds (float64), absolute or relative; readers must not assume either.
  Timestamps are authoritative, ``rate_hz`` is nominal. Frame timestamps strictly increase.
* ``rgb``/``depth`` are paths relative to the sequence directory; ``depth`` may be empty.
* (tx, ty, tz, qx, qy, qz, qw) is the camera-to-world pose T_world_camera, camera axes OpenCV
  (x right, y down, z forward). Floats are written with ``repr`` so they round-trip exactly.
* ``v`` [m/s], ``omega`` [rad/s] are the velocity command in effect at the frame's timestamp.
* Images are rectified pinhole images (no distortion). ``K`` maps camera to pixel coordinates
  with pixel centres at integer coordinates.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from jaxcomp.data.poses import pose_from_tq, pose_to_tq
from jaxcomp.errors import SequenceError

__all__ = [
    "FORMAT",
    "STAGES",
    "FRAMES_HEADER",
    "COMMANDS_HEADER",
    "SequenceMeta",
    "Frame",
    "Sequence",
    "load_sequence",
    "validate_sequence",
    "SequenceWriter",
]

FORMAT = "jaxcomp-sequence/1"
STAGES = ("early", "middle", "late", "unknown")
FRAMES_HEADER = (
    "index", "timestamp", "rgb", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "v", "omega",
)  # fmt: skip
COMMANDS_HEADER = ("timestamp", "v", "omega")
_QUAT_TOL = 1e-3  # | |q| - 1 | allowed in frames.csv
_ROT_TOL = 1e-4  # max |R^T R - I| allowed for T_base_camera and written poses
_PROGRESS_MIN_FRAMES = 200


def _fmt(x: float) -> str:
    """Shortest string that parses back to the same float64 (Python's repr)."""
    return repr(float(x))


@dataclass(frozen=True)
class SequenceMeta:
    """The contents of ``sequence.json``.

    Attributes:
      name: sequence name.
      stage: crop stage, one of "early", "middle", "late", "unknown".
      rate_hz: nominal frame rate [Hz] (the timestamps are authoritative).
      width: image width [px].
      height: image height [px].
      K: (3, 3) float64 pinhole intrinsics.
      depth_scale: depth PNG value per metre (1000 = millimetres).
      depth_range: (min, max) metres of valid depth.
      T_base_camera: (4, 4) float64 pose of the optical frame in the robot base frame
        (p_base = T_base_camera @ p_cam).
      source: optional free-form JSON object describing where the data came from.
    """

    name: str
    stage: str
    rate_hz: float
    width: int
    height: int
    K: np.ndarray
    depth_scale: float
    depth_range: tuple[float, float]
    T_base_camera: np.ndarray
    source: dict | None = field(default=None)

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        T = np.array(self.T_base_camera, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"SequenceMeta.K must be 3x3, got shape {K.shape}")
        if T.shape != (4, 4):
            raise ValueError(f"SequenceMeta.T_base_camera must be 4x4, got shape {T.shape}")
        K.flags.writeable = False
        T.flags.writeable = False
        dr = tuple(float(x) for x in self.depth_range)
        if len(dr) != 2:
            raise ValueError(f"SequenceMeta.depth_range must be [min, max], got {dr}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_base_camera", T)
        object.__setattr__(self, "depth_range", dr)
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SequenceMeta):
            return NotImplemented
        return self.to_json() == other.to_json()

    __hash__ = None  # holds numpy arrays

    def to_json(self) -> dict:
        """Returns the ``sequence.json`` object (JSON-serialisable)."""
        d: dict[str, Any] = {
            "format": FORMAT,
            "name": self.name,
            "stage": self.stage,
            "rate_hz": self.rate_hz,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "depth_scale": self.depth_scale,
            "depth_range": list(self.depth_range),
            "T_base_camera": self.T_base_camera.tolist(),
        }
        if self.source is not None:
            d["source"] = self.source
        return d

    @classmethod
    def from_json(
        cls, d: Any, path_for_errors: str | os.PathLike = "sequence.json"
    ) -> SequenceMeta:
        """Parses and checks a ``sequence.json`` object.

        Args:
          d: the decoded JSON object.
          path_for_errors: file named in error messages.

        Raises:
          SequenceError: naming the file and the first problem found.
        """
        errors: list[str] = []
        meta = _meta_from_json(d, str(path_for_errors), errors)
        if errors or meta is None:
            raise SequenceError(_summarise(errors))
        return meta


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


def _summarise(errors: list[str]) -> str:
    if not errors:
        return "unknown sequence error"
    more = len(errors) - 1
    return errors[0] + (f" (and {more} more problem{'s' * (more > 1)})" if more else "")


def _finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _matrix(x: Any, n: int) -> np.ndarray | None:
    """Returns x as a finite (n, n) float64 array, or None."""
    if not isinstance(x, list) or len(x) != n:
        return None
    if not all(isinstance(r, list) and len(r) == n and all(map(_finite_number, r)) for r in x):
        return None
    return np.array(x, dtype=np.float64)


def _meta_from_json(d: Any, where: str, errors: list[str]) -> SequenceMeta | None:
    """Checks every field of sequence.json, appending one line per problem to ``errors``."""
    n0 = len(errors)
    if not isinstance(d, dict):
        errors.append(f"{where}: top level must be a JSON object")
        return None
    fmt = d.get("format")
    if fmt is None:
        errors.append(f"{where}: missing 'format' (expected {FORMAT!r})")
    elif fmt != FORMAT:
        errors.append(f"{where}: unknown format {fmt!r} (expected {FORMAT!r})")
    required = ("name", "stage", "rate_hz", "width", "height", "K", "depth_scale",
                "depth_range", "T_base_camera")  # fmt: skip
    missing = [k for k in required if k not in d]
    for k in missing:
        errors.append(f"{where}: missing key {k!r}")
    if "name" in d and not isinstance(d["name"], str):
        errors.append(f"{where}: 'name' must be a string, got {d['name']!r}")
    if "stage" in d and d["stage"] not in STAGES:
        errors.append(f"{where}: bad stage {d['stage']!r} (expected one of {', '.join(STAGES)})")
    if "rate_hz" in d and not (_finite_number(d["rate_hz"]) and d["rate_hz"] > 0):
        errors.append(f"{where}: rate_hz must be a positive number, got {d['rate_hz']!r}")
    for k in ("width", "height"):
        v = d.get(k)
        if k in d and not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            errors.append(f"{where}: {k} must be a positive integer, got {v!r}")
    K = None
    if "K" in d:
        K = _matrix(d["K"], 3)
        if K is None:
            errors.append(f"{where}: invalid K: must be a 3x3 list of finite numbers")
        elif not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and K[2, 0] == 0
                  and K[2, 1] == 0 and K[2, 2] == 1):  # fmt: skip
            errors.append(
                f"{where}: invalid K {K.tolist()}: need fx > 0, fy > 0, "
                "K[1][0] = K[2][0] = K[2][1] = 0 and K[2][2] = 1"
            )
            K = None
    if "depth_scale" in d and not (_finite_number(d["depth_scale"]) and d["depth_scale"] > 0):
        errors.append(f"{where}: depth_scale must be > 0, got {d['depth_scale']!r}")
    if "depth_range" in d:
        dr = d["depth_range"]
        if not (isinstance(dr, list) and len(dr) == 2 and all(map(_finite_number, dr))
                and 0 <= dr[0] < dr[1]):  # fmt: skip
            errors.append(f"{where}: depth_range must be [min, max], 0 <= min < max, got {dr!r}")
    T = None
    if "T_base_camera" in d:
        T = _matrix(d["T_base_camera"], 4)
        if T is None:
            errors.append(f"{where}: invalid T_base_camera: must be a 4x4 list of finite numbers")
        else:
            R = T[:3, :3]
            if not np.array_equal(T[3], [0, 0, 0, 1]):
                errors.append(f"{where}: T_base_camera last row must be [0, 0, 0, 1]")
            elif np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
                errors.append(f"{where}: T_base_camera rotation is not a proper rotation matrix")
    src = d.get("source")
    if src is not None and not isinstance(src, dict):
        errors.append(f"{where}: 'source' must be a JSON object or null, got {type(src).__name__}")
    if len(errors) > n0:
        return None
    return SequenceMeta(
        name=d["name"], stage=d["stage"], rate_hz=d["rate_hz"], width=d["width"],
        height=d["height"], K=K, depth_scale=d["depth_scale"],
        depth_range=tuple(d["depth_range"]), T_base_camera=T, source=src,
    )  # fmt: skip


@dataclass
class _Table:
    """Parsed frames.csv columns."""

    index: np.ndarray
    timestamps: np.ndarray
    rgb: list[str]
    depth: list[str]
    tq: np.ndarray  # (N, 7) tx ty tz qx qy qz qw
    commands: np.ndarray  # (N, 2)


def _read_csv(path: Path, header: tuple[str, ...], errors: list[str]) -> list[list[str]] | None:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        errors.append(f"{path}: cannot read: {e.strerror or e}")
        return None
    except (UnicodeDecodeError, csv.Error) as e:
        errors.append(f"{path}: not a CSV text file: {e}")
        return None
    if not rows:
        errors.append(f"{path}: empty file (expected header {','.join(header)})")
        return None
    if tuple(c.strip() for c in rows[0]) != header:
        errors.append(f"{path}: bad header {','.join(rows[0])!r} (expected {','.join(header)!r})")
        return None
    return rows[1:]


def _frame_rows(seq: Path, errors: list[str]) -> tuple[Path, list[list[str]] | None]:
    """frames.csv's path and its non-blank data rows (None after reporting a problem)."""
    path = seq / "frames.csv"
    if not path.is_file():
        errors.append(f"{path}: missing file")
        return path, None
    rows = _read_csv(path, FRAMES_HEADER, errors)
    if rows is None:
        return path, None
    return path, [r for r in rows if r]  # tolerate blank lines (e.g. a trailing one)


def _parse_frames(seq: Path, errors: list[str]) -> _Table | None:
    path, rows = _frame_rows(seq, errors)
    if rows is None:
        return None
    n0 = len(errors)
    if not rows:
        errors.append(f"{path}: no frames")
        return None
    n = len(rows)
    index = np.zeros(n, dtype=np.int64)
    nums = np.zeros((n, 10), dtype=np.float64)  # timestamp, tx..qw, v, omega
    unparsed = np.zeros((n, 10), dtype=bool)  # already reported: skip the value checks
    rgb: list[str] = []
    depth: list[str] = []
    cols = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "v", "omega")
    for row_no, r in enumerate(rows):
        line = row_no + 2
        if len(r) != len(FRAMES_HEADER):
            errors.append(
                f"{path}: line {line}: {len(r)} fields, expected {len(FRAMES_HEADER)}"
            )
            unparsed[row_no] = True
            rgb.append("")
            depth.append("")
            continue
        try:
            index[row_no] = int(r[0])
            if index[row_no] != row_no:
                errors.append(f"{path}: line {line}: index {r[0]} should be {row_no} (row number)")
        except ValueError:
            errors.append(f"{path}: line {line}: index {r[0]!r} is not an integer")
        for j, (name, s) in enumerate(zip(cols, [r[1], *r[4:]], strict=True)):
            try:
                nums[row_no, j] = float(s)
            except ValueError:
                errors.append(f"{path}: frame {row_no}: {name} {s!r} is not a number")
                unparsed[row_no, j] = True
        rgb.append(r[2].strip())
        depth.append(r[3].strip())
    ts, tq, cmd = nums[:, 0], nums[:, 1:8], nums[:, 8:10]
    for i in range(n):
        # Values that failed to parse were reported already; check only the others.
        if not unparsed[i, 0]:
            if not np.isfinite(ts[i]):
                errors.append(f"{path}: frame {i}: timestamp is not finite ({float(ts[i])!r})")
            elif (i > 0 and not unparsed[i - 1, 0] and np.isfinite(ts[i - 1])
                  and ts[i] <= ts[i - 1]):
                errors.append(
                    f"{path}: frame {i}: non-monotonic timestamp {float(ts[i])!r} "
                    f"(not after frame {i - 1}'s {float(ts[i - 1])!r})"
                )
        if not np.any(unparsed[i, 1:8]):
            if not np.all(np.isfinite(tq[i])):
                errors.append(f"{path}: frame {i}: NaN/inf in pose {tq[i].tolist()}")
            else:
                qn = float(np.linalg.norm(tq[i, 3:]))
                if abs(qn - 1.0) > _QUAT_TOL:
                    errors.append(f"{path}: frame {i}: non-unit quaternion (|q| = {qn:.6g})")
        if not np.any(unparsed[i, 8:]) and not np.all(np.isfinite(cmd[i])):
            errors.append(f"{path}: frame {i}: NaN/inf in command (v, omega) {cmd[i].tolist()}")
        for kind, p in (("rgb", rgb[i]), ("depth", depth[i])):
            if not p:
                if kind == "rgb" and len(rows[i]) == len(FRAMES_HEADER):
                    errors.append(f"{path}: frame {i}: empty rgb path")
                continue
            if os.path.isabs(p) or ".." in Path(p).parts:
                errors.append(f"{path}: frame {i}: {kind} path {p!r} must be relative and inside")
            elif not (seq / p).is_file():
                errors.append(f"{seq / p}: missing {kind} image (frame {i})")
    if len(errors) > n0:
        return None
    return _Table(index, ts, rgb, depth, tq, cmd)


def _parse_commands(seq: Path, errors: list[str]) -> np.ndarray | None:
    """Returns (M, 3) float64 rows (timestamp, v, omega) of commands.csv, or None if absent."""
    path = seq / "commands.csv"
    if not path.exists():
        return None
    rows = _read_csv(path, COMMANDS_HEADER, errors)
    if rows is None:
        return None
    rows = [r for r in rows if r]
    out = np.zeros((len(rows), 3), dtype=np.float64)
    n0 = len(errors)
    for i, r in enumerate(rows):
        line = i + 2
        if len(r) != 3:
            errors.append(f"{path}: line {line}: {len(r)} fields, expected 3")
            continue
        try:
            out[i] = [float(x) for x in r]
        except ValueError:
            errors.append(f"{path}: line {line}: not numbers: {','.join(r)!r}")
            continue
        if not np.all(np.isfinite(out[i])):
            errors.append(f"{path}: line {line}: NaN/inf in command {','.join(r)}")
        elif i > 0 and out[i, 0] < out[i - 1, 0]:
            errors.append(
                f"{path}: line {line}: non-monotonic timestamp {out[i, 0]!r} "
                f"(before the previous {out[i - 1, 0]!r})"
            )
    return None if len(errors) > n0 else out


def _load_meta(seq: Path, errors: list[str]) -> SequenceMeta | None:
    path = seq / "sequence.json"
    if not path.is_file():
        errors.append(f"{path}: missing file")
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        errors.append(f"{path}: cannot read: {e}")
        return None
    except json.JSONDecodeError as e:
        errors.append(f"{path}: invalid JSON: {e}")
        return None
    return _meta_from_json(d, str(path), errors)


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


def _parse_frames_unchecked(seq: Path, errors: list[str]) -> _Table | None:
    """Reads frames.csv with only the checks needed to build arrays (validate=False)."""
    path, rows = _frame_rows(seq, errors)
    if rows is None:
        return None
    try:
        nums = np.array([[r[1], *r[4:]] for r in rows], dtype=np.float64).reshape(-1, 10)
        index = np.array([int(r[0]) for r in rows], dtype=np.int64)
    except (ValueError, IndexError) as e:
        errors.append(f"{path}: malformed row: {e}")
        return None
    return _Table(
        index,
        nums[:, 0],
        [r[2].strip() for r in rows],
        [r[3].strip() for r in rows],
        nums[:, 1:8],
        nums[:, 8:10],
    )


class SequenceWriter:
    """Writes a ``jaxcomp-sequence/1`` directory atomically.

    Frames go into ``<path>.partial-XXXX`` next to the target; ``close()`` writes the CSV and
    JSON files and renames the directory to ``<path>``, so a killed writer never leaves something
    that looks like a complete sequence. Used as a context manager, an exception inside the
    ``with`` block removes the partial directory.

    Depth is stored as round(depth * depth_scale) in a 16-bit PNG; non-finite, non-positive and
    unrepresentable (> 65535 / depth_scale) depths are stored as 0 (unknown).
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
        self.overwrite = overwrite
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(
            tempfile.mkdtemp(prefix=self.path.name + ".partial-", dir=self.path.parent)
        )
        (self._tmp / "rgb").mkdir()
        (self._tmp / "depth").mkdir()
        self._frames = open(self._tmp / "frames.csv", "w", newline="")  # noqa: SIM115
        self._frames_csv = csv.writer(self._frames, lineterminator="\n")
        self._frames_csv.writerow(FRAMES_HEADER)
        self._commands: list[tuple[float, float, float]] = []
        self._n = 0
        self._last_t = -math.inf
        self._any_depth = False
        self._closed = False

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
        v: float,
        omega: float,
    ) -> int:
        """Writes one frame's images and appends its row.

        Args:
          timestamp: seconds; must be after the previous frame's.
          rgb: (H, W, 3) uint8 RGB.
          depth: (H, W) float metres (0/NaN = unknown), or None.
          T_world_camera: (4, 4) float camera-to-world pose (rotation within 1e-4 of orthonormal).
          v: forward-velocity command in effect [m/s].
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
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
            raise SequenceError(f"{where}: pose rotation is not a proper rotation matrix")
        v, omega = float(v), float(omega)
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise SequenceError(f"{where}: command (v, omega) = ({v}, {omega}) is not finite")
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
            [str(i), _fmt(ts), rgb_rel, depth_rel, *map(_fmt, t), *map(_fmt, quat),
             _fmt(v), _fmt(omega)]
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
        row = (float(timestamp), float(v), float(omega))
        if not all(map(math.isfinite, row)):
            raise SequenceError(f"{self.path}: command {row} is not finite")
        if self._commands and row[0] < self._commands[-1][0]:
            raise SequenceError(
                f"{self.path}: command timestamp {row[0]!r} before the previous "
                f"{self._commands[-1][0]!r}"
            )
        self._commands.append(row)

    def close(self) -> Path:
        """Finishes the sequence and renames it into place.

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
            with open(self._tmp / "sequence.json", "w") as f:
                json.dump(self.meta.to_json(), f, indent=2)
                f.write("\n")
            old = None
            if self.path.exists():
                if not self.overwrite:
                    raise SequenceError(f"{self.path}: already exists (use overwrite)")
                old = Path(tempfile.mkdtemp(prefix=self.path.name + ".old-", dir=self.path.parent))
                os.rmdir(old)
                os.rename(self.path, old)
            os.rename(self._tmp, self.path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Discards everything written so far (removes the partial directory)."""
        if not self._frames.closed:
            self._frames.close()
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._closed = True
