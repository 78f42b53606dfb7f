"""Skid-steer kinematics: roll the robot's base pose forward with the operator's commands.

The model (paper, Sec. III-B) is a unicycle with two slip gains,

    x' = mu v cos(theta),   y' = mu v sin(theta),   theta' = eta omega,          (1)

where (v, omega) is the commanded linear and angular velocity. mu = eta = 1 is the Dubins car the
paper evaluates with; learning (mu, eta) per terrain is what the end-to-end graph is for.

Commands follow a zero-order hold: the command in effect at time t is the last one sent at or
before t (the first one for t before every command). The out-of-plane terms (z, roll, pitch) are
held from the last odometry, since no planar model predicts them.

Every function is pure jnp and differentiable in mu, eta and the command values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxcomp import camera

Array = jnp.ndarray


def zoh(command_times: Array, commands: Array, t: Array) -> Array:
    """Zero-order hold lookup.

    Args:
      command_times: (M,) sorted send times [s], relative to the last frame.
      commands: (M, C) command values.
      t: (...,) query times [s].

    Returns:
      (..., C) the command in effect at t: the last one with time <= t, or the first one.
    """
    idx = jnp.searchsorted(command_times, t, side="right") - 1
    return commands[jnp.clip(idx, 0, commands.shape[0] - 1)]


def _arc_step(state: Array, v: Array, w: Array, dt: Array, mu: Array, eta: Array) -> Array:
    """Exact integration of Eq. (1) over dt for a constant command.

    theta1 = theta0 + a with a = eta w dt. Integrating cos and sin of the heading gives
    dx = mu v dt cos(theta0 + a/2) sinc(a/2), dy = mu v dt sin(theta0 + a/2) sinc(a/2),
    the chord of the arc; sinc keeps it exact and differentiable through w = 0.
    """
    x, y, th = state[..., 0], state[..., 1], state[..., 2]
    a = eta * w * dt
    s = jnp.sinc(a / (2 * jnp.pi))  # jnp.sinc(x) = sin(pi x) / (pi x)
    mid = th + 0.5 * a
    ds = mu * v * dt * s
    return jnp.stack([x + ds * jnp.cos(mid), y + ds * jnp.sin(mid), th + a], -1)


def _euler_step(state: Array, v: Array, w: Array, dt: Array, mu: Array, eta: Array) -> Array:
    """Forward Euler step of Eq. (1), as in the reference ROS node."""
    x, y, th = state[..., 0], state[..., 1], state[..., 2]
    return jnp.stack([x + mu * v * jnp.cos(th) * dt, y + mu * v * jnp.sin(th) * dt,
                      th + eta * w * dt], -1)


def rollout_planar(xy_theta0: Array, command_times: Array, commands: Array, query_times: Array,
                   mu: Array = 1.0, eta: Array = 1.0, substeps: int = 8,
                   method: str = "arc") -> Array:
    """Integrates Eq. (1) from time 0 to each query time.

    The interval [0, t_0] and each [t_{k-1}, t_k] is split into ``substeps`` equal steps; each
    step holds the command in effect at its start (zero-order hold). With ``method="arc"`` a
    step is exact for a constant command, so the only error is where a command changes inside
    a step; it vanishes as substeps grows.

    Args:
      xy_theta0: (3,) planar state (x, y, theta) at time 0 (the last frame).
      command_times: (M,) command send times [s] relative to the last frame, sorted.
      commands: (M, 2) (v [m/s], omega [rad/s]).
      query_times: (Q,) non-decreasing display times [s] relative to the last frame, >= 0.
      mu, eta: scalar slip gains of Eq. (1).
      substeps: static number of integration steps per query interval.
      method: "arc" (exact per step) or "euler" (the reference node's scheme).

    Returns:
      (Q, 3) planar states at the query times.
    """
    step_fn = {"arc": _arc_step, "euler": _euler_step}[method]
    dtype = jnp.result_type(float)
    query_times = jnp.asarray(query_times, dtype)
    command_times = jnp.asarray(command_times, dtype)
    commands = jnp.asarray(commands, dtype)
    mu = jnp.asarray(mu, dtype)
    eta = jnp.asarray(eta, dtype)
    starts = jnp.concatenate([jnp.zeros((1,), dtype), query_times[:-1]])

    def interval(state, bounds):
        t0, t1 = bounds
        dt = (t1 - t0) / substeps

        def sub(s, i):
            vw = zoh(command_times, commands, t0 + i * dt)
            return step_fn(s, vw[0], vw[1], dt, mu, eta), None

        state, _ = jax.lax.scan(sub, state, jnp.arange(substeps, dtype=dtype))
        return state, state

    _, states = jax.lax.scan(interval, jnp.asarray(xy_theta0, dtype), (starts, query_times))
    return states


def rollout(state0: Array, command_times: Array, commands: Array, query_times: Array,
            mu: Array = 1.0, eta: Array = 1.0, substeps: int = 8, method: str = "arc") -> Array:
    """Base poses at the display times, from the base state at the last frame.

    Args:
      state0: (6,) (x, y, theta, z, roll, pitch) of the base at the last frame, in the world
        (odometry) frame; (x, y, theta) are integrated, (z, roll, pitch) are held.
      command_times: (M,) command times [s] relative to the last frame.
      commands: (M, 2) (v, omega) commands.
      query_times: (Q,) display times [s] relative to the last frame (non-decreasing, >= 0).
      mu, eta: slip gains of Eq. (1).
      substeps: integration steps per query interval (static).
      method: "arc" or "euler".

    Returns:
      (Q, 4, 4) T_world_base at each query time (Euler convention of
      :func:`jaxcomp.camera.pose_from_planar`).
    """
    state0 = jnp.asarray(state0, jnp.result_type(float))
    planar = rollout_planar(state0[:3], command_times, commands, query_times, mu, eta,
                            substeps, method)
    q = planar.shape[0]
    held = jnp.broadcast_to(state0[3:], (q, 3))
    return camera.pose_from_planar(planar[:, 0], planar[:, 1], planar[:, 2], held[:, 0],
                                   held[:, 1], held[:, 2])


def rollout_cameras(state0: Array, command_times: Array, commands: Array, query_times: Array,
                    T_base_camera: Array, mu: Array = 1.0, eta: Array = 1.0,
                    substeps: int = 8, method: str = "arc") -> Array:
    """Camera poses T_world_camera = T_world_base(t) T_base_camera at the display times.

    Args are those of :func:`rollout`, plus T_base_camera (4, 4).

    Returns:
      (Q, 4, 4) camera-to-world poses.
    """
    T_wb = rollout(state0, command_times, commands, query_times, mu, eta, substeps, method)
    return camera.camera_pose(T_wb, jnp.asarray(T_base_camera, T_wb.dtype))
