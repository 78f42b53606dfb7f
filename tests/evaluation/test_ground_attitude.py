"""attitude="ground" in the offline evaluation and the graph (issue 22): causal, exact on flat
ground, differentiable, one compilation."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp import camera, evaluation, ground, pipeline
from jaxcomp.data import synth
from jaxcomp.data.sequence import load_sequence
from jaxcomp.evaluation.predictors import Predictor, run_methods

MU, ETA = 0.9, 0.8


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    d = tmp_path_factory.mktemp("ground")
    out = {}
    for surface in ("uneven", "flat"):
        cfg = synth.SynthConfig(stage="early", width=96, height=54, n_frames=34, seed=5,
                                surface=surface, mu=MU, eta=ETA, relief_m=0.04)
        out[surface] = synth.generate_sequence(cfg, d / surface, progress=False)
    return out


def _config(attitude: str, **kw) -> evaluation.EvalConfig:
    return evaluation.EvalConfig.of(delays=(1, 5), methods=("ours",), poses="kinematics",
                                    mu=MU, eta=ETA, attitude=attitude, no_lpips=True,
                                    grid_frames=0, **{"stride": 3, **kw})


class _Poisoned:
    """A sequence whose depth and recorded poses after frame t are garbage (its images, the
    metrics' targets, and its commands, which the operator sent, stay)."""

    def __init__(self, seq, t: int):
        self._seq, self._t = seq, t
        poses = np.array(seq.poses, np.float64)
        rng = np.random.default_rng(0)
        poses[t + 1:, :3, 3] += rng.normal(0.0, 0.5, poses[t + 1:, :3, 3].shape)
        poses[t + 1:, :3, :3] = poses[t + 1:, :3, :3] @ np.asarray(
            camera.pose_from_planar(0.0, 0.0, 0.3, 0.0, 0.2, -0.2))[:3, :3]
        self.poses = poses

    def depth(self, i):
        d = self._seq.depth(i)
        return d if i <= self._t else np.full_like(d, 0.3)

    def __getattr__(self, name):
        return getattr(self._seq, name)


def test_ground_is_causal(drives):
    """The prediction from frame t reads no depth and no pose of a later frame."""
    seq = load_sequence(drives["uneven"])
    cfg = _config("ground")
    t = 8
    clean = Predictor(cfg, seq, None, 16)
    poisoned = Predictor(cfg, _Poisoned(seq, t), None, 16)
    for p in (clean, poisoned):  # memories of frames 0..t-1 first, as the protocol does
        p.ground.upto(t - 1)
    a, b = clean.inputs(t), poisoned.inputs(t)
    pa, pb = clean._target_poses(a), poisoned._target_poses(b)
    np.testing.assert_array_equal(pa, pb)
    ia, _, _ = run_methods(clean, a, ("ours",))
    ib, _, _ = run_methods(poisoned, b, ("ours",))
    np.testing.assert_array_equal(ia["ours"], ib["ours"])
    # ...and the poison is felt once the frames it spoils are received.
    later = poisoned.inputs(t + 2)
    assert not np.allclose(clean._target_poses(clean.inputs(t + 2)),
                           poisoned._target_poses(later), atol=1e-4)


def test_ground_on_flat_ground_is_hold_and_runs_end_to_end(drives, tmp_path):
    """Flat world: placements are level everywhere, so ground's poses are hold's (to float32
    rounding of the memory's heights); the results carry the attitude rows, and the report
    its plot and table."""
    from jaxcomp.evaluation.report import write_report

    runs = {a: evaluation.evaluate([drives["flat"]], _config(a), progress=False)
            for a in ("hold", "ground")}
    out = {a: r.results for a, r in runs.items()}
    names = {p.name for p in write_report(tmp_path / "report", runs["ground"])}
    assert "attitude.png" in names
    assert (tmp_path / "report" / "attitude.png").read_bytes()[:4] == b"\x89PNG"
    assert "Attitude error of the rollout (--attitude ground)" in (
        tmp_path / "report" / "table.md").read_text()
    psnr = {a: {r["delay"]: r["psnr"] for r in out[a]["results"] if r["sequence"] == "*"
                and r["stage"] == "all"} for a in out}
    for k in (1, 5):
        assert abs(psnr["ground"][k] - psnr["hold"][k]) < 0.05
    att = out["ground"]["attitude"]
    assert att["model"] == "ground" and {r["delay"] for r in att["rms"]} == {1, 5}
    tr = next(iter(att["trace"].values()))
    assert np.asarray(tr["predicted_roll_pitch_deg"]).shape == (len(tr["t"]), 2, 2)


def test_ground_cuts_the_attitude_error_on_uneven_ground(drives):
    """Once the wheels' ground has been seen, ground predicts the attitude's change: its
    roll-and-pitch RMS at t+5 over the drive's last frames is well under hold's."""
    seq = load_sequence(drives["uneven"])
    err = {}
    for a in ("hold", "ground"):
        p = Predictor(_config(a), seq, None, 16)
        e = np.stack([p.attitude_errors(p.inputs(t)) for t in range(22, 29)])
        err[a] = np.sqrt(np.mean((e[:, -1, 0, 1:] - e[:, -1, 1, 1:]) ** 2))
    assert err["ground"] < 0.6 * err["hold"], err


# --------------------------------------------------------------------------- in the graph
def _tilted_memory(dtype):
    cfg = ground.GroundConfig(extent_m=2.0, cell_m=0.05)
    n = cfg.cells
    mem = ground.init(cfg, jnp.zeros(2, dtype), dtype=dtype)
    o = np.asarray(mem.origin)
    xs = (o[0] + np.arange(n) + 0.5) * cfg.cell_m
    ys = (o[1] + np.arange(n) + 0.5) * cfg.cell_m
    h = 0.05 * np.sin(2.0 * xs)[:, None] + 0.03 * np.cos(3.0 * ys)[None, :]
    return cfg, mem._replace(height=jnp.asarray(h, dtype), weight=jnp.full((n, n), 40.0, dtype))


def _plan(mem, dtype):
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return pipeline.KinematicPlan(
        state0=f([0.0, 0.0, 0.1, 0.0, 0.01, -0.02]), command_times=f([0.0, 0.2]),
        commands=f([[0.5, 0.3], [0.4, -0.2]]), display_times=f([0.1, 0.3, 0.5]),
        T_base_camera=f(camera.look_from_base(0.1, 0.0, 0.35, 0.07)), rates0=f([0.0] * 3),
        ground=mem, robot=ground.Robot(f(0.29), f(0.26)))


def test_target_poses_ground_gradients_in_mu_eta_and_the_start():
    with jax.enable_x64(True):
        gcfg, mem = _tilted_memory(jnp.float64)
        cfg = pipeline.PipelineConfig(height=8, width=8, attitude="ground", ground=gcfg)
        plan = _plan(mem, jnp.float64)
        params = pipeline.default_params(mu=0.9, eta=0.8)
        params = jax.tree.map(lambda x: None if x is None else jnp.asarray(x, jnp.float64),
                              params)

        @jax.jit  # check_grads evaluates it many times: one compilation, not eager ops
        def f(log_mu, log_eta, xyt):
            p = {**params, "dynamics": {"log_mu": log_mu, "log_eta": log_eta}}
            pl = plan._replace(state0=plan.state0.at[:3].set(xyt))
            return pipeline.target_poses(p, cfg, pl, jnp.float64)

        check_grads(f, (jnp.log(0.9), jnp.log(0.8), plan.state0[:3]), order=1,
                    modes=("rev",), atol=1e-6, rtol=1e-5)
        # The ground moved the attitude (else the check above proves nothing about place).
        hold = pipeline.target_poses(params, pipeline.PipelineConfig(height=8, width=8), plan,
                                     jnp.float64)
        assert np.abs(np.asarray(f(jnp.log(0.9), jnp.log(0.8), plan.state0[:3]))
                      - np.asarray(hold)).max() > 1e-3


def test_compensate_with_ground_gradients_and_one_compilation():
    """check_grads of compensate in log mu, log eta through the placement (float64), and a
    fixed cost under jit: new memories and plans do not retrace."""
    with jax.enable_x64(True):
        gcfg, mem = _tilted_memory(jnp.float64)
        cfg = pipeline.PipelineConfig(height=6, width=8, attitude="ground", ground=gcfg,
                                      hole_fill="none")
        plan = _plan(mem, jnp.float64)
        rng = np.random.default_rng(1)
        rgb = jnp.asarray(rng.uniform(size=(6, 8, 3)), jnp.float64)
        depth = jnp.full((6, 8), 2.0, jnp.float64)
        K = jnp.asarray([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]], jnp.float64)
        T = jnp.asarray(camera.look_from_base(0.1, 0.0, 0.35, 0.07), jnp.float64)
        base = jax.tree.map(lambda x: None if x is None else jnp.asarray(x, jnp.float64),
                            pipeline.default_params(1e-3, mu=0.9, eta=0.8))

        @jax.jit
        def loss(log_mu, log_eta):
            p = {**base, "dynamics": {"log_mu": log_mu, "log_eta": log_eta}}
            out = pipeline.compensate(p, cfg, rgb, depth, K, T, plan)
            return jnp.mean(out.images ** 2)

        check_grads(loss, (jnp.log(0.9), jnp.log(0.8)), order=1, modes=("rev",), atol=1e-5,
                    rtol=1e-3)

    gcfg, mem = _tilted_memory(jnp.float32)
    cfg = pipeline.PipelineConfig(height=12, width=16, attitude="ground", ground=gcfg)
    params = pipeline.default_params()
    K = np.asarray([[12.0, 0, 7.5], [0, 12.0, 5.5], [0, 0, 1]], np.float32)
    T = np.asarray(camera.look_from_base(0.1, 0.0, 0.35, 0.07), np.float32)
    rgb = np.zeros((12, 16, 3), np.float32)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(memory, depth, time, plan):
        cloud, memory = pipeline._prepare_frame(params, cfg, rgb, depth, K, T, memory, time)
        return pipeline._display_frame(params, cfg, cloud, plan._replace(ground=memory))

    for i in range(3):
        d = np.full((12, 16), 1.0 + i, np.float32)
        step(mem, d, np.float32(i), _plan(mem, jnp.float32))
