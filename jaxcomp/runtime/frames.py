"""What the runtime receives: the camera, a frame (encoded or decoded, with its depth and pose),
and their decoding."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from jaxcomp.data.sequence.reader import imdecode
from jaxcomp.errors import JaxcompError


# ------------------------------------------------------------------------------ the inputs
@dataclasses.dataclass(frozen=True, eq=False)
class CameraModel:
    """The robot's camera: image size, intrinsics and mount.

    Attributes:
      width, height: image size [px].
      K: (3, 3) float64 pinhole intrinsics.
      T_base_camera: (4, 4) float64 pose of the optical frame in the base frame.
    """

    width: int
    height: int
    K: np.ndarray
    T_base_camera: np.ndarray


@dataclasses.dataclass(frozen=True)
class EncodedDepth:
    """A depth image as the robot sends it: a 16-bit PNG, metres = value / scale, 0 unknown.

    Attributes:
      data: the PNG file's bytes.
      scale: units per metre (1000: millimetres).
    """

    data: bytes
    scale: float


@dataclasses.dataclass(frozen=True, eq=False)
class SourceFrame:
    """One video frame as the robot captures and sends it.

    Attributes:
      index: frame number in the source stream.
      stamp: capture time [s] (float64, the source's clock).
      rgb: the image as sent: JPEG or PNG bytes (decoded by the receiver), or (H, W, 3) uint8
        RGB.
      depth: sensor depth: (H, W) float32 metres (0 = unknown), an :class:`EncodedDepth`, or
        None.
      T_world_camera: (4, 4) float64 camera pose at the stamp (the frame's odometry, which
        travels with it), or None: the runtime takes the odometry's at the stamp
        (:meth:`Runtime.on_frame`).
    """

    index: int
    stamp: float
    rgb: bytes | np.ndarray
    depth: np.ndarray | EncodedDepth | None
    T_world_camera: np.ndarray | None = None


def decode_rgb(data: bytes | np.ndarray, where: str = "frame") -> np.ndarray:
    """JPEG/PNG bytes (or an RGB array, returned as it is) -> (H, W, 3) uint8 RGB.

    Raises:
      JaxcompError: the bytes are not a decodable image (one line naming ``where``).
    """
    if isinstance(data, np.ndarray):
        return data

    bgr = imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise JaxcompError(f"{where}: cannot decode the image ({len(data)} bytes)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def decode_depth(depth: np.ndarray | EncodedDepth | None, where: str = "frame"
                 ) -> np.ndarray | None:
    """Sensor depth as sent -> (H, W) float32 metres (0 = unknown), or None.

    Raises:
      JaxcompError: an encoded depth that is not a 16-bit single-channel PNG.
    """
    if depth is None or isinstance(depth, np.ndarray):
        return depth

    img = imdecode(depth.data, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise JaxcompError(f"{where}: depth is not a 16-bit single-channel PNG")
    return img.astype(np.float32) / np.float32(depth.scale)
