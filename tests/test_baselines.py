"""Geometry of the classical baselines on cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcomp import baselines
from jaxcomp.data.synth import synth_T_base_camera

H, W = 48, 64
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])


def _texture(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _yaw_pose(T_world_base: np.ndarray, yaw: float, forward: float = 0.0,
              left: float = 0.0) -> np.ndarray:
    """The base pose after moving (forward, left) and turning yaw in its own frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    M = np.array([[c, -s, 0, forward], [s, c, 0, left], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return T_world_base @ M


def test_last_frame_repeats_the_input():
    rgb = _texture()
    out = baselines.last_frame(rgb, 3)
    assert out.shape == (3, H, W, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[2], rgb.astype(np.float32) / 255.0)


def test_predicted_motion_integrates_the_commands():
    # Pure yaw: v = 0, omega = 0.4 rad/s for 0.5 s with eta = 1 -> dpsi = 0.2.
    m = baselines.predicted_motion(np.array([-0.02, 0.1]), np.array([[0.0, 0.4], [0.0, 0.4]]),
                                   np.array([0.25, 0.5]))
    np.testing.assert_allclose(m, [[0, 0, 0.1], [0, 0, 0.2]], atol=1e-6)
    # Straight: 1 m/s for 0.5 s with mu = 0.8; the command before t = 0 is the one in effect.
    m = baselines.predicted_motion(np.array([-0.03]), np.array([[1.0, 0.0]]), np.array([0.5]),
                                   mu=0.8)
    np.testing.assert_allclose(m, [[0.4, 0.0, 0.0]], atol=1e-6)


def test_cs_pure_yaw_shifts_by_fx_dpsi():
    rgb = _texture()
    dpsi = 0.2  # fx dpsi = 10 px exactly, so bilinear sampling is exact
    out = baselines.crop_and_scale(rgb, K, np.array([[0.0, 0.0, dpsi]]), z_ref=3.0)[0]
    shift = int(round(K[0, 0] * dpsi))
    assert shift == 10
    src = rgb.astype(np.float32) / 255.0
    # A left turn (counter-clockwise) moves the scene right: target u + 10 shows source u.
    np.testing.assert_allclose(out[:, shift:], src[:, : W - shift], atol=1e-6)
    # Left of the window the border is replicated.
    np.testing.assert_allclose(out[:, :shift], np.repeat(src[:, :1], shift, axis=1), atol=1e-6)


def test_cs_forward_motion_zooms_about_the_principal_point():
    A = baselines.crop_scale_matrix(K, dx=1.0, dpsi=0.0, z_ref=4.0)
    s = 4.0 / 3.0  # Z_ref / (Z_ref - dx)
    np.testing.assert_allclose(A[:, :2], np.diag([s, s]))
    np.testing.assert_allclose(A @ [K[0, 2], K[1, 2], 1.0], [K[0, 2], K[1, 2]])
    # A point at the reference depth moves exactly as the pinhole model says.
    X = np.array([0.8, 0.5, 4.0])
    before = K[:2, :2] @ (X[:2] / X[2]) + K[:2, 2]
    after = K[:2, :2] @ (X[:2] / (X[2] - 1.0)) + K[:2, 2]
    np.testing.assert_allclose(A @ [*before, 1.0], after, atol=1e-9)
    # Driving through the reference plane is clamped instead of dividing by zero.
    assert np.isfinite(baselines.crop_scale_matrix(K, 10.0, 0.0, 4.0)).all()


def test_cs_and_rotation_homography_agree_on_the_direction_of_a_turn():
    # The homography's rotation-only part for a pure yaw of a level camera: the centre pixel
    # samples the source fx tan(dpsi) to its left, i.e. the scene moves right, as in cs.
    T_bc = synth_T_base_camera(0.5, 0.0, 0.0)
    T_src = T_bc
    T_dst = _yaw_pose(np.eye(4), 0.2) @ T_bc
    n, d = baselines.ground_plane(T_src, T_bc)
    np.testing.assert_allclose(n, [0, -1, 0], atol=1e-12)  # up, in OpenCV camera axes
    assert d == pytest.approx(-0.5)
    mu, mv, on_ground = baselines.homography_maps(K, T_src, T_dst, n, d, H, W)
    r, c = 10, 31  # above the horizon: rotation only
    assert not on_ground[r, c]
    ray = np.linalg.inv(K) @ [c, r, 1.0]
    ang = np.arctan2(ray[0], 1.0) - 0.2
    np.testing.assert_allclose(mu[r, c], K[0, 2] + K[0, 0] * np.tan(ang), atol=1e-3)
    assert mu[r, c] < c


def _plane_colour(x, y):
    # Smooth at the images' sampling rate (grazing ground is foreshortened ~10x), so that
    # bilinear resampling is accurate and the only error left would be the geometry's.
    return np.stack([0.5 + 0.25 * np.sin(2 * np.pi * x / 6.0) * np.cos(2 * np.pi * y / 1.5),
                     0.5 + 0.3 * np.sin(2 * np.pi * (x + y) / 4.0),
                     0.4 + 0.2 * np.cos(2 * np.pi * y / 2.0)], -1)


def _sky_colour(d):
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.stack([0.6 + 0.3 * d[..., 0], 0.7 + 0.2 * d[..., 1], 0.9 - 0.5 * d[..., 2]], -1)


def _render_plane_world(T_world_camera: np.ndarray, h: int, w: int):
    """Exact ray-cast image of the textured plane z = 0 under a sky; and each ray's range."""
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64),
                       indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    d = rays @ T_world_camera[:3, :3].T
    o = T_world_camera[:3, 3]
    with np.errstate(divide="ignore"):
        lam = np.where(d[..., 2] < -1e-9, -o[2] / d[..., 2], np.inf)
    p = o + lam[..., None] * d
    ground = np.isfinite(lam)
    img = np.where(ground[..., None], _plane_colour(np.where(ground, p[..., 0], 0),
                                                    np.where(ground, p[..., 1], 0)),
                   _sky_colour(d))
    elev = np.arcsin(d[..., 2] / np.linalg.norm(d, axis=-1))
    return img.astype(np.float32), np.where(ground, lam * np.linalg.norm(d, axis=-1), np.inf), \
        elev


@pytest.mark.parametrize("ground", ["base", "world"])
def test_homography_warp_matches_an_exact_planar_scene(ground):
    T_bc = synth_T_base_camera(0.4, 0.1, 12.0)
    T_wb0 = _yaw_pose(np.eye(4), 0.3, 1.0, -0.2)  # the base stands on the world ground
    T_src = T_wb0 @ T_bc
    T_dst = _yaw_pose(T_wb0, 0.12, 0.35, 0.05) @ T_bc
    src, _, _ = _render_plane_world(T_src, H, W)
    exact, rng_dst, elev = _render_plane_world(T_dst, H, W)

    # The matrix maps every ground point's source pixel to its target pixel.
    n, d = baselines.ground_plane(T_src, T_bc, ground)
    Hm = baselines.ground_homography(K, T_src, T_dst, n, d)
    pts = np.stack([np.linspace(1.5, 4.0, 7) + 1.0, np.linspace(-0.5, 0.6, 7) - 0.2,
                    np.zeros(7)], -1)
    def pix(T, p):
        c = (np.linalg.inv(T) @ np.c_[p, np.ones(len(p))].T)[:3].T
        return (c @ K.T)[:, :2] / c[:, 2:]
    a, b = pix(T_src, pts), pix(T_dst, pts)
    hb = np.c_[a, np.ones(7)] @ Hm.T
    np.testing.assert_allclose(hb[:, :2] / hb[:, 2:], b, atol=1e-6)

    out = baselines.homography_warp((src * 255).round().astype(np.uint8), K, T_src, T_dst[None],
                                    T_bc, ground)[0]
    # Compare where the target sees ground within 3 m that the source also sees, and sky well
    # above the horizon (a pixel spans > 0.5 m of grazing ground beyond: both renders alias).
    mu, mv, on_ground = baselines.homography_maps(K, T_src, T_dst, n, d, H, W)
    inside = (mu > 1) & (mu < W - 2) & (mv > 1) & (mv < H - 2)
    ok_ground = on_ground & (rng_dst < 3.0) & inside
    ok_sky = ~on_ground & (elev > np.deg2rad(3.0)) & inside
    assert ok_ground.sum() > 0.3 * H * W and ok_sky.sum() > 0.05 * H * W
    err = np.abs(out - exact).max(-1)
    assert err[ok_ground].mean() < 0.006 and err[ok_ground].max() < 0.06
    assert err[ok_sky].max() < 0.01
    # The test has teeth: the unwarped frame is far off on the same pixels.
    assert np.abs(src - exact).max(-1)[ok_ground].mean() > 0.05
