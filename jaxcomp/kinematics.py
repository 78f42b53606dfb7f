"""Skid-steer kinematics: roll the robot's base pose forward with the operator's commands.

The model (paper, Sec. III-B) is a unicycle with two slip gains,

    x' = mu v cos(theta),   y' = mu v sin(theta),   theta' = eta omega,          (1)

where (v, omega) is the commanded linear and angular velocity. mu = eta = 1 is the Dubins car the
paper evaluates with; learning (mu, eta) per terrain is what the end-to-end graph is for.

Commands follow a zero-order hold: the command in effect at time t is the last one sent at or
before t (the first one for t before every command). No planar model predicts the out-of-plane
terms (z, roll, pitch): by default they are held from the last odometry; ``attitude="rate"``
extrapolates them with their rates at that odometry (:func:`attitude_rates`, a backward
difference), ``attitude="damped"`` with a rate that decays with time constant tau
(:func:`extrapolate_attitude`).

Every function is pure jnp and differentiable in mu, eta and the command values, except
:func:`rollout_decomp_node` (the reference node's hand-tuned rollout, a baseline: it has no
gains to learn, and its loop runs forward-mode only).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxcomp import camera

Array = jnp.ndarray

ATTITUDES = ("hold", "rate", "damped")
# Measured on synthetic drives (seeds 0-39, 16 Hz, backward-difference rates): tau = 0.04 s
# gives the lowest (z, roll, pitch) RMS error against the recorded poses at t+1, 5 and 10
# (0.915 of holding's, mean over the terms and delays; 0.03 s: 0.920, 0.06 s: 0.924, constant
# rate: 2.1). The terrain's motion (0.3-2 Hz) turns within a few frames, so a rate is worth
# extrapolating for about one frame only. ``eval/dynamics_split.py`` reports the tau grid.
DEFAULT_ATTITUDE_TAU = 0.04
# The planar rollouts of ``PipelineConfig.kinematics``: Eq. (1) with the slip gains, or the
# reference node's hand-tuned scheme (:func:`rollout_decomp_node`).
KINEMATICS = ("skid-steer", "decomp-node")
# The reference node's constants (DeCompTeleop decomp_render.py; ../shared/REFERENCE.md):
# forward Euler steps of 0.01 s, three to a 0.03 s render tick, v x 2.5, and omega
# sign-flipped and scaled by min(0.5, 0.1 * 1.1**n) over the n-th tick since the frame.
DECOMP_NODE_DT = 0.01
DECOMP_NODE_TICK_STEPS = 3
DECOMP_NODE_V_SCALE = 2.5
DECOMP_NODE_GAIN = (0.1, 1.1, 0.5)  # (first tick's gain, growth per tick, ceiling)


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


def attitude_rates(state_prev: Array, state: Array, dt: Array) -> Array:
    """Rates of (z, roll, pitch) from two odometry states: the backward difference.

    Causal: it reads the state at a frame and the one before it, never a later one.

    Args:
      state_prev: (..., 6) (x, y, theta, z, roll, pitch) at the previous odometry.
      state: (..., 6) the same at the current one.
      dt: (...,) time between them [s], > 0.

    Returns:
      (..., 3) (z' [m/s], roll' [rad/s], pitch' [rad/s]); angle differences are wrapped to
      (-pi, pi].
    """
    state_prev, state = jnp.asarray(state_prev), jnp.asarray(state)
    d = state[..., 3:] - state_prev[..., 3:]
    ang = jnp.arctan2(jnp.sin(d[..., 1:]), jnp.cos(d[..., 1:]))
    d = jnp.concatenate([d[..., :1], ang], -1)
    return d / jnp.asarray(dt, d.dtype)[..., None]


def extrapolate_attitude(zrp0: Array, rates0: Array, t: Array, attitude: str = "hold",
                         tau: float = DEFAULT_ATTITUDE_TAU) -> Array:
    """(z, roll, pitch) at times t after the odometry they were read at.

    ``"hold"``: zrp0; ``"rate"``: zrp0 + rates0 t; ``"damped"``: the rate decays as
    exp(-t / tau), so zrp0 + rates0 tau (1 - exp(-t / tau)), which is the constant rate for
    t << tau and settles rates0 tau away.

    Args:
      zrp0: (3,) (z, roll, pitch) at time 0.
      rates0: (3,) their rates at time 0 (:func:`attitude_rates`).
      t: (Q,) times [s] >= 0.
      attitude: one of :data:`ATTITUDES` (static).
      tau: time constant [s] of ``"damped"`` (> 0).

    Returns:
      (Q, 3) in the dtype of ``zrp0``.
    """
    zrp0 = jnp.asarray(zrp0)
    t = jnp.asarray(t, zrp0.dtype)
    if attitude == "hold":
        return jnp.broadcast_to(zrp0, t.shape + (3,))
    if attitude == "rate":
        f = t
    elif attitude == "damped":
        f = -tau * jnp.expm1(-t / tau)
    else:
        raise ValueError(f"unknown attitude model {attitude!r}; one of {', '.join(ATTITUDES)}")
    return zrp0 + jnp.asarray(rates0, zrp0.dtype) * f[:, None]


def rollout(state0: Array, command_times: Array, commands: Array, query_times: Array,
            mu: Array = 1.0, eta: Array = 1.0, substeps: int = 8, method: str = "arc",
            rates0: Array | None = None, attitude: str = "hold",
            tau: float = DEFAULT_ATTITUDE_TAU) -> Array:
    """Base poses at the display times, from the base state at the last frame.

    Args:
      state0: (6,) (x, y, theta, z, roll, pitch) of the base at the last frame, in the world
        (odometry) frame; (x, y, theta) are integrated, (z, roll, pitch) held or extrapolated.
      command_times: (M,) command times [s] relative to the last frame.
      commands: (M, 2) (v, omega) commands.
      query_times: (Q,) display times [s] relative to the last frame (non-decreasing, >= 0).
      mu, eta: slip gains of Eq. (1).
      substeps: integration steps per query interval (static).
      method: "arc" or "euler".
      rates0: (3,) rates of (z, roll, pitch) at the last frame (None: zeros); read by the
        "rate" and "damped" models only.
      attitude: how (z, roll, pitch) evolve, one of :data:`ATTITUDES` (static).
      tau: time constant [s] of the "damped" model.

    Returns:
      (Q, 4, 4) T_world_base at each query time (Euler convention of
      :func:`jaxcomp.camera.pose_from_planar`).
    """
    dtype = jnp.result_type(float)
    state0 = jnp.asarray(state0, dtype)
    planar = rollout_planar(state0[:3], command_times, commands, query_times, mu, eta,
                            substeps, method)
    rates0 = jnp.zeros((3,), dtype) if rates0 is None else jnp.asarray(rates0, dtype)
    zrp = extrapolate_attitude(state0[3:], rates0, jnp.asarray(query_times, dtype), attitude,
                               tau)
    return camera.pose_from_planar(planar[:, 0], planar[:, 1], planar[:, 2], zrp[:, 0],
                                   zrp[:, 1], zrp[:, 2])


def rollout_cameras(state0: Array, command_times: Array, commands: Array, query_times: Array,
                    T_base_camera: Array, mu: Array = 1.0, eta: Array = 1.0,
                    substeps: int = 8, method: str = "arc", rates0: Array | None = None,
                    attitude: str = "hold", tau: float = DEFAULT_ATTITUDE_TAU) -> Array:
    """Camera poses T_world_camera = T_world_base(t) T_base_camera at the display times.

    Args are those of :func:`rollout`, plus T_base_camera (4, 4).

    Returns:
      (Q, 4, 4) camera-to-world poses.
    """
    T_wb = rollout(state0, command_times, commands, query_times, mu, eta, substeps, method,
                   rates0, attitude, tau)
    return camera.camera_pose(T_wb, jnp.asarray(T_base_camera, T_wb.dtype))


def decomp_node_gain(step: Array) -> Array:
    """The reference node's omega gain over Euler step ``step`` (0, 1, ...) since the frame:
    g = min(0.5, 0.1 * 1.1**n) with n = step // 3, the step's 0.03 s render tick."""
    g0, growth, g_max = DECOMP_NODE_GAIN
    n = jnp.floor_divide(jnp.asarray(step), DECOMP_NODE_TICK_STEPS)
    return jnp.minimum(g_max, g0 * jnp.power(growth, n.astype(jnp.result_type(float))))


def rollout_decomp_node(xy_theta0: Array, command_times: Array, commands: Array,
                        query_times: Array) -> Array:
    """The reference node's planar rollout (DeCompTeleop ``decomp_render.py``), a baseline.

    The node (``../shared/REFERENCE.md``, "Kinematics" and "The reference node") renders on a
    timer and moves its predicted pose by forward Euler steps of dt = 0.01 s, three to each
    0.03 s render tick, with the hand-tuned rule

        x += 2.5 v cos(theta) dt,   y += 2.5 v sin(theta) dt,   theta += -g_n omega dt,

    g_n = min(0.5, 0.1 * 1.1**n) over the n-th tick since the last frame (n = 0 for the first;
    a new frame restarts the ramp, so n counts from the frame's time, time 0 here). The gain
    scales omega only; v is scaled by 2.5 and omega's sign is flipped, as the node does for
    its robot's command convention (jaxcomp's is theta' = +eta omega, so on its data this
    rollout turns the other way, as measured). No slip gains are read: mu and eta play no
    part. Each step holds the command in effect at its start (zero-order hold). Between step
    multiples the last step is a partial Euler step of the remaining time (the node shows its
    last render instead, at most 0.01 s of motion behind), so the pose is continuous in t and
    exactly the node's at multiples of 0.01 s.

    Pure and jit-able (a ``lax.while_loop`` over the steps up to the last query, so it
    vmaps, and differentiates in forward mode only).

    Args:
      xy_theta0: (3,) planar state (x, y, theta) at time 0 (the last frame).
      command_times: (M,) command send times [s] relative to the last frame, sorted.
      commands: (M, 2) (v [m/s], omega [rad/s]).
      query_times: (Q,) display times [s] relative to the last frame, >= 0.

    Returns:
      (Q, 3) planar states at the query times.
    """
    dtype = jnp.result_type(float)
    dt = jnp.asarray(DECOMP_NODE_DT, dtype)
    query_times = jnp.maximum(jnp.asarray(query_times, dtype), 0.0)
    command_times = jnp.asarray(command_times, dtype)
    commands = jnp.asarray(commands, dtype)
    # Full steps before each query (a time a rounding error short of a multiple is on it)
    # and the remaining partial step.
    ks = jnp.floor(query_times / dt + 1e-6).astype(jnp.int32)
    rem = jnp.clip(query_times - ks.astype(dtype) * dt, 0.0, dt)
    one = jnp.asarray(1.0, dtype)

    def step(state, k, h):
        vw = zoh(command_times, commands, k.astype(dtype) * dt)
        w = -decomp_node_gain(k).astype(dtype) * vw[..., 1]
        return _euler_step(state, DECOMP_NODE_V_SCALE * vw[..., 0], w, h, one, one)

    def body(carry):
        k, state, out = carry
        here = ks == k
        partial = step(jnp.broadcast_to(state, out.shape), jnp.full(ks.shape, k), rem)
        out = jnp.where(here[:, None], partial, out)
        return k + 1, step(state, k, dt), out

    state0 = jnp.asarray(xy_theta0, dtype)
    out0 = jnp.broadcast_to(state0, query_times.shape + (3,))
    carry = (jnp.asarray(0, jnp.int32), state0, out0)
    _, _, out = jax.lax.while_loop(lambda c: c[0] <= jnp.max(ks, initial=0), body, carry)
    return out
