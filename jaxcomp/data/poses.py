"""Rigid-pose helpers in numpy float64: quaternions, 4x4 poses, slerp and pose interpolation.

Quaternions are stored as (qx, qy, qz, qw) (the ROS and ``frames.csv`` order) and represent the
rotation R = quat_to_matrix(q) acting on column vectors. A pose ``T_a_b`` is a 4x4 homogeneous
matrix with p_a = T_a_b @ p_b.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "pose_from_tq",
    "pose_to_tq",
    "slerp",
    "interpolate_poses",
    "orthonormalize",
]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Converts quaternions to rotation matrices.

    Args:
      q: (..., 4) float quaternions (qx, qy, qz, qw). They are normalised first, so any non-zero
        quaternion is accepted.

    Returns:
      (..., 3, 3) float64 rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have a last axis of 4, got shape {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # Standard unit-quaternion rotation matrix (Hamilton convention).
    R = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Converts rotation matrices to unit quaternions.

    Uses Shepperd's method (pick the largest of the four squared components, then derive the
    others from off-diagonal sums/differences), which is stable for every rotation.

    Args:
      R: (..., 3, 3) float rotation matrices.

    Returns:
      (..., 4) float64 unit quaternions (qx, qy, qz, qw) with qw >= 0.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {R.shape}")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # 4 q_i^2 for i = w, x, y, z.
    cand = np.stack(
        [1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    best = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, best[..., None], -1)[..., 0], 1e-300))
    # One candidate quaternion per choice of largest component (w, x, y, z); s = 4 q_i.
    qw_case = np.stack([(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, s / 4], axis=-1)
    qx_case = np.stack([s / 4, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s], axis=-1)
    qy_case = np.stack([(m01 + m10) / s, s / 4, (m12 + m21) / s, (m02 - m20) / s], axis=-1)
    qz_case = np.stack([(m02 + m20) / s, (m12 + m21) / s, s / 4, (m10 - m01) / s], axis=-1)
    cases = np.stack([qw_case, qx_case, qy_case, qz_case], axis=-2)
    q = np.take_along_axis(cases, best[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def pose_from_tq(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Builds 4x4 poses from translations and quaternions.

    Args:
      t: (..., 3) float translations.
      q: (..., 4) float quaternions (qx, qy, qz, qw); normalised first.

    Returns:
      (..., 4, 4) float64 homogeneous poses [[R, t], [0, 0, 0, 1]].
    """
    t = np.asarray(t, dtype=np.float64)
    R = quat_to_matrix(q)
    batch = np.broadcast_shapes(t.shape[:-1], R.shape[:-2])
    T = np.zeros(batch + (4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Splits 4x4 poses into translations and quaternions.

    Args:
      T: (..., 4, 4) float poses.

    Returns:
      t: (..., 3) float64 translations.
      q: (..., 4) float64 unit quaternions (qx, qy, qz, qw), qw >= 0.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"poses must be (..., 4, 4), got shape {T.shape}")
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation along the shortest arc.

    Args:
      q0: (..., 4) float quaternions (qx, qy, qz, qw) at alpha = 0.
      q1: (..., 4) float quaternions at alpha = 1.
      alpha: float or (...) float array of interpolation weights, broadcast against the batch.

    Returns:
      (..., 4) float64 unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    a = np.asarray(alpha, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    # q and -q are the same rotation: flip q1 so the arc is the short one.
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-9
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1 - a, np.sin((1 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Interpolates poses at query times: linear in translation, slerp in rotation.

    Args:
      times: (N,) float strictly increasing sample times.
      poses: (N, 4, 4) float poses at ``times``.
      query: (M,) float query times, each within [times[0], times[-1]].

    Returns:
      (M, 4, 4) float64 interpolated poses.

    Raises:
      ValueError: if a query time lies outside the sampled range, or times are not increasing.
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    query = np.atleast_1d(np.asarray(query, dtype=np.float64))
    if times.ndim != 1 or poses.shape != (times.shape[0], 4, 4) or times.size == 0:
        raise ValueError(f"need times (N,) and poses (N,4,4), got {times.shape}, {poses.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError("interpolate_poses: times must be strictly increasing")
    bad = (query < times[0]) | (query > times[-1]) | ~np.isfinite(query)
    if np.any(bad):
        first = float(query[np.argmax(bad)])
        raise ValueError(f"interpolate_poses: query time {first!r} outside "
                         f"[{float(times[0])!r}, {float(times[-1])!r}]")  # fmt: skip
    if times.size == 1:
        return np.repeat(poses, query.size, axis=0)
    # Segment i covers [times[i], times[i+1]].
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, times.size - 2)
    alpha = (query - times[i]) / (times[i + 1] - times[i])
    t, q = pose_to_tq(poses)
    t_q = (1 - alpha)[:, None] * t[i] + alpha[:, None] * t[i + 1]
    q_q = slerp(q[i], q[i + 1], alpha)
    return pose_from_tq(t_q, q_q)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Returns the rotation nearest to R in the Frobenius norm.

    With R = U S V^T, the nearest rotation is U diag(1, 1, det(U V^T)) V^T (the sign fix keeps
    det = +1 when R is closer to a reflection).

    Args:
      R: (3, 3) float matrix.

    Returns:
      (3, 3) float64 rotation matrix (orthonormal, det +1).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"orthonormalize expects a (3, 3) matrix, got {R.shape}")
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt
