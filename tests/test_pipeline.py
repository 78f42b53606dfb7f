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


def plan(dtype=jnp.float32):
    return KinematicPlan(
        state0=jnp.asarray([0.5, -0.2, 0.1, 0.0, 0.01, -0.02], dtype),
        command_times=jnp.asarray([-0.05, 0.1, 0.2], dtype),
        commands=jnp.asarray([[0.4, 0.2], [0.5, -0.3], [0.3, 0.1]], dtype),
        display_times=jnp.asarray([0.1, 0.25, 0.4], dtype),
        T_base_camera=jnp.asarray(T_BC, dtype),
        rates0=jnp.asarray([0.02, -0.1, 0.05], dtype))


def source_pose():
    return np.asarray(camera.pose_from_planar(0.5, -0.2, 0.1, 0.0, 0.01, -0.02)) @ T_BC


@pytest.mark.slow
def test_plan_equals_its_poses():
    rgb, depth = frame()
    cfg = PipelineConfig(H, W)
    params = pipeline.default_params()
    a = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), plan())
    p = plan()
    # Jitted (substeps static): op by op, the rollout's scans compiled ~50 small XLA ops.
    poses = jax.jit(kinematics.rollout_cameras, static_argnums=7)(
        p.state0, p.command_times, p.commands, p.display_times, p.T_base_camera, 1.0, 1.0, 8)
    np.testing.assert_allclose(a.poses, poses, atol=1e-5)
    b = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), PoseTarget(a.poses))
    np.testing.assert_allclose(a.images, b.images, atol=1e-6)
    assert a.images.shape == (3, H, W, 3) and a.holes.shape == (3, H, W)
    assert a.images.dtype == jnp.float32
    assert not np.allclose(a.images[0], a.images[2])


@pytest.mark.slow
def test_no_retrace_at_same_shapes():
    cfg = PipelineConfig(H, W)
    traced = chex.assert_max_traces(pipeline._compensate, n=1)
    fn = jax.jit(traced, static_argnames=("config", "return_info"))
    for seed in range(3):
        rgb, depth = frame(seed)
        fn(pipeline.default_params(1e-4 * (seed + 1), mu=1.0 + 0.1 * seed), cfg, rgb, depth, K,
           source_pose(), plan())
    before = pipeline.compensate._cache_size()
    for seed in range(3):
        rgb, depth = frame(seed)
        pipeline.compensate(pipeline.default_params(eta=0.9 + 0.05 * seed), cfg, rgb, depth, K,
                            source_pose(), plan())
    assert pipeline.compensate._cache_size() - before <= 1


def test_learnables_live_in_params():
    params = pipeline.default_params(0.02, mu=0.8, eta=1.3)
    assert set(params) == {"log_gamma", "dynamics", "depth"}
    np.testing.assert_allclose(pipeline.gamma_of(params), 0.02, rtol=1e-6)
    np.testing.assert_allclose(pipeline.slip_gains(params), (0.8, 1.3), rtol=1e-6)
    # The plan is data: no field of it is a learnable.
    assert set(KinematicPlan._fields) == {"state0", "command_times", "commands",
                                          "display_times", "T_base_camera", "rates0",
                                          "recorded_zrp", "ground", "robot"}
    for bad in ({"gamma": 0.0}, {"mu": -1.0}, {"eta": float("nan")}):
        with pytest.raises(ValueError, match="must be a finite number > 0"):
            pipeline.default_params(**bad)


def _grad_scene(dtype):
    # A small fronto-parallel scene with smooth texture and depth, so that the soft blend
    # (gamma = 0.05) is smooth in the pose and a finite difference is meaningful.
    h, w = 12, 16
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([0.5 + 0.4 * np.sin(xx / 2.5), 0.5 + 0.4 * np.cos(yy / 2.0),
                    0.5 + 0.3 * np.sin((xx + yy) / 3.0)], -1).astype(dtype)
    depth = (2.0 + 0.3 * np.sin(xx / 4.0) + yy / 30.0).astype(dtype)
    k = np.array([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]], dtype)
    return rgb, depth, k, PipelineConfig(h, w, hole_fill="none", lowering="scatter")


@pytest.mark.slow
def test_check_grads_of_compensate_in_float64():
    # Reverse mode against central differences in float64, through the whole graph: the
    # rollout (mu, eta), the camera transform, the rasterizer and the blend (gamma).
    from jax.test_util import check_grads

    with jax.enable_x64(True):
        rgb, depth, k, cfg = _grad_scene(np.float64)
        target = plan(jnp.float64)
        T0 = np.asarray(source_pose(), np.float64)

        def f(log_gamma, log_mu, log_eta):
            params = {"log_gamma": log_gamma, "depth": None,
                      "dynamics": {"log_mu": log_mu, "log_eta": log_eta}}
            out = pipeline.compensate(params, cfg, rgb, depth, k, T0, target)
            assert out.images.dtype == jnp.float64
            return out.images

        # Strongly typed, like the shifted points of the finite differences: a weakly typed
        # start would compile the whole graph a second time.
        x = tuple(jnp.log(jnp.float64(v)) for v in (0.05, 0.9, 1.2))
        check_grads(f, x, order=1, modes=["rev"], eps=1e-5, atol=1e-4, rtol=1e-3)


@pytest.mark.slow
def test_one_descent_step_moves_mu_toward_the_truth():
    # The target is the graph's own prediction with the true mu = 0.8: a photometric loss
    # from mu = 1 must give a gradient that lowers mu (and the loss).
    rgb, depth, k, cfg = _grad_scene(np.float32)
    T0 = source_pose()

    def images(params):
        return pipeline.compensate(params, cfg, rgb, depth, k, T0, plan()).images

    # Every evaluation runs the graph's linearized forward (jax.vjp, value_and_grad): compiled
    # once with the backward, where plain calls would compile the forward a third time.
    truth = jax.vjp(images, pipeline.default_params(0.05, mu=0.8))[0]

    def loss(params):
        return jnp.mean(jnp.abs(images(params) - truth))

    params = pipeline.default_params(0.05, mu=1.0)
    loss0, g = jax.value_and_grad(loss)(params)
    assert float(g["dynamics"]["log_mu"]) > 0  # descent lowers log mu, toward log 0.8
    # A normalised step of 0.1 in log mu alone (eta and gamma are right already).
    g_mu = g["dynamics"]["log_mu"]
    step = {**params, "dynamics": {**params["dynamics"],
                                   "log_mu": params["dynamics"]["log_mu"] - 0.1 * jnp.sign(g_mu)}}
    mu1 = float(pipeline.slip_gains(step)[0])
    assert 0.8 < mu1 < 1.0
    assert float(jax.value_and_grad(loss)(step)[0]) < float(loss0)


def test_depth_none_needs_a_network():
    rgb, _ = frame()
    with pytest.raises(ValueError, match="depth network"):
        pipeline.compensate(pipeline.default_params(), PipelineConfig(H, W), rgb, None, K,
                            source_pose(), plan())


@pytest.mark.slow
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


@pytest.mark.slow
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


def _drive(n_frames=40, seed=3):
    """A recorded drive as the duck-typed sequence plan_from_sequence reads (no images)."""
    from types import SimpleNamespace

    cfg = synth.SynthConfig(stage="middle", n_frames=n_frames, seed=seed)
    traj = synth.simulate_trajectory(cfg)
    T_bc = np.asarray(synth.synth_T_base_camera(cfg.camera_height, cfg.camera_forward,
                                                cfg.camera_pitch_deg), np.float64)
    return SimpleNamespace(timestamps=traj.frame_times, poses=traj.T_world_base @ T_bc,
                           meta=SimpleNamespace(T_base_camera=T_bc),
                           commands=lambda: (traj.cmd_times, traj.cmds)), traj


def test_plan_from_sequence_rates_and_odometry_lead():
    seq, traj = _drive()
    ts = seq.timestamps
    display = ts[[11, 14]] - ts[10]
    p0 = pipeline.plan_from_sequence(seq, 0, ts[[1]] - ts[0])
    assert all(isinstance(f, np.ndarray) for f in p0[:6]) and p0.rates0.shape == (3,)
    assert p0.recorded_zrp is None and p0.ground is None and p0.robot is None
    np.testing.assert_array_equal(p0.rates0, 0.0)  # no odometry before frame 0
    p = pipeline.plan_from_sequence(seq, 10, display)
    # (z, roll, pitch) rates: the backward difference of the recorded terrain motion.
    roll_pitch_z = (traj.terrain[10] - traj.terrain[9]) / (ts[10] - ts[9])
    np.testing.assert_allclose(p.rates0, roll_pitch_z[[2, 0, 1]], rtol=1e-3, atol=1e-4)
    # Odometry two frames ahead of the image: the rollout starts there, its times relative
    # to that frame; at display time 0 the pose is the recorded one.
    lead = pipeline.plan_from_sequence(seq, 10, ts[[13, 14]] - ts[10], odom_frame=12)
    np.testing.assert_allclose(lead.display_times, ts[[13, 14]] - ts[12], atol=1e-6)
    np.testing.assert_allclose(lead.state0, camera.planar_from_pose(
        traj.T_world_base[12].astype(np.float32)), atol=1e-5)
    assert lead.command_times[0] <= 0 < lead.command_times[1]
    at12 = pipeline.plan_from_sequence(seq, 10, ts[[12, 14]] - ts[10], odom_frame=12)
    params = pipeline.default_params()
    for att in ("hold", "rate", "damped"):
        poses = pipeline.target_poses(params, PipelineConfig(H, W, attitude=att), at12)
        np.testing.assert_allclose(poses[0], seq.poses[12], atol=2e-5)
    with pytest.raises(ValueError, match="before the odometry of frame 12"):
        pipeline.plan_from_sequence(seq, 10, display[:1], odom_frame=12)


def test_attitude_setting_and_its_default_tau_on_a_drive():
    for kw, msg in (({"attitude": "spin"}, "unknown attitude model 'spin'"),
                    ({"attitude_tau": 0.0}, "attitude_tau must be a finite number > 0")):
        with pytest.raises(ValueError, match=msg):
            PipelineConfig(H, W, **kw)
    seq, _ = _drive(n_frames=60, seed=5)
    ts = seq.timestamps
    fn = jax.jit(pipeline.target_poses, static_argnums=1)
    params = pipeline.default_params(mu=0.9, eta=0.8)  # the drive's true slip gains
    inv_bc = np.linalg.inv(seq.meta.T_base_camera)
    err = {}
    for att in ("hold", "rate", "damped"):
        cfg = PipelineConfig(H, W, attitude=att)
        e = []
        for t in range(1, 59):
            plan = pipeline.plan_from_sequence(seq, t, ts[[t + 1]] - ts[t], window=8)
            pose = np.asarray(fn(params, cfg, plan))[0]
            got = camera.planar_from_pose(pose @ inv_bc)[3:]
            e.append(np.asarray(got) - camera.planar_from_pose(seq.poses[t + 1] @ inv_bc)[3:])
        err[att] = np.sqrt(np.mean(np.square(e), 0))
    # One frame ahead the terrain's motion is still nearly linear: extrapolating its rate
    # beats holding the attitude in every term, the damped model too.
    assert np.all(err["rate"] < 0.8 * err["hold"]), err
    assert np.all(err["damped"] < 0.9 * err["hold"]), err


# ------------------------------------------------------------------- the learned hole filler


def _net_setup(depth_input=True, band=1):
    """A tiny inpainter with non-trivial statistics and mask/depth weights, and a pipeline that
    fills with it."""
    from jaxcomp.models import inpaint as ip

    model = ip.variant_config("tiny", depth_input=depth_input)
    v = ip.init_inpaint_params(model, 0)
    r = np.random.default_rng(1)
    v["batch_stats"] = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.asarray(r.uniform(0.5, 1.5, x.shape) if p[-1].key == "var"
                                 else r.normal(0, 0.1, x.shape), jnp.float32),
        v["batch_stats"])  # fmt: skip
    v["params"]["mask_stem"] = jnp.asarray(r.normal(0, 0.3, v["params"]["mask_stem"].shape),
                                           jnp.float32)  # fmt: skip
    cfg = PipelineConfig(H, W, hole_fill="net", inpaint_model=model, refine_band=band)
    return model, v, cfg


def test_composite_leaves_covered_pixels_untouched_outside_the_band():
    from jaxcomp.models.inpaint import band_weights, composite

    r = np.random.default_rng(0)
    render = jnp.asarray(r.uniform(size=(2, 20, 24, 3)), jnp.float32)
    filled = jnp.asarray(r.uniform(size=(2, 20, 24, 3)), jnp.float32)
    holes = np.zeros((2, 20, 24), bool)
    holes[0, 5:8, 6:9] = True
    holes[1, 12, 3] = True
    out = np.asarray(composite(render, filled, holes))
    np.testing.assert_array_equal(out[~holes], np.asarray(render)[~holes])
    np.testing.assert_array_equal(out[holes], np.asarray(filled)[holes])
    band = 2
    out = np.asarray(composite(render, filled, holes, band))
    # Chessboard distance of each pixel to the nearest hole, by brute force.
    yy, xx = np.mgrid[0:20, 0:24]
    dist = np.full(holes.shape, 99)
    for b, y, x in zip(*np.nonzero(holes), strict=True):
        dist[b] = np.minimum(dist[b], np.maximum(np.abs(yy - y), np.abs(xx - x)))
    far = dist > band
    np.testing.assert_array_equal(out[far], np.asarray(render)[far])
    np.testing.assert_array_equal(out[holes], np.asarray(filled)[holes])
    w = np.asarray(band_weights(holes, band))
    np.testing.assert_allclose(w, np.clip(1 - dist / (band + 1), 0, 1), atol=1e-6)
    ring = dist == 1
    want = np.asarray(render) + (2 / 3) * (np.asarray(filled) - np.asarray(render))
    np.testing.assert_allclose(out[ring], want[ring], atol=1e-6)


@pytest.mark.slow
def test_compensate_with_the_net_equals_render_then_model():
    from jaxcomp.models.inpaint import composite, predict_inpaint

    model, v, cfg = _net_setup(depth_input=True, band=1)
    rgb, depth = frame()
    params = pipeline.default_params(inpaint_params=v)
    got = pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), plan())
    # The two-step reference: the raw render (no fill) and its depth, then the network.
    raw, info = pipeline.compensate(pipeline.default_params(), PipelineConfig(H, W,
                                    hole_fill="none"), rgb, depth, K, source_pose(), plan(),
                                    return_info=True)  # fmt: skip
    assert raw.holes.any() and (~raw.holes).any()
    net = jax.jit(predict_inpaint, static_argnums=1)(
        v, model, jnp.asarray(rgb, jnp.float32) / 255, raw.images, raw.holes, info.depth)
    want = composite(raw.images, net, raw.holes, 1)
    np.testing.assert_array_equal(got.holes, raw.holes)
    np.testing.assert_allclose(got.images, want, atol=1e-5)
    assert float(jnp.abs(got.images - raw.images)[raw.holes].min()) > 1e-3  # holes were filled
    with pytest.raises(ValueError, match=r"needs the inpainter's variables in params\['inp"):
        pipeline.compensate(pipeline.default_params(), cfg, rgb, depth, K, source_pose(), plan())
    for kw, msg in (({"hole_fill": "net"}, "needs PipelineConfig.inpaint_model"),
                    ({"refine_band": -1}, "refine_band must be an integer >= 0"),
                    ({"hole_fill": "telea"}, "unknown hole_fill 'telea'")):
        with pytest.raises(ValueError, match=msg):
            PipelineConfig(H, W, **kw)


@pytest.mark.slow
def test_net_fill_compiles_once(monkeypatch):
    model, v, cfg = _net_setup(depth_input=False, band=0)
    # compensate's body looks _compensate up when it traces: wrapped, it fails on a retrace.
    monkeypatch.setattr(pipeline, "_compensate",
                        chex.assert_max_traces(pipeline._compensate, n=1))  # fmt: skip
    before = pipeline.compensate._cache_size()
    for seed in range(3):
        rgb, depth = frame(seed)
        # Other weights and statistics each call: values, not the trace.
        # (On the host, as float32 products: op by op, jax compiled one multiply per shape.)
        vs = jax.tree.map(lambda x, s=seed: np.asarray(x) * np.float32(1.0 + 0.1 * s), v)
        params = pipeline.default_params(1e-4 * (seed + 1), inpaint_params=vs)
        pipeline.compensate(params, cfg, rgb, depth, K, source_pose(), plan())
    assert pipeline.compensate._cache_size() - before == 1
