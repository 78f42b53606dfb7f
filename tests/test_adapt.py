"""Online adaptation of (mu, eta) (jaxcomp.adapt): one compilation, bounded and robust updates.

One tiny turning synthetic drive (96x64, 16 Hz, true mu = 0.8, eta = 0.6) serves every test;
the adapter runs at full resolution on it (downsample 1) so that the scene keeps some detail.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import adapt
from jaxcomp.data import synth
from jaxcomp.data.sequence import load_sequence
from jaxcomp.errors import ConfigError

W, H = 96, 64
TRUTH = (0.8, 0.6)
GAP = 3  # frames between two arrivals (skip 2 at 16 Hz)
WINDOW = 8


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    path = tmp_path_factory.mktemp("adapt") / "drive"
    cfg = synth.SynthConfig(stage="middle", width=W, height=H, n_frames=40, rate_hz=16.0,
                            mu=TRUTH[0], eta=TRUTH[1], turning=True, seed=3)
    synth.generate_sequence(cfg, path, progress=False)
    return load_sequence(path)


def config(**kw) -> adapt.AdaptConfig:
    return adapt.AdaptConfig(height=H, width=W, downsample=1, **kw)


def pair(seq, i: int):
    return adapt.inputs_from_sequence(seq, i, i + GAP, WINDOW)


def same_tree(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.slow
def test_adapts_towards_the_truth_from_one(seq):
    cfg = config()
    state = adapt.init_state(cfg)
    for i in range(0, len(seq) - GAP, GAP):
        state = adapt.adapt_step(cfg, state, *pair(seq, i))
        assert adapt.VERDICTS[int(state.verdict)] == "accepted"
    mu, eta = adapt.gains(state)
    # The drive turns from 0.75 s on; at 96x64 the estimate is noisy, but both errors (in log)
    # have shrunk to well under half of where they started.
    assert abs(np.log(mu / TRUTH[0])) < 0.5 * abs(np.log(TRUTH[0]))
    assert abs(np.log(eta / TRUTH[1])) < 0.5 * abs(np.log(TRUTH[1]))
    assert int(state.frames) == int(state.accepted) == 13 and int(state.rejected) == 0
    assert float(state.loss_mean) > 0 and np.isfinite(float(state.loss_dev))


@pytest.mark.slow
def test_compiled_once_for_new_values(seq):
    # Autodiff gradients and two Adam steps a frame: the other path through the step.
    cfg = config(gradient="autodiff", optimizer="adam", learning_rate=0.05, steps=2)
    chex.clear_trace_counter()
    traced = chex.assert_max_traces(adapt._step, n=1)
    # Compiling is nearly all of this test's time; LLVM's optimisation passes are ~40% of it
    # and have no say in how often the step is traced or compiled.
    step = jax.jit(traced, static_argnames=("config",),
                   compiler_options={"xla_backend_optimization_level": 0})
    state = adapt.init_state(cfg)
    for i in (0, 6, 12, 18):  # new frames, plans and states at the same shapes
        state = step(cfg, state, *pair(seq, i))
    assert int(state.frames) == 4 and all(np.isfinite(adapt.gains(state)))
    assert adapt.gains(state) != (1.0, 1.0)
    # The jitted entry point, with the default settings: one compilation for new values.
    cfg = config()
    before = adapt.adapt_step._cache_size()
    for i, start in ((3, (0.9, 1.1)), (9, (1.0, 1.0)), (15, (1.2, 0.7))):
        adapt.adapt_step(cfg, adapt.init_state(cfg, *start), *pair(seq, i))
    assert adapt.adapt_step._cache_size() - before <= 1


def _warm(cfg, seq, n=4):
    state = adapt.init_state(cfg)
    for i in range(0, GAP * n, GAP):
        state = adapt.adapt_step(cfg, state, *pair(seq, i))
    assert int(state.accepted) == n
    return state


@pytest.mark.parametrize("kind", ["black", "nan_pose", "occluded", "frozen_source"])
def test_a_corrupt_or_occluded_frame_changes_nothing(seq, kind):
    cfg = config()
    state = _warm(cfg, seq)
    obs, inp = pair(seq, GAP * 4)
    if kind == "black":
        obs = obs._replace(rgb=np.zeros_like(obs.rgb))
    elif kind == "nan_pose":  # its odometry is corrupt (a float image's NaN reads the same)
        pose = obs.pose.copy()
        pose[0, 3] = np.nan
        obs = obs._replace(pose=pose)
    elif kind == "occluded":
        # A leaf over the lower 60% of the lens: a plausible image, an outlier of a loss.
        rgb = obs.rgb.copy()
        rgb[int(0.4 * H):] = (40, 120, 30)
        obs = obs._replace(rgb=rgb)
    else:
        inp = inp._replace(rgb=np.full_like(inp.rgb, 128))
    good = adapt.adapt_step(cfg, state, *pair(seq, GAP * 4))
    assert adapt.VERDICTS[int(good.verdict)] == "accepted"
    assert not same_tree(good.params, state.params)  # the clean frame would have moved them
    new = adapt.adapt_step(cfg, state, obs, inp)
    want = "outlier" if kind == "occluded" else "corrupt"
    assert adapt.VERDICTS[int(new.verdict)] == want
    assert same_tree(new.params, state.params) and same_tree(new.opt_state, state.opt_state)
    assert adapt.gains(new) == adapt.gains(state)
    assert int(new.rejected) == 1 and int(new.accepted) == int(state.accepted)
    assert int(new.frames) == int(state.frames) + 1
    if kind != "occluded":  # a corrupt frame leaves the loss statistic alone
        assert float(new.loss_mean) == float(state.loss_mean)


def test_a_lasting_change_of_scene_is_accepted_again(seq):
    # The statistic takes in relative outliers clipped to the threshold, so a loss level that
    # stays higher (the lens stays dirty) is accepted after a few frames: no lock-up.
    cfg = config()
    state = _warm(cfg, seq)
    verdicts = []
    for k in range(12):
        obs, inp = pair(seq, GAP * (4 + k % 3))
        rgb = obs.rgb.copy()
        rgb[int(0.5 * H):] = (40, 120, 30)
        state = adapt.adapt_step(cfg, state, obs._replace(rgb=rgb), inp)
        verdicts.append(adapt.VERDICTS[int(state.verdict)])
    assert verdicts[0] == "outlier" and "accepted" in verdicts


@pytest.mark.slow
def test_each_step_is_clipped_and_kept_in_the_trust_range(seq):
    # A huge step size: the clip bounds every move to max_step, and the trust range [0.3, 0.7]
    # (the truth mu = 0.8 lies above it) holds mu at its edge.
    cfg = config(optimizer="sgd", learning_rate=1e6, max_step=0.05, trust_low=0.3,
                 trust_high=0.7)
    state = adapt.init_state(cfg, 0.68, 0.68)
    s = adapt.adapt_step(cfg, state, *pair(seq, 24))  # a frame of the turn: eta is pinned
    mu, eta = adapt.gains(s)
    assert mu == pytest.approx(0.7, rel=1e-6)
    assert abs(np.log(eta / 0.68)) == pytest.approx(0.05, abs=1e-5) and eta < 0.68
    assert adapt.gains(adapt.init_state(cfg, 5.0, 0.1)) == pytest.approx((0.7, 0.3))


def test_reset_and_init(seq):
    cfg = config()
    state = _warm(cfg, seq, n=2)
    again = adapt.reset(cfg, state)
    assert adapt.gains(again) == pytest.approx(adapt.gains(state))
    assert int(again.frames) == int(again.accepted) == 0 and float(again.loss_mean) == 0
    fresh = adapt.init_state(cfg, 1.2, 0.7)
    assert adapt.gains(fresh) == pytest.approx((1.2, 0.7))
    assert same_tree(adapt.reset(cfg, state, 1.2, 0.7), fresh)
    with pytest.raises(ValueError, match="mu must be a finite number > 0"):
        adapt.init_state(cfg, 0.0)


def test_prediction_must_be_one_frame(seq):
    cfg = config()
    obs, inp = pair(seq, 0)
    plan = inp.plan._replace(display_times=np.repeat(inp.plan.display_times, 2))
    with pytest.raises(ValueError, match="one frame"):
        adapt.adapt_step(cfg, adapt.init_state(cfg), obs, inp._replace(plan=plan))


def test_downsampling():
    img = jnp.arange(5 * 7 * 3, dtype=jnp.float32).reshape(5, 7, 3)
    small = adapt.downsample_image(img, 2)
    assert small.shape == (2, 3, 3)
    np.testing.assert_allclose(small[0, 0], img[:2, :2].mean(axis=(0, 1)))
    depth = jnp.array([[0.0, 2.0, 0.0, 0.0], [4.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(adapt.downsample_depth(depth, 2), [[3.0, 0.0]])


def test_config_domains():
    with pytest.raises(ConfigError, match="trust_low"):
        adapt.AdaptConfig(trust_low=2.0, trust_high=1.5)
    with pytest.raises(ConfigError, match="newton needs gradient central"):
        adapt.AdaptConfig(optimizer="newton", gradient="autodiff")
    with pytest.raises(ConfigError, match="downsample"):
        adapt.AdaptConfig(height=8, width=8, downsample=8)
    with pytest.raises(ConfigError, match="adapt: steps must be an integer"):
        adapt.AdaptConfig(steps=0)
    with pytest.raises(ConfigError, match="optimizer"):
        adapt.AdaptConfig(optimizer="lbfgs")


def test_converged_at():
    mu = np.array([1.0, 0.9, 0.82, 0.79, 0.81])
    eta = np.array([1.0, 0.7, 0.62, 0.58, 0.61])
    assert adapt.converged_at(mu, eta, 0.8, 0.6) == 2
    assert adapt.converged_at(mu[:4], np.r_[eta[:3], 0.7], 0.8, 0.6) is None
    assert adapt.converged_at(mu, eta, 1.0, 1.0, tol=0.5) == 0


def test_recorded_attitude_scores_at_the_arrived_frames_attitude(seq):
    # attitude "recorded" (the old "target") is the pipeline's recorded mode: the same step as
    # holding a source state whose (z, roll, pitch) are the arrived frame's, which is what
    # the adapter did before the attitude was the plan's. "hold" (the old "source") differs.
    from jaxcomp import camera

    rec, held = config(), config(attitude="source")
    assert rec.attitude == "recorded" and held.attitude == "hold"
    obs, inp = pair(seq, 6)
    zrp = np.asarray(camera.planar_from_pose(
        obs.pose @ np.linalg.inv(inp.plan.T_base_camera)))[3:]
    moved = inp._replace(plan=inp.plan._replace(
        state0=np.concatenate([inp.plan.state0[:3], zrp]).astype(np.float32)))
    state = adapt.init_state(rec)
    a = adapt.adapt_step(rec, state, obs, inp)
    b = adapt.adapt_step(held, adapt.init_state(held), obs, moved)
    np.testing.assert_allclose(float(a.loss), float(b.loss), rtol=1e-5)
    np.testing.assert_allclose(adapt.gains(a), adapt.gains(b), rtol=1e-5)
    assert float(adapt.adapt_step(held, adapt.init_state(held), obs, inp).loss) != float(a.loss)
    # Whatever else the plan carries (here a recorded attitude of its own) is not read.
    carried = inp._replace(plan=inp.plan._replace(
        recorded_zrp=np.zeros((1, 3), np.float32)))
    assert float(adapt.adapt_step(rec, state, obs, carried).loss) == float(a.loss)
