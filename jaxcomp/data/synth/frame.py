"""``synth_frame``: one ray-cast frame of a synthetic crop-row drive, with its camera.

The benchmarks' input (``jaxcomp bench``, ``eval/bench_render.py``, ``eval/bench_inpaint.py``):
the drive of a :class:`~jaxcomp.data.synth.config.SynthConfig` is simulated, the field laid out
around it, and one of its frames rendered exactly as :func:`~jaxcomp.data.synth.writer.
generate_sequence` renders it; optionally with rectangular sensor drop-outs in the depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxcomp.data.synth.camera import noisy_depth, synth_intrinsics, synth_T_base_camera
from jaxcomp.data.synth.config import SynthConfig
from jaxcomp.data.synth.raycast import render_view
from jaxcomp.data.synth.trajectory import simulate_trajectory
from jaxcomp.data.synth.world import world_for
from jaxcomp.errors import ConfigError

# A sensor drop-out is a rectangle of 1/DROPOUT_DIVISOR of each image side (at least 1 px).
DROPOUT_DIVISOR = 40


@dataclass(frozen=True)
class SynthFrame:
    """One rendered frame of a synthetic drive.

    Attributes:
      rgb: (H, W, 3) uint8 colour image.
      depth: (H, W) float32 z-depth [m]; 0 = unknown (sky, outside ``config.depth_range``,
        drop-outs); with ``config.depth_noise``, the noisy depth a sequence records.
      K: (3, 3) float64 intrinsics (the ZED 2's, scaled to W x H).
      T_world_camera: (4, 4) float64 camera-to-world pose of the rendered frame.
      poses: (N, 4, 4) float64 T_world_camera of every frame of the drive (N =
        ``config.n_frames``); ``poses[index]`` is ``T_world_camera``. These are the true
        poses the images are rendered from (a sequence records them with
        ``config.odom_noise_*``).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    poses: np.ndarray


def synth_frame(config: SynthConfig, index: int = 0, dropouts: int = 0) -> SynthFrame:
    """Renders frame ``index`` of the synthetic drive ``config`` describes.

    The depth is the exact ray-cast one, 0 outside ``config.depth_range`` (the sky included).
    With ``dropouts`` > 0, that many rectangles of 1/40 of each side (at least 1 px) are set to
    0 as well, at positions drawn from ``np.random.default_rng(config.seed)``: sensor-like
    interior holes beside the sky, for a fill policy to meet both kinds of unknown depth.

    Args:
      config: the drive (stage, size, n_frames, rate, seed, camera mount, ...).
      index: the frame to render, 0 <= index < ``config.n_frames``.
      dropouts: number of drop-out rectangles, >= 0 (they may overlap).

    Returns:
      The :class:`SynthFrame`; the same config, index and dropouts give the same arrays.

    Raises:
      ConfigError: ``index`` or ``dropouts`` out of range.
    """
    if not 0 <= index < config.n_frames:
        raise ConfigError(f"index must be in [0, {config.n_frames}) for n_frames "
                          f"{config.n_frames}, got {index}")
    if dropouts < 0:
        raise ConfigError(f"dropouts must be >= 0, got {dropouts}")
    w, h = config.width, config.height
    traj = simulate_trajectory(config)
    world = world_for(config, traj)
    K = synth_intrinsics(w, h)
    T_bc = synth_T_base_camera(config.camera_height, config.camera_forward,
                               config.camera_pitch_deg)
    # Frame by frame, as generate_sequence composes them (a stacked matmul may round apart).
    poses = np.stack([traj.T_world_base[i] @ T_bc for i in range(config.n_frames)])
    T = poses[index].copy()  # not a view: the two fields stay independent
    rgb, depth = render_view(world, K, T, w, h, config.depth_range, config.supersample)
    depth = noisy_depth(depth, config.depth_noise, config.depth_range, config.seed, index)
    if dropouts:
        rng = np.random.default_rng(config.seed)
        bh, bw = max(1, h // DROPOUT_DIVISOR), max(1, w // DROPOUT_DIVISOR)
        for y, x in zip(rng.integers(0, h - bh + 1, dropouts),
                        rng.integers(0, w - bw + 1, dropouts), strict=True):
            depth[y:y + bh, x:x + bw] = 0.0
    return SynthFrame(rgb, depth, np.asarray(K, np.float64), T, poses)
