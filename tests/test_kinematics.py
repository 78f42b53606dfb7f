"""Skid-steer rollout: closed forms, convergence in substeps, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp import camera, kinematics


def test_straight_line_closed_form():
    times = jnp.asarray([0.0])
    cmds = jnp.asarray([[0.5, 0.0]])
    q = jnp.asarray([0.1, 0.5, 1.0])
    st = kinematics.rollout_planar(jnp.asarray([1.0, 2.0, 0.3]), times, cmds, q, mu=0.8,
                                   substeps=1)
    d = 0.8 * 0.5 * np.asarray(q)
    np.testing.assert_allclose(st[:, 0], 1.0 + d * np.cos(0.3), atol=1e-6)
    np.testing.assert_allclose(st[:, 1], 2.0 + d * np.sin(0.3), atol=1e-6)
    np.testing.assert_allclose(st[:, 2], 0.3, atol=1e-7)


@pytest.mark.parametrize("method,substeps,tol", [("arc", 1, 1e-5), ("euler", 400, 2e-3)])
def test_constant_arc_closed_form(method, substeps, tol):
    mu, eta, v, w = 0.9, 0.7, 0.6, 0.8
    q = jnp.asarray([0.25, 1.0, 2.0])
    st = kinematics.rollout_planar(jnp.zeros(3), jnp.asarray([-0.1]), jnp.asarray([[v, w]]), q,
                                   mu=mu, eta=eta, substeps=substeps, method=method)
    a = eta * w * np.asarray(q)
    r = mu * v / (eta * w)
    np.testing.assert_allclose(st[:, 0], r * np.sin(a), atol=tol)  # x = mu v/(eta w) sin(eta w t)
    np.testing.assert_allclose(st[:, 1], r * (1 - np.cos(a)), atol=tol)
    np.testing.assert_allclose(st[:, 2], a, atol=1e-5)


def test_zero_order_hold():
    t = jnp.asarray([-0.2, 0.1, 0.3])
    c = jnp.asarray([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    got = kinematics.zoh(t, c, jnp.asarray([-1.0, -0.2, 0.0, 0.1, 0.2, 0.5]))
    np.testing.assert_array_equal(np.asarray(got[:, 0]), [1, 1, 1, 2, 2, 3])


def switching_commands():
    rng = np.random.default_rng(0)
    times = np.sort(rng.uniform(-0.1, 1.0, 23))  # 20 Hz-ish, not aligned to any step
    cmds = np.stack([rng.uniform(0.2, 0.6, 23), rng.uniform(-1.0, 1.0, 23)], -1)
    return jnp.asarray(times), jnp.asarray(cmds)


@pytest.mark.parametrize("method", ["arc", "euler"])
def test_converges_in_substeps(method):
    with jax.enable_x64(True):
        times, cmds = switching_commands()
        q = jnp.asarray([1.0 / 30, 0.3, 0.62, 1.0])
        ref = kinematics.rollout_planar(jnp.zeros(3), times, cmds, q, 0.9, 0.8, 20000, "arc")
        errs = [float(jnp.abs(kinematics.rollout_planar(jnp.zeros(3), times, cmds, q, 0.9, 0.8,
                                                          n, method) - ref).max())
                for n in (2, 8, 32, 128)]
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.2 * errs[0]
    assert errs[-1] < 2e-3


def test_gradients_in_mu_eta_and_commands():
    with jax.enable_x64(True):
        times, cmds = switching_commands()
        q = jnp.asarray([0.2, 0.5, 0.8])

        @jax.jit
        def f(mu, eta, cmds):
            return kinematics.rollout_planar(jnp.asarray([0.1, -0.2, 0.4]), times, cmds, q, mu,
                                             eta, 8)

        check_grads(f, (0.9, 0.8, cmds), order=1, modes=("rev", "fwd"), atol=1e-5, rtol=1e-5)
        # Straight driving (omega = 0) is where sinc must keep the gradient finite.
        straight = cmds.at[:, 1].set(0.0)
        check_grads(f, (0.9, 0.8, straight), order=1, modes=("rev",), atol=1e-5, rtol=1e-5)


def test_rollout_holds_out_of_plane_terms_and_composes_camera():
    state0 = jnp.asarray([1.0, 2.0, 0.5, 0.3, 0.02, -0.03])
    T_bc = camera.look_from_base(0.2, 0.0, 0.4, pitch_down=0.05)
    poses = kinematics.rollout_cameras(state0, jnp.asarray([0.0]), jnp.asarray([[0.5, 0.2]]),
                                       jnp.asarray([0.0, 0.4]), T_bc)
    base0 = camera.pose_from_planar(*state0)
    np.testing.assert_allclose(poses[0], base0 @ T_bc, atol=1e-5)
    st = camera.planar_from_pose(poses[1] @ camera.inverse(T_bc))
    np.testing.assert_allclose(st[3:], state0[3:], atol=1e-5)
    assert float(st[2]) == pytest.approx(0.5 + 0.2 * 0.4, abs=1e-5)


def test_attitude_models_closed_forms():
    zrp0 = jnp.asarray([0.3, 0.02, -0.03])
    rates = jnp.asarray([0.05, -0.2, 0.1])
    t = jnp.asarray([0.0, 0.01, 0.1, 5.0])
    hold = kinematics.extrapolate_attitude(zrp0, rates, t, "hold")
    np.testing.assert_allclose(hold, np.broadcast_to(zrp0, (4, 3)))
    rate = kinematics.extrapolate_attitude(zrp0, rates, t, "rate")
    np.testing.assert_allclose(rate, zrp0 + rates * np.asarray(t)[:, None], atol=1e-7)
    tau = 0.04
    damped = kinematics.extrapolate_attitude(zrp0, rates, t, "damped", tau)
    want = zrp0 + rates * (tau * (1 - np.exp(-np.asarray(t) / tau)))[:, None]
    np.testing.assert_allclose(damped, want, atol=1e-7)
    # Like the constant rate for t << tau; settles rates tau away from the start.
    np.testing.assert_allclose(damped[1] - zrp0, rate[1] - zrp0, rtol=0.15)
    np.testing.assert_allclose(damped[3], zrp0 + tau * rates, atol=1e-7)
    with pytest.raises(ValueError, match="unknown attitude model 'spin'"):
        kinematics.extrapolate_attitude(zrp0, rates, t, "spin")


def test_attitude_rates_are_the_backward_difference_wrapped():
    prev = jnp.asarray([[0.0, 0.0, 0.0, 0.30, 3.10, 0.01], [5.0, 1.0, 2.0, 0.0, 0.0, 0.0]])
    cur = jnp.asarray([[0.1, 0.0, 0.0, 0.31, -3.10, 0.02], [9.0, 2.0, 1.0, 0.0, 0.0, 0.0]])
    r = kinematics.attitude_rates(prev, cur, jnp.asarray([0.05, 0.1]))
    # Roll crosses +-pi: 3.10 -> -3.10 is +0.083 rad, not -6.2; x, y, theta are not read.
    np.testing.assert_allclose(r[0], [0.2, (2 * np.pi - 6.2) / 0.05, 0.2], rtol=1e-4)
    np.testing.assert_allclose(r[1], 0.0, atol=1e-7)


def test_rollout_extrapolates_attitude_and_stays_differentiable():
    # Jitted (the integrator and attitude models static), as the pipeline runs it: op by op, the
    # scans and their derivatives dispatched ~170 small XLA compilations.
    rollout = jax.jit(kinematics.rollout, static_argnames=("substeps", "method", "attitude"))
    state0 = jnp.asarray([1.0, 2.0, 0.5, 0.3, 0.02, -0.03])
    rates0 = jnp.asarray([0.05, -0.2, 0.1])
    q = jnp.asarray([0.0, 0.1, 0.4])
    cmds = (jnp.asarray([0.0]), jnp.asarray([[0.5, 0.2]]))
    held = rollout(state0, *cmds, q, rates0=rates0)  # "hold" ignores the rates
    np.testing.assert_allclose(held, rollout(state0, *cmds, q), atol=1e-7)
    for model in ("rate", "damped"):
        T = rollout(state0, *cmds, q, rates0=rates0, attitude=model, tau=0.2)
        st = camera.planar_from_pose(T)
        want = kinematics.extrapolate_attitude(state0[3:], rates0, q, model, 0.2)
        np.testing.assert_allclose(st[:, 3:], want, atol=1e-5)
        np.testing.assert_allclose(st[:, :3], camera.planar_from_pose(held)[:, :3], atol=1e-6)
    with jax.enable_x64(True):
        @jax.jit
        def f(state0, rates0, tau):
            return kinematics.rollout(state0, *cmds, q, 0.9, 0.8, rates0=rates0,
                                      attitude="damped", tau=tau)

        x = (jnp.asarray(state0, jnp.float64), jnp.asarray(rates0, jnp.float64), 0.2)
        assert f(*x).dtype == jnp.float64
        check_grads(f, x, order=1, modes=("rev", "fwd"), atol=1e-5, rtol=1e-5)


def _decomp_node_loop(state, command_times, commands, t):
    """The reference node's scheme as a plain Python loop: Euler steps of 0.01 s (the last one
    partial), v x 2.5, omega x -min(0.5, 0.1 * 1.1**(step // 3))."""
    x, y, th = (float(s) for s in state)
    k, done = 0, 0.0
    while done < t - 1e-9:
        h = min(0.01, t - done)
        i = max(0, int(np.searchsorted(command_times, k * 0.01, side="right")) - 1)
        v, w = commands[i]
        g = min(0.5, 0.1 * 1.1 ** (k // 3))
        x, y, th = (x + 2.5 * v * np.cos(th) * h, y + 2.5 * v * np.sin(th) * h,
                    th - g * w * h)
        k, done = k + 1, (k + 1) * 0.01
    return np.array([x, y, th])


def test_decomp_node_matches_a_python_loop_of_the_same_scheme():
    with jax.enable_x64(True):
        times, cmds = switching_commands()
        q = np.asarray([0.0, 0.01, 0.03, 0.0625, 0.1875, 0.3125, 0.625, 0.95])
        state0 = np.asarray([0.3, -0.2, 0.4])
        got = jax.jit(kinematics.rollout_decomp_node)(state0, times, cmds, q)
        want = np.stack([_decomp_node_loop(state0, np.asarray(times), np.asarray(cmds), t)
                         for t in q])
        np.testing.assert_allclose(got, want, atol=1e-10)
        # vmapped over plans, as the evaluation's odometry lead runs it
        both = jax.vmap(kinematics.rollout_decomp_node, (0, None, None, None))(
            np.stack([state0, state0 + 1.0]), times, cmds, q)
        np.testing.assert_allclose(both[0], got, atol=1e-12)


def test_decomp_node_straight_line_and_gain_schedule():
    # Straight: x = 2.5 v t exactly at the step multiples (and in between: the last step is a
    # partial one); no slip gain enters.
    q = jnp.asarray([0.01, 0.03, 0.0625, 0.5])
    st = kinematics.rollout_decomp_node(jnp.asarray([1.0, 2.0, 0.0]), jnp.asarray([0.0]),
                                        jnp.asarray([[0.4, 0.0]]), q)
    np.testing.assert_allclose(st[:, 0], 1.0 + 2.5 * 0.4 * np.asarray(q), rtol=1e-6)
    np.testing.assert_allclose(st[:, 1:], np.broadcast_to([2.0, 0.0], (4, 2)), atol=1e-7)
    # Turning on the spot at omega = 1: theta = -sum over steps of g 0.01, the gain
    # 0.1, 0.11, 0.121 over the first three ticks (three steps each), 0.5 from tick 17 on
    # (0.1 * 1.1**17 = 0.505 > 0.5); the sign flipped.
    turn = kinematics.rollout_decomp_node(jnp.zeros(3), jnp.asarray([0.0]),
                                          jnp.asarray([[0.0, 1.0]]),
                                          jnp.asarray([0.03, 0.09, 1.8]))
    ramp = sum(0.1 * 1.1**n for n in range(17))
    want = [-0.1 * 0.03, -(0.1 + 0.11 + 0.121) * 0.03, -(ramp + 43 * 0.5) * 0.03]
    np.testing.assert_allclose(turn[:, 2], want, rtol=1e-5)
    np.testing.assert_allclose(turn[:, :2], 0.0, atol=1e-7)
    np.testing.assert_allclose(kinematics.decomp_node_gain(jnp.arange(0, 60, 3)),
                               np.minimum(0.5, 0.1 * 1.1 ** np.arange(20)), rtol=1e-6)
