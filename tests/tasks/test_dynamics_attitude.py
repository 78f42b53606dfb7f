"""One rollout and one attitude vocabulary for ``train dynamics`` and the adapter (issue 22).

Every attitude model the fit trains with is a mode of :func:`jaxcomp.pipeline.target_poses`,
the runtime's rollout: "recorded" reads the plan's ``recorded_zrp``, "ground" its ground
memory and robot.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import adapt, camera, graph, kinematics, pipeline
from jaxcomp.errors import ConfigError

T_BC = np.asarray(camera.look_from_base(0.1, 0.0, 0.35, pitch_down=0.05))
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # as tests/tasks/test_dynamics.py


def _plan(**kw) -> pipeline.KinematicPlan:
    f32 = jnp.float32
    fields = {"state0": jnp.asarray([0.5, -0.2, 0.1, 0.0, 0.01, -0.02], f32),
              "command_times": jnp.asarray([-0.05, 0.1, 0.2], f32),
              "commands": jnp.asarray([[0.4, 0.2], [0.5, -0.3], [0.3, 0.1]], f32),
              "display_times": jnp.asarray([0.1, 0.25], f32),
              "T_base_camera": jnp.asarray(T_BC, f32), "rates0": jnp.zeros(3, f32)}
    fields.update(kw)
    return pipeline.KinematicPlan(**fields)


def _old_target_attitude(params, config, plan, target_poses):
    """The removed ``losses.rollout_with_target_attitude``, written out: x, y, theta rolled
    out, z, roll, pitch of the recorded target frames."""
    mu, eta = pipeline.slip_gains(params)
    T_bc = jnp.asarray(plan.T_base_camera, jnp.float32)
    planar = kinematics.rollout_planar(plan.state0[:3], plan.command_times, plan.commands,
                                       plan.display_times, mu, eta, config.substeps,
                                       config.integrator)
    zrp = camera.planar_from_pose(jnp.asarray(target_poses) @ camera.inverse(T_bc))[:, 3:]
    T_wb = camera.pose_from_planar(planar[:, 0], planar[:, 1], planar[:, 2], zrp[:, 0],
                                   zrp[:, 1], zrp[:, 2])
    return camera.camera_pose(T_wb, T_bc)


def _tilted_targets(params, plan):
    """(F, 4, 4) recorded target poses whose attitude is not the held one."""
    held = pipeline.target_poses(params, pipeline.PipelineConfig(16, 12), plan)
    base = np.array(camera.planar_from_pose(np.asarray(held) @ np.linalg.inv(T_BC)))
    base[:, 3:] += [[0.02, 0.03, -0.04], [-0.01, -0.02, 0.05]]
    return (np.asarray(camera.pose_from_planar(*base.T)) @ T_BC).astype(np.float32)


# ------------------------------------------------------------------------------- recorded
def test_recorded_mode_gives_the_old_target_attitude_poses():
    params = pipeline.default_params(mu=0.9, eta=1.1)
    cfg = pipeline.PipelineConfig(16, 12, attitude="recorded")
    plan = _plan()
    T = _tilted_targets(params, plan)
    got = pipeline.target_poses(params, cfg, plan._replace(
        recorded_zrp=pipeline.recorded_attitude(T, T_BC)))
    np.testing.assert_allclose(got, _old_target_attitude(params, cfg, plan, T), atol=1e-5)
    # The planar part is the rollout's (the held mode's), the attitude the targets'.
    inv_bc = np.linalg.inv(T_BC)
    held = pipeline.target_poses(params, pipeline.PipelineConfig(16, 12), plan)
    a = np.asarray(camera.planar_from_pose(np.asarray(got) @ inv_bc))
    np.testing.assert_allclose(a[:, :3], np.asarray(camera.planar_from_pose(
        np.asarray(held) @ inv_bc))[:, :3], atol=1e-5)
    np.testing.assert_allclose(a[:, 3:], np.asarray(camera.planar_from_pose(T @ inv_bc))[:, 3:],
                               atol=1e-5)


def test_training_samples_carry_the_target_frames_recorded_attitude(tmp_path):
    from jaxcomp.tasks import dynamics as task
    from tests.helpers.sequences import write_sequence

    path, _ = write_sequence(tmp_path / "s", n=8)
    cfg = task.DynamicsTrainConfig(data=(str(path),), delays=(1, 3))
    assert cfg.attitude == "recorded"  # the default, the behaviour of the old "target"
    samples = task.prepare_samples(cfg, progress=False)
    a = samples.arrays
    T_bc = a["plan"].T_base_camera[0]
    want = np.asarray(pipeline.recorded_attitude(a["target_poses"], T_bc))
    np.testing.assert_allclose(a["plan"].recorded_zrp, want, atol=1e-6)
    assert a["plan"].ground is None
    assert task.fit_graph(cfg, samples.height, samples.width).config.attitude == "recorded"
    # Another attitude model carries no recorded attitude (the rollout never reads one).
    held = task.prepare_samples(task.DynamicsTrainConfig(data=(str(path),), delays=(1, 3),
                                                         attitude="hold"), progress=False)
    assert held.arrays["plan"].recorded_zrp is None


def test_the_recorded_loss_is_the_loss_at_the_old_poses():
    # The fit's loss with attitude recorded renders exactly where the old target-attitude
    # rollout put the camera.
    from jaxcomp import losses

    h, w = 12, 16
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([0.5 + 0.4 * np.sin(xx / 2.5), 0.5 + 0.4 * np.cos(yy / 2.0),
                    0.5 + 0.3 * np.sin((xx + yy) / 3.0)], -1).astype(np.float32)
    depth = (2.0 + 0.3 * np.sin(xx / 4.0) + yy / 30.0).astype(np.float32)
    K = np.array([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]], np.float32)
    pose = (np.asarray(camera.pose_from_planar(0.5, -0.2, 0.1, 0.0, 0.01, -0.02))
            @ T_BC).astype(np.float32)
    cfg = pipeline.PipelineConfig(h, w, hole_fill="none", lowering="scatter",
                                  attitude="recorded")
    params = pipeline.default_params(0.05, mu=0.9, eta=1.1)
    plan = _plan()
    T = _tilted_targets(params, plan)
    targets = np.full((2, h, w, 3), 0.5, np.float32)
    sample = losses.FrameSample(rgb, depth, K, pose, plan._replace(
        recorded_zrp=pipeline.recorded_attitude(T, T_BC)), targets, T, np.int32(0))
    lw = jnp.ones(1)
    loss = jax.jit(losses.future_frame_loss, static_argnums=1, compiler_options=FAST_COMPILE)
    got, _ = loss(params, cfg, sample, lw)
    old = pipeline.PoseTarget(_old_target_attitude(params, cfg, plan, T))
    want, _ = loss(params, cfg, sample._replace(plan=old), lw)
    assert float(got) == pytest.approx(float(want), rel=1e-5, abs=1e-7)


# ----------------------------------------------------------------------------- vocabulary
def test_train_dynamics_cli_refuses_the_old_spelling(capsys, tmp_path):
    from jaxcomp.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "dynamics", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
              "--attitude", "target"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --attitude: invalid choice: 'target'" in err
    assert all(f"'{a}'" in err for a in graph.ATTITUDES)


def test_an_earlier_runs_config_with_target_reads_as_recorded(tmp_path):
    from jaxcomp.tasks import load_config
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig

    assert DynamicsTrainConfig(data=("x",), attitude="target").attitude == "recorded"
    f = tmp_path / "old.json"
    f.write_text(json.dumps({"task": "dynamics", "data": ["x"], "attitude": "target"}))
    assert load_config(f, task="dynamics")[1].attitude == "recorded"
    with pytest.raises(ConfigError, match="attitude"):
        DynamicsTrainConfig(data=("x",), attitude="source")  # never a train spelling


def test_adapt_vocabulary_and_its_old_spellings():
    assert adapt.ATTITUDES == ("recorded", "hold")
    assert adapt.AdaptConfig().attitude == "recorded"
    assert adapt.AdaptConfig(attitude="target") == adapt.AdaptConfig(attitude="recorded")
    assert adapt.AdaptConfig(attitude="source").attitude == "hold"
    assert adapt.AdaptConfig(attitude="hold").pipeline_config().attitude == "hold"
    assert adapt.AdaptConfig().pipeline_config().attitude == "recorded"
    with pytest.raises(ConfigError, match="attitude"):
        adapt.AdaptConfig(attitude="ground")


def test_robot_geometry_options(tmp_path, capsys):
    from jaxcomp.cli import main
    from jaxcomp.tasks import dynamics as task
    from tests.helpers.sequences import write_sequence

    path, _ = write_sequence(tmp_path / "s", n=6)  # no sequence.json robot block
    cfg = task.DynamicsTrainConfig(data=(str(path),), delays=(1,), attitude="ground")
    with pytest.raises(ConfigError) as e:
        task.prepare_samples(cfg, progress=False)
    msg = str(e.value)
    assert "\n" not in msg and "--wheelbase M --track M" in msg and "--attitude ground" in msg
    assert main(["train", "dynamics", "--data", str(path), "--out", str(tmp_path / "o"),
                 "--attitude", "ground", "--no-progress"]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--wheelbase M --track M" in err
    with pytest.raises(ConfigError, match="wheelbase and track together"):
        task.DynamicsTrainConfig(data=("x",), attitude="ground", wheelbase=0.3)
    with pytest.raises(ConfigError, match="attitude ground"):
        task.DynamicsTrainConfig(data=("x",), wheelbase=0.3, track=0.25)
    with pytest.raises(SystemExit):
        main(["train", "dynamics", "--data", "x", "--out", "o", "--wheelbase", "-1"])


# --------------------------------------------------------------------------------- ground
@pytest.fixture(scope="module")
def uneven(tmp_path_factory):
    """A tiny turning drive over uneven ground (its sequence.json has the robot block)."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    path = tmp_path_factory.mktemp("uneven") / "s3"
    generate_sequence(SynthConfig(stage="middle", width=64, height=36, n_frames=12, mu=0.8,
                                  eta=0.7, seed=3, turning=True, surface="uneven"), path,
                      progress=False)
    return path


def test_ground_samples_carry_the_causal_memory_and_the_robot(uneven):
    from jaxcomp.data import load_sequence
    from jaxcomp.tasks import dynamics as task

    cfg = task.DynamicsTrainConfig(data=(str(uneven),), delays=(2,), stride=3,
                                   attitude="ground", wheelbase=0.4, track=0.3)
    samples = task.prepare_samples(cfg, progress=False)
    plan = samples.arrays["plan"]
    assert plan.recorded_zrp is None
    n = graph.GraphSpec(attitude="ground").ground_config().cells
    assert plan.ground.height.shape == (4, n, n) and plan.ground.origin.dtype == np.int32
    np.testing.assert_array_equal(plan.robot.wheelbase, np.float32(0.4))  # the options win
    np.testing.assert_array_equal(plan.robot.track, np.float32(0.3))
    # Sample 2 (source frame 6) holds what frames 0..6 alone make: nothing later.
    seq = load_sequence(uneven)
    pcfg = pipeline.PipelineConfig(36, 64, attitude="ground")
    fresh = jax.device_get(pipeline.SequenceGround(pcfg, seq).upto(6))
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(jax.tree.map(lambda x: x[2],
                                                                         plan.ground)),
                    strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_a_ground_training_step_has_finite_gradients_and_compiles_once(uneven):
    # The fit's loss with attitude ground, batched like the loop's (the memory's int32
    # origin through the data mesh): finite, non-zero gradients in log mu and log eta, one
    # trace for batches of other rows.
    import optax

    from jaxcomp.tasks import dynamics as task
    from jaxcomp.training import data_mesh, replicate, shard_batch

    cfg = task.DynamicsTrainConfig(data=(str(uneven),), delays=(2,), batch=2,
                                   attitude="ground", mu0=1.2, eta0=1.2)
    samples = task.prepare_samples(cfg, progress=False)
    start = task.fit_graph(cfg, samples.height, samples.width, meta=samples.metas[0])
    assert start.config.attitude == "ground" and start.config.ground is not None
    mesh = data_mesh()
    # Replicated on the mesh like the loop's state (a committed single-device array would be
    # another signature than the updated params' and compile again).
    params = replicate(task._init_params(cfg, len(samples.groups), start.params), mesh)
    loss_fn = task.make_loss(cfg, start.config, samples.groups)
    traces = []

    def f(p, b):
        traces.append(1)
        return loss_fn(p, b, None)[0]

    vg = jax.jit(jax.value_and_grad(f), compiler_options=FAST_COMPILE)
    values = []
    tx = optax.adam(0.05)
    opt = tx.init(params)
    for rows in ([0, 5], [3, 8], [0, 5]):
        b = shard_batch(task.make_batch(samples, np.asarray(rows), np.zeros(2, np.int32),
                                        np.ones(1, np.float32)), mesh)
        assert b["sample"]["plan"].ground.origin.dtype == jnp.int32
        v, g = vg(params, b)
        grads = np.concatenate([np.ravel(g["dynamics"]["log_mu"]),
                                np.ravel(g["dynamics"]["log_eta"])])
        assert np.isfinite(float(v)) and np.all(np.isfinite(grads)) and np.all(grads != 0)
        values.append(float(v))
        upd, opt = tx.update(g, opt, params)
        params = optax.apply_updates(params, upd)
    assert len(traces) == 1
    # From mu = eta = 1.2 (truth 0.8, 0.7) two steps on these rows lower their loss.
    assert values[2] < values[0]


def test_a_workdir_of_an_earlier_run_with_target_resumes(tmp_path):
    # The run config an earlier version wrote says attitude "target"; the same fit resumes
    # from its checkpoint (the pose fit: the same loop without rendering).
    from jaxcomp.tasks import dynamics as task
    from tests.helpers.sequences import write_sequence

    path, _ = write_sequence(tmp_path / "s", n=8)
    out = tmp_path / "run"
    base = dict(data=(str(path),), delays=(1,), fit="poses", batch=2, ckpt_every=2,
                log_every=1)
    task.train_dynamics(task.DynamicsTrainConfig(**base, steps=2), out, progress=False)
    written = json.loads((out / "config.json").read_text())
    assert written["train"]["attitude"] == "recorded"
    written["train"]["attitude"] = "target"
    (out / "config.json").write_text(json.dumps(written))
    state, _ = task.train_dynamics(task.DynamicsTrainConfig(**base, steps=4,
                                                            attitude="target"), out,
                                   progress=False)
    assert int(state.step) == 4
