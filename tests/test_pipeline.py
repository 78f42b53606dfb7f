"""The compensation graph and the one-call reprojection API."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcomp
from jaxcomp import camera, kinematics, pipeline
from jaxcomp.data import synth
from jaxcomp.pipeline import KinematicPlan, PipelineConfig, PoseTarget

H, W = 36, 48
K = np.array([[50.0, 0, 23.5], [0, 50.0, 17.5], [0, 0, 1]], np.float32)


def frame(seed=0):
    rng = np.random.default_rng(seed)
    rgb = (rng.uniform(size=(H, W, 3)) * 255).astype(np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (2.0 + np.sin(xx / 6.0) * 0.5 + yy / 40.0).astype(np.float32)
    depth[:5] = 0.0
    return rgb, depth


T_BC = np.asarray(camera.look_from_base(0.1, 0.0, 0.35, pitch_down=0.05))


def plan(mu=1.0, eta=1.0):
    return KinematicPlan(
        state0=jnp.asarray([0.5, -0.2, 0.1, 0.0, 0.01, -0.02]),
        command_times=jnp.asarray([-0.05, 0.1, 0.2]),
        commands=jnp.asarray([[0.4, 0.2], [0.5, -0.3], [0.3, 0.1]]),
        display_times=jnp.asarray([0.1, 0.25, 0.4]),
        T_base_camera=jnp.asarray(T_BC), mu=jnp.asarray(mu), eta=jnp.asarray(eta))


def source_pose():
    return np.asarray(camera.pose_from_planar(0.5, -0.2, 0.1, 0.0, 0.01, -0.02)) @ T_BC


def test_plan_equals_its_poses():
    rgb, depth = frame()
    cfg = PipelineConfig(H, W)
    params = pipeline.default_params()
    a = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), plan())
    poses = kinematics.rollout_cameras(*[plan()[i] for i in (0, 1, 2, 3, 4)], 1.0, 1.0, 8)
    np.testing.assert_allclose(a.poses, poses, atol=1e-5)
    b = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), PoseTarget(a.poses))
    np.testing.assert_allclose(a.images, b.images, atol=1e-6)
    assert a.images.shape == (3, H, W, 3) and a.holes.shape == (3, H, W)
    assert a.images.dtype == jnp.float32
    assert not np.allclose(a.images[0], a.images[2])


def test_no_retrace_at_same_shapes():
    cfg = PipelineConfig(H, W)
    traced = chex.assert_max_traces(pipeline._compensate, n=1)
    fn = jax.jit(traced, static_argnames=("config", "return_info"))
    for seed in range(3):
        rgb, depth = frame(seed)
        fn(pipeline.default_params(1e-4 * (seed + 1)), cfg, rgb, depth, K, source_pose(),
           plan(1.0 + 0.1 * seed))
    before = pipeline.compensate._cache_size()
    for seed in range(3):
        rgb, depth = frame(seed)
        pipeline.compensate(pipeline.default_params(), cfg, rgb, depth, K, source_pose(),
                            plan(0.9 + 0.05 * seed))
    assert pipeline.compensate._cache_size() - before <= 1


def test_end_to_end_gradients_in_mu_eta_gamma():
    rgb, depth = frame()
    target_img = jnp.asarray(frame(1)[0], jnp.float32) / 255
    cfg = PipelineConfig(H, W)

    def loss(mu, eta, gamma):
        params = pipeline.default_params(gamma)
        out = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), plan(mu, eta))
        return jnp.mean(jnp.abs(out.images - target_img[None]))

    g = jax.grad(loss, argnums=(0, 1, 2))(1.0, 1.0, 0.05)
    for x in g:
        assert np.isfinite(float(x)) and float(x) != 0.0


def test_depth_none_needs_a_network():
    rgb, _ = frame()
    with pytest.raises(ValueError, match="depth network"):
        pipeline.compensate(pipeline.default_params(), PipelineConfig(H, W), rgb, None, K,
                            source_pose(), plan())


def test_reproject_types_and_dtypes():
    rgb, depth = frame()
    I4 = np.eye(4, dtype=np.float32)
    img, holes = jaxcomp.reproject(rgb, depth, K, I4, I4)
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.shape == rgb.shape
    assert isinstance(holes, np.ndarray) and holes.dtype == bool
    # Identity pose with the default footprint reproduces the frame.
    np.testing.assert_array_equal(img, rgb)
    f = jnp.asarray(rgb, jnp.float32) / 255
    T = np.stack([I4, source_pose() @ np.linalg.inv(source_pose())])
    img2, holes2, info = jaxcomp.reproject(f, jnp.asarray(depth), K, I4, T, gamma=1e-3,
                                           radius="paper", return_info=True)
    assert isinstance(img2, jax.Array) and img2.dtype == jnp.float32 and img2.shape == (2, H, W, 3)
    assert set(info) == {"overflow", "depth", "coverage"}
    assert info["coverage"].shape == (2,)
    with pytest.raises(ValueError, match="radius"):
        jaxcomp.reproject(rgb, depth, K, I4, I4, radius="huge")


@pytest.mark.parametrize("stage", ["middle", "late"])
def test_synth_reprojection_matches_next_frame(stage):
    # Issue 3's consistency check through jaxcomp's own renderer: frame t rendered at the exact
    # pose of t+1 with exact depth matches frame t+1 on covered pixels, half the image covered.
    cfg = synth.SynthConfig(stage=stage, width=160, height=90, n_frames=2, seed=3)
    traj = synth.simulate_trajectory(cfg)
    world = synth.world_for(cfg, traj)
    K_s = synth.synth_intrinsics(cfg.width, cfg.height)
    T_bc = synth.synth_T_base_camera(cfg.camera_height, cfg.camera_forward,
                                     cfg.camera_pitch_deg)
    poses = [traj.T_world_base[i] @ T_bc for i in range(2)]
    (rgb0, d0), (rgb1, d1) = [synth.render_view(world, K_s, p, cfg.width, cfg.height)
                             for p in poses]
    img, holes, info = jaxcomp.reproject(rgb0, d0, K_s, poses[0], poses[1], return_info=True)
    err = (img.astype(float) - rgb1.astype(float)) ** 2

    def psnr(m):
        return 10 * np.log10(255.0**2 / err[m].mean())

    # Pixels where the render shows the surface frame t+1 sees (depth within 3%): there only
    # resampling of this aliased, un-antialiased world separates the two.
    same = ~holes & (d1 > 0) & (np.abs(info["depth"] - d1) < 0.03 * d1)
    last = 10 * np.log10(255.0**2 / np.mean((rgb0.astype(float) - rgb1) ** 2))
    assert (~holes).mean() >= 0.5
    assert same.mean() >= 0.3
    assert psnr(same) > 26, psnr(same)
    assert psnr(~holes) > last + 3, (psnr(~holes), last)
