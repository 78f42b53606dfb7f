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
