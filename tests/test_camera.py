"""Camera geometry: unprojection/projection, intrinsics scaling, SE(3) helpers."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import camera

K = jnp.asarray([[342.686, 0, 407.893], [0, 342.686, 221.789], [0, 0, 1]])


def test_unproject_project_round_trip():
    rng = np.random.default_rng(0)
    depth = jnp.asarray(rng.uniform(0.5, 20, (6, 9)))
    pts = camera.unproject(depth, K)
    uv, z = camera.project(pts, K)
    np.testing.assert_allclose(z, depth, rtol=1e-6)
    np.testing.assert_allclose(uv, camera.pixel_grid(6, 9), atol=1e-3)


def test_batched_unproject():
    depth = jnp.ones((2, 3, 4))
    Ks = jnp.stack([K, K * jnp.asarray([[2, 1, 1], [1, 2, 1], [1, 1, 1]])])
    pts = camera.unproject(depth, Ks)
    assert pts.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(pts[1, ..., :2] * 2, pts[0, ..., :2], rtol=1e-5, atol=1e-6)


def test_scale_intrinsics_matches_cv2_resize():
    # A Gaussian dot at a known sub-pixel position: its centroid after cv2.resize (area
    # averaging keeps first moments) must sit where the scaled K projects the same ray.
    u, v = 400.3, 200.6
    yy, xx = np.mgrid[0:468, 0:832]
    img = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2)).astype(np.float64)
    small = cv2.resize(img, (416, 234), interpolation=cv2.INTER_AREA)
    ys, xs = np.mgrid[0:234, 0:416]
    cu, cv = (xs * small).sum() / small.sum(), (ys * small).sum() / small.sum()
    K2 = camera.resize_intrinsics(K, (468, 832), (234, 416))
    ray = np.linalg.solve(np.asarray(K), [u, v, 1.0])
    p = np.asarray(K2) @ ray
    np.testing.assert_allclose([p[0], p[1]], [cu, cv], atol=1e-3)
    assert float(K2[0, 2]) == pytest.approx((407.893 + 0.5) * 0.5 - 0.5, abs=1e-4)


def test_inverse_compose_and_relative():
    T = camera.from_rotation_translation(camera.rot_z(0.3) @ camera.rot_x(-0.2),
                                         jnp.asarray([1.0, -2.0, 0.5]))
    np.testing.assert_allclose(camera.compose(T, camera.inverse(T)), np.eye(4), atol=1e-6)
    T2 = camera.from_rotation_translation(camera.rot_y(0.1), jnp.asarray([0.2, 0.0, 0.1]))
    p = jnp.asarray([[0.3, -0.1, 2.0]])
    via_world = camera.transform_points(camera.inverse(T2), camera.transform_points(T, p))
    direct = camera.transform_points(camera.relative_transform(T, T2), p)
    np.testing.assert_allclose(via_world, direct, atol=1e-6)


def test_planar_pose_round_trip_and_convention():
    st = jnp.asarray([1.0, -2.0, 0.7, 0.25, 0.05, -0.08])
    T = camera.pose_from_planar(*st)
    np.testing.assert_allclose(camera.planar_from_pose(T), st, atol=1e-6)
    # Yaw first about world z: with zero roll/pitch the base x axis is (cos th, sin th, 0).
    T0 = camera.pose_from_planar(0.0, 0.0, 0.7, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(T0[:3, 0], [np.cos(0.7), np.sin(0.7), 0.0], atol=1e-6)
    # Positive pitch tips the nose down (REP 103: y left, rotation about +y).
    Tp = camera.pose_from_planar(0.0, 0.0, 0.0, 0.0, 0.0, 0.1)
    assert float(Tp[2, 0]) < 0


def test_look_from_base_axes():
    T = camera.look_from_base(0.1, 0.0, 0.3, pitch_down=0.0)
    R = np.asarray(T[:3, :3])
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-7)  # optical z = base forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-7)  # optical x = base right
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-7)  # optical y = base down
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-7)
