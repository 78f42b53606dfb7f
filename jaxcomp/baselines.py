"""Classical delay-compensation baselines: the last frame, crop-and-scale, a ground homography.

Each baseline is a pure function of what the compensation pipeline sees at frame t (the image
I_t, its pose, the operator's commands up to t + k, the intrinsics K and the timestamps), so the
offline evaluation compares them fairly with the compensation graph:

* :func:`last_frame` shows I_t as it is (no compensation).
* :func:`crop_and_scale` ("C+S", Moniruzzaman et al. 2022) slides and zooms a window over I_t
  by the motion the commands predict over the delay. With (dx, dy, dpsi) the base's predicted
  displacement in its own frame at t (x forward, y left, dpsi counter-clockwise, from
  :func:`predicted_motion`), the target pixel (u', v') shows the source pixel (u, v) with

      u' = cx + s (u - cx) + fx dpsi,    v' = cy + s (v - cy),    s = Z_ref / (Z_ref - dx),

  i.e. a horizontal shift of fx dpsi px (the small-angle form of fx tan(dpsi): a left turn moves
  the scene right) and a zoom about the principal point by the magnification of a fronto-
  parallel plane at the reference depth Z_ref after moving dx towards it. Z_ref is the method's
  one free parameter (:data:`CS_ZREF_DEFAULT`, tuned with
  :func:`jaxcomp.evaluation.tune_cs`). dy is ignored: the window cannot express parallax.
* :func:`homography_warp` warps I_t by the homography the ground plane induces between the
  source camera and the predicted (or recorded) target camera. For a plane n^T X = d in the
  source camera frame and the relative motion X_dst = R X_src + t,

      H_dst_src = K (R + t n^T / d) K^-1        (Hartley & Zisserman, Result 13.1)

  (:func:`ground_homography`; the brief's K (R - t n^T / d) K^-1 is the same matrix with the
  plane written n^T X + d = 0). Target pixels whose ray does not meet the ground in front of both
  cameras (the sky, the horizon) take the rotation-only homography K R^T K^-1 of the point at
  infinity instead of a meaningless mirror image of the plane.

Warps sample bilinearly (cv2, pixel centres at integer coordinates, as everywhere in jaxcomp)
and replicate the border where the window leaves I_t. Images come in as (H, W, 3) uint8 or float
in [0, 1] and go out as (F, H, W, 3) float32 in [0, 1], one image per delay.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import numpy as np

from jaxcomp import kinematics
from jaxcomp.domains import check_fields, check_value, domain_of, setting

__all__ = [
    "CS_ZREF_DEFAULT",
    "CS_ZREF_GRID",
    "CropScaleConfig",
    "predicted_motion",
    "crop_scale_matrix",
    "crop_and_scale",
    "ground_plane",
    "ground_homography",
    "homography_maps",
    "homography_warp",
    "last_frame",
]

# Z_ref [m] tuned by grid search over CS_ZREF_GRID (jaxcomp.evaluation.tune_cs, mu = eta = 1)
# on three synthetic training sequences disjoint from the evaluation ones: `jaxcomp synth
# --stage {early,middle,late} --seed {101,102,103} --frames 60 --size 320x180`, delays 1 5 10,
# stride 3. Mean PSNR [dB]: 0.5 m 18.125, 1 m 19.288, 1.5 m 19.439, 2 m 19.431, 3 m 19.421,
# 6 m 19.293, 20 m 19.139 (a flat optimum between 1.5 and 3 m).
CS_ZREF_DEFAULT = 1.5
CS_ZREF_GRID = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0)
# The zoom's denominator Z_ref - dx is kept >= this fraction of Z_ref (s <= 10): a window cannot
# magnify without bound when the robot is predicted to drive through the reference plane.
_MIN_DENOM = 0.1


@dataclasses.dataclass(frozen=True)
class CropScaleConfig:
    """Settings of the crop-and-scale baseline.

    Attributes:
      z_ref: reference depth Z_ref [m] of the zoom, s = Z_ref / (Z_ref - dx); > 0.
      mu, eta: slip gains (> 0) of the kinematic model that turns commands into motion (Eq. 1).
      substeps: integration steps per delay interval (>= 1).
    """

    z_ref: float = setting(CS_ZREF_DEFAULT, gt=0.0)
    mu: float = setting(1.0, gt=0.0)
    eta: float = setting(1.0, gt=0.0)
    substeps: int = setting(8, ge=1)

    def __post_init__(self):
        check_fields(self, prefix="CropScaleConfig.")


def _float_image(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if np.issubdtype(rgb.dtype, np.integer):
        return rgb.astype(np.float32) / 255.0
    return rgb.astype(np.float32)


def last_frame(rgb: np.ndarray, n: int) -> np.ndarray:
    """The last received frame, shown as is for each of n delays.

    Args:
      rgb: (H, W, 3) uint8 or float image.
      n: number of delays F.

    Returns:
      (F, H, W, 3) float32 copies of the frame.
    """
    im = _float_image(rgb)
    return np.repeat(im[None], n, axis=0)


@functools.partial(jax.jit, static_argnames=("substeps",))
def _rollout(command_times, commands, query_times, mu, eta, substeps):
    return kinematics.rollout_planar(np.zeros(3), command_times, commands, query_times, mu, eta,
                                     substeps, "arc")


def predicted_motion(command_times: np.ndarray, commands: np.ndarray, query_times: np.ndarray,
                     mu: float = 1.0, eta: float = 1.0, substeps: int = 8) -> np.ndarray:
    """Base motion the commands predict from the last frame to each display time.

    Args:
      command_times: (M,) float command times [s] relative to the last frame (sorted; the one
        in effect at 0 first, see :func:`jaxcomp.kinematics.zoh`).
      commands: (M, 2) float (v [m/s], omega [rad/s]).
      query_times: (F,) float display times [s] relative to the last frame, non-decreasing.
      mu, eta: slip gains of Eq. (1).
      substeps: integration steps per interval.

    Returns:
      (F, 3) float64 (dx, dy, dpsi): displacement [m] in the base frame at the last frame
      (x forward, y left) and heading change [rad], counter-clockwise positive.
    """
    out = _rollout(np.asarray(command_times, np.float32), np.asarray(commands, np.float32),
                   np.asarray(query_times, np.float32), np.float32(mu), np.float32(eta),
                   int(substeps))
    return np.asarray(out, np.float64)


def crop_scale_matrix(K: np.ndarray, dx: float, dpsi: float, z_ref: float) -> np.ndarray:
    """The (2, 3) affine map of crop-and-scale, from source to target pixels.

    u' = cx + s (u - cx) + fx dpsi and v' = cy + s (v - cy), s = Z_ref / max(Z_ref - dx,
    0.1 Z_ref) (see the module docstring).

    Args:
      K: (3, 3) intrinsics.
      dx: predicted forward displacement [m].
      dpsi: predicted heading change [rad], counter-clockwise (a left turn) positive.
      z_ref: reference depth [m].

    Returns:
      (2, 3) float64 A with [u', v'] = A [u, v, 1].
    """
    K = np.asarray(K, np.float64)
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    s = z_ref / max(z_ref - float(dx), _MIN_DENOM * z_ref)
    return np.array([[s, 0.0, cx - s * cx + fx * float(dpsi)], [0.0, s, cy - s * cy]])


def crop_and_scale(rgb: np.ndarray, K: np.ndarray, motion: np.ndarray,
                   z_ref: float = CS_ZREF_DEFAULT) -> np.ndarray:
    """Crop-and-scale prediction of the frames after each delay.

    Args:
      rgb: (H, W, 3) uint8 or float image I_t.
      K: (3, 3) intrinsics.
      motion: (F, 3) (dx, dy, dpsi) from :func:`predicted_motion`.
      z_ref: reference depth Z_ref [m], > 0.

    Returns:
      (F, H, W, 3) float32 predictions in [0, 1].

    Raises:
      ConfigError: (a ValueError) ``z_ref`` is not a finite number > 0.
    """
    # Z_ref <= 0 or NaN would divide by zero or flip the zoom: refused, not warped.
    check_value("crop_and_scale: z_ref", domain_of(CropScaleConfig, "z_ref"), z_ref)
    im = _float_image(rgb)
    h, w = im.shape[:2]
    out = np.empty((len(motion), h, w, 3), np.float32)
    for i, (dx, _, dpsi) in enumerate(np.asarray(motion)):
        A = crop_scale_matrix(K, dx, dpsi, z_ref)
        out[i] = cv2.warpAffine(im, A, (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0)


def ground_plane(T_world_camera: np.ndarray, T_base_camera: np.ndarray,
                 ground: str = "base") -> tuple[np.ndarray, float]:
    """The ground plane n^T X = d in a camera's frame.

    Args:
      T_world_camera: (4, 4) camera-to-world pose.
      T_base_camera: (4, 4) camera pose in the robot base frame.
      ground: "base", the z = 0 plane of the robot base (REP 103: the ground under the wheels,
        fixed to the robot, so it needs no world frame), or "world", the world's z = 0 plane.

    Returns:
      (n, d): (3,) unit normal (up) and the offset [m] in the camera frame; d < 0 for a camera
      above the ground.
    """
    if ground == "base":
        T = np.asarray(T_base_camera, np.float64)
    elif ground == "world":
        T = np.asarray(T_world_camera, np.float64)
    else:
        raise ValueError(f"ground must be 'base' or 'world', got {ground!r}")
    # e_z^T (R X + t) = 0  <=>  R[2]^T X = -t_z.
    return T[2, :3].copy(), float(-T[2, 3])


def _relative(T_world_src: np.ndarray, T_world_dst: np.ndarray) -> np.ndarray:
    """T_dst_src = T_world_dst^-1 T_world_src (float64)."""
    return np.linalg.inv(np.asarray(T_world_dst, np.float64)) @ np.asarray(T_world_src, np.float64)


def ground_homography(K: np.ndarray, T_world_src: np.ndarray, T_world_dst: np.ndarray,
                      n: np.ndarray, d: float) -> np.ndarray:
    """H_dst_src = K (R + t n^T / d) K^-1: maps source pixels of the plane to target pixels.

    Args:
      K: (3, 3) intrinsics of both cameras.
      T_world_src: (4, 4) source camera pose.
      T_world_dst: (4, 4) target camera pose.
      n: (3,) plane normal in the source camera frame; d: its offset, n^T X = d (d != 0).

    Returns:
      (3, 3) float64 homography (homogeneous pixel coordinates).
    """
    T = _relative(T_world_src, T_world_dst)
    R, t = T[:3, :3], T[:3, 3]
    K = np.asarray(K, np.float64)
    return K @ (R + np.outer(t, np.asarray(n, np.float64)) / d) @ np.linalg.inv(K)


def homography_maps(K: np.ndarray, T_world_src: np.ndarray, T_world_dst: np.ndarray,
                    n: np.ndarray, d: float, height: int, width: int,
                    eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each target pixel samples the source image under the ground-plane warp.

    A target pixel's ray r = K^-1 [u', v', 1] meets the plane (n_dst^T X = d_dst in the target
    frame) at lambda r, lambda = d_dst / (n_dst^T r); where lambda > 0 and the point lies in
    front of the source camera it is projected into the source (this is H_dst_src^-1). Other
    pixels use the rotation-only homography (the ray's point at infinity).

    Args:
      K: (3, 3) intrinsics; T_world_src, T_world_dst: (4, 4) poses.
      n: (3,) plane normal and d the offset in the source camera frame (:func:`ground_plane`).
      height, width: image size [px].
      eps: guard for rays parallel to the plane and points at the camera plane.

    Returns:
      (map_u, map_v, on_ground): (H, W) float32 source coordinates and (H, W) bool, True where
      the ground homography (not the rotation fallback) was used.
    """
    K = np.asarray(K, np.float64)
    T_sd = _relative(T_world_dst, T_world_src)  # maps target-camera points into the source
    R, t = T_sd[:3, :3], T_sd[:3, 3]
    n = np.asarray(n, np.float64)
    # X_src = R X_dst + t on the plane n^T X_src = d  <=>  (R^T n)^T X_dst = d - n^T t.
    n_dst, d_dst = R.T @ n, d - float(n @ t)
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                       indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3), z = 1
    denom = rays @ n_dst
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(np.abs(denom) > eps, d_dst / denom, -1.0)
    pts = lam[..., None] * rays @ R.T + t
    on_ground = (lam > 0) & (pts[..., 2] > eps)
    dirs = rays @ R.T
    src = np.where(on_ground[..., None], pts, dirs)
    z = src[..., 2]
    ok = z > eps
    zs = np.where(ok, z, 1.0)
    uv = (src[..., :2] / zs[..., None]) @ K[:2, :2].T + K[:2, 2]
    # Rays that point behind the source camera even at infinity sample far outside (the border).
    uv = np.where(ok[..., None], uv, -1e4)
    return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32), on_ground


def homography_warp(rgb: np.ndarray, K: np.ndarray, T_world_src: np.ndarray,
                    T_world_dst: np.ndarray, T_base_camera: np.ndarray,
                    ground: str = "base") -> np.ndarray:
    """Ground-plane homography prediction of the frames at the target poses.

    Args:
      rgb: (H, W, 3) uint8 or float image I_t.
      K: (3, 3) intrinsics.
      T_world_src: (4, 4) pose of I_t.
      T_world_dst: (F, 4, 4) predicted (or recorded) target poses.
      T_base_camera: (4, 4) camera pose in the base frame (for ``ground="base"``).
      ground: "base" or "world", see :func:`ground_plane`.

    Returns:
      (F, H, W, 3) float32 predictions in [0, 1].
    """
    im = _float_image(rgb)
    h, w = im.shape[:2]
    n, d = ground_plane(T_world_src, T_base_camera, ground)
    dst = np.asarray(T_world_dst, np.float64)
    out = np.empty((len(dst), h, w, 3), np.float32)
    for i, T in enumerate(dst):
        mu, mv, _ = homography_maps(K, T_world_src, T, n, d, h, w)
        out[i] = cv2.remap(im, mu, mv, interpolation=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0)
