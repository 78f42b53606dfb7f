"""The synthetic world's ground: the flat default unchanged, the uneven height field, its exact
ray casting, plants standing on it, the robot settled on four wheels, noise and the robot block."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data.sequence import RobotGeometry, load_sequence
from jaxcomp.data.synth import SynthConfig, generate_sequence, synth_frame
from jaxcomp.data.synth import raycast as rc
from jaxcomp.data.synth.camera import synth_intrinsics, synth_T_base_camera
from jaxcomp.data.synth.surface import (
    WHEEL_WIDTH,
    make_surface,
    settle,
    wheel_centre_heights,
)
from jaxcomp.data.synth.trajectory import simulate_trajectory
from jaxcomp.data.synth.world import ROW_SPACING, make_world, surface_for, world_for
from jaxcomp.errors import ConfigError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "synth_flat_frames.npz"
FIXTURE_CASES = [("early", False, 3), ("middle", True, 9), ("late", False, 5)]
L, W, R = 0.29, 0.26, 0.086


def _uneven(**kw) -> SynthConfig:
    base = dict(stage="early", width=48, height=27, n_frames=8, seed=3, surface="uneven",
                relief_m=0.04)
    return SynthConfig(**{**base, **kw})


# ------------------------------------------------------------------ the flat default unchanged
def test_flat_world_is_unchanged():
    """Frames, poses and commands of flat worlds as rendered before --surface existed
    (tests/fixtures/synth_flat_frames.npz; byte-identical on the machine that made it, and
    here within the last bit that another CPU's vector maths may round apart)."""
    ref = np.load(FIXTURE)
    for k, (stage, turning, idx) in enumerate(FIXTURE_CASES):
        cfg = SynthConfig(stage=stage, width=48, height=32, n_frames=12, seed=7, turning=turning)
        assert cfg.surface == "flat"
        f = synth_frame(cfg, idx)
        np.testing.assert_allclose(simulate_trajectory(cfg).cmds, ref[f"cmds{k}"], rtol=0,
                                   atol=1e-12)
        np.testing.assert_allclose(f.poses, ref[f"poses{k}"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(f.depth, ref[f"depth{k}"], rtol=1e-6, atol=0)
        diff = np.abs(f.rgb.astype(int) - ref[f"rgb{k}"])
        assert diff.max() <= 1 and np.mean(diff > 0) <= 1e-3, (stage, diff.max())


# ---------------------------------------------------------------------------- the height field
def test_height_field_rms_bounds_and_derivatives():
    surf = make_surface("uneven", 0.03, 5, ROW_SPACING)
    assert make_surface("flat", 0.03, 5, ROW_SPACING) is None
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-200, 200, (2, 200_000))
    h = surf.height(x, y)
    np.testing.assert_allclose(np.sqrt(np.mean(h * h)), 0.03, rtol=0.03)  # the relief is the RMS
    assert np.abs(h).max() <= surf.h_max
    # Furrow at the robot's gap (y = 0), ridges under the rows (y = +-ROW_SPACING / 2).
    assert surf.furrow_amp > 0 and surf.furrow_spacing == ROW_SPACING
    lam = 2 * np.pi / np.linalg.norm(surf.wave_k, axis=-1)
    assert lam.min() >= 0.5 and lam.max() <= 3.0
    # The gradient, and the Hessian's norm within the bound the ray caster relies on.
    p, e = rng.uniform(-5, 5, (2, 500)), 1e-5
    hx, hy = surf.gradient(*p)
    np.testing.assert_allclose(hx, (surf.height(p[0] + e, p[1]) - surf.height(p[0] - e, p[1]))
                               / (2 * e), atol=1e-7)
    np.testing.assert_allclose(hy, (surf.height(p[0], p[1] + e) - surf.height(p[0], p[1] - e))
                               / (2 * e), atol=1e-7)
    e = 1e-4
    hxx = (surf.height(p[0] + e, p[1]) - 2 * surf.height(*p) + surf.height(p[0] - e, p[1])) / e**2
    hyy = (surf.height(p[0], p[1] + e) - 2 * surf.height(*p) + surf.height(p[0], p[1] - e)) / e**2
    assert max(np.abs(hxx).max(), np.abs(hyy).max()) <= surf.curvature


def test_config_refuses_values_outside_their_domain():
    with pytest.raises(ConfigError, match="surface must be one of flat, uneven"):
        SynthConfig(surface="bumpy")
    with pytest.raises(ConfigError, match="relief_m must be"):
        SynthConfig(relief_m=-0.01)
    with pytest.raises(ConfigError, match="wheelbase_m must be"):
        SynthConfig(wheelbase_m=0.0)
    with pytest.raises(ConfigError, match="depth_noise must be"):
        SynthConfig(depth_noise=float("nan"))


# ----------------------------------------------------------------------- exact ray casting
def _camera_rays(cfg: SynthConfig, frame: int):
    traj = simulate_trajectory(cfg)
    T = traj.T_world_base[frame] @ synth_T_base_camera()
    K = synth_intrinsics(cfg.width, cfg.height)
    uu, vv = np.meshgrid(np.arange(cfg.width, dtype=float), np.arange(cfg.height, dtype=float))
    d_cam = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], -1) @ np.linalg.inv(K).T
    return T, K, T[:3, 3], d_cam @ T[:3, :3].T


def _brute_force_hit(surf, o, d, s_max=12.0, step=5e-4) -> float:
    """The first sign change of the ray's height above the ground on a fine march, bisected."""
    s = np.arange(0.01, s_max, step)
    p = o + s[:, None] * d
    below = np.nonzero(p[:, 2] - surf.height(p[:, 0], p[:, 1]) <= 0)[0]
    if not len(below):
        return np.inf
    lo, hi = s[below[0] - 1], s[below[0]]
    for _ in range(60):
        m = 0.5 * (lo + hi)
        q = o + m * d
        lo, hi = (m, hi) if q[2] - surf.height(q[0], q[1]) > 0 else (lo, m)
    return hi


@pytest.mark.parametrize("safe_iters", [rc._SURFACE_ITERS, 1])
def test_surface_hit_matches_a_brute_force_march(safe_iters, monkeypatch):
    """Rays of a camera on the drive (a random few, and the grazing ones just below the
    horizon); with safe_iters=1 every ray takes the minimum-step path and its bisection."""
    monkeypatch.setattr(rc, "_SURFACE_ITERS", safe_iters)
    cfg = _uneven(width=64, height=36, relief_m=0.06)
    surf = surface_for(cfg)
    _, _, o, d = _camera_rays(cfg, 5)
    s = rc.surface_hit(surf, o, d)
    rng = np.random.default_rng(1)
    near = np.nonzero(np.isfinite(s) & (s < 11.0))[0]
    grazing = near[np.argsort(s[near])[-6:]]  # the farthest hits inside 11 m
    rays = np.concatenate([rng.choice(near, 14, replace=False), grazing])
    for i in rays:
        np.testing.assert_allclose(s[i], _brute_force_hit(surf, o, d[i]), atol=1e-8, rtol=0)
    miss = np.nonzero(~np.isfinite(s))[0]
    assert len(miss) and np.all(d[miss, 2] >= 0)  # only the sky misses the ground


def test_depth_is_exact_on_uneven_ground():
    """A field without plants: every valid depth lies on the height field."""
    cfg = _uneven(width=64, height=36)
    surf = surface_for(cfg)
    world = make_world("early", 3, x_range=(400.0, 401.0), surface=surf)  # plants out of range
    T, K, _, _ = _camera_rays(cfg, 4)
    rgb, depth = rc.render_view(world, K, T, cfg.width, cfg.height, (0.2, 20.0))
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    p = p_cam @ T[:3, :3].T + T[:3, 3]
    assert len(z) > 0.4 * depth.size
    # float32 depth: a few 1e-7 of the range, times the grazing slope.
    np.testing.assert_allclose(p[:, 2], surf.height(p[:, 0], p[:, 1]), atol=2e-6)
    # The relief shows: soil of the same texture, shaded by its normal.
    flat_world = make_world("early", 3, x_range=(400.0, 401.0))
    assert not np.array_equal(rgb, rc.render_view(flat_world, K, T, cfg.width, cfg.height)[0])


def test_plants_stand_on_the_ground():
    cfg = _uneven(stage="middle")
    traj = simulate_trajectory(cfg)
    world = world_for(cfg, traj)
    flat = world_for(dataclasses.replace(cfg, surface="flat"), traj)
    surf = world.surface
    np.testing.assert_array_equal(world.stalk_xy, flat.stalk_xy)  # the same plants
    np.testing.assert_allclose(world.stalk_z[:, 0] + 0.02,
                               surf.height(*world.stalk_xy.T), atol=1e-12)
    np.testing.assert_allclose(world.stalk_z - world.stalk_z[:, :1],
                               flat.stalk_z - flat.stalk_z[:, :1], atol=1e-12)
    # Leaf tips stay 2 cm above the ground under them.
    e1 = world.leaf_M[:, 0, :] * world.leaf_axes[:, :1]  # leaf_M = diag(1 / axes) R^T
    tips = world.leaf_center + world.leaf_axes[:, :1] * e1
    assert np.all(tips[:, 2] >= surf.height(tips[:, 0], tips[:, 1]) + 0.02 - 1e-9)


# ---------------------------------------------------------------------- the robot settled
class _Plane:
    """A duck-typed ground z = a + b x + c y."""

    def __init__(self, a, b, c):
        self.a, self.b, self.c = a, b, c

    def height(self, x, y):
        return self.a + self.b * np.asarray(x) + self.c * np.asarray(y)


def test_settle_on_a_tilted_plane_follows_its_normal():
    rng = np.random.default_rng(2)
    plane = _Plane(0.02, 0.08, -0.05)
    planar = np.stack([rng.uniform(-3, 3, 10), rng.uniform(-3, 3, 10),
                       rng.uniform(-np.pi, np.pi, 10)], -1)
    roll, pitch, z = settle(plane, planar, L, W, R).T
    for k, (x, y, th) in enumerate(planar):
        # Attitude of the base whose z axis is the plane's normal, heading th (Rz Ry Rx).
        sf = plane.b * np.cos(th) + plane.c * np.sin(th)  # slope forward
        sl = -plane.b * np.sin(th) + plane.c * np.cos(th)  # slope to the left
        np.testing.assert_allclose(pitch[k], -np.arctan(sf), atol=1e-12)
        np.testing.assert_allclose(roll[k], np.arctan(sl / np.sqrt(1 + sf * sf)), atol=1e-12)
        # Finite wheels on a plane: the base sits on it up to the tyre's width across a slope.
        assert abs(z[k] - plane.height(x, y)) < 2e-3


def test_wheels_clear_the_ground_and_the_high_diagonal_touches():
    surf = make_surface("uneven", 0.05, 8, ROW_SPACING)
    rng = np.random.default_rng(3)
    planar = np.stack([rng.uniform(0, 10, 50), rng.uniform(-0.1, 0.1, 50),
                       rng.uniform(-0.3, 0.3, 50)], -1)
    need = wheel_centre_heights(surf, planar, L, W, R)  # (N, 4) fl, fr, rl, rr
    roll, pitch, z = settle(surf, planar, L, W, R).T
    sx, sy = -np.tan(pitch), np.tan(roll) * np.sqrt(1 + np.tan(pitch) ** 2)
    centre = z + R * np.sqrt(1 + sx * sx + sy * sy)
    fwd, left = np.array([1, 1, -1, -1]) * L / 2, np.array([1, -1, 1, -1]) * W / 2
    body = centre[:, None] + sx[:, None] * fwd + sy[:, None] * left  # the body's wheel centres
    assert np.all(body >= need - 1e-12)  # no wheel in the ground
    high = np.where((need[:, 0] + need[:, 3] >= need[:, 1] + need[:, 2])[:, None],
                    [0, 3], [1, 2])
    np.testing.assert_allclose(np.take_along_axis(body, high, 1),
                               np.take_along_axis(need, high, 1), atol=1e-12)
    # A wheel's required height clears its circle over the patch (the tyre's edges and
    # centre line, finely), and touches it.
    u = np.repeat(np.linspace(-R, R, 401), 3)
    v = np.tile([-WHEEL_WIDTH / 2, 0.0, WHEEL_WIDTH / 2], 401)
    th = planar[:, 2:3]
    cx = planar[:, 0:1] + np.cos(th) * L / 2 - np.sin(th) * W / 2  # front left
    cy = planar[:, 1:2] + np.sin(th) * L / 2 + np.cos(th) * W / 2
    gap = need[:, :1] - np.sqrt(R * R - u * u) - surf.height(
        cx + np.cos(th) * u - np.sin(th) * v, cy + np.sin(th) * u + np.cos(th) * v)
    assert gap.min() > -1e-4 and np.all(gap.min(1) < 1e-4)  # 33 samples: within 0.1 mm
    # Not the point-contact least-squares model: the wheels bridge the furrow's hollows.
    pts = surf.height(planar[:, 0:1] + np.cos(th) * fwd - np.sin(th) * left,
                      planar[:, 1:2] + np.sin(th) * fwd + np.cos(th) * left)
    assert np.sqrt(np.mean((z - pts.mean(1)) ** 2)) > 1e-3


def test_uneven_drive_attitude_follows_the_ground_and_flat_keeps_its_own():
    cfg = _uneven(n_frames=16)
    traj = simulate_trajectory(cfg)
    np.testing.assert_allclose(traj.terrain, settle(surface_for(cfg), traj.planar, L, W, R))
    np.testing.assert_array_equal(traj.T_world_base_odom, traj.T_world_base)  # no noise
    flat = simulate_trajectory(dataclasses.replace(cfg, surface="flat"))
    np.testing.assert_array_equal(flat.planar, traj.planar)  # the same drive
    assert not np.allclose(flat.terrain, traj.terrain)


# -------------------------------------------------------------- noise and the written sequence
def test_sequence_with_noise_and_robot_block(tmp_path):
    cfg = _uneven(n_frames=6, width=40, height=24, wheelbase_m=0.3, track_m=0.25)
    noisy = dataclasses.replace(cfg, odom_noise_m=0.01, odom_noise_deg=0.2, depth_noise=0.01)
    clean = load_sequence(generate_sequence(cfg, tmp_path / "clean", progress=False))
    seq = load_sequence(generate_sequence(noisy, tmp_path / "noisy", progress=False))
    assert seq.meta.robot == RobotGeometry(0.3, 0.25)
    assert seq.meta.source["config"]["surface"] == "uneven"
    dt = np.stack([seq.poses[i][:3, 3] - clean.poses[i][:3, 3] for i in range(6)])
    assert 0.002 < np.abs(dt).mean() < 0.03  # about 1 cm per axis
    for i in range(6):
        a, b = clean[i], seq[i]
        np.testing.assert_array_equal(a.rgb, b.rgb)  # rendered from the true pose
        both = (a.depth > 0) & (b.depth > 0)
        rel = b.depth[both] / a.depth[both] - 1
        assert 0.005 < rel.std() < 0.02
    traj = simulate_trajectory(noisy)
    assert not np.allclose(traj.T_world_base_odom, traj.T_world_base)


def test_cli_uneven(tmp_path, capsys):
    out = tmp_path / "u"
    assert main(["synth", "--stage", "early", "--frames", "2", "--size", "32x18",
                 "--surface", "uneven", "--relief", "0.05", "--odom-noise-m", "0.01",
                 "--odom-noise-deg", "0.2", "--depth-noise", "0.01", "--out", str(out),
                 "--no-progress"]) == 0
    assert "uneven ground" in capsys.readouterr().out
    meta = load_sequence(out).meta
    assert meta.robot == RobotGeometry(0.29, 0.26)
    assert meta.source["config"]["relief_m"] == 0.05
    assert main(["check", str(out)]) == 0
    capsys.readouterr()
    assert main(["synth", "--stage", "early", "--relief", "0.05", "--out",
                 str(tmp_path / "f")]) == 2
    assert "--relief is the uneven ground's" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", "--stage", "early", "--surface", "uneven", "--relief", "-1", "--out",
              str(tmp_path / "g")])
