"""The synthetic robot's camera: the TerraSentia ZED 2 left camera and its mount on the base."""

from __future__ import annotations

import math

import numpy as np

# TerraSentia ZED 2 left camera at 832x468 (REFERENCE.md).
ZED_SIZE = (832, 468)
ZED_K = np.array([[342.686, 0.0, 407.893], [0.0, 342.686, 221.789], [0.0, 0.0, 1.0]])


def synth_intrinsics(width: int, height: int) -> np.ndarray:
    """The TerraSentia ZED 2 intrinsics (832x468) scaled to width x height.

    Pixel centres sit at integer coordinates, so a scale s maps u to (u + 0.5) s - 0.5.

    Returns:
      (3, 3) float64 K.
    """
    sx, sy = width / ZED_SIZE[0], height / ZED_SIZE[1]
    K = ZED_K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def synth_T_base_camera(
    height: float = 0.35, forward: float = 0.10, pitch_down_deg: float = 6.0
) -> np.ndarray:
    """Camera pose in the robot base frame (REP 103 base: x forward, y left, z up).

    Optical z = base forward, optical x = -base y, optical y = -base z, then pitched down by
    ``pitch_down_deg`` about the optical x axis.

    Returns:
      (4, 4) float64 T_base_camera.
    """
    p = math.radians(pitch_down_deg)
    x_c = [0.0, -1.0, 0.0]
    y_c = [-math.sin(p), 0.0, -math.cos(p)]
    z_c = [math.cos(p), 0.0, -math.sin(p)]
    T = np.eye(4)
    T[:3, :3] = np.array([x_c, y_c, z_c]).T
    T[:3, 3] = [forward, 0.0, height]
    return T


def noisy_depth(depth: np.ndarray, noise: float, depth_range: tuple[float, float], seed: int,
                index: int) -> np.ndarray:
    """The synthetic depth sensor's noise: D (1 + noise e), e ~ N(0, 1) per pixel.

    Args:
      depth: (H, W) float32 exact z-depth [m], 0 unknown (kept 0).
      noise: the relative standard deviation (0: ``depth`` itself, unchanged).
      depth_range: (min, max) [m]; a noisy depth that leaves it becomes 0, as the renderer
        reports depth outside the range.
      seed: the drive's seed; index: the frame's index (each frame its own draw, so that a
        frame's noise does not depend on which others are rendered).

    Returns:
      (H, W) float32 depth.
    """
    if noise <= 0:
        return depth
    e = np.random.default_rng([int(seed), 5, int(index)]).standard_normal(depth.shape)
    out = depth * (1.0 + noise * e)
    lo, hi = depth_range
    return np.where((depth > 0) & (out >= lo) & (out <= hi), out, 0.0).astype(np.float32)
