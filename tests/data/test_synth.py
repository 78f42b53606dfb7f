"""The synthetic crop-row world: exact depth, view consistency, kinematics, determinism, CLI."""

from __future__ import annotations

import time

import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data import synth as S
from jaxcomp.data.sequence import load_sequence, validate_sequence
from jaxcomp.data.synth.world import _segment_distance

W, H = 160, 90


def _rays(K, T, width, height):
    """World ray directions (H, W, 3) with unit camera z, and the origin."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return d_cam @ T[:3, :3].T, T[:3, 3]


def _drive(stage, n_frames=6, width=W, height=H, seed=1, **kw):
    cfg = S.SynthConfig(stage=stage, n_frames=n_frames, width=width, height=height, seed=seed,
                        **kw)  # fmt: skip
    traj = S.simulate_trajectory(cfg)
    world = S.world_for(cfg, traj)
    K = S.synth_intrinsics(width, height)
    T_wc = traj.T_world_base @ S.synth_T_base_camera()
    return cfg, traj, world, K, T_wc


def forward_warp(rgb, depth, K, T_src, T_dst):
    """Independent nearest-pixel z-buffered forward warp of (rgb, depth) from src into dst.

    Returns:
      colour (H, W, 3) uint8, warped z-depth (H, W), covered mask (H, W).
    """
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
    Y = np.linalg.inv(T_dst) @ T_src @ X
    ok = Y[2] > 1e-6
    uu = np.round(K[0, 0] * Y[0] / np.where(ok, Y[2], 1) + K[0, 2]).astype(np.int64)
    vv = np.round(K[1, 1] * Y[1] / np.where(ok, Y[2], 1) + K[1, 2]).astype(np.int64)
    ok &= (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    pix, zt, col = vv[ok] * w + uu[ok], Y[2][ok], rgb[v[ok], u[ok]]
    order = np.lexsort((zt, pix))  # nearest point wins each target pixel
    pix, zt, col = pix[order], zt[order], col[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    out = np.zeros((h * w, 3), np.uint8)
    zb = np.zeros(h * w)
    cov = np.zeros(h * w, bool)
    out[pix[first]], zb[pix[first]], cov[pix[first]] = col[first], zt[first], True
    return out.reshape(h, w, 3), zb.reshape(h, w), cov.reshape(h, w)


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


@pytest.mark.parametrize("stage", ["middle", "late"])
def test_view_consistency(stage):
    _, _, world, K, T_wc = _drive(stage, n_frames=2)
    rgb0, d0 = S.render_view(world, K, T_wc[0], W, H)
    rgb1, d1 = S.render_view(world, K, T_wc[1], W, H)
    assert np.linalg.norm(T_wc[1, :3, 3] - T_wc[0, :3, 3]) > 0.01  # the camera moved

    def score(T_dst):
        out, zw, cov = forward_warp(rgb0, d0, K, T_wc[0], T_dst)
        # Covered: a warped point lands there and agrees with the exact depth of frame t+1
        # (a splat through a hole of a magnified foreground surface does not count).
        good = cov & (d1 > 0) & (np.abs(zw - d1) < 0.03 * d1)
        err = np.abs(out[good].astype(np.float64) - rgb1[good]).mean()
        return good.mean(), _psnr(out[good], rgb1[good]), err

    def accepted(frac, psnr, err):
        return frac > 0.5 and psnr > 28.0 and err < 5.0

    frac, psnr, err = score(T_wc[1])
    assert accepted(frac, psnr, err), (frac, psnr, err)
    # The same criteria reject a pose that is 5 cm off sideways.
    T_bad = T_wc[1].copy()
    T_bad[:3, 3] += T_wc[1, :3, 0] * 0.05
    assert not accepted(*score(T_bad)), score(T_bad)


def test_exact_depth_sky_and_ground():
    _, _, world, K, T_wc = _drive("early", n_frames=1)
    rgb, depth = S.render_view(world, K, T_wc[0], W, H)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    d, o = _rays(K, T_wc[0], W, H)
    with np.errstate(divide="ignore"):
        s_ground = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
    up = d[..., 2] >= 0
    ground_in_range = (s_ground >= 0.2) & (s_ground <= 20.0)
    # Sky (and anything not hitting geometry within range) has depth exactly 0 ...
    assert np.all(depth[~ground_in_range & up & (depth > 0)] < 20.0)  # above horizon: plants only
    assert np.all(depth[(depth == 0) & ~up] == 0)
    zero = depth == 0
    assert np.all(up[zero] | (s_ground[zero] > 20.0 - 1e-3) | (s_ground[zero] < 0.2))
    sky = zero & up
    assert sky.mean() > 0.2
    # ... and where it is the sky the colour is the direction-only sky colour.
    sky_rgb = np.round(S.sky_colour(d[sky], world.soil_seed) * 255)
    np.testing.assert_array_equal(rgb[sky], sky_rgb.astype(np.uint8))
    # The ground has depth > 0, and exactly the ray-plane depth where no plant occludes it.
    assert np.all(depth[ground_in_range] > 0)
    assert np.all(depth[ground_in_range] <= s_ground[ground_in_range] * (1 + 1e-6))
    on_ground = ground_in_range & np.isclose(depth, s_ground, rtol=1e-6, atol=0)
    assert on_ground.mean() > 0.3
    p = o + depth[on_ground, None].astype(np.float64) * d[on_ground]
    soil = np.round(S.soil_colour(p[:, 0], p[:, 1], world.soil_seed) * 255)
    assert np.abs(soil - rgb[on_ground]).max() <= 1  # float32 depth moves the point a little
    # The image shows plants (leaves or stalks) besides soil and sky.
    assert (ground_in_range & ~on_ground & (depth > 0)).mean() > 0.02


def test_early_shows_more_sky_than_late():
    fractions = {}
    for stage in ("early", "middle", "late"):
        _, _, world, K, T_wc = _drive(stage, n_frames=1, seed=2)
        _, depth = S.render_view(world, K, T_wc[0], W, H)
        d, _ = _rays(K, T_wc[0], W, H)
        fractions[stage] = np.mean((depth == 0) & (d[..., 2] >= 0))
    assert fractions["early"] > fractions["middle"] > fractions["late"]
    assert fractions["early"] > 0.3 and fractions["late"] < 0.1, fractions


def test_culling_matches_brute_force():
    world = S.make_world("late", seed=4, x_range=(-1.0, 3.0), rows_each_side=2)
    K = S.synth_intrinsics(48, 27)
    T = S.simulate_trajectory(S.SynthConfig(n_frames=1)).T_world_base[0]
    T_wc = T @ S.synth_T_base_camera()
    fast = S.render_view(world, K, T_wc, 48, 27)
    slow = S.render_view(world, K, T_wc, 48, 27, cull=False)
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])


def test_supersample_keeps_centre_depth():
    _, _, world, K, T_wc = _drive("middle", n_frames=1, width=64, height=36)
    rgb1, d1 = S.render_view(world, K, T_wc[0], 64, 36)
    rgb3, d3 = S.render_view(world, K, T_wc[0], 64, 36, supersample=3)
    np.testing.assert_allclose(d3, d1, rtol=1e-6, atol=0)
    assert 0 < np.abs(rgb3.astype(int) - rgb1).mean() < 20
    with pytest.raises(ValueError):
        S.render_view(world, K, T_wc[0], 64, 36, supersample=2)


def test_trajectory_obeys_skid_steer(tmp_path):
    cfg = S.SynthConfig(stage="early", n_frames=10, width=32, height=18, mu=0.9, eta=0.8,
                        seed=5, t0=1000.0)  # fmt: skip
    seq = load_sequence(S.generate_sequence(cfg, tmp_path / "s", progress=False))
    assert seq.meta.source["mu"] == 0.9 and seq.meta.source["eta"] == 0.8
    T_bc = seq.meta.T_base_camera
    T_wb = seq.poses @ np.linalg.inv(T_bc)
    x, y = T_wb[:, 0, 3], T_wb[:, 1, 3]
    yaw = np.arctan2(T_wb[:, 1, 0], T_wb[:, 0, 0])
    t_cmd, cmd = seq.commands()
    assert seq.has_commands_file
    np.testing.assert_allclose(np.diff(t_cmd), 0.05, atol=1e-9)  # 20 Hz
    np.testing.assert_allclose(seq.timestamps, 1000.0 + np.arange(10) / 16.0, atol=1e-9)
    # Each frame's command is the last one sent at or before it.
    k = np.searchsorted(t_cmd, seq.timestamps, side="right") - 1
    np.testing.assert_array_equal(seq.frame_commands, cmd[k])
    assert np.all((cmd[:, 0] >= 0.3) & (cmd[:, 0] <= 0.6))

    def euler(mu, eta, dt=1e-4):
        state = np.array([x[0], y[0], yaw[0]])
        t, out, j = seq.timestamps[0], [state.copy()], 1
        while j < len(seq):
            c = cmd[np.searchsorted(t_cmd, t + 1e-12, side="right") - 1]
            step = min(dt, seq.timestamps[j] - t)
            state = state + step * np.array([mu * c[0] * np.cos(state[2]),
                                             mu * c[0] * np.sin(state[2]), eta * c[1]])  # fmt: skip
            t += step
            if t >= seq.timestamps[j] - 1e-12:
                out.append(state.copy())
                j += 1
        return np.array(out)

    pred = euler(0.9, 0.8)
    np.testing.assert_allclose(pred[:, :2], np.stack([x, y], -1), atol=1e-4)
    np.testing.assert_allclose(pred[:, 2], yaw, atol=1e-4)
    # mu = eta = 1 (the Dubins car) would be measurably wrong.
    assert np.abs(euler(1.0, 1.0)[-1, 0] - x[-1]) > 5e-3
    # Terrain roll, pitch and bob are present (no kinematic model predicts them).
    roll = np.arctan2(T_wb[:, 2, 1], T_wb[:, 2, 2])
    pitch = -np.arcsin(T_wb[:, 2, 0])
    assert np.ptp(T_wb[:, 2, 3]) > 1e-3 and np.max(np.abs(roll)) > np.deg2rad(0.1)
    assert np.max(np.abs(pitch)) > np.deg2rad(0.1)


def test_turning_drive_turns():
    cfg, traj, world, K, T_wc = _drive("middle", n_frames=48, turning=True, seed=3)
    assert abs(traj.planar[-1, 2]) > np.deg2rad(20)
    assert traj.x_row_end is not None
    # No plant stands on the robot's path.
    stalk_d = _segment_distance(world.stalk_xy, traj.path_xy)
    assert stalk_d.min() > 0.22


def test_determinism(tmp_path):
    cfg = S.SynthConfig(stage="middle", n_frames=2, width=48, height=27, seed=7)
    a = S.generate_sequence(cfg, tmp_path / "a", progress=False)
    b = S.generate_sequence(cfg, tmp_path / "b", progress=False)
    c = S.generate_sequence(S.SynthConfig(stage="middle", n_frames=2, width=48, height=27, seed=8),
                            tmp_path / "c", progress=False)  # fmt: skip
    for name in ("frames.csv", "commands.csv", "rgb/000001.png", "depth/000001.png"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "rgb/000001.png").read_bytes() != (c / "rgb/000001.png").read_bytes()
    assert validate_sequence(a) == []


def test_camera_model():
    np.testing.assert_allclose(S.synth_intrinsics(832, 468), S.ZED_K)
    K = S.synth_intrinsics(416, 234)
    np.testing.assert_allclose(K[0, 0], 342.686 / 2)
    np.testing.assert_allclose(K[0, 2], (407.893 + 0.5) / 2 - 0.5)
    T = S.synth_T_base_camera(0.35, 0.1, 6.0)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # optical x = -base y
    p = np.deg2rad(6.0)
    np.testing.assert_allclose(R[:, 2], [np.cos(p), 0, -np.sin(p)], atol=1e-12)  # forward, down
    np.testing.assert_allclose(T[:3, 3], [0.1, 0, 0.35])


def test_cli_synth_and_check(tmp_path, capsys):
    out = tmp_path / "seq"
    rc = main(["synth", "--stage", "early", "--frames", "3", "--size", "48x27", "--seed", "2",
               "--mu", "0.85", "--eta", "0.7", "--out", str(out), "--no-progress"])  # fmt: skip
    assert rc == 0
    seq = load_sequence(out)
    assert len(seq) == 3 and (seq.meta.width, seq.meta.height) == (48, 27)
    assert seq.meta.stage == "early" and seq.meta.source["eta"] == 0.7
    capsys.readouterr()
    assert main(["check", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"OK {out}: 3 frames, 48x27, depth yes, commands")
    assert main(["synth", "--stage", "early", "--out", str(out), "--no-progress"]) == 1  # exists
    with pytest.raises(SystemExit):
        main(["synth", "--stage", "early", "--size", "48", "--out", str(out)])


@pytest.mark.parametrize("kw, msg", [
    ({"n_frames": 0}, r"n_frames must be an integer in \[1, 100000\], got 0"),
    ({"rate_hz": float("nan")}, r"rate_hz must be a finite number in \[0.01, 1000\], got nan"),
    ({"mu": np.float64(-0.1)}, r"mu must be a finite number in \(0, 10\], got -0.1$"),
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"supersample": 4}, "supersample must be odd, got 4"),
    ({"depth_range": (5.0, 1.0)}, "depth_range must have min < max, got 5, 1"),
    ({"depth_range": (0.2, 100.0)}, r"depth_range must be a finite number in \[0, 65.535\]"),
    ({"v_range": (0.6, 0.3)}, "v_range must have min <= max"),
    ({"camera_pitch_deg": 90.0}, r"camera_pitch_deg must be a finite number in \(-90, 90\)"),
    ({"stage": "ripe"}, "stage must be one of early, middle, late, got 'ripe'"),
    ({"n_frames": 100, "rate_hz": 0.01}, "make a drive of 9900 s, longer than 3600 s"),
])  # fmt: skip
def test_config_refuses_values_outside_their_domain(kw, msg):
    with pytest.raises(ValueError, match=msg):
        S.SynthConfig(**kw)


def test_bag_is_written(tmp_path):
    pytest.importorskip("jaxcomp.data.bag")
    cfg = S.SynthConfig(stage="early", n_frames=2, width=32, height=18)
    bag = tmp_path / "s.bag"
    S.generate_sequence(cfg, tmp_path / "s", bag=bag, progress=False)
    assert bag.is_file() and bag.stat().st_size > 0


def _surface_residuals(world, p):
    """Distance of each point to the nearest leaf and stalk surface.

    Args:
      world: the World.
      p: (N, 3) float64 world points.

    Returns:
      (leaf, stalk): (N,) float64; leaf in units of the ellipsoid (| |M (p - c)| - 1 |), stalk
      in metres (to the cone's side or its top cap); inf where no primitive is near.
    """
    leaf = np.full(len(p), np.inf)
    stalk = np.full(len(p), np.inf)
    n_st = world.n_stalks
    for k, x in enumerate(p):
        near = np.nonzero(np.linalg.norm(world.sphere_center - x, axis=1)
                          <= world.sphere_radius + 1e-3)[0]  # fmt: skip
        li = near[near >= n_st] - n_st
        if len(li):
            q = np.einsum("lij,lj->li", world.leaf_M[li], x - world.leaf_center[li])
            leaf[k] = np.abs(np.linalg.norm(q, axis=1) - 1).min()
        si = near[near < n_st]
        if len(si):
            z, r = world.stalk_z[si], world.stalk_r[si]
            rho = np.linalg.norm(x[:2] - world.stalk_xy[si], axis=1)
            t = (x[2] - z[:, 0]) / (z[:, 1] - z[:, 0])
            side = np.where(
                (t >= -1e-6) & (t <= 1 + 1e-6),
                np.abs(rho - (r[:, 0] + t * (r[:, 1] - r[:, 0]))),
                np.inf,
            )
            cap = np.where(rho <= r[:, 1] * (1 + 1e-6), np.abs(x[2] - z[:, 1]), np.inf)
            stalk[k] = np.minimum(side, cap).min()
    return leaf, stalk


def test_render_320x180_is_exact_and_deterministic(capsys):
    w, h = 320, 180
    _, _, world, K, T_wc = _drive("middle", n_frames=1, width=w, height=h)
    t = time.perf_counter()
    rgb, depth = S.render_view(world, K, T_wc[0], w, h)
    dt = time.perf_counter() - t
    with capsys.disabled():
        print(f"\n[synth] one {w}x{h} middle-stage frame rendered in {dt:.3f} s")
    # No hidden state: the same call gives the same bytes.
    rgb2, depth2 = S.render_view(world, K, T_wc[0], w, h)
    np.testing.assert_array_equal(rgb2, rgb)
    np.testing.assert_array_equal(depth2, depth)
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 1000  # textured, not flat shading
    d, o = _rays(K, T_wc[0], w, h)
    with np.errstate(divide="ignore"):
        s_ground = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
    # The robot drives between the rows and no plant stands on its path, so the bottom centre
    # of the view is bare soil at the exact ray-plane depth (0.4 m at the bottom row), coloured
    # by the soil texture at the hit point.
    block = np.s_[h - 30 :, w // 2 - 40 : w // 2 + 40]
    np.testing.assert_allclose(depth[block], s_ground[block], rtol=1e-6, atol=0)
    assert 0.3 < depth[-1, w // 2] < 0.6
    p = o + depth[block][..., None].astype(np.float64) * d[block]
    soil = np.round(S.soil_colour(p[..., 0], p[..., 1], world.soil_seed) * 255)
    assert np.abs(soil - rgb[block]).max() <= 1
    # Every pixel nearer than the ground (or above the horizon) with a depth lies on the surface
    # of a leaf ellipsoid or a stalk cone: sample 300 of them.
    occluded = (depth > 0) & (depth < s_ground * (1 - 1e-5))
    assert 0.1 < occluded.mean() < 0.9
    v, u = np.nonzero(occluded)
    pick = np.random.default_rng(0).choice(len(v), 300, replace=False)
    p = o + depth[v[pick], u[pick], None].astype(np.float64) * d[v[pick], u[pick]]
    leaf, stalk = _surface_residuals(world, p)
    on_leaf, on_stalk = leaf < 1e-3, stalk < 1e-5
    assert np.all(on_leaf | on_stalk), np.minimum(leaf, stalk).max()
    assert on_leaf.mean() > 0.3 and on_stalk.mean() > 0.05  # both kinds are seen
