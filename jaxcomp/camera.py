"""Pinhole camera geometry and SE(3) helpers, in jnp: differentiable and batched.

Conventions (see docs/api.md, "Conventions"):
* camera axes follow OpenCV: x right, y down, z forward; the pixel (u, v) has its centre at
  integer coordinates, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5];
* a pose is a 4x4 camera-to-world matrix; ``T_a_b`` maps points of frame b into frame a,
  p_a = T_a_b p_b;
* depth is metric z along the optical axis, in metres, 0 meaning unknown.

Every function broadcasts over leading batch axes.
"""

from __future__ import annotations

import jax.numpy as jnp

Array = jnp.ndarray


def scale_intrinsics(K: Array, sx: float, sy: float | None = None) -> Array:
    """Intrinsics of an image resized by (sx, sy).

    With pixel centres at integer coordinates, a resize maps u' + 0.5 = sx (u + 0.5), so the
    focal length scales by sx and the principal point by c' = sx (c + 0.5) - 0.5.

    Args:
      K: (..., 3, 3) float intrinsics.
      sx: new_width / old_width.
      sy: new_height / old_height (defaults to sx).

    Returns:
      (..., 3, 3) intrinsics of the resized image.
    """
    sy = sx if sy is None else sy
    K = jnp.asarray(K)
    row0 = jnp.stack([K[..., 0, 0] * sx, K[..., 0, 1] * sx, sx * (K[..., 0, 2] + 0.5) - 0.5], -1)
    row1 = jnp.stack([K[..., 1, 0] * sy, K[..., 1, 1] * sy, sy * (K[..., 1, 2] + 0.5) - 0.5], -1)
    row2 = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], K.dtype), row0.shape)
    return jnp.stack([row0, row1, row2], -2)


def resize_intrinsics(K: Array, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> Array:
    """``scale_intrinsics`` for a resize from ``old_hw`` = (H, W) to ``new_hw``."""
    return scale_intrinsics(K, new_hw[1] / old_hw[1], new_hw[0] / old_hw[0])


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> Array:
    """(H, W, 2) pixel-centre coordinates (u, v), with centres at integers."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype),
                        indexing="ij")
    return jnp.stack([u, v], -1)


def unproject(depth: Array, K: Array) -> Array:
    """Lifts a depth map to camera-frame points, y = K^-1 [u, v, 1]^T D (paper, Sec. III).

    Args:
      depth: (..., H, W) float metric z-depth.
      K: (..., 3, 3) intrinsics (broadcast against depth's batch axes).

    Returns:
      (..., H, W, 3) points in the camera frame (OpenCV axes).
    """
    h, w = depth.shape[-2:]
    uv = pixel_grid(h, w, depth.dtype)
    K = jnp.asarray(K, depth.dtype)
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    skew = K[..., 0, 1, None, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return jnp.stack([x * depth, y * depth, depth], -1)


def project(points: Array, K: Array, eps: float = 1e-9) -> tuple[Array, Array]:
    """Perspective projection of camera-frame points, X~ = [K|0] Y, then division by depth.

    Args:
      points: (..., 3) camera-frame points.
      K: (3, 3) intrinsics, or batched to broadcast against points' leading axes.
      eps: guard for the division by z.

    Returns:
      (uv, z): (..., 2) pixel coordinates and (...,) depths. Points behind the camera get
      finite but meaningless uv; callers mask them with z > 0.
    """
    K = jnp.asarray(K, points.dtype)
    z = points[..., 2]
    zs = jnp.where(jnp.abs(z) < eps, eps, z)
    x, y = points[..., 0] / zs, points[..., 1] / zs
    u = K[..., 0, 0] * x + K[..., 0, 1] * y + K[..., 0, 2]
    v = K[..., 1, 1] * y + K[..., 1, 2]
    return jnp.stack([u, v], -1), z


def inverse(T: Array) -> Array:
    """Inverse of rigid transforms, [R t]^-1 = [R^T, -R^T t]. T: (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    ti = -jnp.einsum("...ij,...j->...i", Rt, t)
    top = jnp.concatenate([Rt, ti[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], T.dtype), T.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def compose(*Ts: Array) -> Array:
    """Matrix product T_0 T_1 ... T_n of (..., 4, 4) transforms (broadcasting)."""
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def transform_points(T: Array, points: Array) -> Array:
    """Applies rigid transforms to points: p' = R p + t.

    Args:
      T: (..., 4, 4) float transforms.
      points: (..., N, 3) or (..., 3) float points, batch axes broadcast against T's.

    Returns:
      The transformed points, shaped as ``points``.
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if points.ndim != T.ndim - 1:  # (..., N, 3) against (..., 4, 4)
        R = R[..., None, :, :]
        t = t[..., None, :]
    # Multiply-adds, not a dot: XLA CPU runs (N, 3) x (3, 3) as a GEMM, 15-20x slower at 1M.
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return jnp.stack([R[..., i, 0] * x + R[..., i, 1] * y + R[..., i, 2] * z + t[..., i]
                      for i in range(3)], -1)


def relative_transform(T_world_src: Array, T_world_dst: Array) -> Array:
    """T_dst_src = T_world_dst^-1 T_world_src: maps source-camera points into the target camera.

    This is the P-bar^-1 P of the paper's projection X~ = [K|0] P-bar^-1 P Y.
    """
    return inverse(T_world_dst) @ T_world_src


def rot_x(a: Array) -> Array:
    """(..., 3, 3) rotation by angle a about x."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1),
                      jnp.stack([z, s, c], -1)], -2)


def rot_y(a: Array) -> Array:
    """(..., 3, 3) rotation by angle a about y."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1),
                      jnp.stack([-s, z, c], -1)], -2)


def rot_z(a: Array) -> Array:
    """(..., 3, 3) rotation by angle a about z."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                      jnp.stack([z, z, o], -1)], -2)


def from_rotation_translation(R: Array, t: Array) -> Array:
    """(..., 4, 4) rigid transform from R (..., 3, 3) and t (..., 3)."""
    top = jnp.concatenate([R, t[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], R.dtype), R.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def pose_from_planar(x: Array, y: Array, theta: Array, z: Array, roll: Array,
                     pitch: Array) -> Array:
    """Base pose T_world_base from a planar state and the held out-of-plane terms.

    Euler convention (intrinsic z-y'-x''): yaw theta about the world z axis first, then pitch
    about the new y axis, then roll about the newest x axis, R = Rz(theta) Ry(pitch) Rx(roll).
    This is the ROS ``tf`` RPY convention, so odometry RPY values can be used as they are.

    Args:
      x, y, theta: (...,) planar position [m] and heading [rad] of the base (REP 103: x forward).
      z, roll, pitch: (...,) height [m] and attitude [rad], held from the last odometry.

    Returns:
      (..., 4, 4) T_world_base.
    """
    x, y, theta, z, roll, pitch = jnp.broadcast_arrays(
        *[jnp.asarray(a, jnp.result_type(float)) for a in (x, y, theta, z, roll, pitch)])
    R = rot_z(theta) @ rot_y(pitch) @ rot_x(roll)
    return from_rotation_translation(R, jnp.stack([x, y, z], -1))


def planar_from_pose(T_world_base: Array) -> Array:
    """Inverse of :func:`pose_from_planar`: (..., 6) state (x, y, theta, z, roll, pitch)."""
    R = T_world_base[..., :3, :3]
    t = T_world_base[..., :3, 3]
    theta = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    pitch = jnp.arcsin(jnp.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    return jnp.stack([t[..., 0], t[..., 1], theta, t[..., 2], roll, pitch], -1)


def camera_pose(T_world_base: Array, T_base_camera: Array) -> Array:
    """T_world_camera = T_world_base T_base_camera (the camera's optical frame, OpenCV axes)."""
    return T_world_base @ T_base_camera


# The fixed rotation from a REP 103 body frame (x forward, y left, z up) to an OpenCV optical
# frame (x right, y down, z forward): the columns are the optical axes expressed in the body.
R_BODY_OPTICAL = jnp.asarray([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def look_from_base(forward: float, left: float, up: float, pitch_down: float = 0.0) -> Array:
    """A T_base_camera for a forward-looking camera mounted at (forward, left, up) metres.

    Args:
      forward, left, up: the optical centre in the base frame [m].
      pitch_down: tilt of the optical axis below the horizon [rad].

    Returns:
      (4, 4) T_base_camera with p_base = T_base_camera p_cam.
    """
    R = rot_y(jnp.asarray(pitch_down)) @ R_BODY_OPTICAL
    return from_rotation_translation(R, jnp.asarray([forward, left, up], R.dtype))
